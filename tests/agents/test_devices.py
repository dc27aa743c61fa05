"""The learned agents on a chosen device: the CPU by default and explicitly gives the same actions;
with CUDA present (simulated: torch.cuda.is_available patched, no kernel run) ``auto`` resolves to
it and the agents move their models and cost weights there; each Scene reaches the predictor and
the solver on the agent's device (the "meta" device, where tensors have shapes but no data); the
agents' and the solver's per-step code creates no tensor off its inputs' device; evaluate and the
benchmarks pass --device on and record it."""

from __future__ import annotations

import ast
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from cli_checks import refusal
from repo import ROOT

from agents import ON_DEVICE, make_agent
from envs import make_env
from lanechange import evaluate
from lanechange.agent_options import agent_sources, build_agents
from lanechange.bench.__main__ import main as bench_main
from lanechange.bench.planner import bench_scene
from lanechange.distributed import resolve_device
from lanechange.errors import UsageError
from lanechange.planner import PlannerWeights, solve
from lanechange.planner.objective import sqrt_weights
from lanechange.scene import constant_velocity_prediction

CUDA0 = torch.device("cuda", 0)
META = torch.device("meta")
AGENTS = ("difflane", "difflane-fixed-weights", "difflane-wbi1-weq1000", "dipp", "il", "il-opt")


class Reached(Exception):
    """Raised by a stand-in once it has recorded what it was given."""


def _devices(*values) -> set[torch.device]:
    """The devices of every tensor among ``values`` (Scenes, modules and tensors)."""
    out = set()
    for v in values:
        if isinstance(v, torch.Tensor):
            out.add(v.device)
        elif isinstance(v, torch.nn.Module):
            out |= {t.device for t in [*v.parameters(), *v.buffers()]}
        else:  # a Scene
            out |= {t.device for t in v.tensor_fields().values()}
    return out


@pytest.fixture
def cuda_present(monkeypatch):
    """torch reports one GPU; nothing may run on it (there is none)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)


@pytest.fixture
def module_moves(monkeypatch) -> list[tuple[str, torch.device]]:
    """Every ``Module.to(device)`` call as (module class, device), the module left where it is."""
    calls = []

    def to(self, *args, **kwargs):
        where = args[0] if args else kwargs.get("device")
        calls.append((type(self).__name__, torch.device(where) if isinstance(where, str | torch.device) else where))
        return self

    monkeypatch.setattr(torch.nn.Module, "to", to)
    return calls


# ---------------------------------------------------------------- the CPU, by default and explicitly


@pytest.mark.parametrize("name", AGENTS)
def test_an_explicit_cpu_device_drives_exactly_as_the_default(name):
    default, explicit = make_agent(name), make_agent(name, device="cpu")
    assert default.device == explicit.device == torch.device("cpu")
    assert _devices(explicit.model) == {torch.device("cpu")}
    env = make_env("mixed", {"duration": 1.0, "action_type": "continuous"})
    obs, _ = env.reset(seed=5000)
    default.reset(env), explicit.reset(env)
    for _ in range(3):
        a, b = default.act(env, obs), explicit.act(env, obs)
        assert isinstance(b, np.ndarray) and np.array_equal(a, b)
        assert np.array_equal(default.plan_info.plan, explicit.plan_info.plan)
        obs, *_ = env.step(a)
    env.close()


def test_a_plan_on_the_agents_own_device_is_returned_as_it_is():
    agent = make_agent("difflane")
    scene = bench_scene(5000)
    result, preds, d0 = agent.plan(scene)
    assert _devices(result.controls, result.trajectory, preds, d0, agent.head_decision) == {torch.device("cpu")}
    from agents.difflane import plan_result_on, scene_on

    assert scene_on(scene, torch.device("cpu")) is scene and plan_result_on(result, torch.device("cpu")) is result


def test_a_plan_result_and_a_scene_move_whole():
    from agents.difflane import plan_result_on, scene_on

    scene = bench_scene(5001)
    result = solve(scene, constant_velocity_prediction(scene), torch.zeros(1, 50, 2), torch.tensor([[0.2, 0.6, 0.2]]), iterations=1)
    moved = plan_result_on(result, META)
    tensors = [v for k, v in vars(moved).items() if isinstance(v, torch.Tensor)]
    assert len(tensors) == 9 and _devices(*tensors, *moved.cost_terms.values()) == {META}
    assert moved.cost_terms.keys() == result.cost_terms.keys()
    assert _devices(scene_on(scene, META)) == {META}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (the plumbing is tested without it below)")
@pytest.mark.parametrize("name", ["difflane", "dipp", "il", "il-opt"])
def test_on_cuda_the_agents_plan_and_act_as_on_the_cpu_to_rounding(name):
    cpu, gpu = make_agent(name), make_agent(name, device="cuda")
    assert gpu.device.type == "cuda" and {d.type for d in _devices(gpu.model)} == {"cuda"}
    plan, preds, _ = gpu.plan(bench_scene(5005))  # a CPU scene: the plan comes back to the CPU
    assert _devices(plan.trajectory, preds) == {torch.device("cpu")}
    env = make_env("mixed", {"duration": 1.0, "action_type": "continuous"})
    obs, _ = env.reset(seed=5005)
    cpu.reset(env), gpu.reset(env)
    for _ in range(3):
        a, b = cpu.act(env, obs), gpu.act(env, obs)
        assert isinstance(b, np.ndarray) and np.allclose(a, b, atol=1e-3), (a, b)  # tolerance not yet measured on a GPU
        obs, *_ = env.step(a)
    env.close()


# ---------------------------------------------------------------- CUDA present (simulated)


def test_with_cuda_auto_resolves_to_it_and_evaluate_keeps_ray_and_log_replay_on_the_cpu(cuda_present):
    assert resolve_device("auto") == resolve_device("cuda") == CUDA0
    assert resolve_device("cpu") == torch.device("cpu")
    args = evaluate.build_parser().parse_args(["--device", "auto"])
    assert evaluate.run_device(args) == CUDA0
    ray = evaluate.build_parser().parse_args(["--backend", "ray", "--device", "auto"])
    assert evaluate.run_device(ray) == torch.device("cpu")
    with pytest.raises(UsageError, match=r"--device cuda: Ray's episode tasks run on the CPU \(Ray gives a task no GPU"):
        evaluate.run_device(evaluate.build_parser().parse_args(["--backend", "ray", "--device", "cuda"]))
    with pytest.raises(UsageError, match="--device cuda: log replay's agents run on the CPU"):
        evaluate.run_device(evaluate.build_parser().parse_args(["--scenario", "waymo", "--device", "cuda"]))
    # the default stays the CPU where CUDA is present
    assert evaluate.run_device(evaluate.build_parser().parse_args([])) == torch.device("cpu")


@pytest.mark.parametrize("name", AGENTS)
def test_with_cuda_the_agents_move_their_predictor_and_cost_weights_there(cuda_present, module_moves, name):
    agent = make_agent(name, device=CUDA0)
    assert agent.device == CUDA0
    moved = {cls for cls, device in module_moves if device == CUDA0}
    assert "Predictor" in moved and (name == "il" or {"PlannerWeights", "DIPPCostWeights"} & moved), module_moves
    assert all(device == CUDA0 for _, device in module_moves), module_moves


def test_build_agents_passes_the_device_on_and_the_sources_record_it(cuda_present, module_moves):
    built = build_agents(["difflane", "idm", "il"], {}, device=CUDA0)
    assert built["difflane"].device == built["il"].device == CUDA0 and not hasattr(built["idm"], "device")
    sources = agent_sources(["difflane", "idm", "il"], built)
    assert sources["difflane"]["device"] == sources["il"]["device"] == "cuda:0" and "device" not in sources["idm"]
    assert {"difflane", "difflane-track", "dipp", "il", "il-opt"} <= ON_DEVICE and not {"ppo", "idm"} & ON_DEVICE


# ---------------------------------------------------------------- what reaches the predictor and the solver


def _recording_model(seen: list):
    def model(scene):
        seen.append(_devices(scene))
        raise Reached

    return model


@pytest.mark.parametrize("name", ["difflane", "il-opt", "il"])
def test_each_scene_reaches_the_predictor_on_the_agents_device(name):
    agent = make_agent(name, device=META)  # the real move: every parameter and buffer on meta
    assert _devices(agent.model) == {META}
    if name != "il":
        assert _devices(agent.weights) == {META}
    seen: list = []
    agent.model = _recording_model(seen)
    with pytest.raises(Reached):
        agent.plan(bench_scene(5002))  # a CPU scene
    assert seen == [{META}]


def test_dipp_moves_its_one_lane_scene_to_the_device():
    agent = make_agent("dipp", device=META)
    seen: list = []
    agent.model = _recording_model(seen)
    with pytest.raises(Reached):
        agent.plan_on_lane(bench_scene(5003), torch.tensor([0]))
    assert seen == [{META}]


def test_the_solver_gets_the_scene_predictions_initial_point_and_weights_on_the_agents_device(monkeypatch):
    from lanechange.planner import requests

    seen = []

    def solver(scene, preds, u0, d0, weights, settings):
        seen.append((_devices(scene), _devices(preds, u0, d0), _devices(weights)))
        raise Reached

    monkeypatch.setattr(requests, "solve_lane_starts", solver)  # what an agent's SolveRequest solves with
    monkeypatch.setattr(requests, "solve", solver)
    for kwargs in ({}, {"starts": "predicted"}, {"fixed_weights": True}):
        from agents.difflane import DiffLaneAgent

        agent = DiffLaneAgent(device=META, **kwargs)
        scene = bench_scene(5004)
        with pytest.raises(Reached):
            agent.optimize(scene, constant_velocity_prediction(scene), torch.zeros(1, 50, 2), torch.tensor([[0.2, 0.6, 0.2]]))
    assert seen == [({META}, {META}, {META})] * 3


def test_the_weights_of_a_mapping_are_made_on_the_context_device():
    sw = sqrt_weights({"binary": 4.0}, torch.float32, device=META)
    assert {v.device for v in sw.values()} == {META}
    assert {v.device for v in sqrt_weights(PlannerWeights().to(META), torch.float32, device=META).values()} == {META}
    cpu = sqrt_weights({"binary": 4.0}, torch.float32)
    assert float(cpu["binary"]) == 2.0 and {v.device for v in cpu.values()} == {torch.device("cpu")}


# ---------------------------------------------------------------- no tensor made off the inputs' device

FACTORIES = {"zeros", "ones", "tensor", "as_tensor", "arange", "eye", "full", "linspace", "empty", "rand", "randn"}
PER_STEP_CODE = [
    "agents/difflane.py",
    "agents/dipp.py",
    "agents/imitation.py",
    "lanechange/planner/solver.py",
    "lanechange/planner/objective.py",
    "lanechange/planner/context.py",
    "lanechange/planner/config.py",
    *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "lanechange/planner/terms").glob("*.py")),
]
# made on the CPU on purpose: a module constant moved where it is used, and a Module's initial
# values (moved by Module.to)
ALLOWED = {("lanechange/planner/terms/vehicles.py", "<module>"), ("lanechange/planner/objective.py", "PlannerWeights.__init__")}


def _factory_calls_without_device(path: str) -> list[tuple[str, int, str]]:
    """(where, line, call) of each torch.<factory>(...) in ``path`` with no ``device=``."""
    found = []

    def visit(node, where):
        for child in ast.iter_child_nodes(node):
            inner = where
            if isinstance(child, ast.ClassDef | ast.FunctionDef):
                inner = child.name if where == "<module>" else f"{where}.{child.name}"
            if (
                isinstance(child, ast.Call)
                and isinstance(child.func, ast.Attribute)
                and isinstance(child.func.value, ast.Name)
                and child.func.value.id == "torch"
                and child.func.attr in FACTORIES
                and not any(k.arg == "device" for k in child.keywords)
            ):
                found.append((where, child.lineno, f"torch.{child.func.attr}"))
            visit(child, inner)

    visit(ast.parse((ROOT / path).read_text()), "<module>")
    return found


@pytest.mark.parametrize("path", PER_STEP_CODE)
def test_the_per_step_code_makes_its_tensors_on_its_inputs_device(path):
    off = [(where, line, call) for where, line, call in _factory_calls_without_device(path) if (path, where) not in ALLOWED]
    assert off == [], f"{path}: tensors made without device= (they would be on the CPU beside GPU inputs): {off}"


# ---------------------------------------------------------------- the commands


def test_evaluate_passes_the_device_to_every_episode_and_records_it(cuda_present, monkeypatch, tmp_path):
    tasks = []
    real = evaluate.map_unordered

    def spy(fn, items, workers, backend):
        tasks.extend(items)
        return real(fn, tasks, workers, backend)

    monkeypatch.setattr(evaluate, "map_unordered", spy)
    out = tmp_path / "e"
    argv = ["--agents", "idm", "--episodes", "1", "--seed", "5000", "--scenario-config", '{"duration": 1.0}', "--device", "cuda"]
    assert evaluate.main([*argv, "--out", str(out)]) == 0  # idm runs on the CPU whatever the device
    assert [t[-1] for t in tasks] == ["cuda:0"]
    doc = json.loads((out / "results.json").read_text())
    assert doc["device"] == "cuda:0" and "device" not in doc["agent_sources"]["idm"]
    assert json.loads((out / "run.json").read_text())["device"] == "cuda:0"  # a CPU run does not resume it


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_bench_planner_refuses_cuda_without_it_in_one_line(monkeypatch):
    import lanechange.bench.planner as planner

    monkeypatch.setattr(planner, "run_here", lambda *a: pytest.fail("the benchmark ran"))
    assert "--device cuda: CUDA is not available" in refusal(bench_main, ["planner", "--device", "cuda"])
    assert "argument --device: invalid choice: 'gpu'" in refusal(bench_main, ["planner", "--device", "gpu"])


def test_bench_planner_refuses_a_profile_on_cuda_and_hands_the_device_on(cuda_present, monkeypatch):
    import lanechange.bench.planner as planner

    got = []
    monkeypatch.setattr(planner, "run_here", lambda args, device: got.append(device) or {})
    line = refusal(bench_main, ["planner", "--device", "cuda", "--profile"])
    assert "--profile" in line and "pass --device cpu" in line and got == []
    assert bench_main(["planner", "--device", "auto", "--json"]) == 0 and got == [CUDA0]
    assert bench_main(["planner", "--json"]) == 0 and got[-1] == torch.device("cpu")  # the default


def test_bench_planner_makes_the_inputs_of_its_solves_on_the_device_and_scipys_on_the_cpu(monkeypatch):
    import lanechange.planner as planner
    import lanechange.planner.reference as reference
    from lanechange.bench.planner import add_arguments, run_here
    from lanechange.cli import ArgumentParser

    solves, scipy = [], []

    def solve(scene, preds, u0, b0, weights, settings):
        solves.append((scene.batch_size, _devices(scene, preds, u0, b0, weights)))
        B = scene.batch_size
        grad = torch.is_grad_enabled()
        cost, trajectory = torch.ones(B, requires_grad=grad), torch.zeros(B, 50, 4, requires_grad=grad)
        return SimpleNamespace(final_cost=cost, trajectory=trajectory, controls=torch.zeros(B, 50, 2))

    monkeypatch.setattr(planner, "solve", solve)

    def least_squares(ctx, u, s0, weights, bounds=None):
        scipy.append(_devices(ctx.x0, u, s0, weights))
        return SimpleNamespace(cost=0.5, nfev=3)

    monkeypatch.setattr(reference, "scipy_least_squares", least_squares)
    parser = ArgumentParser(prog="x")
    add_arguments(parser)
    result = run_here(parser.parse_args(["--repeats", "1", "--scipy-repeats", "1"]), META)
    assert result["device"] == "meta" and result["scipy_final_cost"] == 1.0
    assert result["max_abs_accel_planned"] == result["max_abs_steer_planned"] == result["max_steer_rate_planned"] == 0.0
    assert {b for b, _ in solves} == {1, 32} and all(devices == {META} for _, devices in solves), solves
    assert scipy and all(devices == {torch.device("cpu")} for devices in scipy)


@pytest.mark.slow
def test_bench_planner_records_its_device(capsys):
    argv = ["planner", "--json", "--repeats", "1", "--scipy-repeats", "1"]
    assert bench_main(argv) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["device"] == "cpu" and result["infer_final_cost"] > 0


def test_bench_agent_records_its_device(capsys):
    assert bench_main(["agent", "--json", "--steps", "1", "--seed", "5000", "--device", "cpu"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["device"] == "cpu" and result["steps"] == 1


def test_evaluate_open_loop_builds_its_agents_on_the_device(cuda_present, monkeypatch, tmp_path):
    got = []

    def build(names, checkpoints, what="agent", device="cpu"):
        got.append(device)
        raise UsageError("stop here")

    monkeypatch.setattr(evaluate, "build_agents", build)
    line = refusal(evaluate.main, ["--open-loop", "--agents", "il", "--device", "auto", "--out", str(tmp_path / "o")])
    assert line == "error: stop here" and got == [CUDA0]

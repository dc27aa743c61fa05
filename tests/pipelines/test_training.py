import dataclasses
import json
import os
import shlex
import shutil

import numpy as np
import pytest
import torch
from cli_checks import bad_positive_floats, ints_below, refusal
from hypothesis import given, settings
from hypothesis import strategies as st
from tiny_runs import QUICK_TRAIN_ARGS as QUICK

from agents.difflane import DiffLaneAgent, SolveRecord, compliant
from lanechange import evaluate, train
from lanechange.cli import MAX_SEED, MAX_THREADS, UsageError
from lanechange.errors import DatasetError, ModelFileError
from lanechange.harness import make_agent_env, run_episode
from lanechange.model.checkpoint import load_checkpoint, model_from_checkpoint
from lanechange.recipes import RECIPES
from lanechange.training_config import TrainSettings


@pytest.fixture
def data(tiny_dataset):
    return tiny_dataset


def _run_args(data, out) -> list[str]:
    return ["--data", str(data), "--out", str(out), "--epochs", "2", "--pretrain-epochs", "1", "--export", str(out / "export.pt")]


@pytest.fixture(scope="module")
def run(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert train.main([*QUICK, *_run_args(tiny_dataset, out)]) == 0
    return out


def test_checkpoint_holds_what_a_resume_needs_and_loads_weights_only(run, data):
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    for key in ("model", "weights", "optimizer", "config", "data_hash", "epoch", "history", "settings"):
        assert key in state
    assert state["settings"] == {
        "lr": 2e-4,
        "batch_size": 8,
        "seed": 0,
        "imitation_only": False,
        "pretrain_epochs": 1,
        "max_train_batches": 2,
        "max_val_batches": 1,
        "epochs": 2,
    }
    assert state["epoch"] == 2 and state["data_hash"] == json.loads((data / "manifest.json").read_text())["content_hash"]
    phases = [h["phase"] for h in state["history"]]
    assert phases == ["pretrain", "joint"]
    joint = state["history"][1]
    for key in (
        "val/ego_ade",
        "val/plan_err_1s",
        "val/plan_err_3s",
        "val/plan_err_5s",
        "val/decision_acc",
        "weights/efficiency",
        "train/planning",
    ):
        assert key in joint and np.isfinite(joint[key])
    provenance = json.loads((run / "export.json").read_text())
    assert provenance["seed"] == 0 and provenance["data_hash"] == state["data_hash"]
    assert shlex.split(provenance["command"]) == ["python", "-m", "lanechange.train", *QUICK, *_run_args(data, run)]
    quick = TrainSettings(config="tiny", data=str(data), epochs=2, pretrain_epochs=1, batch_size=8, max_train_batches=2, max_val_batches=1)
    assert provenance["train_settings"] == quick.to_dict()  # every setting, the defaults included


def test_resume_continues_exactly(run, data, tmp_path):
    out = tmp_path / "r"
    base = [*QUICK, "--data", str(data), "--out", str(out), "--pretrain-epochs", "1"]
    assert train.main([*base, "--epochs", "1"]) == 0
    with pytest.raises(UsageError, match="exists; pass --resume"):
        train.main([*base, "--epochs", "2"])
    assert train.main([*base, "--epochs", "2", "--resume"]) == 0
    resumed = torch.load(out / "checkpoint.pt", weights_only=True)
    straight = torch.load(run / "checkpoint.pt", weights_only=True)
    for k, v in straight["model"].items():
        assert torch.allclose(v, resumed["model"][k], atol=1e-6), k
    assert torch.allclose(straight["weights"]["log_soft"], resumed["weights"]["log_soft"], atol=1e-6)


def test_checkpoint_of_another_config_is_refused_with_the_difference(run, data):
    with pytest.raises(UsageError, match="--config: 'tiny' != 'small' \\(d_model: 32 != 64"):
        train.main(["--config", "small", "--data", str(data), "--out", str(run), "--epochs", "3", "--resume", "--threads", "1"])
    state = load_checkpoint(run / "checkpoint.pt")
    with pytest.raises(UsageError, match="d_model"):
        model_from_checkpoint(state, expect=train.CONFIGS["small"])


def test_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(data, tmp_path, monkeypatch):
    out = tmp_path / "nan"
    real = train.joint_step

    def poisoned(model, weights, batch, pretrain, *rest):
        losses, info = real(model, weights, batch, pretrain, *rest)
        if not pretrain:
            losses.total = losses.total * float("nan")
        return losses, info

    monkeypatch.setattr(train, "joint_step", poisoned)
    with pytest.raises(train.TrainingError, match="non-finite loss at epoch 2"):
        train.main([*QUICK, "--data", str(data), "--out", str(out), "--epochs", "2", "--pretrain-epochs", "1"])
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["epoch"] == 1 and all(torch.isfinite(v).all() for v in state["model"].values())


def test_missing_dataset_gives_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="no manifest.json"):
        train.main([*QUICK, "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])


def test_difflane_drives_with_plan_info_and_solver_statistics(run):
    agent, env = make_agent_env("difflane", "slow-leader", {"duration": 2.0}, checkpoint=str(run / "export.pt"))
    record, infos = run_episode(agent, env, seed=3)
    assert record["steps"] == 20
    info = agent.plan_info
    assert info.plan.shape == (50, 2) and info.decision_init.shape == (3,)
    assert 1 <= info.solver["iterations"] <= 10  # the inference mode's cap
    solves = agent.solves  # one per step; the episode's rates are their shares
    assert len(solves) == 20 and info.solver["converged"] == solves[-1].converged
    assert record["convergence_rate"] == pytest.approx(sum(s.converged for s in solves) / 20)
    assert record["compliance_rate"] == pytest.approx(sum(s.compliant for s in solves) / 20)
    assert record["solver_failures"] == sum(s.failed for s in solves)


def test_solver_failure_falls_back_to_braking_and_is_counted(run, monkeypatch):
    agent, env = make_agent_env("difflane", "dense", {"duration": 1.0, "traffic_density": 0.0}, checkpoint=str(run / "export.pt"))
    env.reset(seed=0)
    agent.reset(env)
    real = agent.plan_requests

    def failing(scene):
        result, preds, d0 = yield from real(scene)
        result.failed[:] = True
        return result, preds, d0

    monkeypatch.setattr(agent, "plan_requests", failing)
    action = agent.act(env, None)
    assert env.action_type.get_action(action)["acceleration"] == pytest.approx(-3.0, abs=1e-5)
    assert agent.episode_metrics()["solver_failures"] == 1


def test_missing_checkpoint_names_the_command_that_trains_it(tmp_path):
    with pytest.raises(FileNotFoundError) as exc:
        DiffLaneAgent(tmp_path / "missing.pt")
    assert f"`{RECIPES['difflane-small'].command}` (after `{RECIPES['data'].command}`)" in str(exc.value)


def test_olc_rate_counts_changes_whose_optimized_decision_differs_from_the_initial_one(run):
    agent = DiffLaneAgent(run / "export.pt")
    # (lane, alpha_init, alpha): a change to the left decided by the optimizer against a 'keep'
    # initialisation, then a change to the right the predictor proposed
    steps = [(1, 0, 0), (1, 0, -1), (1, -1, -1), (0, 0, 0), (0, 1, 1), (1, 0, 0)]
    agent.solves = [SolveRecord(lane, a0, a, converged=True, compliant=True, failed=False) for lane, a0, a in steps]
    solver_keys = {"convergence_rate": 1.0, "compliance_rate": 1.0, "solver_failures": 0.0, "olc_rate": 0.5}
    assert {k: v for k, v in agent.episode_metrics().items() if not k.startswith("plan_")} == solver_keys
    from agents.dipp import ReferenceLaneAgent

    dipp = ReferenceLaneAgent(run / "export.pt")  # its lane is given: no OLC (the report's n/a)
    dipp.solves = agent.solves
    assert "olc_rate" not in dipp.episode_metrics() and dipp.episode_metrics()["convergence_rate"] == 1.0


def test_compliance_check():
    good = torch.zeros(1, 4, 3)
    good[..., 1] = 1.0
    assert compliant(good).item()
    half = good.clone()
    half[0, 2] = torch.tensor([0.5, 0.5, 0.0])
    assert not compliant(half).item()


def test_open_loop_evaluation_reports_the_table_ii_metrics(run, data, tmp_path):
    out = tmp_path / "ol"
    argv = ["--open-loop", "--agents", "difflane", "--checkpoint", str(run / "export.pt"), "--data", str(data / "val"), "--out", str(out)]
    assert evaluate.main(argv) == 0
    doc = json.loads((out / "results.json").read_text())
    assert shlex.split(doc["command"]) == ["python", "-m", "lanechange.evaluate", *argv]
    agg = doc["results"]["difflane"]["aggregate"]
    for key in (
        "plan_err_1s",
        "plan_err_3s",
        "plan_err_5s",
        "collision_rate",
        "off_route_rate",
        "acc_mps2",
        "lat_acc_mps2",
        "decision_accuracy",
    ):
        assert key in agg and np.isfinite(agg[key]["mean"])
    with pytest.raises(UsageError, match="not: idm"):
        evaluate.main(["--open-loop", "--agents", "idm", "--data", str(data / "val"), "--out", str(out)])


def test_imitation_only_baseline_trains_without_the_optimizer_and_drives(data, tmp_path, monkeypatch):
    out = tmp_path / "il"
    calls = []
    import lanechange.train as t

    real_solve = t.solve
    monkeypatch.setattr(t, "solve", lambda *a, **k: calls.append(k.get("mode")) or real_solve(*a, **k))
    assert (
        train.main([*QUICK, "--data", str(data), "--out", str(out), "--epochs", "1", "--imitation-only", "--export", str(out / "il.pt")])
        == 0
    )
    assert "train" not in calls  # validation solves in inference mode only; training never calls the optimizer
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["history"][0]["phase"] == "imitation" and "train/decision" in state["history"][0]
    for name in (
        "il",
        "il-opt",
        "difflane-no-decision-init",
        "difflane-no-action-init",
        "difflane-fixed-weights",
        "difflane-cv-prediction",
    ):
        agent, env = make_agent_env(name, "slow-leader", {"duration": 0.5}, checkpoint=str(out / "il.pt"))
        record, _ = run_episode(agent, env, seed=1)
        assert record["steps"] == 5 and agent.plan_info.plan.shape == (50, 2), name


def lane_ending_nearest(plan, lanes: torch.Tensor, lane_mask: torch.Tensor) -> int:
    """The lane (-1, 0, +1) among ``lanes`` (3, P, 3) where ``lane_mask`` (3,) whose centre the
    planned path (T, 2+) ends nearest to."""
    from lanechange.planner.context import lateral_offsets

    end = torch.as_tensor(plan[-1:, :2], dtype=lanes.dtype)
    offsets = lateral_offsets(end[None], lanes[None])[0, :, 0].abs()
    offsets[~lane_mask] = float("inf")
    return int(offsets.argmin()) - 1


def test_dipp_plans_along_the_lane_the_expert_chooses_at_each_step():
    from envs.scene_extraction import scene_from_env

    # the shipped model: a briefly trained one's plans do not get far enough to tell the lanes apart
    agent, env = make_agent_env("dipp", "slow-leader", {"duration": 3.0, "adjacent": "free", "traffic_density": 0.0})
    env.reset(seed=4)
    agent.reset(env)
    ego = env.unwrapped.vehicle
    references = []
    for _ in range(30):
        scene = scene_from_env(env)
        action = agent.act(env, None)
        reference = int(np.sign(ego.target_lane_index[2] - ego.lane_index[2]))  # the expert's choice, made in act
        references.append(reference)
        assert agent.plan_info.alpha == agent.solves[-1].alpha == agent.solves[-1].alpha_init == reference
        assert agent.plan_info.decision_final[[0, 2]].sum() == 0.0  # a single candidate lane
        assert lane_ending_nearest(agent.plan_info.plan, scene.lanes[0], scene.lane_mask[0]) == reference
        env.step(action)
    assert -1 in references or 1 in references  # the expert changed lanes, so a plan along another lane fails


def test_dipp_plans_open_loop_along_the_lane_the_expert_drove(data):
    from agents.dipp import DIPPAgent
    from lanechange.data import SceneDataset

    agent = DIPPAgent()  # the shipped model
    batch = next(SceneDataset(data / "val").batches(64))
    alpha = batch.expert_alpha
    assert (alpha != 0).any() and (alpha == 0).any()
    plan = agent.plan_batch(batch).trajectory
    for i in range(len(alpha)):
        assert lane_ending_nearest(plan[i], batch.scene.lanes[i], batch.scene.lane_mask[i]) == int(alpha[i]), i


def test_only_lane_moves_the_reference_lane_into_the_current_slot():
    from lanechange.scene import SceneError, make_straight_scene, only_lane

    scene = make_straight_scene(speed_limits=(30.0, 25.0, 20.0), lanes_available=(True, True, False))
    left = only_lane(scene, torch.tensor([-1]))
    assert left.lane_mask.tolist() == [[False, True, False]]
    assert left.lane_speed_limit[0, 1] == 30.0 and torch.allclose(left.lanes[0, 1], scene.lanes[0, 0])
    with pytest.raises(SceneError, match="does not exist"):
        only_lane(scene, torch.tensor([1]))


def test_checkpoint_from_an_incompatible_version_gives_a_clear_error(run, tmp_path):
    state = load_checkpoint(run / "export.pt")
    state["weights"]["hard"] = state["weights"]["hard"][:-1]  # as saved before a hard term was added
    with pytest.raises(ModelFileError, match="export.pt: key 'weights' does not fit this version.*retrain"):
        model_from_checkpoint(state, source=run / "export.pt")


def test_tracking_control_follows_the_planned_path_not_its_first_wiggle():
    from agents.difflane import tracking_control
    from lanechange.dynamics import rollout

    T, v = 50, 20.0
    x0 = torch.tensor([[0.0, 0.0, 0.0, v]])
    straight = rollout(x0, torch.zeros(1, T, 2))[0]
    a, delta = tracking_control(straight, v)
    assert abs(a) < 1e-4 and abs(delta) < 1e-6
    # a plan that steers left for 0.3 s, then right for the rest: it ends to the right, so follow it right
    u = torch.zeros(1, T, 2)
    u[0, :3, 1], u[0, 3:15, 1] = 0.02, -0.02
    wiggle = rollout(x0, u)[0]
    assert wiggle[14, 1] < 0
    a, delta = tracking_control(wiggle, v)
    assert delta < 0 < float(u[0, 0, 1])
    # speed: the acceleration that reaches the planned speed 0.5 s ahead
    faster = rollout(x0, torch.tensor([[1.5, 0.0]]).expand(1, T, 2))[0]
    a, _ = tracking_control(faster, v)
    assert abs(a - 1.5) < 1e-4


def test_difflane_rejects_an_unknown_execution_mode():
    with pytest.raises(ValueError, match="execute must be one of"):
        DiffLaneAgent(execute="teleport")


def test_plan_off_lanes_measures_the_distance_to_the_centreline_not_to_its_points():
    from lanechange.openloop import plan_off_lanes as plan_off_route
    from lanechange.scene import make_straight_scene

    scene = make_straight_scene(20.0, neighbors=[], lanes_available=(True, True, False))  # lanes at y = 0 and 4
    x = 2.0 + 2.0 * torch.arange(50, dtype=torch.float32)  # midway between polyline points every other step
    along = torch.stack((x, torch.full_like(x, 0.5), torch.zeros_like(x), torch.full_like(x, 20.0)), -1)[None]
    assert not bool(plan_off_route(along, scene)[0])  # 0.5 m off the centre: on route
    change = along.clone()
    change[0, :, 1] = torch.linspace(0.0, 4.0, 50)  # a lane change to the left lane: on route throughout
    assert not bool(plan_off_route(change, scene)[0])
    outside = along.clone()
    outside[0, 30:, 1] = -2.5  # beyond the right edge of the current lane, with no lane on the right
    assert bool(plan_off_route(outside, scene)[0])


def test_plan_off_route_is_dipps_distance_to_the_expert_path():
    from lanechange.openloop import OFF_ROUTE_M, plan_off_route
    from lanechange.scene import make_straight_scene

    scene = make_straight_scene(20.0, neighbors=[], lanes_available=(True, True, False))
    T, N = 50, scene.neighbor_history.shape[1]
    x = 2.0 * torch.arange(1, T + 1, dtype=torch.float32)
    expert = torch.stack((x, torch.linspace(0.0, 4.0, T), torch.zeros(T), torch.full((T,), 20.0), torch.zeros(T)), -1)[None]
    scene = dataclasses.replace(
        scene,
        ego_future=expert,
        ego_future_mask=torch.ones(1, T, dtype=torch.bool),
        neighbor_future=torch.zeros(1, N, T, 5),
        neighbor_future_mask=torch.zeros(1, N, T, dtype=torch.bool),
    )

    def plan(y, speed=2.0):
        xs = speed * torch.arange(1, T + 1, dtype=torch.float32)
        return torch.stack((xs, y, torch.zeros(T), torch.full((T,), 10 * speed)), -1)[None]

    assert not bool(plan_off_route(plan(torch.zeros(T)), scene)[0])  # keeping the lane the expert left: within 4 m
    assert bool(plan_off_route(plan(torch.full((T,), -1.5)), scene)[0])  # 5.5 m from the expert's lane at the end
    assert not bool(plan_off_route(plan(torch.linspace(0.0, 4.0, T), speed=3.0), scene)[0])  # faster, past its end: the ray
    scene.ego_future_mask[0, T // 2 :] = False  # the expert's future unknown after half the horizon
    assert not bool(plan_off_route(plan(torch.linspace(0.0, 2.0, T)), scene)[0])
    assert OFF_ROUTE_M == 5.0


RUN_ARGS = ["--epochs", "2", "--pretrain-epochs", "1"]  # the ``run`` fixture's, besides QUICK


@pytest.mark.parametrize(
    "extra, flag",
    [
        (["--batch-size", "15"], "--batch-size"),
        (["--max-train-batches", "0"], "--max-train-batches"),
        (["--max-train-batches", "-1"], "--max-train-batches"),
    ],
)
def test_a_run_that_would_train_nothing_is_refused_up_front(data, tmp_path, extra, flag):
    out = tmp_path / "o"
    line = refusal(train.main, [*QUICK, "--data", str(data), "--out", str(out), "--epochs", "1", "--pretrain-epochs", "1", *extra])
    assert flag in line
    if flag == "--batch-size":  # the tiny train split holds 14 samples, and the incomplete batch is dropped
        assert "14 training samples" in line and "no training step" in line
    assert not (out / "checkpoint.pt").exists()


def test_resuming_a_finished_run_with_its_own_epochs_is_refused(run, data):
    before = (run / "checkpoint.pt").read_bytes()
    line = refusal(train.main, [*QUICK, *RUN_ARGS, "--data", str(data), "--out", str(run), "--resume"])
    assert "already trained 2 epoch(s)" in line and "nothing to train" in line
    assert (run / "checkpoint.pt").read_bytes() == before


def test_resume_with_other_settings_is_refused_listing_every_difference(run, data):
    before = (run / "checkpoint.pt").read_bytes()
    changed = ["--lr", "1e-3", "--seed", "1", "--batch-size", "4", "--max-train-batches", "3", "--max-val-batches", "2"]
    changed += ["--pretrain-epochs", "2"]
    line = refusal(train.main, [*QUICK, *RUN_ARGS, *changed, "--epochs", "3", "--data", str(data), "--out", str(run), "--resume"])
    for difference in (
        "--lr: 0.0002 != 0.001",
        "--seed: 0 != 1",
        "--batch-size: 8 != 4",
        "--max-train-batches: 2 != 3",
        "--max-val-batches: 1 != 2",
        "--pretrain-epochs: 1 != 2",
    ):
        assert difference in line, line
    assert "--epochs" not in line  # may grow
    line = refusal(train.main, [*QUICK, *RUN_ARGS, "--epochs", "3", "--imitation-only", "--data", str(data), "--out", str(run), "--resume"])
    assert "--imitation-only: False != True" in line
    assert (run / "checkpoint.pt").read_bytes() == before


def test_resuming_an_exported_checkpoint_is_a_clear_error(run, data, tmp_path):
    out = tmp_path / "x"
    out.mkdir()
    shutil.copy(run / "export.pt", out / "checkpoint.pt")
    line = refusal(train.main, [*QUICK, *RUN_ARGS, "--epochs", "3", "--data", str(data), "--out", str(out), "--resume"])
    assert str(out / "checkpoint.pt") in line and "no optimizer" in line and "exported" in line


def test_a_checkpoint_without_stored_settings_is_refused_for_resume(run, data, tmp_path):
    out = tmp_path / "old"
    out.mkdir()
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    del state["settings"]  # as written before checkpoints stored them
    torch.save(state, out / "checkpoint.pt")
    line = refusal(train.main, [*QUICK, *RUN_ARGS, "--epochs", "3", "--data", str(data), "--out", str(out), "--resume"])
    assert str(out / "checkpoint.pt") in line and "predates the training settings" in line
    assert model_from_checkpoint(load_checkpoint(out / "checkpoint.pt"))  # still a model


@pytest.mark.parametrize("where", ["a directory", "under a file", "the run's checkpoint", "a .json"])
def test_an_unwritable_export_is_refused_before_training_starts(data, tmp_path, where):
    out = tmp_path / "o"
    (tmp_path / "file").write_text("")
    dest = {"a directory": tmp_path, "under a file": tmp_path / "file" / "m.pt", "the run's checkpoint": out / "checkpoint.pt"}
    dest["a .json"] = tmp_path / "m.json"
    line = refusal(train.main, [*QUICK, *RUN_ARGS, "--data", str(data), "--out", str(out), "--export", str(dest[where])])
    assert f"--export {dest[where]}" in line
    assert not out.exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_an_export_into_a_read_only_folder_is_refused_before_training_starts(data, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        line = refusal(train.main, [*QUICK, *RUN_ARGS, "--data", str(data), "--out", str(tmp_path / "o"), "--export", str(locked / "m.pt")])
    finally:
        locked.chmod(0o755)
    assert "--export" in line and not (tmp_path / "o").exists()


BAD_VALUES = {
    "--epochs": ints_below(1),
    "--pretrain-epochs": ints_below(0),
    "--batch-size": ints_below(1),
    "--lr": bad_positive_floats(),
    "--seed": st.one_of(ints_below(0), st.integers(min_value=MAX_SEED + 1, max_value=10**30).map(str)),
    "--threads": st.one_of(ints_below(1), st.integers(min_value=MAX_THREADS + 1, max_value=10**30).map(str)),
    "--max-train-batches": ints_below(1),
    "--max-val-batches": ints_below(1),
}


@pytest.mark.parametrize("flag", sorted(BAD_VALUES))
@settings(max_examples=12, deadline=None)
@given(data=st.data())
def test_a_bad_numeric_argument_is_refused_in_one_line_naming_it(tmp_path_factory, flag, data):
    value = data.draw(BAD_VALUES[flag], label=flag)
    out = tmp_path_factory.getbasetemp() / "never-created"
    line = refusal(train.main, ["--config", "tiny", "--data", str(out / "data"), "--out", str(out), flag, value])
    assert f"argument {flag}:" in line, line
    assert not out.exists()


def test_more_pretraining_epochs_than_epochs_is_refused(tmp_path):
    line = refusal(train.main, ["--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--epochs", "2", "--pretrain-epochs", "3"])
    assert "--pretrain-epochs 3" in line and "--epochs 2" in line and not (tmp_path / "o").exists()


def test_dipp_trains_jointly_with_its_own_objective_along_the_experts_lane(run, data, tmp_path, monkeypatch):
    import lanechange.train as t
    from agents.dipp import DIPPAgent
    from lanechange.planner import DIPP_OBJECTIVE
    from lanechange.training_config import DIPP_LOSS_WEIGHTS

    seen = []
    real_solve = t.solve
    monkeypatch.setattr(
        t, "solve", lambda scene, *a, **k: seen.append((k.get("mode"), scene.lane_mask.clone())) or real_solve(scene, *a, **k)
    )
    out = tmp_path / "dipp"
    assert train.main([*QUICK, *_run_args(data, out), "--planner", "dipp"]) == 0
    # every solve, in training and in validation, plans on the expert's lane alone
    assert {mode for mode, _ in seen} == {"train", "infer"}
    assert all(bool((mask == torch.tensor([False, True, False])).all()) for _, mask in seen)
    state = load_checkpoint(out / "export.pt")
    assert state["planner"] == "dipp" and state["settings"]["planner"] == "dipp"
    joint = state["history"][1]
    assert "train/decision" not in joint and "val/decision_acc" not in joint and "weights/lane_theta" in joint
    _, weights = model_from_checkpoint(state)
    assert weights.objective is DIPP_OBJECTIVE
    learned = {k: float(v) for k, v in weights.values().items()}
    assert learned["lane_theta"] != pytest.approx(DIPP_OBJECTIVE.soft_weights["lane_theta"], rel=1e-6)  # trained through the solver
    assert learned["safety"] == DIPP_OBJECTIVE.hard_weights["safety"]
    provenance = json.loads((out / "export.json").read_text())
    assert provenance["train_settings"]["loss_weights"] == dataclasses.asdict(DIPP_LOSS_WEIGHTS)
    agent, env = make_agent_env("dipp", "slow-leader", {"duration": 0.5}, checkpoint=str(out / "export.pt"))
    record, _ = run_episode(agent, env, seed=1)
    assert record["steps"] == 5 and "olc_rate" not in record
    with pytest.raises(ValueError, match="--planner dipp"):
        DIPPAgent(run / "export.pt")  # a difflane model


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--imitation-only"], "--planner dipp and --imitation-only exclude each other"),
        (["--init-from", "RUN"], "holds cost weights of the difflane planner, not of --planner dipp"),
    ],
)
def test_dipp_training_refuses_what_trains_no_dipp_optimizer(run, data, tmp_path, extra, message):
    extra = [str(run / "export.pt") if a == "RUN" else a for a in extra]
    with pytest.raises(UsageError, match=message):
        train.main([*QUICK, *_run_args(data, tmp_path / "x"), "--planner", "dipp", *extra])


def test_a_checkpoint_names_its_planner_and_an_unknown_one_is_refused(run, tmp_path):
    state = torch.load(run / "export.pt", weights_only=True)
    assert state["planner"] == "difflane"
    del state["planner"]  # checkpoints from before the key: the paper's objective
    path = tmp_path / "old.pt"
    torch.save(state, path)
    assert model_from_checkpoint(load_checkpoint(path))[1].objective.term_names[0] == "tracking"
    state["planner"] = "rrt"
    torch.save(state, path)
    with pytest.raises(ModelFileError, match="key 'planner' is 'rrt'; known: difflane, dipp"):
        load_checkpoint(path)

"""The benchmarks: the planner's profile accounts for the solve and leaves the solver as it was;
every argument is checked, in one line, before any benchmark runs."""

from __future__ import annotations

import importlib
import io
import json
import runpy
import sys
from contextlib import redirect_stderr, redirect_stdout
from unittest import mock

import pytest
import torch
from cli_checks import ints_below, refusal
from hypothesis import given, settings
from hypothesis import strategies as st

import lanechange.planner.objective as objective
import lanechange.planner.solver as solver
from lanechange.bench.__main__ import main as bench_main
from lanechange.bench.planner import PROFILE_STAGES, bench_scene, profile_inference
from lanechange.cli import MAX_THREADS, ArgumentParser
from lanechange.errors import ConfigError
from lanechange.planner import PlannerWeights, solve
from lanechange.scene import constant_velocity_prediction


def test_profile_breaks_the_solve_down_and_restores_the_solver():
    originals = {name: getattr(solver, name) for module, name, _ in PROFILE_STAGES if module.endswith("solver")}
    J = objective.StepTerms.J
    scene = bench_scene(0)
    pred = constant_velocity_prediction(scene)

    def once():
        return solve(scene, pred, torch.zeros(1, 50, 2), torch.tensor([[0.3, 0.5, 0.2]]), PlannerWeights(), iterations=3)

    out = profile_inference(once, repeats=2)
    stages = out["stages_ms"]
    # every stage ran, and the stages (with the rest) add up to the profiled solve
    assert all(v > 0 for k, v in stages.items() if k != "iteration bookkeeping (the rest)")
    assert abs(sum(stages.values()) - out["profiled_solve_ms"]) < 0.01
    assert out["torch_calls_per_solve"] > 100
    # the solve's calls as if each cost a bare call, and how many bare calls fit in the 5 ms target
    bare, calls = out["us_per_bare_call"], out["torch_calls_per_solve"]  # bare: rounded to 0.01 us
    assert bare > 0 and out["calls_as_bare_ms"] == pytest.approx(calls * bare / 1e3, abs=0.01 + calls * 0.005e-3)
    # the count is int(5000 / b) of the unrounded b, which lies within 0.005 us of ``bare``
    assert int(5000 / (bare + 0.0051)) <= out["bare_calls_in_target"] <= int(5000 / (bare - 0.0051))
    assert all(getattr(solver, name) is fn for name, fn in originals.items())
    assert objective.StepTerms.J is J


# ---------------------------------------------------------------- arguments

BAD_THREADS = st.one_of(ints_below(1), st.integers(min_value=MAX_THREADS + 1, max_value=2**64).map(str))
BAD_NUMBERS = {  # every numeric argument of each subcommand, with values invalid by construction
    "env": {"--steps": ints_below(1), "--repeats": ints_below(1), "--seed": ints_below(0)},
    "planner": {
        "--repeats": ints_below(1),
        "--scipy-repeats": ints_below(1),
        "--threads": BAD_THREADS,
        "--infer-threads": BAD_THREADS,
        "--rounds": ints_below(1),
        "--batches": ints_below(1),
    },
    "agent": {"--steps": ints_below(1), "--seed": ints_below(0), "--threads": BAD_THREADS},
    "episodes": {"--episodes": ints_below(1), "--seed": ints_below(0), "--rounds": ints_below(1)},
}


def _module(which: str):
    return importlib.import_module(f"lanechange.bench.{which}")


def _no_run(which: str):
    """``run`` of the subcommand replaced by one that fails the test: nothing may start."""
    return mock.patch.object(_module(which), "run", side_effect=AssertionError(f"bench {which} ran"))


@pytest.mark.parametrize("which", sorted(BAD_NUMBERS))
def test_every_typed_argument_has_its_bad_values_here(which):
    parser = ArgumentParser(prog="x")
    _module(which).add_arguments(parser)
    typed = {a.option_strings[0]: a.type for a in parser._actions if a.type is not None}
    assert all(t not in (int, float) for t in typed.values()), typed  # plain int/float would take 0 and -1
    named = ("difflane_model", "scenario_name", "checkout_root", "shadow_agent", "driver_agent", "agent_name")
    numeric = {opt for opt, t in typed.items() if t.__name__ not in named}
    assert numeric == set(BAD_NUMBERS[which])


@pytest.mark.parametrize("which", sorted(BAD_NUMBERS))
@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_a_bad_number_is_refused_in_one_line_naming_the_argument(which, data):
    arg = data.draw(st.sampled_from(sorted(BAD_NUMBERS[which])))
    value = data.draw(BAD_NUMBERS[which][arg])
    with _no_run(which):
        line = refusal(bench_main, [which, arg, value])
    # the subcommand's own parser answers, in one line
    assert line.startswith(f"error: argument {arg}:") and line.endswith(f"(see python -m lanechange.bench {which} --help)"), line


def test_a_missing_or_directory_checkpoint_is_refused_before_any_work(tmp_path):
    with _no_run("agent"):
        for path, why in ((tmp_path / "nope.pt", "no model file"), (tmp_path, "is a directory")):
            line = refusal(bench_main, ["agent", "--checkpoint", str(path)])
            assert line.startswith("error: argument --checkpoint:") and f"'{path}'" in line and why in line, line
        line = refusal(bench_main, ["agent", "--scenario", "nowhere"])
        assert line.startswith("error: argument --scenario: unknown scenario 'nowhere'"), line


def test_checkpoint_takes_a_bare_path_or_difflane_equals_path_and_refuses_another_agent(tmp_path):
    model = tmp_path / "model.pt"
    model.write_bytes(b"x")  # what is in it is checked when the agent loads it
    for spec in (str(model), f"difflane={model}"):
        with mock.patch.object(_module("agent"), "run", return_value={}) as run, redirect_stdout(io.StringIO()):
            assert bench_main(["agent", "--checkpoint", spec]) == 0
        assert run.call_args.args[0].checkpoint == str(model)
    with _no_run("agent"):
        line = refusal(bench_main, ["agent", "--checkpoint", f"ppo={model}"])
        assert line.startswith("error: argument --checkpoint:") and "difflane only" in line and f"ppo={model}" in line, line
        line = refusal(bench_main, ["agent", "--checkpoint", f"difflane={tmp_path / 'nope.pt'}"])
        assert "no model file" in line and "nope.pt" in line, line
        assert "needs a PATH" in refusal(bench_main, ["agent", "--checkpoint", "difflane="])


def test_shadow_takes_a_variant_of_difflane_only():
    with _no_run("agent"):
        for bad in ("difflane", "ppo", "il-opt", "nope"):
            line = refusal(bench_main, ["agent", "--shadow", bad])
            assert line.startswith("error: argument --shadow:") and "difflane-single-start" in line and repr(bad) in line, line
        line = refusal(bench_main, ["agent", "--shadow", "nomodule_here:Agent"])
        assert line.startswith("error: argument --shadow:") and "cannot import module 'nomodule_here'" in line, line


def test_the_driving_agent_is_difflane_or_a_variant_of_it():
    with _no_run("agent"):
        for bad in ("ppo", "il-opt", "nope"):
            line = refusal(bench_main, ["agent", "--agent", bad])
            assert line.startswith("error: argument --agent:") and "difflane or a variant" in line and repr(bad) in line, line
    parser = ArgumentParser(prog="x")
    module = _module("agent")
    module.add_arguments(parser)
    assert parser.parse_args([]).agent == "difflane"
    with pytest.raises(ConfigError, match="--agent 'agents.idm:IDMAgent' builds IDMAgent, not a difflane agent"):
        module.run(parser.parse_args(["--steps", "1", "--agent", "agents.idm:IDMAgent"]))


def test_a_shadow_spec_that_builds_no_difflane_agent_is_refused_in_one_line():
    parser = ArgumentParser(prog="x")
    module = _module("agent")
    module.add_arguments(parser)
    args = parser.parse_args(["--steps", "1", "--shadow", "agents.idm:IDMAgent"])
    with pytest.raises(ConfigError, match="builds IDMAgent, not a difflane agent"):
        module.run(args)


def test_agreement_within_a_window_counts_the_same_change_nearby_in_the_same_episode():
    from lanechange.bench.agent import agreement_within

    driver = [0, -1, -1, 0, 0, 1, 0, 1]
    shadow = [0, 0, 0, -1, 0, 0, 1, 0]
    episodes = [0, 0, 0, 0, 0, 0, 1, 1]
    # steps 1, 2: the shadow's left at step 3 is within 2 steps of both; step 5: its right at 6 is in the next episode;
    # step 7: the right at 6 is one step away in its episode
    assert agreement_within(driver, shadow, episodes, window=2) == 0.75
    assert agreement_within(driver, shadow, episodes, window=1) == 0.5  # step 1 is 2 steps from 3
    assert agreement_within(driver, shadow, episodes, window=0) == 0.0
    assert agreement_within([0, 0], [1, 1], [0, 0], window=5) is None


def test_shadow_agreement_counts_the_drivers_lane_change_steps():
    from lanechange.bench.agent import decision_agreement_at_lane_changes

    driver = [0, -1, -1, -1, 0, 1, 1, 0]
    shadow = [0, -1, 0, -1, 1, 1, -1, -1]
    out = decision_agreement_at_lane_changes(driver, shadow)
    # 5 lane-change steps of the driver; the shadow takes the same side at 3 (a change to the other side counts as no agreement)
    assert out == {"lane_change_steps": 5, "shadow_agreement_at_lane_changes": 0.6, "shadow_only_lane_change_steps": 2}
    assert decision_agreement_at_lane_changes([0, 0], [1, 0])["shadow_agreement_at_lane_changes"] is None


def test_against_refuses_a_path_that_is_not_a_checkout_before_any_work(tmp_path):
    with _no_run("planner"):
        for path in (tmp_path, tmp_path / "nowhere"):
            line = refusal(bench_main, ["planner", "--against", str(path)])
            assert line.startswith("error: argument --against:") and f"'{path}'" in line and "not a checkout" in line, line


def test_against_alternates_the_checkouts_and_reports_medians_and_ratios(tmp_path):
    planner = _module("planner")
    other = tmp_path / "other"
    (other / "lanechange" / "bench").mkdir(parents=True)
    (other / "lanechange" / "bench" / "planner.py").write_text("")
    calls = []
    times = {"here": iter([10.0, 12.0, 11.0]), "other": iter([20.0, 21.0, 25.0])}

    def fake(root, args):
        side = "other" if root == other.resolve() else "here"
        calls.append(side)
        t = next(times[side])
        return {"infer_b1_ms": t, "train_b32_ms": 2 * t}

    parser = ArgumentParser(prog="x")
    planner.add_arguments(parser)
    args = parser.parse_args(["--against", str(other), "--rounds", "3", "--repeats", "2"])
    with mock.patch.object(planner, "_bench_in", side_effect=fake):
        out = planner.run(args)
    assert calls == ["here", "other", "other", "here", "here", "other"]
    # rounds: 10 / 20, 12 / 21, 11 / 25
    assert out["infer_b1_ms"] == {"this": 11.0, "other": 21.0, "ratio": round(11 / 21, 3), "round_ratio": 0.5}
    assert out["train_b32_ms"]["ratio"] == round(22 / 42, 3) and out["rounds"] == 3


def test_batches_take_a_comma_separated_list_and_refuse_a_bad_entry_naming_it():
    parser = ArgumentParser(prog="x")
    _module("planner").add_arguments(parser)
    assert parser.parse_args(["--batches", "1, 32,1024"]).batches == (1, 32, 1024)
    assert parser.parse_args([]).batches == (1,)
    with _no_run("planner"):
        for value, named in (("1,x", "'x'"), ("32,0", "got 0"), ("4,4", "batch size 4 is given twice"), ("", "''")):
            line = refusal(bench_main, ["planner", "--batches", value])
            assert line.startswith("error: argument --batches:") and named in line, line


def test_unknown_subcommands_and_options_are_one_line():
    assert "invalid choice: 'nowhere'" in refusal(bench_main, ["nowhere"])
    assert "required" in refusal(bench_main, [])
    with _no_run("env"):
        assert "unrecognized arguments: --bogus" in refusal(bench_main, ["env", "--bogus"])
        assert "argument --steps: expected one argument" in refusal(bench_main, ["env", "--steps"])


def test_the_entry_point_turns_an_error_inside_a_benchmark_into_one_line(tmp_path, monkeypatch):
    bad = tmp_path / "empty.pt"
    bad.write_bytes(b"")  # a file, so the parser lets it through; loading it fails
    monkeypatch.setattr(sys, "argv", ["lanechange.bench", "agent", "--checkpoint", str(bad), "--steps", "1"])
    monkeypatch.delitem(sys.modules, "lanechange.bench.__main__", raising=False)  # run it afresh as __main__
    err = io.StringIO()
    with redirect_stderr(err), pytest.raises(SystemExit) as exit_info:
        runpy.run_module("lanechange.bench", run_name="__main__")
    lines = err.getvalue().strip().splitlines()
    assert exit_info.value.code == 2 and len(lines) == 1 and str(bad) in lines[0], err.getvalue()


def test_a_shadow_acts_on_the_drivers_states_and_is_timed_beside_it():
    parser = ArgumentParser(prog="x")
    module = _module("agent")
    module.add_arguments(parser)
    args = parser.parse_args(["--steps", "3", "--seed", "5000", "--shadow", "difflane-track"])
    out = module.run(args)
    assert out["agent"] == "difflane"
    # difflane-track plans as difflane does (only the execution differs), so on difflane's states it decides the same
    assert out["shadow"] == "difflane-track" and out["steps"] == 3
    assert out["shadow_only_lane_change_steps"] == 0
    assert out["shadow_agreement_at_lane_changes"] in (None, 1.0)
    assert out["shadow_planner_ms"] > 0 and out["shadow_planner_ratio"] > 0
    assert out["shadow_agreement_within_1s"] in (None, 1.0)


def test_a_shadow_whose_beaten_starts_stop_runs_no_more_iterations_on_the_same_states():
    parser = ArgumentParser(prog="x")
    module = _module("agent")
    module.add_arguments(parser)
    out = module.run(parser.parse_args(["--steps", "4", "--seed", "5000", "--shadow", "difflane-stop-beaten"]))
    # each start runs as in difflane's solve of the same scene or stops earlier, so the batch does too
    assert out["shadow_planner_batch_iterations_mean"] <= out["planner_batch_iterations_mean"]
    assert out["planner_iterations_mean"] <= out["planner_batch_iterations_mean"]


def test_a_variant_drives_when_named():
    parser = ArgumentParser(prog="x")
    module = _module("agent")
    module.add_arguments(parser)
    twin = 'agents.difflane:DiffLaneAgent{"headway_s":0.25,"execute":"track"}'  # plans as difflane-headway does
    out = module.run(parser.parse_args(["--steps", "3", "--seed", "5000", "--agent", "difflane-headway", "--shadow", twin]))
    assert out["agent"] == "difflane-headway" and out["shadow"] == twin
    assert out["shadow_only_lane_change_steps"] == 0 and out["shadow_agreement_at_lane_changes"] in (None, 1.0)


def test_lane_change_runs_count_one_step_runs_and_the_shadows_onset_offset():
    from lanechange.bench.agent import lane_change_runs

    driver = [0, -1, 0, -1, -1, -1, 0, 1, 1, 0, 1]
    shadow = [0, 0, 0, 0, 0, -1, -1, 0, 0, 0, 0]
    episodes = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1]
    out = lane_change_runs(driver, shadow, episodes, window=2)
    # runs: step 1 (one step, missed), steps 3-5 (the shadow's left begins at 5: +2), steps 7-8 (no right
    # change nearby), step 10 (a new episode, one step, missed); the left at step 5 is 4 steps from step 1
    assert out == {
        "lane_change_runs": 4,
        "one_step_runs": 2,
        "shadow_misses_in_one_step_runs": 2,
        "shadow_onset_offset_median": 2,
        "runs_without_shadow_change_within_1s": 3,
    }
    # a run continued across an episode's end counts as two, and the shadow's change in the other episode
    # does not meet the second; an earlier shadow change gives a negative offset
    out = lane_change_runs([0, 1, 1, 0, 0, 1], [1, 0, 0, 0, 1, 0], [0, 0, 1, 1, 1, 1], window=1)
    assert out == {
        "lane_change_runs": 3,
        "one_step_runs": 3,
        "shadow_misses_in_one_step_runs": 3,
        "shadow_onset_offset_median": -1,
        "runs_without_shadow_change_within_1s": 1,
    }
    assert lane_change_runs([0, 0], [1, 1], [0, 0], window=3)["shadow_onset_offset_median"] is None


def test_episodes_side_by_side_are_timed_against_one_at_a_time_with_records_equal_up_to_rounding(capsys):
    assert bench_main(["episodes", "--episodes", "2", "--rounds", "2", "--scenario-config", '{"duration": 1.0}', "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes_differing"] <= 2 and out["largest_progress_difference_m"] < 1e-3  # a batch rounds otherwise
    assert out["steps_per_round"] == 20 and out["seeds"] == "5000..5001"
    assert out["ratio_side_by_side"] > 0 and out["one_at_a_time_ms_per_step"] > 0 and out["side_by_side_ms_per_step"] > 0
    assert "unknown agent 'nosuch'" in refusal(bench_main, ["episodes", "--agent", "nosuch"])


def test_the_episodes_profile_gives_each_part_its_share_of_a_side_by_side_run(capsys):
    short = ["--scenario-config", '{"duration": 0.5}']
    assert bench_main(["episodes", "--episodes", "2", "--rounds", "1", *short, "--profile", "--json"]) == 0
    profile = json.loads(capsys.readouterr().out)["profile"]
    parts = profile["parts"]
    assert set(parts) == {"predictions", "solves", "env_step", "scene_extraction", "plan_checks"}
    assert all(p["seconds"] > 0 and 0 < p["share"] < 1 for p in parts.values())  # difflane predicts, solves, steps, checks
    assert sum(p["share"] for p in parts.values()) <= 1.0  # parts that do not overlap, within the run
    assert parts["solves"]["share"] > parts["scene_extraction"]["share"]

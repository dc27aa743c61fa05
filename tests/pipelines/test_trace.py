"""lanechange.trace: one episode's steps, as the env and the agent saw them, and its refusals."""

import io
import json
import math
from contextlib import redirect_stdout

import numpy as np
import pytest
import torch
from cli_checks import refusal

from agents.base import PlanInfo
from lanechange import trace
from lanechange.harness import drive, drive_together, make_agent_env
from lanechange.planner import requests


def test_a_row_has_the_heads_proposal_the_executed_decision_and_the_solve():
    info = {"lane_index": 1, "speed": 20.0, "gap_m": 12.5, "crashed": False}
    plan = PlanInfo(decision_init=np.array([0.1, 0.3, 0.6]), alpha=-1, solver={"converged": False, "iterations": 10})
    row = trace.step_row(7, info, plan, proposed=1)
    assert row == {
        "step": 7,
        "lane": 1,
        "speed": 20.0,
        "gap": 12.5,
        "crashed": False,
        "proposed": 1,
        "start": 1,
        "p": 0.6,
        "alpha": -1,
        "converged": False,
        "iterations": 10,
    }
    assert set(trace.step_row(7, info, None)) == {"step", "lane", "speed", "gap", "crashed"}  # no plan, no plan columns


def test_the_heads_proposal_and_the_start_are_shown_apart_where_a_variant_replaced_the_start():
    # a held lane change (DiffLaneSettings.hold) starts the solve from the left lane's vertex while the head proposes keep
    plan = PlanInfo(decision_init=np.array([1.0, 0.0, 0.0]), alpha=-1, solver={"converged": True, "iterations": 4})
    row = trace.step_row(3, {"lane_index": 1}, plan, proposed=0)
    assert (row["proposed"], row["start"], row["p"]) == (0, -1, 1.0)


def test_a_difflane_trace_shows_the_proposal_its_solves_recorded():
    out = io.StringIO()
    with redirect_stdout(out):
        assert trace.main(["--agent", "difflane-teacher-single-start-hold", "--seed", "3", "--to-step", "3", "--json"]) == 0
    rows = [json.loads(line) for line in out.getvalue().splitlines()]
    agent, env = make_agent_env("difflane-teacher-single-start-hold", "mixed")
    for _ in zip(range(4), drive(agent, env, 3), strict=False):
        pass
    assert [r["proposed"] for r in rows] == [s.proposed for s in agent.solves[:3]]


def test_json_rows_are_the_episodes_own_steps_in_the_asked_range():
    out = io.StringIO()
    with redirect_stdout(out):
        assert trace.main(["--agent", "idm", "--seed", "3", "--from-step", "2", "--to-step", "4", "--json"]) == 0
    rows = [json.loads(line) for line in out.getvalue().splitlines()]
    agent, env = make_agent_env("idm", "mixed")
    infos = [info for _, info in zip(range(5), drive(agent, env, 3), strict=False)]
    assert [r["step"] for r in rows] == [2, 3, 4]
    assert [(r["speed"], r["gap"]) for r in rows] == [(infos[s]["speed"], infos[s]["gap_m"]) for s in (2, 3, 4)]


def test_the_table_has_a_header_and_one_line_per_step():
    out = io.StringIO()
    with redirect_stdout(out):
        assert trace.main(["--agent", "idm", "--seed", "3", "--to-step", "3"]) == 0
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("| step | lane | speed | gap |") and len(lines) == 2 + 3


def test_bad_arguments_are_one_line():
    assert "--to-step 2 is before --from-step 5" in refusal(trace.main, ["--from-step", "5", "--to-step", "2"])
    assert "unknown agent 'nope'" in refusal(trace.main, ["--agent", "nope"])
    assert "unknown scenario 'nope'" in refusal(trace.main, ["--agent", "idm", "--scenario", "nope"])
    assert "--beside holds the traced seed 3" in refusal(trace.main, ["--agent", "idm", "--seed", "3", "--beside", "4,3"])
    assert "must name each seed once, got '4,4'" in refusal(trace.main, ["--agent", "idm", "--beside", "4,4"])
    assert "must be comma-separated seeds" in refusal(trace.main, ["--agent", "idm", "--beside", "4,x"])


def test_an_episode_traced_beside_others_is_the_one_its_block_runs(monkeypatch):
    batches = []
    solve_requests = requests.solve_requests

    def counted(these):
        batches.append(len(these))
        return solve_requests(these)

    monkeypatch.setattr(requests, "solve_requests", counted)
    threads = torch.get_num_threads()
    out = io.StringIO()
    with redirect_stdout(out):
        argv = ["--agent", "difflane-single-start", "--scenario", "interactive", "--seed", "5000", "--beside", "5001,5002"]
        assert trace.main([*argv, "--to-step", "4", "--json"]) == 0
    rows = [json.loads(line) for line in out.getvalue().splitlines()]
    assert batches and max(batches) == 3  # the three episodes' solves in one batch
    try:
        torch.set_num_threads(1)  # as the trace ran
        pairs = [make_agent_env("difflane-single-start", "interactive") for _ in range(3)]
        block = drive_together([a for a, _ in pairs], [e for _, e in pairs], [5000, 5001, 5002])
        infos = [step[0] for _, step in zip(range(5), block, strict=False)]
    finally:
        torch.set_num_threads(threads)
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert [(r["speed"], r["gap"]) for r in rows] == [(infos[s]["speed"], infos[s]["gap_m"]) for s in (1, 2, 3, 4)]


def test_each_lane_starts_outcome_is_shown_where_the_agent_solved_one_per_lane():
    starts = {-1: {"cost": 455.6, "alpha": 0}, 0: {"cost": 373.6, "alpha": 0}, 1: {"cost": None, "alpha": 0}}
    plan = PlanInfo(decision_init=np.array([0.0, 1.0, 0.0]), alpha=0, solver={"converged": True, "iterations": 2, "starts": starts})
    row = trace.step_row(45, {"lane_index": 2}, plan, proposed=0)
    assert row["starts"] == starts
    # the left lane's start ended keeping the lane; the right lane's failed
    assert trace._cell(row["starts"]) == "-1: 455.6 > 0; +0: 373.6 > 0; +1: failed > 0"


def test_a_difflane_step_records_its_lane_starts_with_the_winner_among_them():
    agent, env = make_agent_env("difflane", "mixed")
    for _ in zip(range(3), drive(agent, env, 3), strict=False):
        pass
    solver = agent.plan_info.solver
    costs = [o["cost"] for o in solver["starts"].values()]
    assert 0 in solver["starts"] and min(costs) == pytest.approx(solver["cost"])


def test_a_plans_flags_and_overlaps_are_shown_in_their_columns():
    overlaps = [{"slot": 2, "step": 27, "offset": [-0.2, -2.4], "turned": 0.23, "speed": 0.0}]
    plan = PlanInfo(decision_init=np.array([0.0, 1.0, 0.0]), alpha=0, solver={"converged": False, "iterations": 20, "overlaps": overlaps})
    row = trace.step_row(4, {"lane_index": 0}, plan, proposed=0, flags=["overlap", "road edge"])
    assert row["flags"] == ["overlap", "road edge"] and row["overlaps"] == overlaps
    assert trace._cell(row["flags"]) == "overlap, road edge" and trace._cell([]) == "-"
    assert trace._cell(row["overlaps"]) == "n2 at 27: -0.2, -2.4 m, turned +0.23"
    assert "flags" not in trace.step_row(4, {"lane_index": 0}, plan, proposed=0)  # an agent that records no checks


def test_a_solve_records_plan_flags_by_the_checks_names():
    from agents.difflane import SolveRecord

    record = SolveRecord(lane=1, alpha_init=0, alpha=0, converged=True, compliant=True, failed=False)
    assert record.plan_flags() == []
    record = SolveRecord(
        1, 0, 0, True, True, False, plan_collision=True, plan_red_light=True, plan_red_light_out_of_reach=True, within_bounds=False
    )
    assert record.plan_flags() == ["overlap", "red line out of reach", "bounds"]  # an unreachable line is not also a plain one


def test_flagged_shows_only_the_steps_whose_plan_a_check_flags_with_each_overlap():
    # tuning seed 5021 of mixed: difflane's plan at step 3 overlaps a neighbour predicted turned beside it,
    # its next plans leave the road
    out = io.StringIO()
    with redirect_stdout(out):
        assert trace.main(["--agent", "difflane", "--seed", "5021", "--to-step", "5", "--flagged", "--json"]) == 0
    rows = [json.loads(line) for line in out.getvalue().splitlines()]
    assert rows and all(r["flags"] for r in rows) and any(r.get("overlaps") for r in rows)
    for r in rows:
        assert ("overlap" in r["flags"]) == bool(r.get("overlaps"))
        assert all(1 <= o["step"] <= 50 and -math.pi / 2 <= o["turned"] < math.pi / 2 for o in r.get("overlaps", []))
    out = io.StringIO()
    with redirect_stdout(out):
        assert trace.main(["--agent", "idm", "--seed", "3", "--to-step", "3", "--flagged"]) == 0
    assert len(out.getvalue().splitlines()) == 2  # no plan, nothing flagged: the header alone


def test_an_agent_with_a_fallback_shows_which_steps_executed_which_fallbacks_plan():
    plan = PlanInfo(decision_init=np.array([0.0, 1.0, 0.0]), alpha=0, solver={"converged": False, "iterations": 10})
    assert trace.step_row(4, {"lane_index": 0}, plan, proposed=0, fallback="braking")["fallback"] == "braking"
    assert "fallback" not in trace.step_row(4, {"lane_index": 0}, plan, proposed=0)
    candidates = {"penalty": 12, "braking 6": None, "braking 3": 31, "constrained": None}
    checked = PlanInfo(decision_init=np.array([0.0, 1.0, 0.0]), alpha=0, solver={"converged": False, "candidates": candidates})
    row = trace.step_row(4, {"lane_index": 0}, checked, proposed=0, fallback="braking")
    assert row["candidates"] == candidates and "candidates" not in trace.step_row(4, {"lane_index": 0}, plan, proposed=0)
    assert trace._cell(row["candidates"]) == "penalty: 12; braking 6: -; braking 3: 31; constrained: -"
    rows = {}
    for name in ("difflane-al", "difflane"):
        out = io.StringIO()
        with redirect_stdout(out):
            assert trace.main(["--agent", name, "--seed", "3", "--to-step", "2", "--json"]) == 0
        rows[name] = [json.loads(line) for line in out.getvalue().splitlines()]
    agent, env = make_agent_env("difflane-al", "mixed")
    for _ in zip(range(3), drive(agent, env, 3), strict=False):
        pass
    assert [r["fallback"] for r in rows["difflane-al"]] == [s.fallback_kind() for s in agent.solves[:2]]
    assert {r["fallback"] for r in rows["difflane-al"]} <= {"penalty", "braking", "none"}
    assert not any("fallback" in r for r in rows["difflane"])
    # the candidates' conflicts are shown exactly on the steps whose constrained solve did not converge
    fell_back = [s.penalty_fallback or s.braking_fallback or not s.converged for s in agent.solves[:2]]
    assert [("candidates" in r) for r in rows["difflane-al"]] == fell_back

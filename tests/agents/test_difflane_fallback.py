"""difflane-al-fallback: a plan whose constrained solve does not converge is the penalty hinges' plan."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from agents.difflane import DiffLaneAgent
from lanechange.planner.requests import plan_rows_where
from lanechange.scene import Scene, make_straight_scene


def _agent(**kwargs) -> DiffLaneAgent:
    return DiffLaneAgent(cv_prediction=True, **kwargs)  # constant-velocity predictions: the scenes decide the traffic


def _equal_plans(a, b) -> bool:
    return all(torch.equal(getattr(a, f), getattr(b, f)) for f in ("controls", "trajectory", "decisions", "final_cost", "converged"))


def test_a_plan_that_cannot_meet_its_constraints_is_the_penalty_plan_and_a_feasible_one_is_kept():
    # one lane, a stopped car 12 m ahead at 20 m/s: no braking within 6 m/s^2 stops short of it (33 m)
    blocked = make_straight_scene(20.0, neighbors=[(12.0, 0.0, 0.0)], lanes_available=(False, True, False))
    free = make_straight_scene(20.0, neighbors=[(60.0, 0.0, 20.0)])
    fallback = _agent(constraints="augmented-lagrangian", fallback="penalty")
    constrained = _agent(constraints="augmented-lagrangian")
    penalty = _agent()
    for scene, falls_back in ((blocked, True), (free, False)):
        got = fallback.plan(scene)[0]
        al = constrained.plan(scene)[0]
        assert bool(fallback.fell_back[0]) is falls_back and bool(al.converged[0]) is not falls_back
        assert _equal_plans(got, penalty.plan(scene)[0] if falls_back else al)


def test_only_the_unconverged_rows_of_a_batch_are_replaced():
    scenes = Scene.stack(
        [
            make_straight_scene(20.0, neighbors=[(60.0, 0.0, 20.0)]),
            make_straight_scene(20.0, neighbors=[(12.0, 0.0, 0.0)], lanes_available=(False, True, False)),
        ]
    )
    agent = _agent(constraints="augmented-lagrangian", fallback="penalty")
    got = agent.plan(scenes)[0]
    assert agent.fell_back.tolist() == [False, True]
    al, pen = _agent(constraints="augmented-lagrangian").plan(scenes)[0], _agent().plan(scenes)[0]
    assert torch.equal(got.controls[0], al.controls[0]) and torch.equal(got.controls[1], pen.controls[1])


def test_rows_are_picked_whole_with_their_costs_and_optional_fields():
    agent = _agent()
    a = agent.plan(make_straight_scene(20.0))[0]
    b = dataclasses.replace(a, controls=a.controls + 1, cost_terms={k: v + 1 for k, v in a.cost_terms.items()}, start_costs=None)
    both = plan_rows_where(torch.tensor([True]), a, b)
    assert torch.equal(both.controls, a.controls) and all(torch.equal(both.cost_terms[k], a.cost_terms[k]) for k in a.cost_terms)
    assert both.start_costs is None  # only b's optional field where b has none
    assert torch.equal(plan_rows_where(torch.tensor([False]), a, b).controls, b.controls)


def test_a_fallback_without_constraints_or_of_an_unknown_kind_is_refused():
    with pytest.raises(ValueError, match="needs constraints='augmented-lagrangian'"):
        _agent(fallback="penalty")
    with pytest.raises(ValueError, match="fallback must be one of"):
        _agent(constraints="augmented-lagrangian", fallback="brake")


def test_the_fallbacks_share_is_recorded_by_the_agents_with_one():
    from agents.difflane import SolveRecord

    records = [SolveRecord(1, 0, 0, True, True, False, penalty_fallback=flag) for flag in (True, False, False, False)]
    with_fallback, without = _agent(constraints="augmented-lagrangian", fallback="penalty"), _agent(constraints="augmented-lagrangian")
    with_fallback.solves = without.solves = records
    assert with_fallback.episode_metrics()["penalty_fallback_rate"] == 0.25
    assert "penalty_fallback_rate" not in without.episode_metrics()

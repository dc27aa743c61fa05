"""The fallback plans (lanechange.fallback_plans) and difflane's fallback="checked"."""

from __future__ import annotations

import math

import pytest
import torch

from agents.difflane import DiffLaneAgent, SolveRecord
from lanechange.dynamics import DT, rollout
from lanechange.fallback_plans import IMMINENT_S, braking_controls, braking_plan, latest_conflict
from lanechange.plan_checks import first_conflict_step, overlap_details
from lanechange.planner import ControlBounds, within_bounds
from lanechange.scene import constant_velocity_prediction, make_straight_scene

T = 50


def _agent(**kwargs) -> DiffLaneAgent:
    return DiffLaneAgent(cv_prediction=True, **kwargs)  # constant-velocity predictions: the scenes decide the traffic


def test_braking_stops_within_the_bounds_without_reversing_and_steers_back_to_the_lane_centre():
    scene = make_straight_scene(20.0, ego_lateral_offset=1.0)  # the lane's centre is 1 m to the ego's right
    bounds = ControlBounds().at(0.05)
    for deceleration in (3.0, 6.0):
        u = braking_controls(scene, deceleration, bounds, T)
        assert bool(within_bounds(u, bounds)[0])
        v = rollout(scene.ego_state, u)[0, :, 3]
        assert bool((v >= 0).all()) and bool((v[1:] <= v[:-1] + 1e-6).all())
        assert float(v[9]) == pytest.approx(20.0 - deceleration, abs=1e-4)  # 1 s of braking
    gentle = rollout(scene.ego_state, braking_controls(scene, 3.0, bounds, T))[0]
    assert abs(float(gentle[-1, 1]) + 1.0) < 0.3 and float(gentle[-1, 3]) > 0  # back at the centre, still moving
    hard = rollout(scene.ego_state, braking_controls(scene, 6.0, bounds, T))[0]
    assert float(hard[-1, 3]) < 1e-4 and abs(float(hard[-1, 1]) + 1.0) < 0.5  # stopped, nearer the centre than it began


def test_braking_harder_than_the_bound_brakes_at_the_bound_and_a_deceleration_must_be_positive():
    scene = make_straight_scene(20.0)
    bounds = ControlBounds(acceleration=(-4.0, 2.0))
    assert float(braking_controls(scene, 10.0, bounds, T)[0, 0, 0]) == pytest.approx(-4.0)
    for bad in (0.0, -3.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="deceleration must be"):
            braking_controls(scene, bad, bounds, T)


def test_the_first_conflict_step_is_the_first_overlap_and_a_clearance_finds_it_sooner():
    scene = make_straight_scene(5.0, neighbors=[(15.0, 0.0, 0.0)], lanes_available=(False, True, False))
    pred = constant_velocity_prediction(scene)
    cruise = rollout(scene.ego_state, torch.zeros(1, T, 2))  # 0.5 m a step into a stopped car 10 m ahead
    first = overlap_details(scene, cruise, pred)[0][0]["step"] - 1
    assert int(first_conflict_step(scene, cruise, pred)[0]) == first
    assert int(first_conflict_step(scene, cruise, pred, clearance=0.5)[0]) < first
    free = make_straight_scene(20.0)
    assert int(first_conflict_step(free, cruise, constant_velocity_prediction(free))[0]) == T


def test_the_candidate_that_conflicts_latest_is_picked_a_tie_goes_to_the_earlier_and_late_conflicts_do_not_count():
    scene = make_straight_scene(20.0, neighbors=[(30.0, 0.0, 0.0)], lanes_available=(False, True, False))
    pred = constant_velocity_prediction(scene)
    solved = _agent().plan(scene)[0]
    cruise = braking_plan(scene, 1e-3, ControlBounds(), solved)  # barely braking: runs into the stopped car
    hard = braking_plan(scene, 6.0, ControlBounds(), solved)
    picked_plan, picked, steps = latest_conflict(scene, pred, [cruise, hard])
    assert steps[:, 0].tolist() == [int(first_conflict_step(scene, c.trajectory, pred, 0.5)[0]) for c in (cruise, hard)]
    assert int(picked[0]) == 1 and torch.equal(picked_plan.controls, hard.controls)
    assert int(latest_conflict(scene, pred, [hard, hard])[1][0]) == 0
    # a stopped car 60 m ahead: cruising meets it after 2.7 s, later than IMMINENT_S, so the first candidate is kept
    far = make_straight_scene(20.0, neighbors=[(60.0, 0.0, 0.0)], lanes_available=(False, True, False))
    far_pred = constant_velocity_prediction(far)
    far_cruise, far_hard = (braking_plan(far, d, ControlBounds(), solved) for d in (1e-3, 6.0))
    assert IMMINENT_S / DT < int(first_conflict_step(far, far_cruise.trajectory, far_pred)[0]) < T
    assert int(latest_conflict(far, far_pred, [far_cruise, far_hard])[1][0]) == 0
    assert int(hard.alpha_star[0]) == 0 and not bool(hard.converged[0]) and math.isnan(float(hard.final_cost[0]))


def test_ranked_candidates_without_an_imminent_conflict_are_ranked_by_their_first_conflict_over_the_horizon():
    # a stopped car 60 m ahead: cruising meets it after 2.7 s (no imminent conflict), braking hard never does
    far = make_straight_scene(20.0, neighbors=[(60.0, 0.0, 0.0)], lanes_available=(False, True, False))
    pred = constant_velocity_prediction(far)
    solved = _agent().plan(far)[0]
    cruise, hard = (braking_plan(far, d, ControlBounds(), solved) for d in (1e-3, 6.0))
    assert int(latest_conflict(far, pred, [cruise, hard])[1][0]) == 0  # unranked: no imminent conflict, a tie
    assert int(latest_conflict(far, pred, [cruise, hard], ranked=(0, 1))[1][0]) == 1  # the later conflict (none) wins
    assert int(latest_conflict(far, pred, [hard, cruise], ranked=(0, 1))[1][0]) == 0
    assert int(latest_conflict(far, pred, [cruise, cruise, hard], ranked=(0, 1))[1][0]) == 0  # the third is not ranked
    # an imminent conflict still decides first: a stopped car 30 m ahead, cruising meets it within IMMINENT_S
    near = make_straight_scene(20.0, neighbors=[(30.0, 0.0, 0.0)], lanes_available=(False, True, False))
    near_pred = constant_velocity_prediction(near)
    near_cruise, near_hard = (braking_plan(near, d, ControlBounds(), solved) for d in (1e-3, 6.0))
    assert int(latest_conflict(near, near_pred, [near_cruise, near_hard, near_cruise], ranked=(0, 2))[1][0]) == 1
    # tied imminent conflicts go to the earlier candidate, ranked or not
    assert int(latest_conflict(near, near_pred, [near_hard, near_hard], ranked=(1,))[1][0]) == 0


def test_a_checked_fallback_brakes_where_every_plan_runs_into_a_stopped_car_and_is_counted():
    # one lane, a stopped car 12 m ahead at 20 m/s: no braking within 6 m/s^2 stops short of it (33 m)
    blocked = make_straight_scene(20.0, neighbors=[(12.0, 0.0, 0.0)], lanes_available=(False, True, False))
    free = make_straight_scene(20.0, neighbors=[(60.0, 0.0, 20.0)])
    agent = _agent(constraints="augmented-lagrangian", fallback="checked")
    plan = agent.plan(blocked)[0]
    assert bool(agent.fell_back[0]) and bool(agent.braked[0])
    assert float(plan.controls[0, 0, 0]) == pytest.approx(-6.0)  # the hardest braking meets the car latest
    conflicts = agent.candidate_conflicts[0]  # each candidate's first conflicting planned step, 1-based
    assert list(conflicts) == ["penalty", "braking 6", "braking 3", "constrained"]
    assert conflicts["braking 6"] == max(conflicts.values()) > conflicts["penalty"] >= 1
    agent.plan(free)
    assert not bool(agent.fell_back[0]) and not bool(agent.braked[0]) and agent.candidate_conflicts == [None]
    records = [SolveRecord(1, 0, 0, False, True, False, braking_fallback=True), SolveRecord(1, 0, 0, True, True, False)]
    agent.solves = records
    assert agent.episode_metrics()["braking_fallback_rate"] == 0.5
    assert [r.fallback_kind() for r in records] == ["braking", "none"]
    penalty = _agent(constraints="augmented-lagrangian", fallback="penalty")
    penalty.solves = records
    assert "braking_fallback_rate" not in penalty.episode_metrics()


def test_where_the_choice_picks_the_unconverged_constrained_plan_it_is_executed_and_counted_as_no_fallback(monkeypatch):
    import lanechange.fallback_plans as fallback_plans

    blocked = make_straight_scene(20.0, neighbors=[(12.0, 0.0, 0.0)], lanes_available=(False, True, False))
    constrained = _agent(constraints="augmented-lagrangian", fallback="none").plan(blocked)[0]
    assert not bool(constrained.converged[0])
    seen = []

    def pick_the_last(scene, predictions, candidates, ranked=()):
        seen.append((len(candidates), tuple(ranked)))
        B, T = scene.batch_size, candidates[0].trajectory.shape[1]
        return candidates[-1], torch.full((B,), len(candidates) - 1), torch.full((len(candidates), B), T)

    monkeypatch.setattr(fallback_plans, "latest_conflict", pick_the_last)
    agent = _agent(constraints="augmented-lagrangian", fallback="checked")
    plan = agent.plan(blocked)[0]
    assert seen == [(4, (0, 3))]  # the penalty plan, two brakings and the constrained plan, the first and last ranked
    assert torch.equal(plan.controls, constrained.controls)
    assert not bool(agent.fell_back[0]) and not bool(agent.braked[0])
    assert agent.candidate_conflicts == [{"penalty": None, "braking 6": None, "braking 3": None, "constrained": None}]

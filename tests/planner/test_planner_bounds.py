"""Control bounds by construction: every planned control lies within ControlBounds, in inference and
in training, with the gradient intact and the unbounded solution kept where no bound is active."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from planner_scenes import random_b_init, random_batch

from lanechange.errors import PlannerInputError
from lanechange.planner import (
    ControlBounds,
    PlannerWeights,
    SolverSettings,
    bound_violation,
    solve,
    solve_lane_starts,
    within_bounds,
)
from lanechange.planner.bounds import control_extremes, feasible_controls, hold_at_bounds
from lanechange.scene import constant_velocity_prediction, make_straight_scene

T = 50
BOUNDS = ControlBounds()
UNBOUNDED = SolverSettings.inference(bounds=None)


def _violations(u: torch.Tensor, bounds: ControlBounds = BOUNDS) -> int:
    return int((~within_bounds(u, bounds)).sum())


# ---------------------------------------------------------------------- the bounds themselves
def test_defaults_are_the_envs_ranges_and_a_field_of_the_solver_settings():
    from envs.config import COMMON_DEFAULTS

    assert BOUNDS == ControlBounds.from_env_config(COMMON_DEFAULTS)
    assert BOUNDS.acceleration == (-6.0, 4.0) and BOUNDS.steering == (-0.5, 0.5) and BOUNDS.steering_rate == 0.1
    assert SolverSettings.inference().bounds == BOUNDS and SolverSettings.train().bounds == BOUNDS


def test_env_steering_range_is_mirrored_into_the_planner_frame():
    # highway-env's positive steering turns right, the planner's left
    b = ControlBounds.from_env_config({"acceleration_range": [-3, 2], "steering_range": [-0.2, 0.4]}, steering_rate=0.05)
    assert b == ControlBounds(acceleration=(-3.0, 2.0), steering=(-0.4, 0.2), steering_rate=0.05)


@pytest.mark.parametrize(
    "bad, names",
    [
        (ControlBounds(acceleration=(1.0, -1.0)), "bounds.acceleration"),
        (ControlBounds(steering=(0.0, float("nan"))), "bounds.steering"),
        (ControlBounds(steering_rate=0.0), "bounds.steering_rate"),
        (ControlBounds(steering_now=0.7), "bounds.steering_now"),
        (ControlBounds(steering_now=float("nan")), "bounds.steering_now"),
    ],
)
def test_bad_bounds_are_refused_naming_the_field(bad, names):
    with pytest.raises(PlannerInputError, match=names):
        SolverSettings.inference(bounds=bad).validated()


def test_violation_measures_each_bound():
    u = torch.zeros(4, 3, 2)
    u[0, 1, 0] = 4.5  # acceleration 0.5 above
    u[1, 2, 1] = -0.7  # steering 0.2 below (and a rate of 0.7)
    u[2, :, 1] = torch.tensor([0.0, 0.15, 0.2])  # rate 0.15: 0.05 above
    v = bound_violation(u, BOUNDS)
    assert v.tolist() == pytest.approx([0.5, 0.6, 0.05, 0.0])
    assert within_bounds(u, BOUNDS).tolist() == [False, False, False, True]
    assert not bool(within_bounds(torch.full((1, 3, 2), float("nan")), BOUNDS)[0])


def test_feasible_controls_is_the_identity_inside_and_maps_into_the_bounds():
    inside = torch.tensor([[[1.0, 0.05], [-2.0, 0.1], [3.9, 0.0]]])
    assert feasible_controls(inside, BOUNDS) is inside
    g = torch.Generator().manual_seed(0)
    u = torch.randn(50, T, 2, generator=g) * torch.tensor([10.0, 0.8])
    f = feasible_controls(u, BOUNDS)
    assert bool(within_bounds(f, BOUNDS).all())
    # a steering already within range and rate is kept; a step that jumps is limited to the rate
    steer = torch.tensor([[[0.0, 0.0], [0.0, 0.4], [0.0, 0.4]]])
    assert feasible_controls(steer, BOUNDS)[0, :, 1].tolist() == pytest.approx([0.0, 0.1, 0.2])


@pytest.mark.parametrize("steering_now", [None, 0.2, -0.5])
def test_feasible_controls_returns_its_input_exactly_where_within_bounds_holds_with_no_tolerance(steering_now):
    # controls on the bounds, one float step beyond them, and non-finite ones
    bounds = BOUNDS.at(steering_now)
    g = torch.Generator().manual_seed(0)
    edge = torch.tensor([-6.0, 4.0, -0.5, 0.5, 0.1, -0.1, 0.3, 0.2 if steering_now is None else steering_now])
    beyond = torch.cat((torch.nextafter(edge, edge + 1), torch.nextafter(edge, edge - 1)))
    cases = []
    for i in range(300):
        u = torch.zeros(1, 6, 2)
        u[0, :, 0] = torch.cat((edge, beyond))[torch.randint(0, 24, (6,), generator=g)]
        delta = (torch.randint(-1, 2, (6,), generator=g) * 0.1).cumsum(0) + (0.0 if steering_now is None else steering_now)
        u[0, :, 1] = delta.clamp(-0.5, 0.5)
        if i % 3 == 1:
            j = int(torch.randint(0, 6, (1,), generator=g))
            u[0, j, 1] = torch.nextafter(u[0, j, 1], torch.tensor(float(i % 2) * 2 - 1))
        if i % 50 == 7:
            u[0, 3, i % 2] = float("nan") if i % 100 == 7 else float("inf")
        cases.append(u)
    agree = [(feasible_controls(u, bounds) is u) == bool(within_bounds(u, bounds, tol=0.0).all()) for u in cases]
    kept = sum(feasible_controls(u, bounds) is u for u in cases)
    assert all(agree)
    assert 0 < kept < len(cases)  # both outcomes occur


def test_the_steering_in_effect_bounds_the_first_planned_one():
    now = BOUNDS.at(0.3)
    assert now.steering_now == 0.3 and BOUNDS.at(0.9).steering_now == 0.5  # clamped into the range
    u = torch.zeros(2, 3, 2)
    u[1, :, 1] = 0.25
    assert bound_violation(u, now).tolist() == pytest.approx([0.2, 0.0])  # 0 is 0.3 from the steering now
    assert bound_violation(u, BOUNDS).tolist() == [0.0, 0.0]  # without it the first step is free
    # the first steering is mapped to within the rate of the steering now, the rest follow at the rate
    assert feasible_controls(u, now)[0, :, 1].tolist() == pytest.approx([0.2, 0.1, 0.0])
    # held where it sits at its narrowed bound and the gradient pushes outward
    A = torch.eye(6)[None] * 2
    g = torch.tensor([[0.0, 1.0, 0.0, 0.0, 0.0, 0.0]])  # pushes delta(0) down, out of [0.2, 0.4]
    at_edge = feasible_controls(u, now)[:1]  # delta(0) at 0.2, the low end of its narrowed range
    assert hold_at_bounds(A, g, at_edge, now)[1][0, 1].item() == 0.0
    assert hold_at_bounds(A, g, at_edge, BOUNDS)[0] is A  # within the plain range: nothing held
    assert "steering_now" not in SolverSettings.inference(bounds=now).record()["bounds"]  # a state, not a setting


@pytest.mark.parametrize("steering_now", [0.45, -0.3])
def test_a_solve_from_a_steering_in_effect_starts_within_its_rate(steering_now):
    # a straight road wants steering 0: the plan unwinds the steering now at no more than the rate
    scene = make_straight_scene(20.0)
    bounds = BOUNDS.at(steering_now)
    settings = SolverSettings.inference(bounds=bounds)
    res = solve(scene, constant_velocity_prediction(scene), torch.zeros(1, T, 2), torch.tensor([[0.0, 1.0, 0.0]]), settings=settings)
    delta = res.controls[0, :, 1]
    assert bool(within_bounds(res.controls, bounds)[0])
    assert abs(delta[0].item() - steering_now) <= 0.1 + 1e-6 and abs(delta[0].item()) >= abs(steering_now) - 0.1 - 1e-6


def test_held_variables_are_those_at_a_bound_pushed_outward():
    u = torch.tensor([[[4.0, 0.0], [-6.0, 0.5]]])  # a at its top, then a at its bottom and delta at its top
    g = torch.tensor([[-1.0, 1.0, -1.0, 1.0]])  # pushes a(0) up (outward), a(1) up (inward), delta(1) down (inward)
    A = (torch.eye(4) * 2 + 0.1)[None]
    A2, g2 = hold_at_bounds(A, g, u, BOUNDS)
    assert g2[0].tolist() == [0.0, 1.0, -1.0, 1.0]
    assert A2[0, 0].tolist() == [1.0, 0.0, 0.0, 0.0] and A2[0, :, 0].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert torch.equal(A2[0, 1:, 1:], A[0, 1:, 1:])
    assert hold_at_bounds(A, -g, u * 0, BOUNDS)[0] is A  # nothing at a bound: unchanged


# ---------------------------------------------------------------------- the solver within the bounds
@pytest.mark.slow
def test_bounds_hold_on_the_200_random_scenes_of_the_compliance_test():
    # (the compliance test itself asserts the bounds on its bounded solve, in the fast suite)
    scenes = random_batch(200, seed=1)
    args = (scenes, constant_velocity_prediction(scenes), torch.zeros(200, T, 2), random_b_init(scenes, 1))
    res = solve(*args)
    assert _violations(res.controls) == 0 and not bool(res.failed.any())
    assert _violations(solve(*args, mode="train").controls) == 0
    assert _violations(solve(*args, settings=UNBOUNDED).controls) > 100  # the unbounded plans leave them


def test_lane_starts_and_other_bounds_hold_too():
    scenes = random_batch(8, seed=4)
    narrow = ControlBounds(acceleration=(-2.0, 1.0), steering=(-0.05, 0.1), steering_rate=0.01)
    pred, u0, b0 = constant_velocity_prediction(scenes), torch.zeros(8, T, 2), random_b_init(scenes, 4)
    res = solve_lane_starts(scenes, pred, u0, b0, settings=SolverSettings.inference(bounds=narrow))
    assert _violations(res.controls, narrow) == 0
    assert control_extremes(res.controls)["max_abs_accel_planned"] == pytest.approx(2.0)


def test_bounds_hold_in_training_mode_and_the_gradient_reaches_every_input():
    scenes = random_batch(8, seed=2)
    g = torch.Generator().manual_seed(2)
    pred = constant_velocity_prediction(scenes).requires_grad_()
    u0 = (torch.randn(8, T, 2, generator=g) * torch.tensor([6.0, 0.3])).requires_grad_()  # starts partly outside
    b0 = random_b_init(scenes, 2).requires_grad_()
    w = PlannerWeights()
    assert _violations(u0.detach()) > 0
    res = solve(scenes, pred, u0, b0, w, mode="train")
    assert _violations(res.controls.detach()) == 0
    loss = res.trajectory[..., :2].square().mean() + res.controls.square().mean() + res.decisions[..., 0].mean()
    loss.backward()
    for grad in (u0.grad, pred.grad, b0.grad, w.log_soft.grad):
        assert grad is not None and bool(torch.isfinite(grad).all()) and grad.abs().sum() > 0


@pytest.mark.parametrize(
    "scene, beyond",
    [
        (make_straight_scene(30.0, stop_line_x=0.01, signal_red=True), True),  # a red stop line 0.01 m ahead at 30 m/s
        (make_straight_scene(25.0, neighbors=[(12.0, 0.0, 0.3)]), True),  # a very slow leader close ahead
        (make_straight_scene(2.0, neighbors=[(9.0, 0.0, 0.0), (0.0, 4.0, 30.0)], lanes_available=(True, True, False)), False),
    ],
)
def test_edge_scenes_stay_within_the_bounds(scene, beyond):
    pred = constant_velocity_prediction(scene)
    u0, b0 = torch.zeros(1, T, 2), torch.tensor([[0.2, 0.6, 0.2]])
    unbounded = solve(scene, pred, u0, b0, settings=UNBOUNDED)
    for res in (solve(scene, pred, u0, b0), solve_lane_starts(scene, pred, u0, b0), solve(scene, pred, u0, b0, mode="train")):
        assert _violations(res.controls.detach()) == 0 and bool(torch.isfinite(res.final_cost).all())
    assert _violations(unbounded.controls) == int(beyond)  # the first two ask for more than the bounds allow


@settings(max_examples=10, deadline=None)
@given(
    speed=st.floats(0.0, 35.0),
    gap=st.floats(6.0, 80.0),
    lead_speed=st.floats(0.0, 35.0),
    stop=st.one_of(st.none(), st.floats(0.01, 60.0)),
    a_lo=st.floats(-8.0, -1.0),
    a_hi=st.floats(0.5, 5.0),
    steer=st.floats(0.05, 0.6),
    rate=st.floats(0.005, 0.3),
    init_scale=st.floats(0.0, 10.0),
    seed=st.integers(0, 2**16),
)
def test_hypothesis_scenes_and_bounds(speed, gap, lead_speed, stop, a_lo, a_hi, steer, rate, init_scale, seed):
    scene = make_straight_scene(speed, neighbors=[(gap, 0.0, lead_speed)], stop_line_x=stop, signal_red=stop is not None)
    bounds = ControlBounds(acceleration=(a_lo, a_hi), steering=(-steer, steer), steering_rate=rate)
    g = torch.Generator().manual_seed(seed)
    u0 = torch.randn(1, T, 2, generator=g) * init_scale * torch.tensor([1.0, 0.1])
    pred, b0 = constant_velocity_prediction(scene), torch.tensor([[0.3, 0.4, 0.3]])
    for mode in ("infer", "train"):
        s = SolverSettings.inference(bounds=bounds) if mode == "infer" else SolverSettings.train(bounds=bounds)
        res = solve(scene, pred, u0, b0, settings=s)
        assert _violations(res.controls.detach(), bounds) == 0 and not bool(res.failed.any())


@pytest.mark.parametrize("neighbors, speed", [([(30.0, 0.0, 19.0)], 20.0), ([], 24.0), ([(25.0, 0.0, 21.0), (-20.0, 4.0, 22.0)], 22.0)])
def test_where_no_bound_is_active_the_solution_is_the_unbounded_one(neighbors, speed):
    scene = make_straight_scene(speed, neighbors=neighbors)
    pred, u0, b0 = constant_velocity_prediction(scene), torch.zeros(1, T, 2), torch.tensor([[0.2, 0.6, 0.2]])
    free = solve(scene, pred, u0, b0, settings=UNBOUNDED)
    assert _violations(free.controls) == 0
    bounded = solve(scene, pred, u0, b0)
    assert torch.equal(bounded.controls, free.controls) and torch.equal(bounded.final_cost, free.final_cost)
    assert torch.equal(bounded.decisions, free.decisions)
    # training mode: the same values and the same gradient
    grads = []
    for s in (SolverSettings.train(), SolverSettings.train(bounds=None)):
        u = u0.clone().requires_grad_()
        res = solve(scene, pred, u, b0, settings=s)
        (res.trajectory[..., :2].square().mean() + res.final_cost.sum()).backward()
        grads.append((res.controls.detach(), u.grad))
    assert torch.equal(grads[0][0], grads[1][0]) and torch.equal(grads[0][1], grads[1][1])


def test_settings_record_carries_the_bounds():
    rec = SolverSettings.inference(bounds=dataclasses.replace(BOUNDS, steering_rate=0.2)).record()
    assert rec["bounds"] == {"acceleration": [-6.0, 4.0], "steering": [-0.5, 0.5], "steering_rate": 0.2}  # JSON-ready
    assert json.loads(json.dumps(rec)) == rec
    assert SolverSettings.inference(bounds=None).record()["bounds"] is None

"""Hard constraints by augmented Lagrangian (SolverSettings.constraints) and the red-light term's stop line at or under the ego."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from planner_scenes import random_b_init, random_batch

from lanechange.planner import (
    ControlBounds,
    PlannerContext,
    PlannerGeometry,
    PlannerInputError,
    PlannerWeights,
    SolverSettings,
    solve,
    solve_lane_starts,
)
from lanechange.planner import augmented_lagrangian as al
from lanechange.planner.objective import geometry_of, sqrt_weights, step_constants
from lanechange.scene import Scene, constant_velocity_prediction, make_straight_scene

T = 50
AL = SolverSettings.inference(beta=1.0, constraints="augmented-lagrangian")
PENALTY = SolverSettings.inference(beta=1.0)
TOL = AL.al_tol - AL.al_margin + 1e-3  # a feasible plan keeps c <= 0


def _cut_in_from_the_right() -> tuple[Scene, torch.Tensor]:
    """The ego in the leftmost lane, a vehicle 5 m ahead in the right lane predicted to move into it:
    braking lets it in; dodging it leaves the road. (From alongside, no plan within the control
    bounds clears it.)"""
    scene = make_straight_scene(20.0, neighbors=[(5.0, -4.0, 20.0)], lanes_available=(False, True, True))
    pred = constant_velocity_prediction(scene)
    pred[0, 0, :, 1] = torch.clamp(-4.0 + torch.arange(1, T + 1) * 0.25, max=-1.0)
    return scene, pred


SCENES = {
    # a slow leader 12 m ahead, the left lane free, the hinge's weight lowered to 100: the soft plan clips the
    # leader's ellipse (at the default 200 it clips it by 0.09 m within the control bounds)
    "slow leader": (lambda: _with_cv(make_straight_scene(20.0, neighbors=[(12, 0, 8), (-10, 4, 20)])), {"collision": 100.0}),
    # a red light 40 m ahead at 15 m/s, the hinge's weight lowered to 1: the soft plan runs past the target
    # (nearer lines are infeasible within the control bounds: the constraint asks for a stop at 4 m/s^2)
    "red light": (lambda: _with_cv(make_straight_scene(15.0, stop_line_x=40.0, signal_red=True)), {"red_light": 1.0}),
    # a cut-in near the road edge: the soft plan clips the cutting vehicle's ellipse
    "cut-in at the road edge": (_cut_in_from_the_right, {}),
}


def _with_cv(scene: Scene) -> tuple[Scene, torch.Tensor]:
    return scene, constant_velocity_prediction(scene)


def _solve(scene, pred, weights, settings):
    return solve_lane_starts(scene, pred, torch.zeros(1, T, 2), torch.tensor([[0.1, 0.8, 0.1]]), weights, settings=settings)


def _constraints(scene, pred, weights, trajectory) -> dict[str, float]:
    ctx = PlannerContext.from_scene(scene, pred)
    sc = step_constants(ctx, sqrt_weights(weights, ctx.dtype), geometry_of(weights))
    return {k: float(v.max()) for k, v in al.constraint_values(trajectory, sc).items()}


@pytest.mark.parametrize("name", list(SCENES))
def test_al_satisfies_every_constraint_where_the_penalty_violates_one(name):
    make, hard = SCENES[name]
    scene, pred = make()
    weights = PlannerWeights(learnable=False, hard=hard)
    soft = _constraints(scene, pred, weights, _solve(scene, pred, weights, PENALTY).trajectory)
    hard_res = _solve(scene, pred, weights, AL)
    strict = _constraints(scene, pred, weights, hard_res.trajectory)
    assert max(soft.values()) > 0.1, soft  # the soft hinge trades a violation for progress
    assert all(v <= TOL for v in strict.values()), strict
    assert not bool(hard_res.failed[0])


def test_al_red_light_stops_before_the_line_at_15_mps():
    # 40 m: the nearest line the constraint can hold from the first step within the control bounds
    scene, pred = _with_cv(make_straight_scene(15.0, stop_line_x=40.0, signal_red=True))
    res = _solve(scene, pred, PlannerWeights(learnable=False), AL)
    front = res.trajectory[0, :, 0] + 2.5
    v = res.trajectory[0, :, 3]
    assert (front + v.clamp_min(0) ** 2 / 8 <= 40.0 - 1.0 + TOL).all()  # braking at 4 m/s^2 stops before line - margin
    assert v[-1].item() < 8.0  # and it is braking to that stop


def test_al_training_mode_is_differentiable():
    scene = Scene.stack(
        [make_straight_scene(20.0, neighbors=[(12, 0, 8), (-10, 4, 20)]), make_straight_scene(15.0, stop_line_x=30.0, signal_red=True)]
    )
    pred = constant_velocity_prediction(scene).requires_grad_()
    u0 = torch.zeros(2, T, 2, requires_grad=True)
    weights = PlannerWeights()
    settings = SolverSettings.train(constraints="augmented-lagrangian", al_outer_iterations=2, al_inner_iterations=2)
    res = solve(scene, pred, u0, torch.tensor([[0.1, 0.8, 0.1]] * 2), weights, settings=settings)
    assert res.iterations.tolist() == [4, 4]  # every round runs in training
    loss = res.trajectory[..., :2].pow(2).mean() + res.controls.pow(2).mean()
    grads = torch.autograd.grad(loss, (pred, u0, weights.log_soft))
    for g in grads:
        assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_penalty_is_the_default_and_never_touches_the_al_rows(monkeypatch):
    assert SolverSettings().constraints == "penalty" and SolverSettings.train().constraints == "penalty"
    scenes = random_batch(12, seed=5)
    pred = constant_velocity_prediction(scenes)
    b0 = random_b_init(scenes, 5)
    u0 = torch.zeros(12, T, 2)
    default = solve(scenes, pred, u0, b0)

    def refuse(*args, **kwargs):
        raise AssertionError("the augmented-Lagrangian rows ran in the penalty mode")

    for module in ("collision", "red_light", "road_edge"):
        monkeypatch.setattr(f"lanechange.planner.terms.{module}.al_residual", refuse)
    again = solve(scenes, pred, u0, b0, settings=SolverSettings.inference(constraints="penalty"))
    for field in ("controls", "decisions", "final_cost", "iterations", "converged"):
        assert torch.equal(getattr(default, field), getattr(again, field)), field


@pytest.mark.parametrize("lane_only", [None, True])
def test_al_residual_is_the_shifted_hinge_and_its_jacobian_matches_autograd(lane_only):
    # lane_only: the stop line holds the current lane only; the states' y run across its left edge
    scene = make_straight_scene(
        18.0,
        neighbors=[(9, 0.5, 12), (6, 3.5, 18)],
        stop_line_x=25,
        signal_red=True,
        lanes_available=(True, True, False),
        stop_line_lane_only=lane_only,
    )
    scene = scene.to(dtype=torch.float64)
    pred = constant_velocity_prediction(scene)
    ctx = PlannerContext.from_scene(scene, pred)
    sc = step_constants(ctx, sqrt_weights(None, ctx.dtype), geometry_of(None))
    g = torch.Generator().manual_seed(1)
    states = torch.cat(
        (
            torch.linspace(1, 40, T)[:, None],
            2.2 * torch.rand(T, 1, generator=g),
            0.1 * torch.randn(T, 1, generator=g),
            15 + torch.randn(T, 1, generator=g),
        ),
        -1,
    )[None].to(torch.float64)
    state = al.AugmentedLagrangian.start(sc, AL)
    state.lam = {k: torch.rand(1, T, generator=g, dtype=torch.float64) * 50 for k in state.lam}
    sca = state.constants(sc)
    values = al.constraint_values(states, sc)
    from lanechange.planner.terms.base import StepGeometry

    for term, c in zip(sca.objective.state_terms, sca.state, strict=True):
        name = term.rows[0].term
        if name not in values:
            continue
        expect = (values[name] + state.lam[name] / 100.0 + AL.al_margin).clamp_min(0) * (100.0 / 2) ** 0.5  # asked with the margin
        (row,), saved = term.residual(StepGeometry(states, sca), c)
        assert torch.allclose(row, expect), name
        (jac,) = term.jacobian(StepGeometry(states, sca), c, saved)
        x = states.clone().requires_grad_()
        (r2,), _ = term.residual(StepGeometry(x, sca), c)
        (auto,) = torch.autograd.grad(r2.sum(), x)
        assert torch.allclose(jac, auto, atol=1e-9), name


def test_multiplier_and_penalty_updates():
    scene, pred = _with_cv(make_straight_scene(15.0, stop_line_x=10.0, signal_red=True))
    ctx = PlannerContext.from_scene(scene, pred)
    sc = step_constants(ctx, sqrt_weights(None, ctx.dtype), geometry_of(None))
    state = al.AugmentedLagrangian.start(sc, AL)
    states = torch.stack((torch.linspace(1.5, 75, T), torch.zeros(T), torch.zeros(T), torch.full((T,), 15.0)), -1)[None]
    c = al.constraint_values(states, sc)["red_light"]
    first = state.update(states, sc)
    assert torch.allclose(state.lam["red_light"], (100.0 * (c + AL.al_margin)).clamp_min(0))
    assert state.rho.item() == 100.0  # the first round has nothing to compare with
    second = state.update(states, sc)  # the same violation again: not shrunk, the penalty grows
    assert torch.equal(first, second) and state.rho.item() == 1000.0
    assert (state.lam["collision"] == 0).all()  # no vehicle: c < 0 everywhere


@pytest.mark.parametrize(
    "change, word",
    [
        ({"constraints": "hard"}, "constraints"),
        ({"al_penalty": 0.0}, "al_penalty"),
        ({"al_margin": -0.1}, "al_margin"),
        ({"al_outer_iterations": 0}, "al_outer_iterations"),
    ],
)
def test_al_settings_are_validated(change, word):
    with pytest.raises(PlannerInputError, match=word):
        SolverSettings.inference(**change).validated()


# ---------------------------------------------------------------------- red light at or under the ego
def _plan(scene, settings=PENALTY):
    return _solve(scene, constant_velocity_prediction(scene), PlannerWeights(learnable=False), settings)


@pytest.mark.parametrize("stop_x", [0.0, 1.0, 2.5, -2.0])
def test_red_line_at_or_under_the_ego_keeps_the_plan_stopping(stop_x):
    # a line at 0 m is active, and one under the bumper asks for a stop, not for reversing behind it
    res = _plan(make_straight_scene(15.0, stop_line_x=stop_x, signal_red=True))
    v = res.trajectory[0, :, 3]
    assert v.max().item() <= 15.0  # never accelerates through the line
    assert v.min().item() > -0.5  # nor reverses behind it
    assert v[-1].item() < 1.0  # it stops


@pytest.mark.parametrize("stop_x", [0.0, -2.0])
def test_red_line_under_a_stopped_ego_keeps_it_stopped(stop_x):
    res = _plan(make_straight_scene(0.0, stop_line_x=stop_x, signal_red=True))
    assert res.trajectory[0, :, 3].abs().max().item() < 0.5
    assert res.trajectory[0, :, 0].abs().max().item() < 1.0


def test_stop_line_activity_follows_the_rear_bumper():
    xs = [-3.0, -2.4, 0.0, 1.0, 30.0]
    scene = Scene.stack([make_straight_scene(15.0, stop_line_x=x, signal_red=True) for x in xs])
    ctx = PlannerContext.from_scene(scene, constant_velocity_prediction(scene))
    assert ctx.stop_active.tolist() == [False, True, True, True, True]
    green = make_straight_scene(15.0, stop_line_x=0.0, signal_red=False)
    assert not PlannerContext.from_scene(green, constant_velocity_prediction(green)).stop_active.item()
    # a line behind the rear bumper is left behind: the plan drives on
    assert _plan(make_straight_scene(15.0, stop_line_x=-3.0, signal_red=True)).trajectory[0, -1, 3].item() > 20.0


@pytest.mark.parametrize("settings", [PENALTY, AL], ids=["penalty", "augmented-lagrangian"])
@pytest.mark.parametrize("lanes", [(True, True, True), (False, True, False)], ids=["three-lanes", "one-lane"])
def test_red_line_out_of_braking_reach_is_a_straight_stop_beyond_it(settings, lanes):
    # 26 m/s with the line 45 m ahead: a stop before it needs 8 m/s^2, the bound allows 6; the plan
    # brakes at the bound, straight, instead of steering to shorten its x
    res = _plan(make_straight_scene(26.0, stop_line_x=45.0, signal_red=True, lanes_available=lanes), settings)
    traj, u = res.trajectory[0], res.controls[0]
    assert u[:, 1].abs().max().item() < 0.02 and traj[:, 1].abs().max().item() < 0.3
    assert u[:20, 0].max().item() < -5.0  # hard braking from the start
    assert traj[-1, 3].item() < 1.0 and traj[:, 3].min().item() > -0.5


@pytest.mark.parametrize("settings", [PENALTY, AL], ids=["penalty", "augmented-lagrangian"])
def test_red_line_within_braking_reach_but_beyond_comfort_is_still_kept(settings):
    # 20 m/s, 40 m of room before the margin: 5 m/s^2 stops there, more than the hinge's comfortable 4
    line = 40.0 + 1.0 + 2.5  # the room, the margin and the half-length
    scene = make_straight_scene(20.0, stop_line_x=line, signal_red=True)
    traj = _plan(scene, settings).trajectory[0]
    assert (traj[:, 0] + scene.ego_size[0, 0] / 2).max().item() < line  # the front bumper stays behind the line
    assert traj[-1, 3].item() < 1.0


@pytest.mark.parametrize("settings", [PENALTY, AL], ids=["penalty", "augmented-lagrangian"])
def test_red_line_reach_is_judged_at_the_bounds_braking(settings):
    # bounds that brake at 3 m/s^2: 26 m/s with the line 90 m out needs 3.9, out of their reach
    bounds = ControlBounds(acceleration=(-3.0, 4.0))
    assert PlannerGeometry().braking_within(bounds).red_decel_max == 3.0
    assert PlannerGeometry().braking_within(None) == PlannerGeometry() == PlannerGeometry().braking_within(ControlBounds())
    res = _plan(make_straight_scene(26.0, stop_line_x=90.0, signal_red=True), dataclasses.replace(settings, bounds=bounds))
    traj, u = res.trajectory[0], res.controls[0]
    assert u[:, 1].abs().max().item() < 0.02 and traj[:, 1].abs().max().item() < 0.3
    assert u[:20, 0].mean().item() < -2.5 and u[:, 0].min().item() >= -3.0 - 1e-6

"""The planner objective: residual layout, analytic Jacobians, weights, structured normal equations."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from lanechange.dynamics import rollout
from lanechange.planner import (
    RESIDUALS_PER_STEP,
    TERM_SLICES,
    PlannerContext,
    PlannerGeometry,
    PlannerInputError,
    PlannerWeights,
    dense_jacobian,
    objective_residuals,
    objective_terms,
    residuals_from_root,
    rollout_jacobian,
    rollout_jacobian_factors,
)
from lanechange.planner.objective import geometry_of, sqrt_weights, step_constants, step_terms
from lanechange.planner.solver import damped_step, normal_equations, total_cost
from lanechange.planner.terms.base import nearest_segment
from lanechange.scene import constant_velocity_prediction, make_straight_scene

T = 20


def busy_context(dtype=torch.float64):
    # LV in every lane, an NV behind on the left, a close vehicle (collision active), a red light
    scene = make_straight_scene(
        20.0, neighbors=[(14, 0, 15), (-10, 4, 25), (30, -4, 22), (3, 4.5, 20), (-12, -4, 10)], stop_line_x=30, signal_red=True
    ).to(dtype=dtype)
    pred = constant_velocity_prediction(scene, steps=T)
    return scene, pred, PlannerContext.from_scene(scene, pred)


def random_point(dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(1, T, 2, generator=g, dtype=dtype) * torch.tensor([1.0, 0.05], dtype=dtype)
    s = torch.rand(1, T, 3, generator=g, dtype=dtype) * 0.8 + 0.1
    return u, s


def test_context_picks_leaders_and_followers():
    _, _, ctx = busy_context()
    assert ctx.lv_mask.tolist() == [[True, True, True]]
    assert ctx.nv_mask.tolist() == [[True, False, True]]  # slot 1 never has an NV
    assert ctx.lv_pos[0, 1, 0, 0].item() == pytest.approx(14 + 15 * 0.1)  # current-lane LV, step 1
    assert ctx.lv_pos[0, 0, 0, 0].item() == pytest.approx(3 + 20 * 0.1)  # nearest ahead in the left lane
    assert ctx.nv_pos[0, 0, 0, 0].item() == pytest.approx(-10 + 25 * 0.1)
    assert torch.allclose(ctx.lv_vel[0, 1], torch.full((T,), 15.0, dtype=torch.float64))  # finite differences
    assert bool(ctx.stop_active[0])


def test_residual_layout_and_breakdown():
    _, _, ctx = busy_context()
    u, s = random_point()
    r = residuals_from_root(u, s, ctx)
    assert r.shape == (1, T * RESIDUALS_PER_STEP)
    assert sorted(i for idx in TERM_SLICES.values() for i in idx) == list(range(RESIDUALS_PER_STEP))
    terms = objective_terms(u, s * s, ctx)
    assert torch.allclose(sum(terms.values()), (r * r).sum(-1))
    for name in ("tracking", "lv_safety", "nv_safety", "efficiency", "comfort", "collision", "red_light", "binary"):
        assert terms[name].item() > 0, name  # every term active in this scene
    assert torch.allclose(objective_residuals(u, s * s, ctx), r)


def test_lane_terms_linear_in_b():
    _, _, ctx = busy_context()
    u, s = random_point()
    w = {"binary": 1e-12, "equality": 1e-12}
    t1 = objective_terms(u, s * s, ctx, w)
    t2 = objective_terms(u, 2 * s * s, ctx, w)
    for name in ("tracking", "lv_safety", "efficiency", "nv_safety"):
        assert t2[name].item() == pytest.approx(2 * t1[name].item(), rel=1e-9)


def test_rollout_jacobian_matches_autograd():
    _, _, ctx = busy_context()
    u, _ = random_point()
    states = rollout(ctx.x0, u)
    G = rollout_jacobian(ctx.x0, u, states)
    ref = torch.autograd.functional.jacobian(lambda uu: rollout(ctx.x0, uu), u)[:, :, :, 0]
    assert torch.allclose(G, ref, atol=1e-10)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_analytic_jacobian_matches_autograd(seed):
    _, _, ctx = busy_context()
    u, s = random_point(seed=seed)
    w = PlannerWeights()
    _, J = dense_jacobian(u, s, ctx, w)
    Ju, Js = torch.autograd.functional.jacobian(lambda a, b: residuals_from_root(a, b, ctx, w), (u, s))
    ref = torch.cat((Ju.reshape(1, -1, T * 2), Js.reshape(1, -1, T * 3)), -1)
    assert torch.allclose(J, ref, atol=1e-8, rtol=1e-6), (J - ref).abs().max()


@pytest.mark.parametrize("seed", [0, 1])
def test_analytic_jacobian_matches_autograd_with_the_speeding_hinge_active(seed):
    # no red light, the ego between the lanes' limits: the efficiency's hinge above a lane's limit
    # is active on some steps of some lanes and not on others
    scene = make_straight_scene(24.0, neighbors=[(20, 0, 20), (-15, 4, 26)], speed_limits=(30, 25, 20)).to(dtype=torch.float64)
    ctx = PlannerContext.from_scene(scene, constant_velocity_prediction(scene, steps=T))
    u, s = random_point(seed=seed)
    w = PlannerWeights()
    r = residuals_from_root(u, s, ctx, w).reshape(1, T, RESIDUALS_PER_STEP)
    speeding = r[..., [i for i in TERM_SLICES["efficiency"] if i % 6 == 5]]
    assert (speeding > 0).any() and (speeding == 0).any()
    _, J = dense_jacobian(u, s, ctx, w)
    Ju, Js = torch.autograd.functional.jacobian(lambda a, b: residuals_from_root(a, b, ctx, w), (u, s))
    ref = torch.cat((Ju.reshape(1, -1, T * 2), Js.reshape(1, -1, T * 3)), -1)
    assert torch.allclose(J, ref, atol=1e-8, rtol=1e-6), (J - ref).abs().max()


@pytest.mark.parametrize("seed", [0, 1])
def test_analytic_jacobian_matches_autograd_with_a_stop_line_that_holds_one_lane(seed):
    # the ego near the right edge of its lane: the line's lane gate is between 0 and 1 along the plan
    scene = make_straight_scene(
        15.0, neighbors=[(20, 0, 12)], ego_lateral_offset=-1.7, stop_line_x=25, signal_red=True, stop_line_lane_only=True
    ).to(dtype=torch.float64)
    pred = constant_velocity_prediction(scene, steps=T)
    ctx = PlannerContext.from_scene(scene, pred)
    u, s = random_point(seed=seed)
    w = PlannerWeights()
    r = residuals_from_root(u, s, ctx, w).reshape(1, T, RESIDUALS_PER_STEP)
    plain = residuals_from_root(u, s, PlannerContext.from_scene(scene.replace(stop_line_lane_only=None), pred), w)
    red = TERM_SLICES["red_light"][0]
    assert (r[..., red] < plain.reshape(1, T, -1)[..., red]).any()  # the gate is below 1 on some steps
    _, J = dense_jacobian(u, s, ctx, w)
    Ju, Js = torch.autograd.functional.jacobian(lambda a, b: residuals_from_root(a, b, ctx, w), (u, s))
    ref = torch.cat((Ju.reshape(1, -1, T * 2), Js.reshape(1, -1, T * 3)), -1)
    assert torch.allclose(J, ref, atol=1e-8, rtol=1e-6), (J - ref).abs().max()


@pytest.mark.parametrize("dx, dy", [(4.9, 1.9), (4.9, -1.9), (2.0, 1.95), (0.0, -1.95)])
def test_collision_hinge_is_active_wherever_the_footprints_overlap(dx, dy):
    # a 5 x 2 m vehicle moving with the ego, its footprint overlapping the ego's (near a corner):
    # the ellipse around it must contain the corners of the two footprints' sum, or the hinge is
    # blind there (a lateral margin of 0.5 m leaves it blind at dx 5.4 m, dy 1.7 m)
    scene = make_straight_scene(20.0, neighbors=[(dx, dy, 20.0)]).to(dtype=torch.float64)
    ctx = PlannerContext.from_scene(scene, constant_velocity_prediction(scene, steps=T))
    u = torch.zeros(1, T, 2, dtype=torch.float64)
    s = torch.full((1, T, 3), 1 / 3, dtype=torch.float64).sqrt()
    r = residuals_from_root(u, s, ctx, PlannerWeights()).reshape(1, T, RESIDUALS_PER_STEP)
    assert (r[..., TERM_SLICES["collision"][0]] > 0).all()


def test_structured_control_step_equals_dense_normal_equations():
    _, _, ctx = busy_context()
    u, s = random_point()
    w = PlannerWeights()
    r, J = dense_jacobian(u, s, ctx, w)
    Ju = J[..., : 2 * T]  # the solver steps the controls at fixed decisions
    N = Ju.mT @ Ju
    lam = torch.tensor([0.1], dtype=torch.float64)
    damped = N + torch.diag_embed(lam * (torch.diagonal(N, dim1=-2, dim2=-1) + 1e-6))
    ref = -torch.linalg.solve(damped, Ju.mT @ r[..., None]).squeeze(-1)
    states = rollout(ctx.x0, u)
    sc = step_constants(ctx, sqrt_weights(w, torch.float64), geometry_of(w))
    st = step_terms(states, sc)
    A, g = normal_equations(rollout_jacobian_factors(ctx.x0, u, states), st, s * s, u, sc)
    assert torch.allclose(A, N, atol=1e-8 * float(N.detach().abs().max()))
    assert torch.allclose(g, (Ju.mT @ r[..., None]).squeeze(-1), atol=1e-8 * float(g.detach().abs().max()))
    du, ok = damped_step(A, g, lam)
    assert bool(ok.all())
    assert torch.allclose(du, ref, atol=1e-7 * float(ref.abs().max()))
    assert torch.allclose(total_cost(st, u, s * s, sc), (r * r).sum(-1), rtol=1e-10)


def test_weights_positive_configurable_and_learnable():
    w = PlannerWeights(soft={"efficiency": 0.7}, hard={"collision": 123.0})
    v = w.values()
    assert v["efficiency"].item() == pytest.approx(0.7)
    assert v["collision"].item() == pytest.approx(123.0)
    assert v["binary"].item() == 10.0 and v["equality"].item() == 1000.0
    assert [n for n, _ in w.named_parameters()] == ["log_soft"]  # hard weights are not parameters
    with torch.no_grad():
        w.log_soft.fill_(-50.0)
    assert all(v[k].item() > 0 for k in w.soft_names for v in [w.values()])
    with pytest.raises(ValueError, match="tracking_q"):
        PlannerWeights(soft={"tracking_q": 1.0})
    with pytest.raises(ValueError, match="positive"):
        PlannerWeights(hard={"binary": 0.0})


def test_masked_lane_contributes_nothing():
    scene = make_straight_scene(20.0, neighbors=[(20, 0, 12)], lanes_available=(True, True, False)).to(dtype=torch.float64)
    ctx = PlannerContext.from_scene(scene, constant_velocity_prediction(scene, steps=T))
    u, s = random_point()
    r = residuals_from_root(u, s, ctx).reshape(1, T, RESIDUALS_PER_STEP)
    assert torch.isfinite(r).all()
    right = [i for name in ("tracking", "lv_safety", "efficiency") for i in TERM_SLICES[name] if i // 6 == 2]
    assert len(right) == 6 and right == list(range(12, 18))
    assert (r[..., right + TERM_SLICES["nv_safety"][2:]] == 0).all()  # right lane's lane and NV residuals


def test_objective_rejects_bad_inputs():
    _, _, ctx = busy_context()
    u, s = random_point()
    with pytest.raises(PlannerInputError, match="u has shape"):
        objective_residuals(u[:, :-1], s, ctx)
    with pytest.raises(PlannerInputError, match="b is torch.float32"):
        objective_residuals(u, s.float(), ctx)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_road_edge_hinge_is_zero_on_the_lanes_and_its_jacobian_matches_autograd(side):
    scene = make_straight_scene(20.0, lanes_available=(side < 0, True, side > 0)).to(dtype=torch.float64)
    pred = constant_velocity_prediction(scene, steps=T)
    ctx = PlannerContext.from_scene(scene, pred)
    w = PlannerWeights()
    s = torch.full((1, T, 3), 0.5, dtype=torch.float64)
    straight = torch.zeros(1, T, 2, dtype=torch.float64)
    assert objective_terms(straight, s * s, ctx, w)["road_edge"].item() == 0.0
    # steer away from the side with the extra lane: off the road at the other edge
    u = straight.clone()
    u[..., 1] = -side * 0.05
    assert objective_terms(u, s * s, ctx, w)["road_edge"].item() > 0.0
    _, J = dense_jacobian(u, s, ctx, w)
    Ju, Js = torch.autograd.functional.jacobian(lambda a, b: residuals_from_root(a, b, ctx, w), (u, s))
    ref = torch.cat((Ju.reshape(1, -1, T * 2), Js.reshape(1, -1, T * 3)), -1)
    assert torch.allclose(J, ref, atol=1e-8, rtol=1e-6), (J - ref).abs().max()


def test_nearest_segment_on_curved_lanes_is_a_nearest_segment():
    # the solver's segment search (one matmul over the precomputed segment geometry) picks a segment
    # at the smallest distance (ties, e.g. at a kink's vertex, may go either way) and reports the
    # offset along that segment's unit left normal, on curved lanes and points around them
    _, _, ctx = busy_context()
    g = torch.Generator().manual_seed(3)
    s = torch.linspace(0, 1, ctx.lanes.shape[2], dtype=torch.float64)
    lanes = ctx.lanes.clone()
    for k, y0 in enumerate((4.0, 0.0, -4.0)):
        lanes[0, k, :, 0] = 120 * s
        lanes[0, k, :, 1] = y0 + 6 * torch.sin(3 * s) + 0.3 * torch.randn(s.shape, generator=g, dtype=torch.float64)
    ctx = dataclasses.replace(ctx, lanes=lanes)
    sc = step_constants(ctx, sqrt_weights(None, torch.float64), geometry_of(None))
    p = torch.rand(1, T, 2, generator=g, dtype=torch.float64) * 16 - 8
    p[..., 0] = p[..., 0] * 7.5 + 60  # x in [0, 120], y in [-8, 8]
    off, n = nearest_segment(p, sc)
    # brute force over every segment: distance, offset along its normal, normal
    a = lanes[:, None, :, :-1, :2]
    d = lanes[:, None, :, 1:, :2] - a
    rel = p[:, :, None, None, :] - a  # (1,T,3,S,2)
    tt = ((rel * d).sum(-1) / (d * d).sum(-1)).clamp(0, 1)
    dist = torch.linalg.vector_norm(rel - tt[..., None] * d, dim=-1)
    n_s = torch.stack((-d[..., 1], d[..., 0]), -1) / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    off_s = (rel * n_s).sum(-1)
    chosen = ((n_s - n[:, :, :, None]).abs().amax(-1) < 1e-12) & ((off_s - off[..., None]).abs() < 1e-9)
    at_min = (dist - dist.amin(-1, keepdim=True)) < 1e-9
    assert (chosen & at_min).any(-1).all()


@pytest.mark.parametrize(("speed", "collides"), [(20.0, True), (4.0, False)])
def test_a_time_headway_widens_the_collision_margin_with_the_egos_speed(speed, collides):
    # a leader 14 m ahead (centre to centre) at the ego's own speed: outside the fixed 7 m ellipse
    scene = make_straight_scene(speed, neighbors=[(14, 0, speed)]).to(dtype=torch.float64)
    pred = constant_velocity_prediction(scene, steps=T)
    ctx = PlannerContext.from_scene(scene, pred)
    u = torch.zeros(1, T, 2, dtype=torch.float64)
    b = torch.zeros(1, T, 3, dtype=torch.float64)
    b[..., 1] = 1.0
    fixed = objective_terms(u, b, ctx, PlannerWeights(learnable=False))["collision"].item()
    headway = objective_terms(u, b, ctx, PlannerWeights(learnable=False, geometry=PlannerGeometry(headway_s=0.5)))["collision"].item()
    assert fixed == 0.0
    # 0.5 s at 20 m/s adds 10 m to the 2 m margin (ellipse 17 m > 14 m); at 4 m/s only 2 m (9 m < 14 m)
    assert (headway > 0.0) == collides

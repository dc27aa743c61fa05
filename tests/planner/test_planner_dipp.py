"""DIPP's objective (lanechange.planner.terms.dipp): its rows, their analytic derivatives, the
control-rate rows in the solver's normal equations, and what the solve does with them."""

from __future__ import annotations

import pytest
import torch

from lanechange.dynamics import DT, rollout
from lanechange.planner import DIPP_OBJECTIVE, OBJECTIVE, PlannerContext, PlannerWeights, solve
from lanechange.planner.objective import geometry_of, sqrt_weights, step_constants, step_terms
from lanechange.planner.solver import dense_jacobian, normal_equations, rollout_jacobian_factors, total_cost
from lanechange.planner.terms.dipp import KEY_FRAMES
from lanechange.scene import Scene, constant_velocity_prediction, make_straight_scene, only_lane

T = 50
KEEP = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)


def _route_problem(neighbors, stop_line_x=None, signal_red=False, speed=18.0):
    scene = make_straight_scene(speed, neighbors=neighbors, stop_line_x=stop_line_x, signal_red=signal_red).to(dtype=torch.float64)
    scene = only_lane(scene, torch.tensor([0]))
    pred = constant_velocity_prediction(scene, steps=T)
    return scene, pred, PlannerContext.from_scene(scene, pred)


def _random_controls(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, T, 2, generator=g, dtype=torch.float64) * torch.tensor([1.0, 0.05], dtype=torch.float64)


def _rows(u, ctx, weights=None):
    s = KEEP[:, None].expand(1, T, 3)
    r = DIPP_OBJECTIVE.residuals_from_root(u, s, ctx, weights or PlannerWeights(objective=DIPP_OBJECTIVE))
    return r.reshape(1, T, DIPP_OBJECTIVE.residuals_per_step)


def test_the_layout_is_dipps_nine_terms_with_its_initial_weights():
    names = ("speed", "acceleration", "steering", "jerk", "steering_change", "lane_xy", "lane_theta", "red_light", "safety")
    assert DIPP_OBJECTIVE.term_names == names
    assert DIPP_OBJECTIVE.residuals_per_step == 10 and not DIPP_OBJECTIVE.decision_terms and not DIPP_OBJECTIVE.lane_terms
    soft = DIPP_OBJECTIVE.soft_weights
    assert soft["lane_xy"] == pytest.approx(10 * soft["speed"]) and soft["lane_theta"] == pytest.approx(100 * soft["jerk"])
    assert DIPP_OBJECTIVE.hard_weights == {"red_light": 10.0, "safety": 10.0}


def test_rows_are_dipps_costs_at_the_steps_dipp_takes_them():
    # a vehicle 12 m ahead in the route (within s_eps = 10 m of the plan's end), one in the next lane, one behind
    _, _, ctx = _route_problem([(12, 0, 15), (8, 3.6, 15), (-8, 0, 18)], stop_line_x=30, signal_red=True)
    u = _random_controls()
    r = _rows(u, ctx, {k: 1.0 for k in (*DIPP_OBJECTIVE.soft_weights, *DIPP_OBJECTIVE.hard_weights)})
    sl = DIPP_OBJECTIVE.term_slices
    states = rollout(ctx.x0, u)
    # speed: v - the route's limit
    assert torch.allclose(r[..., sl["speed"][0]], states[..., 3] - ctx.speed_limit[:, 1:2])
    # jerk and steering change: the plan's control differences over dt, 0 at the first step
    rate = torch.diff(u, dim=1) / DT
    assert torch.allclose(r[:, 1:, sl["jerk"][0]], rate[..., 0]) and torch.allclose(r[:, 1:, sl["steering_change"][0]], rate[..., 1])
    assert float(r[:, 0, sl["jerk"][0]]) == 0.0
    # route tracking at the odd steps only: on a straight lane at y = 0 the error is (0, y)
    even, odd = slice(0, T, 2), slice(1, T, 2)
    assert r[:, even][..., sl["lane_xy"] + sl["lane_theta"]].abs().max() == 0
    assert torch.allclose(r[:, odd, sl["lane_xy"][1]], states[:, odd, 1], atol=1e-12)
    assert torch.allclose(r[:, odd, sl["lane_theta"][0]], states[:, odd, 2], atol=1e-12)
    # red light: the ego's centre past 3 m before the line
    assert torch.allclose(r[..., sl["red_light"][0]], (states[..., 0] - 27.0).clamp_min(0))
    # safety: only at DIPP's key frames
    key = torch.zeros(T, dtype=torch.bool)
    key[list(KEY_FRAMES)] = True
    safety = r[0, :, sl["safety"][0]]
    assert safety[~key].abs().max() == 0 and safety[key].abs().max() > 0


def test_safety_counts_only_the_nearest_vehicle_ahead_within_the_ego_s_lateral_reach():
    u = torch.zeros(1, T, 2, dtype=torch.float64)
    gap_of = {}
    for label, neighbor in {"ahead": (8, 0, 18), "next lane": (8, 3.6, 18), "behind": (-8, 0, 18), "beside by 1 m": (8, 1.0, 18)}.items():
        _, _, ctx = _route_problem([neighbor])
        gap_of[label] = float(_rows(u, ctx).detach()[0, 0, DIPP_OBJECTIVE.term_slices["safety"][0]])
    s_eps = 5.0 + 5.0  # two 5 m vehicles: half-lengths plus DIPP's 5 m
    assert gap_of["ahead"] == pytest.approx(10.0**0.5 * (s_eps - 8), rel=1e-9)  # both move at 18 m/s: 8 m apart
    assert gap_of["next lane"] == gap_of["behind"] == 0.0
    assert gap_of["beside by 1 m"] > 0  # within l_eps = 2 m + 0.5 m


def test_the_analytic_jacobian_matches_autograd_for_every_term():
    _, _, ctx = _route_problem([(12, 0, 15), (9, 1.2, 16)], stop_line_x=30, signal_red=True)
    u = _random_controls(1)
    s = KEEP[:, None].expand(1, T, 3).clone()
    w = PlannerWeights(objective=DIPP_OBJECTIVE)
    _, J = dense_jacobian(u, s, ctx, w)
    Ju, Js = torch.autograd.functional.jacobian(lambda a, b: DIPP_OBJECTIVE.residuals_from_root(a, b, ctx, w), (u, s))
    ref = torch.cat((Ju.reshape(1, -1, T * 2), Js.reshape(1, -1, T * 3)), -1).detach()
    assert torch.allclose(J.detach(), ref, atol=1e-8, rtol=1e-6), (J - ref).abs().max()
    per_row = J.detach().reshape(T, DIPP_OBJECTIVE.residuals_per_step, -1).abs().sum((0, 2))
    along_x = DIPP_OBJECTIVE.row_labels.index("lane_xy.x")  # 0 on a lane along x: its normal is (0, 1)
    assert per_row[along_x] == 0 and (per_row[torch.arange(len(per_row)) != along_x] > 0).all()


def test_the_structured_normal_equations_include_the_control_rate_rows():
    _, _, ctx = _route_problem([(12, 0, 15)], stop_line_x=30, signal_red=True)
    u = _random_controls(2)
    s = KEEP[:, None].expand(1, T, 3).clone()
    w = PlannerWeights(objective=DIPP_OBJECTIVE)
    r, J = dense_jacobian(u, s, ctx, w)
    Ju = J[..., : 2 * T].detach()
    states = rollout(ctx.x0, u)
    sc = step_constants(ctx, sqrt_weights(w, torch.float64, DIPP_OBJECTIVE), geometry_of(w), DIPP_OBJECTIVE)
    st = step_terms(states, sc)
    A, g = normal_equations(rollout_jacobian_factors(ctx.x0, u, states), st, s * s, u, sc)
    N = Ju.mT @ Ju
    assert torch.allclose(A.detach(), N, atol=1e-9 * float(N.abs().max()))
    assert torch.allclose(g.detach(), (Ju.mT @ r.detach()[..., None]).squeeze(-1), atol=1e-9 * float(g.detach().abs().max()))
    assert torch.allclose(total_cost(st, u, s * s, sc).detach(), (r.detach() ** 2).sum(-1), rtol=1e-10)


def test_the_solve_stops_3_m_before_a_red_line_and_keeps_dipps_gap_to_a_slow_leader():
    weights = PlannerWeights(objective=DIPP_OBJECTIVE, learnable=False)
    scene, pred, _ = _route_problem([], stop_line_x=40, signal_red=True)
    red = solve(scene, pred, torch.zeros(1, T, 2, dtype=torch.float64), KEEP, weights, iterations=30)
    # a soft hinge of weight 10 against the speed term's pull: within the horizon the centre runs
    # past the stop point 3 m before the line, but not to the line
    assert bool(red.converged[0]) and 37.0 < float(red.trajectory[0, :, 0].max()) < 40.0
    green = solve(*_route_problem([], stop_line_x=40)[:2], torch.zeros(1, T, 2, dtype=torch.float64), KEEP, weights, iterations=30)
    assert float(green.trajectory[0, -1, 0]) > 60.0  # no light: it drives on towards the limit
    assert float(green.trajectory[0, -1, 3]) - float(red.trajectory[0, -1, 3]) > 10.0
    # a leader 14 m ahead at 10 m/s, from a plan that brakes behind it (as the predictor's would): a
    # soft hinge at s_eps = 10 m of weight 10 keeps the plan behind it, within 2 m of s_eps. (From a
    # plan that runs through the leader it is not kept: a vehicle behind the plan has no cost in DIPP.)
    scene, pred, _ = _route_problem([(14, 0, 10)])
    u0 = torch.zeros(1, T, 2, dtype=torch.float64)
    u0[:, :20, 0] = -4.0
    follow = solve(scene, pred, u0, KEEP, weights, iterations=30)
    gaps = torch.linalg.vector_norm(pred[0, 0, :, :2] - follow.trajectory[0, :, :2], dim=-1)[list(KEY_FRAMES)]
    assert float(gaps.min()) > 8.0 and bool((follow.trajectory[0, :, 0] < pred[0, 0, :, 0]).all())
    assert set(follow.cost_terms) == set(DIPP_OBJECTIVE.term_names)
    assert torch.allclose(sum(follow.cost_terms.values()), follow.final_cost, rtol=1e-9)


@pytest.mark.parametrize(("speed", "line"), [(0.0, 8.0), (10.0, 25.0)])
def test_the_end_of_the_ego_s_lane_holds_a_route_along_that_lane_only(speed, line):
    # the ego's lane ends ahead (a red line holding that lane only, as the env marks it); the route
    # given as the right lane passes it, the route along the ending lane stops before it
    weights = PlannerWeights(objective=DIPP_OBJECTIVE, learnable=False)
    scene = make_straight_scene(speed, stop_line_x=line, signal_red=True, stop_line_lane_only=True).to(dtype=torch.float64)

    def plan(route):
        lane = only_lane(scene, torch.tensor([route]))
        pred = constant_velocity_prediction(lane, steps=T)
        return solve(lane, pred, torch.zeros(1, T, 2, dtype=torch.float64), KEEP, weights, iterations=30).trajectory[0]

    merge, keep = plan(1), plan(0)
    assert float(merge[-1, 0]) > line + 20.0 and float(merge[-1, 1]) < -3.0  # on along the right lane (centre y = -4)
    assert float(keep[:, 0].max()) < line and abs(float(keep[-1, 1])) < 1.0


def test_only_lane_drops_a_lane_only_line_where_the_chosen_lane_is_another():
    scene = make_straight_scene(10.0, stop_line_x=8.0, signal_red=True, stop_line_lane_only=True)
    scene = Scene.stack([scene, scene, make_straight_scene(10.0, stop_line_x=8.0, signal_red=True, stop_line_lane_only=False)])
    lanes = only_lane(scene, torch.tensor([1, 0, 1]))
    assert lanes.stop_line_mask.tolist() == [False, True, True]  # a signal's line holds every lane
    assert lanes.lane_only_stop_line.tolist() == [False, True, False]


def test_the_papers_objective_has_no_control_rate_rows():
    assert not OBJECTIVE.rate_terms and DIPP_OBJECTIVE.rate_terms
    _, _, ctx = _route_problem([])
    sc = step_constants(ctx, sqrt_weights(None, torch.float64), geometry_of(None))
    assert sc.w_rate2 is None and sc.rate_hessian is None


def test_dipps_cost_learner_gives_a_softmax_times_its_scale_and_learns_through_the_solve():
    from lanechange.planner.learned_weights import DIPP_SCALE, DIPPCostWeights, planner_weights

    torch.manual_seed(0)
    weights = planner_weights("dipp")
    assert isinstance(weights, DIPPCostWeights) and weights.objective is DIPP_OBJECTIVE
    values = weights.values()
    shares = torch.stack([values[k] / DIPP_SCALE[k] for k in weights.soft_names])
    assert torch.allclose(shares.sum(), torch.tensor(1.0)) and bool((shares > 0).all())
    assert float(values["red_light"]) == float(values["safety"]) == 10.0
    assert [n for n, _ in weights.named_parameters()] == ["learner.0.weight", "learner.0.bias", "learner.2.weight", "learner.2.bias"]
    scene, pred, _ = _route_problem([(14, 0, 10)])
    u0 = torch.zeros(1, T, 2, dtype=torch.float64)
    u0[:, :20, 0] = -4.0
    plan = solve(scene, pred, u0, KEEP, weights.to(torch.float64), iterations=2, mode="train")
    plan.trajectory[..., 0].sum().backward()
    assert all(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in weights.parameters())
    fixed = planner_weights("dipp", learnable=False)
    assert not list(fixed.parameters()) and fixed.values()["lane_theta"] == pytest.approx(100 / 7)
    with pytest.raises(ValueError, match="unknown planner 'rrt'; known: difflane, dipp"):
        planner_weights("rrt")

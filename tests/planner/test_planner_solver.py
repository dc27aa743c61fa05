"""The Gauss-Newton solver: gradients, agreement with scipy, decisions, compliance, red light."""

from __future__ import annotations

import pytest
import torch
from planner_scenes import random_b_init, random_batch

from lanechange.planner import ControlBounds, PlannerContext, PlannerWeights, SolverSettings, solve, solve_lane_starts, within_bounds
from lanechange.planner.reference import scipy_least_squares
from lanechange.planner.solver import initial_decisions
from lanechange.scene import constant_velocity_prediction, make_straight_scene

T = 50


def plan(scene, b0=(1 / 3, 1 / 3, 1 / 3), **kw):
    pred = constant_velocity_prediction(scene)
    return solve(scene, pred, torch.zeros(1, T, 2), torch.tensor([b0]), **kw)


@pytest.mark.parametrize("fast", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_gradcheck_through_the_solver_float64(fast):
    # fast_mode checks the Jacobian along random projections (torch's fast gradcheck); the full
    # element-wise check of the same problem runs with the slow tests
    Ts = 6
    scene = make_straight_scene(15.0, neighbors=[(12, 0.3, 10), (-9, 4.2, 20)]).to(dtype=torch.float64)
    pred0 = constant_velocity_prediction(scene, steps=Ts)
    g = torch.Generator().manual_seed(0)
    u0 = (torch.randn(1, Ts, 2, generator=g, dtype=torch.float64) * torch.tensor([0.5, 0.02], dtype=torch.float64)).requires_grad_()
    b0 = torch.tensor([[0.3, 0.45, 0.25]], dtype=torch.float64, requires_grad=True)
    pred = pred0.clone().requires_grad_()
    weights = PlannerWeights().double()
    logw = weights.log_soft.detach().clone().requires_grad_()

    def f(u_init, b_init, predictions, log_soft):
        w = PlannerWeights().double()
        w.log_soft = torch.nn.Parameter(torch.zeros_like(log_soft))  # replaced below
        del w.log_soft
        w.log_soft = log_soft
        res = solve(scene, predictions, u_init, b_init, w, mode="train")
        return res.controls, res.decisions

    assert torch.autograd.gradcheck(f, (u0, b0, pred, logw), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=fast)
    # the gradient really reaches every input
    c, d = f(u0, b0, pred, logw)
    grads = torch.autograd.grad(c.sum() + d[..., 0].sum(), (u0, b0, pred, logw))
    assert all(gr.abs().sum() > 0 for gr in grads)


def _scipy_cost(ctx, x0_u, x0_s, weights, **tol):
    """What scipy's least_squares (trf, the analytic Jacobian) reaches on the same residuals from (u, s),
    within the solver's default control bounds (the acceleration's binds in these scenes; the steering
    rate, which scipy cannot impose, stays inside: see ``_scipy_problem``)."""
    return 2 * scipy_least_squares(ctx, x0_u, x0_s, weights, bounds=ControlBounds(), **tol).cost


def _scipy_problem(i):
    scenes = random_batch(5, seed=11).to(dtype=torch.float64)
    scene = scenes[i]
    pred = constant_velocity_prediction(scene)
    ctx = PlannerContext.from_scene(scene, pred)
    b0 = random_b_init(scenes, seed=11, scale=3.0)[i : i + 1].double()
    u0 = torch.zeros(1, T, 2, dtype=torch.float64)
    weights = PlannerWeights().double()
    res = solve(scene, pred, u0, b0, weights, iterations=200, ftol=1e-9)
    assert (res.controls[:, 1:, 1] - res.controls[:, :-1, 1]).abs().max() < ControlBounds().steering_rate - 1e-3
    return ctx, u0, b0, weights, res


@pytest.mark.parametrize("i", range(5))
def test_final_objective_is_a_minimum_scipy_cannot_improve(i):
    # our solver minimises the same residuals as well as scipy: started from our result, scipy's
    # least_squares lowers the objective by less than 1% (its lsmr trust-region solver: the exact one's
    # SVD of the 1350 x 250 Jacobian takes seconds here with a multi-threaded BLAS next to torch's threads)
    ctx, _, _, weights, res = _scipy_problem(i)
    ours = res.final_cost.item()
    ref = _scipy_cost(ctx, res.controls, res.decisions.sqrt(), weights, ftol=1e-8, tr_solver="lsmr")
    assert ours <= 1.01 * ref, (ours, ref)


@pytest.mark.parametrize("i", range(5))
def test_lane_starts_end_within_one_percent_of_scipy_from_the_same_starts(i):
    # the inference the agent runs (one start per lane, solve_lane_starts) against scipy's
    # least_squares (trf, the analytic Jacobian) from the same starts: the predicted decision and the
    # vertex of every other lane, all with the same initial controls; the best of each is compared
    ctx, u0, b0, weights, _ = _scipy_problem(i)
    scene = random_batch(5, seed=11).to(dtype=torch.float64)[i]
    pred = constant_velocity_prediction(scene)
    ours = solve_lane_starts(scene, pred, u0, b0, weights, iterations=200).final_cost.item()
    others = [k for k in range(3) if bool(ctx.lane_mask[0, k]) and k != int(b0.argmax())]
    starts = [b0] + [torch.nn.functional.one_hot(torch.tensor([k]), 3).double() for k in others]
    tol = {"xtol": 1e-10, "ftol": 1e-10, "gtol": 1e-10}
    ref = min(_scipy_cost(ctx, u0, initial_decisions(s, ctx.lane_mask, T, 0.02).sqrt(), weights, **tol) for s in starts)
    assert ours <= 1.01 * ref, (ours, ref)


@pytest.mark.slow
@pytest.mark.parametrize("i", range(5))
def test_final_objective_within_one_percent_of_scipy_from_the_same_start(i):
    # from the one start; scene 2 is the hard case (scipy changes lane after 7 steps): it needs the
    # efficiency term measured against the fastest lane's limit (220.4 against scipy's 220.1; against
    # the lanes' own limits, 233.5 against 215.3)
    ctx, u0, b0, weights, res = _scipy_problem(i)
    s0 = initial_decisions(b0, ctx.lane_mask, T, 0.02).sqrt()
    ref = _scipy_cost(ctx, u0, s0, weights, xtol=1e-10, ftol=1e-10, gtol=1e-10)
    assert res.final_cost.item() <= 1.01 * ref, (res.final_cost.item(), ref)


def test_slow_leader_and_free_faster_left_lane_goes_left():
    scene = make_straight_scene(20.0, neighbors=[(20, 0, 12)], speed_limits=(28, 25, 25), lanes_available=(True, True, False))
    res = plan(scene)
    assert res.alpha_star.item() == -1
    assert res.trajectory[0, -1, 1].item() > 3.0  # it really ends in the left lane
    assert not bool(res.failed.any())


def test_fast_vehicle_close_behind_on_the_left_blocks_the_change():
    scene = make_straight_scene(20.0, neighbors=[(20, 0, 12), (-8, 4, 28)], speed_limits=(28, 25, 25), lanes_available=(True, True, False))
    res = plan(scene)
    assert res.alpha_star.item() != -1
    # it may change left once the fast vehicle has gone by (merging behind it), never beside it
    x_fast = -8 + 28 * 0.1 * torch.arange(1, T + 1)
    beside = (x_fast - res.trajectory[0, :, 0]).abs() < 15.0
    assert beside.any()
    assert res.trajectory[0, beside, 1].max().item() < 1.0


@pytest.mark.parametrize("b0", [(1 / 3, 1 / 3, 1 / 3), (0.4, 0.2, 0.4)])
def test_no_leader_and_current_lane_fastest_keeps_lane(b0):
    res = plan(make_straight_scene(20.0, neighbors=[], speed_limits=(20, 25, 20)), b0=b0)
    assert res.alpha_star.item() == 0
    assert abs(res.trajectory[0, -1, 1].item()) < 0.5


def test_right_edge_keeps_right_decision_at_zero():
    scene = make_straight_scene(20.0, neighbors=[(20, 0, 12)], lanes_available=(True, True, False))
    res = plan(scene, b0=(0.2, 0.2, 0.6))
    assert (res.decisions[..., 2] == 0).all()
    assert (res.b_init[..., 2] == 0).all()
    assert res.alpha_star.item() != 1


def test_red_light_stops_before_the_line():
    stop_x = 40.0
    scene = make_straight_scene(10.0, neighbors=[], stop_line_x=stop_x, signal_red=True)
    res = plan(scene, b0=(0.1, 0.8, 0.1))
    front = res.trajectory[0, :, 0] + 2.5
    assert front.max().item() <= stop_x
    # and it can still stop before the line when the horizon ends (braking at 4 m/s^2)
    v_end = res.trajectory[0, -1, 3].item()
    assert front[-1].item() + v_end**2 / (2 * 4.0) <= stop_x
    assert v_end < 3.0
    green = plan(make_straight_scene(10.0, neighbors=[], stop_line_x=stop_x, signal_red=False), b0=(0.1, 0.8, 0.1))
    assert green.trajectory[0, -1, 0].item() > stop_x + 20  # the hinge, not something else, stops it


def _lane_starts(scene, b0=(0.1, 0.8, 0.1)):
    """The agent's inference: one start per lane, beta 1, the planner's default weights."""
    pred = constant_velocity_prediction(scene)
    return solve_lane_starts(scene, pred, torch.zeros(1, T, 2), torch.tensor([b0]), PlannerWeights(learnable=False), beta=1.0)


def test_free_faster_lane_is_taken_and_its_limit_reached():
    # lanes are ranked by the speed they allow: (v - v_limit_k)^2 per lane made the current lane
    # (26) cheaper than the free left lane (30), since from 20 m/s the plan cannot reach 30 in 5 s
    res = _lane_starts(make_straight_scene(20.0, neighbors=[], speed_limits=(30, 26, 22)))
    assert res.alpha_star.item() == -1
    assert res.trajectory[0, -1, 3].item() > 28.0


@pytest.mark.parametrize("stop_x", [120.0, 160.0])
def test_red_light_ahead_does_not_send_the_plan_to_the_slowest_lane(stop_x):
    # a red light slows every lane alike; measured against the lanes' own limits the slowest lane (22)
    # would look cheapest and the plan would move into it on approach
    scene = make_straight_scene(20.0, neighbors=[(45, 0, 18)], speed_limits=(30, 26, 22), stop_line_x=stop_x, signal_red=True)
    res = _lane_starts(scene)
    assert res.alpha_star.item() != 1
    assert res.trajectory[0, :, 1].min().item() > -1.0  # it never heads for the right lane


def test_speed_in_a_slow_lane_stays_within_1_mps_of_its_limit():
    # the efficiency term pulls towards the fastest lane's limit (30); the speeding hinge holds the
    # plan within the metrics' 1 m/s tolerance of its own lane's limit (22) while the left is blocked
    blockers = [(x, 4.0, 22.0) for x in (-24.0, -12.0, 0.0, 12.0, 24.0)]
    scene = make_straight_scene(22.0, neighbors=blockers, speed_limits=(30, 22, 22), lanes_available=(True, True, False))
    res = _lane_starts(scene)
    assert res.alpha_star.item() == 0
    assert res.trajectory[0, :, 3].max().item() < 22.0 + 1.0
    assert res.trajectory[0, -1, 3].item() > 22.0 - 1.0


def _compliant(res):
    b = res.decisions
    return ((b - b.round()).abs().amax((1, 2)) < 0.05) & ((b.sum(-1) - 1).abs().amax(1) < 0.01)


def test_compliance_over_200_random_scenes():
    # inference defaults (beta 0.5, 10 iterations), the paper's w_bi = 10 and w_eq = 1000
    scenes = random_batch(200, seed=1)
    res = solve(scenes, constant_velocity_prediction(scenes), torch.zeros(200, T, 2), random_b_init(scenes, 1))
    assert _compliant(res).float().mean().item() >= 0.99
    assert ((res.decisions.sum(-1) - 1).abs() < 1e-5).all()  # every step an exact convex combination
    assert (res.decisions >= 0).all() and (res.decisions <= 1 + 1e-6).all()
    assert not bool(res.failed.any())
    assert bool(within_bounds(res.controls, ControlBounds()).all())  # every planned control within the default bounds


def test_infer_mode_outputs_and_best_iterate():
    scene = make_straight_scene(20.0, neighbors=[(20, 0, 12)])
    r0 = plan(scene, iterations=0)
    r = plan(scene)
    assert r.controls.shape == (1, T, 2) and r.trajectory.shape == (1, T, 4) and r.decisions.shape == (1, T, 3)
    assert r.final_cost.item() <= r0.final_cost.item()
    assert r.iterations.item() <= 10
    assert not r.controls.requires_grad
    names = {"tracking", "lv_safety", "nv_safety", "efficiency", "comfort", "collision", "red_light", "binary", "equality"}
    assert set(r.cost_terms) >= names
    assert torch.allclose(sum(r.cost_terms.values()), r.final_cost, rtol=1e-4)


def test_non_finite_step_keeps_last_good_iterate(monkeypatch):
    import lanechange.planner.solver as solver_mod

    real = solver_mod.damped_step

    def poisoned(*a):
        du, ok = real(*a)
        return du * float("nan"), ok & torch.isfinite(du * float("nan")).all(-1)

    monkeypatch.setattr(solver_mod, "damped_step", poisoned)
    scene = make_straight_scene(20.0, neighbors=[(20, 0, 12)])
    res = plan(scene)
    assert bool(res.failed.all())
    assert torch.isfinite(res.controls).all()
    assert (res.controls == 0).all()  # never left the initial iterate


def test_train_mode_defaults_are_differentiable():
    scenes = random_batch(4, seed=3)
    pred = constant_velocity_prediction(scenes).requires_grad_()
    u0 = torch.zeros(4, T, 2, requires_grad=True)
    w = PlannerWeights()
    res = solve(scenes, pred, u0, torch.full((4, 3), 1 / 3), w, mode="train")
    assert res.iterations.max().item() <= 2
    res.trajectory[..., :2].square().mean().backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0
    assert u0.grad.abs().sum() > 0 and w.log_soft.grad.abs().sum() > 0


def test_inference_ends_on_binary_decisions_without_raising_the_cost():
    # one iteration at beta 0.5 leaves b half way; the final exact line search lands it on a vertex
    scenes = random_batch(40, seed=7)
    pred, u0, b0 = constant_velocity_prediction(scenes), torch.zeros(40, T, 2), random_b_init(scenes, 7)
    res = solve(scenes, pred, u0, b0, iterations=1)
    assert _compliant(res).all()
    # the train-mode path has no line search: the same iteration, evaluated there, costs no less
    same = solve(scenes, pred, u0, b0, mode="train", beta=0.5, iterations=1)
    assert (res.final_cost <= same.final_cost.detach() + 1e-3).all()
    assert (res.final_cost < same.final_cost.detach() - 1e-3).any()


def test_halving_a_rejected_step_helps_some_solves_and_rarely_costs():
    scenes = random_batch(60, seed=1)
    args = (scenes, constant_velocity_prediction(scenes), torch.zeros(60, T, 2), random_b_init(scenes, 1))
    with_retry = solve(*args)
    without = solve(*args, settings=SolverSettings.inference(backtracks=0))
    better = with_retry.final_cost < without.final_cost - 1e-3
    worse = with_retry.final_cost > without.final_cost * 1.01 + 1e-3
    assert better.float().mean() >= 0.05  # measured: 10% of these scenes end lower
    assert worse.float().mean() <= 0.05  # (a different path can end in another local minimum)


def test_lane_starts_find_the_lane_change_a_lane_keeping_start_misses():
    # behind a slow leader at its speed, with a free faster lane on the left: from lane keeping the
    # first decision step sees the plan still in the current lane and keeps it; the start in the
    # left lane ends in it, at a lower cost, and solve_lane_starts returns that one
    scene = make_straight_scene(12.0, neighbors=[(20, 0, 12)], speed_limits=(28, 25, 25), lanes_available=(True, True, False))
    pred = constant_velocity_prediction(scene)
    keep = torch.tensor([[0.0, 1.0, 0.0]])
    single = solve(scene, pred, torch.zeros(1, T, 2), keep)
    best = solve_lane_starts(scene, pred, torch.zeros(1, T, 2), keep)
    assert single.alpha_star.item() == 0
    assert best.alpha_star.item() == -1
    y = best.trajectory[0, :, 1]
    # it heads for the left lane's centre (4 m) and ends in that lane; the acceleration bound binds here
    # (4 m/s^2, where the unbounded plan asks 15.5), so within the 10 iterations it gets to 3.25 m
    assert y.max().item() > 3.0 and y[-1].item() > 2.0
    assert best.controls[0, :, 0].max().item() == pytest.approx(ControlBounds().acceleration[1])
    assert best.final_cost.item() < 0.7 * single.final_cost.item()
    assert best.b_init[0, :, 0].min().item() > 0.9  # the start that won: the left lane's vertex


def test_lane_starts_solve_each_element_of_a_batch_and_skip_missing_lanes():
    scenes = random_batch(6, seed=3)
    pred = constant_velocity_prediction(scenes)
    b0 = random_b_init(scenes, seed=3)
    u0 = torch.zeros(6, T, 2)
    best = solve_lane_starts(scenes, pred, u0, b0)
    alone = solve(scenes, pred, u0, b0)
    assert best.controls.shape == (6, T, 2) and best.decisions.shape == (6, T, 3)
    assert (best.final_cost <= alone.final_cost + 1e-6).all()  # the predicted start is one of the starts
    assert (best.decisions[~scenes.lane_mask[:, None, :].expand(-1, T, -1)] == 0).all()
    with pytest.raises(ValueError, match="b_init"):
        solve_lane_starts(scenes, pred, u0, b0[:, None].expand(-1, T, -1))


def test_training_after_inference_in_one_process():
    # the inference path runs under torch.inference_mode; the constants it caches (made on first use)
    # must still be usable by a later differentiable solve (a horizon no other test uses: fresh caches)
    scene = make_straight_scene(15.0, neighbors=[(25, 0, 10)]).to(dtype=torch.float64)
    pred = constant_velocity_prediction(scene, steps=7)
    u0 = torch.zeros(1, 7, 2, dtype=torch.float64)
    b0 = torch.tensor([[0.2, 0.6, 0.2]], dtype=torch.float64)
    solve(scene, pred, u0, b0, mode="infer")
    u_req = u0.clone().requires_grad_(True)
    res = solve(scene, pred, u_req, b0, mode="train")
    res.final_cost.sum().backward()
    assert u_req.grad is not None and torch.isfinite(u_req.grad).all() and u_req.grad.abs().sum() > 0


def test_the_equality_weight_enters_no_step_so_table_v_w_eq_row_equals_difflane_by_construction():
    scenes = random_batch(32, seed=3)
    pred, u0, b0 = constant_velocity_prediction(scenes), torch.zeros(32, 50, 2), random_b_init(scenes, 3)
    paper, other = (PlannerWeights(hard={"equality": w}, learnable=False) for w in (1000.0, 100.0))
    for mode in ("infer", "train"):
        a, b = solve(scenes, pred, u0, b0, paper, mode=mode), solve(scenes, pred, u0, b0, other, mode=mode)
        assert torch.equal(a.controls, b.controls) and torch.equal(a.decisions, b.decisions) and torch.equal(a.final_cost, b.final_cost)
    a, b = solve_lane_starts(scenes, pred, u0, b0, paper), solve_lane_starts(scenes, pred, u0, b0, other)
    assert torch.equal(a.controls, b.controls) and torch.equal(a.decisions, b.decisions)
    binary = PlannerWeights(hard={"binary": 1.0}, learnable=False)  # w_bi does enter the decision step
    assert not torch.equal(solve(scenes, pred, u0, b0, paper).decisions, solve(scenes, pred, u0, b0, binary).decisions)


def test_a_leader_out_of_reach_over_the_horizon_does_not_hold_the_plan_below_the_limit():
    # a leader 209 m ahead at 23 m/s: at the lane's 30 m/s the ego closes 35 m in the 5 s horizon and
    # stays 170 m (> 2 s) behind, so its speed does not bind the plan
    far = make_straight_scene(25.0, neighbors=[(209.0, 0.0, 23.0)], lanes_available=(False, True, False), speed_limits=(30.0, 30.0, 30.0))
    ctx = PlannerContext.from_scene(far, constant_velocity_prediction(far))
    assert not bool(ctx.lv_mask[0, 1])
    plan = solve(far, constant_velocity_prediction(far), torch.zeros(1, 50, 2), torch.tensor([[0.0, 1.0, 0.0]]))
    assert float(plan.trajectory[0, -1, 3]) > 29.0
    # a stopped vehicle 200 m ahead is in reach (the ego would close 150 m), and so is one 50 m ahead at 23 m/s
    for x, vx in ((200.0, 0.0), (50.0, 23.0)):
        near = make_straight_scene(25.0, neighbors=[(x, 0.0, vx)], lanes_available=(False, True, False), speed_limits=(30.0, 30.0, 30.0))
        assert bool(PlannerContext.from_scene(near, constant_velocity_prediction(near)).lv_mask[0, 1])


def test_lane_starts_report_each_starts_outcome_and_the_winner_is_the_cheapest():
    # a slow leader ahead, the left lane free, no right lane: a start from keep and one from the left lane
    scene = make_straight_scene(20.0, neighbors=[(25.0, 0.0, 10.0)], lanes_available=(True, True, False))
    pred = constant_velocity_prediction(scene)
    res = solve_lane_starts(scene, pred, torch.zeros(1, pred.shape[2], 2), torch.tensor([[0.0, 1.0, 0.0]]))
    costs, alphas = res.start_costs[0], res.start_alphas[0]
    assert torch.isnan(costs[2]) and alphas[2] == 0  # no right lane, no start there
    assert torch.isfinite(costs[:2]).all()
    assert res.final_cost[0] == costs[:2].min()  # the winner is the cheapest start ...
    assert res.alpha_star[0] == alphas[int(costs[:2].argmin())]  # ... and its decision is the one returned
    single = solve(scene, pred, torch.zeros(1, pred.shape[2], 2), torch.tensor([[1.0, 0.0, 0.0]]))
    assert single.start_costs is None and torch.allclose(costs[0], single.final_cost[0])  # the left start alone

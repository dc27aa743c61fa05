"""`python -m lanechange.bench planner`: wall time of the optimiser.

(a) inference, batch 1, 10 iterations, no grad; (b) training, batch 32, 2 iterations, forward and
backward (gradients to u_init, b_init, the predictions and the learnable weights); (c)
``scipy.optimize.least_squares`` (trf, the project's analytic Jacobian) on the problem of (a), from
the same initial point, in the same run. Medians over ``--repeats``.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch

from lanechange.scene import Scene, constant_velocity_prediction, make_straight_scene


def add_arguments(parser) -> None:
    parser.add_argument("--repeats", type=int, default=20, help="timed repetitions per measurement (median reported)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads for the batch-32 training measurement")
    parser.add_argument("--infer-threads", type=int, default=1, help="torch intra-op threads for batch-1 inference and scipy")
    parser.add_argument("--scipy-repeats", type=int, default=3, help="repetitions of the scipy reference")


def _scene(i: int) -> Scene:
    rng = np.random.default_rng(i)
    nbs = [(20.0 + 5 * rng.random(), 0.0, 12.0), (-15.0 - 5 * rng.random(), 4.0, 24.0), (35.0, -4.0, 22.0), (60.0, 4.0, 25.0)]
    return make_straight_scene(float(rng.uniform(15, 25)), neighbors=nbs, speed_limits=(27.0, 25.0, 23.0))


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def run(args) -> dict:
    from lanechange.planner import RESIDUALS_PER_STEP, PlannerContext, PlannerWeights, solve
    from lanechange.planner.reference import scipy_least_squares
    from lanechange.planner.solver import initial_decisions

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(args.infer_threads)  # batch 1: ops too small to gain from threads
    try:
        T = 50
        scene1 = _scene(0)
        pred1 = constant_velocity_prediction(scene1)
        u1 = torch.zeros(1, T, 2)
        b1 = torch.tensor([[0.3, 0.5, 0.2]])
        weights = PlannerWeights()
        with torch.no_grad():
            res1 = solve(scene1, pred1, u1, b1, weights, mode="infer", iterations=10)
        infer_ms = _median_ms(lambda: solve(scene1, pred1, u1, b1, weights, mode="infer", iterations=10), args.repeats)

        scene32 = Scene.stack([_scene(i) for i in range(32)])
        pred32 = constant_velocity_prediction(scene32)

        def train_step():
            pred = pred32.clone().requires_grad_(True)
            u0 = torch.zeros(32, T, 2, requires_grad=True)
            b0 = torch.full((32, 3), 1 / 3, requires_grad=True)
            weights.zero_grad(set_to_none=True)
            res = solve(scene32, pred, u0, b0, weights, mode="train")
            loss = res.final_cost.mean() + res.trajectory[..., :2].square().mean()
            loss.backward()

        torch.set_num_threads(args.threads)
        train_ms = _median_ms(train_step, max(3, args.repeats // 2))
        torch.set_num_threads(args.infer_threads)

        # scipy reference: same residuals, same start, analytic Jacobian
        ctx = PlannerContext.from_scene(scene1.to(dtype=torch.float64), pred1.double())
        s0 = initial_decisions(b1.double(), ctx.lane_mask, T, 0.02).sqrt()
        sols = []

        def scipy_solve():
            sols.append(scipy_least_squares(ctx, u1.double(), s0, weights))

        scipy_ms = _median_ms(scipy_solve, args.scipy_repeats)
        sol = sols[-1]
        return {
            "infer_b1_ms": round(infer_ms, 3),
            "train_b32_ms": round(train_ms, 3),
            "scipy_b1_ms": round(scipy_ms, 3),
            "infer_iterations": 10,
            "train_iterations": 2,
            "T": T,
            "variables": 5 * T,
            "residuals": RESIDUALS_PER_STEP * T,
            "infer_final_cost": round(float(res1.final_cost[0]), 4),
            "scipy_final_cost": round(float(2 * sol.cost), 4),
            "scipy_nfev": int(sol.nfev),
            "threads_train": args.threads,
            "threads_infer": args.infer_threads,
            "targets_ms": {"infer_b1_ms": 10.0, "train_b32_ms": 150.0},
        }
    finally:
        torch.set_num_threads(prev_threads)

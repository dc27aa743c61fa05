"""The solver makes every tensor on its inputs' device: run with the default device set to ``meta``,
a tensor made without ``device=`` would land there and the first op mixing it with the CPU inputs
would raise. Solves under that default give the CPU solve's values."""

from __future__ import annotations

import contextlib

import pytest
import torch
from planner_scenes import random_b_init, random_batch

from lanechange.planner import PlannerWeights, compiled, solve, solve_lane_starts
from lanechange.scene import constant_velocity_prediction

T = 50


@contextlib.contextmanager
def default_device(device: str):
    torch.set_default_device(device)
    try:
        yield
    finally:
        torch.set_default_device(None)


def _problem(n=3, seed=4):
    scene = random_batch(n, seed=seed)
    return scene, constant_velocity_prediction(scene), torch.zeros(n, T, 2), random_b_init(scene, seed=seed)


def test_a_tensor_made_without_device_is_caught_by_the_meta_default():
    x = torch.ones(3)
    with default_device("meta"), contextlib.suppress(RuntimeError):
        torch.zeros(3) + x
        raise AssertionError("a meta tensor mixed with a CPU one without an error: the check below would prove nothing")


def test_inference_and_lane_starts_make_nothing_off_the_inputs_device():
    scene, pred, u, b = _problem()
    weights = PlannerWeights()
    ref, ref_starts = solve(scene, pred, u, b, weights), solve_lane_starts(scene, pred, u, b, weights)
    with default_device("meta"):
        res, starts = solve(scene, pred, u, b, weights), solve_lane_starts(scene, pred, u, b, weights)
    for got, want in ((res, ref), (starts, ref_starts)):
        assert got.controls.device.type == "cpu" and got.final_cost.device.type == "cpu"
        assert torch.equal(got.controls, want.controls) and torch.equal(got.decisions, want.decisions)


def test_training_forward_and_backward_make_nothing_off_the_inputs_device():
    scene, pred, u, b = _problem(2, seed=9)
    weights = PlannerWeights()
    grads = []
    for device in ("cpu", "meta"):
        p, u0 = pred.clone().requires_grad_(), u.clone().requires_grad_()
        weights.zero_grad(set_to_none=True)
        with default_device(device):
            res = solve(scene, p, u0, b, weights, mode="train")
            (res.final_cost.sum() + res.trajectory[..., :2].square().sum()).backward()
        grads.append((p.grad, u0.grad, weights.log_soft.grad))
    assert all(g.device.type == "cpu" for g in grads[1])
    assert all(torch.equal(a, b) for a, b in zip(*grads, strict=True))


def test_dipps_objective_and_cost_learner_make_nothing_off_the_inputs_device():
    from lanechange.planner.learned_weights import planner_weights
    from lanechange.scene import only_lane

    scene, pred, u, b = _problem(2, seed=5)
    scene = only_lane(scene, torch.zeros(2, dtype=torch.long))
    torch.manual_seed(0)
    weights = planner_weights("dipp")
    grads = []
    for device in ("cpu", "meta"):
        p = pred.clone().requires_grad_()
        weights.zero_grad(set_to_none=True)
        with default_device(device):
            res = solve(scene, p, u, b, weights, mode="train")
            res.trajectory[..., :2].square().sum().backward()
            infer = solve(scene, pred, u, b, weights)
        grads.append((res.controls, infer.controls, p.grad, *(q.grad for q in weights.parameters())))
    assert all(g.device.type == "cpu" for g in grads[1])
    assert all(torch.equal(a, b) for a, b in zip(*grads, strict=True))


@pytest.mark.slow
def test_the_opt_in_compiled_stages_give_the_eager_solve(monkeypatch):
    # slow: the first compiled solve compiles the stages (tens of seconds on the 2-core machine)
    scene, pred, u, b = _problem(2, seed=5)
    weights = PlannerWeights()
    eager = solve(scene, pred, u, b, weights)
    monkeypatch.setenv(compiled.ENV, "1")
    res = solve(scene, pred, u, b, weights)
    assert torch.equal(res.iterations, eager.iterations) and torch.equal(res.alpha_star, eager.alpha_star)
    torch.testing.assert_close(res.controls, eager.controls, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(res.final_cost, eager.final_cost, rtol=1e-5, atol=0.0)

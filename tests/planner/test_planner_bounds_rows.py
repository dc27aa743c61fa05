"""A steering in effect per row (ControlBounds.of_rows): a batch of scenes, each with its own, plans
every scene exactly as it is planned alone with its own bounds, and bad rows are refused."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from planner_scenes import random_b_init, random_batch

from lanechange.errors import PlannerInputError
from lanechange.planner import ControlBounds, SolverSettings, bound_violation, solve, solve_lane_starts, within_bounds
from lanechange.planner.bounds import feasible_controls, hold_at_bounds
from lanechange.scene import constant_velocity_prediction

B, T = 12, 50


def _rows() -> list[ControlBounds]:
    g = torch.Generator().manual_seed(4)
    return [ControlBounds().at(float(v)) for v in (torch.rand(B, generator=g) - 0.5) * 0.6]


def _inputs():
    scene = random_batch(B, seed=9)
    u = torch.zeros(B, T, 2)
    u[:, :, 1] = 0.3 * torch.sin(torch.arange(T) / 2.0)  # steerings the first-step and rate bounds must move
    return scene, constant_velocity_prediction(scene), u, random_b_init(scene, seed=2)


@pytest.mark.parametrize("lane_starts", [False, True])
def test_a_batch_with_a_steering_per_row_plans_each_scene_as_it_is_planned_alone(lane_starts):
    scene, preds, u0, b0 = _inputs()
    rows = _rows()
    plan = solve_lane_starts if lane_starts else solve
    together = plan(scene, preds, u0, b0, settings=SolverSettings.inference(bounds=ControlBounds.of_rows(rows)))
    for i in range(B):
        alone = plan(scene[i], preds[i : i + 1], u0[i : i + 1], b0[i : i + 1], settings=SolverSettings.inference(bounds=rows[i]))
        for f in ("controls", "trajectory", "decisions", "final_cost", "iterations", "converged", "failed"):
            assert torch.equal(getattr(alone, f)[0], getattr(together, f)[i]), (i, f)
        assert bool(within_bounds(together.controls[i : i + 1], rows[i])[0])
    first = together.controls[:, 0, 1]  # each row's first steering within the rate of its own steering in effect
    now = torch.tensor([r.steering_now for r in rows])
    assert bool(((first - now).abs() <= ControlBounds().steering_rate + 1e-6).all())


def test_the_bound_functions_treat_each_row_as_its_own_bounds_do():
    _, _, u, _ = _inputs()
    rows, both = _rows(), ControlBounds.of_rows(_rows())
    mapped = feasible_controls(u, both)
    g = torch.randn(B, 2 * T, generator=torch.Generator().manual_seed(1))
    A = torch.eye(2 * T).expand(B, -1, -1).clone()
    held_A, held_g = hold_at_bounds(A, g, mapped, both)
    for i in range(B):
        assert torch.equal(mapped[i], feasible_controls(u[i : i + 1], rows[i])[0])
        assert torch.equal(bound_violation(u, both)[i], bound_violation(u[i : i + 1], rows[i])[0])
        one_A, one_g = hold_at_bounds(A[i : i + 1], g[i : i + 1], mapped[i : i + 1], rows[i])
        assert torch.equal(held_A[i], one_A[0]) and torch.equal(held_g[i], one_g[0])
    assert not bool(within_bounds(u, both).any()) and bool(within_bounds(mapped, both).all())


def test_rows_that_do_not_fit_the_batch_or_each_other_are_refused():
    scene, preds, u0, b0 = _inputs()
    short = ControlBounds.of_rows(_rows()[:3])
    with pytest.raises(PlannerInputError, match="bounds give 3 rows their own steering in effect or group; the batch has 12"):
        solve(scene, preds, u0, b0, settings=SolverSettings.inference(bounds=short))
    with pytest.raises(ValueError, match="different ranges"):
        ControlBounds.of_rows([ControlBounds().at(0.0), dataclasses.replace(ControlBounds(), steering_rate=0.2).at(0.0)])
    with pytest.raises(ValueError, match="needs one steering in effect"):
        ControlBounds.of_rows([ControlBounds().at(0.0), ControlBounds()])
    with pytest.raises(PlannerInputError, match="must lie in the steering range"):
        dataclasses.replace(ControlBounds(), steering_now=(0.0, 0.9)).validated()
    assert short.rows([2, 0]).steering_now == (short.steering_now[2], short.steering_now[0])

"""Lane starts that stop once beaten (SolverSettings.stop_beaten_starts)."""

from __future__ import annotations

import pytest
import torch
from planner_scenes import random_batch
from repo import ROOT

import agents.difflane as difflane
from lanechange.errors import PlannerInputError
from lanechange.planner import SolverSettings, solve, solve_lane_starts
from lanechange.planner.solver import beaten_starts
from lanechange.scene import constant_velocity_prediction

T = 50


def test_a_running_start_is_beaten_only_by_a_lower_converged_cost_in_its_own_group():
    groups = torch.tensor([0, 0, 0, 0, 1, 1])
    cost = torch.tensor([5.0, 3.0, 4.0, 2.5, 2.0, 1.0])
    converged = torch.tensor([False, True, False, False, False, False])
    running = ~converged
    # rows 0 and 2 cost more than the converged row 1; row 3 is below it; group 1 has no converged row
    assert beaten_starts(groups, cost, converged, running).tolist() == [True, False, True, False, False, False]


def every_lane_start(n: int, seed: int):
    """The starts solve_lane_starts makes from lane vertices: one row per available lane of each scene."""
    scenes = random_batch(n, seed=seed)
    owners = torch.arange(n).repeat_interleave(3)
    lanes = torch.arange(3).repeat(n)
    keep = scenes.lane_mask[owners, lanes]
    owners, lanes = owners[keep], lanes[keep]
    rows = scenes[owners]
    return rows, constant_velocity_prediction(rows), torch.nn.functional.one_hot(lanes, 3).float(), owners


def test_beaten_starts_stop_early_and_the_rest_run_as_without_the_setting():
    scene, pred, b0, owners = every_lane_start(40, seed=11)
    u0 = torch.zeros(len(owners), T, 2)
    full = solve(scene, pred, u0, b0, settings=SolverSettings.inference(beta=1.0))
    fast = solve(scene, pred, u0, b0, settings=SolverSettings.inference(beta=1.0, stop_beaten_starts=True), groups=owners)
    stopped = full.converged & ~fast.converged
    assert stopped.sum() >= 20  # measured: 29 of the 97 starts stop once beaten
    assert (fast.iterations[stopped] < full.iterations[stopped]).all()
    assert fast.iterations.sum() <= 0.85 * full.iterations.sum()  # measured: 465 against 600
    # a start that runs to its end is not touched by the others stopping: the same plan exactly
    ran = fast.converged
    assert torch.equal(fast.controls[ran], full.controls[ran])
    assert torch.equal(fast.final_cost[ran], full.final_cost[ran])


def test_stopping_beaten_starts_keeps_every_decision_of_these_scenes():
    scenes = random_batch(40, seed=11)
    pred = constant_velocity_prediction(scenes)
    u0, keep = torch.zeros(40, T, 2), torch.tensor([[0.0, 1.0, 0.0]]).expand(40, 3)
    full = solve_lane_starts(scenes, pred, u0, keep, settings=SolverSettings.inference(beta=1.0))
    fast = solve_lane_starts(scenes, pred, u0, keep, settings=SolverSettings.inference(beta=1.0, stop_beaten_starts=True))
    assert torch.equal(fast.alpha_star, full.alpha_star)
    # where another start wins, it is a near tie of the same lane (measured: within 0.03%)
    assert torch.allclose(fast.final_cost, full.final_cost, rtol=1e-3)
    # each scene's batch runs as long as its longest start: never longer, and shorter in some scenes
    assert (fast.start_iterations.amax(1) <= full.start_iterations.amax(1)).all()
    assert (fast.start_iterations.amax(1) < full.start_iterations.amax(1)).sum() >= 5
    assert (full.iterations <= full.start_iterations.amax(1)).all()


def test_groups_must_be_one_long_index_per_row():
    scenes = random_batch(2, seed=0)
    pred = constant_velocity_prediction(scenes)
    with pytest.raises(PlannerInputError, match="groups has shape"):
        solve(scenes, pred, torch.zeros(2, T, 2), torch.full((2, 3), 1 / 3), groups=torch.zeros(3, dtype=torch.long))
    with pytest.raises(PlannerInputError, match=r"groups values must lie in 0..1"):
        solve(scenes, pred, torch.zeros(2, T, 2), torch.full((2, 3), 1 / 3), groups=torch.tensor([0, 2]))


@pytest.mark.parametrize("bad", ["false", 1, None])
def test_the_agent_option_must_be_a_bool(bad):
    with pytest.raises(ValueError, match="stop_beaten_starts must be true or false"):
        difflane.DiffLaneAgent(checkpoint=ROOT / "models" / "difflane-small.pt", stop_beaten_starts=bad)

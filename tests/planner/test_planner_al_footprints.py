"""The augmented-Lagrangian constraints hold the footprints that lanechange.plan_checks tests: the
collision constraint holds turned boxes apart, the road-edge constraint keeps the corners on the road."""

from __future__ import annotations

import math

import pytest
import torch

from lanechange.plan_checks import box_corners, boxes_overlap, plan_violations
from lanechange.planner import PlannerContext, PlannerWeights, SolverSettings, solve_lane_starts
from lanechange.planner import augmented_lagrangian as al
from lanechange.planner.objective import geometry_of, sqrt_weights, step_constants
from lanechange.scene import constant_velocity_prediction, make_straight_scene

T = 50
AL = SolverSettings.inference(beta=1.0, constraints="augmented-lagrangian")
PENALTY = SolverSettings.inference(beta=1.0)


def _constraint_values(scene, pred, states) -> dict[str, torch.Tensor]:
    ctx = PlannerContext.from_scene(scene, pred)
    sc = step_constants(ctx, sqrt_weights(None, ctx.dtype), geometry_of(None))
    return al.constraint_values(states, sc)


def test_collision_constraint_holds_wherever_turned_footprints_overlap():
    # one neighbour at random offsets and headings around the ego's random poses: every overlap of
    # the two 5 x 2 m boxes has c > 0 (the constraint never passes an overlapping plan)
    g = torch.Generator().manual_seed(0)
    scene = make_straight_scene(10.0, neighbors=[(0.0, 0.0, 10.0)])
    n = 4000
    pred = constant_velocity_prediction(scene)[:, :, :1].repeat(1, 1, n, 1)
    pred[0, 0, :, 0] = (torch.rand(n, generator=g) - 0.5) * 16
    pred[0, 0, :, 1] = (torch.rand(n, generator=g) - 0.5) * 10
    pred[0, 0, :, 2] = (torch.rand(n, generator=g) - 0.5) * 2 * math.pi
    states = torch.zeros(1, n, 4)
    states[0, :, 2] = (torch.rand(n, generator=g) - 0.5) * 1.2  # the ego turned by up to 0.6 rad
    states[0, :, 3] = 10.0
    c = _constraint_values(scene, pred, states)["collision"][0]
    size = torch.tensor([5.0, 2.0]).expand(n, 2)
    overlap = boxes_overlap(box_corners(states[0, :, :3], size), box_corners(pred[0, 0, :, :3], size))
    assert int(overlap.sum()) > 300  # the sample reaches overlaps
    assert bool((c[overlap] > 0).all()), float(c[overlap].min())
    # two aligned 5 x 2 m cars: semi-axes 5 sqrt(2) = 7.07 m and 2.9 m (the hinge's 7 m and 2.9 m)
    aligned = torch.zeros(1, 2, 4)
    aligned[0, :, 3] = 10.0
    pred_aligned = constant_velocity_prediction(scene)[:, :, :2].clone()
    pred_aligned[0, 0, :, :] = torch.tensor([[5.0 * math.sqrt(2.0), 0.0, 0.0], [0.0, 2.9, 0.0]])
    c_aligned = _constraint_values(scene, pred_aligned, aligned)["collision"][0]
    assert torch.allclose(c_aligned, torch.tensor([0.0, 0.0]), atol=1e-4), c_aligned


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_road_edge_constraint_is_the_corners_excess_beyond_the_edge(side):
    # the ego in an edge lane, turned towards the edge: c is the outermost corner's offset beyond it,
    # as plan_checks measures it (positive before the ego's side reaches the edge)
    scene = make_straight_scene(15.0, lanes_available=(side < 0, True, side > 0))
    pred = constant_velocity_prediction(scene)[:, :, :9]  # one step per state below
    y = torch.linspace(0.0, 1.6, 9) * side
    heading = torch.full_like(y, 0.3 * side)
    states = torch.stack((torch.zeros_like(y), y, heading, torch.full_like(y, 15.0)), -1)[None]
    c = _constraint_values(scene, pred, states)["road_edge"][0]
    corners = box_corners(states[0, :, :3], torch.tensor([5.0, 2.0]).expand(9, 2))  # (9, 4, 2)
    expect = (corners[..., 1] * side).amax(-1) - 2.0  # the current lane's outer edge at +-2 m
    assert torch.allclose(c, expect, atol=1e-5), (c, expect)
    assert bool((c[y.abs() + 1.0 < 2.0] > 0).any())  # a corner over the edge with the side still on the road


def _turned_obstacle_scene():
    """The ego at 15 m/s in the middle lane; a stopped car in the left lane 30 m ahead, predicted turned
    by 0.8 rad so that its corner reaches into the ego's lane (its centre is 3.2 m to the left)."""
    scene = make_straight_scene(15.0, neighbors=[(30.0, 3.2, 0.0)])
    pred = constant_velocity_prediction(scene)
    pred[0, 0, :, 2] = 0.8
    return scene, pred


def test_al_plan_keeps_clear_of_a_turned_predicted_footprint_the_penalty_plan_overlaps():
    scene, pred = _turned_obstacle_scene()
    weights = PlannerWeights(learnable=False)
    b0 = torch.tensor([[0.05, 0.9, 0.05]])
    soft = solve_lane_starts(scene, pred, torch.zeros(1, T, 2), b0, weights, settings=PENALTY)
    hard = solve_lane_starts(scene, pred, torch.zeros(1, T, 2), b0, weights, settings=AL)
    assert bool(plan_violations(scene, soft.trajectory, pred)["collision"][0])  # the hinge's ellipse lets it pass
    checks = plan_violations(scene, hard.trajectory, pred)
    assert not any(bool(v[0]) for v in checks.values()), checks
    assert not bool(hard.failed[0])

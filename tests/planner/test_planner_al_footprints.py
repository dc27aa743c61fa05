"""The augmented-Lagrangian road-edge constraint is on the ego's corners, as lanechange.plan_checks tests them."""

from __future__ import annotations

import pytest
import torch

from lanechange.plan_checks import box_corners
from lanechange.planner import PlannerContext, SolverSettings
from lanechange.planner import augmented_lagrangian as al
from lanechange.planner.objective import geometry_of, sqrt_weights, step_constants
from lanechange.scene import constant_velocity_prediction, make_straight_scene

T = 50
AL = SolverSettings.inference(beta=1.0, constraints="augmented-lagrangian")


def _constraint_values(scene, pred, states) -> dict[str, torch.Tensor]:
    ctx = PlannerContext.from_scene(scene, pred)
    sc = step_constants(ctx, sqrt_weights(None, ctx.dtype), geometry_of(None))
    return al.constraint_values(states, sc)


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

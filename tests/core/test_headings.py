"""Footprint headings: the turn between two boxes, and headings held within a car's curvature."""

import math

import torch

from lanechange.headings import MAX_CURVATURE, box_turn, turn_bounded_headings


def test_box_turn_wraps_to_a_half_turn():
    got = box_turn(torch.tensor([0.3, math.pi + 0.3, -math.pi + 0.3, math.pi / 2, -math.pi / 2 - 0.1]))
    assert torch.allclose(got, torch.tensor([0.3, 0.3, 0.3, -math.pi / 2, math.pi / 2 - 0.1]), atol=1e-6)


def test_a_vehicle_that_barely_moves_barely_turns_whichever_way_its_steps_point():
    steps = torch.tensor([[0.02, 0.03], [-0.01, 0.04], [0.0, -0.03], [0.03, 0.02]]).repeat(5, 1)  # (20, 2) a wobble
    xy = steps.cumsum(0)
    got = turn_bounded_headings(xy, torch.zeros(2), torch.tensor(0.0))
    travelled = torch.linalg.vector_norm(steps, dim=-1).cumsum(0)
    assert (got.abs() <= MAX_CURVATURE * travelled + 1e-6).all()
    assert float(got.abs().max()) < 0.3  # the predictor's own heading: the last step's direction, 0.59 rad


def test_a_straight_path_keeps_its_heading_and_a_reachable_turn_is_followed():
    xy = torch.stack((torch.arange(1, 51, dtype=torch.float32) * 2.0, torch.zeros(50)), -1)
    assert torch.equal(turn_bounded_headings(xy, torch.zeros(2), torch.tensor(0.0)), torch.zeros(50))
    backwards = turn_bounded_headings(-xy, torch.zeros(2), torch.tensor(0.0))  # reversing: the box keeps its axis
    assert backwards.abs().max() < 1e-6
    radius = 10.0  # a quarter circle of radius 10 m (curvature 0.1, below the bound), 1 m steps
    angle = torch.arange(1, 16) / radius
    arc = torch.stack((radius * angle.sin(), radius * (1 - angle.cos())), -1)
    got = turn_bounded_headings(arc, torch.zeros(2), torch.tensor(0.0))
    chord_direction = angle - 0.5 / radius  # each step's chord points half a step back along the arc
    assert torch.allclose(got, chord_direction, atol=1e-4)

"""Headings of vehicle footprints: how far one box is turned against another, and the headings along
a predicted path held within the curvature a car can turn."""

from __future__ import annotations

import math

import torch

MAX_CURVATURE = 0.27
"""1/m: a little above the tightest turn of the testbed's traffic (highway-env's vehicles at their
steering limit, pi/3, turn at 0.26 per metre) and of a passenger car's turning circle."""


def box_turn(delta: torch.Tensor) -> torch.Tensor:
    """The heading difference ``delta`` (rad) wrapped to [-pi/2, pi/2): how far one footprint is turned
    against another (a box turned by pi is the same box)."""
    return torch.remainder(delta + math.pi / 2, math.pi) - math.pi / 2


def turn_bounded_headings(
    xy: torch.Tensor, start_xy: torch.Tensor, start_heading: torch.Tensor, max_curvature: float = MAX_CURVATURE
) -> torch.Tensor:
    """Headings (..., T) along the paths ``xy`` (..., T, 2) from ``start_xy`` (..., 2) at ``start_heading``
    (...): at each step the heading turns toward the direction of the step's displacement (forward or
    backward along the box's axis) by at most ``max_curvature`` times the displacement's length, so a
    vehicle that barely moves barely turns."""
    prev = torch.cat((start_xy.unsqueeze(-2), xy[..., :-1, :]), dim=-2)
    d = xy - prev
    length = torch.linalg.vector_norm(d, dim=-1)
    direction = torch.atan2(d[..., 1], d[..., 0])
    heading, out = start_heading, []
    for t in range(xy.shape[-2]):
        most = max_curvature * length[..., t]
        heading = heading + torch.minimum(torch.maximum(box_turn(direction[..., t] - heading), -most), most)
        out.append(heading)
    return torch.stack(out, -1)

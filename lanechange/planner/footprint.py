"""A vehicle's footprint, an oriented box: its corners, and the axis-aligned box that bounds it."""

from __future__ import annotations

import torch

from .terms.base import const_tensor


def box_corners(pose: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """The four corners (..., 4, 2) of boxes at ``pose`` (..., >= 3: x, y, heading) of ``size`` (..., 2: length, width),
    in the order front-left, front-right, rear-right, rear-left."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    hl, hw = size[..., 0] / 2, size[..., 1] / 2
    signs = const_tensor(((1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)), pose.dtype, pose.device)
    lon = signs[:, 0] * hl[..., None]  # (..., 4)
    lat = signs[:, 1] * hw[..., None]
    x = pose[..., 0, None] + lon * c[..., None] - lat * s[..., None]
    y = pose[..., 1, None] + lon * s[..., None] + lat * c[..., None]
    return torch.stack((x, y), -1)


def bounding_half_sides(heading: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """(..., 2) the half-sides along x and y of the axis-aligned box that bounds a footprint of
    half-length and half-width ``half`` (..., 2) turned by ``heading`` (...)."""
    cos, sin = torch.cos(heading).abs(), torch.sin(heading).abs()
    hl, hw = half[..., 0], half[..., 1]
    return torch.stack((hl * cos + hw * sin, hl * sin + hw * cos), -1)

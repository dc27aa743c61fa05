"""DIPP's red-light term: ``sqrt(w) max(0, x - (x_stop - 3 m))`` while the light is red (the ego's
centre past a point 3 m before the stop line; DIPP measures the distance along its route from the
speeds, here the ego frame's x, the route's direction on the testbed's straight roads)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..base import Row, StateTerm, Weight

STOP_BEFORE = 3.0  # m: DIPP's stop point before the line


class DIPPRedLightConstants(NamedTuple):
    stop: torch.Tensor  # (B, 1) x of the stop point
    w: torch.Tensor  # (B, 1) sqrt(w) where the light is red, else 0


class DIPPRedLight(StateTerm):
    rows = (Row("red_light", "hinge"),)
    weights = (Weight("red_light", 10.0, False, "DIPP's red-light cost (fixed)"),)

    def constants(self, ctx, shared, geometry) -> DIPPRedLightConstants:
        w = shared.sw["red_light"] * ctx.stop_active.to(shared.dtype)
        return DIPPRedLightConstants((ctx.stop_x - STOP_BEFORE)[:, None], w[:, None])

    def residual(self, g, c):
        over = g.p[..., 0] - c.stop
        return [over.clamp_min(0.0) * c.w], over

    def jacobian(self, g, c, over):
        zero = torch.zeros_like(over)
        return [torch.stack(((over > 0) * c.w, zero, zero, zero), -1)]

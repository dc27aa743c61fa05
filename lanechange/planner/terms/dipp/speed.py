"""DIPP's speed term: ``sqrt(w) (v - v_limit)``, v_limit the route's speed limit (DIPP: the highest
limit along its reference line)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..base import Row, StateTerm, Weight
from .comfort import INITIAL

ROUTE = 1  # the route's lane slot (lanechange.scene.only_lane)


class SpeedConstants(NamedTuple):
    limit: torch.Tensor  # (B, 1) the route's speed limit
    w: torch.Tensor  # 0-dim sqrt(w)


class RouteSpeed(StateTerm):
    rows = (Row("speed", "error"),)
    weights = (Weight("speed", INITIAL, True, "DIPP's speed cost"),)

    def constants(self, ctx, shared, geometry) -> SpeedConstants:
        return SpeedConstants(ctx.speed_limit[:, ROUTE : ROUTE + 1], shared.sw["speed"])

    def residual(self, g, c):
        return [(g.v - c.limit) * c.w], None

    def jacobian(self, g, c, saved):
        w = c.w * torch.ones_like(g.v)
        zero = torch.zeros_like(g.v)
        return [torch.stack((zero, zero, zero, w), -1)]

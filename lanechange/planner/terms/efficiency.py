"""Efficiency with per-lane speed limits (paper Eq. 16), two rows per lane: ``sqrt(w_velo) (v_x -
v_top)``, v_top the highest limit of the candidate lanes (capped at a red light by
:func:`red_light_speed_cap` in the lanes its stop line holds), and the speeding hinge ``sqrt(w_velo) G max(0, v_x - v_limit_k)``
(G = ``PlannerGeometry.speeding_gain``). Why two rows: the objective's module docstring."""

from __future__ import annotations

from typing import NamedTuple

import torch

from lanechange.dynamics import DT

from ..config import PlannerGeometry
from ..context import PlannerContext
from .base import LaneTerm, Row, Weight


def red_light_speed_cap(ctx: PlannerContext, geometry: PlannerGeometry, dt: float = DT) -> torch.Tensor:
    """(B,) the highest constant speed the ego could hold over the whole horizon and still stop at
    ``geometry.red_decel`` before the stop line (``inf`` where no red light is active): the root v of
    ``v T dt + v^2 / (2 red_decel) = D``, D the distance from the front bumper to the line less the
    stop margin (0 where D <= 0)."""
    decel = geometry.red_decel
    room = (ctx.stop_x - ctx.x0[:, 0] - ctx.ego_length / 2 - geometry.stop_margin).clamp_min(0.0)
    horizon_s = ctx.horizon * dt
    cap = decel * (torch.sqrt(horizon_s * horizon_s + 2 * room / decel) - horizon_s)
    return torch.where(ctx.stop_active, cap, torch.full_like(cap, float("inf")))


def efficiency_reference(ctx: PlannerContext, geometry: PlannerGeometry, dt: float = DT) -> torch.Tensor:
    """(B,) the speed the efficiency term pulls every lane towards: the highest speed an available
    lane allows, its limit capped while the light is red by :func:`red_light_speed_cap` in the
    lanes the stop line holds (every lane; the current lane only for the end of a lane,
    ``PlannerContext.stop_lane_only``). With a signal this is the highest limit, capped."""
    limits = torch.where(ctx.lane_mask, ctx.speed_limit, torch.zeros_like(ctx.speed_limit))
    capped = torch.minimum(limits, red_light_speed_cap(ctx, geometry, dt)[:, None])
    held = ~ctx.stop_lane_only[:, None] | (torch.arange(3, device=limits.device) == 1)
    return torch.where(held, capped, limits).amax(-1)


class EfficiencyConstants(NamedTuple):
    w_eff: torch.Tensor  # (B, 1, 3) sqrt(w_velo) where the lane exists
    w_eff_col: torch.Tensor  # (B, T, 3, 1) the same, expanded: d row / d v_x
    w_speeding: torch.Tensor  # (B, 1, 3) G sqrt(w_velo) where the lane exists
    speed_limit: torch.Tensor  # (B, 1, 3) each lane's limit
    speed_top: torch.Tensor  # (B, 1, 1) the common reference (efficiency_reference)


class Efficiency(LaneTerm):
    rows = (Row("efficiency", "reference", "speed"), Row("efficiency", "speeding", "speed"))
    weights = (Weight("efficiency", 0.1, True, "w_velo"),)

    def constants(self, ctx, shared, geometry) -> EfficiencyConstants:
        w_eff = (shared.lane_m * shared.sw["efficiency"])[:, None]
        return EfficiencyConstants(
            w_eff=w_eff,
            w_eff_col=w_eff[..., None].expand(shared.B, shared.T, 3, 1),
            w_speeding=geometry.speeding_gain * w_eff,
            speed_limit=ctx.speed_limit[:, None],
            speed_top=efficiency_reference(ctx, geometry)[:, None, None],
        )

    def residual(self, g, c):
        eff = (g.vx - c.speed_top) * c.w_eff  # (B,T,3)
        over_limit = g.vx - c.speed_limit
        speeding = over_limit.clamp_min(0.0) * c.w_speeding
        return [], [eff[..., None], speeding[..., None]], over_limit

    def jacobian(self, g, c, over_limit):
        return [], [c.w_eff_col, ((over_limit > 0) * c.w_speeding)[..., None]]

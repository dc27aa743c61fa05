"""Red light (paper Eq. 17): ``sqrt(w_red) s softplus((x + l/2 + v^2 / (2 d) - x_target) / s)`` while
the signal is red: the hinge on the point where the ego would stop braking at d, its corner
smoothed over s = ``red_smooth`` (a sharp hinge has no gradient until entered).

d is ``red_decel``, or the deceleration the stop needs from now where that is more, up to
``red_decel_max`` (:func:`stop_deceleration`). While the stop before the line is within reach,
x_target is the stop line less ``stop_margin``. A stop out of reach (the line closer than the ego
can stop at ``red_decel_max``, or reached by the front bumper and not yet passed by the rear one:
:func:`lanechange.planner.context.stop_line_active`) cannot be kept behind the line, and a hinge
that every plan violates rewards any lever that lowers x, steering off the road or reversing
included. There x_target is where the ego stops braking at d from now, ``x_0 + l/2 + v_0^2 / (2 d)``,
plus ``stop_margin`` and twice s, so that a plan braking at d lies on the hinge's flat part: the
plan brakes straight to a stop and never accelerates through the line (the efficiency term's
reference is 0 there, :func:`lanechange.planner.terms.efficiency.red_light_speed_cap`). The
reasons and the episodes behind them: docs/design-notes.md.

A stop line that holds the current lane only (the end of a lane, ``PlannerContext.stop_lane_only``)
holds a plan only while the ego's centre is in that lane: the row is multiplied by the gate
``sigmoid((w / 2 - sqrt(o^2 + s_g^2)) / s_g)``, o the plan's offset to the lane's centreline, w its
width, s_g = ``lane_gate_smooth``; about 1 in the lane, 1/2 on its edge, 0 in the next lane. A
signal's line (every other) holds every lane, with the gate exactly 1.

As a constraint (:mod:`lanechange.planner.augmented_lagrangian`): ``c = x + l/2 + v^2 / (2 d) - x_target``
(m) where the light is red; for a line that holds one lane, ``G (c + 1) - 1`` with G the gate: c in
the lane, -1 m (satisfied) outside it."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from ..augmented_lagrangian import ConstraintShift, al_jacobian, al_residual
from .base import Row, StateTerm, Weight

INACTIVE = -1e6  # m: the constraint value where no red light is active
OUTSIDE_LANE = -1.0  # m: the constraint value a lane-only line tends to outside its lane


class RedLightConstants(NamedTuple):
    red_offset: torch.Tensor  # (B, 1) l / 2 - x_target
    w_red: torch.Tensor  # (B, 1) sqrt(w_red) where the light is red and the line not behind the ego
    smooth: float  # s
    decel: torch.Tensor  # (B, 1) d
    active: torch.Tensor  # (B, 1) bool: the light is red and the line not behind the ego
    al: ConstraintShift | None = None  # the augmented-Lagrangian row, None: the penalty hinge
    lane_gate: LaneGateConstants | None = None  # None: no element has a line that holds one lane


class LaneGateConstants(NamedTuple):
    """The gate of a stop line that holds the current lane only (slot 1 of the offsets)."""

    lane_only: torch.Tensor  # (B, 1) bool
    half_width: torch.Tensor  # (B, 1) half the current lane's width
    smooth: float  # s_g


def lane_gate(g, gate: LaneGateConstants) -> tuple[torch.Tensor, torch.Tensor]:
    """The gate G (B, T) of a lane-only stop line and dG / d(x, y) (B, T, 2): 1 exactly (derivative
    0) where the element's line holds every lane."""
    off = g.off[..., 1]
    dist = torch.sqrt(off * off + gate.smooth * gate.smooth)
    z = torch.sigmoid((gate.half_width - dist) / gate.smooth)
    dz = (-z * (1 - z) / gate.smooth * off / dist)[..., None] * g.n[:, :, 1]
    one = torch.ones_like(z)
    return torch.where(gate.lane_only, z, one), torch.where(gate.lane_only[..., None], dz, torch.zeros_like(dz))


def stop_deceleration(ctx, geometry) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) d, the hinge's braking deceleration, and (B,) bool, whether the stop before the target is
    out of reach: d is the deceleration that stops the front bumper at the target from now, at least
    ``red_decel`` and at most ``red_decel_max``; out of reach where even that is too little, or the
    front bumper has reached the line."""
    front = ctx.x0[:, 0] + ctx.ego_length / 2
    v0 = ctx.x0[:, 3].clamp_min(0.0)
    room = ctx.stop_x - geometry.stop_margin - front
    needed = v0 * v0 / (2 * room.clamp_min(1e-6))
    out_of_reach = (needed > geometry.red_decel_max) | (ctx.stop_x <= front)
    return needed.clamp(geometry.red_decel, geometry.red_decel_max), out_of_reach


class RedLight(StateTerm):
    rows = (Row("red_light", "hinge"),)
    weights = (Weight("red_light", 200.0, False, "w_stop"),)

    def constants(self, ctx, shared, geometry) -> RedLightConstants:
        decel, out_of_reach = stop_deceleration(ctx, geometry)
        ahead = ctx.ego_length / 2 - ctx.stop_x + geometry.stop_margin  # l / 2 - (x_stop - margin)
        v0 = ctx.x0[:, 3].clamp_min(0.0)
        slack = geometry.stop_margin + 2 * geometry.red_smooth
        stop_now = -(ctx.x0[:, 0] + v0 * v0 / (2 * decel) + slack)  # l / 2 - (front + v0^2 / 2d + slack)
        return RedLightConstants(
            red_offset=torch.where(out_of_reach, stop_now, ahead)[:, None],
            w_red=(shared.sw["red_light"] * ctx.stop_active.to(shared.dtype))[:, None],
            smooth=geometry.red_smooth,
            decel=decel[:, None],
            active=ctx.stop_active[:, None],
            lane_gate=self._gate(ctx, geometry),
        )

    @staticmethod
    def _gate(ctx, geometry) -> LaneGateConstants | None:
        lane_only = ctx.stop_active & ctx.stop_lane_only
        if not bool(lane_only.any()):
            return None
        return LaneGateConstants(lane_only[:, None], ctx.lane_width[:, 1:2] / 2, geometry.lane_gate_smooth)

    def residual(self, g, c):
        if c.al is not None:
            return al_residual(self, g, c)
        vpos = g.v.clamp_min(0.0)
        over = (g.p[..., 0] + vpos * vpos / (2 * c.decel) + c.red_offset) / c.smooth
        hinge = c.smooth * F.softplus(over) * c.w_red
        if c.lane_gate is None:
            return [hinge], (vpos, over, None)
        gate, d_gate = lane_gate(g, c.lane_gate)
        return [hinge * gate], (vpos, over, (hinge, gate, d_gate))

    def jacobian(self, g, c, saved):
        if c.al is not None:
            return al_jacobian(self, g, c, saved)
        vpos, over, gated = saved
        sig_red = torch.sigmoid(over) * c.w_red  # (B,T)
        if gated is None:
            return [torch.stack((sig_red, torch.zeros_like(sig_red), torch.zeros_like(sig_red), sig_red * vpos / c.decel), -1)]
        hinge, gate, d_gate = gated
        dx = sig_red * gate + hinge * d_gate[..., 0]
        dy = hinge * d_gate[..., 1]
        return [torch.stack((dx, dy, torch.zeros_like(dx), sig_red * gate * vpos / c.decel), -1)]

    def constraint(self, g, c) -> tuple[torch.Tensor, tuple]:
        """c (B, T) in m: the braking stop point beyond the target where the light is red, else -1e6
        (for a line that holds one lane: blended towards -1 m as the ego leaves the lane)."""
        vpos = g.v.clamp_min(0.0)
        value = g.p[..., 0] + vpos * vpos / (2 * c.decel) + c.red_offset
        if c.lane_gate is None:
            return torch.where(c.active, value, INACTIVE), (vpos, None)
        gate, d_gate = lane_gate(g, c.lane_gate)
        blended = torch.where(c.lane_gate.lane_only, gate * (value - OUTSIDE_LANE) + OUTSIDE_LANE, value)
        return torch.where(c.active, blended, INACTIVE), (vpos, (value, gate, d_gate))

    def constraint_jacobian(self, g, c, saved) -> torch.Tensor:
        vpos, gated = saved
        on = c.active.to(vpos.dtype).expand_as(vpos)
        zero = torch.zeros_like(on)
        if gated is None:
            return torch.stack((on, zero, zero, on * vpos / c.decel), -1)
        value, gate, d_gate = gated
        lift = torch.where(c.lane_gate.lane_only, value - OUTSIDE_LANE, zero) * on  # dG multiplies (c + 1)
        return torch.stack((on * gate + lift * d_gate[..., 0], lift * d_gate[..., 1], zero, on * gate * vpos / c.decel), -1)

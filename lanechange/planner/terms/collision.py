"""Collision (paper Eq. 15-16): ``sqrt(w_col) (L_x / 2) max(0, 1 - rho^2)``, rho the normalised
distance to the nearest interacting agent (an ellipse L_x x L_y around it: the half-sizes of ego and
agent plus ``gap_lon`` / ``gap_lat``; ``gap_lon`` plus ``headway_s`` times the ego's current speed
where that is set). For an agent ahead in the ego's path now the longitudinal
offset is clamped at >= 0 (inside the ellipse the hinge pushes back or sideways, never through); an
agent behind in the ego's path is left out (it follows the ego and brakes for it).

As a constraint (:mod:`lanechange.planner.augmented_lagrangian`): ``c = (L_x / 2) (1 - rho^2)`` (m)
of the nearest interacting agent, on an ellipse that holds the two footprints apart as they are
turned. With the ego at heading theta and the agent at its predicted heading phi, the box that
bounds every offset at which their footprints overlap has the half-sides ``a = (l/2) |cos| + (w/2)
|sin|`` plus the same of the agent, and ``b = (l/2) |sin| + (w/2) |cos|`` plus the agent's; the
ellipse of semi-axes ``sqrt(2) a + g_x`` and ``sqrt(2) b + g_y`` holds that box's corners, and
``g_x, g_y >= 0`` are what ``gap_lon`` / ``gap_lat`` add beyond sqrt(2) times the aligned half-sums
(0 and 0.07 m for two 5 x 2 m cars, whose aligned ellipse has the semi-axes 7.07 m and 2.9 m
against the hinge's 7 m and 2.9 m). The ego's heading enters c through a and b."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from ..augmented_lagrangian import ConstraintShift, al_jacobian, al_residual
from ..footprint import bounding_half_sides
from .base import Row, StateTerm, Weight

SQRT2 = math.sqrt(2.0)


class CollisionConstants(NamedTuple):
    obs_pos: torch.Tensor  # (B, T, N, 2) every neighbour (N may be 0)
    obs_lo: torch.Tensor  # (B, 1, N, 2) lower bound of the offset: 0 longitudinally for a vehicle ahead in the path
    obs_inv_l: torch.Tensor  # (B, 1, N, 2) 1 / L_x, 1 / L_y
    obs_mask: torch.Tensor  # (B, 1, N) bool
    obs_grad: torch.Tensor  # (B, 1, N, 2) sqrt(w_col) (1 / L_x, L_x / L_y^2): d r_col / d p per offset
    obs_w: torch.Tensor  # (B, N) sqrt(w_col) L_x / 2
    one: torch.Tensor  # (B, T, 1) ones
    obs_half: torch.Tensor  # (B, N) L_x / 2
    obs_extent: torch.Tensor  # (B, T, N, 2) the agent's half-sides (x, y) at its predicted heading
    ego_half: torch.Tensor  # (B, 1, 2) the ego's half-length and half-width
    footprint_gap: torch.Tensor  # (B, 1, N, 2) g_x, g_y of the footprint ellipse
    al: ConstraintShift | None = None  # the augmented-Lagrangian row, None: the penalty hinge


class Collision(StateTerm):
    rows = (Row("collision", "hinge"),)
    weights = (Weight("collision", 200.0, False, "w_safe"),)

    def constants(self, ctx, shared, geometry) -> CollisionConstants:
        sw = shared.sw
        lx = (ctx.ego_length[:, None] + ctx.obs_size[..., 0]) / 2 + geometry.gap_lon  # (B,N)
        if geometry.headway_s:
            lx = lx + geometry.headway_s * ctx.x0[:, 3:4].clamp(min=0)
        ly = (ctx.ego_width[:, None] + ctx.obs_size[..., 1]) / 2 + geometry.gap_lat
        gaps = torch.stack((lx - (ctx.ego_length[:, None] + ctx.obs_size[..., 0]) / 2, torch.full_like(ly, geometry.gap_lat)), -1)
        inf = torch.full_like(lx, float("inf"))
        zero = torch.zeros_like(lx)
        side = ctx.obs_side  # +1 / -1: in the ego's path now, ahead / behind; 0: elsewhere
        return CollisionConstants(
            obs_pos=ctx.obs_pos.transpose(1, 2),
            obs_lo=torch.stack((torch.where(side > 0, zero, -inf), -inf), -1)[:, None],
            obs_inv_l=torch.stack((1 / lx, 1 / ly), -1)[:, None],
            # a vehicle behind the ego in its path is left out: it follows the ego (and brakes for it);
            # its predicted future running into the ego made the plan dodge sideways, off the road
            obs_mask=(ctx.obs_mask & (side >= 0))[:, None],
            obs_grad=(sw["collision"] * torch.stack((1 / lx, lx / (ly * ly)), -1))[:, None],
            obs_w=sw["collision"] * lx / 2,
            one=torch.ones(shared.B, shared.T, 1, dtype=shared.dtype, device=shared.device),
            obs_half=lx / 2,
            obs_extent=bounding_half_sides(ctx.obs_heading.transpose(1, 2), ctx.obs_size[:, None] / 2),
            ego_half=torch.stack((ctx.ego_length, ctx.ego_width), -1)[:, None] / 2,
            footprint_gap=(torch.stack((lx, ly), -1) - SQRT2 * (torch.stack((lx, ly), -1) - gaps)).clamp_min(0.0)[:, None],
        )

    def residual(self, g, c):
        if c.al is not None:
            return al_residual(self, g, c)
        if not c.obs_pos.shape[2]:
            return [c.one[..., 0] * 0], None
        cdiff = torch.maximum(c.obs_pos - g.pp[:, :, 0], c.obs_lo)  # (B,T,N,2)
        z = cdiff * c.obs_inv_l
        rho2 = torch.where(c.obs_mask, (z * z).sum(-1), 1e6)
        rho2_min, idx = rho2.min(dim=-1)  # (B,T)
        return [torch.gather(c.obs_w, 1, idx) * (1 - rho2_min).clamp_min(0.0)], (cdiff, rho2_min, idx)

    def jacobian(self, g, c, saved):
        if c.al is not None:
            return al_jacobian(self, g, c, saved)
        if saved is None:
            return [F.pad(torch.zeros_like(g.p), (0, 2))]
        cdiff, rho2_min, idx = saved
        g_sel = torch.gather(cdiff * c.obs_grad, 2, idx[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
        return [F.pad(torch.where((rho2_min < 1)[..., None], g_sel, 0.0), (0, 2))]

    def constraint(self, g, c):
        """c (B, T) in m: (L_x / 2) (1 - rho^2) of the nearest interacting agent on the footprint
        ellipse (about -1e6 L_x / 2 where none)."""
        if not c.obs_pos.shape[2]:
            return c.one[..., 0] * -1e6, None
        cdiff = torch.maximum(c.obs_pos - g.pp[:, :, 0], c.obs_lo)  # (B,T,N,2)
        axes = SQRT2 * (bounding_half_sides(g.th, c.ego_half)[:, :, None] + c.obs_extent) + c.footprint_gap
        z = cdiff / axes
        rho2 = torch.where(c.obs_mask, (z * z).sum(-1), 1e6)
        rho2_min, idx = rho2.min(dim=-1)  # (B,T)
        return torch.gather(c.obs_half, 1, idx) * (1 - rho2_min), (z, axes, idx)

    def constraint_jacobian(self, g, c, saved):
        if saved is None:
            return F.pad(torch.zeros_like(g.p), (0, 2))
        z, axes, idx = saved
        pick = idx[..., None, None].expand(-1, -1, 1, 2)
        z_n, axes_n = torch.gather(z, 2, pick).squeeze(2), torch.gather(axes, 2, pick).squeeze(2)  # (B,T,2)
        s = torch.gather(c.obs_half, 1, idx)[..., None]  # c = s (1 - rho^2), rho^2 = |z|^2, z = offset / axes
        d_p = 2 * s * z_n / axes_n  # the offset falls as p rises
        d_axes = 2 * s * z_n * z_n / axes_n  # a larger ellipse raises c
        cos, sin = g.cos, g.sin
        half_l, half_w = c.ego_half.unbind(-1)  # (B,1)
        da = -half_l * torch.sign(cos) * sin + half_w * torch.sign(sin) * cos  # d a_ego / d theta
        db = half_l * torch.sign(sin) * cos - half_w * torch.sign(cos) * sin
        d_heading = SQRT2 * (d_axes[..., 0] * da + d_axes[..., 1] * db)
        return torch.cat((d_p, d_heading[..., None], torch.zeros_like(d_heading)[..., None]), -1)

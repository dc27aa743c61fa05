"""Collision (paper Eq. 15-16): ``sqrt(w_col) (L_x / 2) max(0, 1 - rho^2)``, rho the normalised
distance to the nearest interacting agent (an ellipse L_x x L_y around it: the half-sizes of ego and
agent plus ``gap_lon`` / ``gap_lat``; ``gap_lon`` plus ``headway_s`` times the ego's current speed
where that is set). For an agent ahead in the ego's path now the longitudinal
offset is clamped at >= 0 (inside the ellipse the hinge pushes back or sideways, never through); an
agent behind in the ego's path is left out (it follows the ego and brakes for it).

As a constraint (:mod:`lanechange.planner.augmented_lagrangian`): ``c = (L_x / 2) (1 - rho^2)`` (m)
of the nearest interacting agent."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from ..augmented_lagrangian import ConstraintShift, al_jacobian, al_residual
from .base import Row, StateTerm, Weight


class CollisionConstants(NamedTuple):
    obs_pos: torch.Tensor  # (B, T, N, 2) every neighbour (N may be 0)
    obs_lo: torch.Tensor  # (B, 1, N, 2) lower bound of the offset: 0 longitudinally for a vehicle ahead in the path
    obs_inv_l: torch.Tensor  # (B, 1, N, 2) 1 / L_x, 1 / L_y
    obs_mask: torch.Tensor  # (B, 1, N) bool
    obs_grad: torch.Tensor  # (B, 1, N, 2) sqrt(w_col) (1 / L_x, L_x / L_y^2): d r_col / d p per offset
    obs_w: torch.Tensor  # (B, N) sqrt(w_col) L_x / 2
    one: torch.Tensor  # (B, T, 1) ones
    obs_half: torch.Tensor  # (B, N) L_x / 2
    obs_grad_c: torch.Tensor  # (B, 1, N, 2) (1 / L_x, L_x / L_y^2): d c / d p per offset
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
            obs_grad_c=torch.stack((1 / lx, lx / (ly * ly)), -1)[:, None],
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
        """c (B, T) in m: (L_x / 2) (1 - rho^2) of the nearest interacting agent (about -1e6 L_x / 2 where none)."""
        if not c.obs_pos.shape[2]:
            return c.one[..., 0] * -1e6, None
        cdiff = torch.maximum(c.obs_pos - g.pp[:, :, 0], c.obs_lo)  # (B,T,N,2)
        z = cdiff * c.obs_inv_l
        rho2 = torch.where(c.obs_mask, (z * z).sum(-1), 1e6)
        rho2_min, idx = rho2.min(dim=-1)  # (B,T)
        return torch.gather(c.obs_half, 1, idx) * (1 - rho2_min), (cdiff, idx)

    def constraint_jacobian(self, g, c, saved):
        if saved is None:
            return F.pad(torch.zeros_like(g.p), (0, 2))
        cdiff, idx = saved
        return F.pad(torch.gather(cdiff * c.obs_grad_c, 2, idx[..., None, None].expand(-1, -1, 1, 2)).squeeze(2), (0, 2))

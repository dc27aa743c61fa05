"""DIPP's safety term at its ten key frames: ``sqrt(w) max(0, s_eps - |p - p_j|)``, j the nearest (by
distance) predicted vehicle that is ahead of the ego along the route and laterally within
``l_eps = (w_ego + w_j) / 2 + 0.5`` of it, ``s_eps = (l_ego + l_j) / 2 + 5``; 0 at the other steps
and where no vehicle qualifies. Ahead and lateral are measured in the route's frame at the ego: the
longitudinal offset along the route's tangent there, the lateral one as the difference of the two
offsets to the route's centreline (DIPP's Frenet coordinates; the choice of j is not differentiated)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..base import Row, StateTerm, Weight, nearest_segment
from .speed import ROUTE

KEY_FRAMES = (0, 2, 5, 9, 14, 19, 24, 29, 39, 49)
LATERAL_MARGIN = 0.5  # m, added to the half-widths
LONGITUDINAL_MARGIN = 5.0  # m, added to the half-lengths
NONE = 100.0  # m: DIPP's distance of a vehicle that does not qualify


class SafetyConstants(NamedTuple):
    obs_pos: torch.Tensor  # (B, T, N, 2)
    obs_off: torch.Tensor  # (B, T, N) each vehicle's offset to the route's centreline
    l_eps: torch.Tensor  # (B, 1, N)
    s_eps: torch.Tensor  # (B, N)
    obs_mask: torch.Tensor  # (B, 1, N) bool
    w_key: torch.Tensor  # (1, T) sqrt(w) at the key frames, 0 elsewhere


class DIPPSafety(StateTerm):
    rows = (Row("safety", "gap"),)
    weights = (Weight("safety", 10.0, False, "DIPP's safety cost (fixed)"),)

    def constants(self, ctx, shared, geometry) -> SafetyConstants:
        B, T, N = shared.B, shared.T, ctx.obs_pos.shape[1]
        obs_pos = ctx.obs_pos.transpose(1, 2)  # (B,T,N,2)
        seg = shared.segment_constants._replace(one=torch.ones(B, T * N, 1, dtype=shared.dtype, device=shared.device))
        off, _ = nearest_segment(obs_pos.reshape(B, T * N, 2), seg)
        key = torch.zeros(1, T, dtype=shared.dtype, device=shared.device)
        key[:, [k for k in KEY_FRAMES if k < T]] = 1.0
        return SafetyConstants(
            obs_pos=obs_pos,
            obs_off=off[..., ROUTE].view(B, T, N),
            l_eps=((ctx.ego_width[:, None] + ctx.obs_size[..., 1]) / 2 + LATERAL_MARGIN)[:, None],
            s_eps=(ctx.ego_length[:, None] + ctx.obs_size[..., 0]) / 2 + LONGITUDINAL_MARGIN,
            obs_mask=ctx.obs_mask[:, None],
            w_key=key * shared.sw["safety"],
        )

    def residual(self, g, c):
        if not c.obs_pos.shape[2]:
            return [torch.zeros_like(g.v)], None
        rel = c.obs_pos - g.p[:, :, None]  # (B,T,N,2): p_j - p
        tangent = torch.stack((g.t_x[:, :, ROUTE], g.t_y[:, :, ROUTE]), -1)[:, :, None]  # (B,T,1,2)
        ahead = (rel * tangent).sum(-1) > 0
        beside = (g.off[:, :, ROUTE, None] - c.obs_off).abs() < c.l_eps
        dist = torch.linalg.vector_norm(rel, dim=-1)
        dist = torch.where(ahead & beside & c.obs_mask, dist, NONE)
        d_min, idx = dist.min(-1)  # (B,T)
        gap = torch.gather(c.s_eps, 1, idx) - d_min
        return [gap.clamp_min(0.0) * c.w_key], (rel, d_min, idx, gap)

    def jacobian(self, g, c, saved):
        zero = torch.zeros_like(g.v)
        if saved is None:
            return [torch.stack((zero, zero, zero, zero), -1)]
        rel, d_min, idx, gap = saved
        rel_sel = torch.gather(rel, 2, idx[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)  # (B,T,2)
        scale = torch.where(gap > 0, c.w_key / d_min.clamp_min(1e-9), 0.0)  # d(-|p - p_j|)/dp = (p_j - p) / d
        d_p = rel_sel * scale[..., None]
        return [torch.stack((d_p[..., 0], d_p[..., 1], zero, zero), -1)]

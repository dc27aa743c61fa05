"""Road edges (not in the paper): ``sqrt(w_edge) (max(0, d_L + w/2 - W_L/2 - s_L) + max(0, W_R/2 - d_R
+ w/2 - s_R))``, the ego's sides beyond the outer edge of the leftmost (offset d_L, width W_L) or
rightmost (d_R, W_R) candidate lane, by more than the ego is now (s_L, s_R). Without it the
collision hinge can push a plan sideways off the road (at red lights with queues).

As a constraint (:mod:`lanechange.planner.augmented_lagrangian`): ``c`` (m) the larger of the two
sides' excess beyond their edge (less the ego's current excess)."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from ..augmented_lagrangian import ConstraintShift, al_jacobian, al_residual
from ..context import lateral_offsets
from .base import Row, StateTerm, Weight, const_tensor


class RoadEdgeConstants(NamedTuple):
    edge_lanes: torch.Tensor  # (B, 1, 2) the leftmost and rightmost existing lane
    edge_offset: torch.Tensor  # (B, 1, 2) w / 2 - W / 2 of those lanes, less the ego's current excess
    edge_sign: torch.Tensor  # (2,) (1, -1): the left edge is crossed at d > 0, the right at d < 0
    w: torch.Tensor  # sqrt(w_edge)
    al: ConstraintShift | None = None  # the augmented-Lagrangian row, None: the penalty hinge


class RoadEdge(StateTerm):
    rows = (Row("road_edge", "hinge"),)
    weights = (Weight("road_edge", 200.0, False, "not in the paper: keeps plans on the candidate lanes"),)

    def constants(self, ctx, shared, geometry) -> RoadEdgeConstants:
        B, dtype, dev = shared.B, shared.dtype, shared.device
        edge_lanes = torch.stack((torch.where(ctx.lane_mask[:, 0], 0, 1), torch.where(ctx.lane_mask[:, 2], 2, 1)), -1)  # (B,2)
        edge_offset = (ctx.ego_width / 2)[:, None] - torch.gather(ctx.lane_width, 1, edge_lanes) / 2  # (B,2)
        edge_sign = const_tensor((1.0, -1.0), dtype, dev)
        # as far beyond an edge as the ego is now is allowed (usually 0): the edge term at the ego's
        # current position, so a DIPP reference lane next to the ego does not put it off the road
        with torch.no_grad():
            ego_off = lateral_offsets(torch.zeros(B, 1, 2, dtype=dtype, device=dev), shared.segments)[..., 0]  # (B,3)
            edge_slack = (torch.gather(ego_off, 1, edge_lanes) * edge_sign + edge_offset).clamp_min(0.0)
        return RoadEdgeConstants(edge_lanes[:, None], (edge_offset - edge_slack)[:, None], edge_sign, shared.sw["road_edge"])

    def residual(self, g, c):
        if c.al is not None:
            return al_residual(self, g, c)
        B, T = g.p.shape[:2]
        edge_idx = c.edge_lanes.expand(B, T, 2)
        e = torch.gather(g.off, 2, edge_idx) * c.edge_sign + c.edge_offset  # (B,T,2) > 0: beyond the edge
        return [e.clamp_min(0.0).sum(-1) * c.w], (edge_idx, e)

    def jacobian(self, g, c, saved):
        if c.al is not None:
            return al_jacobian(self, g, c, saved)
        edge_idx, e = saved
        n_edge = torch.gather(g.n, 2, edge_idx[..., None].expand(-1, -1, -1, 2))  # (B,T,2,2): d off / d p = n
        return [F.pad((((e > 0) * c.edge_sign)[..., None] * n_edge).sum(-2) * c.w, (0, 2))]

    def constraint(self, g, c):
        """c (B, T) in m: the larger excess of the ego's sides beyond their edge."""
        B, T = g.p.shape[:2]
        edge_idx = c.edge_lanes.expand(B, T, 2)
        e = torch.gather(g.off, 2, edge_idx) * c.edge_sign + c.edge_offset  # (B,T,2)
        value, side = e.max(-1)
        return value, (edge_idx, side)

    def constraint_jacobian(self, g, c, saved):
        edge_idx, side = saved
        lane = torch.gather(edge_idx, 2, side[..., None])  # (B,T,1)
        n_edge = torch.gather(g.n, 2, lane[..., None].expand(-1, -1, -1, 2)).squeeze(2)  # (B,T,2)
        return F.pad(n_edge * c.edge_sign[side][..., None], (0, 2))

"""Road edges (not in the paper): ``sqrt(w_edge) (max(0, d_L + w/2 - W_L/2 - s_L) + max(0, W_R/2 - d_R
+ w/2 - s_R))``, the ego's sides beyond the outer edge of the leftmost (offset d_L, width W_L) or
rightmost (d_R, W_R) candidate lane, by more than the ego is now (s_L, s_R). Without it the
collision hinge can push a plan sideways off the road (at red lights with queues).

As a constraint (:mod:`lanechange.planner.augmented_lagrangian`): ``c`` (m) the largest excess of
the ego's corners beyond their edge, less the ego's current corner excess. A corner's offset along
the edge lane's normal n is ``d + lon sin(psi) + lat cos(psi)`` (lon = +-l/2, lat = +-w/2, psi the
heading against the lane), so the outermost corner on either side is ``s d + (l/2) |sin(psi)| + (w/2)
cos(psi)`` with s the edge's sign: a turned ego puts a front or rear corner over the edge before its
side."""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from ..augmented_lagrangian import ConstraintShift, al_jacobian, al_residual
from ..context import lateral_offsets
from ..footprint import box_corners
from .base import Row, StateTerm, Weight, const_tensor


class RoadEdgeConstants(NamedTuple):
    edge_lanes: torch.Tensor  # (B, 1, 2) the leftmost and rightmost existing lane
    edge_offset: torch.Tensor  # (B, 1, 2) w / 2 - W / 2 of those lanes, less the ego's current excess
    edge_sign: torch.Tensor  # (2,) (1, -1): the left edge is crossed at d > 0, the right at d < 0
    w: torch.Tensor  # sqrt(w_edge)
    corner_offset: torch.Tensor  # (B, 1, 2) -W / 2 of the edge lanes, less the ego's current corner excess
    half_size: torch.Tensor  # (B, 1, 1, 2) l / 2, w / 2 of the ego
    al: ConstraintShift | None = None  # the augmented-Lagrangian row, None: the penalty hinge


class RoadEdge(StateTerm):
    rows = (Row("road_edge", "hinge"),)
    weights = (Weight("road_edge", 200.0, False, "not in the paper: keeps plans on the candidate lanes"),)

    def constants(self, ctx, shared, geometry) -> RoadEdgeConstants:
        B, dtype, dev = shared.B, shared.dtype, shared.device
        edge_lanes = torch.stack((torch.where(ctx.lane_mask[:, 0], 0, 1), torch.where(ctx.lane_mask[:, 2], 2, 1)), -1)  # (B,2)
        half_width = torch.gather(ctx.lane_width, 1, edge_lanes) / 2  # (B,2) of the edge lanes
        edge_offset = (ctx.ego_width / 2)[:, None] - half_width
        edge_sign = const_tensor((1.0, -1.0), dtype, dev)
        half_size = torch.stack((ctx.ego_length, ctx.ego_width), -1) / 2  # (B,2)
        # as far beyond an edge as the ego is now is allowed (usually 0): the edge term at the ego's
        # current position, so a DIPP reference lane next to the ego does not put it off the road
        with torch.no_grad():
            ego_off = lateral_offsets(torch.zeros(B, 1, 2, dtype=dtype, device=dev), shared.segments)[..., 0]  # (B,3)
            edge_slack = (torch.gather(ego_off, 1, edge_lanes) * edge_sign + edge_offset).clamp_min(0.0)
            corners = box_corners(torch.zeros(B, 3, dtype=dtype, device=dev), 2 * half_size)  # (B,4,2) the ego's corners now
            corner_off = torch.gather(lateral_offsets(corners, shared.segments), 1, edge_lanes[..., None].expand(-1, -1, 4))
            corner_slack = (corner_off * edge_sign[:, None]).amax(-1).sub(half_width).clamp_min(0.0)  # (B,2)
        return RoadEdgeConstants(
            edge_lanes[:, None],
            (edge_offset - edge_slack)[:, None],
            edge_sign,
            shared.sw["road_edge"],
            corner_offset=(-half_width - corner_slack)[:, None],
            half_size=half_size[:, None, None],
        )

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
        """c (B, T) in m: the largest excess of the ego's corners beyond their edge."""
        B, T = g.p.shape[:2]
        edge_idx = c.edge_lanes.expand(B, T, 2)
        n = torch.gather(g.n, 2, edge_idx[..., None].expand(-1, -1, -1, 2))  # (B,T,2,2) the edge lanes' normals
        sin_psi = g.cos[..., None] * n[..., 0] + g.sin[..., None] * n[..., 1]  # (B,T,2): heading . n
        cos_psi = torch.gather(g.along, 2, edge_idx)  # heading . tangent
        half_l, half_w = c.half_size.unbind(-1)
        side = torch.gather(g.off, 2, edge_idx) * c.edge_sign + half_w * cos_psi + c.corner_offset  # (B,T,2)
        e = torch.stack((side + half_l * sin_psi, side - half_l * sin_psi), -1)  # (B,T,2 edges,2 ends)
        value, which = e.flatten(2).max(-1)
        return value, (n, sin_psi, cos_psi, which)

    def constraint_jacobian(self, g, c, saved):
        n, sin_psi, cos_psi, which = saved
        edge = (which // 2)[..., None]  # (B,T,1): 0 left, 1 right
        end = 1 - 2 * (which % 2).to(n.dtype)  # +1: the end whose corner gains lon sin(psi), -1 the other
        half_l, half_w = c.half_size[..., 0, 0], c.half_size[..., 0, 1]  # (B,1)
        n_e = torch.gather(n, 2, edge[..., None].expand(-1, -1, -1, 2)).squeeze(2)  # (B,T,2)
        sin_e, cos_e = torch.gather(sin_psi, 2, edge).squeeze(2), torch.gather(cos_psi, 2, edge).squeeze(2)
        d_heading = end * half_l * cos_e - half_w * sin_e  # d(sin psi)/d theta = cos psi, d(cos psi)/d theta = -sin psi
        d_p = n_e * c.edge_sign[edge.squeeze(2)][..., None]
        return torch.cat((d_p, d_heading[..., None], torch.zeros_like(d_heading)[..., None]), -1)

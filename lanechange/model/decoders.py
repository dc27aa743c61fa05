"""Decoders: K joint futures (neighbour trajectories and ego controls), scores and decisions."""

from __future__ import annotations

import torch
from torch import nn

from lanechange import dynamics
from lanechange.model.config import PredictorConfig
from lanechange.model.layers import masked_max, mlp
from lanechange.scene import DT, LANE_SLOTS, Scene

MASKED_LOGIT = -1e9  # exp(-1e9) is exactly 0 in float32/64: masked lanes get probability 0


def bound_controls(raw: torch.Tensor, cfg: PredictorConfig) -> torch.Tensor:
    """Squash raw (..., 2) outputs into acc in [acc_min, acc_max], steer in [-steer_max, steer_max].

    Acceleration uses ``acc_max * tanh`` above zero and ``-acc_min * tanh`` below, so a zero
    output means zero acceleration while the asymmetric range is kept.
    """
    a, steer = raw.unbind(-1)
    t = torch.tanh(a)
    acc = torch.where(a >= 0, cfg.acc_max * t, -cfg.acc_min * t)
    return torch.stack((acc, cfg.steer_max * torch.tanh(steer)), dim=-1)


def heading_from_positions(xy: torch.Tensor, start_xy: torch.Tensor, start_heading: torch.Tensor, min_step: float = 0.05) -> torch.Tensor:
    """Heading (..., T) as the direction of each step's displacement; where an agent moves less
    than ``min_step`` metres in a step it keeps its previous heading. NaN-free gradients."""
    prev = torch.cat((start_xy.unsqueeze(-2), xy[..., :-1, :]), dim=-2)
    d = xy - prev
    moving = torch.linalg.vector_norm(d.detach(), dim=-1) > min_step
    safe = torch.where(moving.unsqueeze(-1), d, torch.ones_like(d))
    angle = torch.atan2(safe[..., 1], safe[..., 0])
    # carry the last moving heading forward (cummax over the index of the last moving step)
    steps = torch.arange(xy.shape[-2], device=xy.device).expand_as(moving)
    last = torch.where(moving, steps, torch.full_like(steps, -1)).cummax(dim=-1).values
    carried = torch.gather(angle, -1, last.clamp(min=0))
    return torch.where(last >= 0, carried, start_heading.unsqueeze(-1).expand_as(angle))


class FutureDecoder(nn.Module):
    """K joint futures from the fused agent tokens and a learned embedding per future.

    Neighbours: a per-step velocity residual on top of constant velocity, integrated into
    positions (B, K, N, T, 3) with headings from the displacements. Ego: bounded controls
    (B, K, T, 2) rolled out by :func:`lanechange.dynamics.rollout` into (B, K, T, 4).
    """

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        d, self.cfg = cfg.d_model, cfg
        self.mode = nn.Parameter(torch.randn(cfg.K, d) * 0.5)
        self.neighbor_head = mlp(d, 2 * d, cfg.T * 2, cfg.dropout)
        self.ego_head = mlp(d, 2 * d, cfg.T * 2, cfg.dropout)
        for head in (self.neighbor_head, self.ego_head):  # start near constant velocity / zero control
            nn.init.normal_(head[-1].weight, std=1e-3)
            nn.init.zeros_(head[-1].bias)

    def forward(self, agents: torch.Tensor, scene: Scene) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        b, k, t = agents.shape[0], cfg.K, cfg.T
        per_mode = agents.unsqueeze(1) + self.mode[None, :, None, :]  # (B, K, A, d)
        # neighbours
        now = scene.neighbor_history[:, :, -1]  # (B, N, 5)
        dv = cfg.speed_scale * self.neighbor_head(per_mode[:, :, 1:]).reshape(b, k, -1, t, 2)
        velocity = now[:, None, :, None, 3:5] + dv
        xy = now[:, None, :, None, 0:2] + torch.cumsum(velocity * DT, dim=-2)
        start_xy = now[:, None, :, 0:2].expand(b, k, -1, 2)
        heading = heading_from_positions(xy, start_xy, now[:, None, :, 2].expand(b, k, -1))
        present = scene.neighbor_mask[:, None, :, None, None].to(xy.dtype)
        neighbor = torch.cat((xy, heading.unsqueeze(-1)), dim=-1) * present
        # ego
        controls = bound_controls(self.ego_head(per_mode[:, :, 0]).reshape(b, k, t, 2), cfg)
        x0 = scene.ego_state.unsqueeze(1).expand(b, k, 4).reshape(b * k, 4)
        ego = dynamics.rollout(x0, controls.reshape(b * k, t, 2)).reshape(b, k, t, 4)
        return neighbor, controls, ego


class TrajectoryEncoder(nn.Module):
    """Encode (detached) predicted trajectories: ego (B, K, T, 4) and neighbours (B, K, N, T, 3)."""

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        d, self.cfg = cfg.d_model, cfg
        self.ego = mlp(cfg.T * 4, d, d)
        self.neighbor = mlp(cfg.T * 3, d, d)

    def forward(self, ego: torch.Tensor, neighbor: torch.Tensor, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
        ps, ss = self.cfg.pos_scale, self.cfg.speed_scale
        ego = ego.detach()
        ego_feats = torch.stack((ego[..., 0] / ps, ego[..., 1] / ps, ego[..., 2], ego[..., 3] / ss), dim=-1)
        rel = neighbor.detach()[..., :2] - scene.neighbor_history[:, None, :, None, -1, 0:2]
        nb_feats = torch.cat((rel / ps, neighbor.detach()[..., 2:3]), dim=-1)
        return self.ego(ego_feats.flatten(-2)), self.neighbor(nb_feats.flatten(-2))


class ScoreDecoder(nn.Module):
    """A logit per future from its ego trajectory and its neighbours' (max-pooled over present
    neighbours, each combined with its agent token). Returns (B, K)."""

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.head = mlp(2 * d, d, 1, cfg.dropout)

    def forward(self, ego_traj: torch.Tensor, nb_traj: torch.Tensor, agents: torch.Tensor, neighbor_mask: torch.Tensor) -> torch.Tensor:
        k = ego_traj.shape[1]
        ego = ego_traj + agents[:, None, 0]
        nb = nb_traj + agents[:, None, 1:]
        pooled = masked_max(nb, neighbor_mask[:, None].expand(-1, k, -1), dim=2)
        return self.head(torch.cat((ego, pooled), dim=-1)).squeeze(-1)


LANE_END_FEATURES = 2


def lane_end_features(scene: Scene, pos_scale: float) -> torch.Tensor:
    """(B, 3, 2) per lane slot: whether that lane ends ahead (``Scene.lane_end_ahead``: the current
    slot's) and the stop line's distance ahead over ``pos_scale`` there; zeros for the other slots
    and where no lane ends."""
    ends = scene.lane_end_ahead.to(scene.stop_line.dtype)  # (B,)
    out = torch.zeros(scene.batch_size, LANE_SLOTS, LANE_END_FEATURES, dtype=scene.stop_line.dtype, device=scene.stop_line.device)
    out[:, 1, 0] = ends
    out[:, 1, 1] = ends * scene.stop_line[:, 0] / pos_scale
    return out


def lateral_offsets(ego: torch.Tensor, scene: Scene) -> torch.Tensor:
    """Signed lateral offset (in lane widths) of each future's final ego position to each lane's
    nearest centreline point: (B, K, 3). Positive = the ego ends left of that centreline."""
    end = ego.detach()[..., -1, :2]  # (B, K, 2)
    pts = scene.lanes  # (B, 3, P, 3)
    d = end[:, :, None, None, :] - pts[:, None, :, :, :2]  # (B, K, 3, P, 2)
    nearest = torch.linalg.vector_norm(d, dim=-1).argmin(dim=-1, keepdim=True)  # (B, K, 3, 1)
    d = torch.gather(d, 3, nearest[..., None].expand(-1, -1, -1, -1, 2)).squeeze(3)
    h = torch.gather(pts[..., 2].unsqueeze(1).expand(-1, end.shape[1], -1, -1), 3, nearest).squeeze(3)
    lateral = -d[..., 0] * torch.sin(h) + d[..., 1] * torch.cos(h)
    return lateral / scene.lane_width.clamp(min=1.0).unsqueeze(1)


class DecisionDecoder(nn.Module):
    """A softmax over the lane slots {-1, 0, +1} for each future.

    Each (future, lane) logit comes from the future's ego trajectory features, the ego token, the
    lane's token after attending to the traffic, the future's score and the ego's final lateral
    offset to that lane; with ``cfg.decision_lane_end`` also from the lane's
    :func:`lane_end_features`. Unavailable lanes get probability exactly 0. Returns (logits, probs),
    each (B, K, 3).
    """

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.lane_end = cfg.decision_lane_end
        self.head = mlp(3 * d + 2 + (LANE_END_FEATURES if self.lane_end else 0), d, 1, cfg.dropout)

    def forward(
        self,
        ego_traj: torch.Tensor,
        ego_token: torch.Tensor,
        lanes: torch.Tensor,
        score_probs: torch.Tensor,
        lateral: torch.Tensor,
        lane_mask: torch.Tensor,
        lane_end: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``lane_end`` (B, 3, LANE_END_FEATURES): :func:`lane_end_features`, read where the config asks for them."""
        b, k, _ = ego_traj.shape
        s = lanes.shape[1]
        parts = [
            ego_traj[:, :, None].expand(-1, -1, s, -1),
            ego_token[:, None, None].expand(-1, k, s, -1),
            lanes[:, None].expand(-1, k, -1, -1),
            score_probs.detach()[:, :, None, None].expand(-1, -1, s, 1),
            lateral.unsqueeze(-1),
        ]
        if self.lane_end:
            if lane_end is None:
                raise ValueError("DecisionDecoder: this head reads the lane-end features; pass lane_end")
            parts.append(lane_end[:, None].expand(-1, k, -1, -1))
        feats = torch.cat(parts, dim=-1)
        logits = self.head(feats).squeeze(-1).masked_fill(~lane_mask[:, None], MASKED_LOGIT)
        return logits, torch.softmax(logits, dim=-1)

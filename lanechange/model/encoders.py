"""Encoders: the agent history encoder and the local map encoder (lanes and stop line)."""

from __future__ import annotations

import torch
from torch import nn

from lanechange.model.config import PredictorConfig
from lanechange.model.layers import mlp
from lanechange.scene import LANE_SLOTS, Scene

AGENT_STEP_FEATURES = 7  # x, y, cos h, sin h, vx, vy, valid
LANE_POINT_FEATURES = 6  # x, y, cos h, sin h, speed limit, width
STOP_LINE_FEATURES = 4  # x, y, red, present
LANE_WIDTH_SCALE = 4.0


class AgentHistoryEncoder(nn.Module):
    """Per-step MLP then a GRU over the history; its final state is joined with the current
    step's features (a skip path: the present state matters most), the size and the ego flag.

    Input ``history`` (B, A, H, 5) with ``mask`` (B, A, H); masked steps are zeroed and flagged
    invalid, so their content never matters. Output (B, A, d).
    """

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.step = mlp(AGENT_STEP_FEATURES, d, d)
        self.gru = nn.GRU(d, d, batch_first=True)
        self.out = nn.Sequential(nn.Linear(d + AGENT_STEP_FEATURES + 2 + 2, d), nn.ReLU(), nn.Linear(d, d), nn.LayerNorm(d))

    def step_features(self, history: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Normalised per-step features (..., H, 7), zero at masked steps."""
        ps, ss = self.cfg.pos_scale, self.cfg.speed_scale
        h = history[..., 2]
        feats = torch.stack(
            (history[..., 0] / ps, history[..., 1] / ps, torch.cos(h), torch.sin(h), history[..., 3] / ss, history[..., 4] / ss), dim=-1
        )
        valid = mask.unsqueeze(-1).to(feats.dtype)
        return torch.cat((feats * valid, valid), dim=-1)

    def forward(self, history: torch.Tensor, mask: torch.Tensor, size: torch.Tensor, is_ego: torch.Tensor) -> torch.Tensor:
        b, a, steps, _ = history.shape
        feats = self.step_features(history, mask)
        x = self.step(feats).reshape(b * a, steps, -1)
        _, last = self.gru(x)  # (1, B*A, d)
        last = last[0].reshape(b, a, -1)
        flag = torch.stack((is_ego, ~is_ego), dim=-1).to(last.dtype).expand(b, a, 2)
        return self.out(torch.cat((last, feats[:, :, -1], size / self.cfg.size_scale, flag), dim=-1))


class MapEncoder(nn.Module):
    """PointNet-style lane tokens (point MLP, max over points, plus a slot embedding) and one
    stop-line token. Returns tokens (B, 3 + 1, d) and their attention validity (B, 4).

    Masked lanes are invalid except the current lane (slot 1), which is always kept valid so that
    attention rows never go empty; the stop-line token is always valid and carries a presence flag.
    """

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.point = mlp(LANE_POINT_FEATURES, d, d)
        self.lane_out = nn.Sequential(nn.Linear(d, d), nn.LayerNorm(d))
        self.slot = nn.Parameter(torch.randn(LANE_SLOTS, d) * 0.1)
        self.stop = nn.Sequential(mlp(STOP_LINE_FEATURES, d, d), nn.LayerNorm(d))

    def forward(self, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
        ps, ss = self.cfg.pos_scale, self.cfg.speed_scale
        lanes = scene.lanes  # (B, 3, P, 3)
        p = lanes.shape[2]
        per_lane = torch.stack((scene.lane_speed_limit / ss, scene.lane_width / LANE_WIDTH_SCALE), dim=-1)  # (B, 3, 2)
        h = lanes[..., 2]
        point_feats = torch.cat(
            (
                torch.stack((lanes[..., 0] / ps, lanes[..., 1] / ps, torch.cos(h), torch.sin(h)), dim=-1),
                per_lane.unsqueeze(2).expand(-1, -1, p, -1),
            ),
            dim=-1,
        )
        lane_tokens = self.lane_out(self.point(point_feats).max(dim=2).values + self.slot)
        lane_valid = scene.lane_mask.clone()
        lane_valid[:, 1] = True
        red = (scene.signal_red & scene.stop_line_mask).to(lanes.dtype)
        present = scene.stop_line_mask.to(lanes.dtype)
        stop_feats = torch.stack((scene.stop_line[:, 0] / ps * present, scene.stop_line[:, 1] / ps * present, red, present), dim=-1)
        stop_token = self.stop(stop_feats).unsqueeze(1)
        tokens = torch.cat((lane_tokens, stop_token), dim=1)
        valid = torch.cat((lane_valid, torch.ones_like(lane_valid[:, :1])), dim=1)
        return tokens, valid

"""Interaction: agent-to-agent self-attention, agent-to-map and map-to-agent cross-attention."""

from __future__ import annotations

import torch
from torch import nn

from lanechange.model.config import PredictorConfig
from lanechange.model.layers import AttentionBlock


class Interaction(nn.Module):
    """Fuse agent tokens (B, A, d) with map tokens (B, M, d).

    Agents first attend to each other (``layers`` blocks, absent neighbours masked as keys), then
    to the map (``map_layers`` blocks); the two results are concatenated and projected, as in
    DIPP. The map tokens then attend back to the fused agents, so each lane token knows the
    traffic on it (used by the decision decoder). Returns (agents (B, A, d), map (B, M, d)).
    """

    def __init__(self, cfg: PredictorConfig) -> None:
        super().__init__()
        d, args = cfg.d_model, (cfg.d_model, cfg.heads, cfg.dropout, cfg.ff_mult)
        self.agent_agent = nn.ModuleList(AttentionBlock(*args) for _ in range(cfg.layers))
        self.agent_map = nn.ModuleList(AttentionBlock(*args) for _ in range(cfg.map_layers))
        self.fuse = nn.Sequential(nn.Linear(2 * d, d), nn.ReLU(), nn.Linear(d, d), nn.LayerNorm(d))
        self.map_agent = AttentionBlock(*args)

    def forward(
        self, agents: torch.Tensor, agent_valid: torch.Tensor, map_tokens: torch.Tensor, map_valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        social = agents
        for block in self.agent_agent:
            social = block(social, social, agent_valid)
        spatial = social
        for block in self.agent_map:
            spatial = block(spatial, map_tokens, map_valid)
        fused = self.fuse(torch.cat((social, spatial), dim=-1))
        return fused, self.map_agent(map_tokens, fused, agent_valid)

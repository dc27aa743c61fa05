"""The transformer predictor of the paper's Sec. III-A and its output container."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from lanechange.model.config import PredictorConfig, get_config
from lanechange.model.decoders import DecisionDecoder, FutureDecoder, ScoreDecoder, TrajectoryEncoder, lane_end_features, lateral_offsets
from lanechange.model.encoders import AgentHistoryEncoder, MapEncoder
from lanechange.model.interaction import Interaction
from lanechange.scene import LANE_SLOTS, Scene


@dataclass
class MostLikely:
    """The highest-scoring future of each scene, gathered from a :class:`PredictorOutput`."""

    index: torch.Tensor  # (B,) long
    neighbor_futures: torch.Tensor  # (B, N, T, 3)
    ego_controls: torch.Tensor  # (B, T, 2)
    ego_future: torch.Tensor  # (B, T, 4)
    decision_logits: torch.Tensor  # (B, 3)
    decision_probs: torch.Tensor  # (B, 3)
    score: torch.Tensor  # (B,) probability of that future


@dataclass
class PredictorOutput:
    """Everything the predictor returns; K futures per scene, all in the ego frame.

    neighbor_futures (B, K, N, T, 3) x, y, heading (zeros for absent neighbours)
    ego_controls     (B, K, T, 2)    acceleration (m/s^2), steering (rad), bounded
    ego_futures      (B, K, T, 4)    dynamics.rollout(scene.ego_state, ego_controls): x, y, heading, v
    score_logits     (B, K), scores (B, K) softmax over the futures
    decision_logits  (B, K, 3), decision_probs (B, K, 3) over slots left/current/right (alpha + 1);
                     unavailable lanes have probability exactly 0
    neighbor_mask    (B, N), lane_mask (B, 3): copied from the scene
    """

    neighbor_futures: torch.Tensor
    ego_controls: torch.Tensor
    ego_futures: torch.Tensor
    score_logits: torch.Tensor
    scores: torch.Tensor
    decision_logits: torch.Tensor
    decision_probs: torch.Tensor
    neighbor_mask: torch.Tensor
    lane_mask: torch.Tensor

    def most_likely(self) -> MostLikely:
        """Gather the highest-score future of each scene."""
        index = self.scores.argmax(dim=-1)
        batch = torch.arange(index.shape[0], device=index.device)
        return MostLikely(
            index=index,
            neighbor_futures=self.neighbor_futures[batch, index],
            ego_controls=self.ego_controls[batch, index],
            ego_future=self.ego_futures[batch, index],
            decision_logits=self.decision_logits[batch, index],
            decision_probs=self.decision_probs[batch, index],
            score=self.scores[batch, index],
        )


class Predictor(nn.Module):
    """Agent history + local map encoders, transformer interaction, future/score/decision decoders.

    ``Predictor("small")`` or ``Predictor(PredictorConfig(...))``; ``forward(scene)`` returns a
    :class:`PredictorOutput`. The scene must have N neighbour slots and 3 lane slots; its current
    lane is always treated as present for attention so masking never empties a row.
    """

    def __init__(self, config: PredictorConfig | str = "small") -> None:
        super().__init__()
        self.config = get_config(config)
        self.agent_encoder = AgentHistoryEncoder(self.config)
        self.map_encoder = MapEncoder(self.config)
        self.interaction = Interaction(self.config)
        self.future_decoder = FutureDecoder(self.config)
        self.trajectory_encoder = TrajectoryEncoder(self.config)
        self.score_decoder = ScoreDecoder(self.config)
        self.decision_decoder = DecisionDecoder(self.config)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, scene: Scene) -> PredictorOutput:
        if scene.lanes.shape[1] != LANE_SLOTS:
            raise ValueError(f"Predictor: scene.lanes has {scene.lanes.shape[1]} lane slots, expected {LANE_SLOTS}")
        n = scene.neighbor_history.shape[1]
        history = torch.cat((scene.ego_history.unsqueeze(1), scene.neighbor_history), dim=1)  # (B, 1+N, H, 5)
        history_mask = torch.cat((scene.ego_history_mask.unsqueeze(1), scene.neighbor_history_mask), dim=1)
        size = torch.cat((scene.ego_size.unsqueeze(1), scene.neighbor_size), dim=1)
        is_ego = torch.zeros(1 + n, dtype=torch.bool, device=history.device)
        is_ego[0] = True
        agent_valid = torch.cat((torch.ones_like(scene.neighbor_mask[:, :1]), scene.neighbor_mask), dim=1)

        agents = self.agent_encoder(history, history_mask, size, is_ego)
        map_tokens, map_valid = self.map_encoder(scene)
        agents, map_tokens = self.interaction(agents, agent_valid, map_tokens, map_valid)

        neighbor, controls, ego = self.future_decoder(agents, scene)
        ego_traj, nb_traj = self.trajectory_encoder(ego, neighbor, scene)
        score_logits = self.score_decoder(ego_traj, nb_traj, agents, scene.neighbor_mask)
        scores = torch.softmax(score_logits, dim=-1)
        lateral = lateral_offsets(ego, scene)
        lane_end = lane_end_features(scene, self.config.pos_scale) if self.config.decision_lane_end else None
        decision_logits, decision_probs = self.decision_decoder(
            ego_traj, agents[:, 0], map_tokens[:, :LANE_SLOTS], scores, lateral, scene.lane_mask, lane_end
        )
        return PredictorOutput(
            neighbor_futures=neighbor,
            ego_controls=controls,
            ego_futures=ego,
            score_logits=score_logits,
            scores=scores,
            decision_logits=decision_logits,
            decision_probs=decision_probs,
            neighbor_mask=scene.neighbor_mask,
            lane_mask=scene.lane_mask,
        )


def with_lane_end_inputs(model: Predictor) -> Predictor:
    """A copy of ``model`` whose decision head also reads the lane-end features
    (``PredictorConfig.decision_lane_end``), at zero weight: its outputs equal ``model``'s until
    those weights are trained."""
    if model.config.decision_lane_end:
        raise ValueError("with_lane_end_inputs: the model's decision head reads the lane-end features already")
    wider = Predictor(dataclasses.replace(model.config, decision_lane_end=True))
    state = model.state_dict()
    key = "decision_decoder.head.0.weight"
    old = state[key]
    state[key] = torch.cat((old, old.new_zeros(old.shape[0], wider.state_dict()[key].shape[1] - old.shape[1])), dim=1)
    wider.load_state_dict(state)
    wider.train(model.training)
    return wider

"""il: Vanilla imitation learning, the paper's baseline. The predictor (trained by
``python -m lanechange.train --imitation-only``) executes its own most likely decision and the
first of its own ego controls; there is no optimizer. (``il-opt`` is the same model with the
optimizer applied at inference: agents.difflane.DiffLaneAgent on the IL checkpoint.) The predictor
runs on ``device`` (default the CPU); each Scene is moved there, and the results come back on the
Scene's own device.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agents.base import PlanInfo, normalize_continuous
from lanechange.recipes import how_to_make

DEFAULT_IL_CHECKPOINT = Path(__file__).resolve().parent.parent / "models" / "il-small.pt"


def il_checkpoint(checkpoint: str | Path | None) -> Path:
    path = Path(checkpoint) if checkpoint else DEFAULT_IL_CHECKPOINT
    if not path.exists():
        raise FileNotFoundError(f"no IL checkpoint at {path}; {how_to_make('il-small')}")
    return path


@dataclass
class ILPlan:
    """The IL agent's own plan, in the fields the open-loop metrics read from a PlanResult."""

    trajectory: torch.Tensor  # (B, T, 4)
    controls: torch.Tensor  # (B, T, 2)
    alpha_star: torch.Tensor  # (B,)


class ILAgent:
    name = "il"
    action_type = "continuous"

    def __init__(self, checkpoint: str | Path | None = None, device: str | torch.device = "cpu") -> None:
        from lanechange.model.checkpoint import load_checkpoint, model_from_checkpoint

        path = il_checkpoint(checkpoint)
        self.model_path = path
        self.model, _ = model_from_checkpoint(load_checkpoint(path), source=path)
        self.device = torch.device(device)
        self.model.to(self.device)
        self.plan_info: PlanInfo | None = None

    def reset(self, env) -> None:
        self.plan_info = None

    def most_likely(self, scene):
        """The predictor's most likely future for a Scene batch, computed on the agent's device."""
        from agents.difflane import scene_on

        return self.model(scene_on(scene, self.device)).most_likely()

    @torch.no_grad()
    def plan(self, scene):
        """The most likely future's ego plan and decision for a Scene batch (no optimizer), on the
        device ``scene`` is on."""
        from lanechange.planner import decision_from_b

        home = scene.ego_state.device
        ml = self.most_likely(scene)
        plan = ILPlan(ml.ego_future.to(home), ml.ego_controls.to(home), decision_from_b(ml.decision_probs).to(home))
        return plan, ml.neighbor_futures.to(home), ml.decision_probs.to(home)

    @torch.no_grad()
    def act(self, env, obs) -> np.ndarray:
        from envs.scene_extraction import scene_from_env

        scene = scene_from_env(env)
        ml = self.most_likely(scene)
        probs = ml.decision_probs[0].cpu().numpy()
        valid = scene.neighbor_mask[0].numpy()
        self.plan_info = PlanInfo(
            plan=ml.ego_future[0, :, :2].cpu().numpy(),
            predictions=ml.neighbor_futures[0].cpu()[valid, :, :2].numpy(),
            decision_init=probs,
            decision_final=probs,
            alpha=int(probs.argmax()) - 1,
        )
        a, delta = ml.ego_controls[0, 0].tolist()
        return normalize_continuous(env, a, -delta)  # ego-frame steering (y left) -> highway-env's

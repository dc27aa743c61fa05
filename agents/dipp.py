"""dipp: the DIPP baseline. difflane's predictor and optimizer with no lane decision to make: the
plan tracks one reference lane, the lane the expert drives to (closed loop: the IDM/MOBIL expert
run on the ego's own state at this step; open loop: the lane the data's expert drove).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from agents.difflane import DiffLaneAgent, StepPlan

if TYPE_CHECKING:
    from lanechange.data import Batch
    from lanechange.planner import PlanResult
    from lanechange.scene import Scene


def expert_lane(env) -> int:
    """The lane (-1 left, 0 current, +1 right) the expert (MOBIL) chooses for the ego at this step,
    on the ego's own state (sets the ego's ``target_lane_index``, as the expert's own step would)."""
    ego = env.unwrapped.vehicle
    ego.decide()
    return int(np.sign(ego.target_lane_index[2] - ego.lane_index[2]))


class DIPPAgent(DiffLaneAgent):
    name = "dipp"
    decides_lane = False  # the lane is given: the paper leaves DIPP's OLC out (n/a)

    def plan_on_lane(self, scene: Scene, alpha: torch.Tensor):
        """Predict and optimize with lane ``alpha + 1`` of each scene as its only lane; returns
        (plan result, predictions, initial decision) as :meth:`DiffLaneAgent.plan` (on ``scene``'s device)."""
        from lanechange.scene import only_lane

        return self.plan(only_lane(scene, alpha.to(scene.lane_mask.device)))

    def plan_step(self, env, scene: Scene) -> StepPlan:
        """The plan along the expert's lane at this step; that lane is both decisions logged."""
        reference = expert_lane(env)
        result, preds, d0 = self.plan_on_lane(scene, torch.tensor([reference], device=scene.lane_mask.device))
        return StepPlan(result, preds, d0, alpha_init=reference, alpha=reference)

    def plan_batch_with_predictions(self, batch: Batch) -> tuple[PlanResult, torch.Tensor]:
        """The plan along the lane the data's expert drove, and the predictions it read."""
        result, preds, _ = self.plan_on_lane(batch.scene, batch.expert_alpha)
        return result, preds

"""The DIPP baseline, and difflane along one reference lane.

``dipp`` (:class:`DIPPAgent`) is DIPP: its own model (``models/dipp-small.pt``, trained with
``python -m lanechange.train --planner dipp``: the predictor jointly with DIPP's objective,
lanechange.planner.terms.dipp), no decision variables, the route given as DIPP gives it: the lane
the expert drives to (closed loop: the IDM/MOBIL expert run on the ego's own state at this step;
open loop: the lane the data's expert drove) is the scene's only lane. In inference it solves with
DIPP's test settings (``DIPP_ITERATIONS`` Gauss-Newton iterations of step ``DIPP_STEP``).

``difflane-reference-lane`` (:class:`ReferenceLaneAgent`) is difflane's model and objective along
that same single lane: what the paper's objective does when the lane is given.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from agents.difflane import DiffLaneAgent, StepPlan

if TYPE_CHECKING:
    from lanechange.batching import Asks
    from lanechange.data import Batch
    from lanechange.planner import PlanResult
    from lanechange.scene import Scene

DIPP_CHECKPOINT = Path(__file__).resolve().parent.parent / "models" / "dipp-small.pt"
DIPP_ITERATIONS = 50  # DIPP's test-time Gauss-Newton iterations...
DIPP_STEP = 0.2  # ...and their step size


def expert_lane(env) -> int:
    """The lane (-1 left, 0 current, +1 right) the expert (MOBIL) chooses for the ego at this step,
    on the ego's own state (sets the ego's ``target_lane_index``, as the expert's own step would)."""
    ego = env.unwrapped.vehicle
    ego.decide()
    return int(np.sign(ego.target_lane_index[2] - ego.lane_index[2]))


class ReferenceLaneAgent(DiffLaneAgent):
    """difflane's predictor and optimizer with the expert's lane as the scene's only lane."""

    name = "difflane-reference-lane"
    decides_lane = False  # the lane is given: the paper leaves its OLC out (n/a)

    def plan_on_lane(self, scene: Scene, alpha: torch.Tensor):
        """Predict and optimize with lane ``alpha + 1`` of each scene as its only lane; returns
        (plan result, predictions, initial decision) as :meth:`DiffLaneAgent.plan` (on ``scene``'s device)."""
        from lanechange.scene import only_lane

        return self.plan(only_lane(scene, alpha.to(scene.lane_mask.device)))

    def plan_step_requests(self, env, scene: Scene) -> Asks[StepPlan]:
        """The plan along the expert's lane at this step, its prediction and solve yielded; that lane is both
        decisions logged."""
        from lanechange.scene import only_lane

        reference = expert_lane(env)
        alpha = torch.tensor([reference], device=scene.lane_mask.device)
        result, preds, d0 = yield from self.plan_requests(only_lane(scene, alpha))
        return StepPlan(result, preds, d0, alpha_init=reference, alpha=reference)

    def plan_batch_with_predictions(self, batch: Batch) -> tuple[PlanResult, torch.Tensor]:
        """The plan along the lane the data's expert drove, and the predictions it read."""
        result, preds, _ = self.plan_on_lane(batch.scene, batch.expert_alpha)
        return result, preds


class DIPPAgent(ReferenceLaneAgent):
    """DIPP: a model trained with DIPP's objective (``--planner dipp``), planning along the expert's lane."""

    name = "dipp"
    recipe = "dipp-small"

    def __init__(self, checkpoint: str | Path | None = None, device: str | torch.device = "cpu", **variant) -> None:
        from lanechange.planner import DIPP_OBJECTIVE

        variant = {"iterations": DIPP_ITERATIONS, "beta": DIPP_STEP, "starts": "predicted", **variant}
        super().__init__(checkpoint or DIPP_CHECKPOINT, device=device, **variant)
        if self.weights.objective is not DIPP_OBJECTIVE:
            raise ValueError(
                "dipp needs a model trained with `python -m lanechange.train --planner dipp` (`make models-baselines` makes "
                f"models/{DIPP_CHECKPOINT.name}); {checkpoint} holds the cost weights of the difflane planner"
            )

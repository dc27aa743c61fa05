"""The cost weights of each planner objective, as a training run learns them.

The paper's (``difflane``): :class:`lanechange.planner.objective.PlannerWeights`, each soft weight
a learned logarithm. DIPP's (``dipp``): :class:`DIPPCostWeights`, DIPP's cost-function learner.
"""

from __future__ import annotations

import torch
from torch import nn

from .objective import DIPP_OBJECTIVE, OBJECTIVES, PlannerWeights

DIPP_SCALE = {"speed": 1.0, "acceleration": 1.0, "jerk": 1.0, "steering": 1.0, "steering_change": 1.0, "lane_xy": 10.0, "lane_theta": 100.0}
"""DIPP's scale of its seven learned weights (its ``AVDecoder.scale``), by this objective's names."""
DIPP_HIDDEN = 128


class DIPPCostWeights(PlannerWeights):
    """DIPP's learned cost weights: the softmax of a small network's output on a constant input
    (Linear(1, 128), ReLU, Linear(128, 7)) times :data:`DIPP_SCALE`; the hard weights (red light,
    safety) fixed at DIPP's 10. The network's initial weights come from torch's generator, so the
    initial cost weights are random, as in DIPP (about 1/7 of the scale each)."""

    def __init__(self) -> None:
        super().__init__(objective=DIPP_OBJECTIVE, learnable=False)
        del self.log_soft  # the soft weights come from the learner
        self.learner = nn.Sequential(nn.Linear(1, DIPP_HIDDEN), nn.ReLU(), nn.Linear(DIPP_HIDDEN, len(self.soft_names)))
        self.register_buffer("scale", torch.tensor([DIPP_SCALE[name] for name in self.soft_names]))

    def soft_values(self) -> torch.Tensor:
        one = torch.ones(1, 1, dtype=self.scale.dtype, device=self.scale.device)
        return torch.softmax(self.learner(one)[0], -1) * self.scale


def planner_weights(planner: str, learnable: bool = True) -> PlannerWeights:
    """The cost weights a run of ``planner`` (a name of :data:`OBJECTIVES`) learns, at their initial
    values; ``learnable=False``: the objective's defaults, fixed."""
    if planner not in OBJECTIVES:
        raise ValueError(f"unknown planner {planner!r}; known: {', '.join(OBJECTIVES)}")
    if planner == "dipp" and learnable:
        return DIPPCostWeights()
    return PlannerWeights(objective=OBJECTIVES[planner], learnable=learnable)

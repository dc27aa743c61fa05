"""DIPP's comfort terms: ``sqrt(w) a`` and ``sqrt(w) delta`` (acceleration, steering), and their rates
within the plan, ``sqrt(w) (u(t) - u(t-1)) / dt`` (jerk, steering change; 0 at t = 0)."""

from __future__ import annotations

import torch

from ..base import ControlRateTerm, ControlTerm, Row, Weight

INITIAL = 1.0 / 7.0  # DIPP's initial learned weight: a softmax over its seven learned weights


class DIPPComfort(ControlTerm):
    rows = (Row("acceleration", "a", "control"), Row("steering", "delta", "control"))
    weights = (
        Weight("acceleration", INITIAL, True, "DIPP's acceleration cost"),
        Weight("steering", INITIAL, True, "DIPP's steering cost"),
    )

    def weight_vector(self, sw) -> torch.Tensor:
        return torch.stack((sw["acceleration"], sw["steering"]))


class DIPPControlRates(ControlRateTerm):
    rows = (Row("jerk", "a", "rate"), Row("steering_change", "delta", "rate"))
    weights = (
        Weight("jerk", INITIAL, True, "DIPP's jerk cost"),
        Weight("steering_change", INITIAL, True, "DIPP's steering-change cost"),
    )

    def weight_vector(self, sw) -> torch.Tensor:
        return torch.stack((sw["jerk"], sw["steering_change"]))

"""The agent protocol: every policy the harness, the renderer and the metrics know about.

An agent declares the action type it needs (``"continuous"`` or ``"discrete"``); the harness
builds its env accordingly. ``reset(env)`` is called after each ``env.reset``; ``act(env, obs)``
returns an action in the env's action space; ``plan_info`` describes the last decision for the
renderer and the metrics (None where the agent has nothing to show). An agent that loads a model
file names it in ``model_path`` (the built-in learned agents do; lanechange.compare's
``--training-seeds`` finds each seed's model beside it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class PlanInfo:
    """What an agent planned at its last step, in the ego frame at that step (x forward, y left).

    plan                 (T, 2+) planned ego positions (x, y, ...), or None
    predictions          (N, T, 2+) predicted neighbour positions, or None
    decision_init        (3,) decision probabilities over (left, keep, right) before optimization
    decision_final       (3,) after optimization (for agents without an optimizer: the same)
    alpha                the executed decision in {-1, 0, +1}
    solver               per-solve diagnostics (iterations, converged, failed, cost), or {}
    """

    plan: np.ndarray | None = None
    predictions: np.ndarray | None = None
    decision_init: np.ndarray | None = None
    decision_final: np.ndarray | None = None
    alpha: int = 0
    solver: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Agent(Protocol):
    name: str
    action_type: str  # "continuous" | "discrete"
    plan_info: PlanInfo | None

    def reset(self, env) -> None:
        """Prepare for a new episode of ``env`` (already reset)."""

    def act(self, env, obs) -> Any:
        """The action for the current step, in ``env.action_space``."""


def normalize_continuous(env, acceleration: float, steering: float) -> np.ndarray:
    """Map physical (m/s^2, rad) onto the env's [-1, 1] ContinuousAction, exactly, asymmetric ranges
    included (the inverse of highway-env's linear map), clipped to the range."""
    cfg = env.unwrapped.config
    (a_lo, a_hi), (s_lo, s_hi) = cfg["acceleration_range"], cfg["steering_range"]
    a = 2.0 * (acceleration - a_lo) / (a_hi - a_lo) - 1.0
    s = 2.0 * (steering - s_lo) / (s_hi - s_lo) - 1.0
    return np.clip(np.array([a, s], dtype=np.float32), -1.0, 1.0)

"""The idm agent: the ego driven by IDM/MOBIL, the same model as the traffic (also the expert)."""

from __future__ import annotations

import numpy as np

from agents.base import PlanInfo, normalize_continuous


class IDMAgent:
    """IDM for speed (toward its lane's limit), MOBIL for lane changes, highway-env's steering law.

    Uses the ego's own IDM/MOBIL state (``EgoVehicle.decide``), configured by the scenario's
    ``ego_idm`` (default: the traffic's ``idm``) parameters.
    """

    name = "idm"
    action_type = "continuous"

    def __init__(self) -> None:
        self.plan_info: PlanInfo | None = None

    def reset(self, env) -> None:
        self.plan_info = None

    def act(self, env, obs) -> np.ndarray:
        ego = env.unwrapped.vehicle
        command = ego.decide()
        target, current = ego.target_lane_index[2], ego.lane_index[2]
        alpha = int(np.sign(target - current))
        onehot = np.eye(3)[alpha + 1]
        self.plan_info = PlanInfo(decision_init=onehot, decision_final=onehot, alpha=alpha)
        return normalize_continuous(env, command["acceleration"], command["steering"])

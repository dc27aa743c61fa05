"""An agent from outside the package: keeps its lane and holds its speed (continuous action).

python -m lanechange.evaluate --agents idm,examples.constant_speed_agent:ConstantSpeedAgent --episodes 5 --out results/mine
python -m lanechange.evaluate --agents 'examples.constant_speed_agent:ConstantSpeedAgent{"gain": 0.5}' ...
"""

import numpy as np

from agents.base import normalize_continuous


class ConstantSpeedAgent:
    name = "constant-speed"
    action_type = "continuous"  # [acceleration, steering] in [-1, 1]; or "discrete" (DiscreteMetaAction)

    def __init__(self, gain: float = 0.2) -> None:
        self.gain = gain  # steering (rad) per metre off the lane's centre
        self.plan_info = None  # nothing to show the renderer

    def reset(self, env) -> None:
        pass

    def act(self, env, obs) -> np.ndarray:
        ego = env.unwrapped.vehicle
        s, lateral = ego.lane.local_coordinates(ego.position)
        heading_error = ego.heading - ego.lane.heading_at(s)
        return normalize_continuous(env, 0.0, -self.gain * lateral - heading_error)

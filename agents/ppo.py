"""ppo: the stable-baselines3 PPO baseline, trained by ``python -m lanechange.train_ppo``.

Discrete meta-actions (highway-env's DiscreteMetaAction: 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT,
3 FASTER, 4 SLOWER) on the testbed's LaneObservation; the model is loaded with SB3's own
``PPO.load(path, device="cpu")`` and acts deterministically (the policy's most likely action).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.base import PlanInfo

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "models" / "ppo.zip"
TRAIN_COMMAND = (
    "python -m lanechange.train_ppo --scenario mixed --timesteps 1000000 --out runs/ppo --envs 2 --seed 0 --export models/ppo.zip"
)
LANE_LEFT, LANE_RIGHT = 0, 2


class PPOAgent:
    name = "ppo"
    action_type = "discrete"

    def __init__(self, checkpoint: str | Path | None = None) -> None:
        from stable_baselines3 import PPO

        path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
        if not path.exists():
            raise FileNotFoundError(f"no ppo model at {path}; train and export one with `{TRAIN_COMMAND}`")
        self.path = path
        self.model = PPO.load(path, device="cpu")
        self.plan_info: PlanInfo | None = None

    def reset(self, env) -> None:
        self.plan_info = None

    def act(self, env, obs) -> int:
        if obs.shape != self.model.observation_space.shape:
            raise ValueError(
                f"ppo model {self.path} expects observations of shape {self.model.observation_space.shape}, got {obs.shape} "
                "(was it trained with another observation_vehicles?)"
            )
        action, _ = self.model.predict(obs, deterministic=True)
        action = int(action)
        ego = env.unwrapped.vehicle
        lanes = env.unwrapped.road.network.lanes_count
        shift = {LANE_LEFT: -1, LANE_RIGHT: 1}.get(action, 0)
        target = int(np.clip(ego.target_lane_index[2] + shift, 0, lanes - 1))
        alpha = int(np.sign(target - ego.lane_index[2]))  # -1 left, +1 right (lane indices grow to the right)
        onehot = np.eye(3)[alpha + 1]
        self.plan_info = PlanInfo(decision_init=onehot, decision_final=onehot, alpha=alpha)
        return action

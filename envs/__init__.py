"""The testbed's scenarios, registered as gymnasium ids ``lanechange/<Family>-v0``.

Also reachable by kebab-case names (``slow-leader``, ``mixed``...) through :func:`make_env`.
"""

from __future__ import annotations

import gymnasium as gym

from envs.config import ConfigError
from envs.lanechange_env import LaneChangeEnv

SCENARIOS: dict[str, tuple[str, str]] = {
    # kebab name: (gymnasium id, family)
    "slow-leader": ("lanechange/SlowLeader-v0", "slow_leader"),
    "fast-approach": ("lanechange/FastApproach-v0", "fast_approach"),
    "dense": ("lanechange/Dense-v0", "dense"),
    "stalled": ("lanechange/Stalled-v0", "stalled"),
    "signal": ("lanechange/Signal-v0", "signal"),
    "mixed": ("lanechange/Mixed-v0", "mixed"),
}

ENV_CLASSES: dict[str, type[LaneChangeEnv]] = {}
for _name, (_gym_id, _family) in SCENARIOS.items():
    _cls = type(_gym_id.split("/")[1].split("-")[0] + "Env", (LaneChangeEnv,), {"FAMILY": _family, "__module__": __name__})
    ENV_CLASSES[_name] = _cls
    globals()[_cls.__name__] = _cls
    if _gym_id not in gym.registry:
        gym.register(id=_gym_id, entry_point=f"envs:{_cls.__name__}", max_episode_steps=None)


def scenario_id(name: str) -> str:
    """The gymnasium id for a kebab-case scenario name or an id; a clear error lists the valid names."""
    if name in SCENARIOS:
        return SCENARIOS[name][0]
    ids = {gid for gid, _ in SCENARIOS.values()}
    if name in ids:
        return name
    raise ConfigError(f"unknown scenario '{name}'; valid: {', '.join(SCENARIOS)} (or the ids {', '.join(sorted(ids))})")


def make_env(name: str, config: dict | None = None, render_mode: str | None = None) -> LaneChangeEnv:
    """Build a scenario's env (unwrapped: no TimeLimit or checker wrappers) from a name or id."""
    gym_id = scenario_id(name)
    cls = next(ENV_CLASSES[n] for n, (gid, _) in SCENARIOS.items() if gid == gym_id)
    return cls(config=config or {}, render_mode=render_mode)


__all__ = ["SCENARIOS", "ENV_CLASSES", "scenario_id", "make_env", "ConfigError", "LaneChangeEnv"]

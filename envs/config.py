"""Scenario configuration: the defaults, and validation with messages that name the bad key."""

from __future__ import annotations

import copy
from typing import Any

from lanechange.errors import ConfigError

# Keys a user may set on any lanechange scenario, with their defaults. A family adds its own.
COMMON_DEFAULTS: dict[str, Any] = {
    "lanes_count": 3,  # 2..5
    "speed_limits": None,  # m/s per lane, left to right; None = default_speed_limits(lanes_count)
    "lane_width": 4.0,
    "duration": 30.0,  # s; the episode is truncated here
    "policy_frequency": 10,  # Hz
    "simulation_frequency": 20,  # Hz, a multiple of policy_frequency
    "action_type": "continuous",  # "continuous" (acceleration, steering) or "discrete" (DiscreteMetaAction)
    "acceleration_range": [-6.0, 4.0],  # m/s^2 mapped from action[0] in [-1, 1]
    "steering_range": [-0.5, 0.5],  # rad mapped from action[1] in [-1, 1]
    "ego_speed_factor": 0.8,  # initial ego speed as a share of its lane's limit
    "ego_lane": None,  # initial ego lane index (0 = leftmost); None = drawn from the seed
    "traffic_density": 1.0,  # background vehicles per 100 m per lane, around the ego
    "traffic_speed_factor": [0.75, 1.0],  # each traffic vehicle's desired speed as a share of the lane limit
    "idm": {},  # overrides of IDM/MOBIL parameters of the traffic, e.g. {"TIME_WANTED": 1.2, "POLITENESS": 0.1}
    "ego_idm": None,  # overrides for the ego's own IDM/MOBIL (used by the idm agent); None = same as "idm"
    "window_behind": 80.0,  # m: traffic further behind the ego is recycled
    "window_ahead": 220.0,  # m: and traffic further ahead too
    "signal": None,  # {"position": m ahead of the ego, "red": s, "green": s, "offset": s} or None
    "observation_vehicles": 8,  # nearest vehicles in the observation array
    "collision_penalty": -1.0,  # reward terms (used by RL agents)
    "speeding_penalty": -0.5,
    "red_light_penalty": -5.0,
    "screen_width": 900,
    "screen_height": 160,
    "scaling": 5.0,
}

IDM_KEYS = (
    "ACC_MAX",
    "COMFORT_ACC_MAX",
    "COMFORT_ACC_MIN",
    "DISTANCE_WANTED",
    "TIME_WANTED",
    "DELTA",
    "POLITENESS",
    "LANE_CHANGE_MIN_ACC_GAIN",
    "LANE_CHANGE_MAX_BRAKING_IMPOSED",
    "LANE_CHANGE_DELAY",
)


def default_speed_limits(lanes_count: int) -> list[float]:
    """Left lanes faster: 30 m/s on the left, 4 m/s less per lane to the right."""
    return [30.0 - 4.0 * i for i in range(lanes_count)]


def validate_config(config: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """Merge ``config`` over ``defaults`` and check it. Raises :class:`ConfigError` naming the key."""
    if not isinstance(config, dict):
        raise ConfigError(f"scenario config must be a JSON object (dict), got {type(config).__name__}")
    unknown = sorted(set(config) - set(defaults))
    if unknown:
        raise ConfigError(f"unknown scenario config key(s) {unknown}; valid keys: {sorted(defaults)}")
    out = copy.deepcopy(defaults)
    out.update(copy.deepcopy(config))

    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise ConfigError(f"scenario config key '{key}' {what} (got {out[key]!r})")

    n = out["lanes_count"]
    need(isinstance(n, int) and not isinstance(n, bool) and 2 <= n <= 5, "lanes_count", "must be an integer from 2 to 5")
    if out["speed_limits"] is None:
        out["speed_limits"] = default_speed_limits(n)
    limits = out["speed_limits"]
    need(isinstance(limits, (list, tuple)) and len(limits) == n, "speed_limits", f"must be a list of {n} speeds, one per lane")
    need(all(isinstance(v, (int, float)) and 0 < v <= 40 for v in limits), "speed_limits", "must hold speeds in (0, 40] m/s")
    out["speed_limits"] = [float(v) for v in limits]
    for key in ("lane_width", "duration", "window_behind", "window_ahead", "scaling"):
        need(isinstance(out[key], (int, float)) and out[key] > 0, key, "must be a positive number")
    pf, sf = out["policy_frequency"], out["simulation_frequency"]
    need(isinstance(pf, int) and pf > 0, "policy_frequency", "must be a positive integer")
    need(isinstance(sf, int) and sf > 0 and sf % pf == 0, "simulation_frequency", "must be a positive multiple of policy_frequency")
    need(out["action_type"] in ("continuous", "discrete"), "action_type", "must be 'continuous' or 'discrete'")
    for key in ("acceleration_range", "steering_range", "traffic_speed_factor"):
        r = out[key]
        need(isinstance(r, (list, tuple)) and len(r) == 2 and r[0] < r[1], key, "must be [low, high] with low < high")
    need(out["acceleration_range"][0] < 0 < out["acceleration_range"][1], "acceleration_range", "must include 0")
    need(isinstance(out["traffic_density"], (int, float)) and 0 <= out["traffic_density"] <= 5, "traffic_density", "must be in [0, 5]")
    need(
        out["ego_lane"] is None or (isinstance(out["ego_lane"], int) and 0 <= out["ego_lane"] < n),
        "ego_lane",
        f"must be None or 0..{n - 1}",
    )
    for key in ("idm", "ego_idm"):
        params = out[key]
        if key == "ego_idm" and params is None:
            continue
        need(isinstance(params, dict), key, "must be a dict of IDM/MOBIL parameters")
        bad = sorted(set(params) - set(IDM_KEYS))
        if bad:
            raise ConfigError(f"scenario config key '{key}' has unknown parameter(s) {bad}; valid: {list(IDM_KEYS)}")
    for key, default in defaults.items():  # family ranges: [low, high]
        if key not in COMMON_DEFAULTS and isinstance(default, list) and len(default) == 2:
            r = out[key]
            need(
                isinstance(r, (list, tuple)) and len(r) == 2 and all(isinstance(v, (int, float)) for v in r) and r[0] <= r[1],
                key,
                "must be [low, high] with low <= high",
            )
    sig = out["signal"]
    if sig is not None:
        need(isinstance(sig, dict), "signal", "must be None or a dict with position, red, green, offset")
        bad = sorted(set(sig) - {"position", "red", "green", "offset"})
        if bad:
            raise ConfigError(f"scenario config key 'signal' has unknown field(s) {bad}; valid: ['green', 'offset', 'position', 'red']")
        sig.setdefault("offset", 0.0)
        for f in ("position", "red", "green"):
            if not isinstance(sig.get(f), (int, float)) or sig[f] <= 0:
                raise ConfigError(f"scenario config key 'signal' needs a positive '{f}' (got {sig.get(f)!r})")
    return out

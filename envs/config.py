"""Scenario configuration: the defaults, and validation with messages that name the bad key.

Every key has one check in a table (:data:`COMMON_RULES`, and each family's own ``rules`` in
envs.scenarios). A check takes the value and the config checked so far (for keys that depend on
another, such as ``speed_limits`` on ``lanes_count``), returns the value to keep, and refuses a bad
value with a sentence that says what the key must be.
"""

from __future__ import annotations

import copy
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from lanechange.errors import ConfigError

# The road ends 18 km ahead of the ego's start (envs.road); at highway-env's top speed of 40 m/s
# the ego covers 16 km in 400 s, so an episode never reaches the end of the road.
MAX_DURATION = 400.0  # s
MAX_SPEED_LIMIT = 40.0  # m/s, highway-env's top vehicle speed
MIN_SPEED_LIMIT = 1.0  # m/s: slower lanes are no road (the traffic's IDM divides by its lane's limit)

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


def default_speed_limits(lanes_count: int) -> list[float]:
    """Left lanes faster: 30 m/s on the left, 4 m/s less per lane to the right."""
    return [30.0 - 4.0 * i for i in range(lanes_count)]


# ---------------------------------------------------------------------- checks
class Invalid(Exception):
    """A value that breaks its key's rule: ``what`` says what the key must be; ``field`` names a nested field."""

    def __init__(self, what: str, value: Any, field: str | None = None) -> None:
        super().__init__(what)
        self.what, self.value, self.field = what, value, field


Check = Callable[[Any, dict[str, Any]], Any]  # (value, config checked so far) -> value to keep; raises Invalid


def is_number(value: Any) -> bool:
    """A real number (Python or NumPy), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


@dataclass(frozen=True)
class Number:
    """A finite number (or integer) in ``[low, high]``; ``low_open``/``high_open`` exclude an end."""

    low: float
    high: float
    integer: bool = False
    low_open: bool = False
    high_open: bool = False

    def describe(self) -> str:
        if self.integer:
            return f"an integer from {self.low:g} to {self.high:g}"
        return f"a finite number in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"

    def accepts(self, value: Any) -> bool:
        if not is_number(value) or (self.integer and not isinstance(value, numbers.Integral)):
            return False
        v = float(value)
        if not math.isfinite(v):
            return False
        return (v > self.low if self.low_open else v >= self.low) and (v < self.high if self.high_open else v <= self.high)

    def __call__(self, value: Any, cfg: dict[str, Any]) -> Any:
        if not self.accepts(value):
            raise Invalid(f"must be {self.describe()}", value)
        return value


@dataclass(frozen=True)
class Range:
    """``[low, high]`` with ``low <= high`` (drawn uniformly per seed), both ``bounds``; ``around_zero``: low < 0 < high."""

    bounds: Number
    around_zero: bool = False

    def describe(self) -> str:
        order = "low < 0 < high" if self.around_zero else "low <= high"
        return f"[low, high] with {order}, each {self.bounds.describe()}"

    def __call__(self, value: Any, cfg: dict[str, Any]) -> Any:
        ok = isinstance(value, (list, tuple)) and len(value) == 2 and all(self.bounds.accepts(v) for v in value)
        ok = ok and (value[0] < 0 < value[1] if self.around_zero else value[0] <= value[1])
        if not ok:
            raise Invalid(f"must be {self.describe()}", value)
        return value


@dataclass(frozen=True)
class Choice:
    """One of ``options``."""

    options: tuple[str, ...]

    def __call__(self, value: Any, cfg: dict[str, Any]) -> Any:
        if not isinstance(value, str) or value not in self.options:
            raise Invalid(f"must be one of {list(self.options)}", value)
        return value


@dataclass(frozen=True)
class OrNone:
    """None (meaning ``none``) or a value that ``check`` accepts."""

    check: Check
    none: str

    def __call__(self, value: Any, cfg: dict[str, Any]) -> Any:
        if value is None:
            return None
        try:
            return self.check(value, cfg)
        except Invalid as exc:
            if exc.field is not None or not exc.what.startswith("must be "):
                raise  # a nested field's or a dict's own complaint
            raise Invalid(f"must be None ({self.none}) or {exc.what.removeprefix('must be ')}", exc.value) from None


@dataclass(frozen=True)
class Fields:
    """A dict of named fields (``what`` says what it holds), each with its own check; ``required`` must be present
    and ``fill`` supplies defaults for absent optional fields."""

    rules: dict[str, Check]
    what: str
    required: tuple[str, ...] = ()
    fill: dict[str, Any] = field(default_factory=dict)

    def __call__(self, value: Any, cfg: dict[str, Any]) -> Any:
        if not isinstance(value, dict):
            raise Invalid(f"must be {self.what}", value)
        unknown = sorted(str(k) for k in set(value) - set(self.rules))
        if unknown:
            raise Invalid(f"has unknown field(s) {unknown}; valid: {list(self.rules)}", value)
        out = {**self.fill, **value}
        for name in self.required:
            if name not in out:
                raise Invalid(f"needs the field '{name}' ({self.what})", value)
        for name, check in self.rules.items():
            if name in out:
                try:
                    out[name] = check(out[name], out)
                except Invalid as exc:
                    raise Invalid(exc.what, exc.value, name) from None
        return out


@dataclass(frozen=True)
class SpeedLimits:
    """One speed limit per lane (``lanes_count`` of them), each in ``bounds``; None = default_speed_limits."""

    bounds: Number

    def __call__(self, value: Any, cfg: dict[str, Any]) -> Any:
        n = cfg["lanes_count"]
        if value is None:
            return default_speed_limits(n)
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise Invalid(f"must be a list of {n} speeds, one per lane (lanes_count is {n})", value)
        if not all(self.bounds.accepts(v) for v in value):
            raise Invalid(f"must hold speeds in m/s, each {self.bounds.describe()}", value)
        return [float(v) for v in value]


@dataclass(frozen=True)
class LaneIndex:
    """An integer lane index below ``lanes_count`` (0 = leftmost)."""

    def __call__(self, value: Any, cfg: dict[str, Any]) -> Any:
        return Number(0, cfg["lanes_count"] - 1, integer=True)(value, cfg)


@dataclass(frozen=True)
class MultipleOf:
    """A value of ``check`` that is a whole multiple of the (already checked) key ``of``."""

    check: Number
    of: str

    def __call__(self, value: Any, cfg: dict[str, Any]) -> Any:
        if not self.check.accepts(value) or value % cfg[self.of] != 0:
            raise Invalid(f"must be a positive multiple of {self.of} ({cfg[self.of]}), {self.check.describe()}", value)
        return value


# ---------------------------------------------------------------------- the table
IDM_RULES: dict[str, Check] = {  # highway-env's IDMVehicle defaults in brackets
    "ACC_MAX": Number(0, 20, low_open=True),  # m/s^2 [6]
    "COMFORT_ACC_MAX": Number(0, 10, low_open=True),  # m/s^2 [3]
    "COMFORT_ACC_MIN": Number(-10, 0, high_open=True),  # m/s^2 [-5]
    "DISTANCE_WANTED": Number(0, 50),  # m [10]
    "TIME_WANTED": Number(0, 10),  # s [1.5]
    "DELTA": Number(0, 10, low_open=True),  # [4]
    "POLITENESS": Number(0, 1),  # [0]
    "LANE_CHANGE_MIN_ACC_GAIN": Number(0, 10),  # m/s^2 [0.2]
    "LANE_CHANGE_MAX_BRAKING_IMPOSED": Number(0, 20),  # m/s^2 [2]
    "LANE_CHANGE_DELAY": Number(0, 60),  # s [1]
}
IDM_KEYS = tuple(IDM_RULES)
IDM_PARAMS = Fields(IDM_RULES, "a dict of IDM/MOBIL parameters")

# The signal's stop line lies at least 60 m ahead: from the default initial speed (0.8 * 30 m/s) the ego
# stops in 48 m at 6 m/s^2. Its green lasts longer than the 3 s of amber that end it.
SIGNAL_POSITION = Number(60, 2000)  # m ahead of the ego's start
SIGNAL_RED = Number(1, 300)  # s
SIGNAL_GREEN = Number(4, 300)  # s
SIGNAL_FIELDS = Fields(
    {"position": SIGNAL_POSITION, "red": SIGNAL_RED, "green": SIGNAL_GREEN, "offset": Number(0, 600)},
    "a dict with position, red, green and an optional offset",
    required=("position", "red", "green"),
    fill={"offset": 0.0},
)

TRAFFIC_DENSITY = Number(0, 5)  # vehicles per 100 m per lane
SPEED_LIMITS = SpeedLimits(Number(MIN_SPEED_LIMIT, MAX_SPEED_LIMIT))
PENALTY = Number(-1000, 0)

# Checked in this order: a key's check may read the keys above it.
COMMON_RULES: dict[str, Check] = {
    "lanes_count": Number(2, 5, integer=True),
    "speed_limits": SPEED_LIMITS,
    "lane_width": Number(2.5, 6),  # m: vehicles (2 m wide) of adjacent lanes keep apart
    "duration": Number(0, MAX_DURATION, low_open=True),
    "policy_frequency": Number(1, 50, integer=True),
    # a policy step runs simulation_frequency / policy_frequency frames; a simulated second costs one per Hz
    "simulation_frequency": MultipleOf(Number(1, 100, integer=True), "policy_frequency"),
    "action_type": Choice(("continuous", "discrete")),
    "acceleration_range": Range(Number(-20, 20), around_zero=True),
    "steering_range": Range(Number(-1, 1), around_zero=True),
    "ego_speed_factor": Number(0, 1.5),
    "ego_lane": OrNone(LaneIndex(), "drawn from the seed"),
    "traffic_density": TRAFFIC_DENSITY,
    "traffic_speed_factor": Range(Number(0, 1.5)),
    "idm": IDM_PARAMS,
    "ego_idm": OrNone(IDM_PARAMS, "same as idm"),
    # The window spans at most 1 km, which bounds the traffic (and the cost of a step); it reaches
    # far enough ahead and behind to hold every family's key vehicles.
    "window_behind": Number(40, 500),
    "window_ahead": Number(120, 500),
    "signal": OrNone(SIGNAL_FIELDS, "no signal"),
    "observation_vehicles": Number(0, 50, integer=True),
    "collision_penalty": PENALTY,
    "speeding_penalty": PENALTY,
    "red_light_penalty": PENALTY,
    "screen_width": Number(64, 4096, integer=True),
    "screen_height": Number(64, 4096, integer=True),
    "scaling": Number(0.5, 50),  # pixels per metre
}


def validate_config(
    config: dict[str, Any], defaults: dict[str, Any], rules: dict[str, Check] | None = None, unknown_hint: str = ""
) -> dict[str, Any]:
    """Merge ``config`` over ``defaults`` and check every key with :data:`COMMON_RULES` and a family's own
    ``rules`` (which add keys or replace common checks). Raises :class:`ConfigError` naming the key;
    ``unknown_hint`` ends the message for unknown keys."""
    if not isinstance(config, dict):
        raise ConfigError(f"scenario config must be a JSON object (dict), got {type(config).__name__}")
    unknown = sorted(str(k) for k in set(config) - set(defaults))
    if unknown:
        raise ConfigError(f"unknown scenario config key(s) {unknown}; valid keys: {sorted(defaults)}{unknown_hint}")
    table = {**COMMON_RULES, **(rules or {})}
    unchecked = sorted(set(defaults) - set(table))
    if unchecked:
        raise TypeError(f"scenario keys without a check: {unchecked}")
    out = copy.deepcopy(defaults)
    out.update(copy.deepcopy(config))
    for key, check in table.items():
        if key not in defaults:
            continue
        try:
            out[key] = check(out[key], out)
        except Invalid as exc:
            name = f"{key}.{exc.field}" if exc.field else key
            raise ConfigError(f"scenario config key '{name}' {exc.what} (got {exc.value!r})") from None
    return out

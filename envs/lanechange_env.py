"""LaneChangeEnv: the testbed's straight multi-lane highway, in highway-env's gymnasium API.

Each scenario family (envs.scenarios) places its key vehicles around the ego; background IDM/MOBIL
traffic fills a window around the ego and is recycled as the ego moves, which keeps the cost per
step flat. The whole initial scene is drawn from the reset seed alone, with its own generator, so
every agent meets the same initial traffic for a seed whatever its action type.
"""

from __future__ import annotations

import copy
from collections import deque
from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.observation import ObservationType
from highway_env.vehicle.kinematics import Vehicle

from envs.config import COMMON_DEFAULTS, ConfigError, validate_config
from envs.road import StraightNetwork, StraightRoad, TrafficSignal
from envs.vehicles import DriverStyle, EgoMDPVehicle, EgoVehicle, StyledVehicle, TrafficVehicle, indicated_lane
from lanechange.errors import ActionError
from lanechange.scene import HISTORY_STEPS

DISCRETE_TARGET_SPEEDS = [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0]
# highway-env keys that pass through unvalidated (rendering and manual control)
PASSTHROUGH_KEYS = (
    "offscreen_rendering",
    "real_time_rendering",
    "manual_control",
    "centering_position",
    "render_agent",
    "show_trajectories",
)
SPEEDING_MARGIN = 1.0  # m/s over the limit that counts as speeding
# A continuous action up to this far outside [-1, 1] (float rounding) is clipped, as highway-env does;
# one further out is refused: it is a bug such as physical units where normalized ones belong.
ACTION_TOLERANCE = 1e-5
MIN_SPAWN_GAP = 25.0  # m between vehicles of one lane when traffic is placed
LANE_END_SPAWN_MARGIN = 60.0  # m: no traffic is placed in an ending lane closer than this to its end
SPAWN_BRAKING = 3.0  # m/s^2: in the interactive families traffic enters only where it could stop behind the traffic ahead


class LaneObservation(ObservationType):
    """A cheap kinematics array: row 0 the ego, row 1 the road, then the nearest vehicles.

    Vehicle rows (ego frame): presence, x/100, y/lane_width (left positive), vx/40, vy/40, lane
    speed limit/40. The ego row holds its lane index share instead of x and its absolute speed.
    The road row: 1, the speed limits/40 of the left, current and right lane (0 where there is no
    lane), the distance to the stop line/100 (5 where there is none), and 1 while the signal asks
    to stop (red or amber).
    """

    def __init__(self, env: "LaneChangeEnv", vehicles: int = 8, **kwargs) -> None:
        super().__init__(env)
        self.vehicles = vehicles

    def space(self) -> spaces.Space:
        return spaces.Box(low=-5.0, high=5.0, shape=(self.vehicles + 2, 6), dtype=np.float32)

    def observe(self) -> np.ndarray:
        env: LaneChangeEnv = self.env
        ego = env.vehicle
        obs = np.zeros((self.vehicles + 2, 6), dtype=np.float32)
        if ego is None or env.road is None:
            return obs
        net: StraightNetwork = env.road.network
        w = net.lane_width
        lane = ego.lane_index[2]
        obs[0] = (
            1.0,
            lane / max(net.lanes_count - 1, 1),
            -(ego.position[1] - lane * w) / w,
            ego.speed / 40.0,
            -ego.heading,
            ego.lane.speed_limit / 40.0,
        )
        limits = [net.get_lane(("0", "1", k)).speed_limit / 40.0 if 0 <= k < net.lanes_count else 0.0 for k in (lane - 1, lane, lane + 1)]
        sig = env.road.signal
        ahead = sig.x - ego.position[0] - ego.LENGTH / 2 if sig is not None else -1.0
        stop = ahead / 100.0 if ahead >= 0 else 5.0
        obs[1] = (1.0, *limits, stop, float(ahead >= 0 and env.road.stop_requested()))
        if net.lane_ends:
            obs[1, 1:] = lane_end_row(net, ego, obs[1, 1:])
        others = [v for v in env.road.vehicles if v is not ego]
        others.sort(key=lambda v: abs(v.position[0] - ego.position[0]))
        for i, v in enumerate(others[: self.vehicles]):
            vel = v.velocity - ego.velocity
            obs[i + 2] = (
                1.0,
                (v.position[0] - ego.position[0]) / 100.0,
                -(v.position[1] - ego.position[1]) / w,
                vel[0] / 40.0,
                -vel[1] / 40.0,
                v.lane.speed_limit / 40.0,
            )
        return np.clip(obs, -5.0, 5.0)


def lane_end_row(net: StraightNetwork, ego: Vehicle, row: np.ndarray) -> np.ndarray:
    """The road row (left, current, right limits/40, stop distance/100, stop flag) where lanes end, as the Scene
    shows them (envs.scene_extraction): an adjacent lane ending within LANE_END_RANGE reads as no lane (0), the
    ego's own ending lane has its tapered limit, and within LANE_END_STOP_RANGE its end reads as a stop line that
    asks to stop, unless the signal's line is nearer."""
    from envs.scene_extraction import LANE_END_RANGE, LANE_END_STOP_RANGE, lane_end_limit

    out = np.array(row, dtype=np.float32)
    lane, x = ego.lane_index[2], ego.position[0]
    for i, k in ((0, lane - 1), (2, lane + 1)):
        end = net.lane_end(k) if 0 <= k < net.lanes_count else None
        if end is not None and end - x <= LANE_END_RANGE:
            out[i] = 0.0
    end = net.lane_end(lane)
    if end is not None:
        ahead = end - x - ego.LENGTH / 2
        if end - x <= LANE_END_RANGE:
            out[1] = lane_end_limit(ego.lane.speed_limit, ahead) / 40.0
        if 0 <= ahead <= LANE_END_STOP_RANGE and ahead / 100.0 < out[3]:
            out[3], out[4] = ahead / 100.0, 1.0
    return out


def check_discrete_action(action: Any, space: spaces.Discrete, names: dict[int, str]) -> None:
    """An integer (Python or NumPy, not a bool) from 0 to ``space.n - 1``; else :class:`ActionError`."""
    scalar = isinstance(action, np.ndarray) and action.shape == () and action.dtype.kind in "iu"
    integer = (isinstance(action, (int, np.integer)) or scalar) and not isinstance(action, (bool, np.bool_))
    if not integer or not 0 <= int(action) < space.n:
        valid = ", ".join(f"{k} {v}" for k, v in names.items())
        raise ActionError(f"action {action!r} is not in the discrete action space: it must be an integer from 0 to {space.n - 1} ({valid})")


def check_continuous_action(action: Any, space: spaces.Box) -> None:
    """A finite numeric array of ``space.shape`` within its bounds (ACTION_TOLERANCE outside is clipped later,
    by highway-env); else :class:`ActionError`."""
    valid = (
        f"an array of shape {space.shape} of finite numbers in [{space.low.min():g}, {space.high.max():g}] "
        "([acceleration, steering] normalized onto the acceleration_range and steering_range; see agents.normalize_continuous)"
    )
    try:
        arr = np.asarray(action)
    except (TypeError, ValueError):  # e.g. a ragged list
        arr = np.asarray(None)
    if arr.dtype.kind not in "iuf" or arr.shape != space.shape:
        raise ActionError(f"action {action!r} is not in the continuous action space: it must be {valid}")
    if not np.all(np.isfinite(arr)):
        raise ActionError(f"action {action!r} is not finite: it must be {valid}")
    if np.any(arr < space.low - ACTION_TOLERANCE) or np.any(arr > space.high + ACTION_TOLERANCE):
        raise ActionError(f"action {action!r} is outside the action space: it must be {valid}")


def bumper_gap(lead: Vehicle, follower: Vehicle) -> float:
    """The longitudinal gap (m) from ``follower``'s front bumper to ``lead``'s rear bumper."""
    return float(lead.position[0] - follower.position[0] - (lead.LENGTH + follower.LENGTH) / 2)


class LaneChangeEnv(AbstractEnv):
    """The base environment; a scenario family sets ``FAMILY`` (see envs.scenarios)."""

    FAMILY = "dense"
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    # ------------------------------------------------------------------ configuration
    @classmethod
    def user_defaults(cls) -> dict[str, Any]:
        """Every key a user may set on this scenario, with its default."""
        from envs.scenarios import FAMILIES

        return {**copy.deepcopy(COMMON_DEFAULTS), **copy.deepcopy(FAMILIES[cls.FAMILY].defaults)}

    @classmethod
    def check_config(cls, config: dict) -> dict[str, Any]:
        """``config`` over :meth:`user_defaults`, checked by the common and this family's rules (envs.config)."""
        from envs.scenarios import FAMILIES

        family = FAMILIES[cls.FAMILY]
        validated = validate_config(config, cls.user_defaults(), family.rules, family.unknown_hint)
        family.refuse_unused(config)
        return validated

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(cls.check_config({}))
        config.update(cls._derived(config))
        return config

    @staticmethod
    def _derived(config: dict) -> dict:
        """highway-env's own keys, derived from ours."""
        if config["action_type"] == "continuous":
            action = {
                "type": "ContinuousAction",
                "acceleration_range": tuple(config["acceleration_range"]),
                "steering_range": tuple(config["steering_range"]),
                "longitudinal": True,
                "lateral": True,
                "clip": True,
            }
        else:
            action = {"type": "DiscreteMetaAction", "target_speeds": DISCRETE_TARGET_SPEEDS}
        return {
            "action": action,
            "observation": {"type": "LaneObservation", "vehicles": config["observation_vehicles"]},
            "offscreen_rendering": True,
        }

    def configure(self, config: dict | None) -> None:
        """Validate ``config`` (only the keys of :meth:`user_defaults` plus rendering keys) and apply it."""
        if not hasattr(self, "_user_config"):
            self._user_config = {}
        config = dict(config or {})
        passthrough = {k: config.pop(k) for k in list(config) if k in PASSTHROUGH_KEYS}
        merged = {**self._user_config, **config}
        validated = self.check_config(merged)
        self._user_config = merged
        self.config.update(validated)
        self.config.update(self._derived(validated))
        self.config.update(passthrough)

    def define_spaces(self) -> None:
        from highway_env.envs.common.action import action_factory

        self.observation_type = LaneObservation(self, vehicles=self.config["observation_vehicles"])
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    # ------------------------------------------------------------------ building the scene
    def _reset(self) -> None:
        from envs.scenarios import FAMILIES

        seed_rng = np.random.default_rng(int(self.np_random.integers(2**62)))
        self.scene_rng = np.random.default_rng(int(seed_rng.integers(2**62)))
        self.spawn_rng = np.random.default_rng(int(seed_rng.integers(2**62)))
        self.styled = FAMILIES[self.FAMILY].interactive
        if self.styled:  # drawn after the others: the families without styles keep their streams
            self.style_rng = np.random.default_rng(int(seed_rng.integers(2**62)))
        name, self.params = FAMILIES[self.FAMILY].draw(self.config, self.scene_rng)
        self.family = self.params.get("family", name)  # Mixed reports the family it drew
        cfg = self.params["config"]  # the effective config (Mixed randomizes it)
        self.effective_config = cfg
        sig = cfg["signal"]
        signal = (
            TrafficSignal(x=float(sig["position"]), red=float(sig["red"]), green=float(sig["green"]), offset=float(sig["offset"]))
            if sig
            else None
        )
        network = StraightNetwork(cfg["speed_limits"], cfg["lane_width"], lane_ends=self.params.get("lane_ends"))
        self.road = StraightRoad(network, np_random=self.np_random, signal=signal)
        self.road.interactive = self.styled
        lane = self.params["ego_lane"]
        limit = cfg["speed_limits"][lane]
        speed = cfg["ego_speed_factor"] * limit
        position = np.array([0.0, network.lane_center(lane)])
        if cfg["action_type"] == "continuous":
            ego = EgoVehicle(self.road, position, 0.0, speed)
            ego.configure_idm(cfg["ego_idm"] if cfg["ego_idm"] is not None else cfg["idm"])
            ego.mobil_at_standstill = self.styled
        else:
            ego = EgoMDPVehicle(self.road, position, 0.0, speed, target_speeds=DISCRETE_TARGET_SPEEDS)
        self.road.vehicles.append(ego)
        self.road.controlled = [ego]
        self.controlled_vehicles = [ego]
        self.key_vehicles: list[Vehicle] = []
        FAMILIES[self.FAMILY].populate(self, self.scene_rng)
        self._fill_background(self.scene_rng, initial=True)
        self.history: dict[Vehicle, deque] = {}
        self.history_start: dict[Vehicle, int] = {}
        self.step_count = 0
        self.record_history(initial=True)
        self._prev_velocity = ego.velocity.copy()
        self._prev_front_x = ego.position[0] + ego.LENGTH / 2
        self.last_red_violation = False
        self.red_violations = 0

    def add_traffic(
        self,
        lane: int,
        x: float,
        speed_factor: float,
        speed: float | None = None,
        lane_change: bool = True,
        key: bool = False,
        style: DriverStyle | None = None,
    ) -> TrafficVehicle:
        """Put an IDM/MOBIL vehicle on ``lane`` at ``x`` (world metres; the ego starts at 0).

        In the interactive families it is a :class:`StyledVehicle` with ``style`` (default: drawn by
        :meth:`draw_style`); the ``idm`` config overrides apply on top of the style."""
        net: StraightNetwork = self.road.network
        limit = self.effective_config["speed_limits"][lane]
        args = (self.road, np.array([x, net.lane_center(lane)]), 0.0, speed if speed is not None else speed_factor * limit)
        if self.styled:
            v = StyledVehicle(*args, style=style or self.draw_style(), speed_factor=speed_factor, enable_lane_change=lane_change)
        else:
            v = TrafficVehicle(*args, speed_factor=speed_factor, enable_lane_change=lane_change)
        v.configure_idm(self.effective_config["idm"])
        self.road.vehicles.append(v)
        if key:
            v.color = (240, 120, 40)
            self.key_vehicles.append(v)
        return v

    def draw_style(self) -> DriverStyle:
        """A driver style from the episode's style stream and the ``style_*`` / ``cooperative_share`` keys (envs.scenarios)."""
        from envs.scenarios import draw_style

        return draw_style(self.effective_config, self.style_rng)

    def lane_is_clear(self, lane: int, x: float, gap: float = MIN_SPAWN_GAP) -> bool:
        net: StraightNetwork = self.road.network
        lane_y = net.lane_center(lane)
        return all(abs(v.position[0] - x) >= gap or abs(v.position[1] - lane_y) > net.lane_width / 2 for v in self.road.vehicles)

    def _fill_background(self, rng: np.random.Generator, initial: bool) -> None:
        """Fill each lane of the window around the ego up to the configured density."""
        cfg = self.effective_config
        density = cfg["traffic_density"]
        if density <= 0:
            return
        ego_x = self.vehicle.position[0]
        lo, hi = ego_x - cfg["window_behind"], ego_x + cfg["window_ahead"]
        net: StraightNetwork = self.road.network
        exclusions = self.params.get("exclusions", [])
        per_lane = density * (hi - lo) / 100.0
        for lane in range(net.lanes_count):
            lane_y = net.lane_center(lane)
            present = sum(1 for v in self.road.vehicles if abs(v.position[1] - lane_y) <= net.lane_width / 2 and lo <= v.position[0] <= hi)
            missing = int(np.floor(per_lane - present + rng.uniform()))
            for _ in range(max(missing, 0)):
                factor = float(rng.uniform(*cfg["traffic_speed_factor"]))
                if initial:
                    x = float(rng.uniform(lo, hi))
                else:  # enter at the edge the ego is moving towards relative to this vehicle
                    faster = factor * cfg["speed_limits"][lane] > self.vehicle.speed
                    x = float(lo + rng.uniform(0, 15)) if faster else float(hi - rng.uniform(0, 15))
                near_ego = abs(x - ego_x) < 30.0 and (initial or abs(lane_y - self.vehicle.position[1]) < net.lane_width)
                excluded = any(lane == zl and zx0 <= x - ego_x <= zx1 for zl, zx0, zx1 in exclusions) and initial
                if net.lane_ends and self._near_lane_end(lane, x):
                    continue
                if self.styled and not self._room_to_enter(lane, x, factor * cfg["speed_limits"][lane]):
                    continue
                if near_ego or excluded or not self.lane_is_clear(lane, x):
                    continue
                self.add_traffic(lane, x, factor)

    def _room_to_enter(self, lane: int, x: float, speed: float) -> bool:
        """A vehicle entering ``lane`` at ``x`` with ``speed`` could stop (at SPAWN_BRAKING) behind the vehicles ahead of it."""
        net: StraightNetwork = self.road.network
        lane_y = net.lane_center(lane)
        for v in self.road.vehicles:
            ahead = v.position[0] - x
            if abs(v.position[1] - lane_y) <= net.lane_width / 2 and ahead > 0:
                room = MIN_SPAWN_GAP + max(speed * speed - v.speed * v.speed, 0.0) / (2 * SPAWN_BRAKING)
                if ahead < room:
                    return False
        return True

    def _near_lane_end(self, lane: int, x: float) -> bool:
        end = self.road.network.lane_end(lane)
        return end is not None and x > end - LANE_END_SPAWN_MARGIN

    def _recycle_traffic(self) -> None:
        cfg = self.effective_config
        ego_x = self.vehicle.position[0]
        lo, hi = ego_x - cfg["window_behind"], ego_x + cfg["window_ahead"]
        keep = []
        for v in self.road.vehicles:
            if v is self.vehicle or lo <= v.position[0] <= hi + 50.0:
                keep.append(v)
            else:
                self.history.pop(v, None)
                self.history_start.pop(v, None)
        self.road.vehicles = keep
        self._fill_background(self.spawn_rng, initial=False)

    # ------------------------------------------------------------------ history for the Scene
    def record_history(self, initial: bool = False) -> None:
        """Append every vehicle's present state to its history (``initial``: a new vehicle's earlier steps are
        extrapolated at constant velocity and marked valid)."""
        for v in self.road.vehicles:
            self._record_vehicle(v, initial)

    def _record_vehicle(self, v: Vehicle, initial: bool = False) -> None:
        dt = 1.0 / self.config["policy_frequency"]
        state = (v.position[0], v.position[1], v.heading, v.velocity[0], v.velocity[1])
        if v not in self.history:
            self.history[v] = deque(maxlen=HISTORY_STEPS)
            self.history_start[v] = self.step_count
            if initial:  # before the episode: constant-velocity extrapolation, marked valid
                for k in range(HISTORY_STEPS - 1, 0, -1):
                    self.history[v].append((state[0] - state[3] * k * dt, state[1] - state[4] * k * dt, *state[2:]))
                self.history_start[v] = self.step_count - (HISTORY_STEPS - 1)
        self.history[v].append(state)

    # ------------------------------------------------------------------ stepping
    def check_action(self, action) -> None:
        """Refuse, with :class:`ActionError`, an action outside the action space (nothing in the env changes)."""
        if isinstance(self.action_space, spaces.Discrete):
            check_discrete_action(action, self.action_space, self.action_type.actions)
        else:
            check_continuous_action(action, self.action_space)

    def step(self, action):
        self.check_action(action)
        ego = self.vehicle
        self._prev_velocity = ego.velocity.copy()
        self._prev_front_x = ego.position[0] + ego.LENGTH / 2
        self._was_red_at_start = self.road.red_light()
        return super().step(action)

    def _simulate(self, action=None) -> None:
        super()._simulate(action)
        self.step_count += 1
        self._recycle_traffic()
        self.record_history()
        ego = self.vehicle
        front_x = ego.position[0] + ego.LENGTH / 2
        sig = self.road.signal
        self.last_red_violation = bool(sig is not None and self._prev_front_x < sig.x <= front_x and self._was_red_at_start)
        self.red_violations += int(self.last_red_violation)

    def _off_road(self) -> bool:
        """Off the road's lanes, or (a lane drop) with the front past the end of the lane the ego is in."""
        ego = self.vehicle
        if not ego.on_road:
            return True
        end = self.road.network.lane_end(ego.lane_index[2]) if self.road.network.lane_ends else None
        return end is not None and ego.position[0] + ego.LENGTH / 2 > end

    def ego_indicating(self) -> int:
        """The ego's indicator, as a lane decision: -1 into the left lane, +1 into the right one, 0 none
        (envs.vehicles.indicated_lane: its lateral motion, or the merge its ending lane demands)."""
        k = indicated_lane(self.vehicle, self.road)
        return 0 if k is None else int(np.sign(k - self.vehicle.lane_index[2]))

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed or self._off_road())

    def _is_truncated(self) -> bool:
        return bool(self.time >= self.config["duration"] - 1e-9)

    def _rewards(self, action) -> dict[str, float]:
        ego = self.vehicle
        limit = ego.lane.speed_limit
        forward = ego.speed * np.cos(ego.heading)
        return {
            "progress": float(np.clip(forward / limit, 0.0, 1.0)) if ego.speed <= limit + SPEEDING_MARGIN else 1.0,
            "collision": float(ego.crashed),
            "speeding": float(ego.speed > limit + SPEEDING_MARGIN),
            "on_road": float(ego.on_road),
            "red_light": float(getattr(self, "last_red_violation", False)),
        }

    def _reward(self, action) -> float:
        r = self._rewards(action)
        return float(
            r["progress"] * r["on_road"]
            + self.config["collision_penalty"] * r["collision"]
            + self.config["speeding_penalty"] * r["speeding"]
            + self.config["red_light_penalty"] * r["red_light"]
        )

    def front_vehicle(self) -> Vehicle | None:
        return self.road.neighbour_vehicles(self.vehicle, self.vehicle.lane_index)[0]

    def relevant_gaps(self, front: Vehicle | None, indicating: int) -> list[float]:
        """Bumper-to-bumper gaps (m) to the agents most relevant to the ego's safety: the leader in its
        lane (``front``) and, while it indicates into another lane (``indicating``, :meth:`ego_indicating`),
        that lane's leader and follower (lanechange.metrics.step_safety_index)."""
        ego = self.vehicle
        gaps = [] if front is None else [bumper_gap(front, ego)]
        if indicating:
            ahead, behind = self.road.neighbour_vehicles(ego, (*ego.lane_index[:2], ego.lane_index[2] + indicating))
            gaps += [bumper_gap(v, w) for v, w in ((ahead, ego), (ego, behind)) if v is not None and w is not None]
        return gaps

    def _info(self, obs, action=None) -> dict:
        ego = self.vehicle
        dt = 1.0 / self.config["policy_frequency"]
        acc = (ego.velocity - self._prev_velocity) / dt if hasattr(self, "_prev_velocity") else np.zeros(2)
        direction = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        lon_acc = float(acc @ direction)
        lat_acc = float(direction[0] * acc[1] - direction[1] * acc[0])
        front = self.front_vehicle()
        gap = bumper_gap(front, ego) if front is not None else None
        indicating = self.ego_indicating()
        limit = float(ego.lane.speed_limit)
        sig = self.road.signal
        return {
            "x": float(ego.position[0]),
            "y": float(ego.position[1]),
            "speed": float(ego.speed),
            "lon_acc": lon_acc,
            "lat_acc": -lat_acc,  # left positive, as in the ego frame
            "lane_index": int(ego.lane_index[2]),
            "speed_limit": limit,
            "speeding": bool(ego.speed > limit + SPEEDING_MARGIN),
            "crashed": bool(ego.crashed),
            "offroad": bool(self._off_road()),
            "red_light_violation": bool(getattr(self, "last_red_violation", False)),
            "signal_red": bool(self.road.red_light()),
            "distance_to_stop_line": float(sig.x - ego.position[0] - ego.LENGTH / 2) if sig is not None else None,
            "gap_m": gap,
            "headway_s": (gap / max(ego.speed, 0.1)) if gap is not None else None,
            "relevant_gaps_m": self.relevant_gaps(front, indicating),
            "time": float(self.time),
            "family": getattr(self, "family", self.FAMILY),
            "indicating": indicating,
            "action": action,
        }

    def spawn_slow_vehicle_ahead(self, distance: float = 40.0, speed_factor: float = 0.3) -> TrafficVehicle:
        """Put a slow vehicle ``distance`` metres ahead of the ego in its lane (a play key)."""
        ego = self.vehicle
        v = self.add_traffic(ego.lane_index[2], ego.position[0] + distance, speed_factor, lane_change=False, key=True)
        self._record_vehicle(v)
        return v


__all__ = ["LaneChangeEnv", "LaneObservation", "ConfigError"]

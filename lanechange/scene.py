"""The Scene: the one data contract between simulators, datasets, predictor, planner and metrics.

A :class:`Scene` is a batch of driving situations, each expressed in the **ego frame at the
current time**: x forward, y to the left, heading counter-clockwise, the ego at the origin with
heading 0. Time runs at ``DT`` = 0.1 s. Agent states are ``(x, y, heading, vx, vy)`` with the
velocity in the same ego frame; index ``-1`` of a history is the current time step.

Candidate lanes are indexed by the decision ``alpha`` as in the paper: slot 0 is the left lane
(alpha = -1), slot 1 the current lane (alpha = 0), slot 2 the right lane (alpha = +1). A lane that
does not exist is masked out in ``lane_mask`` (its polyline is zeros), never invented.

Nothing here imports a simulator: the highway-env adapter (``envs.scene_extraction``) and a
dataset reader both produce Scenes, everything else consumes them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from lanechange.errors import SceneError

DT = 0.1
HISTORY_STEPS = 20
FUTURE_STEPS = 50
MAX_NEIGHBORS = 10
LANE_SLOTS = 3  # left (alpha=-1), current (alpha=0), right (alpha=+1)
LANE_POINTS = 50
LANE_POINT_SPACING = 4.0  # metres between polyline points in scenes built here
LANE_START = -20.0  # x of the first polyline point in scenes built here
STATE_FEATURES = ("x", "y", "heading", "vx", "vy")
STATE_DIM = len(STATE_FEATURES)
ALPHAS = (-1, 0, 1)


@dataclass
class Scene:
    """A batch of B scenes in the ego frame. Shapes use B batch, H history, N neighbours, P points,
    T future steps.

    Required:
        ego_history         (B, H, 5)  float   ego states, last step = now = (0, 0, 0, v, 0)
        ego_history_mask    (B, H)     bool
        neighbor_history    (B, N, H, 5) float
        neighbor_history_mask (B, N, H) bool   a neighbour exists iff valid at the last step
        ego_size            (B, 2)     float   length, width (m)
        neighbor_size       (B, N, 2)  float
        lanes               (B, 3, P, 3) float centreline points (x, y, heading), in driving order
        lane_mask           (B, 3)     bool    lane exists
        lane_speed_limit    (B, 3)     float   m/s (0 where masked)
        lane_width          (B, 3)     float   m
        stop_line           (B, 2)     float   (x, y) where the stop line crosses the current lane
        stop_line_mask      (B,)       bool    a stop line lies ahead
        signal_red          (B,)       bool    the signal at that line demands a stop
    Optional:
        stop_line_lane_only (B,)       bool    the line holds the current lane only (the end of a
                                               lane), not the whole road (a signal); None: False
                                               for every scene (datasets do not store it)
    Training labels (optional, all or none):
        ego_future          (B, T, 5), ego_future_mask (B, T)
        neighbor_future     (B, N, T, 5), neighbor_future_mask (B, N, T)
    """

    ego_history: torch.Tensor
    ego_history_mask: torch.Tensor
    neighbor_history: torch.Tensor
    neighbor_history_mask: torch.Tensor
    ego_size: torch.Tensor
    neighbor_size: torch.Tensor
    lanes: torch.Tensor
    lane_mask: torch.Tensor
    lane_speed_limit: torch.Tensor
    lane_width: torch.Tensor
    stop_line: torch.Tensor
    stop_line_mask: torch.Tensor
    signal_red: torch.Tensor
    stop_line_lane_only: torch.Tensor | None = None
    ego_future: torch.Tensor | None = None
    ego_future_mask: torch.Tensor | None = None
    neighbor_future: torch.Tensor | None = None
    neighbor_future_mask: torch.Tensor | None = None
    extras: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ derived views
    @property
    def batch_size(self) -> int:
        return self.ego_history.shape[0]

    @property
    def has_future(self) -> bool:
        return self.ego_future is not None

    @property
    def ego_state(self) -> torch.Tensor:
        """Current ego state for the dynamics model: (B, 4) = (x, y, heading, speed)."""
        now = self.ego_history[:, -1]
        speed = torch.linalg.vector_norm(now[:, 3:5], dim=-1)
        return torch.stack((now[:, 0], now[:, 1], now[:, 2], speed), dim=-1)

    @property
    def neighbor_speed(self) -> torch.Tensor:
        """(B, N) every neighbour's current speed (m/s)."""
        return torch.linalg.vector_norm(self.neighbor_history[:, :, -1, 3:5], dim=-1)

    @property
    def lane_only_stop_line(self) -> torch.Tensor:
        """(B,) bool: the stop line holds the current lane only (``stop_line_lane_only``, False where unset)."""
        if self.stop_line_lane_only is None:
            return torch.zeros_like(self.stop_line_mask)
        return self.stop_line_lane_only

    @property
    def lane_end_ahead(self) -> torch.Tensor:
        """(B,) bool: the ego's lane ends ahead (a present stop line that holds the current lane only)."""
        return self.lane_only_stop_line & self.stop_line_mask

    @property
    def neighbor_mask(self) -> torch.Tensor:
        """(B, N) bool: the neighbour is present now."""
        return self.neighbor_history_mask[:, :, -1]

    # ------------------------------------------------------------------ tensors
    def tensor_fields(self) -> dict[str, torch.Tensor]:
        """All tensor fields that are set, by name."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), torch.Tensor)}

    def replace(self, **changes) -> "Scene":
        return dataclasses.replace(self, **changes)

    def to(self, device=None, dtype: torch.dtype | None = None) -> "Scene":
        """Move to a device; ``dtype`` converts the float tensors only."""
        out = {}
        for name, t in self.tensor_fields().items():
            t = t.to(device) if device is not None else t
            if dtype is not None and t.is_floating_point():
                t = t.to(dtype)
            out[name] = t
        return self.replace(**out)

    def __getitem__(self, index) -> "Scene":
        """Select batch elements (an int keeps a batch of one)."""
        if isinstance(index, int):
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        return self.replace(**{k: v[index] for k, v in self.tensor_fields().items()})

    @staticmethod
    def stack(scenes: Sequence["Scene"]) -> "Scene":
        """Concatenate scenes along the batch axis."""
        if not scenes:
            raise SceneError("Scene.stack needs at least one scene")
        names = scenes[0].tensor_fields().keys()
        for s in scenes[1:]:
            if s.tensor_fields().keys() != names:
                differ = sorted(set(names) ^ set(s.tensor_fields()))
                raise SceneError(f"Scene.stack: scenes carry different fields ({', '.join(differ)} set in some, not in others)")
        return scenes[0].replace(**{n: torch.cat([getattr(s, n) for s in scenes], dim=0) for n in names})

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Plain arrays (for npz shards: no pickle)."""
        return {k: v.detach().cpu().numpy() for k, v in self.tensor_fields().items()}

    @staticmethod
    def from_numpy(arrays: dict[str, np.ndarray]) -> "Scene":
        names = {f.name for f in dataclasses.fields(Scene)} - {"extras"}
        unknown = set(arrays) - names
        if unknown:
            raise SceneError(f"unknown Scene fields {sorted(unknown)}; valid: {sorted(names)}")
        scene = Scene(**{k: torch.from_numpy(np.asarray(v)) for k, v in arrays.items()})
        scene.validate()
        return scene

    # ------------------------------------------------------------------ checks
    def validate(self) -> "Scene":
        """Check every shape and dtype; raise :class:`SceneError` naming the first bad tensor."""
        b = self.ego_history.shape[0] if self.ego_history.dim() >= 1 else -1
        h = self.ego_history.shape[1] if self.ego_history.dim() >= 2 else -1
        n = self.neighbor_history.shape[1] if self.neighbor_history.dim() >= 2 else -1
        p = self.lanes.shape[2] if self.lanes.dim() >= 3 else -1
        spec: dict[str, tuple[tuple, str]] = {
            "ego_history": ((b, h, STATE_DIM), "float"),
            "ego_history_mask": ((b, h), "bool"),
            "neighbor_history": ((b, n, h, STATE_DIM), "float"),
            "neighbor_history_mask": ((b, n, h), "bool"),
            "ego_size": ((b, 2), "float"),
            "neighbor_size": ((b, n, 2), "float"),
            "lanes": ((b, LANE_SLOTS, p, 3), "float"),
            "lane_mask": ((b, LANE_SLOTS), "bool"),
            "lane_speed_limit": ((b, LANE_SLOTS), "float"),
            "lane_width": ((b, LANE_SLOTS), "float"),
            "stop_line": ((b, 2), "float"),
            "stop_line_mask": ((b,), "bool"),
            "signal_red": ((b,), "bool"),
        }
        if self.stop_line_lane_only is not None:
            spec["stop_line_lane_only"] = ((b,), "bool")
        futures = [self.ego_future, self.ego_future_mask, self.neighbor_future, self.neighbor_future_mask]
        if any(f is not None for f in futures):
            if any(f is None for f in futures):
                raise SceneError("Scene futures: set all of ego_future, ego_future_mask, neighbor_future, neighbor_future_mask or none")
            t = self.ego_future.shape[1] if self.ego_future.dim() >= 2 else -1
            spec.update(
                ego_future=((b, t, STATE_DIM), "float"),
                ego_future_mask=((b, t), "bool"),
                neighbor_future=((b, n, t, STATE_DIM), "float"),
                neighbor_future_mask=((b, n, t), "bool"),
            )
        dtype = None
        for name, (shape, kind) in spec.items():
            t = getattr(self, name)
            if not isinstance(t, torch.Tensor):
                raise SceneError(f"Scene.{name} must be a torch.Tensor, got {type(t).__name__}")
            if tuple(t.shape) != shape:
                want = "x".join("?" if s < 0 else str(s) for s in shape)
                raise SceneError(f"Scene.{name} has shape {tuple(t.shape)}, expected ({want})")
            if kind == "bool" and t.dtype != torch.bool:
                raise SceneError(f"Scene.{name} must be bool, got {t.dtype}")
            if kind == "float":
                if not t.is_floating_point():
                    raise SceneError(f"Scene.{name} must be a float tensor, got {t.dtype}")
                dtype = dtype or t.dtype
                if t.dtype != dtype:
                    raise SceneError(f"Scene.{name} is {t.dtype} but other float tensors are {dtype}")
                if not torch.isfinite(t).all():
                    raise SceneError(f"Scene.{name} contains NaN or infinite values")
        if not self.lane_mask[:, 1].all():
            raise SceneError("Scene.lane_mask: the current lane (slot 1) must exist in every scene")
        return self


# ---------------------------------------------------------------------- builders
def straight_lane_polylines(
    lateral_offsets: Sequence[float | None],
    points: int = LANE_POINTS,
    spacing: float = LANE_POINT_SPACING,
    start: float = LANE_START,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Centrelines of straight lanes parallel to the ego heading.

    ``lateral_offsets``: the y of the left, current and right lane centres (None = no lane).
    Returns ``lanes`` (3, P, 3) and ``lane_mask`` (3,).
    """
    xs = start + spacing * torch.arange(points, dtype=dtype)
    lanes = torch.zeros(LANE_SLOTS, points, 3, dtype=dtype)
    mask = torch.zeros(LANE_SLOTS, dtype=torch.bool)
    for slot, y in enumerate(lateral_offsets):
        if y is None:
            continue
        lanes[slot, :, 0] = xs
        lanes[slot, :, 1] = y
        mask[slot] = True
    return lanes, mask


def constant_velocity_history(x: float, y: float, vx: float, vy: float = 0.0, steps: int = HISTORY_STEPS, dt: float = DT) -> torch.Tensor:
    """A (steps, 5) history ending at (x, y) having moved at constant velocity."""
    ago = dt * torch.arange(steps - 1, -1, -1, dtype=torch.float64)
    heading = float(np.arctan2(vy, vx)) if (vx or vy) else 0.0
    hist = torch.stack(
        (x - vx * ago, y - vy * ago, torch.full_like(ago, heading), torch.full_like(ago, vx), torch.full_like(ago, vy)), dim=-1
    )
    return hist.float()


def make_straight_scene(
    ego_speed: float = 20.0,
    neighbors: Sequence[tuple[float, float, float]] = (),
    lanes_available: tuple[bool, bool, bool] = (True, True, True),
    speed_limits: tuple[float, float, float] = (25.0, 25.0, 25.0),
    lane_width: float = 4.0,
    ego_lateral_offset: float = 0.0,
    stop_line_x: float | None = None,
    signal_red: bool = False,
    max_neighbors: int = MAX_NEIGHBORS,
    stop_line_lane_only: bool | None = None,
) -> Scene:
    """A single-scene batch on a straight road, every agent at constant velocity.

    ``neighbors``: (x, y, vx) per vehicle, in the ego frame. ``ego_lateral_offset`` is the ego's y
    relative to its lane centre (the lanes are shifted by its negative). ``stop_line_lane_only``
    sets the Scene field (None leaves it unset). Handy for tests and demos.
    """
    if len(neighbors) > max_neighbors:
        raise SceneError(f"make_straight_scene: {len(neighbors)} neighbours exceed max_neighbors={max_neighbors}")
    c = -ego_lateral_offset
    offsets = [c + lane_width if lanes_available[0] else None, c, c - lane_width if lanes_available[2] else None]
    lanes, lane_mask = straight_lane_polylines(offsets)
    nb_hist = torch.zeros(max_neighbors, HISTORY_STEPS, STATE_DIM)
    nb_mask = torch.zeros(max_neighbors, HISTORY_STEPS, dtype=torch.bool)
    for i, (x, y, vx) in enumerate(neighbors):
        nb_hist[i] = constant_velocity_history(x, y, vx)
        nb_mask[i] = True
    limits = torch.tensor(speed_limits, dtype=torch.float32) * lane_mask
    scene = Scene(
        ego_history=constant_velocity_history(0.0, 0.0, ego_speed)[None],
        ego_history_mask=torch.ones(1, HISTORY_STEPS, dtype=torch.bool),
        neighbor_history=nb_hist[None],
        neighbor_history_mask=nb_mask[None],
        ego_size=torch.tensor([[5.0, 2.0]]),
        neighbor_size=torch.tensor([5.0, 2.0]).repeat(1, max_neighbors, 1),
        lanes=lanes[None],
        lane_mask=lane_mask[None],
        lane_speed_limit=limits[None],
        lane_width=torch.full((1, LANE_SLOTS), lane_width),
        stop_line=torch.tensor([[stop_line_x if stop_line_x is not None else 0.0, c]]),
        stop_line_mask=torch.tensor([stop_line_x is not None]),
        signal_red=torch.tensor([bool(signal_red)]),
        stop_line_lane_only=None if stop_line_lane_only is None else torch.tensor([bool(stop_line_lane_only)]),
    )
    return scene.validate()


def constant_velocity_prediction(scene: Scene, steps: int = FUTURE_STEPS, dt: float = DT) -> torch.Tensor:
    """Neighbours' futures at constant velocity: (B, N, T, 3) = (x, y, heading).

    The predicted-trajectory format the planner consumes; also the `cv-prediction` ablation.
    """
    now = scene.neighbor_history[:, :, -1]  # (B, N, 5)
    t = dt * torch.arange(1, steps + 1, dtype=now.dtype, device=now.device)
    x = now[..., None, 0] + now[..., None, 3] * t
    y = now[..., None, 1] + now[..., None, 4] * t
    heading = now[..., None, 2].expand_as(x)
    return torch.stack((x, y, heading), dim=-1)


def anchor_predictions(scene: Scene, predictions: torch.Tensor, dt: float = DT) -> torch.Tensor:
    """Shift each neighbour's predicted trajectory (B, N, T, 3) so that its first point is one
    constant-velocity step from the neighbour's current state; the shape of the trajectory (its
    displacements from step to step) is kept.

    A learned predictor's error at the first step is mostly a constant offset of the whole
    trajectory (measured for the shipped model on held-out samples: median 0.23 m, 90th percentile
    4 m at the first step for vehicles more than 80 m ahead, with the same sign later), and the
    planner reads the neighbours' velocities from the steps of their trajectories, so a jump between
    the current position and the first predicted point reads as a leader driving backwards at tens
    of m/s. Anchoring removes the jump.
    """
    first = constant_velocity_prediction(scene, steps=1, dt=dt)[..., 0, 0:2]  # (B, N, 2)
    offset = predictions[..., 0, 0:2] - first
    shifted = predictions[..., 0:2] - offset[..., None, :]
    return torch.cat((shifted, predictions[..., 2:]), dim=-1)


# ---------------------------------------------------------------------- frames
def world_to_ego(xy: np.ndarray, origin: np.ndarray, origin_heading: float) -> np.ndarray:
    """Right-handed world points (..., 2) into the frame at ``origin`` with heading ``origin_heading``."""
    c, s = np.cos(origin_heading), np.sin(origin_heading)
    d = np.asarray(xy, dtype=np.float64) - origin
    return np.stack((c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]), axis=-1)


def ego_to_world(xy: np.ndarray, origin: np.ndarray, origin_heading: float) -> np.ndarray:
    """The inverse of :func:`world_to_ego`."""
    c, s = np.cos(origin_heading), np.sin(origin_heading)
    p = np.asarray(xy, dtype=np.float64)
    return np.stack((c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]), axis=-1) + origin


def only_lane(scene: Scene, alpha: torch.Tensor) -> Scene:
    """The scene with a single candidate lane: slot ``alpha + 1`` of each element moved to the current
    slot, the other slots masked. A planner then has no lane decision to make (the DIPP baseline).

    A stop line that holds the current lane only (``stop_line_lane_only``, the end of that lane) does
    not hold another chosen lane: where ``alpha`` is not 0 it is dropped (no stop line ahead)."""
    idx = (alpha.long() + 1).clamp(0, LANE_SLOTS - 1)
    rows = torch.arange(scene.batch_size, device=scene.lane_mask.device)
    if not scene.lane_mask[rows, idx].all():
        raise SceneError("only_lane: the chosen lane does not exist in every scene")

    def pick(t: torch.Tensor) -> torch.Tensor:
        out = torch.zeros_like(t)
        out[:, 1] = t[rows, idx]
        return out

    mask = torch.zeros_like(scene.lane_mask)
    mask[:, 1] = True
    stops = {}
    if scene.stop_line_lane_only is not None:
        elsewhere = idx != 1
        stops = {
            "stop_line_mask": scene.stop_line_mask & ~(scene.stop_line_lane_only & elsewhere),
            "stop_line_lane_only": scene.stop_line_lane_only & ~elsewhere,
        }
    return scene.replace(
        lanes=pick(scene.lanes),
        lane_mask=mask,
        lane_speed_limit=pick(scene.lane_speed_limit),
        lane_width=pick(scene.lane_width),
        **stops,
    )

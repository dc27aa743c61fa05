"""The highway-env adapter of the Scene contract: a running LaneChangeEnv -> lanechange.scene.Scene.

This is the one place where highway-env's frame (x along the road, y to the right, heading
clockwise on screen) becomes the right-handed ego frame of the Scene (x forward, y left):
``to_right_handed`` flips y and heading; ``lanechange.scene.world_to_ego`` does the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from lanechange.scene import (
    HISTORY_STEPS,
    LANE_POINT_SPACING,
    LANE_POINTS,
    LANE_SLOTS,
    LANE_START,
    MAX_NEIGHBORS,
    STATE_DIM,
    Scene,
    ego_to_world,
    world_to_ego,
)

STOP_LINE_RANGE = 250.0  # m ahead within which a stop line enters the scene
LANE_END_RANGE = STOP_LINE_RANGE  # m ahead within which the end of a lane (a lane drop) enters the scene
# The ego's own ending lane: its limit in the scene tapers to what allows a stop LANE_END_TAPER_GAP before the
# end at LANE_END_TAPER_DECEL, and within LANE_END_STOP_RANGE its end is a red stop line (a stop at 3 m/s^2
# from 22 m/s takes 80 m).
LANE_END_TAPER_DECEL = 1.5  # m/s^2
LANE_END_TAPER_GAP = 10.0  # m
LANE_END_STOP_RANGE = 80.0  # m


def to_right_handed(states: np.ndarray) -> np.ndarray:
    """highway-env states (..., 5) = (x, y, heading, vx, vy), y right -> y left."""
    out = np.array(states, dtype=np.float64, copy=True)
    out[..., 1] *= -1.0
    out[..., 2] *= -1.0
    out[..., 4] *= -1.0
    return out


@dataclass
class EgoFrame:
    """Where the Scene's ego frame sits in highway-env's world; converts plans back for drawing."""

    origin: np.ndarray  # right-handed world (x, y_left)
    heading: float  # right-handed

    def to_world(self, xy_ego: np.ndarray) -> np.ndarray:
        """Ego-frame points (..., 2) -> highway-env world points (x, y right)."""
        w = ego_to_world(xy_ego, self.origin, self.heading)
        return np.stack((w[..., 0], -w[..., 1]), axis=-1)

    def states_to_ego(self, states_rh: np.ndarray) -> np.ndarray:
        """Right-handed world states (..., 5) -> ego-frame states."""
        out = np.empty_like(states_rh)
        out[..., :2] = world_to_ego(states_rh[..., :2], self.origin, self.heading)
        out[..., 2] = np.arctan2(np.sin(states_rh[..., 2] - self.heading), np.cos(states_rh[..., 2] - self.heading))
        c, s = np.cos(self.heading), np.sin(self.heading)
        vx, vy = states_rh[..., 3], states_rh[..., 4]
        out[..., 3] = c * vx + s * vy
        out[..., 4] = -s * vx + c * vy
        return out


def ego_frame(env) -> EgoFrame:
    ego = env.unwrapped.vehicle
    return EgoFrame(origin=np.array([ego.position[0], -ego.position[1]]), heading=float(-ego.heading))


def _history_array(track) -> tuple[np.ndarray, np.ndarray]:
    """A vehicle's recorded track -> (H, 5) right-handed states aligned to the end, and (H,) mask."""
    hist = np.zeros((HISTORY_STEPS, STATE_DIM))
    mask = np.zeros(HISTORY_STEPS, dtype=bool)
    rows = np.asarray(track, dtype=np.float64)[-HISTORY_STEPS:]
    if len(rows):
        hist[-len(rows) :] = to_right_handed(rows)
        mask[-len(rows) :] = True
    return hist, mask


def lane_end_limit(limit: float, distance: float) -> float:
    """The speed limit the Scene shows for the ego's own lane ``distance`` metres before its end."""
    return float(min(limit, np.sqrt(2.0 * LANE_END_TAPER_DECEL * max(distance - LANE_END_TAPER_GAP, 0.0))))


def _ends_ahead(net, lane_id: int, x: float) -> bool:
    """Lane ``lane_id`` ends within LANE_END_RANGE ahead of ``x``, or has ended."""
    end = net.lane_end(lane_id) if net.lane_ends else None
    return end is not None and end - x <= LANE_END_RANGE


def neighbor_vehicles(env, max_neighbors: int = MAX_NEIGHBORS) -> list:
    """The vehicles a Scene of ``env`` holds as its neighbours, in slot order: the ``max_neighbors``
    recorded vehicles nearest to the ego now, nearest first."""
    env = env.unwrapped
    ego = env.vehicle
    others = [v for v in env.road.vehicles if v is not ego and v in env.history]
    others.sort(key=lambda v: float(np.hypot(*(v.position - ego.position))))
    return others[:max_neighbors]


def scene_from_env(env, max_neighbors: int = MAX_NEIGHBORS, return_vehicles: bool = False):
    """The current Scene of a LaneChangeEnv (batch of one, float32).

    Neighbours are the ``max_neighbors`` vehicles nearest to the ego now, nearest first. Lane slots
    are the lanes left of, at, and right of the ego's closest lane; a lane beyond the road's edge is
    masked. ``signal_red`` is set while the signal asks to stop (red or amber).

    A lane that ends (a lane drop) within LANE_END_RANGE ahead, or has ended, is shown as the planner
    understands it: an adjacent one is masked (unavailable); the ego's own keeps its slot with its
    speed limit tapered (:func:`lane_end_limit`: the adjacent lanes become the faster ones, so the
    planner merges out), and within LANE_END_STOP_RANGE its end is a stop line with ``signal_red``
    and ``stop_line_lane_only`` set (the ego must not pass it in that lane), unless a signal's line
    lies nearer.
    With ``return_vehicles`` it returns ``(scene, neighbour_vehicles)``, the vehicles in slot order.
    """
    env = env.unwrapped
    ego = env.vehicle
    frame = ego_frame(env)
    net = env.road.network
    width = net.lane_width

    ego_hist, ego_mask = _history_array(env.history[ego])
    ego_hist = frame.states_to_ego(ego_hist)
    others = neighbor_vehicles(env, max_neighbors)
    nb_hist = np.zeros((max_neighbors, HISTORY_STEPS, STATE_DIM))
    nb_mask = np.zeros((max_neighbors, HISTORY_STEPS), dtype=bool)
    nb_size = np.zeros((max_neighbors, 2))
    for i, v in enumerate(others):
        h, m = _history_array(env.history[v])
        nb_hist[i] = frame.states_to_ego(h) * m[:, None]
        nb_mask[i] = m
        nb_size[i] = (v.LENGTH, v.WIDTH)
    ego_hist *= ego_mask[:, None]

    lane_id = ego.lane_index[2]
    xs = ego.position[0] + LANE_START + LANE_POINT_SPACING * np.arange(LANE_POINTS)
    lanes = np.zeros((LANE_SLOTS, LANE_POINTS, 3))
    lane_mask = np.zeros(LANE_SLOTS, dtype=bool)
    limits = np.zeros(LANE_SLOTS)
    for slot, k in enumerate((lane_id - 1, lane_id, lane_id + 1)):
        if not 0 <= k < net.lanes_count or (slot != 1 and _ends_ahead(net, k, ego.position[0])):
            continue
        world = np.stack((xs, np.full_like(xs, -net.lane_center(k))), axis=-1)  # right-handed
        lanes[slot, :, :2] = world_to_ego(world, frame.origin, frame.heading)
        lanes[slot, :, 2] = -frame.heading
        lane_mask[slot] = True
        limits[slot] = net.get_lane(("0", "1", k)).speed_limit
        if slot == 1 and _ends_ahead(net, k, ego.position[0]):
            limits[slot] = lane_end_limit(limits[slot], net.lane_end(k) - (ego.position[0] + ego.LENGTH / 2))

    sig = env.road.signal
    stop_line = np.zeros(2)
    stop_present = False
    if sig is not None and 0.0 <= sig.x - ego.position[0] <= STOP_LINE_RANGE:
        stop_line = world_to_ego(np.array([sig.x, -net.lane_center(lane_id)]), frame.origin, frame.heading)
        stop_present = True
    stop_red = bool(stop_present and env.road.stop_requested())
    lane_only = False
    end = net.lane_end(lane_id) if net.lane_ends else None
    if end is not None and 0.0 <= end - ego.position[0] <= LANE_END_STOP_RANGE and not (stop_present and sig.x <= end):
        stop_line = world_to_ego(np.array([end, -net.lane_center(lane_id)]), frame.origin, frame.heading)
        stop_present = stop_red = lane_only = True

    def f(a):
        return torch.as_tensor(np.asarray(a), dtype=torch.float32)[None]

    scene = Scene(
        ego_history=f(ego_hist),
        ego_history_mask=torch.as_tensor(ego_mask)[None],
        neighbor_history=f(nb_hist),
        neighbor_history_mask=torch.as_tensor(nb_mask)[None],
        ego_size=f([ego.LENGTH, ego.WIDTH]),
        neighbor_size=f(nb_size),
        lanes=f(lanes),
        lane_mask=torch.as_tensor(lane_mask)[None],
        lane_speed_limit=f(limits),
        lane_width=f(np.full(LANE_SLOTS, width)),
        stop_line=f(stop_line),
        stop_line_mask=torch.tensor([stop_present]),
        signal_red=torch.tensor([stop_red]),
        stop_line_lane_only=torch.tensor([lane_only]),
    ).validate()
    return (scene, others) if return_vehicles else scene

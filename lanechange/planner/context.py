"""What the planner needs to know about a scene: :class:`PlannerContext`.

:meth:`PlannerContext.from_scene` turns a :class:`~lanechange.scene.Scene` and the predicted
neighbour trajectories (B, N, T, 3) into the tensors the objective reads:

* for every candidate lane (slot 0/1/2 = alpha -1/0/+1): its centreline, availability and speed
  limit;
* the **leading vehicle** (LV) of each lane: the nearest neighbour in that lane whose centre is
  ahead of the ego's centre (x >= 0) at the current time;
* the **vehicle approaching from behind** (NV) in each adjacent lane (slots 0 and 2): the nearest
  neighbour in that lane with x < 0;
* their future positions, taken from the predictions (this is where prediction meets planning),
  and their longitudinal velocities, by finite differences of the predicted positions (the first
  difference starts from the neighbour's current position in the scene);
* every neighbour's predicted position and size, for the collision hinge, and, for a neighbour in
  the ego's path now, which side of the ego it is on (a plan may not pass *through* it);
* the stop line, active where the signal is red and the ego's rear bumper has not passed it (the line
  ahead of the ego, under it, or passed by the front bumper by less than the ego's length; see
  :func:`stop_line_active`).

A neighbour belongs to lane k when its lateral distance to the lane's centreline is at most half
the lane width (nearest lane wins). Selection is done once, at the current time, and is not
differentiated; the selected vehicles' futures are gathered from the predictions differentiably,
so gradients of the plan reach the predictor.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields

import torch

from lanechange.dynamics import DT
from lanechange.errors import PlannerInputError
from lanechange.scene import LANE_SLOTS, Scene


def check_tensor(name: str, t, shape: tuple, dtype: torch.dtype | None = None, float_ok: bool = True) -> None:
    """Raise :class:`PlannerInputError` naming ``name`` unless ``t`` is a tensor of ``shape``.

    ``shape`` entries of ``None`` match any size. ``dtype`` (if given) must match exactly.
    """
    if not isinstance(t, torch.Tensor):
        raise PlannerInputError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape, strict=True)):
        want = "x".join("?" if s is None else str(s) for s in shape)
        raise PlannerInputError(f"{name} has shape {tuple(t.shape)}, expected ({want})")
    if float_ok and not t.is_floating_point():
        raise PlannerInputError(f"{name} must be a float tensor, got {t.dtype}")
    if dtype is not None and t.dtype != dtype:
        raise PlannerInputError(f"{name} is {t.dtype} but the scene is {dtype}")
    if float_ok and not torch.isfinite(t).all():
        raise PlannerInputError(f"{name} contains NaN or infinite values")


MERGE_TURN = 1e-4  # rad: lane_segments merges runs of segments that turn by less than this in all
MERGE_LENGTH = 50.0  # m: ... and are shorter than this together


def lane_segments(lanes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The segments of the lane polylines (B, 3, P, 3), with straight runs merged: start points a
    and direction vectors d, each (B, 3, S, 2), S <= P - 1.

    A polyline vertex is dropped where the segments around it are collinear: it is kept only where
    the cumulative absolute turning angle since the first vertex passes another multiple of
    ``MERGE_TURN``, or the length along the polyline another multiple of ``MERGE_LENGTH``. A merged
    run therefore turns by less than 1e-4 rad in all over at most ~50 m, and its chord is within
    ~5 mm of the vertices it replaces (exactly on them for straight lanes, where 49 segments of 4 m
    become 4). The nearest-segment search of every planner residual evaluation is over S segments,
    so this is what makes it cheap on straight roads; curved lanes keep every vertex. Lanes with
    fewer kept segments than the longest are padded with copies of their last segment (the same
    segment twice changes no nearest-segment distance).
    """
    pts = lanes[..., :2]
    d = pts[:, :, 1:] - pts[:, :, :-1]  # (B,3,S,2)
    S = d.shape[2]
    if S <= 1:
        return pts[:, :, :-1], d
    with torch.no_grad():
        ang = torch.atan2(d[..., 1], d[..., 0])
        turn = (torch.remainder(ang[..., 1:] - ang[..., :-1] + math.pi, 2 * math.pi) - math.pi).abs()  # at vertices 1..S-1
        turn_bucket = torch.floor(torch.cumsum(turn, -1) / MERGE_TURN)
        length_bucket = torch.floor(torch.cumsum(torch.linalg.vector_norm(d, dim=-1), -1)[..., :-1] / MERGE_LENGTH)
        zero = torch.zeros_like(turn_bucket[..., :1])
        new_turn = turn_bucket != torch.cat((zero, turn_bucket[..., :-1]), -1)
        inner = new_turn | (length_bucket != torch.cat((zero, length_bucket[..., :-1]), -1))
        keep = torch.cat((torch.ones_like(inner[..., :1]), inner, torch.ones_like(inner[..., :1])), -1)  # (B,3,P)
        count = keep.sum(-1)  # (B,3) kept vertices, >= 2
        n_seg = int(count.max()) - 1
        if n_seg == S:
            return pts[:, :, :-1], d
        order = torch.arange(S + 1, device=lanes.device)
        kept = torch.where(keep, order, order + S + 1).argsort(-1)  # kept vertex indices first, in order
        k = torch.minimum(torch.arange(n_seg, device=lanes.device), (count - 2)[..., None])  # (B,3,n_seg)
        start = torch.gather(kept, -1, k)
        end = torch.gather(kept, -1, k + 1)
    a = torch.gather(pts, 2, start[..., None].expand(-1, -1, -1, 2))
    return a, torch.gather(pts, 2, end[..., None].expand(-1, -1, -1, 2)) - a


def lateral_offsets(points: torch.Tensor, lanes: torch.Tensor | tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Signed lateral offset (left positive) of ``points`` (B, Q, 2) to each lane (B, 3, P, 3), or to
    its :func:`lane_segments` (a, d).

    Uses the nearest polyline segment (distance to the clamped segment), measured along that
    segment's left normal. Returns (B, 3, Q).
    """
    a, d = lane_segments(lanes) if isinstance(lanes, torch.Tensor) else lanes
    a, d = a[:, :, :, None], d[:, :, :, None]  # (B,3,S,1,2)
    p = points[:, None, None]  # (B,1,1,Q,2)
    seg2 = (d * d).sum(-1).clamp_min(1e-9)
    rel = p - a
    tt = ((rel * d).sum(-1) / seg2).clamp(0.0, 1.0)
    dist2 = ((rel - tt[..., None] * d) ** 2).sum(-1)  # (B,3,S,Q)
    idx = dist2.argmin(dim=2, keepdim=True)  # (B,3,1,Q)
    seg = torch.gather(d.expand(-1, -1, -1, points.shape[1], -1), 2, idx[..., None].expand(-1, -1, -1, -1, 2)).squeeze(2)
    rel_s = torch.gather(rel, 2, idx[..., None].expand(-1, -1, -1, -1, 2)).squeeze(2)  # (B,3,Q,2)
    n = torch.stack((-seg[..., 1], seg[..., 0]), -1)
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(1e-9)
    return (rel_s * n).sum(-1)


def stop_line_active(scene: Scene) -> torch.Tensor:
    """(B,) bool: the signal is red and the stop line is not behind the ego's rear bumper (x > -l/2 in
    the ego frame: ahead of the ego, at its centre, or under it). A line the front bumper has already
    passed by less than the ego's length still holds the ego (the red-light term then asks it to stop
    braking from where it is, :mod:`lanechange.planner.terms.red_light`); ``x > 0`` here let a plan
    with the line at 0 m speed up through it."""
    return scene.stop_line_mask & scene.signal_red & (scene.stop_line[:, 0] > -scene.ego_size[:, 0] / 2)


LEADER_HEADWAY_S = 2.0
"""s: a leader is in reach if the ego could come within this time headway of it over the horizon."""


def leader_within_reach(gap: torch.Tensor, v_leader: torch.Tensor, v_ego: torch.Tensor, horizon_s: float) -> torch.Tensor:
    """Whether a leader ``gap`` m ahead (bumper to bumper) at ``v_leader`` m/s can matter to a plan:
    an ego at ``v_ego`` m/s (the faster of its speed and the lane's limit) for ``horizon_s`` would come
    within ``LEADER_HEADWAY_S`` of it. Elementwise, bool."""
    return gap - (v_ego - v_leader).clamp_min(0.0) * horizon_s < v_ego * LEADER_HEADWAY_S


@dataclass
class PlannerContext:
    """Everything the objective reads, batched. Shapes: B batch, T horizon, N neighbours, P points.

    x0              (B, 4)       ego state (x, y, heading, speed)
    ego_length      (B,)         m
    ego_width       (B,)         m
    lanes           (B, 3, P, 3) centrelines (x, y, heading); slot 0/1/2 = alpha -1/0/+1
    lane_mask       (B, 3)       bool, the lane exists
    lane_width      (B, 3)       m
    speed_limit     (B, 3)       m/s
    lv_pos          (B, 3, T, 2) predicted position of each lane's leading vehicle
    lv_vel          (B, 3, T)    its longitudinal velocity (finite differences)
    lv_mask         (B, 3)       bool, the lane has a leading vehicle within reach (:func:`leader_within_reach`)
    lv_length       (B, 3)       m
    lv_index        (B, 3)       long, which neighbour it is (meaningless where lv_mask is False)
    nv_pos, nv_vel, nv_mask, nv_length, nv_index: the same for the vehicle approaching from behind
                                 (slot 1 is always masked: only adjacent lanes have one)
    obs_pos         (B, N, T, 2) every neighbour's predicted position (collision hinge)
    obs_heading     (B, N, T)    every neighbour's predicted heading (the constraints' footprints)
    obs_size        (B, N, 2)    length, width
    obs_mask        (B, N)       bool
    obs_side        (B, N)       +1 / -1: the neighbour is in the ego's path now (laterally within
                                 the two half-widths) and ahead / behind it; 0 otherwise
    stop_x          (B,)         x of the stop line
    stop_active     (B,)         bool: red signal and the line not behind the ego's rear bumper
    stop_lane_only  (B,)         bool: the line holds the current lane (slot 1) only, the end of a
                                 lane (:attr:`lanechange.scene.Scene.lane_only_stop_line`): a plan
                                 that leaves the lane may pass it
    """

    x0: torch.Tensor
    ego_length: torch.Tensor
    ego_width: torch.Tensor
    lanes: torch.Tensor
    lane_mask: torch.Tensor
    lane_width: torch.Tensor
    speed_limit: torch.Tensor
    lv_pos: torch.Tensor
    lv_vel: torch.Tensor
    lv_mask: torch.Tensor
    lv_length: torch.Tensor
    lv_index: torch.Tensor
    nv_pos: torch.Tensor
    nv_vel: torch.Tensor
    nv_mask: torch.Tensor
    nv_length: torch.Tensor
    nv_index: torch.Tensor
    obs_pos: torch.Tensor
    obs_heading: torch.Tensor
    obs_size: torch.Tensor
    obs_mask: torch.Tensor
    obs_side: torch.Tensor
    stop_x: torch.Tensor
    stop_active: torch.Tensor
    stop_lane_only: torch.Tensor

    @functools.cached_property
    def segments(self) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`lane_segments` of ``lanes``: start points and directions (B, 3, S, 2), computed once."""
        return lane_segments(self.lanes)

    @property
    def batch_size(self) -> int:
        return self.x0.shape[0]

    @property
    def horizon(self) -> int:
        return self.lv_pos.shape[2]

    @property
    def dtype(self) -> torch.dtype:
        return self.x0.dtype

    def __getitem__(self, index) -> "PlannerContext":
        if isinstance(index, int):
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        return PlannerContext(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def from_scene(scene: Scene, predictions: torch.Tensor, dt: float = DT) -> "PlannerContext":
        """Pick each lane's LV and NV from ``scene`` and take their futures from ``predictions``.

        ``predictions`` (B, N, T, 3) = predicted (x, y, heading) of the scene's neighbours in the
        ego frame, T steps of ``dt`` after the current time (e.g. the predictor's output, or
        :func:`lanechange.scene.constant_velocity_prediction`). Raises
        :class:`PlannerInputError` (a ValueError) naming any bad tensor.
        """
        if not isinstance(scene, Scene):
            raise PlannerInputError(f"scene must be a lanechange.scene.Scene, got {type(scene).__name__}")
        scene.validate()
        B, N = scene.neighbor_history.shape[:2]
        dtype = scene.ego_history.dtype
        check_tensor("predictions", predictions, (B, N, None, 3), dtype)
        T = predictions.shape[2]
        if T < 1:
            raise PlannerInputError("predictions has shape with T=0 steps; need at least one")

        now = scene.neighbor_history[:, :, -1]  # (B,N,5)
        present = scene.neighbor_mask  # (B,N)
        lanes = scene.lanes
        lane_mask = scene.lane_mask
        segments = lane_segments(lanes)
        with torch.no_grad():
            off = lateral_offsets(now[..., :2], segments).abs()  # (B,3,N)
            inside = (off <= scene.lane_width[:, :, None] / 2) & lane_mask[:, :, None] & present[:, None, :]
            off = torch.where(inside, off, torch.full_like(off, float("inf")))
            best_lane = off.argmin(dim=1)  # (B,N)
            in_lane = inside.any(dim=1)
            member = (best_lane[:, None, :] == torch.arange(LANE_SLOTS, device=best_lane.device)[None, :, None]) & in_lane[:, None, :]
            x = now[..., 0][:, None, :].expand(-1, LANE_SLOTS, -1)  # (B,3,N)
            big = torch.full_like(x, float("inf"))
            ahead = member & (x >= 0)
            behind = member & (x < 0)
            lv_key = torch.where(ahead, x, big)
            nv_key = torch.where(behind, -x, big)
            lv_idx = lv_key.argmin(dim=-1)  # (B,3)
            nv_idx = nv_key.argmin(dim=-1)
            lv_mask = ahead.any(dim=-1)
            nv_mask = behind.any(dim=-1)
            nv_mask[:, 1] = False

        # finite-difference velocities of every neighbour, from its current position
        prev = torch.cat((now[:, :, None, :2], predictions[:, :, :-1, :2]), dim=2)
        vel_x = (predictions[..., 0] - prev[..., 0]) / dt  # (B,N,T)

        def gather(idx):
            pos = torch.gather(predictions[..., :2], 1, idx[:, :, None, None].expand(-1, -1, T, 2))
            vel = torch.gather(vel_x, 1, idx[:, :, None].expand(-1, -1, T))
            length = torch.gather(scene.neighbor_size[..., 0], 1, idx)
            return pos, vel, length

        lv_pos, lv_vel, lv_len = gather(lv_idx)
        nv_pos, nv_vel, nv_len = gather(nv_idx)
        ego = scene.ego_state
        with torch.no_grad():
            lv_now = torch.gather(now, 1, lv_idx[:, :, None].expand(-1, -1, now.shape[-1]))  # (B,3,5)
            gap = lv_now[..., 0] - ego[:, None, 0] - (lv_len + scene.ego_size[:, None, 0]) / 2
            reach = torch.maximum(ego[:, None, 3], scene.lane_speed_limit)
            lv_mask = lv_mask & leader_within_reach(gap, lv_now[..., 3], reach, T * dt)
        with torch.no_grad():
            inline = now[..., 1].abs() < (scene.ego_size[:, None, 1] + scene.neighbor_size[..., 1]) / 2
            obs_side = torch.where(inline, torch.where(now[..., 0] >= 0, 1.0, -1.0), 0.0).to(dtype)
        stop_active = stop_line_active(scene)
        ctx = PlannerContext(
            x0=ego,
            ego_length=scene.ego_size[:, 0],
            ego_width=scene.ego_size[:, 1],
            lanes=lanes,
            lane_mask=lane_mask,
            lane_width=scene.lane_width,
            speed_limit=scene.lane_speed_limit,
            lv_pos=lv_pos,
            lv_vel=lv_vel,
            lv_mask=lv_mask,
            lv_length=lv_len,
            lv_index=lv_idx,
            nv_pos=nv_pos,
            nv_vel=nv_vel,
            nv_mask=nv_mask,
            nv_length=nv_len,
            nv_index=nv_idx,
            obs_pos=predictions[..., :2],
            obs_heading=predictions[..., 2],
            obs_size=scene.neighbor_size,
            obs_mask=present,
            obs_side=obs_side,
            stop_x=scene.stop_line[:, 0],
            stop_active=stop_active,
            stop_lane_only=scene.lane_only_stop_line,
        )
        ctx.__dict__["segments"] = segments  # the cached property, already computed
        return ctx

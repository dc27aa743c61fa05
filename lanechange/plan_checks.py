"""Violations of a planned trajectory, checked on the plan itself (not on what the simulator did).

:func:`plan_violations` takes a Scene, the planned ego states (B, T, 4) and the neighbours'
predicted futures (B, N, T, >= 3) in the ego frame and flags, per plan (B,):

* ``collision``: at some step the ego's footprint (an oriented box of the scene's ego length and
  width at the planned pose) overlaps a valid neighbour's footprint (its size, at its predicted pose
  of the same step); separating-axis test on the two boxes;
* ``red_light``: the signal is red, the stop line lies ahead of the ego's front bumper now, and at
  some step the planned front bumper (the midpoint of the box's front edge) is past it (for a line
  that holds the current lane only, the end of a lane: past it with the ego's centre in that lane);
* ``collision_from_behind``: a ``collision`` whose every overlapped neighbour comes from behind: at
  the first step it overlaps, its predicted centre lies behind the planned ego's rear bumper (along
  the planned heading). A plan braking in its lane cannot keep clear of a follower predicted to
  drive on into it;
* ``red_light_out_of_reach``: a ``red_light`` crossing of a line that no plan within the braking bound
  stops before (the stop from the current speed needs more than ``max_braking`` over the room between
  the front bumper and the line): a violation no planner could avoid;
* ``road_edge``: at some step an ego corner lies beyond the outer edge of the outermost candidate
  lane (the leftmost lane's left edge, the rightmost lane's right edge; offsets along the nearest
  centreline segment's normal, as the planner measures them).

:func:`step_violations` gives the same flags per planned step, and :func:`first_conflict_step` the first
step that any of them flags (the choice among fallback plans, lanechange.fallback_plans).

:func:`overlap_details` says, for each neighbour a plan overlaps, where and how: the step, the offset and
the neighbour's predicted heading against the planned ego's (the trace tool's ``overlaps`` column).

The closed-loop share of solves whose plan has each violation is the per-episode key
``plan_<violation>_rate`` (lanechange.metrics.AGGREGATE_KEYS, from
agents.difflane.DiffLaneAgent.episode_metrics).
"""

from __future__ import annotations

import torch

from lanechange.headings import box_turn
from lanechange.planner.context import lateral_offsets
from lanechange.planner.footprint import box_corners
from lanechange.scene import Scene

VIOLATIONS = ("collision", "red_light", "road_edge")
OVERLAP_TOL = 1e-6  # m: boxes that only touch do not overlap


def boxes_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(...) bool: the convex quadrilaterals ``a`` and ``b`` (..., 4, 2) overlap (no separating axis among
    the edge normals of either; rectangles need only two per box)."""
    a, b = torch.broadcast_tensors(a, b)
    axes = []
    for box in (a, b):
        edge = box[..., 1:3, :] - box[..., 0:2, :]  # two adjacent edges (..., 2, 2)
        axes.append(torch.stack((-edge[..., 1], edge[..., 0]), -1))
    axes = torch.cat(axes, -2)  # (..., 4, 2)
    pa = (a[..., None, :, :] * axes[..., :, None, :]).sum(-1)  # (..., 4 axes, 4 corners)
    pb = (b[..., None, :, :] * axes[..., :, None, :]).sum(-1)
    norm = torch.linalg.vector_norm(axes, dim=-1).clamp_min(1e-12)
    gap = torch.maximum(pb.amin(-1) - pa.amax(-1), pa.amin(-1) - pb.amax(-1)) / norm  # > 0: separated along that axis
    return (gap < -OVERLAP_TOL).all(-1)


def _ego_boxes(scene: Scene, trajectory: torch.Tensor, clearance: float = 0.0) -> torch.Tensor:
    """(B, T, 4, 2) the ego's footprint at each planned pose, ``clearance`` (m) wider on every side."""
    B, T = trajectory.shape[:2]
    return box_corners(trajectory, (scene.ego_size + 2 * clearance)[:, None].expand(B, T, 2))


def planned_overlaps(
    scene: Scene, trajectory: torch.Tensor, predictions: torch.Tensor, ego_box: torch.Tensor | None = None
) -> torch.Tensor:
    """(B, N, T) bool: at planned step t the ego's footprint overlaps valid neighbour n's predicted footprint
    (``ego_box``: the ego's footprints, if already computed)."""
    B, T = trajectory.shape[:2]
    if not predictions.shape[1]:
        return torch.zeros(B, 0, T, dtype=torch.bool, device=trajectory.device)
    ego_box = _ego_boxes(scene, trajectory) if ego_box is None else ego_box
    obs_box = box_corners(predictions[..., :T, :3], scene.neighbor_size[:, :, None].expand(-1, -1, T, -1))  # (B,N,T,4,2)
    return boxes_overlap(ego_box[:, None], obs_box) & scene.neighbor_mask[:, :, None]


def overlap_details(scene: Scene, trajectory: torch.Tensor, predictions: torch.Tensor) -> list[list[dict]]:
    """Per plan, one entry per neighbour whose predicted footprint the plan overlaps: its ``slot``, the first
    overlapping ``step`` (1 = the first planned state), the ``offset`` (m, in the scene's frame: x forward, y left)
    of its predicted centre from the planned ego's there, its predicted heading against the planned ego's there
    (``turned``, rad in [-pi/2, pi/2): a box turned by pi is the same box) and its ``speed`` now (m/s)."""
    hit = planned_overlaps(scene, trajectory, predictions)
    first = torch.where(hit.any(-1), hit.int().argmax(-1), -1)  # (B, N) the first overlapping step, -1: none
    speed = scene.neighbor_speed
    details = []
    for b in range(trajectory.shape[0]):
        rows = []
        for n in torch.nonzero(first[b] >= 0).flatten().tolist():
            t = int(first[b, n])
            turned = float(box_turn((predictions[b, n, t, 2] - trajectory[b, t, 2]).double()))
            offset = predictions[b, n, t, :2] - trajectory[b, t, :2]
            rows.append(
                {
                    "slot": n,
                    "step": t + 1,
                    "offset": [round(float(v), 3) for v in offset],
                    "turned": round(turned, 3),
                    "speed": round(float(speed[b, n]), 2),
                }
            )
        details.append(rows)
    return details


def plan_violations(scene: Scene, trajectory: torch.Tensor, predictions: torch.Tensor, max_braking: float = 6.0) -> dict[str, torch.Tensor]:
    """Per plan (B,) bool, for each of ``VIOLATIONS``, ``collision_from_behind`` and
    ``red_light_out_of_reach`` (the module's docstring says what each is); ``max_braking`` (m/s^2, > 0)
    is the braking bound the plans were made within."""
    out = {name: at_step.any(-1) for name, at_step in step_violations(scene, trajectory, predictions).items()}
    out["collision_from_behind"] = torch.zeros_like(out["collision"])
    if bool(out["collision"].any()):
        out["collision_from_behind"] = _only_from_behind(scene, trajectory, predictions)
    v0 = scene.ego_state[:, 3].clamp_min(0.0)
    room = scene.stop_line[:, 0] - (scene.ego_state[:, 0] + scene.ego_size[:, 0] / 2)
    out["red_light_out_of_reach"] = out["red_light"] & (v0 * v0 > 2 * max_braking * room)
    return out


def _only_from_behind(scene: Scene, trajectory: torch.Tensor, predictions: torch.Tensor) -> torch.Tensor:
    """(B,) bool: the plan overlaps some neighbour, and each one it overlaps comes from behind
    (``collision_from_behind``)."""
    hit = planned_overlaps(scene, trajectory, predictions)  # (B, N, T)
    hits = hit.any(-1)
    first = hit.int().argmax(-1)  # (B, N): the first overlapping step (0 where none)
    ego = torch.gather(trajectory[:, None].expand(-1, hit.shape[1], -1, -1), 2, first[..., None, None].expand(-1, -1, 1, 4))[:, :, 0]
    centre = torch.gather(predictions[..., :2], 2, first[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]  # (B, N, 2)
    along = ((centre - ego[..., :2]) * torch.stack((torch.cos(ego[..., 2]), torch.sin(ego[..., 2])), -1)).sum(-1)
    behind = along < -scene.ego_size[:, None, 0] / 2
    return hits.any(-1) & (behind | ~hits).all(-1)


def first_conflict_step(scene: Scene, trajectory: torch.Tensor, predictions: torch.Tensor, clearance: float = 0.0) -> torch.Tensor:
    """(B,) int: the first planned step (0 = the first planned state) at which any of ``VIOLATIONS``
    flags the plan, overlaps checked with the ego's footprint ``clearance`` (m) wider on every side;
    T (the horizon) where none does."""
    flagged = torch.stack(list(step_violations(scene, trajectory, predictions, clearance).values())).any(0)  # (B, T)
    T = trajectory.shape[1]
    return torch.where(flagged.any(-1), flagged.int().argmax(-1), T)


def step_violations(scene: Scene, trajectory: torch.Tensor, predictions: torch.Tensor, clearance: float = 0.0) -> dict[str, torch.Tensor]:
    """(B, T) bool for each of ``VIOLATIONS``: the planned step at which the plan has it (the module's
    docstring), overlaps checked with the ego's footprint ``clearance`` (m) wider on every side."""
    B, T = trajectory.shape[:2]
    ego_box = _ego_boxes(scene, trajectory)
    wide = ego_box if not clearance else _ego_boxes(scene, trajectory, clearance)
    out = {"collision": planned_overlaps(scene, trajectory, predictions, wide).any(1)}
    half = scene.ego_size[:, 0] / 2
    front = trajectory[..., 0] + half[:, None] * torch.cos(trajectory[..., 2])  # (B,T)
    stop_x = scene.stop_line[:, 0]
    front_now = scene.ego_state[:, 0] + half
    red_ahead = scene.stop_line_mask & scene.signal_red & (stop_x > front_now)
    lanes = scene.lanes
    crossing = front > stop_x[:, None]  # (B,T)
    lane_only = scene.lane_only_stop_line
    if bool(lane_only.any()):
        in_lane = lateral_offsets(trajectory[..., :2], lanes)[:, 1].abs() <= scene.lane_width[:, 1:2] / 2
        crossing = crossing & (in_lane | ~lane_only[:, None])
    out["red_light"] = red_ahead[:, None] & crossing
    offsets = lateral_offsets(ego_box.reshape(B, T * 4, 2), lanes)  # (B,3,T*4)
    mask = scene.lane_mask
    left = torch.where(mask[:, 0], 0, 1)
    right = torch.where(mask[:, 2], 2, 1)
    idx = torch.arange(B, device=trajectory.device)
    beyond_left = offsets[idx, left] > scene.lane_width[idx, left][:, None] / 2
    beyond_right = offsets[idx, right] < -scene.lane_width[idx, right][:, None] / 2
    out["road_edge"] = (beyond_left | beyond_right).reshape(B, T, 4).any(-1)
    return out

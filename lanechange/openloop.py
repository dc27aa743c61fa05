"""Open-loop metrics of plans against held-out expert data (no simulator).

For each sample the plan (B, T, 4) is compared with the expert's future and the ground-truth
futures of the neighbours:
    plan_err_{1,3,5}s   position error to the expert at 1, 3 and 5 s (m)
    collision           the plan's box overlaps a neighbour's ground-truth box at some step
    off_route           the plan leaves every available lane (|offset| > half a lane) at some step
    acc, lat_acc        mean |a| and |v^2 tan(delta) / L| of the plan (m/s^2)
    decision_acc        alpha* equals the expert's decision
"""

from __future__ import annotations

import torch

from lanechange.dynamics import DT, WHEELBASE
from lanechange.scene import Scene

HORIZONS_S = (1.0, 3.0, 5.0)


def plan_collisions(traj: torch.Tensor, scene: Scene) -> torch.Tensor:
    """(B,) bool: the ego box along ``traj`` overlaps a valid ground-truth neighbour box (ego frame,
    boxes aligned with the road, which holds on the straight lanes of the testbed)."""
    T = traj.shape[1]
    nb = scene.neighbor_future[:, :, :T, :2]
    valid = scene.neighbor_future_mask[:, :, :T]
    dx = (traj[:, None, :, 0] - nb[..., 0]).abs()
    dy = (traj[:, None, :, 1] - nb[..., 1]).abs()
    half_len = (scene.ego_size[:, None, None, 0] + scene.neighbor_size[:, :, None, 0]) / 2
    half_wid = (scene.ego_size[:, None, None, 1] + scene.neighbor_size[:, :, None, 1]) / 2
    return ((dx < half_len) & (dy < half_wid) & valid).flatten(1).any(-1)


def plan_off_route(traj: torch.Tensor, scene: Scene) -> torch.Tensor:
    """(B,) bool: at some step the plan is more than half a lane from every available lane centre
    (the perpendicular distance to the centreline's nearest segment, as the planner measures it).

    (A first version measured the distance to the nearest polyline *point*: with points 4 m apart
    and lanes 4 m wide, a plan on a centreline midway between two points was already 2 m away, and
    off route at any lateral offset.)"""
    from lanechange.planner.context import lateral_offsets

    offsets = lateral_offsets(traj[..., :2], scene.lanes).abs()  # (B, 3, T)
    offsets = torch.where(scene.lane_mask[:, :, None], offsets, torch.full_like(offsets, float("inf")))
    half = scene.lane_width[:, :, None] / 2
    return (offsets > half).all(1).any(-1)


def open_loop_metrics(
    traj: torch.Tensor, controls: torch.Tensor, alpha: torch.Tensor, scene: Scene, expert_alpha: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Per-sample open-loop metrics, each (B,)."""
    if not scene.has_future:
        raise ValueError("open-loop metrics need a Scene with ground-truth futures")
    err = torch.linalg.vector_norm(traj[..., :2] - scene.ego_future[:, : traj.shape[1], :2], dim=-1)
    out = {f"plan_err_{h:g}s": err[:, int(round(h / DT)) - 1] for h in HORIZONS_S if int(round(h / DT)) <= traj.shape[1]}
    v = traj[..., 3]
    out.update(
        collision=plan_collisions(traj, scene).float(),
        off_route=plan_off_route(traj, scene).float(),
        acc=controls[..., 0].abs().mean(-1),
        lat_acc=(v**2 * torch.tan(controls[..., 1]) / WHEELBASE).abs().mean(-1),
        decision_acc=(alpha == expert_alpha).float(),
    )
    return out

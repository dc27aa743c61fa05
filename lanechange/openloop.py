"""Open-loop metrics of plans against held-out expert data (no simulator).

For each sample the plan (B, T, 4) is compared with the expert's future and the ground-truth
futures of the neighbours:
    plan_err_{1,3,5}s   position error to the expert at 1, 3 and 5 s (m)
    collision           the plan's box overlaps a neighbour's ground-truth box at some step
    off_route           the plan leaves every available lane (|offset| > half a lane) at some step
    acc, lat_acc        mean |a| and |v^2 tan(delta) / L| of the plan (m/s^2)
    decision_acc        alpha* equals the expert's decision

:func:`open_loop` runs agents over a SceneDataset and aggregates these per sample, with 95%
bootstrap intervals, under ``OPEN_LOOP_KEYS`` (used by lanechange.evaluate --open-loop and by
lanechange.compare's Table II).
"""

from __future__ import annotations

from typing import Any

import torch

from lanechange.cli import UsageError, progress_bar
from lanechange.dynamics import DT, WHEELBASE
from lanechange.metrics import summary
from lanechange.scene import Scene

HORIZONS_S = (1.0, 3.0, 5.0)
OPEN_LOOP_KEYS = {
    "plan_err_1s": "position error of the plan to the expert at 1 s (m)",
    "plan_err_3s": "at 3 s (m)",
    "plan_err_5s": "at 5 s (m)",
    "collision_rate": "share of plans overlapping a neighbour's ground-truth future",
    "off_route_rate": "share of plans leaving every available lane",
    "acc_mps2": "mean |acceleration| of the plan (m/s^2)",
    "lat_acc_mps2": "mean |lateral acceleration| of the plan (m/s^2)",
    "decision_accuracy": "share of optimized decisions equal to the expert's",
}
_OPEN_LOOP_SOURCE = {
    "collision_rate": "collision",
    "off_route_rate": "off_route",
    "acc_mps2": "acc",
    "lat_acc_mps2": "lat_acc",
    "decision_accuracy": "decision_acc",
}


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
    (the perpendicular distance to the centreline's nearest segment, as the planner measures it:
    with centreline points 4 m apart, the nearest *point* would be up to 2 m off; see
    docs/design-notes.md)."""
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


def plans_on_scene_batch(agent) -> bool:
    """Whether an agent can plan on a Scene batch (difflane and its variants, dipp, il, il-opt)."""
    return hasattr(agent, "plan")


def plan_batch(agent, batch):
    """The agent's plan for a data Batch: its own ``plan_batch`` where it has one (difflane and its
    variants; dipp plans along the lane the expert drove), else its plan of the batch's scene (il)."""
    own = getattr(agent, "plan_batch", None)
    if own is not None:
        return own(batch)
    plan, _, _ = agent.plan(batch.scene)
    return plan


def open_loop(built: dict[str, Any], data, batch_size: int = 32, max_batches: int | None = None) -> dict[str, Any]:
    """Open-loop metrics (OPEN_LOOP_KEYS) of each agent's plans on a SceneDataset, as results
    ``{agent: {"aggregate": {key: {"mean", "ci95", "n"}}}}``. Every agent must plan on a Scene batch."""
    if batch_size < 1:
        raise UsageError(f"--batch-size must be at least 1, got {batch_size}")
    results: dict[str, Any] = {}
    n_batches = -(-len(data) // batch_size)
    if max_batches is not None:
        n_batches = min(n_batches, max_batches)
    for name, agent in built.items():
        per_sample: dict[str, list] = {}
        for i, batch in enumerate(progress_bar(iterable=data.batches(batch_size), total=n_batches, desc=f"open loop {name}", unit="batch")):
            if i >= n_batches:
                break
            plan = plan_batch(agent, batch)
            m = open_loop_metrics(plan.trajectory, plan.controls, plan.alpha_star, batch.scene, batch.expert_alpha)
            for k, v in m.items():
                per_sample.setdefault(k, []).extend(v.tolist())
        agg = {}
        for key in OPEN_LOOP_KEYS:
            vals = per_sample.get(_OPEN_LOOP_SOURCE.get(key, key))
            if vals:
                agg[key] = summary(vals)
        results[name] = {"aggregate": agg}
    return results

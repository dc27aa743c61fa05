"""How close the neighbours' futures that a planner reads are to what the neighbours did.

Per sample of a dataset with ground-truth futures, the errors of two predictions of the same
neighbours, each averaged over the sample's neighbours: ADE (the mean displacement over a
neighbour's valid future steps), FDE (the displacement at its last valid step), x bias (the
signed longitudinal error at that step, predicted minus true in the ego frame: negative where the
prediction ends behind the vehicle, i.e. too slow) and heading (the mean over the valid steps of how
far the predicted footprint is turned against the true one, in rad, modulo pi: the footprints the
plan checks and the hard collision constraint use). The two predictions:

* ``predicted``: the futures the agent hands its planner (difflane: the predictor's most likely
  future, anchored; the constant-velocity variant: constant velocity);
* ``cv``: constant velocity from the neighbours' current states (lanechange.scene), the
  ``difflane-cv-prediction`` ablation's;

and the paired difference ``predicted - cv``, sample by sample. Three groups of neighbours:

* ``all``: every present neighbour with a ground-truth future;
* ``lane``: the vehicles the planner's lane terms read (lanechange.planner.context): each lane's
  leading vehicle within reach and the vehicle approaching from behind in each adjacent lane,
  picked on the sample's scene (dipp's plan sees the expert's lane only; its group is the same);
* ``slow``: every present neighbour moving slower than ``SLOW_SPEED`` now.

A sample without a neighbour of a group has no value for that group (NaN, left out of the means).
:func:`prediction_results` aggregates them with bootstrap intervals; :func:`prediction_report_lines`
renders the table of lanechange.evaluate --open-loop.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from lanechange.headings import box_turn
from lanechange.metrics import summary
from lanechange.model.losses import agent_ade, agent_fde
from lanechange.paired import difference_cell, paired_difference
from lanechange.planner.context import PlannerContext
from lanechange.report import format_cell
from lanechange.scene import Scene, constant_velocity_prediction

SLOW_SPEED = 2.0  # m/s
GROUPS = {
    "all": "every present neighbour with a ground-truth future",
    "lane": "the planner's lane vehicles: each lane's leader within reach, the vehicle approaching from behind in each adjacent lane",
    "slow": f"every present neighbour moving slower than {SLOW_SPEED:g} m/s now",
}
ERRORS = ("ade", "fde", "x_bias", "heading")


def lane_vehicles(ctx: PlannerContext, neighbours: int) -> torch.Tensor:
    """(B, N) bool: the neighbours the context picked as a lane's leader (within reach) or as the
    vehicle approaching from behind in an adjacent lane."""
    picked = torch.zeros(ctx.batch_size, neighbours, dtype=torch.bool, device=ctx.x0.device)
    for index, mask in ((ctx.lv_index, ctx.lv_mask), (ctx.nv_index, ctx.nv_mask)):
        hit = torch.nn.functional.one_hot(index, neighbours).bool() & mask[..., None]  # (B, 3, N)
        picked |= hit.any(dim=1)
    return picked


def sample_errors(predictions: torch.Tensor, scene: Scene, select: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per sample (B,): ``ade``, ``fde``, ``x_bias`` and ``heading`` of ``predictions`` (B, N, T, 3) against the
    scene's neighbour futures, averaged over the neighbours in ``select`` (B, N) that have a valid
    future step within T; NaN where there is none."""
    steps = min(predictions.shape[2], scene.neighbor_future.shape[2])
    truth = scene.neighbor_future[:, :, :steps, :3].to(predictions.dtype)
    valid = scene.neighbor_future_mask[:, :, :steps] & scene.neighbor_mask[..., None]
    diff = predictions[:, :, :steps, :2] - truth[..., :2]
    turned = box_turn(predictions[:, :, :steps, 2] - truth[..., 2]).abs()
    err = torch.linalg.vector_norm(diff, dim=-1)  # (B, N, T)
    mask = valid.to(err.dtype)
    counted = (select & valid.any(-1)).to(err.dtype)  # (B, N)
    n = counted.sum(-1)
    out = {}
    per_agent_errors = {
        "ade": agent_ade(err, mask),
        "fde": agent_fde(err, mask),
        "x_bias": agent_fde(diff[..., 0], mask),
        "heading": agent_ade(turned, mask),
    }
    for name, per_agent in per_agent_errors.items():
        total = (per_agent * counted).sum(-1)
        out[name] = torch.where(n > 0, total / n.clamp(min=1.0), torch.full_like(total, float("nan")))
    return out


@torch.no_grad()
def prediction_errors(predictions: torch.Tensor, scene: Scene) -> dict[str, torch.Tensor]:
    """Per sample (B,), under ``{predicted,cv}_{group}_{error}`` (GROUPS x ERRORS): the errors of
    ``predictions`` (B, N, T, 3) and of constant velocity over the same steps."""
    if not scene.has_future:
        raise ValueError("prediction errors need a Scene with ground-truth futures")
    predictions = predictions.to(scene.ego_history.device, scene.ego_history.dtype)
    ctx = PlannerContext.from_scene(scene, predictions[..., :3])
    everyone = scene.neighbor_mask
    slow = scene.neighbor_speed < SLOW_SPEED
    groups = {"all": everyone, "lane": lane_vehicles(ctx, everyone.shape[1]) & everyone, "slow": slow & everyone}
    cv = constant_velocity_prediction(scene, steps=predictions.shape[2])
    out: dict[str, torch.Tensor] = {}
    for group, select in groups.items():
        mine, theirs = sample_errors(predictions, scene, select), sample_errors(cv, scene, select)
        for error in ERRORS:
            out[f"predicted_{group}_{error}"] = mine[error]
            out[f"cv_{group}_{error}"] = theirs[error]
    return out


def prediction_results(per_sample: dict[str, list[float]]) -> dict[str, Any]:
    """The ``"prediction"`` entry of an agent's open-loop results from the per-sample values of
    :func:`prediction_errors`: per group and error, ``predicted`` and ``cv`` (mean, 95% bootstrap
    interval, n over the samples that have a value) and ``difference`` (lanechange.paired's paired
    difference, predicted minus constant velocity, over the same samples)."""
    out: dict[str, Any] = {}
    for group in GROUPS:
        for error in ERRORS:
            mine = np.asarray(per_sample[f"predicted_{group}_{error}"], dtype=np.float64)
            theirs = np.asarray(per_sample[f"cv_{group}_{error}"], dtype=np.float64)
            both = np.isfinite(mine) & np.isfinite(theirs)
            if not both.any():
                out[f"{group}_{error}"] = None
                continue
            out[f"{group}_{error}"] = {
                "predicted": summary(mine[both]),
                "cv": summary(theirs[both]),
                "difference": paired_difference(theirs[both].tolist(), mine[both].tolist()),
            }
    return out


def prediction_report_lines(results: dict[str, Any]) -> list[str]:
    """Markdown lines of the open-loop prediction section, one row per group and agent with a
    ``"prediction"`` entry; agents whose entries are equal (the same model's futures) share their rows,
    named together. None when no agent has one."""
    shared: dict[str, list[str]] = {}  # the first agent of each distinct entry -> every agent with it
    for name, r in results.items():
        if r.get("prediction"):
            first = next((k for k in shared if results[k]["prediction"] == r["prediction"]), None)
            shared.setdefault(first or name, []).append(name)
    agents = {", ".join(names): results[first]["prediction"] for first, names in shared.items()}
    if not agents:
        return []
    lines = [
        "",
        "## Predictions against constant velocity",
        "",
        "Displacement errors (m) of the neighbours' futures the agent's planner reads, against the ground truth, "
        "and of constant velocity from the same current states; the difference (the agent's minus constant "
        "velocity's; negative: the agent's are closer) is paired sample by sample, **bold** with † where its 95% "
        "interval excludes 0. x bias: the signed longitudinal error at the last valid step (predicted minus true; "
        "negative: the prediction ends behind the vehicle). Heading (rad): how far the predicted footprint is turned "
        "against the true one, modulo pi, averaged over the valid steps. Neighbours: "
        + "; ".join(f"`{k}` {v}" for k, v in GROUPS.items())
        + ".",
        "",
        "| agent | neighbours | samples | ADE | constant-velocity ADE | ADE difference | FDE | constant-velocity FDE | FDE difference "
        "| x bias | constant-velocity x bias | x bias difference | heading | constant-velocity heading | heading difference |",
        "|---" * 15 + "|",
    ]
    for name, p in agents.items():
        for group in GROUPS:
            cells = []
            for error in ERRORS:
                r = p.get(f"{group}_{error}")
                cells += [format_cell(r and r["predicted"]), format_cell(r and r["cv"]), difference_cell(r and r["difference"])]
            ade = p.get(f"{group}_ade")
            lines.append(f"| {name} | {group} | {ade['predicted']['n'] if ade else 0} | " + " | ".join(cells) + " |")
    return lines

"""Open-loop metrics of plans against held-out expert data (no simulator).

For each sample the plan (B, T, 4) is compared with the expert's future and the ground-truth
futures of the neighbours:
    plan_err_{1,3,5}s   position error to the expert at 1, 3 and 5 s (m)
    collision           the plan's box overlaps a neighbour's ground-truth box at some step
    off_route           the paper's off-route, as DIPP's test utilities define it: some point of the
                        plan is more than OFF_ROUTE_M (their 5 m) from the ground-truth route, here the
                        expert's driven path (extended along its final heading)
    off_lanes           the plan leaves every available lane (|offset| > half a lane) at some step
    acc, lat_acc        mean |a| and |v^2 tan(delta) / L| of the plan (m/s^2)
    decision_acc        alpha* equals the expert's decision

:func:`open_loop` runs agents over a SceneDataset and aggregates these per sample, with 95%
bootstrap intervals, under ``OPEN_LOOP_KEYS`` (used by lanechange.evaluate --open-loop and by
lanechange.compare's Table II).

For agents with a decision head (difflane and its variants, il-opt, il; not dipp, whose lane is
given) it also scores the decisions, under ``"decision"`` beside ``"aggregate"``: the head's own
proposal (its argmax, before optimization) and the optimized decision, each against each label of
``DECISION_LABELS`` (lanechange.metrics.decision_scores: confusion matrix, per-class recall and
precision, balanced accuracy), and the optimized decision against the head's.
:func:`decision_report_lines` renders them for the report. For agents that predict the neighbours
(difflane, its variants, dipp, il-opt) it also scores those predictions against constant velocity, under
``"prediction"`` (lanechange.prediction_quality).
"""

from __future__ import annotations

from typing import Any

import torch

from lanechange.cli import UsageError, progress_bar
from lanechange.dynamics import DT, WHEELBASE
from lanechange.metrics import DECISION_CLASSES, confusion_matrix, decision_scores, summary
from lanechange.prediction_quality import prediction_errors, prediction_results
from lanechange.scene import Scene

HORIZONS_S = (1.0, 3.0, 5.0)
OFF_ROUTE_M = 5.0  # DIPP's check_traffic: a plan point farther than this from the route is off route
OPEN_LOOP_KEYS = {
    "plan_err_1s": "position error of the plan to the expert at 1 s (m)",
    "plan_err_3s": "at 3 s (m)",
    "plan_err_5s": "at 5 s (m)",
    "collision_rate": "share of plans overlapping a neighbour's ground-truth future",
    "off_route_rate": f"share of plans with a point more than {OFF_ROUTE_M:g} m from the expert's path (DIPP's off-route)",
    "off_lanes_rate": "share of plans leaving every available lane",
    "acc_mps2": "mean |acceleration| of the plan (m/s^2)",
    "lat_acc_mps2": "mean |lateral acceleration| of the plan (m/s^2)",
    "decision_accuracy": "share of optimized decisions equal to the expert's",
}
_OPEN_LOOP_SOURCE = {
    "collision_rate": "collision",
    "off_route_rate": "off_route",
    "off_lanes_rate": "off_lanes",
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


def distance_to_path(points: torch.Tensor, scene: Scene) -> torch.Tensor:
    """(B, T) distance of each point (B, T, 2) to the expert's path: the polyline from the ego's
    current position through its valid ground-truth future positions, its last segment continued
    as a ray along the expert's final heading (a plan may run farther than the expert did)."""
    now = scene.ego_state
    path = torch.cat((now[:, None, :2], scene.ego_future[..., :2]), 1)  # (B, T+1, 2)
    heading = torch.cat((now[:, None, 2], scene.ego_future[..., 2]), 1)
    valid = torch.cat((torch.ones_like(scene.ego_future_mask[:, :1]), scene.ego_future_mask), 1)
    steps = torch.arange(path.shape[1], device=path.device)
    last = (steps * valid).argmax(1)  # the last valid point
    end = path.gather(1, last[:, None, None].expand(-1, 1, 2))  # (B, 1, 2)
    end_heading = heading.gather(1, last[:, None])
    ray = torch.stack((end_heading.cos(), end_heading.sin()), -1)  # (B, 1, 2)
    a = torch.cat((path[:, :-1], end), 1)  # segment starts; the last "segment" is the ray
    d = torch.cat((path[:, 1:] - path[:, :-1], ray), 1)
    ok = torch.cat((valid[:, :-1] & valid[:, 1:], torch.ones_like(valid[:, :1])), 1)  # (B, S)
    rel = points[:, :, None, :] - a[:, None]  # (B, T, S, 2)
    length2 = (d * d).sum(-1).clamp_min(1e-12)[:, None]
    t = ((rel * d[:, None]).sum(-1) / length2).clamp_min(0.0)
    t = torch.cat((t[..., :-1].clamp_max(1.0), t[..., -1:]), -1)  # segments end; the ray does not
    dist = torch.linalg.vector_norm(rel - t[..., None] * d[:, None], dim=-1)
    return dist.masked_fill(~ok[:, None], float("inf")).amin(-1)


def plan_off_route(traj: torch.Tensor, scene: Scene) -> torch.Tensor:
    """(B,) bool: some point of the plan is more than OFF_ROUTE_M from the expert's path
    (:func:`distance_to_path`), DIPP's open-loop off-route."""
    return (distance_to_path(traj[..., :2], scene) > OFF_ROUTE_M).any(-1)


def plan_off_lanes(traj: torch.Tensor, scene: Scene) -> torch.Tensor:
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
        off_lanes=plan_off_lanes(traj, scene).float(),
        acc=controls[..., 0].abs().mean(-1),
        lat_acc=(v**2 * torch.tan(controls[..., 1]) / WHEELBASE).abs().mean(-1),
        decision_acc=(alpha == expert_alpha).float(),
    )
    return out


# label name -> what it is; the first two from the expert's future lanes (lanechange.data), the
# teacher's only where the dataset stores it (datagen --teacher)
DECISION_LABELS = {
    "expert_alpha": "the stored label: the lane the expert holds longest over the horizon (the planner's alpha*)",
    "first_change": "the first lane other than the current one within the horizon, else keep (lanechange.data.decision_label)",
    "teacher": "the privileged teacher's lane (datagen --teacher), where the data stores it",
}


def head_decisions(agent, plan) -> torch.Tensor | None:
    """(B,) the decision head's proposal for the batch just planned (``plan``: its plan), or None for
    an agent without a decision head: difflane and its variants keep it from their last prediction
    (DiffLaneAgent.head_decision), il executes it (its plan's alpha*); an agent whose lane is given
    (``decides_lane`` False: dipp, difflane-reference-lane) has none."""
    from agents.difflane import DiffLaneAgent
    from agents.imitation import ILAgent

    if isinstance(agent, ILAgent):
        return plan.alpha_star
    if isinstance(agent, DiffLaneAgent) and agent.decides_lane:
        return agent.head_decision
    return None


def decision_results(decisions: dict[str, list[int]]) -> dict[str, Any]:
    """The ``"decision"`` entry of an agent's open-loop results from its per-sample decisions
    (``predicted``, ``optimized`` and the labels of DECISION_LABELS it holds)."""
    pred, opt = decisions["predicted"], decisions["optimized"]
    labels = [label for label in DECISION_LABELS if label in decisions]
    return {
        "classes": list(DECISION_CLASSES),
        "rows": "reference (label, or the head's proposal); columns: the decision scored",
        "predicted": {label: decision_scores(confusion_matrix(decisions[label], pred)) for label in labels},
        "optimized": {label: decision_scores(confusion_matrix(decisions[label], opt)) for label in labels},
        "optimized_vs_predicted": decision_scores(confusion_matrix(pred, opt)),
    }


def _triple(values: dict[str, float | None]) -> str:
    """'0.12 / 0.99 / n/a' over DECISION_CLASSES."""
    return " / ".join("n/a" if values[c] is None else f"{values[c]:.2f}" for c in DECISION_CLASSES)


def decision_report_lines(results: dict[str, Any]) -> list[str]:
    """Markdown lines of the open-loop decision section: per agent with a ``"decision"`` entry, one
    row per (decision, reference) with its confusion matrix, recall, precision and balanced accuracy;
    none when no agent has one."""
    agents = {name: r["decision"] for name, r in results.items() if "decision" in r}
    if not agents:
        return []
    classes = "/".join(DECISION_CLASSES)
    lines = [
        "",
        "## Decision head",
        "",
        f"Confusion matrices: rows the reference's class, columns the decision's ({classes}); recall and precision per "
        f"class ({classes}; n/a: the class never occurs as reference, resp. is never decided); balanced accuracy: the "
        "mean recall over the reference's classes that occur. The head's proposal is its argmax before optimization. Labels: "
        + "; ".join(f"`{k}` {v}" for k, v in DECISION_LABELS.items() if any(k in d["predicted"] for d in agents.values()))
        + ".",
    ]
    for name, d in agents.items():
        rows = [(f"head vs `{label}`", scores) for label, scores in d["predicted"].items()]
        rows += [(f"optimized vs `{label}`", scores) for label, scores in d["optimized"].items()]
        rows.append(("optimized vs head", d["optimized_vs_predicted"]))
        lines += ["", f"### {name}", "", "| decision vs reference | confusion | recall | precision | balanced accuracy |"]
        lines.append("|---|---|---|---|---|")
        for title, sc in rows:
            confusion = "; ".join(" ".join(str(v) for v in row) for row in sc["confusion"])
            balanced = "n/a" if sc["balanced_accuracy"] is None else f"{sc['balanced_accuracy']:.2f}"
            lines.append(f"| {title} | [{confusion}] | {_triple(sc['recall'])} | {_triple(sc['precision'])} | {balanced} |")
    return lines


def plans_on_scene_batch(agent) -> bool:
    """Whether an agent can plan on a Scene batch (difflane and its variants, dipp, il, il-opt)."""
    return hasattr(agent, "plan")


def plan_batch(agent, batch) -> tuple[Any, torch.Tensor | None]:
    """The agent's plan for a data Batch and the neighbours' predictions (B, N, T, 3) its planner read:
    from its own ``plan_batch_with_predictions`` where it has one (difflane and its variants, il-opt;
    dipp plans along the lane the expert drove), else its ``plan_batch`` or its plan of the batch's
    scene (il), with no predictions (None)."""
    with_predictions = getattr(agent, "plan_batch_with_predictions", None)
    if with_predictions is not None:
        return with_predictions(batch)
    own = getattr(agent, "plan_batch", None)
    if own is not None:
        return own(batch), None
    plan, _, _ = agent.plan(batch.scene)
    return plan, None


def open_loop(built: dict[str, Any], data, batch_size: int = 32, max_batches: int | None = None) -> dict[str, Any]:
    """Open-loop metrics (OPEN_LOOP_KEYS) of each agent's plans on a SceneDataset, as results
    ``{agent: {"aggregate": {key: {"mean", "ci95", "n"}}}}``, with ``"decision"`` (:func:`decision_results`)
    for agents with a decision head. Every agent must plan on a Scene batch."""
    from lanechange.data import decision_label

    if batch_size < 1:
        raise UsageError(f"--batch-size must be at least 1, got {batch_size}")
    results: dict[str, Any] = {}
    n_batches = -(-len(data) // batch_size)
    if max_batches is not None:
        n_batches = min(n_batches, max_batches)
    for name, agent in built.items():
        per_sample: dict[str, list] = {}
        decisions: dict[str, list[int]] = {}
        predicted: dict[str, list[float]] = {}
        for i, batch in enumerate(progress_bar(iterable=data.batches(batch_size), total=n_batches, desc=f"open loop {name}", unit="batch")):
            if i >= n_batches:
                break
            plan, preds = plan_batch(agent, batch)
            m = open_loop_metrics(plan.trajectory, plan.controls, plan.alpha_star, batch.scene, batch.expert_alpha)
            for k, v in m.items():
                per_sample.setdefault(k, []).extend(v.tolist())
            head = head_decisions(agent, plan)
            if head is not None:
                labels = {"expert_alpha": batch.expert_alpha, "first_change": decision_label(batch.expert_lanes.cpu())}
                if batch.teacher_decision is not None:
                    labels["teacher"] = batch.teacher_decision
                for k, v in {"predicted": head, "optimized": plan.alpha_star, **labels}.items():
                    decisions.setdefault(k, []).extend(torch.as_tensor(v).reshape(-1).tolist())
            if preds is not None:
                for k, v in prediction_errors(preds, batch.scene).items():
                    predicted.setdefault(k, []).extend(v.tolist())
        agg = {}
        for key in OPEN_LOOP_KEYS:
            vals = per_sample.get(_OPEN_LOOP_SOURCE.get(key, key))
            if vals:
                agg[key] = summary(vals)
        results[name] = {"aggregate": agg}
        if decisions:
            results[name]["decision"] = decision_results(decisions)
        if predicted:
            results[name]["prediction"] = prediction_results(predicted)
    return results

"""Closed-loop metrics: per-episode values from the env's per-step info, and aggregates with 95%
bootstrap intervals. The one metrics module of the project (no simulator import).

Per-step info keys read (see envs.lanechange_env.LaneChangeEnv._info): x, speed, lon_acc, lat_acc,
lane_index, speeding, crashed, offroad, red_light_violation, relevant_gaps_m.

The paper's safety index (Sec. V-A: "the relative distance between the AV and the most relevant
agent, normalized by the AV's traveling speed") is :func:`step_safety_index` averaged by
:func:`safety_index`: the most relevant agents are the leader in the ego's lane and, while the ego
is changing lanes, the leader and the follower of the lane it moves into (the env lists their gaps).
A step without a relevant agent, or with the ego below ``SAFETY_MIN_SPEED_MPS`` (where the
normalised distance is undefined), has no value; it is not given a cap's value, so an empty road or
a standstill is not scored as safe. A collision step scores 0.

The paper's OLC ("the lane changes induced by the optimized decision-making process"; "the OLC
rate in DIPP is not taken into consideration") is ``olc_rate``: the share of executed lane changes
whose optimized decision differs from the initial one; agents whose lane is given record none, and
the reports print n/a. The paper's open-loop off-route ("deviations from the planned trajectory
relative to the ground truth") is lanechange.openloop.plan_off_route, DIPP's test utilities' rule:
a plan point more than 5 m from the ground-truth route.

The decision head's quality: :func:`confusion_matrix` and :func:`decision_scores` (per-class recall
and precision, balanced accuracy) of decisions against labels, used open loop
(lanechange.openloop); in closed loop, :func:`decision_agreement` gives the per-episode keys of
``DECISION_KEYS`` from the decision a head proposed and the one executed at each step, and
:func:`decision_section` renders their totals as a report section.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

SAFETY_MIN_SPEED_MPS = 1.0  # below this speed a step has no safety index
BOOTSTRAP_SAMPLES = 2000
BOOTSTRAP_SEED = 0

# aggregate key -> (episode key, description); results.json's documented schema
AGGREGATE_KEYS: dict[str, tuple[str, str]] = {
    "collision_rate": ("collision", "share of episodes ending in a collision"),
    "safety_index": (
        "safety_index",
        "mean over the steps with a relevant agent of the gap to the nearest one (the leader, and while changing lanes the"
        " target lane's leader and follower) over the ego's speed (s); episodes without such a step are left out",
    ),
    "progress_m": ("progress_m", "distance travelled along the road (m)"),
    "speed_mps": ("speed_mps", "mean speed (m/s)"),
    "acc_mps2": ("acc_mps2", "mean |longitudinal acceleration| (m/s^2)"),
    "lat_acc_mps2": ("lat_acc_mps2", "mean |lateral acceleration| (m/s^2)"),
    "red_light_violation_rate": ("red_light_violation", "share of episodes with a red-light crossing"),
    "speeding_rate": ("speeding_rate", "share of time more than 1 m/s over the lane's limit"),
    "completion_rate": ("completed", "share of episodes without collision, leaving the road or solver failure"),
    "lane_changes": ("lane_changes", "lane changes per episode"),
    # agents with an optimizer (agents.difflane.DiffLaneAgent.episode_metrics)
    "convergence_rate": ("convergence_rate", "share of solves that converged within the iteration cap"),
    "compliance_rate": ("compliance_rate", "share of solves whose decisions meet the binary and sum-to-one constraints"),
    "olc_rate": (
        "olc_rate",
        "share of executed lane changes whose optimized decision differs from the initial one (episodes with lane changes)",
    ),
    "solver_failures": ("solver_failures", "solves per episode that failed and fell back to braking"),
    "penalty_fallback_rate": (
        "penalty_fallback_rate",
        "share of solves whose constrained plan did not converge and was replaced by the penalty hinges' plan (agents with the fallback)",
    ),
    "braking_fallback_rate": (
        "braking_fallback_rate",
        "share of solves whose constrained plan did not converge and was replaced by braking along the lane (fallback='checked')",
    ),
    # violations of the plans themselves (lanechange.plan_checks)
    "plan_collision_rate": ("plan_collision_rate", "share of solves whose plan overlaps a predicted neighbour's footprint"),
    "plan_collision_from_behind_rate": (
        "plan_collision_from_behind_rate",
        "share of solves whose plan overlaps only neighbours predicted to come into it from behind (a part of plan_collision_rate)",
    ),
    "plan_collision_not_from_behind_rate": (
        "plan_collision_not_from_behind_rate",
        "share of solves whose plan overlaps a neighbour ahead of or beside it (plan_collision_rate less plan_collision_from_behind_rate)",
    ),
    "plan_red_light_rate": ("plan_red_light_rate", "share of solves whose plan crosses a red stop line ahead"),
    "plan_red_light_out_of_reach_rate": (
        "plan_red_light_out_of_reach_rate",
        "share of solves whose plan crosses a red stop line that no braking within the bounds stops before",
    ),
    "plan_road_edge_rate": ("plan_road_edge_rate", "share of solves whose plan puts an ego corner beyond the road's outer edge"),
    "plan_bound_violation_rate": (
        "plan_bound_violation_rate",
        "share of solves whose planned controls leave the planner's control bounds (tolerance 1e-6)",
    ),
}


# what every agent's aggregate carries; agents with an optimizer add OPTIMIZER_KEYS
OPTIMIZER_KEYS = (
    "convergence_rate",
    "compliance_rate",
    "olc_rate",
    "solver_failures",
    "penalty_fallback_rate",
    "braking_fallback_rate",
    "plan_collision_rate",
    "plan_collision_from_behind_rate",
    "plan_collision_not_from_behind_rate",
    "plan_red_light_rate",
    "plan_red_light_out_of_reach_rate",
    "plan_road_edge_rate",
    "plan_bound_violation_rate",
)
CORE_KEYS = tuple(k for k in AGGREGATE_KEYS if k not in OPTIMIZER_KEYS)


def step_safety_index(gaps_m: Sequence[float], speed_mps: float, crashed: bool = False) -> float | None:
    """The paper's safety index of one step: the smallest gap (m, bumper to bumper) to a relevant
    agent over the ego's speed, in s; 0 at a collision; None without a relevant agent or below
    ``SAFETY_MIN_SPEED_MPS``."""
    if crashed:
        return 0.0
    if not gaps_m or speed_mps < SAFETY_MIN_SPEED_MPS:
        return None
    return max(min(gaps_m), 0.0) / speed_mps


def safety_index(step_values: Iterable[float | None]) -> float | None:
    """An episode's safety index: the mean of its steps' defined values (None if no step has one)."""
    vals = [v for v in step_values if v is not None]
    return float(np.mean(vals)) if vals else None


def episode_metrics(infos: list[dict[str, Any]], solver_failures: int = 0) -> dict[str, float | None]:
    """The per-episode metrics from the infos of ``reset`` (first) and every ``step`` after it
    (``safety_index`` None where no step has one)."""
    if len(infos) < 2:
        raise ValueError("episode_metrics needs the reset info and at least one step info")
    steps = infos[1:]
    lanes = [i["lane_index"] for i in infos]
    safety = safety_index(step_safety_index(i.get("relevant_gaps_m") or [], i["speed"], i["crashed"]) for i in steps)
    collision = any(i["crashed"] for i in steps)
    offroad = any(i["offroad"] for i in steps)
    return {
        "steps": len(steps),
        "collision": float(collision),
        "offroad": float(offroad),
        "safety_index": safety,
        "progress_m": float(infos[-1]["x"] - infos[0]["x"]),
        "speed_mps": float(np.mean([i["speed"] for i in steps])),
        "acc_mps2": float(np.mean([abs(i["lon_acc"]) for i in steps])),
        "lat_acc_mps2": float(np.mean([abs(i["lat_acc"]) for i in steps])),
        "red_light_violation": float(any(i["red_light_violation"] for i in steps)),
        "speeding_rate": float(np.mean([i["speeding"] for i in steps])),
        "completed": float(not (collision or offroad or solver_failures > 0)),
        "lane_changes": float(sum(a != b for a, b in zip(lanes[:-1], lanes[1:], strict=True))),
    }


DECISION_CLASSES = ("left", "keep", "right")  # alpha = -1, 0, +1: the lane slot alpha + 1

# per-episode key -> description, for agents whose decision head proposes a lane at each step
# (agents.difflane.DiffLaneAgent.episode_metrics); aggregated as any other per-episode key
DECISION_KEYS: dict[str, str] = {
    **{f"decision_proposed_{c}": f"steps whose decision head proposed {c} (its argmax, before optimization)" for c in DECISION_CLASSES},
    **{f"decision_executed_{c}": f"steps whose executed plan's decision (the optimized alpha*) is {c}" for c in DECISION_CLASSES},
    **{
        f"decision_agreement_{c}": f"share of the steps executing {c} whose head proposed {c} (episodes with such steps)"
        for c in DECISION_CLASSES
    },
    "lane_changes_started_left": "lane changes to the left (counted as for olc_rate)",
    "lane_changes_started_right": "lane changes to the right (counted as for olc_rate)",
    "lane_change_proposed_rate": (
        "share of lane changes whose head proposed that change at the run's first solve (episodes with lane changes)"
    ),
}


def _decision_index(alpha: Sequence[int] | np.ndarray, what: str) -> np.ndarray:
    """Decisions in {-1, 0, 1} as class indices 0..2; ValueError naming ``what`` otherwise."""
    a = np.asarray(alpha).reshape(-1)
    if a.size and not np.isin(a, (-1, 0, 1)).all():
        raise ValueError(f"{what} must hold decisions in {{-1, 0, 1}}, got {sorted(set(a.tolist()) - {-1, 0, 1})[:5]}")
    return a.astype(np.int64) + 1


def confusion_matrix(target: Sequence[int] | np.ndarray, predicted: Sequence[int] | np.ndarray) -> np.ndarray:
    """(3, 3) counts of decisions in {-1, 0, 1}: row = the target's class, column = the predicted one
    (order DECISION_CLASSES)."""
    t, p = _decision_index(target, "target"), _decision_index(predicted, "predicted")
    if len(t) != len(p):
        raise ValueError(f"target and predicted differ in length ({len(t)} and {len(p)})")
    out = np.zeros((3, 3), dtype=np.int64)
    np.add.at(out, (t, p), 1)
    return out


def decision_scores(confusion: np.ndarray | Sequence[Sequence[int]]) -> dict[str, Any]:
    """Scores of a (3, 3) confusion matrix (rows: target, columns: predicted), JSON-ready:
    ``confusion``, ``n``, ``support`` (target samples per class), per-class ``recall`` and
    ``precision`` (None where the class never occurs as target, resp. is never predicted),
    ``accuracy`` and ``balanced_accuracy`` (the mean recall over the classes that occur as target;
    None without samples)."""
    c = np.asarray(confusion, dtype=np.int64)
    diag, true, pred = np.diag(c), c.sum(1), c.sum(0)
    recall = {name: float(diag[i] / true[i]) if true[i] else None for i, name in enumerate(DECISION_CLASSES)}
    precision = {name: float(diag[i] / pred[i]) if pred[i] else None for i, name in enumerate(DECISION_CLASSES)}
    defined = [r for r in recall.values() if r is not None]
    n = int(c.sum())
    return {
        "confusion": c.tolist(),
        "n": n,
        "support": {name: int(true[i]) for i, name in enumerate(DECISION_CLASSES)},
        "recall": recall,
        "precision": precision,
        "accuracy": float(diag.sum() / n) if n else None,
        "balanced_accuracy": float(np.mean(defined)) if defined else None,
    }


def decision_agreement(proposed: Sequence[int], executed: Sequence[int]) -> dict[str, float]:
    """The per-step keys of DECISION_KEYS of one episode: steps by the decision the head proposed and
    by the one executed, and per executed class the share of its steps whose proposal was the same
    (absent where no step executed that class)."""
    c = confusion_matrix(executed, proposed)  # rows: executed, columns: proposed
    out: dict[str, float] = {}
    for i, name in enumerate(DECISION_CLASSES):
        out[f"decision_proposed_{name}"] = float(c[:, i].sum())
        out[f"decision_executed_{name}"] = float(c[i].sum())
    for i, name in enumerate(DECISION_CLASSES):
        if c[i].sum():
            out[f"decision_agreement_{name}"] = float(c[i, i] / c[i].sum())
    return out


def _decision_rows(name: str, episodes: list[dict[str, Any]]) -> list[str]:
    """The decision section's table rows of one agent: per class, the steps proposed and executed
    over all its episodes, the executed steps whose proposal was the same, the lane changes made."""
    rows = []
    for c in DECISION_CLASSES:
        proposed = sum(e[f"decision_proposed_{c}"] for e in episodes)
        executed = sum(e[f"decision_executed_{c}"] for e in episodes)
        agree = sum(round(e.get(f"decision_agreement_{c}", 0.0) * e[f"decision_executed_{c}"]) for e in episodes)
        share = f"{agree / executed:.1%} ({agree:.0f} of {executed:.0f})" if executed else "n/a"
        started = "" if c == "keep" else f"{sum(e[f'lane_changes_started_{c}'] for e in episodes):.0f}"
        rows.append(f"| {name} | {c} | {proposed:.0f} | {executed:.0f} | {share} | {started} |")
    return rows


def _lane_change_line(name: str, episodes: list[dict[str, Any]]) -> str:
    """How many of an agent's lane changes its head proposed at the step they started."""
    changes = [e["lane_changes_started_left"] + e["lane_changes_started_right"] for e in episodes]
    proposed = sum(round(e.get("lane_change_proposed_rate", 0.0) * n) for e, n in zip(episodes, changes, strict=True))
    return f"- {name}: the head proposed {proposed:.0f} of its {sum(changes):.0f} lane changes at the step they started."


def decision_section(results: dict[str, Any]) -> list[str]:
    """Markdown lines of the closed-loop decision section: per agent whose episodes carry the keys of
    DECISION_KEYS, the steps of all its episodes by class proposed by the head and executed, the
    share of the executed steps whose proposal was the same, and its lane changes; none when no
    agent has them."""
    by_agent = {name: [e for e in r.get("episodes", []) if "decision_proposed_keep" in e] for name, r in results.items()}
    by_agent = {name: eps for name, eps in by_agent.items() if eps}
    if not by_agent:
        return []
    return [
        "",
        "## Decision head (closed loop)",
        "",
        "Steps of all episodes by the lane the predictor's decision head proposed (its argmax, before "
        'optimization) and by the decision of the plan executed (the optimized alpha*); "executed = '
        'proposed": the share of the steps executing a class whose proposal was that class; lane '
        "changes: those the agent made, by direction.",
        "",
        "| agent | class | proposed (steps) | executed (steps) | executed = proposed | lane changes |",
        "|---|---|---|---|---|---|",
        *(row for name, eps in by_agent.items() for row in _decision_rows(name, eps)),
        "",
        *(_lane_change_line(name, eps) for name, eps in by_agent.items()),
    ]


def bootstrap_ci(
    values: Iterable[float], samples: int = BOOTSTRAP_SAMPLES, seed: int = BOOTSTRAP_SEED, level: float = 0.95
) -> tuple[float, float]:
    """Bootstrap interval of the mean of the finite ``values`` by scipy.stats.bootstrap (BCa; the
    percentile interval where BCa is undefined for these data), deterministic for a seed; the value
    itself where all values are equal; (nan, nan) for none."""
    x = np.asarray(list(values), dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return (math.nan, math.nan)
    if np.all(x == x[0]):  # no spread: every resample has this mean
        return (float(x[0]), float(x[0]))
    for method in ("BCa", "percentile"):
        lo, hi = _scipy_interval(x, method, samples, seed, level)
        if math.isfinite(lo) and math.isfinite(hi):
            break
    return (lo, hi)


def _scipy_interval(x: np.ndarray, method: str, samples: int, seed: int, level: float) -> tuple[float, float]:
    """scipy.stats.bootstrap's interval of the mean; (nan, nan) where ``method`` is undefined for these
    data (scipy's degenerate-data warning is taken as that answer, not shown)."""
    from scipy.stats import bootstrap

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            res = bootstrap((x,), np.mean, n_resamples=samples, method=method, confidence_level=level, random_state=seed)
        except (Warning, ValueError):
            return math.nan, math.nan
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def summary(values: Sequence[float]) -> dict[str, Any]:
    """``{"mean", "ci95": [lo, hi], "n"}`` of ``values``: their plain mean (every value weighs the
    same: an episode, or an open-loop sample) and its bootstrap interval (:func:`bootstrap_ci`)."""
    x = np.asarray(values, dtype=np.float64)
    lo, hi = bootstrap_ci(x)
    return {"mean": float(x.mean()), "ci95": [lo, hi], "n": len(x)}


def aggregate(episodes: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Mean and 95% bootstrap interval of every metric, under the keys of ``AGGREGATE_KEYS`` plus any
    other numeric per-episode key (e.g. ones an agent adds), sorted by name."""
    out: dict[str, dict[str, Any]] = {}
    if not episodes:
        return out
    names = {k: ep_key for k, (ep_key, _) in AGGREGATE_KEYS.items()}
    known = set(names.values()) | {"seed", "steps"}
    extra = sorted(
        {k for ep in episodes for k, v in ep.items() if k not in known and isinstance(v, (int, float)) and not isinstance(v, bool)}
    )
    names.update({k: k for k in extra})
    for key, ep_key in names.items():
        vals = [float(ep[ep_key]) for ep in episodes if isinstance(ep.get(ep_key), (int, float))]
        if vals:
            out[key] = summary(vals)
    return out

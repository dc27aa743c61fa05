"""Closed-loop metrics: per-episode values from the env's per-step info, and aggregates with 95%
bootstrap intervals. The one metrics module of the project (no simulator import).

Per-step info keys read (see envs.lanechange_env.LaneChangeEnv._info): x, speed, lon_acc, lat_acc,
lane_index, speeding, crashed, offroad, red_light_violation, headway_s.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

SAFETY_INDEX_CAP_S = 20.0  # headway used when no vehicle is ahead, and the cap of any headway
BOOTSTRAP_SAMPLES = 2000
BOOTSTRAP_SEED = 0

# aggregate key -> (episode key, description); results.json's documented schema
AGGREGATE_KEYS: dict[str, tuple[str, str]] = {
    "collision_rate": ("collision", "share of episodes ending in a collision"),
    "safety_index": ("safety_index", f"mean time headway to the leading vehicle (s), capped at {SAFETY_INDEX_CAP_S:g} s"),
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
}


# what every agent's aggregate carries; agents with an optimizer add OPTIMIZER_KEYS
CORE_KEYS = tuple(k for k in AGGREGATE_KEYS if k not in ("convergence_rate", "compliance_rate", "olc_rate", "solver_failures"))
OPTIMIZER_KEYS = ("convergence_rate", "compliance_rate", "olc_rate", "solver_failures")


def episode_metrics(infos: list[dict[str, Any]], solver_failures: int = 0) -> dict[str, float]:
    """The per-episode metrics from the infos of ``reset`` (first) and every ``step`` after it."""
    if len(infos) < 2:
        raise ValueError("episode_metrics needs the reset info and at least one step info")
    steps = infos[1:]
    lanes = [i["lane_index"] for i in infos]
    headway = [min(i["headway_s"], SAFETY_INDEX_CAP_S) if i.get("headway_s") is not None else SAFETY_INDEX_CAP_S for i in steps]
    collision = any(i["crashed"] for i in steps)
    offroad = any(i["offroad"] for i in steps)
    return {
        "steps": len(steps),
        "collision": float(collision),
        "offroad": float(offroad),
        "safety_index": float(np.mean(headway)),
        "progress_m": float(infos[-1]["x"] - infos[0]["x"]),
        "speed_mps": float(np.mean([i["speed"] for i in steps])),
        "acc_mps2": float(np.mean([abs(i["lon_acc"]) for i in steps])),
        "lat_acc_mps2": float(np.mean([abs(i["lat_acc"]) for i in steps])),
        "red_light_violation": float(any(i["red_light_violation"] for i in steps)),
        "speeding_rate": float(np.mean([i["speeding"] for i in steps])),
        "completed": float(not (collision or offroad or solver_failures > 0)),
        "lane_changes": float(sum(a != b for a, b in zip(lanes[:-1], lanes[1:], strict=True))),
    }


def bootstrap_ci(
    values: Iterable[float], samples: int = BOOTSTRAP_SAMPLES, seed: int = BOOTSTRAP_SEED, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean; deterministic for a seed."""
    x = np.asarray(list(values), dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return (math.nan, math.nan)
    if len(x) == 1 or np.all(x == x[0]):
        return (float(x[0]), float(x[0])) if np.all(x == x[0]) else (float(x.mean()), float(x.mean()))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(samples, len(x)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return (float(lo), float(hi))


def summary(values: Sequence[float]) -> dict[str, Any]:
    """``{"mean", "ci95": [lo, hi], "n"}`` of ``values``: their plain mean (every value weighs the
    same: an episode, or an open-loop sample) and its percentile bootstrap interval."""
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

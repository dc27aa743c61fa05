"""Paired comparison of two evaluations of the same seeds: for each metric, the mean of the
per-seed differences (B - A) with a 95% bootstrap interval (scipy.stats.bootstrap, BCa), and
whether the interval excludes 0.

    python -m lanechange.paired results/mixed-100/results.json:ppo results/new/results.json:ppo [--metrics progress_m,collision]

Each side is ``RESULTS_JSON:AGENT`` (an evaluate or compare results.json). Only the seeds both sides
finished are compared; identical per-episode values are reported as such.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from lanechange.cli import ArgumentParser, run_cli
from lanechange.errors import UsageError
from lanechange.metrics import AGGREGATE_KEYS, BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED

DEFAULT_METRICS = tuple(ep_key for ep_key, _ in AGGREGATE_KEYS.values())


def load_side(spec: str) -> tuple[str, dict[int, dict[str, Any]]]:
    """``RESULTS_JSON:AGENT`` -> (label, the agent's episodes by seed); a one-line UsageError otherwise."""
    path_text, sep, agent = spec.rpartition(":")
    if not sep or not path_text or not agent:
        raise UsageError(f"'{spec}' must be RESULTS_JSON:AGENT, e.g. results/mixed-100/results.json:difflane")
    path = Path(path_text)
    try:
        doc = json.loads(path.read_text())
        episodes = doc["results"][agent]["episodes"]
        by_seed = {int(ep["seed"]): ep for ep in episodes}
    except FileNotFoundError:
        raise UsageError(f"no results file at {path}") from None
    except (OSError, ValueError, TypeError) as exc:
        raise UsageError(f"{path} is not a readable results.json ({exc})") from None
    except KeyError:
        agents = ", ".join(doc.get("results", {})) if isinstance(doc, dict) else ""
        raise UsageError(f"{path} has no episodes of agent '{agent}' (it has: {agents or 'none'})") from None
    return spec, by_seed


def paired_difference(a: list[float], b: list[float]) -> dict[str, Any]:
    """Mean of b - a over the pairs, with its 95% BCa bootstrap interval; ``real`` where it excludes 0."""
    from scipy.stats import bootstrap

    d = np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64)
    mean = float(d.mean())
    if np.all(d == d[0]):  # no spread: the interval is the value itself
        lo = hi = mean
    else:
        res = bootstrap((d,), np.mean, n_resamples=BOOTSTRAP_SAMPLES, method="BCa", random_state=BOOTSTRAP_SEED)
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if not (math.isfinite(lo) and math.isfinite(hi)):  # BCa undefined (e.g. a single non-zero pair)
            res = bootstrap((d,), np.mean, n_resamples=BOOTSTRAP_SAMPLES, method="percentile", random_state=BOOTSTRAP_SEED)
            lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return {"a": float(np.mean(a)), "b": float(np.mean(b)), "diff": mean, "ci95": [lo, hi], "n": len(d), "real": lo > 0 or hi < 0}


def compare_sides(a: dict[int, dict], b: dict[int, dict], metrics: tuple[str, ...]) -> dict[str, Any]:
    """Per metric, the paired difference over the seeds both sides have (metrics one side lacks are skipped)."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise UsageError("the two sides share no seed")
    out: dict[str, Any] = {"seeds": len(seeds), "identical": all(a[s] == b[s] for s in seeds), "metrics": {}}
    for m in metrics:
        pairs = [(a[s][m], b[s][m]) for s in seeds if isinstance(a[s].get(m), (int, float)) and isinstance(b[s].get(m), (int, float))]
        if pairs:
            out["metrics"][m] = paired_difference([float(x) for x, _ in pairs], [float(y) for _, y in pairs])
    return out


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m lanechange.paired", description="Paired per-seed differences (B - A) between two evaluations.")
    p.add_argument("a", help="RESULTS_JSON:AGENT, the reference")
    p.add_argument("b", help="RESULTS_JSON:AGENT, compared with it")
    p.add_argument("--metrics", default=",".join(DEFAULT_METRICS), help="comma-separated per-episode keys")
    p.add_argument("--json", action="store_true", help="print one JSON object only")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    metrics = tuple(m.strip() for m in args.metrics.split(",") if m.strip())
    if not metrics:
        raise UsageError("--metrics names no metric")
    (la, a), (lb, b) = load_side(args.a), load_side(args.b)
    result = {"a": la, "b": lb, **compare_sides(a, b, metrics)}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"B = {lb}\nA = {la}\n{result['seeds']} paired seeds; per-episode values identical: {result['identical']}")
    print("| metric | A | B | B - A [95% BCa] | excludes 0 |\n|---|---|---|---|---|")
    for m, r in result["metrics"].items():
        interval = f"{r['diff']:+.3f} [{r['ci95'][0]:+.3f}, {r['ci95'][1]:+.3f}]"
        print(f"| {m} | {r['a']:.3f} | {r['b']:.3f} | {interval} | {'yes' if r['real'] else 'no'} |")
    return 0


if __name__ == "__main__":
    run_cli(main)

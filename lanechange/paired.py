"""Paired comparison of two evaluations of the same seeds: for each metric, the mean of the
per-seed differences (B - A) with a 95% bootstrap interval (scipy.stats.bootstrap, BCa), and
whether the interval excludes 0.

    python -m lanechange.paired results/mixed-100/results.json:ppo results/new/results.json:ppo [--metrics progress_m,collision]

Each side is ``RESULTS_JSON:AGENT`` (an evaluate or compare results.json) or ``JOURNAL:AGENT`` (a run's
``episodes.jsonl``, read with the run.json beside it: lanechange.journal; e.g. a run that was stopped
before it wrote its results.json). Only the seeds
both sides finished are compared; identical per-episode values are reported as such, and each
metric's largest per-seed |B - A| shows whether the sides differ by rounding or by whole episodes.

The one implementation of a paired difference: :func:`paired_difference` (two matched lists of values)
and :func:`paired_differences` (two agents' per-episode lists, matched by seed, per metric), used by
this CLI and by the paired sections of the evaluation and comparison reports (lanechange.report).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from agents.external import AgentSpecError, split_spec
from lanechange.cli import ArgumentParser, run_cli
from lanechange.errors import UsageError
from lanechange.journal import journal_episodes
from lanechange.metrics import AGGREGATE_KEYS, BOOTSTRAP_SEED, bootstrap_ci

DEFAULT_METRICS = tuple(ep_key for ep_key, _ in AGGREGATE_KEYS.values())


def load_side(spec: str) -> tuple[str, dict[int, dict[str, Any]]]:
    """``RESULTS_JSON:AGENT`` or ``JOURNAL:AGENT`` (an ``episodes.jsonl``) -> (label, the agent's
    finished episodes by seed); a one-line UsageError otherwise. The path ends at the first ``.jsonl:``
    or ``.json:``, so an agent spec with colons (``MODULE:CLASS{...}``) is one agent."""
    for suffix in (".jsonl", ".json"):
        path_text, sep, agent = spec.partition(suffix + ":")
        if sep:
            path_text += suffix
            break
    else:
        path_text, sep, agent = spec.rpartition(":")
    if not sep or not path_text or not agent:
        raise UsageError(f"'{spec}' must be RESULTS_JSON:AGENT, e.g. results/mixed-100/results.json:difflane")
    path = Path(path_text)
    if path.suffix == ".jsonl":
        return spec, journal_episodes(path, agent_key(agent, _run_agents(path)))
    try:
        doc = json.loads(path.read_text())
        episodes = doc["results"][agent_key(agent, list(doc["results"]))]["episodes"]
        by_seed = {int(ep["seed"]): ep for ep in episodes}
    except FileNotFoundError:
        raise UsageError(f"no results file at {path}") from None
    except (OSError, ValueError, TypeError) as exc:
        raise UsageError(f"{path} is not a readable results.json ({exc})") from None
    except KeyError:
        agents = ", ".join(_spec_name(key) or key for key in doc.get("results", {})) if isinstance(doc, dict) else ""
        raise UsageError(f"{path} has no episodes of agent '{agent}' (it has: {agents or 'none'})") from None
    return spec, by_seed


def agent_key(agent: str, keys: list[str]) -> str:
    """The run's key of ``agent``: the agent itself where the run has it, else the one agent spec
    whose keyword arguments name it (``MODULE:CLASS{"name": AGENT, ...}``); ``agent`` otherwise."""
    if agent in keys:
        return agent
    named = [key for key in keys if _spec_name(key) == agent]
    if len(named) > 1:
        raise UsageError(f"agent '{agent}' names {len(named)} of the run's agents; give the whole spec: {' | '.join(named)}")
    return named[0] if named else agent


def _spec_name(key: str) -> str | None:
    """The ``"name"`` keyword argument of an agent spec, None where it has none."""
    try:
        name = split_spec(key)[1].get("name")
    except AgentSpecError:
        return None
    return name if isinstance(name, str) else None


def _run_agents(journal: Path) -> list[str]:
    """The agents of the run.json beside ``journal`` (none where it is missing or unreadable: the
    journal's reader then says why in one line)."""
    try:
        return [str(a) for a in json.loads(journal.with_name("run.json").read_text())["agents"]]
    except (OSError, ValueError, TypeError, KeyError):
        return []


def paired_difference(a: list[float], b: list[float], seed: int = BOOTSTRAP_SEED) -> dict[str, Any]:
    """Mean of b - a over the pairs (a[i], b[i]) with its 95% bootstrap interval (scipy.stats.bootstrap,
    BCa; percentile where BCa is undefined), deterministic for ``seed``; ``real`` where the interval
    excludes 0; ``max_abs`` the largest |b - a| of a pair. Differences that are all equal have that
    value as their interval; with fewer than two pairs there is no interval (``ci95`` None, not ``real``)."""
    if len(a) != len(b):
        raise ValueError(f"paired_difference needs as many values on each side, got {len(a)} and {len(b)}")
    d = np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64)
    largest = float(np.abs(d).max()) if len(d) else math.nan
    out: dict[str, Any] = {"a": _mean(a), "b": _mean(b), "diff": _mean(d), "ci95": None, "n": len(d), "real": False, "max_abs": largest}
    if len(d) < 2:
        return out
    lo, hi = bootstrap_ci(d, seed=seed)
    out.update(ci95=[lo, hi], real=bool(lo > 0 or hi < 0))
    return out


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def by_seed(episodes: list[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    """An agent's episodes (a results.json's list) by seed; a seed given twice is a ValueError."""
    out: dict[int, dict[str, Any]] = {}
    for ep in episodes:
        seed = int(ep["seed"])
        if seed in out:
            raise ValueError(f"seed {seed} appears twice among one agent's episodes")
        out[seed] = ep
    return out


def paired_differences(
    reference: list[dict[str, Any]], other: list[dict[str, Any]], metrics: tuple[str, ...], seed: int = BOOTSTRAP_SEED
) -> dict[str, dict[str, Any]]:
    """Per per-episode key in ``metrics``: :func:`paired_difference` of ``other`` - ``reference`` over the
    seeds where both have a number for it (matched by seed, not by position). A metric no seed has on
    both sides is left out."""
    a, b = by_seed(reference), by_seed(other)
    seeds = sorted(set(a) & set(b))
    out = {}
    for m in metrics:
        pairs = [(float(a[s][m]), float(b[s][m])) for s in seeds if _number(a[s].get(m)) and _number(b[s].get(m))]
        if pairs:
            out[m] = paired_difference([x for x, _ in pairs], [y for _, y in pairs], seed)
    return out


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def format_difference(result: dict[str, Any], digits: int = 2, max_digits: int = 4) -> str:
    """'diff [lo, hi]', signed, with ``digits`` decimals, more (up to ``max_digits``) where an interval
    that excludes 0 would otherwise print a bound as 0; 'diff [no interval: n pair(s)]' where there
    are fewer than two pairs."""
    if result["ci95"] is None:
        return f"{result['diff']:+.{digits}f} [no interval: {result['n']} pair{'s' if result['n'] != 1 else ''}]"
    lo, hi = result["ci95"]
    while result["real"] and digits < max_digits and round(min(abs(lo), abs(hi)), digits) == 0:
        digits += 1
    return f"{result['diff']:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def difference_cell(result: dict[str, Any] | None) -> str:
    """A report table's cell of a paired difference: :func:`format_difference`, **bold** with † where
    its interval excludes 0; 'n/a' for none."""
    if not result:
        return "n/a"
    cell = format_difference(result)
    return f"**{cell}** †" if result["real"] else cell


def compare_sides(a: dict[int, dict], b: dict[int, dict], metrics: tuple[str, ...]) -> dict[str, Any]:
    """Per metric, the paired difference over the seeds both sides have (metrics one side lacks are skipped);
    ``identical``: every key both sides' records have is equal on every shared seed; ``only_a`` /
    ``only_b``: the keys one side's records have and the other's lack (e.g. metrics a newer version adds)."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise UsageError("the two sides share no seed")
    keys_a = set().union(*(a[s] for s in seeds))
    keys_b = set().union(*(b[s] for s in seeds))
    shared = keys_a & keys_b
    identical = all({k: a[s].get(k) for k in shared} == {k: b[s].get(k) for k in shared} for s in seeds)
    return {
        "seeds": len(seeds),
        "identical": identical,
        "only_a": sorted(keys_a - keys_b),
        "only_b": sorted(keys_b - keys_a),
        "metrics": paired_differences(list(a.values()), list(b.values()), metrics),
    }


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m lanechange.paired", description="Paired per-seed differences (B - A) between two evaluations.")
    p.add_argument("a", help="RESULTS_JSON:AGENT or JOURNAL:AGENT (an episodes.jsonl), the reference")
    p.add_argument("b", help="RESULTS_JSON:AGENT or JOURNAL:AGENT, compared with it")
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
    for side in ("a", "b"):
        if result[f"only_{side}"]:
            print(f"(keys only {side.upper()} has, not compared: {', '.join(result[f'only_{side}'])})")
    print("| metric | A | B | B - A [95% BCa] | excludes 0 | largest per-seed abs(B - A) |\n|---|---|---|---|---|---|")
    for m, r in result["metrics"].items():
        print(f"| {m} | {r['a']:.3f} | {r['b']:.3f} | {format_difference(r, 3)} | {'yes' if r['real'] else 'no'} | {r['max_abs']:.3g} |")
    return 0


if __name__ == "__main__":
    run_cli(main)

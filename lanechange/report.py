"""Markdown report tables shared by the evaluation and the comparison reports, and an evaluation's
results.json and report.md (:func:`write_results`, :func:`render_evaluation_report`).

Every cell is "mean [lo, hi]" (:func:`format_cell`, the 95% bootstrap interval); in a table of
:func:`render_table` the best mean of each column is bold (:func:`best_rows`); the per-family
section (:func:`family_section`) is one such table per metric of ``FAMILY_METRICS``. The paired
section (:func:`paired_section`) gives each row's difference from a reference row on the same seeds
(lanechange.paired), computed from the stored per-episode values when the report is rendered.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from lanechange.errors import UsageError
from lanechange.metrics import AGGREGATE_KEYS, aggregate, decision_section
from lanechange.paired import difference_cell, paired_differences

SCHEMA_VERSION = 1  # of an evaluation's results.json (lanechange.evaluate's docstring)
REPORT_KEYS = list(AGGREGATE_KEYS)
LOWER, HIGHER = -1, 1
FAMILY_METRICS = [("collision_rate", "collision rate", LOWER), ("progress_m", "progress (m)", HIGHER)]
# the closed-loop columns (the paper's Table III), also those of the paired section
TABLE_III = [
    ("collision_rate", "collision", LOWER),
    ("safety_index", "safety index (s)", HIGHER),
    ("progress_m", "progress (m)", HIGHER),
    ("speed_mps", "speed (m/s)", HIGHER),
    ("acc_mps2", "acc (m/s²)", LOWER),
    ("lat_acc_mps2", "lat acc (m/s²)", LOWER),
    ("speeding_rate", "speeding", LOWER),
]
DEFAULT_REFERENCE = "difflane"


def format_cell(stat: dict[str, Any] | None, digits: int = 2) -> str:
    """'mean [lo, hi]' for a report table."""
    if not stat:
        return "n/a"
    lo, hi = stat["ci95"]
    return f"{stat['mean']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def best_rows(stats: dict[str, dict | None], better: int, digits: int = 2) -> set[str]:
    """The rows whose mean is the best of the column (ties all); none when fewer than two rows have a
    value or when every row has the same mean (nothing to tell apart)."""
    vals = {n: round(s["mean"], digits) for n, s in stats.items() if s and np.isfinite(s["mean"])}  # as the table shows them
    if len(vals) < 2:
        return set()
    best = max(vals.values()) if better == HIGHER else min(vals.values())
    winners = {n for n, v in vals.items() if v == best}
    return set() if len(winners) == len(vals) else winners


def render_table(rows: dict[str, dict], columns: list[tuple[str, str, int]], labels: dict[str, str] | None = None) -> list[str]:
    """A markdown table: one line per row (agent -> aggregate), "mean [lo, hi]" cells, the best bold."""
    labels = labels or {}
    bold = {key: best_rows({n: agg.get(key) for n, agg in rows.items()}, better) for key, _, better in columns}
    arrows = {LOWER: "↓", HIGHER: "↑"}
    lines = ["| row | " + " | ".join(f"{h} {arrows[b]}" for _, h, b in columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for name, agg in rows.items():
        cells = []
        for key, _, _ in columns:
            cell = format_cell(agg.get(key))
            cells.append(f"**{cell}**" if name in bold[key] else cell)
        lines.append(f"| {labels.get(name, name)} | " + " | ".join(cells) + " |")
    return lines


def family_section(doc: dict[str, Any]) -> list[str]:
    """Markdown lines: per scenario family, a table of each metric in FAMILY_METRICS by row."""
    from lanechange.plots import family_aggregates

    results = doc["results"]
    fams = family_aggregates(doc)
    if not fams:
        return ["No episodes."]
    lines = []
    for key, title, better in FAMILY_METRICS:
        per_row = {n: {f: fams[f][n].get(key) for f in fams} for n in results}
        cols = [(f, f, better) for f in fams]
        lines += [f"{title}:", ""] + render_table(per_row, cols) + [""]
    counts = {f: len([e for e in results[next(iter(results))]["episodes"] if e.get("family") == f]) for f in fams}
    lines.append("Episodes per family (first row): " + ", ".join(f"{f} {c}" for f, c in counts.items()) + ".")
    return lines


def choose_reference(rows: list[str], reference: str | None = None, what: str = "--reference") -> str:
    """The reference row of the paired section: ``reference`` (a UsageError naming it unless it is one
    of ``rows``), else difflane when it is a row, else the first row."""
    if reference is not None:
        if reference not in rows:
            raise UsageError(f"{what}: '{reference}' is not a row of this run (rows: {', '.join(rows) or 'none'})")
        return reference
    return DEFAULT_REFERENCE if DEFAULT_REFERENCE in rows else rows[0]


def doc_reference(doc: dict[str, Any], reference: str | None = None) -> str:
    """The reference row of a results.json document: ``reference``, else the one it records, else the default."""
    if reference is not None:
        return choose_reference(list(doc["results"]), reference)
    return choose_reference(list(doc["results"]), doc.get("reference"), "the results.json's reference")


def paired_rows(
    doc: dict[str, Any], reference: str, columns: list[tuple[str, str, int]] = TABLE_III, rows: list[str] | None = None
) -> dict[str, dict[str, Any]]:
    """Every row but ``reference`` (or those of ``rows``) -> {"seeds": paired seeds, "identical": every
    paired episode record equals the reference's, "metrics": aggregate key -> lanechange.paired.paired_difference's result}."""
    results = doc["results"]
    ref = results[reference]["episodes"]
    ref_seeds = {int(ep["seed"]): ep for ep in ref}
    keys = {key: AGGREGATE_KEYS[key][0] if key in AGGREGATE_KEYS else key for key, _, _ in columns}
    out = {}
    for name, r in results.items():
        if name == reference or (rows is not None and name not in rows):
            continue
        diffs = paired_differences(ref, r["episodes"], tuple(keys.values()))
        shared = [ep for ep in r["episodes"] if int(ep["seed"]) in ref_seeds]
        identical = bool(shared) and all(ep == ref_seeds[int(ep["seed"])] for ep in shared)
        out[name] = {"seeds": len(shared), "identical": identical, "metrics": {k: diffs[e] for k, e in keys.items() if e in diffs}}
    return out


def paired_section(
    doc: dict[str, Any],
    reference: str,
    columns: list[tuple[str, str, int]] = TABLE_III,
    only: list[str] | None = None,
    title: str | None = None,
) -> list[str]:
    """Markdown lines: "Paired differences from REFERENCE (same seeds)" (or ``title``), a table of each
    other row's (or each of ``only``'s) ``diff [lo, hi]`` per column, **bold** with † where the 95%
    interval excludes 0, and its legend."""
    rows = paired_rows(doc, reference, columns, only)
    arrows = {LOWER: "↓", HIGHER: "↑"}
    lines = [
        f"## {title or f'Paired differences from {reference}'} (same seeds)",
        "",
        "| row | seeds | " + " | ".join(f"{h} {arrows[b]}" for _, h, b in columns) + " |",
        "|---" * (len(columns) + 2) + "|",
    ]
    for name, row in rows.items():
        cells = []
        for key, _, _ in columns:
            cells.append(difference_cell(row["metrics"].get(key)))
        seeds = f"{row['seeds']}{' (identical)' if row['identical'] else ''}"
        lines.append(f"| {name} | {seeds} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Each cell: the row's mean minus {reference}'s over the seeds both finished, with its paired 95% bootstrap interval "
        "(scipy.stats.bootstrap, BCa); **bold** with † where the interval excludes 0; (identical): every paired episode "
        f"record equals {reference}'s; the arrows say which sign of the difference is better.",
    ]
    return lines


def failed_episode_lines(errors: list[dict[str, Any]]) -> list[str]:
    """Markdown lines of the "Failed episodes" section (agent, seed, error); none when nothing failed."""
    if not errors:
        return []
    return ["", "## Failed episodes", ""] + [f"- {e['agent']} seed {e['seed']}: {e['error']}" for e in errors]


def write_results(out: Path, meta: dict[str, Any], records: list[dict[str, Any]], agents: list[str]) -> dict[str, Any]:
    """``out/results.json`` (``meta``, then per agent its episodes by seed and their aggregate, then the
    failed episodes) and ``out/report.md`` (:func:`render_evaluation_report`); returns the document."""
    results: dict[str, Any] = {}
    errors = []
    for name in agents:
        eps = sorted((r for r in records if r["agent"] == name and "error" not in r), key=lambda r: r["seed"])
        errors += [{k: r[k] for k in ("agent", "seed", "error")} for r in records if r["agent"] == name and "error" in r]
        eps = [{k: v for k, v in r.items() if k != "agent"} for r in eps]
        results[name] = {"episodes": eps, "aggregate": aggregate(eps)}
    doc = {**meta, "results": results, "errors": sorted(errors, key=lambda e: (e["agent"], e["seed"]))}
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    (out / "report.md").write_text(render_evaluation_report(doc))
    return doc


def rendered_again_lines(rendered: tuple[str, str | None] | None) -> list[str]:
    """The report's line saying it was rendered again from its results.json, ``rendered`` = (the
    command that did it, the commit it ran at); none for a report written by its run."""
    if rendered is None:
        return []
    command, commit = rendered
    return [f"Report rendered again from results.json by `{command}` at commit `{commit}`; the results are the run's.  "]


def render_evaluation_report(doc: dict[str, Any], reference: str | None = None, rendered: tuple[str, str | None] | None = None) -> str:
    """The Markdown report of a closed-loop evaluation's results.json: one row per agent, with two or
    more agents each one's paired differences from ``reference`` (:func:`doc_reference`), per-family
    tables; ``rendered``: see :func:`rendered_again_lines`."""
    lines = [
        f"# Evaluation: {doc['scenario']}, {doc['episodes']} episodes from seed {doc['seed']}",
        "",
        f"Command: `{doc['command']}`  ",
        *rendered_again_lines(rendered),
        f"Commit: `{doc['git_commit']}`, lanechange {doc['lanechange_version']}",
        "",
        "Each cell: mean [95% bootstrap interval, scipy.stats.bootstrap BCa].",
        "",
    ]
    keys = [k for k in REPORT_KEYS if any(k in r["aggregate"] for r in doc["results"].values())]
    lines.append("| agent | " + " | ".join(keys) + " |")
    lines.append("|---" * (len(keys) + 1) + "|")
    for name, r in doc["results"].items():
        lines.append(f"| {name} | " + " | ".join(format_cell(r["aggregate"].get(k)) for k in keys) + " |")
    lines += ["", "Metrics: " + "; ".join(f"`{k}` {AGGREGATE_KEYS[k][1]}" for k in keys) + "."]
    if len(doc["results"]) > 1:
        lines += [""] + paired_section(doc, doc_reference(doc, reference))
    families = {ep.get("family") for r in doc["results"].values() for ep in r["episodes"]}
    if len(families) > 1:
        lines += ["", "## Per scenario family", ""] + family_section(doc)
    lines += decision_section(doc["results"])
    lines += failed_episode_lines(doc["errors"])
    wall_lines = episode_wall_lines(doc)
    lines += [""] + wall_lines if wall_lines else []
    return "\n".join(lines) + "\n"


EPISODE_SECONDS = "episode_s"  # a worker's record: the episode's wall seconds, taken out before the journal


def add_episode_wall(wall: dict[str, dict[str, float]], record: dict[str, Any]) -> dict[str, Any]:
    """Take the wall seconds out of a worker's episode ``record`` (so that the journal and results keep
    only the episode's own, reproducible values) and add them to ``wall`` (agent -> episodes, policy
    steps and wall seconds of the episodes this run drove); returns the record."""
    seconds = record.pop(EPISODE_SECONDS, None)
    if seconds is not None and "error" not in record:
        entry = wall.setdefault(record["agent"], {"episodes": 0, "steps": 0, "seconds": 0.0})
        entry["episodes"] += 1
        entry["steps"] += int(record.get("steps", 0))
        entry["seconds"] += float(seconds)
    return record


def merge_episode_wall(walls: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """The sum, per agent, of several runs' ``episode_wall`` records (e.g. one per training seed)."""
    out: dict[str, dict[str, float]] = {}
    for wall in walls:
        for agent, entry in wall.items():
            total = out.setdefault(agent, {"episodes": 0, "steps": 0, "seconds": 0.0})
            for key in total:
                total[key] += entry[key]
    return out


def episode_wall_lines(doc: dict[str, Any]) -> list[str]:
    """The report's lines on where the closed loop's time went: each agent's wall seconds per episode
    and per policy step (env and agent together, in its worker process), costliest first, from the
    document's ``episode_wall``; none where it has none (a run from before it was recorded, or one
    whose episodes were all resumed)."""
    wall = {a: e for a, e in doc.get("episode_wall", {}).items() if e["episodes"]}
    if not wall:
        return []
    total = sum(e["seconds"] for e in wall.values())
    cells = []
    for a, e in sorted(wall.items(), key=lambda item: -item[1]["seconds"]):
        per_step = 1000 * e["seconds"] / max(e["steps"], 1)
        cells.append(f"{a} {e['seconds'] / e['episodes']:.1f} s ({per_step:.1f} ms/step, {100 * e['seconds'] / total:.0f}%)")
    return [
        f"Wall time per episode, by agent (the episodes this run drove, env and agent together in one worker; "
        f"{total:.0f} worker-seconds in all): " + "; ".join(cells) + "."
    ]


REPORT_DOC_KEYS = ("scenario", "episodes", "seed", "command", "git_commit", "lanechange_version", "results", "errors")

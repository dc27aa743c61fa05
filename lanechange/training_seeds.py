"""Rows that aggregate over training seeds: each seed's model drives the same episodes, and the row's
episode record is the mean over the seeds of each metric; tables, plots and paired differences then
treat it as any row (the bootstrap resamples episodes). Each seed's own aggregate is kept beside it.

A row's model for training seed S lies beside its model file, in ``seeds/``
(lanechange.recipes.seeded_model_path); ``make models-seeds`` makes those of the shipped models.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from lanechange.errors import UsageError
from lanechange.metrics import aggregate
from lanechange.paired import by_seed
from lanechange.recipes import SEED_RECIPES, seeded_model_path
from lanechange.report import format_cell

SINGLE_MODEL_DEFAULT = ("ppo",)  # rows whose seeds the project does not train: they keep their one model


def training_seed_list(text: str) -> tuple[int, ...]:
    """``--training-seeds``: comma-separated distinct seeds >= 0, at least two (one seed is the plain run)."""
    try:
        seeds = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise UsageError(f"--training-seeds must be comma-separated integers, e.g. 0,1,2; got '{text}'") from None
    if len(seeds) < 2 or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise UsageError(f"--training-seeds needs at least two distinct seeds >= 0, e.g. 0,1,2; got '{text}'")
    return seeds


def seed_models(rows: list[str], built: dict[str, Any], seeds: tuple[int, ...], single: set[str]) -> dict[str, dict[int, str]]:
    """Row -> {training seed: model file} for every row whose agent loads a model (``model_path``) and
    is not in ``single``. Every missing file is refused at once, in one error that names the command
    making it (``make models-seeds`` for the shipped models)."""
    out: dict[str, dict[int, str]] = {}
    missing = []
    for row in rows:
        path = getattr(built[row], "model_path", None)
        if path is None or row in single:
            continue
        out[row] = {s: str(seeded_model_path(path, s)) for s in seeds}
        for s, seeded in out[row].items():
            if not Path(seeded).is_file():
                missing.append(f"  {row}, training seed {s}: no model at {seeded}; {_how_to_make(Path(path), s)}")
    if missing:
        raise UsageError(f"{len(missing)} training-seed model(s) missing; nothing was run:\n" + "\n".join(missing))
    return out


def _how_to_make(path: Path, seed: int) -> str:
    recipe = SEED_RECIPES.get(f"{path.stem}-seed{seed}")
    if recipe is not None:
        return f"`make models-seeds` makes them, this one with `{recipe.command}`"
    return f"train it as {path} was, with --seed {seed}, and export it there"


def seed_averaged_episodes(per_seed: dict[int, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """The episodes (by episode seed) that every training seed finished, each a record whose numeric
    fields are the mean over the training seeds of those that have a finite value (0/1 outcomes become
    the share of seeds), whose other fields are kept where the seeds agree (None where not), with
    ``training_seeds`` the count averaged."""
    episodes_by_seed = {s: by_seed(eps) for s, eps in per_seed.items()}
    shared = set.intersection(*(set(eps) for eps in episodes_by_seed.values()))
    out = []
    for episode in sorted(shared):
        records = [eps[episode] for eps in episodes_by_seed.values()]
        merged: dict[str, Any] = {}
        for key in dict.fromkeys(k for r in records for k in r):
            values = [r.get(key) for r in records]
            if key == "seed":
                merged[key] = episode
            elif all(_numeric(v) or v is None for v in values) and any(_numeric(v) for v in values):
                finite = [float(v) for v in values if _numeric(v) and math.isfinite(v)]
                merged[key] = sum(finite) / len(finite) if finite else values[0]
            else:
                merged[key] = values[0] if all(v == values[0] for v in values) else None
        merged["training_seeds"] = len(records)
        out.append(merged)
    return out


def _numeric(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def merge_training_seeds(
    doc: dict[str, Any], seed_docs: dict[int, dict[str, Any]], models: dict[str, dict[int, str]], rows: list[str]
) -> None:
    """Put each seeded row of ``seed_docs`` (training seed -> that seed's closed-loop document) into
    ``doc`` (the other rows' document), in the order of ``rows``: its seed-averaged episodes and their
    aggregate, and under ``per_training_seed`` each seed's aggregate and episode count; ``agent_sources``
    then covers every row. A failed episode
    keeps its training seed under ``errors``; an episode that any seed lost leaves the row's average."""
    results = dict(doc["results"])
    for row in models:
        per_seed = {s: d["results"][row]["episodes"] for s, d in seed_docs.items()}
        episodes = seed_averaged_episodes(per_seed)
        results[row] = {
            "episodes": episodes,
            "aggregate": aggregate(episodes),
            "per_training_seed": {str(s): {"episodes": len(eps), "aggregate": aggregate(eps)} for s, eps in per_seed.items()},
        }
    doc["results"] = {r: results[r] for r in rows}
    doc["agents"] = list(rows)
    sources = {k: v for d in (*seed_docs.values(), doc) for k, v in d.get("agent_sources", {}).items()}
    doc["agent_sources"] = {r: sources[r] for r in rows if r in sources}
    doc["errors"] = sorted(
        doc["errors"] + [{**e, "training_seed": s} for s, d in seed_docs.items() for e in d["errors"]],
        key=lambda e: (e["agent"], e["seed"], e.get("training_seed", -1)),
    )
    doc["training_seeds"] = {"seeds": sorted(seed_docs), "models": {r: {str(s): p for s, p in m.items()} for r, m in models.items()}}


def training_seed_section(doc: dict[str, Any], columns: list[tuple[str, str, int]]) -> list[str]:
    """Markdown lines: which rows aggregate over which training seeds, and each seed's own mean per
    column beside the row's (its interval from the seed-averaged episodes); none without training seeds."""
    info = doc.get("training_seeds")
    if not info:
        return []
    seeds = info["seeds"]
    rows = [r for r in doc["results"] if r in info["models"]]
    others = [r for r in doc["results"] if r not in info["models"]]
    lines = [
        f"## Training seeds {', '.join(map(str, seeds))}",
        "",
        f"Rows {', '.join(rows)} ran once per training seed, each with its seed's model (`seeds/STEM-seedS.pt` beside its "
        "model file), on the same "
        "episodes; their rows in every table, plot and paired difference hold the per-episode mean over the seeds, so "
        "the intervals resample episodes of the seed-averaged agent." + (f" One model each: {', '.join(others)}." if others else ""),
        "",
        "| row | " + " | ".join(h for _, h, _ in columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for row in rows:
        result = doc["results"][row]
        lines.append(
            f"| **{row}** (mean over seeds) | " + " | ".join(format_cell(result["aggregate"].get(k)) for k, _, _ in columns) + " |"
        )
        for s in seeds:
            agg = result["per_training_seed"][str(s)]["aggregate"]
            lines.append(f"| {row} seed {s} | " + " | ".join(_mean_cell(agg.get(k)) for k, _, _ in columns) + " |")
    lines += [
        "",
        "A seed's line gives its mean over its episodes; the spread between the seeds is the training's own variation. "
        "Table II and Fig. 3 use each row's one model file.",
    ]
    return lines


def _mean_cell(stat: dict[str, Any] | None) -> str:
    return f"{stat['mean']:.2f}" if stat else "n/a"

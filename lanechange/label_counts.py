"""How a dataset's decision labels are spread: per label (expert, first_change, teacher where stored),
the samples of each class (left, keep, right), over all samples and over those where the ego's lane
ends ahead (a stop line that holds its lane only), also at low speed.

    python -m lanechange.label_counts --data data/interactive-teacher [--split train] [--json]

The counts a decision head learns from, e.g. how rarely a dataset shows a lane end and what the
labels say there. Reads the shards with their content-hash check (lanechange.data.open_dataset).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from lanechange.cli import ArgumentParser, run_cli
from lanechange.data import available_labels, batch_from_arrays, label_array, open_dataset
from lanechange.metrics import DECISION_CLASSES

SLOW_MPS = 3.0  # "at low speed": the ego slower than this (m/s)


def class_counts(labels: np.ndarray) -> dict[str, int]:
    """Samples per class of decisions in {-1, 0, 1}, by DECISION_CLASSES' names."""
    return {name: int((labels == k).sum()) for k, name in zip((-1, 0, 1), DECISION_CLASSES, strict=True)}


def label_counts(arrays: dict[str, np.ndarray], labels: list[str]) -> dict[str, Any]:
    """The counts of each of ``labels`` (lanechange.data.DECISION_LABELS' names): over all samples,
    where the ego's lane ends ahead (``Scene.lane_end_ahead``; none where the dataset does not store
    ``stop_line_lane_only``), and there with the ego below SLOW_MPS."""
    scene = batch_from_arrays(arrays).scene
    ends = scene.lane_end_ahead.numpy()
    slow = ends & (scene.ego_state[:, 3] < SLOW_MPS).numpy()
    subsets = {"all": np.ones_like(ends), "lane end ahead": ends, f"lane end ahead, below {SLOW_MPS:g} m/s": slow}
    return {
        "samples": {name: int(mask.sum()) for name, mask in subsets.items()},
        "labels": {label: {name: class_counts(label_array(arrays, label)[mask]) for name, mask in subsets.items()} for label in labels},
    }


def render(root: str, split: str, counts: dict[str, Any]) -> str:
    """The counts as a Markdown table: a row per (label, samples)."""
    lines = [
        f"Decision labels of {root} ({split}): samples per class ({'/'.join(DECISION_CLASSES)})",
        "",
        "| label | samples | n | " + " | ".join(DECISION_CLASSES) + " |",
        "|---|---|---:|" + "---:|" * len(DECISION_CLASSES),
    ]
    for label, by_subset in counts["labels"].items():
        for subset, per_class in by_subset.items():
            cells = " | ".join(str(per_class[c]) for c in DECISION_CLASSES)
            lines.append(f"| {label} | {subset} | {counts['samples'][subset]} | {cells} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="python -m lanechange.label_counts", description="A dataset's decision labels per class, also where the ego's lane ends."
    )
    p.add_argument("--data", required=True, help="a dataset folder (lanechange.datagen's output)")
    p.add_argument("--split", choices=("train", "val"), default="train", help="the split counted")
    p.add_argument("--json", action="store_true", help="print one JSON object only")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    (data,) = open_dataset(args.data, splits=(args.split,))
    counts = label_counts(data.arrays, available_labels(data.manifest))
    print(json.dumps({"data": args.data, "split": args.split, **counts}) if args.json else render(args.data, args.split, counts))
    return 0


if __name__ == "__main__":
    run_cli(main)

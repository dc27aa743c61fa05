"""`python -m lanechange.bench dataset`: what verifying a dataset's content hash costs.

Writes a synthetic dataset of about ``--size-mb`` MB of shard files (valid Scenes with labels,
random values; shards written by ``lanechange.data.write_shard``, a manifest as datagen writes it)
in a temporary folder, then times, as medians over ``--repeats`` with the three taking turns:
opening both splits with every check (``open_dataset``), opening them without the content hash
(``verify_hash=False``, the command lines' ``--no-verify``), and the content hash alone
(``file_hash``). The shard files were just written, so they are read from the OS cache: the times
leave out the disk. Reported with the seconds per GB of shard files and the ratio of the two
opening times.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lanechange.cli import positive_float, positive_int
from lanechange.data import MANIFEST_FORMAT, file_hash, open_dataset, shard_files, split_record, write_shard
from lanechange.scene import FUTURE_STEPS, HISTORY_STEPS, LANE_POINT_SPACING, LANE_POINTS, LANE_SLOTS, LANE_START, MAX_NEIGHBORS

SHARD_SAMPLES = 256
VAL_EVERY = 10  # every tenth shard goes to val, as datagen's default --val-fraction 0.1


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--size-mb", type=positive_float, default=64.0, help="size of the synthetic dataset's shard files, MB")
    p.add_argument("--repeats", type=positive_int, default=3, help="timed repetitions of each measurement (median reported)")


def _states(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random (x, y, heading, vx, vy) rows well inside the dataset's bounds."""
    s = np.empty((*shape, 5), dtype=np.float32)
    s[..., 0] = rng.uniform(-200, 300, shape)
    s[..., 1] = rng.uniform(-12, 12, shape)
    s[..., 2] = rng.uniform(-0.3, 0.3, shape)
    s[..., 3] = rng.uniform(0, 30, shape)
    s[..., 4] = rng.uniform(-2, 2, shape)
    return s


def synthetic_shard(rng: np.random.Generator, n: int, episode: int) -> dict[str, np.ndarray]:
    """``n`` valid samples in the shard format; absent neighbours are zeros, as in datagen's shards."""
    present = np.arange(MAX_NEIGHBORS)[None, :] < rng.integers(0, MAX_NEIGHBORS + 1, n)[:, None]  # (n, N)
    nb_hist_mask = np.repeat(present[:, :, None], HISTORY_STEPS, axis=2)
    nb_fut_mask = np.repeat(present[:, :, None], FUTURE_STEPS, axis=2)
    lanes = np.zeros((n, LANE_SLOTS, LANE_POINTS, 3), dtype=np.float32)
    lanes[..., 0] = LANE_START + LANE_POINT_SPACING * np.arange(LANE_POINTS)
    lanes[..., 1] = np.array([4.0, 0.0, -4.0])[None, :, None]
    lanes_alpha = rng.integers(-1, 2, n).astype(np.int8)
    shape = (n, FUTURE_STEPS)
    return {
        "ego_history": _states(rng, (n, HISTORY_STEPS)),
        "ego_history_mask": np.ones((n, HISTORY_STEPS), dtype=bool),
        "neighbor_history": _states(rng, (n, MAX_NEIGHBORS, HISTORY_STEPS)) * nb_hist_mask[..., None],
        "neighbor_history_mask": nb_hist_mask,
        "ego_size": np.tile(np.float32([5.0, 2.0]), (n, 1)),
        "neighbor_size": np.float32([5.0, 2.0]) * present[..., None].astype(np.float32),
        "lanes": lanes,
        "lane_mask": np.ones((n, LANE_SLOTS), dtype=bool),
        "lane_speed_limit": np.tile(np.float32([30.0, 26.0, 22.0]), (n, 1)),
        "lane_width": np.full((n, LANE_SLOTS), 4.0, dtype=np.float32),
        "stop_line": np.zeros((n, 2), dtype=np.float32),
        "stop_line_mask": np.zeros(n, dtype=bool),
        "signal_red": np.zeros(n, dtype=bool),
        "ego_future": _states(rng, (n, FUTURE_STEPS)),
        "ego_future_mask": np.ones((n, FUTURE_STEPS), dtype=bool),
        "neighbor_future": _states(rng, (n, MAX_NEIGHBORS, FUTURE_STEPS)) * nb_fut_mask[..., None],
        "neighbor_future_mask": nb_fut_mask,
        "expert_controls": np.stack((rng.uniform(-6, 4, shape), rng.uniform(-0.5, 0.5, shape)), -1).astype(np.float32),
        "expert_lanes": np.repeat(lanes_alpha[:, None], FUTURE_STEPS, axis=1),
        "expert_alpha": lanes_alpha,
        "episode_seed": np.full(n, episode, dtype=np.int64),
        "step": (5 * np.arange(n)).astype(np.int32),
    }


def write_synthetic_dataset(root: Path, size_mb: float, seed: int = 0) -> dict:
    """Shards of SHARD_SAMPLES samples until their files add up to ``size_mb`` MB, and the manifest."""
    rng = np.random.default_rng(seed)
    written, i = 0, 0
    while written < size_mb * 1e6 or i < 2:  # at least one shard per split
        split = "val" if i % VAL_EVERY == 1 else "train"
        (root / split).mkdir(parents=True, exist_ok=True)
        path = root / split / f"shard_{i:07d}.npz"
        write_shard(path, synthetic_shard(rng, SHARD_SAMPLES, i))
        written += path.stat().st_size
        i += 1
    splits = {s: split_record(root / s, {p.name: SHARD_SAMPLES for p in shard_files(root / s)}) for s in ("train", "val")}
    all_shards = shard_files(root / "train") + shard_files(root / "val")
    manifest = {"format": MANIFEST_FORMAT, "splits": splits, "samples": i * SHARD_SAMPLES, "content_hash": file_hash(all_shards)}
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return {"shards": i, "samples": i * SHARD_SAMPLES, "size_mb": round(written / 1e6, 1)}


def _medians_s(measurements: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median wall time of each measurement; they take turns, so a change in the machine's load
    during the run affects all of them alike."""
    times: dict[str, list[float]] = {name: [] for name in measurements}
    for _ in range(repeats):
        for name, fn in measurements.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(ts) for name, ts in times.items()}


def run(args: argparse.Namespace) -> dict:
    with tempfile.TemporaryDirectory(prefix="lanechange-bench-dataset-") as tmp:
        root = Path(tmp)
        made = write_synthetic_dataset(root, args.size_mb)
        shards = shard_files(root / "train") + shard_files(root / "val")
        gb = sum(p.stat().st_size for p in shards) / 1e9
        measurements = {
            "open, every check": lambda: open_dataset(root, ("train", "val"), verify_hash=True),
            "open, --no-verify": lambda: open_dataset(root, ("train", "val"), verify_hash=False),
            "content hash alone": lambda: file_hash(shards),
        }
        times = _medians_s(measurements, args.repeats)
    return {
        "dataset": made,
        "median_s": {k: round(v, 4) for k, v in times.items()},
        "s_per_gb": {k: round(v / gb, 3) for k, v in times.items()},
        "ratio verify / no-verify": round(times["open, every check"] / times["open, --no-verify"], 3),
        "note": f"medians of {args.repeats}, taking turns; shard files read from the OS cache (just written)",
    }

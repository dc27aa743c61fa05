"""The synthetic dataset on disk: npz shards (no pickle) of Scenes with labels, and a manifest.

Layout of a dataset folder (written by ``python -m lanechange.datagen``)::

    manifest.json           counts, seeds, config, project version, content hash
    train/shard_XXXXXXX.npz  whole episodes only; an episode is in train or in val, never both
    val/shard_XXXXXXX.npz

Each shard holds the Scene tensor fields with a leading sample axis (see lanechange.scene.Scene,
futures included; the optional ``stop_line_lane_only`` where the writer set it, as datagen does)
plus the labels:
    expert_controls (S, T, 2)  the expert's (a, delta), recovered through lanechange.dynamics
    expert_lanes    (S, T)     the expert's lane relative to now at each future step, in {-1, 0, 1}
    expert_alpha    (S,)       the expert's decision, defined as the planner defines alpha*
                               (lanechange.planner.decision_from_b of the one-hot lanes); the
                               first lane change within the horizon is :func:`decision_label`
                               of expert_lanes (computed, not stored)
    episode_seed (S,), step (S,)
and, in a dataset made with ``datagen --teacher`` (its manifest's ``labels`` lists them):
    teacher_decision      (S,)  the privileged teacher's lane in {-1, 0, 1} (lanechange.datagen.teacher_decisions)
    first_change_decision (S,)  :func:`decision_label` of expert_lanes, stored
No simulator is imported here: the same reader serves any dataset written in this format.

The manifest (format 2) records per split the shard names (``shards``), the samples of each shard
(``shard_samples``, name -> count) and their total (``samples``), and for the whole dataset
``content_hash``: SHA-256 over every shard of every split in path order (train before val, by
name), each contributing its file name then its bytes (:func:`file_hash`).

Opening a dataset (:func:`open_dataset`, :class:`SceneDataset`) verifies it against its manifest
and refuses with one line (:class:`DatasetError`) naming the file, and the sample where one is at
fault, on the first failure:

* the manifest: valid JSON, an object, a 64-digit hex ``content_hash``, well-formed ``splits``;
* the shard list: every listed shard present, no unlisted ``shard_*.npz`` in a split folder;
* the counts: each shard's samples as recorded, each split's total as recorded;
* the content hash, computed from the bytes read for loading (each shard file is read once, hashed,
  then parsed from memory). It covers every split, so opening one split also reads the other
  splits' shards, for the hash only. ``verify_hash=False`` (``--no-verify`` on the command line)
  skips the hash and reads only the opened split; every other check stays;
* the fields: those of the Scene contract and the labels, nothing else, with consistent shapes
  and dtypes (masks bool, Scene fields float, labels numbers);
* the labels: the fields of the manifest's ``labels`` (absent: ``["expert"]``) present, and no
  other decision label; a request for a label the dataset lacks (:func:`require_label`) is refused;
* the values: labels in range (``expert_alpha``, ``expert_lanes``, ``teacher_decision``,
  ``first_change_decision`` in {-1, 0, 1}, the last equal to decision_label of expert_lanes; ``episode_seed``,
  ``step`` integers >= 0), every float finite and within the bounds of :data:`FLOAT_BOUNDS`, the
  current lane present in every sample (Scene contract).

A format-1 manifest (written before ``shard_samples`` existed) is verified with what it has: the
shard list, each split's total count and the content hash; the per-shard counts are not checked.
Regenerating it with datagen (same arguments) adds them without changing the shards or the hash.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from lanechange.errors import DatasetError, SceneError
from lanechange.scene import Scene

LABEL_FIELDS = ("expert_controls", "expert_lanes", "expert_alpha", "episode_seed", "step")
# The decision labels a dataset may carry: name -> the shard field holding it (None: always present,
# the expert's). "first_change" is stored by datagen --teacher and computed from expert_lanes where not stored.
DECISION_LABELS = {"expert": "expert_alpha", "teacher": "teacher_decision", "first_change": "first_change_decision"}
OPTIONAL_LABEL_FIELDS = ("teacher_decision", "first_change_decision")
DERIVABLE_LABELS = ("expert", "first_change")  # available in every dataset
MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = 2
SHARD_NAME = re.compile(r"shard_[0-9]+\.npz")
HASH_CHUNK = 1 << 20  # bytes per read when a shard is hashed without being loaded


class Bound(NamedTuple):
    """The closed interval a float value must lie in, and what it measures (for messages)."""

    low: float
    high: float
    what: str


# Bounds of the float fields, per channel of the last axis (one entry: the whole field). They are
# far outside anything the testbed produces, and tight enough to catch garbage (1e30, a unit slip
# of a thousand):
# - positions (ego frame): scenes are local. Lanes span -20 .. 176 m ahead, the stop line enters
#   within 250 m, neighbours are the nearest vehicles within the traffic window (80 m behind, 220 m
#   ahead by default) and futures add 5 s at <= 40 m/s: under 0.6 km in datagen's data. 5 km leaves
#   room for wider windows.
# - speeds: highway-env clips every vehicle's speed to [-40, 40] m/s and lane limits are <= 40 m/s
#   (envs.config); 100 m/s.
# - headings: relative headings are wrapped to [-pi, pi]; a lane's heading in the ego frame is the
#   ego's heading off the road, small for a car driving along it; 2 pi.
# - sizes: highway-env vehicles are 5 x 2 m (0 for an absent neighbour); 30 m. Lane width: 4 m by
#   default; 50 m.
# - controls: the acceleration is recovered from speeds in [0, 40] m/s over DT = 0.1 s, so at most
#   400 m/s^2 by construction (the expert itself stays within a few m/s^2 but for emergency
#   braking); 500. The steering angle is an arctangent, clamped to 0.6 rad by datagen; pi / 2.
POSITION = Bound(-5000.0, 5000.0, "position, m")
HEADING = Bound(-2 * math.pi, 2 * math.pi, "heading, rad")
VELOCITY = Bound(-100.0, 100.0, "velocity, m/s")
SPEED = Bound(0.0, 100.0, "speed, m/s")
SIZE = Bound(0.0, 30.0, "size, m")
LANE_WIDTH = Bound(0.0, 50.0, "lane width, m")
ACCELERATION = Bound(-500.0, 500.0, "acceleration, m/s^2")
STEERING = Bound(-math.pi / 2, math.pi / 2, "steering angle, rad")
STATE_BOUNDS = (POSITION, POSITION, HEADING, VELOCITY, VELOCITY)  # (x, y, heading, vx, vy)
FLOAT_BOUNDS: dict[str, tuple[Bound, ...]] = {
    "ego_history": STATE_BOUNDS,
    "neighbor_history": STATE_BOUNDS,
    "ego_future": STATE_BOUNDS,
    "neighbor_future": STATE_BOUNDS,
    "ego_size": (SIZE,),
    "neighbor_size": (SIZE,),
    "lanes": (POSITION, POSITION, HEADING),
    "lane_speed_limit": (SPEED,),
    "lane_width": (LANE_WIDTH,),
    "stop_line": (POSITION, POSITION),
    "expert_controls": (ACCELERATION, STEERING),
}
BOOL_FIELDS = (
    "ego_history_mask",
    "neighbor_history_mask",
    "lane_mask",
    "stop_line_mask",
    "stop_line_lane_only",
    "signal_red",
    "ego_future_mask",
    "neighbor_future_mask",
)
CHOICE_LABELS = {
    "expert_alpha": (-1, 0, 1),
    "expert_lanes": (-1, 0, 1),
    "teacher_decision": (-1, 0, 1),
    "first_change_decision": (-1, 0, 1),
}
COUNT_LABELS = ("episode_seed", "step")  # integers >= 0
NON_SCENE_FIELDS = LABEL_FIELDS + OPTIONAL_LABEL_FIELDS
SHARD_FIELDS = frozenset(FLOAT_BOUNDS) | frozenset(BOOL_FIELDS) | frozenset(CHOICE_LABELS) | frozenset(COUNT_LABELS)


def decision_from_lanes(lanes: np.ndarray) -> np.ndarray:
    """(..., T) relative lanes in {-1, 0, 1} -> (...,) the expert's decision, by the planner's own
    definition of alpha* (lanechange.planner.decision_from_b) applied to the one-hot lanes."""
    from lanechange.planner import decision_from_b

    onehot = torch.nn.functional.one_hot(torch.as_tensor(np.asarray(lanes), dtype=torch.long) + 1, 3).double()
    return decision_from_b(onehot.reshape(-1, onehot.shape[-2], 3)).reshape(onehot.shape[:-2]).numpy()


def decision_label(lanes: np.ndarray | torch.Tensor) -> np.ndarray:
    """(..., T) relative lanes in {-1, 0, 1} -> (...,) int64: the direction of the first future lane
    other than the current one within the horizon, else 0 (keep). Unlike :func:`decision_from_lanes`
    (the lane held longest), a lane change planned in the second half of the horizon counts, and
    so does one that returns to the current lane before the horizon ends. Stored as
    ``first_change_decision`` by ``datagen --teacher``; :meth:`Batch.decision` computes it elsewhere."""
    a = np.asarray(lanes)
    moved = a != 0
    first = np.take_along_axis(a, moved.argmax(-1)[..., None], -1)[..., 0]
    return np.where(moved.any(-1), np.sign(first), 0).astype(np.int64)


def label_array(arrays: dict[str, np.ndarray], label: str) -> np.ndarray:
    """(S,) the decision label ``label`` of a dict of shard fields; ``first_change`` computed from
    ``expert_lanes`` where not stored. DatasetError where the arrays lack it."""
    if label not in DECISION_LABELS:
        raise DatasetError(f"unknown decision label {label!r} (known: {', '.join(DECISION_LABELS)})")
    field = DECISION_LABELS[label]
    if field in arrays:
        return arrays[field]
    if label == "first_change":
        return decision_label(arrays["expert_lanes"])
    raise DatasetError(
        f"these samples have no {label!r} decision labels ({field}); make them with `python -m lanechange.datagen --teacher`"
    )


@dataclass
class Batch:
    scene: Scene
    expert_controls: torch.Tensor  # (B, T, 2)
    expert_lanes: torch.Tensor  # (B, T) long
    expert_alpha: torch.Tensor  # (B,) long in {-1, 0, 1}
    episode_seed: torch.Tensor
    step: torch.Tensor
    teacher_decision: torch.Tensor | None = None  # (B,) long, where the dataset has it
    first_change_decision: torch.Tensor | None = None  # (B,) long, where the dataset stores it

    def to(self, device: torch.device) -> "Batch":
        """This batch on ``device`` (itself where it is there already)."""
        if self.expert_alpha.device == torch.device(device):
            return self
        moved = [t.to(device) for t in (self.expert_controls, self.expert_lanes, self.expert_alpha, self.episode_seed, self.step)]
        optional = [None if t is None else t.to(device) for t in (self.teacher_decision, self.first_change_decision)]
        return Batch(self.scene.to(device), *moved, *optional)

    def decision(self, label: str) -> torch.Tensor:
        """(B,) long in {-1, 0, 1}: the decision label ``label`` (a key of :data:`DECISION_LABELS`);
        ``first_change`` is computed from ``expert_lanes`` where the dataset does not store it."""
        if label == "expert":
            return self.expert_alpha
        if label == "first_change":
            if self.first_change_decision is not None:
                return self.first_change_decision
            return torch.from_numpy(decision_label(self.expert_lanes.cpu().numpy())).to(self.expert_alpha.device)
        if label == "teacher" and self.teacher_decision is not None:
            return self.teacher_decision
        raise DatasetError(f"this batch has no {label!r} decision label (labels: {', '.join(DECISION_LABELS)})")


# ---------------------------------------------------------------------- writing
def write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write atomically: a temporary file, then rename."""
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def shard_files(folder: Path) -> list[Path]:
    """The shard files of a split folder, by name (none if the folder does not exist)."""
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob("shard_*.npz") if not p.name.endswith(".tmp.npz"))


def split_record(folder: Path, counts: dict[str, int]) -> dict:
    """The manifest's entry of one split folder: its shards, their sample counts and the total.
    ``counts`` maps shard names to sample counts; a shard it lacks is read to count it."""
    shards = shard_files(folder)
    per_shard = {p.name: counts[p.name] if p.name in counts else len(read_shard(p)["expert_alpha"]) for p in shards}
    return {"shards": [p.name for p in shards], "shard_samples": per_shard, "samples": sum(per_shard.values())}


def _hash_bytes(h, path: Path, data: bytes) -> None:
    """One shard's part of the content hash, from its bytes: its file name, then the bytes."""
    h.update(path.name.encode())
    h.update(data)


def _hash_file(h, path: Path) -> None:
    """One shard's part of the content hash, read from its file in chunks."""
    h.update(path.name.encode())
    with path.open("rb") as f:
        while chunk := f.read(HASH_CHUNK):
            h.update(chunk)


def file_hash(paths: list[Path]) -> str:
    """The content hash of these shard files (see the module docstring)."""
    h = hashlib.sha256()
    for p in sorted(paths):
        _hash_file(h, p)
    return h.hexdigest()


# ---------------------------------------------------------------------- reading
def _parse_shard(data: bytes | Path, path: Path) -> dict[str, np.ndarray]:
    """The arrays of one shard file (given as bytes or as its path); DatasetError naming it."""
    source = io.BytesIO(data) if isinstance(data, bytes) else data
    try:
        z = np.load(source, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError("not an npz archive")
        with z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise DatasetError(f"corrupt or truncated shard {path}: {exc}") from None
    missing = [k for k in LABEL_FIELDS + ("ego_history", "ego_future") if k not in arrays]
    if missing:
        raise DatasetError(f"shard {path} lacks fields {missing}")
    return arrays


def read_shard(path: Path) -> dict[str, np.ndarray]:
    """Load one shard; a corrupt or truncated file raises DatasetError naming it."""
    return _parse_shard(Path(path), Path(path))


def load_manifest(root: Path) -> dict:
    """The manifest of a dataset folder, checked for what verification needs (see the module docstring)."""
    root = Path(root)
    path = root / MANIFEST_NAME
    if not path.exists():
        raise DatasetError(f"no manifest.json in {root}; create the dataset with `python -m lanechange.datagen --out {root}`")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(
            f"{path} is not valid JSON ({exc.msg} at line {exc.lineno}); regenerate it with `python -m lanechange.datagen`"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path} cannot be read: {exc}") from None
    if not isinstance(manifest, dict):
        raise DatasetError(
            f"{path} holds a JSON {type(manifest).__name__}, not an object; regenerate it with `python -m lanechange.datagen`"
        )
    content_hash = manifest.get("content_hash")
    if not isinstance(content_hash, str) or not re.fullmatch(r"[0-9a-f]{64}", content_hash):
        raise DatasetError(f"{path} has no content_hash (64 hex digits); regenerate it with `python -m lanechange.datagen`")
    labels = manifest.get("labels", ["expert"])
    if not isinstance(labels, list) or not all(isinstance(x, str) for x in labels):
        raise DatasetError(f"{path}: labels must be a list of label names; regenerate it with `python -m lanechange.datagen`")
    splits = manifest.get("splits")
    if not isinstance(splits, dict) or not splits:
        raise DatasetError(f"{path} has no splits; regenerate it with `python -m lanechange.datagen`")
    for name, entry in splits.items():
        _check_split_entry(path, name, entry)
    return manifest


def _check_split_entry(path: Path, name: str, entry) -> None:
    """A split's entry of the manifest: shard names, a total and (format 2) per-shard counts."""

    def count(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    where = f"{path}: splits.{name}"
    if not isinstance(entry, dict) or not isinstance(entry.get("shards"), list) or not count(entry.get("samples")):
        raise DatasetError(f"{where} needs a 'shards' list and a 'samples' count; regenerate it with `python -m lanechange.datagen`")
    if not re.fullmatch(r"[A-Za-z0-9_-]+", name):
        raise DatasetError(f"{where}: a split name must be a plain folder name")
    for shard in entry["shards"]:
        if not isinstance(shard, str) or not SHARD_NAME.fullmatch(shard):
            raise DatasetError(f"{where}.shards lists {shard!r}, not a shard file name (shard_N.npz)")
    if len(set(entry["shards"])) != len(entry["shards"]):
        raise DatasetError(f"{where}.shards lists a shard twice")
    per_shard = entry.get("shard_samples")
    if per_shard is not None:
        if not isinstance(per_shard, dict) or set(per_shard) != set(entry["shards"]) or not all(count(v) for v in per_shard.values()):
            raise DatasetError(f"{where}.shard_samples must map each listed shard to its sample count")
        if sum(per_shard.values()) != entry["samples"]:
            raise DatasetError(f"{where}: shard_samples add up to {sum(per_shard.values())}, not to samples = {entry['samples']}")


def _listed_shards(root: Path, manifest: dict, split: str) -> list[Path]:
    """The shards the manifest lists for a split, after checking that the folder holds exactly them."""
    folder = root / split
    if split not in manifest["splits"]:
        raise DatasetError(f"{root / MANIFEST_NAME} has no split '{split}' (it has {', '.join(manifest['splits'])})")
    listed = [folder / name for name in manifest["splits"][split]["shards"]]
    present = shard_files(folder)
    missing = [p for p in listed if not p.is_file()]
    if missing:
        raise DatasetError(f"shard {missing[0]} is listed in {root / MANIFEST_NAME} but missing; regenerate the dataset with datagen")
    unknown = sorted(set(present) - set(listed))
    if unknown:
        raise DatasetError(f"shard {unknown[0]} is not listed in {root / MANIFEST_NAME}; remove it or regenerate the dataset with datagen")
    return sorted(listed)


def _first_bad_sample(bad: np.ndarray) -> int:
    """The index of the first sample (leading axis) with a True anywhere in ``bad``."""
    return int(np.flatnonzero(bad.reshape(len(bad), -1).any(axis=1))[0])


def _check_floats(path: Path, name: str, a: np.ndarray) -> None:
    """Every value of a float field finite and within its bounds (per channel of the last axis)."""
    bounds = FLOAT_BOUNDS[name]
    if len(bounds) > 1 and (a.ndim < 2 or a.shape[-1] != len(bounds)):
        raise DatasetError(f"shard {path}: {name} has shape {a.shape}, expected {len(bounds)} channels in the last axis")
    low = np.array([b.low for b in bounds], dtype=a.dtype)
    high = np.array([b.high for b in bounds], dtype=a.dtype)
    inside = (a >= low) & (a <= high)  # False for NaN
    if inside.all():
        return
    i = _first_bad_sample(~inside)
    where = tuple(np.argwhere(~inside[i])[0])
    bound = bounds[where[-1]] if len(bounds) > 1 else bounds[0]
    value = float(a[i][where])
    if math.isnan(value):
        problem = "holds NaN"
    elif math.isinf(value):
        problem = f"holds {value}"
    else:
        problem = f"holds {value:.6g}, outside [{bound.low:.6g}, {bound.high:.6g}]"
    raise DatasetError(f"shard {path}, sample {i}: {name} {problem} ({bound.what})")


def _check_labels(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """The decision labels in their sets, the seeds and steps integers >= 0."""
    for name, choices in CHOICE_LABELS.items():
        if name not in arrays:
            continue
        a = arrays[name]
        bad = ~np.isin(a, choices)  # False for NaN
        if bad.any():
            i = _first_bad_sample(bad)
            value = np.asarray(a[i])[np.asarray(bad[i])].flat[0]
            raise DatasetError(f"shard {path}, sample {i}: {name} is {value}, expected one of {', '.join(map(str, choices))}")
    for name in COUNT_LABELS:
        a = arrays[name]
        bad = ~(np.isfinite(a) & (a >= 0) & (a == np.floor(a))) if a.dtype.kind == "f" else a < 0
        if bad.any():
            i = _first_bad_sample(bad)
            raise DatasetError(f"shard {path}, sample {i}: {name} is {a[i]}, expected an integer >= 0")


def _check_shard(path: Path, arrays: dict[str, np.ndarray], expected: int | None) -> None:
    """Fields, dtypes, shapes, the recorded count and every value of one shard."""
    unknown = sorted(set(arrays) - SHARD_FIELDS)
    if unknown:
        raise DatasetError(f"shard {path} has unknown fields {unknown}")
    n = len(arrays["expert_alpha"]) if arrays["expert_alpha"].ndim else -1
    for name, a in arrays.items():
        kind = a.dtype.kind
        if (name in BOOL_FIELDS and kind != "b") or (name in FLOAT_BOUNDS and kind != "f") or kind not in "biuf":
            raise DatasetError(f"shard {path}: {name} has dtype {a.dtype}")
        if a.ndim == 0 or len(a) != n:
            raise DatasetError(f"shard {path}: {name} has shape {a.shape}, but expert_alpha holds {n} samples")
    if expected is not None and n != expected:
        raise DatasetError(f"shard {path} holds {n} samples, but the manifest records {expected}")
    future = arrays["ego_future"]
    t = future.shape[1] if future.ndim == 3 else -1
    label_shapes = {"expert_controls": (n, t, 2), "expert_lanes": (n, t), "expert_alpha": (n,), "episode_seed": (n,), "step": (n,)}
    label_shapes.update({name: (n,) for name in OPTIONAL_LABEL_FIELDS if name in arrays})
    for name, shape in label_shapes.items():
        if arrays[name].shape != shape:
            raise DatasetError(f"shard {path}: {name} has shape {arrays[name].shape}, expected {shape}")
    if n == 0:
        return
    for name in FLOAT_BOUNDS:
        if name in arrays:
            _check_floats(path, name, arrays[name])
    _check_labels(path, arrays)
    if "first_change_decision" in arrays:
        bad = arrays["first_change_decision"] != decision_label(arrays["expert_lanes"])
        if bad.any():
            i = _first_bad_sample(bad)
            raise DatasetError(
                f"shard {path}, sample {i}: first_change_decision is {arrays['first_change_decision'][i]}, "
                f"but the first lane change of expert_lanes is {decision_label(arrays['expert_lanes'][i])}"
            )
    try:
        Scene.from_numpy({k: a[:1] for k, a in arrays.items() if k not in NON_SCENE_FIELDS})  # shapes, dtypes, fields
    except SceneError as exc:
        raise DatasetError(f"shard {path} does not match the Scene contract: {exc}") from None
    no_lane = ~arrays["lane_mask"][:, 1]
    if no_lane.any():
        raise DatasetError(f"shard {path}, sample {_first_bad_sample(no_lane)}: lane_mask has no current lane (slot 1)")


def dataset_labels(manifest: dict) -> list[str]:
    """The decision labels a dataset stores, as its manifest lists them (absent: the expert's only)."""
    return list(manifest.get("labels", ["expert"]))


def available_labels(manifest: dict) -> list[str]:
    """The decision labels a dataset can give: those it stores, and those computed from the expert's lanes."""
    return [name for name in DECISION_LABELS if name in dataset_labels(manifest) or name in DERIVABLE_LABELS]


def require_label(manifest: dict, label: str, root: Path) -> None:
    """Refuse, in one line naming the dataset, a decision label it does not have."""
    if label not in DECISION_LABELS:
        raise DatasetError(f"unknown decision label {label!r} (known: {', '.join(DECISION_LABELS)})")
    if label not in available_labels(manifest):
        raise DatasetError(
            f"dataset {root} has no {label!r} decision labels (it has {', '.join(available_labels(manifest))}); "
            f"make one with `python -m lanechange.datagen --teacher`"
        )


def _check_label_fields(path: Path, arrays: dict[str, np.ndarray], manifest_path: Path, labels: list[str]) -> None:
    """A shard holding exactly the optional label fields its manifest's ``labels`` lists."""
    wanted = {DECISION_LABELS[name] for name in labels if name in DECISION_LABELS} & set(OPTIONAL_LABEL_FIELDS)
    unknown = [name for name in labels if name not in DECISION_LABELS]
    if unknown or "expert" not in labels:
        raise DatasetError(f"{manifest_path}: labels {labels} must list 'expert' and only {', '.join(DECISION_LABELS)}")
    present = set(OPTIONAL_LABEL_FIELDS) & set(arrays)
    if present != wanted:
        missing, extra = sorted(wanted - present), sorted(present - wanted)
        problem = f"lacks {missing}" if missing else f"has {extra}, which"
        raise DatasetError(f"shard {path} {problem} the labels of {manifest_path} ({labels}) {'list' if missing else 'do not list'}")


def _check_like(path: Path, arrays: dict[str, np.ndarray], first_path: Path, first: dict[str, np.ndarray]) -> None:
    """A shard with the fields and per-sample shapes of the split's first shard (so they concatenate)."""
    if set(arrays) != set(first):
        raise DatasetError(f"shard {path} has fields {sorted(set(arrays) ^ set(first))} that differ from {first_path.name}")
    for k, a in arrays.items():
        if a.shape[1:] != first[k].shape[1:]:
            raise DatasetError(f"shard {path}: {k} has shape {a.shape}, but {first_path.name} has {first[k].shape}")


def _load(root: Path, splits: tuple[str, ...], verify_hash: bool) -> tuple[dict, dict[str, tuple[dict[str, np.ndarray], list[Path]]]]:
    """The manifest and the verified (arrays, shard paths) of each split (see the module docstring)."""
    manifest = load_manifest(root)
    for split in splits:
        if not (root / split).is_dir():
            raise DatasetError(f"dataset folder {root / split} does not exist; create it with `python -m lanechange.datagen`")
    hashed = list(manifest["splits"]) if verify_hash else []  # the content hash covers every split
    listed = {s: _listed_shards(root, manifest, s) for s in dict.fromkeys([*splits, *hashed])}
    for split in splits:
        if not listed[split]:
            raise DatasetError(f"dataset folder {root / split} holds no shards")
    h = hashlib.sha256()
    parts: dict[str, list[tuple[Path, dict[str, np.ndarray]]]] = {s: [] for s in splits}
    for path, split in sorted((p, s) for s, paths in listed.items() for p in paths):  # the order of file_hash
        if split not in parts:
            _hash_file(h, path)  # another split's shard: hashed, not loaded
            continue
        data = path.read_bytes()
        if verify_hash:
            _hash_bytes(h, path, data)
        arrays = _parse_shard(data, path)
        _check_shard(path, arrays, (manifest["splits"][split].get("shard_samples") or {}).get(path.name))
        _check_label_fields(path, arrays, root / MANIFEST_NAME, dataset_labels(manifest))
        if parts[split]:
            _check_like(path, arrays, *parts[split][0])
        parts[split].append((path, arrays))
    if verify_hash and h.hexdigest() != manifest["content_hash"]:
        raise DatasetError(
            f"{root / MANIFEST_NAME}: content_hash {manifest['content_hash'][:12]}... does not match the shards "
            f"({h.hexdigest()[:12]}...): the data or the manifest changed after datagen wrote them; regenerate the dataset, "
            "or pass --no-verify to skip this check"
        )
    loaded = {}
    for split, shard_arrays in parts.items():
        total, recorded = sum(len(a["expert_alpha"]) for _, a in shard_arrays), manifest["splits"][split]["samples"]
        if total != recorded:
            raise DatasetError(f"dataset folder {root / split} holds {total} samples, but {root / MANIFEST_NAME} records {recorded}")
        if total == 0:
            raise DatasetError(f"dataset folder {root / split} holds no samples")
        keys = shard_arrays[0][1].keys()
        loaded[split] = ({k: np.concatenate([a[k] for _, a in shard_arrays]) for k in keys}, [p for p, _ in shard_arrays])
    return manifest, loaded


def open_dataset(root: str | Path, splits: tuple[str, ...] = ("train", "val"), verify_hash: bool = True) -> list["SceneDataset"]:
    """The verified SceneDatasets of ``splits`` of the dataset folder ``root``, in that order.

    Each shard file is read once; with ``verify_hash`` its bytes feed the content hash as they are
    read for loading, and the shards of the other splits are read for the hash only.
    """
    root = Path(root)
    manifest, loaded = _load(root, tuple(splits), verify_hash)
    out = []
    for split in splits:
        data = SceneDataset.__new__(SceneDataset)
        data._set(root / split, *loaded[split], manifest, verify_hash)
        out.append(data)
    return out


class SceneDataset:
    """All samples of one split folder (e.g. data/synth/train), in memory, verified against the
    manifest beside it (see the module docstring; ``verify_hash=False`` skips the content hash)."""

    def __init__(self, folder: str | Path, verify_hash: bool = True) -> None:
        folder = Path(folder)
        if not folder.is_dir():
            raise DatasetError(f"dataset folder {folder} does not exist; create it with `python -m lanechange.datagen`")
        manifest, loaded = _load(folder.parent, (folder.name,), verify_hash)
        self._set(folder, *loaded[folder.name], manifest, verify_hash)

    def _set(self, folder: Path, arrays: dict[str, np.ndarray], shards: list[Path], manifest: dict, hash_verified: bool) -> None:
        self.folder, self.arrays, self.shards, self.manifest = folder, arrays, shards, manifest
        self.hash_verified = hash_verified  # whether the manifest's content hash was checked against the shards

    def __len__(self) -> int:
        return len(self.arrays["expert_alpha"])

    @property
    def content_hash(self) -> str:
        """The manifest's content hash (checked against the shards when ``hash_verified``)."""
        return self.manifest["content_hash"]

    def batch(self, index: np.ndarray) -> Batch:
        return batch_from_arrays({k: a[index] for k, a in self.arrays.items()})

    def batches(self, batch_size: int, shuffle: bool = False, seed: int = 0, drop_last: bool = False, rank: int = 0, world_size: int = 1):
        """Batches of ``batch_size`` samples (in a seeded random order with ``shuffle``; the incomplete
        last one dropped with ``drop_last``). With ``world_size`` > 1, rank ``rank``'s part of each
        of those global batches (lanechange.distributed.split_range): every rank sees the same
        global batches, each its own contiguous slice of ``batch_size / world_size`` samples."""
        from lanechange.distributed import split_range

        order = np.random.default_rng(seed).permutation(len(self)) if shuffle else np.arange(len(self))
        for i in range(0, len(order), batch_size):
            idx = order[i : i + batch_size]
            if drop_last and len(idx) < batch_size:
                break
            if world_size > 1:
                start, stop = split_range(len(idx), world_size, rank)
                idx = idx[start:stop]
            yield self.batch(idx)


def batch_from_arrays(arrays: dict[str, np.ndarray]) -> Batch:
    """The Batch of a dict of shard fields with a leading sample axis."""
    scene = Scene.from_numpy({k: a for k, a in arrays.items() if k not in NON_SCENE_FIELDS})
    t = {k: torch.from_numpy(arrays[k]) for k in LABEL_FIELDS}
    optional = [torch.from_numpy(arrays[k]).long() if k in arrays else None for k in OPTIONAL_LABEL_FIELDS]
    return Batch(
        scene, t["expert_controls"].float(), t["expert_lanes"].long(), t["expert_alpha"].long(), t["episode_seed"], t["step"], *optional
    )

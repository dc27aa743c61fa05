"""The synthetic dataset on disk: npz shards (no pickle) of Scenes with labels, and a manifest.

Layout of a dataset folder (written by ``python -m lanechange.datagen``)::

    manifest.json           counts, seeds, config, project version, content hash
    train/shard_XXXXXXX.npz  whole episodes only; an episode is in train or in val, never both
    val/shard_XXXXXXX.npz

Each shard holds the Scene tensor fields with a leading sample axis (see lanechange.scene.Scene,
futures included) plus the labels:
    expert_controls (S, T, 2)  the expert's (a, delta), recovered through lanechange.dynamics
    expert_lanes    (S, T)     the expert's lane relative to now at each future step, in {-1, 0, 1}
    expert_alpha    (S,)       the expert's decision, defined as the planner defines alpha*
                               (lanechange.planner.decision_from_b of the one-hot lanes)
    episode_seed (S,), step (S,)
No simulator is imported here: the same reader serves any dataset written in this format.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lanechange.errors import DatasetError, SceneError
from lanechange.scene import Scene

LABEL_FIELDS = ("expert_controls", "expert_lanes", "expert_alpha", "episode_seed", "step")




def decision_from_lanes(lanes: np.ndarray) -> np.ndarray:
    """(..., T) relative lanes in {-1, 0, 1} -> (...,) the expert's decision, by the planner's own
    definition of alpha* (lanechange.planner.decision_from_b) applied to the one-hot lanes."""
    from lanechange.planner import decision_from_b

    onehot = torch.nn.functional.one_hot(torch.as_tensor(np.asarray(lanes), dtype=torch.long) + 1, 3).double()
    return decision_from_b(onehot.reshape(-1, onehot.shape[-2], 3)).reshape(onehot.shape[:-2]).numpy()


@dataclass
class Batch:
    scene: Scene
    expert_controls: torch.Tensor  # (B, T, 2)
    expert_lanes: torch.Tensor  # (B, T) long
    expert_alpha: torch.Tensor  # (B,) long in {-1, 0, 1}
    episode_seed: torch.Tensor
    step: torch.Tensor


def write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write atomically: a temporary file, then rename."""
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def read_shard(path: Path) -> dict[str, np.ndarray]:
    """Load one shard; a corrupt or truncated file raises DatasetError naming it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise DatasetError(f"corrupt or truncated shard {path}: {exc}") from None
    missing = [k for k in LABEL_FIELDS + ("ego_history", "ego_future") if k not in arrays]
    if missing:
        raise DatasetError(f"shard {path} lacks fields {missing}")
    return arrays


def file_hash(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def load_manifest(root: Path) -> dict:
    path = Path(root) / "manifest.json"
    if not path.exists():
        raise DatasetError(f"no manifest.json in {root}; create the dataset with `python -m lanechange.datagen --out {root}`")
    return json.loads(path.read_text())


class SceneDataset:
    """All samples of one split folder (e.g. data/synth/train), in memory."""

    def __init__(self, folder: str | Path) -> None:
        folder = Path(folder)
        if not folder.is_dir():
            raise DatasetError(f"dataset folder {folder} does not exist; create it with `python -m lanechange.datagen`")
        shards = sorted(folder.glob("shard_*.npz"))
        shards = [s for s in shards if not s.name.endswith(".tmp.npz")]
        if not shards:
            raise DatasetError(f"dataset folder {folder} holds no shards")
        parts = [read_shard(s) for s in shards]
        keys = set(parts[0])
        for s, p in zip(shards, parts, strict=True):
            if set(p) != keys:
                raise DatasetError(f"shard {s} has fields {sorted(set(p) ^ keys)} that differ from {shards[0].name}")
        self.arrays = {k: np.concatenate([p[k] for p in parts]) for k in keys}
        self.folder = folder
        self.shards = shards
        if len(self) == 0:
            raise DatasetError(f"dataset folder {folder} holds no samples")
        manifest_path = folder.parent / "manifest.json"
        self.manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
        try:
            self.batch(np.arange(min(2, len(self))))
        except SceneError as exc:
            raise DatasetError(f"dataset {folder} does not match the Scene contract: {exc}") from None

    def __len__(self) -> int:
        return len(self.arrays["expert_alpha"])

    @property
    def content_hash(self) -> str:
        return self.manifest.get("content_hash", file_hash(self.shards))

    def batch(self, index: np.ndarray) -> Batch:
        scene_keys = [k for k in self.arrays if k not in LABEL_FIELDS]
        scene = Scene.from_numpy({k: self.arrays[k][index] for k in scene_keys})
        t = {k: torch.from_numpy(self.arrays[k][index]) for k in LABEL_FIELDS}
        return Batch(scene, t["expert_controls"].float(), t["expert_lanes"].long(), t["expert_alpha"].long(), t["episode_seed"], t["step"])

    def batches(self, batch_size: int, shuffle: bool = False, seed: int = 0, drop_last: bool = False):
        order = np.random.default_rng(seed).permutation(len(self)) if shuffle else np.arange(len(self))
        for i in range(0, len(order), batch_size):
            idx = order[i : i + batch_size]
            if drop_last and len(idx) < batch_size:
                break
            yield self.batch(idx)

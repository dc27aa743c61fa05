import json
import shlex
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_runs import TINY_DATAGEN_ARGS as ARGS

import lanechange
from lanechange import datagen, dynamics
from lanechange.cli import UsageError
from lanechange.data import DatasetError, SceneDataset, decision_from_lanes, file_hash, read_shard, shard_files, write_shard


@pytest.fixture
def dataset(tiny_dataset):
    return tiny_dataset


def test_manifest_splits_by_episode_seed(dataset):
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert manifest["splits"]["train"]["episode_seeds"] == [50, 51] and manifest["splits"]["val"]["episode_seeds"] == [52, 53]
    train, val = SceneDataset(dataset / "train"), SceneDataset(dataset / "val")
    assert set(train.arrays["episode_seed"]) == {50, 51} and set(val.arrays["episode_seed"]) == {52, 53}
    assert manifest["samples"] == len(train) + len(val) > 0
    assert manifest["content_hash"] == file_hash(shard_files(dataset / "train") + shard_files(dataset / "val"))
    assert manifest["lanechange_version"] == lanechange.__version__
    assert shlex.split(manifest["command"]) == ["python", "-m", "lanechange.datagen", *ARGS, "--out", str(dataset)]


def test_samples_follow_the_scene_contract_and_labels_are_consistent(dataset):
    data = SceneDataset(dataset / "train")
    batch = data.batch(np.arange(len(data)))
    scene = batch.scene
    assert scene.has_future and scene.ego_future.shape[1:] == (50, 5)
    assert torch.allclose(scene.ego_history[:, -1, :3], torch.zeros(3), atol=1e-4)
    traj = dynamics.rollout(scene.ego_state, batch.expert_controls)
    err = torch.linalg.vector_norm(traj[..., :2] - scene.ego_future[..., :2], dim=-1)
    assert err.mean() < 0.3  # the recovered controls reproduce the expert through the shared model
    # each decision label is the planner's alpha* of the expert's lanes (the ranges are checked on opening)
    assert np.array_equal(batch.expert_alpha.numpy(), decision_from_lanes(batch.expert_lanes.numpy()))
    # neighbour futures start where their histories end (the same vehicles, tracked)
    present = scene.neighbor_future_mask[:, :, 0] & scene.neighbor_mask
    jump = torch.linalg.vector_norm(scene.neighbor_future[:, :, 0, :2] - scene.neighbor_history[:, :, -1, :2], dim=-1)[present]
    assert len(jump) and jump.max() < 5.0


def test_interrupted_run_continues_from_completed_shards(dataset, tmp_path, capsys):
    out = tmp_path / "again"
    assert datagen.main([*ARGS, "--out", str(out)]) == 0
    first = json.loads((out / "manifest.json").read_text())["content_hash"]
    victim = sorted((out / "train").glob("shard_*.npz"))[0]
    victim.write_bytes(victim.read_bytes()[:100])  # as if killed while writing
    assert datagen.main([*ARGS, "--out", str(out)]) == 0
    assert "resuming: 1 of 2 shards already complete" in capsys.readouterr().err
    again = json.loads((out / "manifest.json").read_text())
    assert again["content_hash"] == first
    counts = {p.name: len(read_shard(p)["expert_alpha"]) for p in sorted((out / "train").glob("shard_*.npz"))}
    assert again["splits"]["train"]["shard_samples"] == counts and sum(counts.values()) == again["splits"]["train"]["samples"]
    with pytest.raises(UsageError, match="made with other arguments"):
        datagen.main([*ARGS[:-2], "--out", str(out)])


def test_a_shard_written_before_the_lane_end_field_is_made_again_on_resume(tmp_path, capsys):
    out = tmp_path / "old"
    assert datagen.main([*ARGS, "--out", str(out)]) == 0
    first = json.loads((out / "manifest.json").read_text())["content_hash"]
    old = sorted((out / "val").glob("shard_*.npz"))[0]
    arrays = read_shard(old)
    del arrays["stop_line_lane_only"]
    write_shard(old, arrays)  # a complete shard without the field
    assert datagen.main([*ARGS, "--out", str(out)]) == 0
    assert "resuming: 1 of 2 shards already complete" in capsys.readouterr().err
    assert json.loads((out / "manifest.json").read_text())["content_hash"] == first
    assert "stop_line_lane_only" in read_shard(old)


def test_corrupt_shard_and_empty_folder_give_errors_naming_the_file(tmp_path, dataset):
    bad = tmp_path / "train"
    bad.mkdir()
    shard = bad / "shard_0000000.npz"
    shard.write_bytes(b"not a zip file at all")
    with pytest.raises(DatasetError, match="shard_0000000.npz"):
        read_shard(shard)
    copy = Path(shutil.copytree(dataset, tmp_path / "copy"))
    victim = copy / "train" / "shard_0000050.npz"
    victim.write_bytes(b"not a zip file at all")
    for verify in (True, False):
        with pytest.raises(DatasetError, match=r"corrupt or truncated shard \S*copy/train/shard_0000050.npz"):
            SceneDataset(copy / "train", verify_hash=verify)
    victim.unlink()
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["splits"]["train"].update(shards=[], shard_samples={}, samples=0)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="holds no shards"):
        SceneDataset(copy / "train", verify_hash=False)
    with pytest.raises(DatasetError, match="does not exist"):
        SceneDataset(tmp_path / "missing")

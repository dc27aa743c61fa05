"""Opening a dataset verifies it against its manifest: shard list, counts, content hash, fields and
values; each failure is one line naming the file (and the sample)."""

import json
import re
import shutil
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
from cli_checks import refusal
from tiny_runs import QUICK_TRAIN_ARGS as QUICK

from lanechange import evaluate, train
from lanechange.bench.dataset import write_synthetic_dataset
from lanechange.data import DatasetError, SceneDataset, file_hash, open_dataset, read_shard, shard_files, split_record, write_shard

TRAIN_SHARD = "train/shard_0000050.npz"


def manifest_of(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def write_manifest(root: Path, manifest: dict) -> None:
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1))


def reseal(root: Path, counts: bool = True) -> None:
    """Rewrite the manifest's content hash (and, with ``counts``, its shard lists and counts) from the
    files, so that a test's change to the shards leaves only the defect it is about."""
    manifest = manifest_of(root)
    if counts:
        for split in manifest["splits"]:
            manifest["splits"][split].update(split_record(root / split, {}))
    manifest["content_hash"] = file_hash([p for split in manifest["splits"] for p in shard_files(root / split)])
    write_manifest(root, manifest)


def edit_shard(root: Path, name: str, change) -> None:
    """Apply ``change(arrays)`` to one shard (rewritten with the project's writer), then reseal."""
    arrays = read_shard(root / name)
    change(arrays)
    write_shard(root / name, arrays)
    reseal(root)


@pytest.fixture
def data(tiny_dataset, tmp_path) -> Path:
    """A private copy of the tiny datagen dataset (train: one shard of seeds 50-51; val: 52-53)."""
    return Path(shutil.copytree(tiny_dataset, tmp_path / "synth"))


@pytest.fixture
def two_shards(data) -> Path:
    """The copy with its train shard cut into two shards, the manifest resealed."""
    arrays = read_shard(data / TRAIN_SHARD)
    half = len(arrays["expert_alpha"]) // 2
    write_shard(data / TRAIN_SHARD, {k: v[:half] for k, v in arrays.items()})
    write_shard(data / "train/shard_0000051.npz", {k: v[half:] for k, v in arrays.items()})
    reseal(data)
    return data


def train_refusal(root: Path, tmp_path: Path, *extra: str) -> str:
    """The one line with which training on ``root`` is refused; nothing is written to its --out."""
    out = tmp_path / "run"
    line = refusal(train.main, [*QUICK, "--epochs", "1", "--pretrain-epochs", "0", "--data", str(root), "--out", str(out), *extra])
    assert not out.exists()
    return line


# ---------------------------------------------------------------------- a valid dataset
def test_a_datagen_dataset_opens_with_its_samples_unchanged_and_records_per_shard_counts(data):
    manifest = manifest_of(data)
    assert manifest["format"] == 2
    train_data, val_data = open_dataset(data)
    for split, opened in (("train", train_data), ("val", val_data)):
        entry = manifest["splits"][split]
        assert entry["shard_samples"] == {p.name: len(read_shard(p)["expert_alpha"]) for p in shard_files(data / split)}
        assert entry["samples"] == len(opened) == sum(entry["shard_samples"].values())
        with np.load(data / split / entry["shards"][0], allow_pickle=False) as z:
            assert set(z.files) == set(opened.arrays)
            for k in z.files:
                assert opened.arrays[k].dtype == z[k].dtype and np.array_equal(opened.arrays[k], z[k]), k
        assert opened.hash_verified and opened.content_hash == manifest["content_hash"]
    alone = SceneDataset(data / "val", verify_hash=False)
    assert not alone.hash_verified and all(np.array_equal(alone.arrays[k], val_data.arrays[k]) for k in alone.arrays)
    assert manifest["content_hash"] == file_hash(shard_files(data / "train") + shard_files(data / "val"))


def test_a_manifest_without_per_shard_counts_is_verified_with_what_it_has(two_shards):
    manifest = manifest_of(two_shards)
    for entry in manifest["splits"].values():
        del entry["shard_samples"]
    manifest["format"] = 1
    write_manifest(two_shards, manifest)
    train_data, _ = open_dataset(two_shards)
    assert len(train_data) == manifest["splits"]["train"]["samples"]
    manifest["splits"]["train"]["samples"] += 1  # the split's total is still checked
    write_manifest(two_shards, manifest)
    with pytest.raises(DatasetError, match=r"synth/train holds 14 samples, but .*manifest.json records 15"):
        open_dataset(two_shards)


def test_the_benchmarks_synthetic_dataset_passes_every_check(tmp_path):
    made = write_synthetic_dataset(tmp_path / "bench", size_mb=0.5)
    train_data, val_data = open_dataset(tmp_path / "bench")
    assert len(train_data) + len(val_data) == made["samples"] and made["shards"] >= 2


# ---------------------------------------------------------------------- the manifest and the shard list
def test_a_forged_content_hash_is_refused_naming_the_manifest(data, tmp_path):
    manifest = manifest_of(data)
    manifest["content_hash"] = "0" * 64
    write_manifest(data, manifest)
    line = train_refusal(data, tmp_path)
    assert re.search(r"synth/manifest.json: content_hash 000000000000\.\.\. does not match the shards", line), line
    with pytest.raises(DatasetError, match="content_hash 000000000000"):
        SceneDataset(data / "val")  # the hash covers every split, so opening one checks it too


def test_a_changed_shard_fails_the_content_hash(data, tmp_path):
    arrays = read_shard(data / TRAIN_SHARD)
    arrays["step"] = arrays["step"] + 1  # still valid values: only the hash can tell
    write_shard(data / TRAIN_SHARD, arrays)
    assert "does not match the shards" in train_refusal(data, tmp_path)


def test_a_deleted_shard_is_refused_naming_it(two_shards, tmp_path):
    (two_shards / "train/shard_0000051.npz").unlink()
    line = train_refusal(two_shards, tmp_path)
    assert re.search(r"shard \S*synth/train/shard_0000051.npz is listed in \S*manifest.json but missing", line), line
    with pytest.raises(DatasetError, match="shard_0000051.npz is listed"):
        open_dataset(two_shards, verify_hash=False)


def test_an_unknown_shard_is_refused_naming_it(data, tmp_path):
    shutil.copy(data / TRAIN_SHARD, data / "train/shard_0000099.npz")
    line = train_refusal(data, tmp_path)
    assert re.search(r"shard \S*synth/train/shard_0000099.npz is not listed in \S*manifest.json", line), line


def test_a_shard_whose_count_differs_from_the_manifest_is_refused(two_shards, tmp_path):
    arrays = read_shard(two_shards / TRAIN_SHARD)
    write_shard(two_shards / TRAIN_SHARD, {k: v[:-1] for k, v in arrays.items()})  # one sample fewer
    reseal(two_shards, counts=False)  # the hash matches the files, the counts are the old ones
    line = train_refusal(two_shards, tmp_path)
    assert re.search(r"shard \S*train/shard_0000050.npz holds 6 samples, but the manifest records 7", line), line


def test_a_manifest_that_is_not_json_is_refused_naming_it(data, tmp_path):
    (data / "manifest.json").write_text('{"content_hash": "ab", ')
    line = train_refusal(data, tmp_path)
    assert re.search(r"synth/manifest.json is not valid JSON \(.* at line 1\)", line), line


def test_a_manifest_without_a_content_hash_is_refused_naming_it(data, tmp_path):
    manifest = manifest_of(data)
    del manifest["content_hash"]
    write_manifest(data, manifest)
    assert re.search(r"synth/manifest.json has no content_hash", train_refusal(data, tmp_path))
    manifest["content_hash"] = "not a hash"
    write_manifest(data, manifest)
    with pytest.raises(DatasetError, match="manifest.json has no content_hash"):
        open_dataset(data)


def test_a_split_folder_without_a_manifest_is_refused(data):
    (data / "manifest.json").unlink()
    with pytest.raises(DatasetError, match="no manifest.json in .*synth; create the dataset"):
        SceneDataset(data / "train")


# ---------------------------------------------------------------------- values and labels
def test_a_value_of_1e30_is_refused_naming_shard_sample_and_field(data, tmp_path):
    edit_shard(data, TRAIN_SHARD, lambda a: a["ego_history"].__setitem__((3, 5, 0), 1e30))
    line = train_refusal(data, tmp_path)
    assert re.search(r"shard \S*train/shard_0000050.npz, sample 3: ego_history holds 1e\+30, outside \[-5000, 5000\] \(position", line)


@pytest.mark.parametrize(
    ("field", "index", "message"),
    [
        ("neighbor_future", (2, 0, 10, 3), "sample 2: neighbor_future holds NaN (velocity, m/s)"),
        ("lanes", (0, 1, 4, 2), "sample 0: lanes holds NaN (heading, rad)"),
        ("expert_controls", (5, 7, 1), "sample 5: expert_controls holds NaN (steering angle, rad)"),
        ("lane_speed_limit", (1, 1), "sample 1: lane_speed_limit holds NaN (speed, m/s)"),
    ],
)
def test_nan_in_a_float_field_or_label_is_refused(data, field, index, message):
    edit_shard(data, TRAIN_SHARD, lambda a: a[field].__setitem__(index, np.nan))
    with pytest.raises(DatasetError, match=re.escape(message)) as exc:
        open_dataset(data)
    assert "train/shard_0000050.npz" in str(exc.value)


def test_out_of_range_magnitudes_are_refused_per_field(data):
    # the bounds are per channel: a position of 200 m opens, a speed of 200 m/s is refused
    edit_shard(data, TRAIN_SHARD, lambda a: a["ego_history"].__setitem__((1, 0, 0), 200.0))
    train_data, _ = open_dataset(data)
    assert train_data.arrays["ego_history"][1, 0, 0] == 200.0
    edit_shard(data, TRAIN_SHARD, lambda a: a["ego_history"].__setitem__((1, 0, 3), 200.0))
    with pytest.raises(DatasetError, match=r"shard_0000050.npz, sample 1: ego_history holds 200, outside \[-100, 100\] \(velocity, m/s\)"):
        open_dataset(data)


def test_a_nan_label_is_refused(data, tmp_path):
    def nan_alpha(a):
        a["expert_alpha"] = a["expert_alpha"].astype(np.float32)
        a["expert_alpha"][4] = np.nan

    edit_shard(data, TRAIN_SHARD, nan_alpha)
    line = train_refusal(data, tmp_path)
    assert re.search(r"shard \S*train/shard_0000050.npz, sample 4: expert_alpha is nan, expected one of -1, 0, 1", line), line


def test_an_expert_alpha_of_7_is_refused(data, tmp_path):
    edit_shard(data, TRAIN_SHARD, lambda a: a["expert_alpha"].__setitem__(1, 7))
    line = train_refusal(data, tmp_path)
    assert re.search(r"shard \S*train/shard_0000050.npz, sample 1: expert_alpha is 7, expected one of -1, 0, 1", line), line


def test_out_of_range_lanes_and_negative_steps_are_refused(data):
    edit_shard(data, "val/shard_0000052.npz", lambda a: a["expert_lanes"].__setitem__((6, 20), -2))
    with pytest.raises(DatasetError, match=r"val/shard_0000052.npz, sample 6: expert_lanes is -2, expected one of -1, 0, 1"):
        SceneDataset(data / "val")
    edit_shard(data, "val/shard_0000052.npz", lambda a: (a["expert_lanes"].__setitem__((6, 20), 0), a["step"].__setitem__(2, -5)))
    with pytest.raises(DatasetError, match=r"val/shard_0000052.npz, sample 2: step is -5, expected an integer >= 0"):
        SceneDataset(data / "val")


def test_unknown_fields_and_wrong_dtypes_are_refused_naming_the_shard(data):
    edit_shard(data, TRAIN_SHARD, lambda a: a.__setitem__("payload", np.zeros(len(a["step"]))))
    with pytest.raises(DatasetError, match=r"train/shard_0000050.npz has unknown fields \['payload'\]"):
        open_dataset(data)
    edit_shard(data, TRAIN_SHARD, lambda a: (a.pop("payload"), a.__setitem__("lane_mask", a["lane_mask"].astype(np.int8))))
    with pytest.raises(DatasetError, match=r"train/shard_0000050.npz: lane_mask has dtype int8"):
        open_dataset(data)


# ---------------------------------------------------------------------- --no-verify
@pytest.fixture(scope="module")
def forged_run(tiny_dataset, tmp_path_factory) -> tuple[Path, Path]:
    """A copy of the tiny dataset with a forged content hash, and a model trained on it with --no-verify."""
    root = Path(shutil.copytree(tiny_dataset, tmp_path_factory.mktemp("forged") / "synth"))
    manifest = manifest_of(root)
    manifest["content_hash"] = "f" * 64
    write_manifest(root, manifest)
    out = root.parent / "run"
    args = [*QUICK, "--epochs", "1", "--pretrain-epochs", "0", "--data", str(root), "--out", str(out), "--no-verify"]
    assert train.main([*args, "--export", str(out / "model.pt")]) == 0
    return root, out


def test_no_verify_skips_only_the_hash(forged_run, data, tmp_path):
    _, out = forged_run  # a forged hash trains with --no-verify, and is recorded as it is
    assert json.loads((out / "history.json").read_text())["meta"]["data_hash"] == "f" * 64
    edit_shard(data, TRAIN_SHARD, lambda a: a["ego_future"].__setitem__((0, 3, 1), np.nan))
    line = train_refusal(data, tmp_path, "--no-verify")
    assert re.search(r"shard \S*train/shard_0000050.npz, sample 0: ego_future holds NaN \(position, m\)", line), line


def test_open_loop_evaluation_and_compare_verify_the_data_unless_told_not_to(forged_run, tmp_path):
    from agents import make_agent
    from lanechange.compare import open_held_out, open_loop_section

    root, out = forged_run
    base = ["--open-loop", "--agents", "difflane", "--checkpoint", str(out / "model.pt"), "--data", str(root / "val")]
    line = refusal(evaluate.main, [*base, "--out", str(tmp_path / "ol")])
    assert "manifest.json: content_hash ffffffffffff... does not match the shards" in line and not (tmp_path / "ol").exists()
    assert evaluate.main([*base, "--out", str(tmp_path / "ol"), "--no-verify"]) == 0
    assert json.loads((tmp_path / "ol" / "results.json").read_text())["data_hash"] == "f" * 64

    built = {"difflane": make_agent("difflane", checkpoint=str(out / "model.pt"))}
    args = Namespace(data=str(root / "val"), batch_size=8, max_open_loop_batches=1, no_verify=False)
    with pytest.raises(DatasetError, match=r"content_hash ffffffffffff\.\.\. does not match"):
        open_held_out(args)
    args.no_verify = True
    assert "difflane" in open_loop_section(args, built, open_held_out(args))["results"]


def test_compare_refuses_tampered_data_before_running_any_episode(forged_run, tmp_path, monkeypatch):
    from lanechange import compare

    root, out = forged_run
    monkeypatch.setattr(compare, "run_closed_loop", lambda *a, **k: pytest.fail("the closed loop ran before --data was verified"))
    argv = ["--agents", "idm,difflane", "--episodes", "1", "--data", str(root / "val"), "--out", str(tmp_path / "cmp")]
    line = refusal(compare.main, [*argv, "--checkpoint", f"difflane={out / 'model.pt'}"])
    assert "content_hash ffffffffffff... does not match" in line and not (tmp_path / "cmp").exists()

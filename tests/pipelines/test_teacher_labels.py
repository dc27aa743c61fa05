"""The opt-in decision labels: the privileged teacher's lane (datagen --teacher), the stored first lane
change, their checks on opening, and training on them (--decision-label, --decision-class-weights)."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_checks import refusal
from model_checks import assert_only_the_decision_head_differs
from tiny_runs import QUICK_TRAIN_ARGS

from lanechange import datagen, train
from lanechange.data import (
    DatasetError,
    SceneDataset,
    decision_label,
    file_hash,
    open_dataset,
    read_shard,
    require_label,
    shard_files,
    write_shard,
)
from lanechange.datagen import TEACHER_LABELS, teacher_decisions, teacher_predictions
from lanechange.model.losses import decision_loss, inverse_frequency_weights
from lanechange.scene import FUTURE_STEPS, Scene, constant_velocity_prediction, make_straight_scene
from lanechange.training_config import TrainSettings

# The content hash of the tiny dataset (tiny_runs.TINY_DATAGEN_ARGS) with the expert's labels only and
# without stop_line_lane_only, in the project's environment: the default output must keep it.
TINY_CONTENT_HASH = "fd2d5749565353cbcd9488d8fcbb4c5526e81d0ed3c794b9e28c85a0263ab2b8"
TWO_EPISODES = ["--scenario", "slow-leader", "--episodes", "2", "--seed", "60", "--episodes-per-shard", "1", "--val-fraction", "0.5"]
TWO_EPISODES += ["--scenario-config", '{"duration": 8.0}']


def with_futures(scene: Scene) -> Scene:
    """``scene`` with every agent's future at constant velocity (the ground truth the teacher reads)."""
    now = scene.neighbor_history[:, :, -1]
    mask = scene.neighbor_mask[:, :, None].expand(-1, -1, FUTURE_STEPS)
    velocity = now[:, :, None, 3:5].expand(-1, -1, FUTURE_STEPS, -1)
    nb_future = torch.cat((constant_velocity_prediction(scene), velocity), -1) * mask[..., None]
    ego = scene.ego_history[:, -1]
    t = 0.1 * torch.arange(1, FUTURE_STEPS + 1)
    ego_future = torch.zeros(scene.batch_size, FUTURE_STEPS, 5)
    ego_future[..., 0] = ego[:, 0:1] + ego[:, 3:4] * t
    ego_future[..., 3] = ego[:, 3:4]
    return dataclasses.replace(
        scene,
        ego_future=ego_future,
        ego_future_mask=torch.ones(scene.batch_size, FUTURE_STEPS, dtype=torch.bool),
        neighbor_future=nb_future,
        neighbor_future_mask=mask,
    ).validate()


# ---------------------------------------------------------------------- the teacher on hand-built scenes
@pytest.mark.parametrize(("lanes", "free_lane"), [((True, True, False), -1), ((False, True, True), 1)])
def test_the_teacher_leaves_a_slow_leader_for_the_free_adjacent_lane(lanes, free_lane):
    scene = with_futures(make_straight_scene(20.0, [(20.0, 0.0, 5.0)], lanes_available=lanes))  # a leader at 5 m/s, 20 m ahead
    assert teacher_decisions(scene).tolist() == [free_lane]


@pytest.mark.parametrize(
    "neighbours",
    [
        [(30.0, 0.0, 20.0), (0.0, 4.0, 20.0), (0.0, -4.0, 20.0)],  # a leader at the ego's speed, a car alongside on each side
        [(10.0, 4.0, 5.0), (10.0, -4.0, 5.0)],  # slow cars just ahead in both adjacent lanes, the own lane free
    ],
)
def test_the_teacher_keeps_its_lane_when_the_adjacent_lanes_are_blocked(neighbours):
    assert teacher_decisions(with_futures(make_straight_scene(20.0, neighbours))).tolist() == [0]


def test_the_teacher_reads_the_true_futures_and_constant_velocity_where_they_are_masked():
    scene = with_futures(make_straight_scene(20.0, [(20.0, 0.0, 5.0), (0.0, 4.0, 20.0)]))
    bent = scene.neighbor_future.clone()
    bent[0, 0, :, 1] = 2.0  # the leader's true future drifts left
    mask = scene.neighbor_future_mask.clone()
    mask[0, 1, 25:] = False  # the second car's future ends at step 25
    preds = teacher_predictions(dataclasses.replace(scene, neighbor_future=bent, neighbor_future_mask=mask))
    assert torch.equal(preds[0, 0, :, 1], torch.full((FUTURE_STEPS,), 2.0))
    assert torch.allclose(preds[0, 1, 25:], constant_velocity_prediction(scene)[0, 1, 25:])


# ---------------------------------------------------------------------- datagen --teacher
@pytest.fixture(scope="module")
def teacher_data(tmp_path_factory) -> tuple[Path, Path]:
    """Two tiny episodes made by datagen with --teacher, and the same without it."""
    root = tmp_path_factory.mktemp("teacher")
    assert datagen.main([*TWO_EPISODES, "--teacher", "--out", str(root / "teacher")]) == 0
    assert datagen.main([*TWO_EPISODES, "--out", str(root / "plain")]) == 0
    return root / "teacher", root / "plain"


def test_datagen_teacher_writes_the_labels_beside_the_experts_and_the_manifest_lists_them(teacher_data):
    with_teacher, plain = teacher_data
    manifest = json.loads((with_teacher / "manifest.json").read_text())
    assert manifest["labels"] == TEACHER_LABELS == ["expert", "teacher", "first_change"]
    assert manifest["teacher"]["seconds_per_1000_samples"] > 0
    assert json.loads((with_teacher / "run.json").read_text())["teacher"] is True
    for split in ("train", "val"):
        (shard,) = shard_files(with_teacher / split)
        (plain_shard,) = shard_files(plain / split)
        a, b = read_shard(shard), read_shard(plain_shard)
        assert set(a) - set(b) == {"teacher_decision", "first_change_decision"}
        assert all(np.array_equal(a[k], b[k]) for k in b)  # every other field exactly the expert's data
        assert a["teacher_decision"].dtype == np.int8 and set(a["teacher_decision"].tolist()) <= {-1, 0, 1}
        assert np.array_equal(a["first_change_decision"], decision_label(a["expert_lanes"]))
    data = SceneDataset(with_teacher / "train")
    batch = data.batch(np.arange(len(data)))
    assert batch.decision("teacher").tolist() == data.arrays["teacher_decision"].tolist()
    assert batch.decision("first_change").tolist() == data.arrays["first_change_decision"].tolist()


def test_default_datagen_output_is_unchanged_but_for_the_stored_lane_end_field(tiny_dataset, teacher_data, tmp_path):
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    without = []
    for split in ("train", "val"):
        for shard in shard_files(tiny_dataset / split):
            arrays = read_shard(shard)
            lane_only = arrays.pop("stop_line_lane_only")
            assert lane_only.dtype == bool and not lane_only.any()  # slow-leader: no lane ends
            (tmp_path / split).mkdir(exist_ok=True)
            write_shard(tmp_path / split / shard.name, arrays)
            without.append(tmp_path / split / shard.name)
    assert file_hash(without) == TINY_CONTENT_HASH
    assert manifest["labels"] == ["expert"] and "teacher" not in manifest
    assert "teacher" not in json.loads((tiny_dataset / "run.json").read_text())
    assert not {"teacher_decision", "first_change_decision"} & set(read_shard(shard_files(teacher_data[1] / "train")[0]))


LANE_END = ["--scenario", "lane-drop", "--episodes", "1", "--seed", "0", "--val-fraction", "0", "--scenario-config"]
LANE_END += ['{"traffic_density": 0.0, "drop_lane": "right", "ego_lane": 2, "lane_end_distance": [80.0, 80.0], "duration": 7.0}']


def test_the_teacher_on_a_stored_lane_end_merges_where_a_road_wide_line_would_hold_it(tmp_path):
    # the ego in the ending right lane, its end 80 m ahead: the line holds that lane only, and the
    # shards keep that, so the teacher's solve on the stored scene leaves the lane
    assert datagen.main([*LANE_END, "--teacher", "--out", str(tmp_path / "d")]) == 0
    data = SceneDataset(tmp_path / "d" / "train")
    first = data.batch(np.arange(1))
    assert bool(first.scene.lane_only_stop_line[0]) and bool(first.scene.stop_line_mask[0])
    assert data.arrays["teacher_decision"][0] == -1
    road_wide = {k: a[:1] for k, a in data.arrays.items() if k != "stop_line_lane_only"}
    assert datagen.teacher_labels(road_wide)["teacher_decision"].tolist() == [0]  # the stall the field prevents


def test_label_counts_show_how_often_a_lane_ends_and_what_each_label_says_there(tmp_path, capsys):
    from lanechange import label_counts

    assert datagen.main([*LANE_END, "--teacher", "--out", str(tmp_path / "d")]) == 0
    arrays = SceneDataset(tmp_path / "d" / "train").arrays
    capsys.readouterr()
    assert label_counts.main(["--data", str(tmp_path / "d"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    n, ends = len(arrays["expert_alpha"]), int((arrays["stop_line_lane_only"] & arrays["stop_line_mask"]).sum())
    assert out["samples"]["all"] == n and 0 < out["samples"]["lane end ahead"] == ends <= n
    teacher = out["labels"]["teacher"]
    assert sum(teacher["all"].values()) == n and teacher["all"]["left"] == int((arrays["teacher_decision"] == -1).sum())
    assert teacher["lane end ahead"]["left"] >= 1  # the merge out of the ending right lane (the test above)
    assert set(out["labels"]) == {"expert", "teacher", "first_change"}
    # a dataset without the lane-end field counts no lane end; a missing folder is refused in one line
    no_field = label_counts.label_counts({k: v for k, v in arrays.items() if k != "stop_line_lane_only"}, ["teacher"])
    assert no_field["samples"]["lane end ahead"] == 0 and no_field["samples"]["all"] == n
    assert "no manifest.json" in refusal(label_counts.main, ["--data", str(tmp_path / "none")])


def reseal(root: Path) -> None:
    """Rewrite the manifest's counts-free content hash after a shard was edited."""
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["content_hash"] = file_hash(shard_files(root / "train") + shard_files(root / "val"))
    (root / "manifest.json").write_text(json.dumps(manifest))


def test_a_teacher_label_out_of_range_is_refused_naming_the_sample(teacher_data, tmp_path):
    root = Path(shutil.copytree(teacher_data[0], tmp_path / "d"))
    (shard,) = shard_files(root / "train")
    arrays = read_shard(shard)
    arrays["teacher_decision"][2] = 5
    write_shard(shard, arrays)
    reseal(root)
    with pytest.raises(DatasetError, match=r"sample 2: teacher_decision is 5, expected one of -1, 0, 1"):
        open_dataset(root)


def test_a_stored_first_change_that_disagrees_with_the_experts_lanes_is_refused(teacher_data, tmp_path):
    root = Path(shutil.copytree(teacher_data[0], tmp_path / "d"))
    (shard,) = shard_files(root / "val")
    arrays = read_shard(shard)
    arrays["first_change_decision"][0] = 1 if arrays["first_change_decision"][0] != 1 else -1
    write_shard(shard, arrays)
    reseal(root)
    with pytest.raises(DatasetError, match=r"sample 0: first_change_decision is"):
        open_dataset(root)


def test_labels_the_manifest_lists_but_the_shards_lack_are_refused(tiny_dataset, tmp_path):
    root = Path(shutil.copytree(tiny_dataset, tmp_path / "d"))
    manifest = json.loads((root / "manifest.json").read_text())
    (root / "manifest.json").write_text(json.dumps({**manifest, "labels": TEACHER_LABELS}))
    with pytest.raises(DatasetError, match=r"lacks \['first_change_decision', 'teacher_decision'\]"):
        open_dataset(root)


def test_a_request_for_a_label_the_dataset_lacks_is_refused_in_one_line(tiny_dataset, tmp_path):
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    require_label(manifest, "first_change", tiny_dataset)  # computed from the expert's lanes: every dataset has it
    with pytest.raises(DatasetError, match="has no 'teacher' decision labels"):
        require_label(manifest, "teacher", tiny_dataset)
    out = tmp_path / "run"
    line = refusal(train.main, [*QUICK_TRAIN_ARGS, "--data", str(tiny_dataset), "--out", str(out), "--decision-label", "teacher"])
    assert f"dataset {tiny_dataset} has no 'teacher' decision labels" in line and "--teacher" in line
    assert not out.exists()
    line = refusal(train.main, [*QUICK_TRAIN_ARGS, "--data", str(tiny_dataset), "--out", str(out), "--decision-label", "oracle"])
    assert "--decision-label" in line


# ---------------------------------------------------------------------- class weights, focal loss
def test_balanced_class_weights_are_the_inverse_frequencies():
    alpha = torch.tensor([0, 0, 0, 0, -1, 1, 1, 0])  # 1 left, 5 keep, 2 right of 8
    assert torch.allclose(inverse_frequency_weights(alpha), torch.tensor([8 / 3, 8 / 15, 8 / 6], dtype=torch.float64))
    assert inverse_frequency_weights(torch.tensor([0, 0, 1])).tolist() == [0.0, 3 / 4, 3 / 2]  # no left: weight 0


def test_the_weighted_and_focal_decision_losses_by_hand():
    logits = torch.tensor([[2.0, 0.0, -1.0], [0.0, 1.0, 0.0], [0.5, 0.5, 3.0]])
    target = torch.tensor([-1, 0, 1])
    log_p = torch.log_softmax(logits, -1)[torch.arange(3), target + 1]
    w = torch.tensor([2.0, 0.5, 1.0])
    assert torch.allclose(decision_loss(logits, target, class_weights=w), (w * -log_p).sum() / w.sum())
    focal = -((1 - log_p.exp()) ** 2) * log_p
    assert torch.allclose(decision_loss(logits, target, focal_gamma=2.0), focal.mean())
    assert torch.equal(decision_loss(logits, target, class_weights=None, focal_gamma=0.0), decision_loss(logits, target))


# ---------------------------------------------------------------------- training on the labels
def test_training_on_the_teacher_with_balanced_weights_records_both(teacher_data, tmp_path):
    root = teacher_data[0]
    out = tmp_path / "run"
    args = [*QUICK_TRAIN_ARGS, "--batch-size", "4", "--data", str(root), "--out", str(out), "--epochs", "1", "--pretrain-epochs", "0"]
    assert train.main([*args, "--decision-label", "teacher", "--decision-class-weights", "balanced"]) == 0
    meta = json.loads((out / "history.json").read_text())["meta"]
    assert meta["train_settings"]["decision_label"] == "teacher"
    assert meta["train_settings"]["decision_class_weights"] == "balanced"
    expected = inverse_frequency_weights(torch.from_numpy(SceneDataset(root / "train").arrays["teacher_decision"].astype(np.int64)))
    assert list(meta["decision_loss"]["class_weight_values"].values()) == pytest.approx(expected.tolist())
    history = json.loads((out / "history.json").read_text())["history"]
    assert history[0]["phase"] == "joint" and np.isfinite(history[0]["train/decision"])
    assert "val/decision_acc_teacher" in history[0]
    line = refusal(train.main, [*args, "--epochs", "2", "--resume"])  # the checkpoint's label is compared on --resume
    assert "--decision-label: 'teacher' != 'expert'" in line and "--decision-class-weights: 'balanced' != 'none'" in line


def test_the_decision_settings_enter_the_resume_identity_only_when_set():
    assert not {"decision_label", "decision_class_weights", "decision_focal_gamma"} & set(TrainSettings().resume_identity())
    identity = TrainSettings(decision_label="first_change", decision_focal_gamma=2.0).resume_identity()
    assert identity["decision_label"] == "first_change" and identity["decision_focal_gamma"] == 2.0
    assert "decision_class_weights" not in identity


def test_class_weights_with_stream_and_a_bad_focal_gamma_are_refused(tiny_dataset, tmp_path):
    base = [*QUICK_TRAIN_ARGS, "--data", str(tiny_dataset), "--out", str(tmp_path / "run")]
    assert "leave out --stream" in refusal(train.main, [*base, "--stream", "--decision-class-weights", "balanced"])
    assert "--decision-focal-gamma" in refusal(train.main, [*base, "--decision-focal-gamma", "-1"])


def test_the_teacher_can_take_a_checkpoints_learned_cost_weights(tmp_path):
    from lanechange.planner import PlannerWeights

    defaults = {k: float(v) for k, v in PlannerWeights(learnable=False).values().items()}
    scene = with_futures(make_straight_scene(20.0, [(20.0, 0.0, 5.0)], lanes_available=(True, True, False)))
    assert torch.equal(teacher_decisions(scene, defaults), teacher_decisions(scene))  # a name -> value map is the same weights
    line = refusal(datagen.main, [*TWO_EPISODES, "--teacher-weights", "models/difflane-small.pt", "--out", str(tmp_path / "a")])
    assert "--teacher-weights only applies with --teacher" in line and not (tmp_path / "a").exists()
    line = refusal(datagen.main, [*TWO_EPISODES, "--teacher", "--teacher-weights", str(tmp_path / "none.pt"), "--out", str(tmp_path / "b")])
    assert "none.pt" in line and not (tmp_path / "b").exists()


# ---------------------------------------------------------------------- retraining the decision head alone
def test_train_only_decision_head_changes_the_head_alone(teacher_data, tmp_path):
    from lanechange.model.checkpoint import load_checkpoint

    root = teacher_data[0]
    base = [*QUICK_TRAIN_ARGS, "--batch-size", "4", "--data", str(root)]
    parent = tmp_path / "parent"
    assert train.main([*base, "--out", str(parent), "--epochs", "1", "--pretrain-epochs", "1"]) == 0
    child = tmp_path / "child"
    head_only = [*base, "--out", str(child), "--decision-label", "teacher", "--train-only", "decision-head"]
    assert train.main([*head_only, "--epochs", "2", "--lr", "0.01", "--init-from", str(parent / "checkpoint.pt")]) == 0
    after = load_checkpoint(child / "checkpoint.pt")
    assert_only_the_decision_head_differs(load_checkpoint(parent / "checkpoint.pt"), after)
    history = json.loads((child / "history.json").read_text())["history"]
    assert [r["phase"] for r in history] == ["decision-head"] * 2 and set(history[0]) >= {"train/decision", "val/decision_acc_teacher"}
    assert "train/prediction" not in history[0]  # the predictor's losses are not computed, nor the optimizer run
    assert after["settings"]["train_only"] == "decision-head" and after["settings"]["pretrain_epochs"] is None
    line = refusal(train.main, [*base, "--out", str(tmp_path / "a"), "--train-only", "decision-head"])
    assert "--train-only decision-head needs --init-from" in line and not (tmp_path / "a").exists()
    line = refusal(
        train.main,
        [
            *base,
            "--out",
            str(tmp_path / "b"),
            "--train-only",
            "decision-head",
            "--imitation-only",
            "--init-from",
            str(parent / "checkpoint.pt"),
        ],
    )
    assert "exclude each other" in line


def test_a_head_retrained_to_read_the_lane_end_keeps_the_rest_of_its_parent(teacher_data, tmp_path):
    from lanechange.model.checkpoint import load_checkpoint, model_from_checkpoint

    root = teacher_data[0]
    base = [*QUICK_TRAIN_ARGS, "--batch-size", "4", "--data", str(root)]
    parent = tmp_path / "parent"
    assert train.main([*base, "--out", str(parent), "--epochs", "1", "--pretrain-epochs", "1"]) == 0
    head_only = [*base, "--decision-label", "teacher", "--train-only", "decision-head", "--epochs", "1", "--lr", "0.01"]
    child = tmp_path / "child"
    assert train.main([*head_only, "--out", str(child), "--decision-lane-end", "--init-from", str(parent / "checkpoint.pt")]) == 0
    before, after = load_checkpoint(parent / "checkpoint.pt"), load_checkpoint(child / "checkpoint.pt")
    assert after["config"]["decision_lane_end"] and not before["config"].get("decision_lane_end", False)
    widened = {k: v for k, v in after["model"].items() if v.shape != before["model"][k].shape}
    assert list(widened) == ["decision_decoder.head.0.weight"] and widened["decision_decoder.head.0.weight"].shape[1] == (
        before["model"]["decision_decoder.head.0.weight"].shape[1] + 2
    )
    same_shape = {**after, "model": {k: v for k, v in after["model"].items() if k not in widened}}
    assert_only_the_decision_head_differs({**before, "model": {k: before["model"][k] for k in same_shape["model"]}}, same_shape)
    assert model_from_checkpoint(after)[0].config.decision_lane_end  # an agent loads it as it is
    # a head that reads the lane end cannot be trained again as one that does not
    line = refusal(train.main, [*head_only, "--out", str(tmp_path / "back"), "--init-from", str(child / "checkpoint.pt")])
    assert "decision_lane_end" in line and "--decision-lane-end" in line


def test_open_loop_scores_the_head_against_the_teacher_where_the_data_stores_it(teacher_data):
    from agents.difflane import DiffLaneAgent
    from lanechange import openloop
    from lanechange.metrics import confusion_matrix

    data = SceneDataset(teacher_data[0] / "val", verify_hash=False)
    results = openloop.open_loop({"difflane": DiffLaneAgent()}, data, batch_size=4, max_batches=1)
    batch = next(data.batches(4))
    head = (DiffLaneAgent().model(batch.scene).most_likely().decision_probs.argmax(-1) - 1).tolist()
    scores = results["difflane"]["decision"]["predicted"]["teacher"]
    assert scores["n"] == 4 and scores["confusion"] == confusion_matrix(batch.teacher_decision.tolist(), head).tolist()
    assert any(line.startswith("| head vs `teacher` |") for line in openloop.decision_report_lines(results))

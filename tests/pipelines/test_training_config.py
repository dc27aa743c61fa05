"""lanechange.training_config: the settings' defaults are the CLI's and the shipped models', the docs
show them, the resume identity keeps its stored form, and the loss weights weigh the loss."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from repo import ROOT

from lanechange import train
from lanechange.data import SceneDataset
from lanechange.model import Predictor
from lanechange.planner import PlannerWeights
from lanechange.training_config import DEFAULTS, LossWeights, TrainSettings, flag, settings_table


def test_the_command_lines_defaults_are_the_settings_defaults():
    args = train.build_parser().parse_args(["--out", "runs/x"])
    assert TrainSettings.from_args(args) == DEFAULTS
    args = train.build_parser().parse_args(["--out", "o", "--lr", "1e-3", "--batch-size", "4", "--imitation-only", "--config", "tiny"])
    assert TrainSettings.from_args(args) == dataclasses.replace(DEFAULTS, lr=1e-3, batch_size=4, imitation_only=True, config="tiny")


@pytest.mark.parametrize("name", ["difflane-small", "il-small"])
def test_the_shipped_models_learning_rates_follow_the_default_schedule(name):
    """Their commands give no --lr: each epoch's recorded rate is the default lr's cosine schedule to lr_floor."""
    state = torch.load(ROOT / "models" / f"{name}.pt", weights_only=True)
    epochs = state["epoch"]
    recorded = [h["lr"] for h in state["history"]]
    assert recorded == pytest.approx([train.learning_rate(DEFAULTS.lr, e, epochs, DEFAULTS.lr_floor) for e in range(epochs)], rel=1e-12)
    assert state["meta"]["seed"] == DEFAULTS.seed


def test_the_planners_are_the_objectives_a_checkpoint_can_name():
    from lanechange.planner import OBJECTIVES
    from lanechange.training_config import PLANNERS

    assert PLANNERS == tuple(OBJECTIVES)  # training_config keeps its own copy: it imports no torch


def test_the_loss_weights_are_the_shipped_models():
    # not recorded in the shipped models' files: pinned here so that a change to them is a decision
    assert DEFAULTS.loss_weights.as_dict() == {"prediction": 0.5, "score": 1.0, "decision": 1.0, "imitation": 1.0, "planning": 0.1}
    assert (DEFAULTS.grad_clip, DEFAULTS.max_skipped_steps) == (5.0, 20)


def test_method_doc_shows_the_settings_table():
    assert settings_table() in (ROOT / "docs" / "method.md").read_text()


def test_every_field_has_a_one_line_description_and_its_flag_parses():
    usage = train.build_parser().format_usage()
    for f in dataclasses.fields(TrainSettings) + dataclasses.fields(LossWeights):
        assert f.metadata["doc"] and "\n" not in f.metadata["doc"], f.name
        if f.metadata["cli"]:
            assert f"[{f.metadata['cli']}" in usage, f.name


def test_the_resume_identity_keeps_the_form_checkpoints_store():
    identity = TrainSettings(batch_size=8, pretrain_epochs=1).resume_identity()
    assert identity == {
        "lr": 2e-4,
        "batch_size": 8,
        "seed": 0,
        "imitation_only": False,
        "pretrain_epochs": 1,
        "max_train_batches": None,
        "max_val_batches": None,
    }
    assert list(identity) == ["lr", "batch_size", "seed", "imitation_only", "pretrain_epochs", "max_train_batches", "max_val_batches"]
    assert TrainSettings(imitation_only=True, pretrain_epochs=5).resume_identity()["pretrain_epochs"] is None  # unused, so not compared
    assert [flag(k) for k in identity][:2] == ["--lr", "--batch-size"]


@pytest.mark.parametrize("pretrain", [True, False])
def test_the_loss_is_the_weighted_sum_of_its_terms(tiny_dataset, pretrain):
    torch.manual_seed(0)
    model, weights = Predictor("tiny"), PlannerWeights()
    batch = next(SceneDataset(tiny_dataset / "train").batches(4))
    default, _ = train.joint_step(model, weights, batch, pretrain)
    expected_terms = {"prediction", "score"} if pretrain else {"prediction", "score", "decision", "imitation", "planning"}
    assert set(default.parts) == expected_terms
    lambdas = DEFAULTS.loss_weights.as_dict()
    assert float(default.total.detach()) == pytest.approx(sum(lambdas[k] * v for k, v in default.parts.items()), rel=1e-5)
    only_score = LossWeights(prediction=0.0, score=3.0, decision=0.0, imitation=0.0, planning=0.0)
    scored, _ = train.joint_step(model, weights, batch, pretrain, False, only_score)
    assert float(scored.total.detach()) == pytest.approx(3.0 * default.parts["score"], rel=1e-5)


def test_the_prediction_losses_are_the_ones_train_computes():
    from lanechange.training_config import PLANNER_PREDICTION_LOSS, PLANNERS, PREDICTION_LOSSES

    assert PREDICTION_LOSSES == tuple(train.PREDICTION_LOSS_FUNCTIONS)
    assert set(PLANNER_PREDICTION_LOSS) == set(PLANNERS) and set(PLANNER_PREDICTION_LOSS.values()) <= set(PREDICTION_LOSSES)
    assert TrainSettings().prediction_loss_name() == "winner-takes-all"
    assert TrainSettings(planner="dipp").prediction_loss_name() == "multi-agent"
    assert TrainSettings(prediction_loss="multi-agent").prediction_loss_name() == "multi-agent"
    assert TrainSettings(prediction_loss="multi-agent").resume_identity()["prediction_loss"] == "multi-agent"
    assert "prediction_loss" not in TrainSettings().resume_identity()  # older checkpoints: the planner's own


def test_a_difflane_run_can_take_dipps_prediction_loss(tiny_dataset):
    """--prediction-loss multi-agent: the prediction term is DIPP's loss, the rest of difflane's step unchanged."""
    from lanechange.model.losses import multi_agent_loss, prediction_loss

    torch.manual_seed(0)
    model, weights = Predictor("tiny").eval(), PlannerWeights()
    batch = next(SceneDataset(tiny_dataset / "train").batches(4))
    own, _ = train.joint_step(model, weights, batch, True)
    dipps, _ = train.joint_step(model, weights, batch, True, prediction="multi-agent")
    out = model(batch.scene)
    assert own.parts["prediction"] == pytest.approx(float(prediction_loss(out, batch.scene)[0]), rel=1e-6)
    assert dipps.parts["prediction"] == pytest.approx(float(multi_agent_loss(out, batch.scene)[0]), rel=1e-6)
    assert dipps.parts["prediction"] != pytest.approx(own.parts["prediction"], rel=1e-3)
    assert dipps.parts["score"] == pytest.approx(own.parts["score"], rel=1e-6)
    args = train.build_parser().parse_args(["--out", "o", "--prediction-loss", "multi-agent"])
    assert TrainSettings.from_args(args).prediction_loss == "multi-agent"

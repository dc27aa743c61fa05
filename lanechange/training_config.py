"""The settings of a lanechange.train run: one frozen dataclass, documented field by field.

The defaults are the command line's defaults, which are what the shipped ``difflane-small`` model
used for every setting its command (lanechange.recipes) did not give. lanechange.train builds its
parser's defaults and help from these fields, records :meth:`TrainSettings.to_dict` in its
provenance, and compares :meth:`TrainSettings.resume_identity` on ``--resume``; docs/method.md's
training table is :func:`settings_table` (tests/test_training_config.py keeps them equal). The
optimizer's training mode (beta, iterations) belongs to lanechange.planner.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from typing import Any

STREAM = "stream"  # a field's ``resume``: compared on --resume only in a --stream run
DEFAULTED = "defaulted"  # a field's ``resume``: compared on --resume, stored only when not the default (older checkpoints: the default)
DECISION_LABELS = ("expert", "teacher", "first_change")  # lanechange.data.DECISION_LABELS
CLASS_WEIGHTINGS = ("none", "balanced")
TRAINED_PARTS = ("all", "decision-head")
PLANNERS = ("difflane", "dipp")  # lanechange.planner.OBJECTIVES
PREDICTION_LOSSES = ("winner-takes-all", "multi-agent")  # lanechange.train.PREDICTION_LOSS_FUNCTIONS
PLANNER_PREDICTION_LOSS = {"difflane": "winner-takes-all", "dipp": "multi-agent"}  # each planner's own


def prediction_loss_of(planner: str, prediction_loss: str | None = None) -> str:
    """The prediction loss a run of ``planner`` trains with: ``prediction_loss``, or where that is None the planner's own."""
    return prediction_loss or PLANNER_PREDICTION_LOSS[planner]


def _doc(text: str, cli: str | None = None, resume: bool | str = False, label: str | None = None) -> dict[str, Any]:
    """A field's metadata: its one-line description, its command-line flag (or, for a setting that
    no flag gives, the ``label`` that names it in messages), whether --resume compares it (True,
    False, :data:`STREAM` or :data:`DEFAULTED`)."""
    return {"doc": text, "cli": cli, "resume": resume, "label": label}


@dataclass(frozen=True)
class LossWeights:
    """The lambdas of the training loss: each term's weight in the sum."""

    prediction: float = field(default=0.5, metadata=_doc("smooth L1 of the best of the K joint futures to the ground truth"))
    score: float = field(default=1.0, metadata=_doc("cross-entropy of the futures' scores to the best future"))
    decision: float = field(
        default=1.0, metadata=_doc("cross-entropy of the initial decision to the optimizer's alpha* (the expert's with --imitation-only)")
    )
    imitation: float = field(default=1.0, metadata=_doc("smooth L1 of the optimized plan's positions to the expert's"))
    planning: float = field(default=0.1, metadata=_doc("the objective's value per residual at the plan, cost weights detached"))

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class TrainSettings:
    """Everything besides the data's contents that decides what a training run computes."""

    config: str = field(default="small", metadata=_doc("predictor size (lanechange.model.CONFIGS)", cli="--config"))
    data: str = field(default="data/synth", metadata=_doc("dataset folder with train/ and val/ (from lanechange.datagen)", cli="--data"))
    epochs: int = field(default=20, metadata=_doc("total epochs (the paper's 20); may grow on --resume", cli="--epochs"))
    lr: float = field(default=2e-4, metadata=_doc("Adam's learning rate at the first epoch", cli="--lr", resume=True))
    batch_size: int = field(default=32, metadata=_doc("samples per step, at most the training samples", cli="--batch-size", resume=True))
    seed: int = field(default=0, metadata=_doc("seeds torch (the initial weights) and the batch order", cli="--seed", resume=True))
    imitation_only: bool = field(
        default=False,
        metadata=_doc(
            "the Vanilla-IL baseline: prediction, score and the expert's decision every epoch; no optimizer", "--imitation-only", True
        ),
    )
    pretrain_epochs: int = field(
        default=3, metadata=_doc("epochs of pretraining (prediction + score) first, at most --epochs", cli="--pretrain-epochs", resume=True)
    )
    max_train_batches: int | None = field(
        default=None, metadata=_doc("cap on the batches per epoch (quick runs); none: every batch", cli="--max-train-batches", resume=True)
    )
    max_val_batches: int | None = field(
        default=None, metadata=_doc("cap on the validation batches; none: every batch", cli="--max-val-batches", resume=True)
    )
    device: str = field(
        default="auto",
        metadata=_doc("where the model and the solver run: auto (CUDA when present), cpu or cuda; changes only the rounding", "--device"),
    )
    stream: bool = field(
        default=False, metadata=_doc("read the training shards lazily (lanechange.data_stream), not all into memory", "--stream", STREAM)
    )
    shuffle_buffer: int = field(
        default=1024, metadata=_doc("--stream: samples in each loader's shuffle buffer", cli="--shuffle-buffer", resume=STREAM)
    )
    loader_workers: int = field(
        default=0, metadata=_doc("--stream: DataLoader worker processes per rank (0: the training process)", "--loader-workers", STREAM)
    )
    world_size: int = field(
        default=1,
        metadata=_doc(
            "training processes (torchrun's WORLD_SIZE), each taking batch_size / world_size of a batch", None, STREAM, "WORLD_SIZE"
        ),
    )
    decision_label: str = field(
        default="expert",
        metadata=_doc(
            "the decision loss's target: expert (the expert's alpha with --imitation-only, the optimizer's alpha* in joint epochs), "
            "or the stored teacher / first_change label in every epoch",
            "--decision-label",
            DEFAULTED,
        ),
    )
    decision_class_weights: str = field(
        default="none",
        metadata=_doc(
            "none, or balanced: the decision loss's classes weighted by inverse frequency of --decision-label on the training split",
            "--decision-class-weights",
            DEFAULTED,
        ),
    )
    decision_focal_gamma: float = field(
        default=0.0,
        metadata=_doc("focal loss exponent of the decision loss, (1 - p)^gamma; 0: cross-entropy", "--decision-focal-gamma", DEFAULTED),
    )
    decision_lane_end: bool = field(
        default=False,
        metadata=_doc(
            "the decision head also reads whether the ego's lane ends ahead and how far (a stop line of that lane only); "
            "with --init-from a model whose head does not, its head gains these inputs at zero weight",
            "--decision-lane-end",
            DEFAULTED,
        ),
    )
    train_only: str = field(
        default="all",
        metadata=_doc(
            "all: every parameter; decision-head: only the decision head of --init-from's model, by the decision loss alone "
            "and without the optimizer (the rest of the model and the cost weights stay as they are)",
            "--train-only",
            DEFAULTED,
        ),
    )
    planner: str = field(
        default="difflane",
        metadata=_doc(
            "the optimizer trained with the predictor: difflane (the paper's objective, its lane decision) or dipp "
            "(DIPP's objective, cost-function learner and losses, along the expert's lane; docs/baselines.md)",
            "--planner",
            DEFAULTED,
        ),
    )
    prediction_loss: str | None = field(
        default=None,
        metadata=_doc(
            "the prediction loss: winner-takes-all (the masked means of the best future's positions, the paper's) or multi-agent "
            "(DIPP's: each agent's (x, y, heading) errors summed over the agents); none: the planner's own",
            "--prediction-loss",
            DEFAULTED,
        ),
    )
    lr_floor: float = field(default=0.1, metadata=_doc("the cosine schedule's last learning rate, as a fraction of lr"))
    grad_clip: float = field(default=5.0, metadata=_doc("the gradients' total norm is clipped to this"))
    max_skipped_steps: int = field(default=20, metadata=_doc("steps with non-finite gradients an epoch may skip before the run stops"))
    loss_weights: LossWeights = field(default_factory=LossWeights, metadata=_doc("the weights of the loss terms (LossWeights)"))

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> TrainSettings:
        """The settings of parsed lanechange.train arguments (the fields without a flag keep their
        defaults; ``--planner dipp`` takes DIPP's loss weights, :data:`DIPP_LOSS_WEIGHTS`)."""
        given = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if f.metadata["cli"]}
        if given.get("planner") == "dipp":
            given["loss_weights"] = DIPP_LOSS_WEIGHTS
        return cls(**given)

    def prediction_loss_name(self) -> str:
        """The prediction loss the run trains with (:func:`prediction_loss_of`)."""
        return prediction_loss_of(self.planner, self.prediction_loss)

    def resume_identity(self) -> dict[str, Any]:
        """What ``--resume`` compares with the checkpoint's ``settings``, in the order differences are listed:
        the flagged settings that change the result, ``pretrain_epochs`` None where ``imitation_only`` or ``train_only`` leaves it unused,
        and in a ``stream`` run the stream's settings and the world size (which change its sample order). In memory
        the world size is not compared: every rank takes its slice of the same global batches, so only the
        summation order of the gradient changes. A :data:`DEFAULTED` setting is in it only where it is not the default."""
        compared = (True, STREAM) if self.stream else (True,)
        identity = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.metadata["resume"] in compared}
        identity.update({name: getattr(self, name) for name in defaulted_fields() if getattr(self, name) != getattr(DEFAULTS, name)})
        if self.imitation_only or self.train_only != "all":
            identity["pretrain_epochs"] = None
        return identity

    def to_dict(self) -> dict[str, Any]:
        """Every setting, the loss weights as a nested dict (JSON-ready)."""
        return dataclasses.asdict(self)


DEFAULTS = TrainSettings()
DIPP_LOSS_WEIGHTS = LossWeights(decision=0.0, planning=1e-3)
"""DIPP's loss weights: 0.5 prediction + score (its multi-future loss), the plan's imitation, 1e-3 times
the objective's value per residual; no decision loss (its lane is given)."""


def defaulted_fields() -> tuple[str, ...]:
    """The settings compared on --resume whose absence from a checkpoint means their default."""
    return tuple(f.name for f in dataclasses.fields(TrainSettings) if f.metadata["resume"] == DEFAULTED)


def flag(name: str) -> str:
    """The command-line flag of a TrainSettings field (``--batch-size`` for ``batch_size``), or the label
    of a setting no flag gives (``WORLD_SIZE``)."""
    return _field(name).metadata["cli"] or _field(name).metadata["label"]


def describe(name: str) -> str:
    """The one-line description of a TrainSettings field."""
    return _field(name).metadata["doc"]


def _field(name: str) -> dataclasses.Field:
    return {f.name: f for f in dataclasses.fields(TrainSettings)}[name]


def settings_table() -> str:
    """The markdown table of every setting: its name, flag, default and description (docs/method.md holds it)."""
    rows = [("setting", "flag", "default", "what it is"), ("---",) * 4]
    for f in dataclasses.fields(TrainSettings):
        if f.name == "loss_weights":
            for w in dataclasses.fields(LossWeights):
                rows.append((f"`loss_weights.{w.name}`", "", f"`{getattr(DEFAULTS.loss_weights, w.name)!r}`", w.metadata["doc"]))
            continue
        cli = f"`{f.metadata['cli']}`" if f.metadata["cli"] else ""
        note = {
            True: "; compared on `--resume`",
            STREAM: "; compared on `--resume` with `--stream`",
            DEFAULTED: "; compared on `--resume`",
            False: "",
        }[f.metadata["resume"]]
        rows.append((f"`{f.name}`", cli, f"`{getattr(DEFAULTS, f.name)!r}`", f.metadata["doc"] + note))
    return "".join("| " + " | ".join(row) + " |\n" for row in rows)

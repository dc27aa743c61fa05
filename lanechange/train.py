"""Training: pretraining on prediction, then joint training through the optimizer (Algorithm 1).

    python -m lanechange.train --config small --data data/synth --out runs/NAME [--resume]

Reads ``DATA/train`` and ``DATA/val`` (see lanechange.data). Epochs ``< --pretrain-epochs`` use
lambda1 * prediction + lambda2 * score (Eq. 24). Later epochs initialise the optimizer with the
most likely future's neighbour predictions, its ego controls and its decision probabilities, solve
in training mode (beta 0.4, 2 Gauss-Newton iterations, unrolled), and add
lambda3 * decision (cross-entropy of the initial decision to the optimizer's alpha*) +
lambda4 * imitation (smooth L1 of the optimized plan to the expert) + lambda5 * planning (the
objective's value per residual, evaluated with the cost weights detached: see ``planning_loss``).
Every setting, its default and its flag is a field of
:class:`lanechange.training_config.TrainSettings`.

Each epoch writes ``OUT/checkpoint.pt`` atomically (write, then rename), holding the model, the
cost weights, the optimizer state, the epoch, the config, the data manifest's hash, the settings
that change the run's result (:func:`run_settings`) and the metric history (the provenance in it,
in ``history.json`` and beside an export records every setting); ``--resume`` continues
from it exactly. A non-finite loss stops the run and keeps the last good checkpoint.

``--resume`` refuses, listing every difference in one line, a checkpoint of other data, another
config or other settings (``--lr``, ``--batch-size``, ``--seed``, ``--imitation-only``,
``--pretrain-epochs``, ``--max-train-batches``, ``--max-val-batches``; ``--threads`` only changes
the speed and is not compared). ``--epochs`` may grow: the epochs trained keep the learning rates
they had, the remaining ones follow the cosine schedule of the new total, so a run grown from N to
M epochs matches an uninterrupted M-epoch run only where the schedules agree (N = 1, or M equal to
the total the run was started with). Checkpoints written before the settings were stored, and
exported checkpoints (no optimizer state), are refused for ``--resume``; both still load as models.

Settings under which nothing would be trained (a ``--batch-size`` above the number of training
samples, since the incomplete last batch is dropped; a resume whose ``--epochs`` the checkpoint has
reached) and an ``--export`` path that cannot be written are refused before training starts.

Under ``torchrun --nproc-per-node N -m lanechange.train ...`` the run is data-parallel
(lanechange.distributed): each rank takes its slice of batch_size / N samples of every global batch
(the single process's batches), the gradients are averaged by one all-reduce per step (gloo on the
CPU, NCCL on CUDA), and rank 0 alone validates and writes the checkpoint, TensorBoard, history and
provenance (which records the world size). ``--device auto|cpu|cuda`` picks where the model and
the solver run. ``--stream`` reads the training shards lazily (lanechange.data_stream) for data
larger than memory, with ``--shuffle-buffer`` and ``--loader-workers``; these, and the world size,
belong to a streamed run's resume identity. docs/cluster.md has the commands.

``--decision-label expert|teacher|first_change`` picks the decision loss's target: ``expert`` (the
default) is the expert's alpha under ``--imitation-only`` and the optimizer's alpha* in joint
epochs; ``teacher`` and ``first_change`` (lanechange.data) replace the target in every epoch. A
dataset without the label is refused before training. ``--decision-class-weights balanced``
weights the decision loss's classes by the inverse frequency of that label on the training split
(computed once, recorded in the provenance; in memory only, not with ``--stream``);
``--decision-focal-gamma G`` makes it a focal loss. Both default to the plain cross-entropy.

``--init-from CKPT`` starts from another run's (or an exported) checkpoint, e.g. the synthetic
model for fine-tuning on WOMD: its model and cost weights only (its config must be ``--config``'s),
with a new optimizer state and schedule; the provenance records the parent checkpoint and its data
hash beside this run's data. With ``--resume`` the run's own checkpoint is loaded instead.

``--planner dipp`` trains the DIPP baseline as DIPP trains it: the same predictor, with DIPP's
prediction loss (every agent's smooth L1 on (x, y, heading) plus its last step's, summed over the
agents), jointly with DIPP's objective (lanechange.planner.terms.dipp) and its cost-function
learner (lanechange.planner.learned_weights) planning along the lane the expert drove, the
imitation loss on (x, y, heading) plus the last step's, and no decision loss; the checkpoint
records the planner (``planner``), so its cost weights load as DIPP's. ``--prediction-loss
winner-takes-all|multi-agent`` gives either planner either prediction loss (default: its own).

``--train-only decision-head`` (with ``--init-from``) retrains the decision head alone: every other
parameter of the model and the cost weights are frozen (and the frozen layers run without dropout),
each epoch minimises the decision loss of the most likely future's logits (the one the agent
reads) against ``--decision-label``, and the optimizer is not run, so the predictions, initial
controls and cost weights of the exported model are those of its parent.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from lanechange.cli import (
    ArgumentParser,
    CleanFailure,
    UsageError,
    ensure_writable_dir,
    ensure_writable_file,
    nonnegative_int,
    positive_float,
    positive_int,
    progress_bar,
    run_cli,
    seed_value,
    thread_count,
)
from lanechange.data import Batch, SceneDataset, label_array, load_manifest, open_dataset, require_label
from lanechange.data_stream import ContentHashCheck, ShardStream
from lanechange.distributed import DEVICES, World, average_gradients, mean_over_ranks, resolve_device, start, stop, world_from_env
from lanechange.errors import ModelFileError
from lanechange.model import CONFIGS, Predictor, PredictorConfig
from lanechange.model.checkpoint import (
    CHECKPOINT_FORMAT,
    config_from_checkpoint,
    export_checkpoint,
    load_checkpoint,
    load_cost_weights,
    load_into,
    model_from_checkpoint,
    planner_of,
    save_checkpoint,
)
from lanechange.model.losses import ade_fde, decision_loss, inverse_frequency_weights, multi_agent_loss, prediction_loss, score_loss
from lanechange.model.predictor import with_lane_end_inputs
from lanechange.openloop import HORIZONS_S
from lanechange.planner import PlannerContext, PlannerWeights, decision_from_b, solve
from lanechange.planner.learned_weights import planner_weights
from lanechange.provenance import run_provenance
from lanechange.scene import Scene, only_lane
from lanechange.training_config import (
    CLASS_WEIGHTINGS,
    DECISION_LABELS,
    DEFAULTS,
    PLANNERS,
    PREDICTION_LOSSES,
    TRAINED_PARTS,
    LossWeights,
    TrainSettings,
    defaulted_fields,
    describe,
    flag,
    prediction_loss_of,
)

MAX_FOCAL_GAMMA = 10.0
DEFAULT_DECISION_RECORD = {"label": "expert", "class_weights": "none", "focal_gamma": 0.0}


class TrainingError(CleanFailure):
    """A run that cannot go on (e.g. a non-finite loss); the last good checkpoint is kept."""


@dataclass(frozen=True)
class DecisionTarget:
    """What the decision loss compares with, and how its classes weigh (the defaults: as the paper)."""

    label: str = "expert"
    class_weights: torch.Tensor | None = None  # (3,) for alpha -1, 0, +1
    focal_gamma: float = 0.0

    def target(self, batch: Batch, alpha_star: torch.Tensor | None) -> torch.Tensor:
        """The target alpha (B,): the optimizer's ``alpha_star`` for the expert label in joint mode, else the batch's label."""
        if self.label == "expert" and alpha_star is not None:
            return alpha_star
        return batch.decision(self.label)

    def loss(self, logits, batch: Batch, alpha_star: torch.Tensor | None = None) -> torch.Tensor:
        """The decision loss of ``logits`` (a PredictorOutput or (B, 3) logits) against :meth:`target`."""
        return decision_loss(
            logits,
            self.target(batch, alpha_star),
            lane_mask=batch.scene.lane_mask,
            class_weights=self.class_weights,
            focal_gamma=self.focal_gamma,
        )


def focal_gamma(text: str) -> float:
    """argparse type: a focal exponent, a number in [0, MAX_FOCAL_GAMMA]."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 <= value <= MAX_FOCAL_GAMMA:
        raise argparse.ArgumentTypeError(f"must be a number in [0, {MAX_FOCAL_GAMMA:g}], got {text!r}")
    return value


@dataclass
class StepLosses:
    total: torch.Tensor
    parts: dict[str, float]


def learning_rate(base: float, epoch: int, epochs: int, floor: float = DEFAULTS.lr_floor) -> float:
    """Cosine schedule from ``base`` to ``floor * base``, a pure function of the epoch (so that a
    resumed run follows exactly the schedule of an uninterrupted one)."""
    return base * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * epoch / max(epochs, 1))))


def planning_loss(plan, scene, predictions, weights: PlannerWeights) -> torch.Tensor:
    """The objective's value at the optimized plan, per residual, with the weights detached.

    With the weights attached, minimizing the objective would simply shrink every learnable soft
    weight toward zero; detached, the planning loss trains the predictor's initialisation (and
    predictions) toward plans of low cost, while the weights learn from the imitation loss.
    """
    fixed = {k: v.detach() for k, v in weights.values().items()}
    context = PlannerContext.from_scene(scene, predictions)
    r = weights.objective.objective_residuals(plan.controls, plan.decisions, context, fixed)
    return (r**2).sum(-1).mean() / r.shape[-1]


def planning_scene(batch: Batch, planner: str) -> Scene:
    """The scene the optimizer plans on: the batch's (difflane: it chooses among the lanes), or with
    the lane the expert drove as its only lane (dipp: DIPP's route, given)."""
    return batch.scene if planner == "difflane" else only_lane(batch.scene, batch.expert_alpha)


PREDICTION_LOSS_FUNCTIONS = {"winner-takes-all": prediction_loss, "multi-agent": multi_agent_loss}
"""The prediction losses by their ``--prediction-loss`` name (lanechange.training_config.PREDICTION_LOSSES)."""


def route_imitation_loss(trajectory: torch.Tensor, expert: torch.Tensor) -> torch.Tensor:
    """DIPP's imitation loss: smooth L1 of the plan's (x, y, heading) to the expert's, plus the same
    at the last step."""
    plan, target = trajectory[..., :3], expert[..., :3]
    return F.smooth_l1_loss(plan, target) + F.smooth_l1_loss(plan[:, -1], target[:, -1])


def joint_step(
    model: Predictor,
    weights: PlannerWeights,
    batch: Batch,
    pretrain: bool,
    imitation_only: bool = False,
    loss_weights: LossWeights = DEFAULTS.loss_weights,
    decision: DecisionTarget | None = None,
    planner: str = "difflane",
    prediction: str | None = None,
) -> tuple[StepLosses, dict]:
    """Losses of one batch, summed with ``loss_weights``; in joint mode also the plan (for metrics).
    ``imitation_only`` is the Vanilla-IL baseline: prediction + score + the decision's cross-entropy
    to the expert's. ``decision`` sets the decision loss's target and weighting (default: :class:`DecisionTarget`()).
    ``planner="dipp"`` (``weights`` of DIPP's objective) takes DIPP's prediction loss
    (:func:`lanechange.model.losses.multi_agent_loss`), plans along the expert's lane
    (:func:`planning_scene`), with DIPP's imitation loss (:func:`route_imitation_loss`) and no decision loss.
    ``prediction`` names the prediction loss (:data:`PREDICTION_LOSS_FUNCTIONS`); None: the planner's own."""
    decision = decision if decision is not None else DecisionTarget()
    scene = batch.scene
    out = model(scene)
    l_pred, best_k = PREDICTION_LOSS_FUNCTIONS[prediction_loss_of(planner, prediction)](out, scene)
    l_score = score_loss(out, best_k)
    parts = {"prediction": l_pred, "score": l_score}
    info: dict = {}
    if imitation_only:
        parts["decision"] = decision.loss(out, batch)
    elif not pretrain:
        ml = out.most_likely()
        preds = ml.neighbor_futures
        plan_scene = planning_scene(batch, planner)
        plan = solve(plan_scene, preds, ml.ego_controls, ml.decision_probs, weights, mode="train")
        if planner == "difflane":
            parts["decision"] = decision.loss(ml.decision_logits, batch, plan.alpha_star.detach())
            parts["imitation"] = F.smooth_l1_loss(plan.trajectory[..., :2], scene.ego_future[..., :2])
        else:
            parts["imitation"] = route_imitation_loss(plan.trajectory, scene.ego_future)
        parts["planning"] = planning_loss(plan, plan_scene, preds, weights)
        info["plan"] = plan
    lambdas = loss_weights.as_dict()
    total = sum(lambdas[k] * v for k, v in parts.items())
    return StepLosses(total, {k: float(v.detach()) for k, v in parts.items()}), info


def decision_head_step(
    model: Predictor, batch: Batch, decision: DecisionTarget, loss_weights: LossWeights = DEFAULTS.loss_weights
) -> StepLosses:
    """The decision loss of one batch alone, of the most likely future's logits (``--train-only decision-head``)."""
    loss = decision.loss(model(batch.scene).most_likely().decision_logits, batch)
    return StepLosses(loss_weights.decision * loss, {"decision": float(loss.detach())})


def trained_parameters(model: Predictor, weights: PlannerWeights, train_only: str) -> list[torch.nn.Parameter]:
    """The parameters a run updates: all of the model's and the cost weights', or (``decision-head``) the
    decision head's alone, every other one frozen (``requires_grad`` False)."""
    if train_only == "all":
        return list(model.parameters()) + list(weights.parameters())
    for p in (*model.parameters(), *weights.parameters()):
        p.requires_grad_(False)
    head = list(model.decision_decoder.parameters())
    for p in head:
        p.requires_grad_(True)
    return head


def set_training_mode(model: Predictor, train_only: str) -> None:
    """Training mode for the parts being trained; the frozen parts of a ``decision-head`` run in eval mode (no dropout)."""
    model.train(train_only == "all")
    model.decision_decoder.train()


@torch.no_grad()
def validate(
    model: Predictor,
    weights: PlannerWeights,
    data: SceneDataset | ShardStream,
    batch_size: int,
    max_batches: int | None = None,
    device: torch.device | None = None,
    label: str = "expert",
    planner: str = "difflane",
) -> dict[str, float]:
    """ADE/FDE of the most likely future, planning error at 1/3/5 s of the optimized plan
    (inference mode), decision accuracy of alpha* against the expert (and, for another ``label``,
    of alpha* and the initial decision against it; not for ``planner="dipp"``, whose lane is the
    expert's), convergence; the batches moved to ``device`` where one is given."""
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    for i, batch in enumerate(data.batches(batch_size)):
        if max_batches is not None and i >= max_batches:
            break
        if device is not None:
            batch = batch.to(device)
        scene = batch.scene
        out = model(scene)
        metrics = {k: v for k, v in ade_fde(out, scene).items() if not k.endswith("_count")}
        ml = out.most_likely()
        d0 = ml.decision_probs
        plan = solve(planning_scene(batch, planner), ml.neighbor_futures, ml.ego_controls, d0, weights, mode="infer")
        err = torch.linalg.vector_norm(plan.trajectory[..., :2] - scene.ego_future[..., :2], dim=-1)
        b = len(batch.expert_alpha)
        for h in HORIZONS_S:
            metrics[f"plan_err_{h:g}s"] = float(err[:, int(round(h / 0.1)) - 1].mean())
        metrics["convergence"] = float(plan.converged.float().mean())
        if planner == "difflane":
            metrics["decision_acc"] = float((plan.alpha_star == batch.expert_alpha).float().mean())
            metrics["init_decision_acc"] = float((decision_from_b(d0) == batch.expert_alpha).float().mean())
            if label != "expert":
                target = batch.decision(label)
                metrics[f"decision_acc_{label}"] = float((plan.alpha_star == target).float().mean())
                metrics[f"init_decision_acc_{label}"] = float((decision_from_b(d0) == target).float().mean())
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + float(v) * b
        n += b
    model.train()
    return {k: v / n for k, v in sums.items()}


def run_settings(args: argparse.Namespace) -> dict:
    """The arguments besides the data, the config and ``--epochs`` that change a run's result, as its
    checkpoint stores them (:meth:`TrainSettings.resume_identity`)."""
    return TrainSettings.from_args(args).resume_identity()


def resume_differences(
    state: dict, args: argparse.Namespace, config: PredictorConfig, data_hash: str, source: Path, settings: TrainSettings | None = None
) -> list[str]:
    """``what: checkpoint's != now`` for the data, the config and each setting of the resume identity
    (of ``settings``, default: the arguments')."""
    diffs = []
    if state["data_hash"] != data_hash:
        diffs.append(f"data: {state['data_hash'][:12]} != {data_hash[:12]} ({args.data})")
    changed = config_from_checkpoint(state, source).differences(config)
    if changed:
        diffs.append(f"--config: {state['config_name']!r} != {args.config!r} ({', '.join(changed)})")
    stored = state["settings"]
    settings = settings if settings is not None else TrainSettings.from_args(args)
    identity = settings.resume_identity()
    # a streamed run's checkpoint resumed in memory: --stream differs (the stream's own settings then do not matter)
    extra = {"stream": settings.stream} if "stream" in stored and "stream" not in identity else {}
    defaulted = {k: getattr(DEFAULTS, k) for k in defaulted_fields() if k in stored and k not in identity}  # now the default
    for key, now in {**identity, **extra, **defaulted}.items():
        before = stored.get(key, getattr(DEFAULTS, key) if key in defaulted_fields() else "<not stored>")
        if before != now:
            diffs.append(f"{flag(key)}: {before!r} != {now!r}")
    return diffs


def resume_state(
    ckpt_path: Path, args: argparse.Namespace, config: PredictorConfig, data_hash: str, settings: TrainSettings | None = None
) -> dict:
    """The run's checkpoint, refused in one line where a resume could not continue it exactly with
    these arguments: no optimizer state (an export), no stored settings (an older checkpoint), other
    data, config or settings (all differences listed), or nothing left to train."""
    state = load_checkpoint(ckpt_path)
    missing = [k for k in ("optimizer", "torch_rng") if k not in state]
    if missing:
        raise ModelFileError(
            f"checkpoint {ckpt_path} has no {' or '.join(missing)} (it is an exported checkpoint), so it cannot be resumed; "
            "resume from the run's own checkpoint or start a new run"
        )
    if "settings" not in state:
        raise ModelFileError(
            f"checkpoint {ckpt_path} predates the training settings that checkpoints now store, so a resume cannot check "
            "that it continues the same run; start a new run in another --out"
        )
    diffs = resume_differences(state, args, config, data_hash, ckpt_path, settings)
    if diffs:
        raise UsageError(f"cannot resume {ckpt_path} with other settings than it was trained with (checkpoint != now): " + "; ".join(diffs))
    if state["epoch"] >= args.epochs:
        raise UsageError(
            f"{ckpt_path} has already trained {state['epoch']} epoch(s), so --epochs {args.epochs} leaves nothing to train; "
            f"pass --epochs above {state['epoch']} to continue it"
        )
    return state


def restore_training(state: dict, model: Predictor, weights: PlannerWeights, optimizer: torch.optim.Optimizer, source: Path) -> None:
    """Load a resumed checkpoint's model, cost weights, optimizer state and torch RNG state."""
    load_into(model, state["model"], "model", source)
    load_cost_weights(weights, state, source)
    try:
        optimizer.load_state_dict(state["optimizer"])
    except (RuntimeError, TypeError, ValueError, KeyError) as exc:
        raise ModelFileError(f"checkpoint {source}: key 'optimizer' does not fit this model ({exc})") from None
    for param, slots in optimizer.state.items():
        for name, value in slots.items():
            if isinstance(value, torch.Tensor) and value.dim() and value.shape != param.shape:
                shapes = f"{tuple(value.shape)} for a parameter of {tuple(param.shape)}"
                raise ModelFileError(f"checkpoint {source}: key 'optimizer' holds a {name} of shape {shapes}")
    try:
        torch.set_rng_state(state["torch_rng"])
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ModelFileError(f"checkpoint {source}: key 'torch_rng' is not a torch RNG state ({exc})") from None


def check_export(dest: Path, out: Path) -> None:
    """Refuse an ``--export`` path (or its provenance .json beside it) that cannot be written, or that
    is one of the run's own files, before training starts."""
    provenance = dest.with_suffix(".json")
    own = {(out / name).resolve() for name in ("checkpoint.pt", "history.json")}
    if dest.suffix == ".json" or dest.resolve() in own or provenance.resolve() in own:
        raise UsageError(f"--export {dest} would overwrite the run's checkpoint.pt or history.json, or its own .json; pick models/NAME.pt")
    try:
        ensure_writable_file(dest)
        ensure_writable_file(provenance)
    except UsageError as exc:
        raise UsageError(f"--export {dest}: {exc}") from None


def check_steps(batch_size: int, n_train: int, folder: Path) -> None:
    """Refuse a batch size under which an epoch runs no optimisation step (the incomplete last batch is dropped)."""
    if n_train < batch_size:
        raise UsageError(
            f"--batch-size {batch_size} is larger than the {n_train} training samples in {folder}: the incomplete batch is dropped, "
            f"so no training step would run; pass --batch-size {n_train} or less"
        )


def add_setting(p: ArgumentParser, name: str, **kwargs) -> None:
    """Add the flag of the TrainSettings field ``name``, with the field's default and description."""
    p.add_argument(flag(name), default=getattr(DEFAULTS, name), help=describe(name), **kwargs)


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="python -m lanechange.train", description="Pretrain the predictor, then train it jointly with the optimizer.")
    add_setting(p, "config", choices=list(CONFIGS))
    add_setting(p, "data")
    p.add_argument("--no-verify", action="store_true", help="skip the dataset's content-hash check (every other check stays)")
    p.add_argument("--out", required=True, help="run folder (checkpoint.pt, TensorBoard logs, history.json)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    add_setting(p, "epochs", type=positive_int)
    add_setting(p, "pretrain_epochs", type=nonnegative_int)
    add_setting(p, "batch_size", type=positive_int)
    add_setting(p, "lr", type=positive_float)
    add_setting(p, "seed", type=seed_value)
    add_setting(p, "max_train_batches", type=positive_int)
    add_setting(p, "max_val_batches", type=positive_int)
    p.add_argument("--threads", type=thread_count, default=None, help="torch threads (default: torch's choice); not compared on --resume")
    add_setting(p, "imitation_only", action="store_true")
    add_setting(p, "device", choices=DEVICES)
    add_setting(p, "stream", action="store_true")
    add_setting(p, "shuffle_buffer", type=positive_int)
    add_setting(p, "loader_workers", type=nonnegative_int)
    add_setting(p, "decision_label", choices=list(DECISION_LABELS))
    add_setting(p, "decision_class_weights", choices=list(CLASS_WEIGHTINGS))
    add_setting(p, "decision_focal_gamma", type=focal_gamma)
    add_setting(p, "decision_lane_end", action="store_true")
    add_setting(p, "train_only", choices=list(TRAINED_PARTS))
    add_setting(p, "planner", choices=list(PLANNERS))
    add_setting(p, "prediction_loss", choices=list(PREDICTION_LOSSES))
    p.add_argument("--init-from", default=None, help="start from this checkpoint's model and cost weights (fine-tuning; new optimizer)")
    p.add_argument("--export", default=None, help="at the end, copy the checkpoint here with a provenance .json beside it")
    return p


def check_trained_part(settings: TrainSettings, args: argparse.Namespace) -> None:
    """Refuse a decision-head run without a model to start from, or as the Vanilla-IL baseline, and
    ``--planner dipp`` on a run that trains no optimizer."""
    if settings.planner != DEFAULTS.planner and (settings.imitation_only or settings.train_only != "all"):
        other = "--imitation-only" if settings.imitation_only else f"--train-only {settings.train_only}"
        raise UsageError(f"--planner {settings.planner} and {other} exclude each other: {other} trains no optimizer")
    if settings.train_only == "all":
        return
    if args.imitation_only:
        raise UsageError(f"--train-only {settings.train_only} and --imitation-only exclude each other (the baseline trains every part)")
    if not args.init_from and not args.resume:
        raise UsageError(f"--train-only {settings.train_only} needs --init-from CHECKPOINT: the model whose decision head it retrains")


def check_planner(settings: TrainSettings, parent: dict | None, source: str | None) -> None:
    """Refuse a parent model (``--init-from``) of another planner than ``--planner``."""
    if parent is not None and planner_of(parent) != settings.planner:
        raise UsageError(
            f"--init-from {source} holds cost weights of the {planner_of(parent)} planner, not of --planner {settings.planner}; "
            f"pass --planner {planner_of(parent)} or start from a {settings.planner} model"
        )


def check_stream_settings(settings: TrainSettings) -> None:
    """Refuse the stream's own settings on a run that does not stream (they would change nothing)."""
    given = [flag(k) for k in ("shuffle_buffer", "loader_workers") if getattr(settings, k) != getattr(DEFAULTS, k)]
    if given and not settings.stream:
        raise UsageError(
            f"{' and '.join(given)} only apply with --stream (the in-memory dataset has no stream); add --stream or leave them out"
        )


def check_world(settings: TrainSettings, world: World) -> None:
    """Refuse a batch that the ranks cannot share equally."""
    if settings.batch_size % world.size:
        raise UsageError(
            f"--batch-size {settings.batch_size} does not divide among the {world.size} training processes (WORLD_SIZE); "
            f"pass a multiple of {world.size}: each process takes batch_size / {world.size} samples of every batch"
        )


def check_decision_settings(settings: TrainSettings) -> None:
    """Refuse, before any data is read, a decision label the dataset lacks and class weights on a stream."""
    if settings.decision_label != DEFAULTS.decision_label:  # the expert's label: every dataset has it
        require_label(load_manifest(Path(settings.data)), settings.decision_label, Path(settings.data))
    if settings.decision_class_weights != "none" and settings.stream:
        raise UsageError("--decision-class-weights balanced needs the training split in memory to count the labels; leave out --stream")


def decision_target(settings: TrainSettings, train_data: SceneDataset | ShardStream) -> tuple[DecisionTarget, dict]:
    """The decision loss's target and weighting, and what the provenance records of them (the class
    weights are the inverse frequencies of the label on the whole training split, computed once)."""
    record: dict = {
        "label": settings.decision_label,
        "class_weights": settings.decision_class_weights,
        "focal_gamma": settings.decision_focal_gamma,
    }
    weights = None
    if settings.decision_class_weights == "balanced":
        alpha = torch.from_numpy(label_array(train_data.arrays, settings.decision_label).astype(np.int64))
        weights = inverse_frequency_weights(alpha)
        counts = torch.bincount(alpha + 1, minlength=3)
        record["class_counts"] = dict(zip(("-1", "0", "1"), map(int, counts), strict=True))
        record["class_weight_values"] = dict(zip(("-1", "0", "1"), map(float, weights), strict=True))
    return DecisionTarget(settings.decision_label, weights, settings.decision_focal_gamma), record


def open_training_data(settings: TrainSettings, world: World, verify: bool) -> tuple:
    """(train, val, hash check): in memory, verified in full (lanechange.data); or with ``--stream``
    this rank's ShardStream of the training split, the validation split streamed by rank 0 alone, and
    on rank 0 the content hash computed in the background (lanechange.data_stream)."""
    root = Path(settings.data)
    if not settings.stream:
        train_data, val_data = open_dataset(root, ("train", "val"), verify_hash=verify)
        return train_data, val_data, None
    train_data = ShardStream(
        root, "train", seed=settings.seed, shuffle_buffer=settings.shuffle_buffer, rank=world.rank, world_size=world.size
    )
    val_data = ShardStream(root, "val", shuffle=False)
    hash_check = ContentHashCheck(root, train_data.manifest) if verify and world.main else None
    return train_data, val_data, hash_check


def epoch_batches(train_data: SceneDataset | ShardStream, settings: TrainSettings, epoch: int, world: World):
    """This rank's training batches of ``epoch``: its slice of each of the epoch's global batches in
    memory; with ``--stream``, batches of batch_size / world_size from its part of the stream."""
    if isinstance(train_data, ShardStream):
        train_data.set_epoch(epoch)
        return train_data.epoch_batches(settings.batch_size // world.size, settings.loader_workers)
    seed = settings.seed * 1000 + epoch
    return train_data.batches(settings.batch_size, shuffle=True, seed=seed, drop_last=True, rank=world.rank, world_size=world.size)


def batches_per_epoch(train_data: SceneDataset | ShardStream, settings: TrainSettings, world: World) -> int:
    """The optimisation steps of an epoch, the same on every rank (at most ``--max-train-batches``)."""
    if isinstance(train_data, ShardStream):
        n = train_data.rank_samples() // (settings.batch_size // world.size)
    else:
        n = math.ceil(len(train_data) / settings.batch_size)
    return min(n, settings.max_train_batches) if settings.max_train_batches else n


def mean_losses(losses: StepLosses, world: World) -> StepLosses:
    """The step's losses averaged over the ranks (the global batch's, for logging and the finiteness
    check every rank must agree on); ``losses`` itself in a single process."""
    if not world.distributed:
        return losses
    names = list(losses.parts)
    local = torch.tensor([float(losses.total.detach()), *(losses.parts[k] for k in names)], dtype=torch.float64)
    device = losses.total.device
    mean = mean_over_ranks(local.to(device), world).cpu()
    return StepLosses(mean[0], {k: float(v) for k, v in zip(names, mean[1:], strict=True)})


def rank_seed(seed: int, epoch: int, world: World) -> None:
    """Under torchrun, seed torch (dropout) per rank and epoch, so ranks draw different masks and a
    resumed run draws what an uninterrupted one would; a single process keeps its one stream."""
    if world.distributed:
        torch.manual_seed(int(np.random.SeedSequence([seed, epoch, world.rank]).generate_state(1, np.uint64)[0] >> 1))


def on_cpu(obj):
    """``obj`` with every tensor in it copied to the CPU (a checkpoint that loads on any device)."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: on_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(on_cpu(v) for v in obj)
    return obj


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    world = world_from_env()
    device = resolve_device(args.device, world)
    try:
        start(world, device)
        return train(args, argv, world, device)
    finally:
        stop()


def train(args: argparse.Namespace, argv: list[str] | None, world: World, device: torch.device) -> int:
    """The run of parsed arguments, as this rank of ``world`` on ``device`` (rank 0 writes every file)."""
    settings = dataclasses.replace(TrainSettings.from_args(args), world_size=world.size)
    check_trained_part(settings, args)
    if not args.imitation_only and settings.train_only == "all" and args.pretrain_epochs > args.epochs:
        raise UsageError(f"--pretrain-epochs {args.pretrain_epochs} is more than --epochs {args.epochs}")
    check_stream_settings(settings)
    check_world(settings, world)
    check_decision_settings(settings)
    if args.export and world.main:
        check_export(Path(args.export), Path(args.out))
    if args.threads:
        torch.set_num_threads(args.threads)
    data_root = Path(args.data)
    train_data, val_data, hash_check = open_training_data(settings, world, verify=not args.no_verify)
    manifest = train_data.manifest
    decision, decision_record = decision_target(settings, train_data)
    out = ensure_writable_dir(args.out) if world.main else Path(args.out)
    ckpt_path = out / "checkpoint.pt"
    config = dataclasses.replace(CONFIGS[args.config], decision_lane_end=settings.decision_lane_end)
    parent = load_checkpoint(args.init_from) if args.init_from else None
    check_planner(settings, parent, args.init_from)

    torch.manual_seed(settings.seed)
    model = Predictor(config)
    weights = planner_weights(settings.planner)
    if parent is not None and not args.resume:
        init_model, init_weights = model_from_checkpoint(parent, source=args.init_from)
        if config.decision_lane_end and not init_model.config.decision_lane_end:
            init_model = with_lane_end_inputs(init_model)
        if init_model.config != config:
            hint = "; its decision head reads the lane end: pass --decision-lane-end" if init_model.config.decision_lane_end else ""
            differences = "; ".join(init_model.config.differences(config))
            raise UsageError(f"--init-from {args.init_from}: its config does not match --config {args.config} ({differences}){hint}")
        model.load_state_dict(init_model.state_dict())
        weights.load_state_dict(init_weights.state_dict())
    model.to(device)
    weights.to(device)
    params = trained_parameters(model, weights, settings.train_only)
    optimizer = torch.optim.Adam(params, lr=settings.lr)
    start_epoch, history = 0, []
    if args.resume:
        state = resume_state(ckpt_path, args, config, manifest["content_hash"], settings)
        restore_training(state, model, weights, optimizer, ckpt_path)
        start_epoch, history = state["epoch"], state["history"]
        if world.main:
            print(f"resuming {ckpt_path} after epoch {start_epoch}", file=sys.stderr)
    elif ckpt_path.exists():
        raise UsageError(f"{ckpt_path} exists; pass --resume to continue it or choose another --out")
    if isinstance(train_data, ShardStream):
        check_steps(settings.batch_size, train_data.rank_samples() * world.size, data_root / "train")
    else:
        check_steps(settings.batch_size, len(train_data), data_root / "train")

    writer = None
    if world.main:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"))
    meta = run_provenance(
        "lanechange.train",
        argv,
        seed=settings.seed,
        data=str(data_root),
        data_hash=manifest["content_hash"],
        data_hash_verified=not args.no_verify if settings.stream else train_data.hash_verified,
        train_samples=len(train_data),
        val_samples=len(val_data),
        train_settings=settings.to_dict(),
        world_size=world.size,
        device=str(device),
        **({"decision_loss": decision_record} if decision_record != DEFAULT_DECISION_RECORD else {}),
        **({"init_from": {"checkpoint": str(args.init_from), "data_hash": parent["data_hash"]}} if parent is not None else {}),
    )

    def fail(message: str) -> TrainingError:
        if writer is not None:
            writer.close()
        return TrainingError(message)

    n_batches = batches_per_epoch(train_data, settings, world)
    run_start = time.perf_counter()
    for epoch in range(start_epoch, settings.epochs):
        pretrain = epoch < settings.pretrain_epochs or settings.imitation_only
        phase = "imitation" if settings.imitation_only else "pretrain" if pretrain else "joint"
        if settings.train_only != "all":
            phase = settings.train_only
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(settings.lr, epoch, settings.epochs, settings.lr_floor)
        set_training_mode(model, settings.train_only)
        rank_seed(settings.seed, epoch, world)
        sums: dict[str, float] = {}
        skipped = 0
        bar = progress_bar(total=n_batches, desc=f"epoch {epoch + 1}/{settings.epochs} {phase}", unit="batch", disable=not world.main)
        for i, batch in enumerate(epoch_batches(train_data, settings, epoch, world)):
            if i >= n_batches:
                break
            batch = batch.to(device)
            if settings.train_only == "all":
                losses, _ = joint_step(
                    model,
                    weights,
                    batch,
                    pretrain,
                    settings.imitation_only,
                    settings.loss_weights,
                    decision,
                    settings.planner,
                    settings.prediction_loss_name(),
                )
            else:
                losses = decision_head_step(model, batch, decision, settings.loss_weights)
            reported = mean_losses(losses, world)
            if not torch.isfinite(reported.total):
                kept = f"the last good checkpoint {ckpt_path} is kept"
                raise fail(f"non-finite loss at epoch {epoch + 1} batch {i} ({reported.parts}); {kept}")
            optimizer.zero_grad(set_to_none=True)
            losses.total.backward()
            average_gradients(params, world)
            grad_norm = torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
            if not torch.isfinite(grad_norm):  # skip the update, keep the parameters finite
                skipped += 1
                if skipped > settings.max_skipped_steps:
                    kept = f"the last good checkpoint {ckpt_path} is kept"
                    raise fail(f"{skipped} steps with non-finite gradients in epoch {epoch + 1}; {kept}")
                continue
            optimizer.step()
            for k, v in reported.parts.items():
                sums[k] = sums.get(k, 0.0) + v
            sums["total"] = sums.get("total", 0.0) + float(reported.total.detach())
            bar.update(1)
            bar.set_postfix(loss=f"{sums['total'] / (i + 1):.3f}")
        bar.close()
        if hash_check is not None and epoch == start_epoch:
            hash_check.check()
            train_data.hash_verified = val_data.hash_verified = True
        if not world.main:
            continue
        train_metrics = {f"train/{k}": v / max(n_batches, 1) for k, v in sums.items()}
        val_device = None if device.type == "cpu" else device
        val = validate(
            model, weights, val_data, settings.batch_size, settings.max_val_batches, val_device, settings.decision_label, settings.planner
        )
        val_metrics = {f"val/{k}": v for k, v in val.items()}
        w = {f"weights/{k}": float(v.detach()) for k, v in weights.values().items() if k in weights.soft_names}
        record = {
            "epoch": epoch + 1,
            "phase": phase,
            "lr": optimizer.param_groups[0]["lr"],
            "skipped_steps": skipped,
            **train_metrics,
            **val_metrics,
            **w,
            "wall_s": time.perf_counter() - run_start,
        }
        history.append(record)
        for k, v in record.items():
            if isinstance(v, float):
                writer.add_scalar(k, v, epoch + 1)
        writer.flush()
        tqdm.write(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in record.items()}))
        state = {
            "format": CHECKPOINT_FORMAT,
            "model": model.state_dict(),
            "weights": weights.state_dict(),
            "optimizer": optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "epoch": epoch + 1,
            "config": config.to_dict(),
            "config_name": args.config,
            "data_hash": manifest["content_hash"],
            "settings": {**settings.resume_identity(), "epochs": settings.epochs},
            "history": history,
            "meta": meta,
            "planner": settings.planner,
        }
        save_checkpoint(ckpt_path, state if device.type == "cpu" else on_cpu(state))
        (out / "history.json").write_text(json.dumps({"meta": meta, "history": history}, indent=1))
    if not world.main:
        return 0
    writer.close()
    if args.export:
        export_checkpoint(ckpt_path, Path(args.export))
    print(f"done: {ckpt_path}")
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    run_cli(main)

"""Training: pretraining on prediction, then joint training through the optimizer (Algorithm 1).

    python -m lanechange.train --config small --data data/synth --out runs/NAME [--resume]

Reads ``DATA/train`` and ``DATA/val`` (see lanechange.data). Epochs ``< --pretrain-epochs`` use
lambda1 * prediction + lambda2 * score (Eq. 24). Later epochs initialise the optimizer with the
most likely future's neighbour predictions, its ego controls and its decision probabilities, solve
in training mode (beta 0.4, 2 Gauss-Newton iterations, unrolled), and add
lambda3 * decision (cross-entropy of the initial decision to the optimizer's alpha*) +
lambda4 * imitation (smooth L1 of the optimized plan to the expert) + lambda5 * planning (the
objective's value per residual, evaluated with the cost weights detached: see ``planning_loss``).

Each epoch writes ``OUT/checkpoint.pt`` atomically (write, then rename), holding the model, the
cost weights, the optimizer state, the epoch, the config, the data manifest's hash and
the metric history; ``--resume`` continues from it exactly. A non-finite loss stops the run and
keeps the last good checkpoint.
"""

from __future__ import annotations

import argparse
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

import lanechange
from lanechange.cli import CleanFailure, UsageError, ensure_writable_dir, git_commit, run_cli
from lanechange.data import Batch, DatasetError, SceneDataset, open_dataset
from lanechange.model import CONFIGS, Predictor, PredictorConfig
from lanechange.model.losses import ade_fde, decision_loss, prediction_loss, score_loss
from lanechange.planner import PlannerContext, PlannerWeights, decision_from_b, objective_residuals, solve

LAMBDAS = {"prediction": 0.5, "score": 1.0, "decision": 1.0, "imitation": 1.0, "planning": 0.1}
HORIZONS_S = (1.0, 3.0, 5.0)
CHECKPOINT_FORMAT = 1
MAX_SKIPPED_STEPS = 20  # non-finite gradient steps tolerated per epoch


class TrainingError(CleanFailure):
    """A run that cannot go on (e.g. a non-finite loss); the last good checkpoint is kept."""


@dataclass
class StepLosses:
    total: torch.Tensor
    parts: dict[str, float]


def learning_rate(base: float, epoch: int, epochs: int, floor: float = 0.1) -> float:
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
    r = objective_residuals(plan.controls, plan.decisions, PlannerContext.from_scene(scene, predictions), fixed)
    return (r**2).sum(-1).mean() / r.shape[-1]


def joint_step(
    model: Predictor, weights: PlannerWeights, batch: Batch, pretrain: bool, imitation_only: bool = False
) -> tuple[StepLosses, dict]:
    """Losses of one batch; in joint mode also the plan (for metrics). ``imitation_only`` is the
    Vanilla-IL baseline: prediction + score + the decision's cross-entropy to the expert's."""
    scene = batch.scene
    out = model(scene)
    l_pred, best_k = prediction_loss(out, scene)
    l_score = score_loss(out, best_k)
    parts = {"prediction": l_pred, "score": l_score}
    info: dict = {}
    if imitation_only:
        parts["decision"] = decision_loss(out, batch.expert_alpha, lane_mask=scene.lane_mask)
    elif not pretrain:
        ml = out.most_likely()
        preds = ml.neighbor_futures
        plan = solve(scene, preds, ml.ego_controls, ml.decision_probs, weights, mode="train")
        parts["decision"] = decision_loss(ml.decision_logits, plan.alpha_star.detach(), lane_mask=scene.lane_mask)
        parts["imitation"] = F.smooth_l1_loss(plan.trajectory[..., :2], scene.ego_future[..., :2])
        parts["planning"] = planning_loss(plan, scene, preds, weights)
        info["plan"] = plan
    total = sum(LAMBDAS[k] * v for k, v in parts.items())
    return StepLosses(total, {k: float(v.detach()) for k, v in parts.items()}), info


@torch.no_grad()
def validate(
    model: Predictor, weights: PlannerWeights, data: SceneDataset, batch_size: int, max_batches: int | None = None
) -> dict[str, float]:
    """ADE/FDE of the most likely future, planning error at 1/3/5 s of the optimized plan
    (inference mode), decision accuracy of alpha* against the expert, convergence."""
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    for i, batch in enumerate(data.batches(batch_size)):
        if max_batches is not None and i >= max_batches:
            break
        scene = batch.scene
        out = model(scene)
        metrics = {k: v for k, v in ade_fde(out, scene).items() if not k.endswith("_count")}
        ml = out.most_likely()
        d0 = ml.decision_probs
        plan = solve(scene, ml.neighbor_futures, ml.ego_controls, d0, weights, mode="infer")
        err = torch.linalg.vector_norm(plan.trajectory[..., :2] - scene.ego_future[..., :2], dim=-1)
        b = len(batch.expert_alpha)
        for h in HORIZONS_S:
            metrics[f"plan_err_{h:g}s"] = float(err[:, int(round(h / 0.1)) - 1].mean())
        metrics["decision_acc"] = float((plan.alpha_star == batch.expert_alpha).float().mean())
        metrics["init_decision_acc"] = float((decision_from_b(d0) == batch.expert_alpha).float().mean())
        metrics["convergence"] = float(plan.converged.float().mean())
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + float(v) * b
        n += b
    model.train()
    return {k: v / n for k, v in sums.items()}


def save_checkpoint(path: Path, state: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def load_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint safely (``weights_only=True``); a clear error if missing or unreadable."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"no checkpoint at {path}; train one with `python -m lanechange.train --config small --data data/synth --out runs/NAME`"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise UsageError(f"cannot read checkpoint {path}: {exc}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise UsageError(f"{path} is not a lanechange checkpoint (format {CHECKPOINT_FORMAT})")
    return state


def model_from_checkpoint(state: dict, expect: PredictorConfig | None = None) -> tuple[Predictor, PlannerWeights]:
    """Rebuild the predictor and the cost weights; refuses a config that differs from ``expect``."""
    config = PredictorConfig.from_dict(state["config"])
    if expect is not None and config != expect:
        raise UsageError("checkpoint config does not match: " + "; ".join(config.differences(expect)))
    model = Predictor(config)
    weights = PlannerWeights()
    try:
        model.load_state_dict(state["model"])
        weights.load_state_dict(state["weights"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1].strip()
        raise UsageError(
            f"checkpoint does not fit this version of the model or planner ({first}); retrain it with `python -m lanechange.train`"
        ) from None
    model.eval()
    return model, weights


def export_checkpoint(ckpt_path: Path, dest: Path) -> None:
    """Copy a finished run's checkpoint without optimizer state, and write its provenance beside it."""
    state = load_checkpoint(ckpt_path)
    slim = {k: v for k, v in state.items() if k not in ("optimizer", "torch_rng")}
    dest.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(dest, slim)
    provenance = {**state["meta"], "epochs": state["epoch"], "config_name": state["config_name"], "final": state["history"][-1]}
    dest.with_suffix(".json").write_text(json.dumps(provenance, indent=1) + "\n")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m lanechange.train", description="Pretrain the predictor, then train it jointly with the optimizer."
    )
    p.add_argument("--config", default="small", help=f"model size ({', '.join(CONFIGS)}); default small")
    p.add_argument("--data", default="data/synth", help="dataset folder with train/ and val/ (from lanechange.datagen); default data/synth")
    p.add_argument("--no-verify", action="store_true", help="skip the dataset's content-hash check (every other check stays)")
    p.add_argument("--out", required=True, help="run folder (checkpoint.pt, TensorBoard logs, history.json)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--epochs", type=int, default=20, help="total epochs; default 20 (as in the paper)")
    p.add_argument("--pretrain-epochs", type=int, default=3, help="epochs of pretraining first; default 3")
    p.add_argument("--batch-size", type=int, default=32, help="default 32")
    p.add_argument("--lr", type=float, default=2e-4, help="Adam learning rate; default 2e-4")
    p.add_argument("--seed", type=int, default=0, help="default 0")
    p.add_argument("--max-train-batches", type=int, default=None, help="cap batches per epoch (quick runs)")
    p.add_argument("--max-val-batches", type=int, default=None, help="cap validation batches")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument(
        "--imitation-only",
        action="store_true",
        help="Vanilla IL baseline: every epoch trains prediction, score and the decision against the expert; no optimizer",
    )
    p.add_argument("--export", default=None, help="at the end, copy the checkpoint here with a provenance .json beside it")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.config not in CONFIGS:
        raise UsageError(f"unknown config '{args.config}'; valid: {', '.join(CONFIGS)}")
    if args.epochs < 1 or args.batch_size < 1 or not (args.imitation_only or 0 <= args.pretrain_epochs <= args.epochs):
        raise UsageError("need --epochs >= 1, 0 <= --pretrain-epochs <= --epochs and --batch-size >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    data_root = Path(args.data)
    try:
        train_data, val_data = open_dataset(data_root, ("train", "val"), verify_hash=not args.no_verify)
        manifest = train_data.manifest
    except DatasetError as exc:
        raise UsageError(str(exc)) from None
    out = ensure_writable_dir(args.out)
    ckpt_path = out / "checkpoint.pt"
    config = CONFIGS[args.config]

    torch.manual_seed(args.seed)
    model = Predictor(config)
    weights = PlannerWeights()
    params = list(model.parameters()) + list(weights.parameters())
    optimizer = torch.optim.Adam(params, lr=args.lr)
    start_epoch, history = 0, []
    if args.resume:
        state = load_checkpoint(ckpt_path)
        if state["data_hash"] != manifest["content_hash"]:
            raise UsageError(
                f"{ckpt_path} was trained on data {state['data_hash'][:12]}, but {data_root} is {manifest['content_hash'][:12]}"
            )
        stored = PredictorConfig.from_dict(state["config"])
        if stored != config:
            raise UsageError("checkpoint config does not match --config: " + "; ".join(stored.differences(config)))
        model.load_state_dict(state["model"])
        weights.load_state_dict(state["weights"])
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        start_epoch, history = state["epoch"], state["history"]
        print(f"resuming {ckpt_path} after epoch {start_epoch}", file=sys.stderr)
    elif ckpt_path.exists():
        raise UsageError(f"{ckpt_path} exists; pass --resume to continue it or choose another --out")

    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(out / "tb"))
    meta = {
        "command": "python -m lanechange.train " + " ".join(sys.argv[1:] if argv is None else argv),
        "git_commit": git_commit(),
        "lanechange_version": lanechange.__version__,
        "seed": args.seed,
        "data": str(data_root),
        "data_hash": manifest["content_hash"],
        "train_samples": len(train_data),
        "val_samples": len(val_data),
    }
    n_batches = math.ceil(len(train_data) / args.batch_size)
    if args.max_train_batches:
        n_batches = min(n_batches, args.max_train_batches)
    run_start = time.perf_counter()
    for epoch in range(start_epoch, args.epochs):
        pretrain = epoch < args.pretrain_epochs or args.imitation_only
        phase = "imitation" if args.imitation_only else "pretrain" if pretrain else "joint"
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(args.lr, epoch, args.epochs)
        model.train()
        sums: dict[str, float] = {}
        skipped = 0
        bar = tqdm(total=n_batches, desc=f"epoch {epoch + 1}/{args.epochs} {phase}", unit="batch", disable=None)
        for i, batch in enumerate(train_data.batches(args.batch_size, shuffle=True, seed=args.seed * 1000 + epoch, drop_last=True)):
            if i >= n_batches:
                break
            losses, _ = joint_step(model, weights, batch, pretrain, args.imitation_only)
            if not torch.isfinite(losses.total):
                writer.close()
                raise TrainingError(
                    f"non-finite loss at epoch {epoch + 1} batch {i} ({losses.parts}); the last good checkpoint {ckpt_path} is kept"
                )
            optimizer.zero_grad(set_to_none=True)
            losses.total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, 5.0)
            if not torch.isfinite(grad_norm):  # skip the update, keep the parameters finite
                skipped += 1
                if skipped > MAX_SKIPPED_STEPS:
                    writer.close()
                    raise TrainingError(
                        f"{skipped} steps with non-finite gradients in epoch {epoch + 1}; the last good checkpoint {ckpt_path} is kept"
                    )
                continue
            optimizer.step()
            for k, v in losses.parts.items():
                sums[k] = sums.get(k, 0.0) + v
            sums["total"] = sums.get("total", 0.0) + float(losses.total.detach())
            bar.update(1)
            bar.set_postfix(loss=f"{sums['total'] / (i + 1):.3f}")
        bar.close()
        train_metrics = {f"train/{k}": v / max(n_batches, 1) for k, v in sums.items()}
        val_metrics = {f"val/{k}": v for k, v in validate(model, weights, val_data, args.batch_size, args.max_val_batches).items()}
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
            "history": history,
            "meta": meta,
        }
        save_checkpoint(ckpt_path, state)
        (out / "history.json").write_text(json.dumps({"meta": meta, "history": history}, indent=1))
    writer.close()
    if args.export:
        export_checkpoint(ckpt_path, Path(args.export))
    print(f"done: {ckpt_path}")
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    run_cli(main)

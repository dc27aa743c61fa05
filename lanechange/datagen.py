"""Synthetic dataset: expert (idm) demonstrations on the testbed, as Scenes with labels.

    python -m lanechange.datagen --scenario mixed --episodes 200 --seed 0 --out data/synth [--workers 2]

Episodes SEED .. SEED+EPISODES-1 are grouped into shards of ``--episodes-per-shard``; the last
``--val-fraction`` of the shards (whole episodes) form the validation split. A shard is written
atomically, so an interrupted run continues from its completed shards when run again with the same
arguments. ``--teacher`` adds the privileged teacher's labels (:func:`teacher_decisions`) and the
first lane change within the horizon (lanechange.data.decision_label) to every sample, with the
planner's default cost weights or, with ``--teacher-weights CKPT``, a trained model's learned
ones; without ``--teacher`` the shards hold the expert's labels only.
``--backend ray [--address ADDR]`` makes the shards in Ray tasks (byte for byte the same; on a
cluster ``--out`` must be a folder every node shares; docs/cluster.md). See lanechange.data for
the format.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from lanechange.backends import add_backend_arguments, backend_from_args, map_unordered
from lanechange.cli import (
    ArgumentParser,
    UsageError,
    ensure_writable_dir,
    fraction_below_one,
    parse_json_object,
    positive_int,
    progress_bar,
    run_cli,
    seed_value,
)
from lanechange.data import (
    MANIFEST_FORMAT,
    NON_SCENE_FIELDS,
    DatasetError,
    decision_from_lanes,
    decision_label,
    file_hash,
    read_shard,
    shard_files,
    split_record,
    write_shard,
)
from lanechange.dynamics import controls_from_states
from lanechange.errors import CleanFailure
from lanechange.planner import PlannerWeights
from lanechange.provenance import run_provenance
from lanechange.scene import FUTURE_STEPS, STATE_DIM, Scene, constant_velocity_prediction

STANDSTILL_SPEED = 0.5  # m/s
REASON_GAP = 15.0  # m: a leader this close is a reason to stand still
TEACHER_BATCH = 256  # samples per batched teacher solve
TEACHER_BETA = 1.0  # the solver's step size for the teacher: the registered difflane's (agents.difflane.DiffLaneSettings)
TEACHER_LABELS = ["expert", "teacher", "first_change"]


def teacher_predictions(scene: Scene) -> torch.Tensor:
    """The neighbours' ground-truth futures as predictions (B, N, T, 3) = (x, y, heading); a step
    where a neighbour's future is masked (it left the recorded road) takes its constant-velocity
    prediction from now."""
    if scene.neighbor_future is None or scene.neighbor_future_mask is None:
        raise ValueError("the teacher needs the neighbours' ground-truth futures, but the scene has none")
    truth = scene.neighbor_future[..., :3]
    cv = constant_velocity_prediction(scene, steps=truth.shape[2]).to(truth.dtype)
    return torch.where(scene.neighbor_future_mask[..., None], truth, cv)


def teacher_decisions(scene: Scene, weights: PlannerWeights | dict[str, float] | None = None) -> torch.Tensor:
    """(B,) long in {-1, 0, 1}: the privileged teacher's lane for each scene.

    The optimizer (lanechange.planner.solve_lane_starts: one start per available lane, the cheapest
    kept; inference settings with beta :data:`TEACHER_BETA`) from lane keeping and zero controls
    (hold speed and heading), with the neighbours' ground-truth futures as predictions
    (:func:`teacher_predictions`) and the cost weights ``weights`` (None: the planner's defaults,
    so the labels depend on no trained model). Its alpha* is the label. Where two starts end at the
    same cost, the first wins (left before keep before right: solve_lane_starts' order).
    """
    from lanechange.planner import SolverSettings, solve_lane_starts

    weights = PlannerWeights(learnable=False) if weights is None else weights
    preds = teacher_predictions(scene)
    dtype = scene.ego_history.dtype
    u0 = torch.zeros(scene.batch_size, preds.shape[2], 2, dtype=dtype)
    keep = torch.zeros(scene.batch_size, 3, dtype=dtype)
    keep[:, 1] = 1.0
    plan = solve_lane_starts(scene, preds, u0, keep, weights, settings=SolverSettings.inference(beta=TEACHER_BETA))
    return plan.alpha_star


def teacher_labels(arrays: dict[str, np.ndarray], weights: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """The label fields ``datagen --teacher`` adds to a shard's arrays: ``teacher_decision`` (solved
    in batches of :data:`TEACHER_BATCH`, with the cost ``weights``) and ``first_change_decision``,
    both int8 (S,)."""
    n = len(arrays["expert_alpha"])
    teacher = np.zeros(n, dtype=np.int8)
    for i in range(0, n, TEACHER_BATCH):
        scene = Scene.from_numpy({k: a[i : i + TEACHER_BATCH] for k, a in arrays.items() if k not in NON_SCENE_FIELDS})
        teacher[i : i + TEACHER_BATCH] = teacher_decisions(scene, weights).numpy()
    return {"teacher_decision": teacher, "first_change_decision": decision_label(arrays["expert_lanes"]).astype(np.int8)}


def _future_block(states: list[dict], vehicles: list, t: int, frame, to_rh) -> tuple[np.ndarray, np.ndarray]:
    """Futures (len(vehicles), T, 5) in the ego frame at t, and masks (len, T)."""
    fut = np.zeros((len(vehicles), FUTURE_STEPS, STATE_DIM))
    mask = np.zeros((len(vehicles), FUTURE_STEPS), dtype=bool)
    for i, v in enumerate(vehicles):
        rows = [states[t + k].get(v) for k in range(1, FUTURE_STEPS + 1)]
        ok = np.array([r is not None for r in rows])
        if ok.any():
            arr = np.array([r if r is not None else (0.0,) * 5 for r in rows])
            fut[i] = frame.states_to_ego(to_rh(arr)) * ok[:, None]
            mask[i] = ok
    return fut, mask


def episode_samples(scenario: str, config: dict, seed: int, stride: int) -> tuple[list[dict], int]:
    """Run the expert for one episode; return its samples (dicts of arrays) and the number dropped."""
    from envs.scene_extraction import ego_frame, scene_from_env, to_right_handed
    from lanechange.harness import make_agent_env

    agent, env = make_agent_env("idm", scenario, config)
    obs, info = env.reset(seed=seed)
    agent.reset(env)
    u = env.unwrapped
    states: list[dict] = []
    lanes: list[int] = []
    snapshots: dict[int, tuple] = {}
    infos = [info]
    done = False
    while True:
        t = len(states)
        states.append({v: (v.position[0], v.position[1], v.heading, v.velocity[0], v.velocity[1]) for v in u.road.vehicles})
        lanes.append(u.vehicle.lane_index[2])
        if t % stride == 0:
            scene, vehicles = scene_from_env(env, return_vehicles=True)
            snapshots[t] = (scene, vehicles, ego_frame(env), u.vehicle)
        if done:
            break
        obs, _, terminated, truncated, info = env.step(agent.act(env, obs))
        infos.append(info)
        done = terminated or truncated
    env.close()
    samples, dropped = [], 0
    for t, (scene, vehicles, frame, ego) in snapshots.items():
        if t + FUTURE_STEPS >= len(states):
            continue
        ego_fut, ego_mask = _future_block(states, [ego], t, frame, to_right_handed)
        if not ego_mask.all():
            continue
        nb_fut = np.zeros((scene.neighbor_history.shape[1], FUTURE_STEPS, STATE_DIM))
        nb_mask = np.zeros((scene.neighbor_history.shape[1], FUTURE_STEPS), dtype=bool)
        if vehicles:
            f, m = _future_block(states, vehicles, t, frame, to_right_handed)
            nb_fut[: len(vehicles)], nb_mask[: len(vehicles)] = f, m
        speeds = np.hypot(ego_fut[0, :, 3], ego_fut[0, :, 4])
        gap = infos[t].get("gap_m")
        if (
            scene.ego_state[0, 3] < STANDSTILL_SPEED
            and speeds.max() < STANDSTILL_SPEED
            and (gap is None or gap > REASON_GAP)
            and not bool(scene.signal_red[0])
        ):
            dropped += 1
            continue
        now = scene.ego_state[0].numpy().astype(np.float64)
        traj = np.concatenate([now[None], np.stack((ego_fut[0, :, 0], ego_fut[0, :, 1], ego_fut[0, :, 2], speeds), -1)])
        controls = controls_from_states(torch.from_numpy(traj)[None])[0].numpy()
        rel = np.clip(np.array(lanes[t + 1 : t + 1 + FUTURE_STEPS]) - lanes[t], -1, 1)
        sample = {k: v[0] for k, v in scene.to_numpy().items()}
        sample.update(
            ego_future=ego_fut[0].astype(np.float32),
            ego_future_mask=ego_mask[0],
            neighbor_future=nb_fut.astype(np.float32),
            neighbor_future_mask=nb_mask,
            expert_controls=controls.astype(np.float32),
            expert_lanes=rel.astype(np.int8),
            expert_alpha=np.int8(decision_from_lanes(rel)),
            episode_seed=np.int64(seed),
            step=np.int32(t),
        )
        samples.append(sample)
    return samples, dropped


def learned_cost_weights(path: str) -> dict[str, float]:
    """Every cost weight of a checkpoint (e.g. models/difflane-small.pt), by name; ModelFileError
    (one line) for a file that is not a sound checkpoint."""
    from lanechange.model.checkpoint import load_checkpoint, load_cost_weights

    weights = PlannerWeights(learnable=False)
    load_cost_weights(weights, load_checkpoint(path), path)
    return {k: float(v) for k, v in weights.values().items()}


def _shard_task(args: tuple) -> dict:
    path, scenario, config_json, seeds, stride, teacher, teacher_weights = args
    path = Path(path)
    samples, dropped = [], 0
    for seed in seeds:
        s, d = episode_samples(scenario, json.loads(config_json), seed, stride)
        samples += s
        dropped += d
    if not samples:
        return {"path": str(path), "samples": 0, "dropped": dropped, "episodes": len(seeds)}
    arrays = {k: np.stack([s[k] for s in samples]) for k in samples[0]}
    result = {"path": str(path), "samples": len(samples), "dropped": dropped, "episodes": len(seeds)}
    if teacher:
        start = time.perf_counter()
        arrays.update(teacher_labels(arrays, teacher_weights))
        result["teacher_s"] = time.perf_counter() - start
    write_shard(path, arrays)
    return result


def build_parser() -> argparse.ArgumentParser:
    from envs import SCENARIOS

    p = ArgumentParser(prog="python -m lanechange.datagen", description="Record expert (idm) demonstrations as Scene shards.")
    p.add_argument("--scenario", default="mixed", help=f"scenario ({', '.join(SCENARIOS)})")
    p.add_argument("--episodes", type=positive_int, default=200, help="episodes")
    p.add_argument("--seed", type=seed_value, default=0, help="first episode seed")
    p.add_argument("--out", default="data/synth", help="dataset folder")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel processes (at most one per CPU and shard)")
    add_backend_arguments(p, "episodes (one task per shard)")
    p.add_argument("--stride", type=positive_int, default=5, help="policy steps (0.1 s each) between samples of an episode")
    p.add_argument("--episodes-per-shard", type=positive_int, default=10, help="episodes per shard file")
    p.add_argument("--val-fraction", type=fraction_below_one, default=0.1, help="share of shards (whole episodes) for validation")
    p.add_argument("--scenario-config", default=None, help="JSON object of scenario config overrides")
    p.add_argument(
        "--teacher",
        action="store_true",
        help="also label each sample with the privileged teacher's lane and the first lane change within the horizon",
    )
    p.add_argument(
        "--teacher-weights",
        default=None,
        metavar="CKPT",
        help="with --teacher: the cost weights learned by this checkpoint (none: the planner's own)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    from envs import make_env

    args = build_parser().parse_args(argv)
    backend = backend_from_args(args)
    config = parse_json_object(args.scenario_config, "--scenario-config")
    make_env(args.scenario, config).close()  # validates scenario and config before any work
    if args.teacher_weights and not args.teacher:
        raise UsageError("--teacher-weights only applies with --teacher (the teacher's cost weights); add --teacher or leave it out")
    teacher_weights = learned_cost_weights(args.teacher_weights) if args.teacher_weights else None
    out = ensure_writable_dir(args.out)
    run_key = {k: getattr(args, k) for k in ("scenario", "episodes", "seed", "stride", "episodes_per_shard", "val_fraction")}
    run_key["scenario_config"] = config
    if args.teacher:  # absent otherwise, so a dataset made before the option resumes as before
        run_key["teacher"] = True
        if teacher_weights is not None:
            run_key["teacher_weights"] = {
                "checkpoint": args.teacher_weights,
                "sha256": hashlib.sha256(Path(args.teacher_weights).read_bytes()).hexdigest(),
            }
    key_path = out / "run.json"
    if key_path.exists() and json.loads(key_path.read_text()) != run_key:
        raise UsageError(f"{out} holds a dataset made with other arguments ({key_path}); choose another --out or delete it")
    key_path.write_text(json.dumps(run_key, indent=1))

    seeds = list(range(args.seed, args.seed + args.episodes))
    groups = [seeds[i : i + args.episodes_per_shard] for i in range(0, len(seeds), args.episodes_per_shard)]
    n_val = math.ceil(len(groups) * args.val_fraction) if args.val_fraction > 0 and len(groups) > 1 else 0
    tasks, done = [], []
    for i, group in enumerate(groups):
        split = "val" if i >= len(groups) - n_val else "train"
        (out / split).mkdir(exist_ok=True)
        path = out / split / f"shard_{group[0]:07d}.npz"
        if path.exists():
            try:
                arrays = read_shard(path)
                n = len(arrays["expert_alpha"])
                if args.teacher != ("teacher_decision" in arrays):
                    raise DatasetError(f"{path} was not written with these labels")
                if "stop_line_lane_only" not in arrays:
                    raise DatasetError(f"{path} lacks stop_line_lane_only")
                done.append({"path": str(path), "samples": n, "episodes": len(group), "dropped": None})
                continue
            except DatasetError:
                path.unlink()  # a shard cut short by an interruption: redo it
        tasks.append((str(path), args.scenario, json.dumps(config), group, args.stride, args.teacher, teacher_weights))
    if done:
        print(f"resuming: {len(done)} of {len(groups)} shards already complete", file=sys.stderr)
    start = time.perf_counter()
    results = list(done)
    samples_new = 0
    with progress_bar(total=len(seeds), initial=sum(d["episodes"] for d in done), desc="episodes", unit="ep") as bar:

        def collect(res: dict) -> None:
            nonlocal samples_new
            results.append(res)
            samples_new += res["samples"]
            bar.update(res["episodes"])
            bar.set_postfix(samples=sum(r["samples"] for r in results), rate=f"{samples_new / (time.perf_counter() - start):.0f}/s")

        for res in map_unordered(_shard_task, tasks, args.workers, backend):
            collect(res)
    unseen = [r["path"] for r in results if r["samples"] and not Path(r["path"]).is_file()]
    if unseen:  # written by a Ray worker on another machine, to a folder that is not shared with this one
        raise CleanFailure(
            f"{len(unseen)} shard(s) written by the workers are not in {out} here (e.g. {unseen[0]}); "
            "with a Ray cluster, --out must be a folder every node shares"
        )

    splits = {}
    for split in ("train", "val"):
        counts = {Path(r["path"]).name: r["samples"] for r in results if Path(r["path"]).parent.name == split and r["samples"]}
        split_groups = [g for i, g in enumerate(groups) if (i >= len(groups) - n_val) == (split == "val")]
        splits[split] = {
            **split_record(out / split, counts),
            "episode_seeds": [split_groups[0][0], split_groups[-1][-1]] if split_groups else None,
        }
    all_shards = shard_files(out / "train") + shard_files(out / "val")
    manifest = {
        "format": MANIFEST_FORMAT,
        **run_provenance("lanechange.datagen", argv),
        **run_key,
        "expert": "idm",
        "splits": splits,
        "samples": sum(s["samples"] for s in splits.values()),
        "dropped_standstill": sum(r["dropped"] or 0 for r in results),
        "content_hash": file_hash(all_shards),
        "labels": TEACHER_LABELS if args.teacher else ["expert"],
    }
    if args.teacher:
        timed = [r for r in results if "teacher_s" in r]
        seconds, labelled = sum(r["teacher_s"] for r in timed), sum(r["samples"] for r in timed)
        manifest["teacher"] = {
            "solver": f"solve_lane_starts, inference settings, beta {TEACHER_BETA}, from lane keeping and zero controls",
            "predictions": "the neighbours' ground-truth futures",
            "cost_weights": f"learned, from {args.teacher_weights}" if teacher_weights else "the planner's defaults",
            "cost_weight_values": teacher_weights or {k: float(v) for k, v in PlannerWeights(learnable=False).values().items()},
            "seconds_per_1000_samples": round(1000 * seconds / labelled, 2) if labelled else None,
        }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"wrote {manifest['samples']} samples ({splits['train']['samples']} train, {splits['val']['samples']} val) to {out}")
    return 0


if __name__ == "__main__":
    run_cli(main)

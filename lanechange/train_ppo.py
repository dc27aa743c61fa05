"""Train the PPO baseline: stable-baselines3 PPO (MlpPolicy) on the discrete-action testbed.

    python -m lanechange.train_ppo --scenario mixed --timesteps N --out runs/ppo [--envs 2] [--seed 0] \
        [--export models/ppo.zip] [--resume] [--scenario-config '{"duration": 10}']

Action and observation: highway-env's ``DiscreteMetaAction`` (0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT,
3 FASTER, 4 SLOWER) and the testbed's ``LaneObservation`` (a (9, 6) kinematics array). Reward: the
env's own (``LaneChangeEnv._reward``: progress within the lane's limit, a collision penalty and a
speeding penalty); nothing is reshaped here. Truncation at ``duration`` is bootstrapped by SB3.

Seeds. Sub-env ``rank`` (0 .. envs-1) owns a generator seeded with ``seed + rank`` (SB3's
``PPO(seed=seed)`` passes the same ``seed + rank`` to its first reset). Every training episode
resets the scenario with an integer seed drawn from that generator in ``[0, TRAIN_SEED_LIMIT)`` =
``[0, 100000)``; evaluation seeds are ``>= 100000``, and a scenario's traffic is a function of its
seed alone, so no training episode ever meets an evaluation scene. Each episode's seed is logged
(``OUT/episodes.csv``, ``OUT/monitor/*.monitor.csv``). A resumed run mixes the resumed step count
into each generator, so it does not replay the episodes it already trained on.

Writes into OUT:
    run.json                 the arguments and, per invocation, its step range and wall time
    checkpoints/ppo_<steps>_steps.zip   every --checkpoint-freq steps and at the end (``--resume``
                             continues from the latest; Ctrl-C saves one at the last finished update)
    tb/                      TensorBoard logs (``tensorboard --logdir OUT/tb``)
    monitor/                 SB3 Monitor files, one per sub-env
    episodes.csv             every training episode: timesteps, reward, length, episode seed, rank
    learning_curve.csv/.png  per rollout: mean episode reward and length over the last 100 episodes
``--export PATH`` copies the final model there (SB3 zip, loadable with ``PPO.load``) with a
provenance ``PATH.json`` beside it (command, timesteps, wall time, seed, git commit, final reward).
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import re
import shlex
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from lanechange.cli import UsageError, ensure_writable_dir, ensure_writable_file, git_commit, parse_json_object, run_cli

TRAIN_SEED_LIMIT = 100_000  # training episodes use scenario seeds below this; evaluation uses seeds >= it
CURVE_WINDOW = 100  # episodes averaged per learning-curve row (SB3's ep_rew_mean convention)
CHECKPOINT_PREFIX = "ppo"
EPISODE_FIELDS = ["timesteps", "reward", "length", "episode_seed", "rank"]
# arguments a resumed run must share with the run it continues
RUN_IDENTITY = ("scenario", "scenario_config", "envs", "seed", "n_steps", "batch_size", "n_epochs", "learning_rate", "gamma", "net_arch")


# ---------------------------------------------------------------------- environments
class TrainingSeeds(gym.Wrapper):
    """Reset every episode with a scenario seed drawn in ``[0, TRAIN_SEED_LIMIT)`` from this sub-env's
    own generator (seeded with ``seed`` and ``stream``); ``info["episode_seed"]`` carries it."""

    def __init__(self, env: gym.Env, seed: int, stream: int = 0) -> None:
        super().__init__(env)
        self.stream = stream
        self._reseed(seed)
        self.episode_seed = -1

    def _reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng([int(seed), int(self.stream)])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:  # SB3's VecEnv.seed(): seed + rank, the same value the wrapper was built with
            self._reseed(seed)
        self.episode_seed = int(self.rng.integers(0, TRAIN_SEED_LIMIT))
        obs, info = self.env.reset(seed=self.episode_seed, options=options)
        info["episode_seed"] = self.episode_seed
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["episode_seed"] = self.episode_seed
        return obs, reward, terminated, truncated, info


def env_config(scenario_config: dict[str, Any]) -> dict[str, Any]:
    return {**scenario_config, "action_type": "discrete"}


def make_training_env(scenario: str, scenario_config: dict, seed: int, rank: int, stream: int, monitor_dir: str, subprocess: bool):
    """A factory for sub-env ``rank``: the discrete testbed, training seeds, and SB3's Monitor."""

    def build() -> gym.Env:
        if subprocess:  # Ctrl-C is the parent's to handle: it saves a checkpoint, then closes the workers
            import signal

            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        from stable_baselines3.common.monitor import Monitor

        from envs import make_env

        env = TrainingSeeds(make_env(scenario, env_config(scenario_config)), seed=seed + rank, stream=stream)
        return Monitor(env, filename=str(Path(monitor_dir) / f"{rank}"), info_keywords=("episode_seed",), override_existing=stream == 0)

    return build


def make_vec_env(args: argparse.Namespace, config: dict, stream: int, monitor_dir: Path):
    """SubprocVecEnv over ``--envs`` processes (forkserver, else spawn); one env runs in-process."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    sub = args.envs > 1
    fns = [make_training_env(args.scenario, config, args.seed, rank, stream, str(monitor_dir), sub) for rank in range(args.envs)]
    if not sub:
        return DummyVecEnv(fns)
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    return SubprocVecEnv(fns, start_method=method)


def close_vec_env(venv, interrupted: bool) -> None:
    """Close the workers. After an interrupt a pipe may hold a half-read step, where SB3's close()
    would wait forever: the workers (ours, which ignore SIGINT) are terminated instead."""
    processes = getattr(venv, "processes", None)
    if not interrupted or processes is None:
        venv.close()
        return
    for proc in processes:
        proc.terminate()
    for proc in processes:
        proc.join(timeout=5)
    venv.closed = True


# ---------------------------------------------------------------------- callbacks
def _callbacks(out: Path, checkpoint_freq: int, total: int, n_envs: int, resume_steps: int):
    """Built lazily: SB3 (and torch) are imported only by the process that trains."""
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback

    class RolloutCheckpoint(CheckpointCallback):
        """CheckpointCallback that saves between updates (at a rollout's start, after the previous
        update), so a checkpoint's step count is exactly the data its weights were trained on."""

        def __init__(self) -> None:
            super().__init__(save_freq=1, save_path=str(out / "checkpoints"), name_prefix=CHECKPOINT_PREFIX)
            self.last_saved = resume_steps
            self.rollout_start_steps = resume_steps

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            self.rollout_start_steps = self.num_timesteps
            if self.num_timesteps - self.last_saved >= checkpoint_freq:
                self.save()

        def _on_training_end(self) -> None:
            self.rollout_start_steps = self.num_timesteps
            if self.num_timesteps != self.last_saved or not latest_checkpoint(out):
                self.save()

        def save(self, steps: int | None = None) -> Path:
            steps = self.num_timesteps if steps is None else steps
            path = Path(self.save_path) / f"{self.name_prefix}_{steps}_steps.zip"
            kept = self.model.num_timesteps
            self.model.num_timesteps = steps
            try:
                self.model.save(path)
            finally:
                self.model.num_timesteps = kept
            self.last_saved = steps
            return path

    class EpisodeLog(BaseCallback):
        """Appends every finished episode (from the Monitor's ``info["episode"]``) to episodes.csv."""

        def _on_training_start(self) -> None:
            path = out / "episodes.csv"
            new = not path.exists()
            self.file = path.open("a", newline="")
            self.writer = csv.writer(self.file)
            if new:
                self.writer.writerow(EPISODE_FIELDS)

        def _on_step(self) -> bool:
            for rank, info in enumerate(self.locals["infos"]):
                ep = info.get("episode")
                if ep is not None:
                    self.writer.writerow([self.num_timesteps, f"{float(ep['r']):.6g}", int(ep["l"]), info.get("episode_seed", -1), rank])
            return True

        def _on_rollout_end(self) -> None:
            self.file.flush()

        def _on_training_end(self) -> None:
            self.file.close()

    class Progress(BaseCallback):
        """A tqdm bar over env steps (SB3's own progress bar needs rich, which is not a dependency)."""

        def _on_training_start(self) -> None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=resume_steps, unit="step", desc="ppo", disable=None, smoothing=0.05)

        def _on_step(self) -> bool:
            self.bar.update(n_envs)
            return True

        def _on_rollout_end(self) -> None:
            buf = self.model.ep_info_buffer
            if buf:
                self.bar.set_postfix(ep_rew=f"{np.mean([e['r'] for e in buf]):.1f}", ep_len=f"{np.mean([e['l'] for e in buf]):.0f}")

        def _on_training_end(self) -> None:
            self.bar.close()

    return RolloutCheckpoint(), EpisodeLog(), Progress()


def _terminate_as_interrupt() -> None:
    """SIGTERM (a job scheduler stopping the run) takes Ctrl-C's path: a checkpoint is saved first."""
    import signal
    import threading

    def handler(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)


# ---------------------------------------------------------------------- checkpoints and curves
def latest_checkpoint(out: Path) -> tuple[Path, int] | None:
    """The checkpoint with the most steps in OUT/checkpoints, with its step count."""
    found = []
    for p in (out / "checkpoints").glob(f"{CHECKPOINT_PREFIX}_*_steps.zip"):
        m = re.fullmatch(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip", p.name)
        if m:
            found.append((int(m.group(1)), p))
    if not found:
        return None
    steps, path = max(found)
    return path, steps


def read_episodes(out: Path) -> list[dict[str, float]]:
    path = out / "episodes.csv"
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def truncate_episodes(out: Path, steps: int) -> None:
    """Drop episodes logged after ``steps`` (a resumed run redoes those steps)."""
    rows = [r for r in read_episodes(out) if r["timesteps"] <= steps]
    if (out / "episodes.csv").exists():
        with (out / "episodes.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(EPISODE_FIELDS)
            for r in rows:
                w.writerow([int(r["timesteps"]), f"{r['reward']:.6g}", int(r["length"]), int(r["episode_seed"]), int(r["rank"])])


def learning_curve(episodes: list[dict[str, float]], every: int, final: int) -> list[dict[str, float]]:
    """One row per rollout boundary (every ``every`` steps, and ``final``): mean reward and length of the
    last CURVE_WINDOW episodes finished by then. Boundaries before the first episode are skipped."""
    if not episodes:
        return []
    t = np.array([e["timesteps"] for e in episodes])
    r = np.array([e["reward"] for e in episodes])
    l = np.array([e["length"] for e in episodes])
    edges = list(range(every, final + 1, every))
    if not edges or edges[-1] != final:
        edges.append(final)
    rows = []
    for edge in edges:
        n = int(np.searchsorted(t, edge, side="right"))
        if n == 0:
            continue
        lo = max(0, n - CURVE_WINDOW)
        rows.append(
            {"timesteps": edge, "mean_reward": float(r[lo:n].mean()), "mean_length": float(l[lo:n].mean()), "episodes": n, "window": n - lo}
        )
    return rows


def write_curve(out: Path, rows: list[dict[str, float]], title: str) -> None:
    with (out / "learning_curve.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["timesteps", "mean_reward", "mean_length", "episodes", "window"])
        w.writeheader()
        for row in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    ts = [row["timesteps"] for row in rows]
    ax1.plot(ts, [row["mean_reward"] for row in rows], color="tab:blue")
    ax1.set_ylabel(f"episode reward\n(mean of last {CURVE_WINDOW})")
    ax1.set_title(title, fontsize=9)
    ax2.plot(ts, [row["mean_length"] for row in rows], color="tab:green")
    ax2.set_ylabel("episode length (steps)")
    ax2.set_xlabel("timesteps")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "learning_curve.png", dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    from envs import SCENARIOS

    p = argparse.ArgumentParser(
        prog="python -m lanechange.train_ppo",
        description="Train the PPO baseline (stable-baselines3, MlpPolicy) on the discrete-action testbed.",
        epilog=f"Training episodes draw scenario seeds in [0, {TRAIN_SEED_LIMIT}); evaluation seeds are >= {TRAIN_SEED_LIMIT}.",
    )
    p.add_argument("--scenario", default="mixed", help=f"scenario name ({', '.join(SCENARIOS)}) or gymnasium id; default mixed")
    p.add_argument("--timesteps", type=int, required=True, help="total env steps to train (with --resume: the total, steps done included)")
    p.add_argument("--out", required=True, help="run folder: checkpoints/, tb/, monitor/, episodes.csv, learning_curve.csv/.png, run.json")
    p.add_argument("--envs", type=int, default=2, help="parallel sub-envs (SubprocVecEnv processes; 1 runs in-process); default 2")
    p.add_argument("--seed", type=int, default=0, help="sub-env RANK draws its episode seeds from SEED + RANK; also seeds torch; default 0")
    p.add_argument("--export", default=None, help="at the end, write the final model here (SB3 zip) with a provenance .json beside it")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in OUT/checkpoints (same settings)")
    p.add_argument("--scenario-config", default=None, help="JSON object overriding scenario config keys, e.g. '{\"duration\": 10}'")
    p.add_argument("--checkpoint-freq", type=int, default=50_000, help="save a checkpoint at least this many steps apart; default 50000")
    p.add_argument("--n-steps", type=int, default=512, help="PPO rollout length per sub-env; default 512")
    p.add_argument("--batch-size", type=int, default=64, help="PPO minibatch size; default 64")
    p.add_argument("--n-epochs", type=int, default=10, help="PPO epochs per rollout; default 10")
    p.add_argument("--learning-rate", type=float, default=5e-4, help="Adam learning rate; default 5e-4")
    p.add_argument("--gamma", type=float, default=0.98, help="discount per 0.1 s policy step (0.98: a ~5 s horizon); default 0.98")
    p.add_argument("--net-arch", default="256,256", help="hidden layer sizes of the policy and value MLPs; default 256,256")
    return p


def _validate(args: argparse.Namespace) -> tuple[dict, list[int]]:
    from envs import make_env, scenario_id

    for name, low in (("timesteps", 1), ("envs", 1), ("checkpoint_freq", 1), ("n_steps", 2), ("batch_size", 2), ("n_epochs", 1)):
        if getattr(args, name) < low:
            raise UsageError(f"--{name.replace('_', '-')} must be at least {low} (got {getattr(args, name)})")
    if args.batch_size > args.n_steps * args.envs:
        raise UsageError(f"--batch-size ({args.batch_size}) must not exceed --n-steps x --envs ({args.n_steps * args.envs})")
    if not 0.0 < args.gamma <= 1.0:
        raise UsageError(f"--gamma must be in (0, 1] (got {args.gamma})")
    if not args.learning_rate > 0:
        raise UsageError(f"--learning-rate must be positive (got {args.learning_rate})")
    try:
        net_arch = [int(v) for v in args.net_arch.split(",") if v.strip()]
    except ValueError:
        net_arch = []
    if not net_arch or min(net_arch) < 1:
        raise UsageError(f"--net-arch must be comma-separated positive layer sizes like 256,256 (got {args.net_arch!r})")
    if args.export and not args.export.endswith(".zip"):
        raise UsageError(f"--export must name a .zip file (SB3's format), e.g. models/ppo.zip (got {args.export!r})")
    scenario_id(args.scenario)  # unknown names list the valid ones
    config = parse_json_object(args.scenario_config, "--scenario-config")
    if "action_type" in config and config["action_type"] != "discrete":
        raise UsageError("the PPO baseline uses discrete meta-actions; drop 'action_type' from --scenario-config")
    make_env(args.scenario, env_config(config)).close()  # bad config keys fail here, before any process starts
    return config, net_arch


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config, net_arch = _validate(args)
    out = ensure_writable_dir(args.out)
    export = ensure_writable_file(args.export) if args.export else None
    identity = {
        "scenario": args.scenario,
        "scenario_config": config,
        "envs": args.envs,
        "seed": args.seed,
        "n_steps": args.n_steps,
        "batch_size": args.batch_size,
        "n_epochs": args.n_epochs,
        "learning_rate": args.learning_rate,
        "gamma": args.gamma,
        "net_arch": net_arch,
    }
    run_path = out / "run.json"
    latest = latest_checkpoint(out)
    if args.resume:
        if latest is None:
            raise UsageError(f"--resume: no checkpoint in {out / 'checkpoints'}; start the run without --resume")
        run = json.loads(run_path.read_text()) if run_path.exists() else {"args": identity, "segments": []}
        changed = [k for k in RUN_IDENTITY if run["args"].get(k) != identity[k]]
        if changed:
            was = ", ".join(f"{k}={run['args'].get(k)!r}" for k in changed)
            raise UsageError(f"--resume: {out} was trained with {was}; pass the same values (or start a new --out)")
    else:
        if latest is not None:
            raise UsageError(f"{out} already holds checkpoints of a run; pass --resume to continue it, or choose another --out")
        run = {"args": identity, "segments": []}
        for stale in ("episodes.csv", "learning_curve.csv", "learning_curve.png"):
            (out / stale).unlink(missing_ok=True)
        shutil.rmtree(out / "monitor", ignore_errors=True)
    command = "python -m lanechange.train_ppo " + shlex.join(sys.argv[1:] if argv is None else argv)

    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)  # a small MLP: more threads only contend with the env processes on 2 cores
    resume_steps = latest[1] if (args.resume and latest) else 0
    if resume_steps:
        truncate_episodes(out, resume_steps)
    monitor_dir = out / "monitor"
    monitor_dir.mkdir(exist_ok=True)
    venv = make_vec_env(args, config, stream=resume_steps, monitor_dir=monitor_dir)
    start = time.perf_counter()
    segment = {"command": command, "start_timesteps": resume_steps, "git_commit": git_commit()}
    ckpt_cb, interrupted = None, False
    try:
        if resume_steps:
            model = PPO.load(latest[0], env=venv, device="cpu", tensorboard_log=str(out / "tb"))
            model.set_random_seed(args.seed + resume_steps)
        else:
            model = PPO(
                "MlpPolicy",
                venv,
                n_steps=args.n_steps,
                batch_size=args.batch_size,
                n_epochs=args.n_epochs,
                learning_rate=args.learning_rate,
                gamma=args.gamma,
                policy_kwargs={"net_arch": net_arch},
                tensorboard_log=str(out / "tb"),
                seed=args.seed,
                device="cpu",
                verbose=0,
            )
        ckpt_cb, *others = _callbacks(out, args.checkpoint_freq, args.timesteps, args.envs, resume_steps)
        remaining = args.timesteps - resume_steps
        if remaining > 0:
            _terminate_as_interrupt()
            try:
                model.learn(total_timesteps=remaining, callback=[ckpt_cb, *others], tb_log_name="PPO", reset_num_timesteps=not resume_steps)
            except KeyboardInterrupt:
                interrupted = True
                saved = ckpt_cb.save(ckpt_cb.rollout_start_steps)  # the weights of the last finished update
                print(f"\nsaved {saved}; continue with --resume", file=sys.stderr)
                raise
        final_steps = int(model.num_timesteps)
    finally:
        close_vec_env(venv, interrupted)
        segment["end_timesteps"] = int(ckpt_cb.last_saved) if ckpt_cb is not None else resume_steps
        segment["wall_s"] = round(time.perf_counter() - start, 2)
        run["segments"].append(segment)
        run_path.write_text(json.dumps(run, indent=1) + "\n")

    rows = learning_curve(read_episodes(out), args.n_steps * args.envs, final_steps)
    write_curve(out, rows, f"PPO on {args.scenario}, seed {args.seed}, {args.envs} envs")
    final_reward = rows[-1]["mean_reward"] if rows else None
    wall_total = round(sum(s["wall_s"] for s in run["segments"]), 2)
    episodes = rows[-1]["episodes"] if rows else 0
    shown = None if final_reward is None else round(final_reward, 2)
    print(
        f"trained {final_steps} steps in {segment['wall_s']:.0f} s ({wall_total:.0f} s in all); {episodes} episodes; "
        f"final mean episode reward {shown}; curve in {out / 'learning_curve.png'}"
    )
    if export is not None:
        model.save(export)
        from importlib.metadata import version

        provenance = {
            "command": command,
            "commands": [s["command"] for s in run["segments"]],
            "algorithm": "stable-baselines3 PPO, MlpPolicy",
            "scenario": args.scenario,
            "scenario_config": config,
            "action_type": "discrete",
            "timesteps": final_steps,
            "wall_time_s": wall_total,
            "seed": args.seed,
            "envs": args.envs,
            "hyperparameters": {k: identity[k] for k in ("n_steps", "batch_size", "n_epochs", "learning_rate", "gamma", "net_arch")},
            "train_seed_range": [0, TRAIN_SEED_LIMIT],
            "episodes": episodes,
            "final_mean_reward": final_reward,
            "final_mean_reward_window": CURVE_WINDOW,
            "git_commit": git_commit(),
            "stable_baselines3": version("stable-baselines3"),
            "run": str(out),
        }
        export.with_suffix(".json").write_text(json.dumps(provenance, indent=1) + "\n")
        print(f"exported {export} and {export.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    run_cli(main)

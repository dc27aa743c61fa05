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
``--export PATH`` copies the final model there (SB3's zip, read by ``agents.ppo``) with a
provenance ``PATH.json`` beside it (command, timesteps, wall time, seed, git commit, final reward).

``--resume`` never unpickles the checkpoint (SB3's ``PPO.load`` would, and a crafted zip would run
code): the model is built anew from the run's own settings, as a fresh run builds it, and only the
checkpoint's tensors (``policy.pth``, ``policy.optimizer.pth``, weights-only torch loads) and plain
JSON counters (``num_timesteps``, ``_n_updates``) are put back; the last episodes' statistics that
SB3 logs come from OUT/episodes.csv.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from lanechange.cli import (
    ArgumentParser,
    UsageError,
    ensure_writable_dir,
    ensure_writable_file,
    parse_json_object,
    positive_float,
    positive_int,
    progress_bar,
    run_cli,
    seed_value,
)
from lanechange.errors import ModelFileError
from lanechange.provenance import run_provenance

TRAIN_SEED_LIMIT = 100_000  # training episodes use scenario seeds below this; evaluation uses seeds >= it
CURVE_WINDOW = 100  # episodes averaged per learning-curve row (SB3's ep_rew_mean convention)
CHECKPOINT_PREFIX = "ppo"
EPISODE_FIELDS = ["timesteps", "reward", "length", "episode_seed", "rank"]
# arguments a resumed run must share with the run it continues
RUN_IDENTITY = ("scenario", "scenario_config", "envs", "seed", "n_steps", "batch_size", "n_epochs", "learning_rate", "gamma", "net_arch")
SEED_LIMIT = 2**32  # numpy's global seed (SB3 seeds it with --seed + the resumed step count) must stay below this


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
            self.bar = progress_bar(total=total, initial=resume_steps, unit="step", desc="ppo", smoothing=0.05)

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


def read_checkpoint(path: Path, steps: int, net_arch: list[int], obs_shape: tuple[int, ...]) -> Any:
    """The checkpoint's tensors and counters (``agents.ppo.read_ppo_zip``: nothing is unpickled),
    checked against this run's settings before any process starts."""
    from agents.ppo import OBS_FEATURES, policy_shape, read_ppo_zip

    ckpt = read_ppo_zip(path, optimizer=True)
    shape = policy_shape(ckpt)
    if shape.pi != net_arch or shape.vf != net_arch:
        raise ModelFileError(f"checkpoint {path} holds layers pi={shape.pi}, vf={shape.vf}; this run's --net-arch is {net_arch}")
    if (shape.obs_rows, OBS_FEATURES) != tuple(obs_shape):
        raise ModelFileError(
            f"checkpoint {path} reads observations of shape {(shape.obs_rows, OBS_FEATURES)}; the env gives {tuple(obs_shape)}"
        )
    for key, want in (("num_timesteps", steps), ("_n_updates", None)):
        value = ckpt.data.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0 or (want is not None and value != want):
            expected = f"{want} (its file name's step count)" if want is not None else "an integer >= 0"
            raise ModelFileError(f"checkpoint {path}: '{key}' in its data is {value!r}; expected {expected}")
    return ckpt


def restore_model(model: Any, ckpt: Any, out: Path) -> None:
    """Put a checkpoint read by :func:`read_checkpoint` into a freshly built PPO model: the policy
    and optimizer state, the step and update counters, and SB3's window of recent episodes."""
    from collections import deque

    from agents.ppo import OPTIMIZER_ENTRY, load_policy_state

    load_policy_state(model.policy, ckpt)
    optimizer = model.policy.optimizer
    fresh = [{k: v for k, v in g.items() if k not in ("params", "lr")} for g in optimizer.param_groups]
    saved = ckpt.optimizer["param_groups"]
    where = f"checkpoint {ckpt.path}: {OPTIMIZER_ENTRY}"
    if not isinstance(saved, list) or len(saved) != len(fresh) or not all(isinstance(g, dict) for g in saved):
        raise ModelFileError(
            f"{where} has {len(saved) if isinstance(saved, list) else 'no'} parameter groups; this run's optimizer has {len(fresh)}"
        )
    for mine, theirs in zip(fresh, saved, strict=True):
        differ = [k for k in mine if k in theirs and theirs[k] != mine[k]]
        if differ or not isinstance(theirs.get("lr"), float):
            raise ModelFileError(f"{where}: optimizer settings {differ or ['lr']} differ from this run's")
    try:
        optimizer.load_state_dict(ckpt.optimizer)
    except (ValueError, KeyError, TypeError, IndexError, RuntimeError) as exc:
        raise ModelFileError(f"{where} does not fit this run's optimizer ({type(exc).__name__})") from None
    for param, state in optimizer.state.items():
        for key, value in state.items():
            if key != "step" and getattr(value, "shape", param.shape) != param.shape:
                raise ModelFileError(
                    f"{where}: optimizer state '{key}' has shape {tuple(value.shape)}; its parameter has {tuple(param.shape)}"
                )
    model.num_timesteps = ckpt.data["num_timesteps"]
    model._n_updates = ckpt.data["_n_updates"]
    window = model._stats_window_size
    model.ep_info_buffer = deque(({"r": e["reward"], "l": int(e["length"])} for e in read_episodes(out)[-window:]), maxlen=window)
    model.ep_success_buffer = deque(maxlen=window)  # the env reports no "is_success"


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
def int_at_least_2(text: str) -> int:
    """argparse type: an integer >= 2 (SB3's PPO needs a minibatch of two samples or more)."""
    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"must be an integer >= 2, got {text!r}")
    return value


def discount(text: str) -> float:
    """argparse type: a discount factor in (0, 1]."""
    value = positive_float(text)
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1], got {text!r}")
    return value


def layer_sizes(text: str) -> list[int]:
    """argparse type: comma-separated hidden layer sizes >= 1, e.g. 256,256."""
    try:
        sizes = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"must be comma-separated layer sizes >= 1 like 256,256, got {text!r}")
    return sizes


def build_parser() -> argparse.ArgumentParser:
    from envs import SCENARIOS

    p = ArgumentParser(
        prog="python -m lanechange.train_ppo",
        description="Train the PPO baseline (stable-baselines3, MlpPolicy) on the discrete-action testbed.",
        epilog=f"Training episodes draw scenario seeds in [0, {TRAIN_SEED_LIMIT}); evaluation seeds are >= {TRAIN_SEED_LIMIT}.",
    )
    p.add_argument("--scenario", default="mixed", help=f"scenario name ({', '.join(SCENARIOS)}) or gymnasium id")
    p.add_argument(
        "--timesteps", type=positive_int, required=True, help="total env steps to train (with --resume: the total, steps done included)"
    )
    p.add_argument("--out", required=True, help="run folder: checkpoints/, tb/, monitor/, episodes.csv, learning_curve.csv/.png, run.json")
    p.add_argument("--envs", type=positive_int, default=2, help="parallel sub-envs (SubprocVecEnv processes; 1 runs in-process)")
    p.add_argument("--seed", type=seed_value, default=0, help="sub-env RANK draws its episode seeds from SEED + RANK; also seeds torch")
    p.add_argument("--export", default=None, help="at the end, write the final model here (SB3 zip) with a provenance .json beside it")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in OUT/checkpoints (same settings)")
    p.add_argument("--scenario-config", default=None, help="JSON object overriding scenario config keys, e.g. '{\"duration\": 10}'")
    p.add_argument("--checkpoint-freq", type=positive_int, default=50_000, help="save a checkpoint at least this many steps apart")
    p.add_argument("--n-steps", type=int_at_least_2, default=512, help="PPO rollout length per sub-env")
    p.add_argument("--batch-size", type=int_at_least_2, default=64, help="PPO minibatch size")
    p.add_argument("--n-epochs", type=positive_int, default=10, help="PPO epochs per rollout")
    p.add_argument("--learning-rate", type=positive_float, default=5e-4, help="Adam learning rate")
    p.add_argument("--gamma", type=discount, default=0.98, help="discount per 0.1 s policy step (0.98: a ~5 s horizon)")
    p.add_argument("--net-arch", type=layer_sizes, default="256,256", help="hidden layer sizes of the policy and value MLPs")
    return p


def _validate(args: argparse.Namespace) -> tuple[dict, tuple[int, ...]]:
    """Settings the argument types cannot check alone; returns the scenario config and the
    env's observation shape."""
    from envs import make_env, scenario_id

    if args.batch_size > args.n_steps * args.envs:
        raise UsageError(f"--batch-size ({args.batch_size}) must not exceed --n-steps x --envs ({args.n_steps * args.envs})")
    if args.seed + args.timesteps >= SEED_LIMIT:
        raise UsageError(
            f"--seed + --timesteps must be below 2**32 (SB3 seeds numpy with --seed + steps done), got {args.seed + args.timesteps}"
        )
    if args.export and not args.export.endswith(".zip"):
        raise UsageError(f"--export must name a .zip file (SB3's format), e.g. models/ppo.zip (got {args.export!r})")
    scenario_id(args.scenario)  # unknown names list the valid ones
    config = parse_json_object(args.scenario_config, "--scenario-config")
    if "action_type" in config and config["action_type"] != "discrete":
        raise UsageError("the PPO baseline uses discrete meta-actions; drop 'action_type' from --scenario-config")
    env = make_env(args.scenario, env_config(config))  # bad config keys fail here, before any process starts
    obs_shape = tuple(env.observation_space.shape)
    env.close()
    return config, obs_shape


def _read_run(path: Path) -> dict[str, Any]:
    """OUT/run.json of the run being resumed."""
    try:
        run = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UsageError(f"--resume: cannot read {path} ({exc})") from None
    if not isinstance(run, dict) or not isinstance(run.get("args"), dict) or not isinstance(run.get("segments"), list):
        raise UsageError(f"--resume: {path} is not a run record of this tool (no 'args' and 'segments')")
    return run


def new_model(args: argparse.Namespace, venv: Any, out: Path) -> Any:
    """SB3's PPO (MlpPolicy) with this run's settings, on the CPU."""
    from stable_baselines3 import PPO

    return PPO(
        "MlpPolicy",
        venv,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        learning_rate=args.learning_rate,
        gamma=args.gamma,
        policy_kwargs={"net_arch": args.net_arch},
        tensorboard_log=str(out / "tb"),
        seed=args.seed,
        device="cpu",
        verbose=0,
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config, obs_shape = _validate(args)
    net_arch = args.net_arch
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
        run = _read_run(run_path) if run_path.exists() else {"args": identity, "segments": []}
        changed = [k for k in RUN_IDENTITY if run["args"].get(k) != identity[k]]
        if changed:
            was = ", ".join(f"{k}={run['args'].get(k)!r}" for k in changed)
            raise UsageError(f"--resume: {out} was trained with {was}; pass the same values (or start a new --out)")
        if args.seed + latest[1] >= SEED_LIMIT:
            raise UsageError(f"--resume: --seed + the checkpoint's {latest[1]} steps must be below 2**32")
        checkpoint = read_checkpoint(latest[0], latest[1], net_arch, obs_shape)
    else:
        if latest is not None:
            raise UsageError(f"{out} already holds checkpoints of a run; pass --resume to continue it, or choose another --out")
        run = {"args": identity, "segments": []}
        for stale in ("episodes.csv", "learning_curve.csv", "learning_curve.png"):
            (out / stale).unlink(missing_ok=True)
        shutil.rmtree(out / "monitor", ignore_errors=True)
    stamp = run_provenance("lanechange.train_ppo", argv)  # the commit before the export rewrites models/

    import torch

    torch.set_num_threads(1)  # a small MLP: more threads only contend with the env processes on 2 cores
    resume_steps = latest[1] if (args.resume and latest) else 0
    if resume_steps:
        truncate_episodes(out, resume_steps)
    monitor_dir = out / "monitor"
    monitor_dir.mkdir(exist_ok=True)
    venv = make_vec_env(args, config, stream=resume_steps, monitor_dir=monitor_dir)
    start = time.perf_counter()
    segment = {"command": stamp["command"], "start_timesteps": resume_steps, "git_commit": stamp["git_commit"]}
    ckpt_cb, interrupted = None, False
    try:
        model = new_model(args, venv, out)
        if resume_steps:
            restore_model(model, checkpoint, out)
            model.set_random_seed(args.seed + resume_steps)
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
            **stamp,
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
            "stable_baselines3": version("stable-baselines3"),
            "run": str(out),
        }
        export.with_suffix(".json").write_text(json.dumps(provenance, indent=1) + "\n")
        print(f"exported {export} and {export.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    run_cli(main)

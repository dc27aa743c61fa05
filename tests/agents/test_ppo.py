"""The PPO baseline: training CLI (export, curves, checkpoints, resume, seeds, evaluation, bad input) and the ppo agent."""

import csv
import hashlib
import json
import shlex
import shutil
from dataclasses import fields

import numpy as np
import pytest
from repo import ROOT

from envs import make_env
from lanechange import provenance, train_ppo
from lanechange.cli import UsageError
from lanechange.harness import make_agent_env, run_episode
from lanechange.ppo_settings import SHIPPED, TRAIN_SEED_LIMIT, VALIDATION_SEED, PPOSettings

SHORT = '{"duration": 2.0}'  # 20 policy steps per episode
TINY = ["--n-steps", "64", "--batch-size", "32", "--n-epochs", "2", "--net-arch", "32,32", "--scenario-config", SHORT]


def _args(out, *extra, timesteps=256, envs=1) -> list[str]:
    return ["--scenario", "mixed", "--timesteps", str(timesteps), "--out", str(out), "--envs", str(envs), "--seed", "0", *TINY, *extra]


def _train(out, *extra, timesteps=256, envs=1):
    assert train_ppo.main(_args(out, *extra, timesteps=timesteps, envs=envs)) == 0


def _episodes(out):
    return train_ppo.read_monitor(out)


def _curve(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def _digest(state: dict) -> str:
    h = hashlib.sha256()
    for key, value in state.items():
        h.update(key.encode())
        h.update(value.numpy().tobytes())
    return h.hexdigest()


# The run fixture's exported policy, as the trainer that made models/ppo.zip gives it for these arguments without
# evaluations, by processor model (lanechange.provenance.cpu_model): float rounding differs between processors
# (docs/experiments.md, "train_ppo reproduces the shipped model").
REFERENCE_DIGESTS = {"AMD EPYC": "fb08537b8b702e43e82f91005e0528088d9a00c357969f1e86544f8393d60dbe"}
RUN_EXTRA = ("--checkpoint-freq", "128", "--eval-freq", "64", "--eval-episodes", "2", "--export")  # before the export path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ppo")
    _train(root / "run", *RUN_EXTRA, str(root / "models" / "ppo.zip"))
    return root / "run", root / "models" / "ppo.zip"


def test_export_provenance_and_learning_curve(run):
    out, model = run
    meta = json.loads(model.with_suffix(".json").read_text())
    assert model.stat().st_size > 10_000
    assert meta["timesteps"] == 256 and meta["seed"] == 0 and meta["envs"] == 1 and meta["scenario"] == "mixed"
    assert meta["wall_time_s"] > 0 and "git_commit" in meta and meta["train_seed_range"] == [0, TRAIN_SEED_LIMIT]
    assert meta["hyperparameters"] == {**SHIPPED.hyperparameters(), "n_steps": 64, "batch_size": 32, "n_epochs": 2, "net_arch": [32, 32]}
    argv = _args(out, *RUN_EXTRA, str(model))
    assert shlex.split(meta["command"]) == ["python", "-m", "lanechange.train_ppo", *argv] and meta["commands"] == [meta["command"]]
    rows = _curve(out / "learning_curve.csv")
    steps = [int(r["timesteps"]) for r in rows]
    assert steps == list(range(64, 257, 64))  # one row per update
    eps = _episodes(out)
    last = eps[-train_ppo.CURVE_WINDOW :]
    assert float(rows[-1]["mean_reward"]) == pytest.approx(np.mean([e["reward"] for e in last]), rel=1e-4)
    assert int(rows[-1]["episodes"]) == len(eps) == meta["episodes"]
    assert meta["final_mean_reward"] == pytest.approx(float(rows[-1]["mean_reward"]), abs=1e-3)  # the csv rounds to 4 decimals
    assert all(1 <= e["length"] <= 20 for e in eps)  # duration 2 s at 10 Hz
    for png in (out / "learning_curve.png", model.with_name("ppo-learning-curve.png")):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert _curve(model.with_name("ppo-learning-curve.csv")) == rows and meta["learning_curve"] == [
        "ppo-learning-curve.png",
        "ppo-learning-curve.csv",
    ]
    assert list((out / "tb").rglob("events.out.tfevents.*"))
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["ppo_128_steps.zip", "ppo_256_steps.zip"]


def test_evaluation_leaves_the_training_alone_and_the_training_is_the_reference(run, tmp_path):
    """The evaluations every 64 steps, in this process, draw nothing from the training's generators: the exported
    policy is bit for bit that of the same run without them; on a processor with a recorded reference, it is also
    what the trainer that made models/ppo.zip gives (docs/experiments.md)."""
    from agents.ppo import read_ppo_zip

    _train(tmp_path / "plain", "--export", str(tmp_path / "plain.zip"))
    digest = _digest(read_ppo_zip(run[1]).policy)
    assert digest == _digest(read_ppo_zip(tmp_path / "plain.zip").policy)
    reference = REFERENCE_DIGESTS.get(provenance.cpu_model())
    assert reference is None or digest == reference


def test_evaluation_curve_replays_the_validation_seeds(run):
    out, model = run
    evaluation = json.loads(model.with_suffix(".json").read_text())["evaluation"]
    assert evaluation["seed_range"] == [VALIDATION_SEED, VALIDATION_SEED + 2] and VALIDATION_SEED >= 10 * TRAIN_SEED_LIMIT
    assert [e["timesteps"] for e in evaluation["curve"]] == [64, 128, 192, 256]
    with np.load(out / "evaluations.npz", allow_pickle=False) as f:
        assert f["results"].shape == (4, 2) and f["results"].mean(axis=1).tolist() == [e["mean_reward"] for e in evaluation["curve"]]
    wrapped = train_ppo.ValidationSeeds(make_env("mixed", {"action_type": "discrete", "duration": 2.0}))
    seeds = [wrapped.reset(seed=VALIDATION_SEED), wrapped.reset(), wrapped.reset(seed=VALIDATION_SEED)]
    assert [info["episode_seed"] for _, info in seeds] == [VALIDATION_SEED, VALIDATION_SEED + 1, VALIDATION_SEED]

    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy

    policy = PPO.load(model, device="cpu")  # the test's own file
    env = train_ppo.vec_env(PPOSettings(envs=1), {"duration": 2.0}, 1, VALIDATION_SEED, train_ppo.ValidationSeeds)
    replay = train_ppo.ReplayValidation()
    replay.init_callback(policy)
    replay.parent = type("Evaluator", (), {"eval_env": env})()
    rewards = []
    for _ in range(2):
        rewards.append(evaluate_policy(policy, env, n_eval_episodes=2, return_episode_rewards=True)[0])
        replay.on_step()  # what EvalCallback runs after each evaluation
    env.close()
    assert rewards[0] == rewards[1]


def test_training_seeds_are_deterministic_and_below_the_evaluation_seeds(run):
    out, _ = run
    seeds = [int(e["episode_seed"]) for e in _episodes(out)]
    assert all(0 <= s < train_ppo.TRAIN_SEED_LIMIT for s in seeds) and len(set(seeds)) == len(seeds)
    env = train_ppo.TrainingSeeds(make_env("mixed", {"action_type": "discrete", "duration": 2.0}), seed=0)
    replay = []
    for _ in range(3):
        obs, info = env.reset()
        replay.append(info["episode_seed"])
        direct, _ = make_env("mixed", {"action_type": "discrete", "duration": 2.0}).reset(seed=info["episode_seed"])
        np.testing.assert_array_equal(obs, direct)  # the episode really is scenario seed episode_seed
    assert replay == seeds[:3]  # rank 0 of seed 0 replays the training run's episodes
    _, info = train_ppo.TrainingSeeds(make_env("mixed", {"action_type": "discrete"}), seed=1).reset()  # rank 1
    assert info["episode_seed"] != seeds[0]
    _, info = env.reset(seed=0)  # SB3's VecEnv.seed(seed + rank) restarts the same stream
    assert info["episode_seed"] == seeds[0]


def test_export_records_the_commit_the_run_started_at(tmp_path, monkeypatch):
    stamps = iter(["abc123", "abc123-dirty"])  # the export itself rewrites a tracked models/ppo.zip
    monkeypatch.setattr(provenance, "git_commit", lambda *a, **k: next(stamps, "abc123-dirty"))
    _train(tmp_path / "run", "--export", str(tmp_path / "ppo.zip"), timesteps=64)
    assert json.loads((tmp_path / "ppo.json").read_text())["git_commit"] == "abc123"
    assert json.loads((tmp_path / "run" / "run.json").read_text())["segments"][-1]["git_commit"] == "abc123"


def test_exported_model_drives_the_harness_deterministically(run):
    from stable_baselines3 import PPO

    _, model = run
    agent, env = make_agent_env("ppo", "mixed", {"duration": 2.0}, checkpoint=model)
    assert agent.name == "ppo" and agent.action_type == "discrete" and env.action_space.n == 5
    record, infos = run_episode(agent, env, seed=100000)
    assert record["seed"] == 100000 and 2 <= len(infos) <= 21
    actions = [i["action"] for i in infos[1:]]
    assert all(a in range(5) for a in actions)
    again, infos2 = run_episode(agent, env, seed=100000)
    assert [i["action"] for i in infos2[1:]] == actions and again == record
    ref = PPO.load(model, device="cpu")
    obs, _ = env.reset(seed=100001)
    agent.reset(env)
    assert agent.act(env, obs) == int(ref.predict(obs, deterministic=True)[0])
    assert agent.plan_info is not None and agent.plan_info.alpha in (-1, 0, 1)


def test_resume_continues_from_the_latest_checkpoint(run, tmp_path):
    src, _ = run
    out = tmp_path / "run"
    shutil.copytree(src, out)
    (out / "checkpoints" / "ppo_256_steps.zip").unlink()  # as if interrupted after the 128-step checkpoint
    _train(out, "--checkpoint-freq", "128", "--eval-freq", "64", "--eval-episodes", "2", "--resume", timesteps=384)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["ppo_128_steps.zip", "ppo_256_steps.zip", "ppo_384_steps.zip"]
    segments = json.loads((out / "run.json").read_text())["segments"]
    assert [(s["start_timesteps"], s["end_timesteps"]) for s in segments] == [(0, 256), (128, 384)]
    eps = _episodes(out)
    steps = [int(e["timesteps"]) for e in eps]
    assert steps == sorted(steps) and steps[-1] <= 384 and max(steps) > 256
    seeds = [e["episode_seed"] for e in eps]
    assert len(set(seeds)) == len(seeds)  # the resumed stream does not replay the episodes already trained on
    assert [int(r["timesteps"]) for r in _curve(out / "learning_curve.csv")] == list(range(64, 385, 64))
    with np.load(out / "evaluations.npz", allow_pickle=False) as f:  # the evaluations after 128 are redone, the rest kept
        assert f["timesteps"].tolist() == list(range(64, 385, 64))
        with np.load(src / "evaluations.npz", allow_pickle=False) as before:
            np.testing.assert_array_equal(f["results"][:2], before["results"][:2])
    from stable_baselines3 import PPO

    assert PPO.load(out / "checkpoints" / "ppo_384_steps.zip", device="cpu").num_timesteps == 384
    with pytest.raises(UsageError, match="already holds checkpoints"):
        _train(out, timesteps=512)
    with pytest.raises(UsageError, match="seed=0"):
        train_ppo.main(["--timesteps", "512", "--out", str(out), "--envs", "1", "--seed", "3", "--resume", *TINY])
    with pytest.raises(UsageError, match="gae_lambda=0.95") as exc:
        _train(out, "--eval-episodes", "2", "--gae-lambda", "0.9", "--resume", timesteps=512)
    assert "seed" not in str(exc.value)  # only what changed is named
    with pytest.raises(UsageError, match="no checkpoint"):
        _train(tmp_path / "fresh", "--resume")


@pytest.mark.parametrize("envs", [1, pytest.param(2, marks=pytest.mark.slow)])  # 2: worker processes, ended on the interrupt
def test_an_interrupted_run_keeps_its_last_update_and_resumes(tmp_path, monkeypatch, envs):
    """Ctrl-C (or SIGTERM) mid-rollout saves the weights of the last finished update under its step count."""
    out, rollout = tmp_path / "run", 64 * envs
    step = train_ppo.Progress._on_step

    def interrupt(self):
        if self.num_timesteps >= rollout + rollout // 4:
            raise KeyboardInterrupt
        return step(self)

    monkeypatch.setattr(train_ppo.Progress, "_on_step", interrupt)
    with pytest.raises(KeyboardInterrupt):
        _train(out, timesteps=4 * rollout, envs=envs)
    assert [p.name for p in (out / "checkpoints").iterdir()] == [f"ppo_{rollout}_steps.zip"]
    assert json.loads((out / "run.json").read_text())["segments"][-1]["end_timesteps"] == rollout
    assert max(e["timesteps"] for e in _episodes(out)) > rollout  # logged, and dropped on resume
    monkeypatch.undo()
    _train(out, "--resume", timesteps=2 * rollout, envs=envs)
    assert {p.name for p in (out / "checkpoints").iterdir()} == {f"ppo_{rollout}_steps.zip", f"ppo_{2 * rollout}_steps.zip"}
    segments = json.loads((out / "run.json").read_text())["segments"]
    assert [(s["start_timesteps"], s["end_timesteps"]) for s in segments] == [(0, rollout), (rollout, 2 * rollout)]
    assert max(e["timesteps"] for e in _episodes(out)) <= 2 * rollout


def test_two_subprocess_envs_have_their_own_seed_streams(tmp_path):
    out = tmp_path / "two"
    _train(out, timesteps=128, envs=2)
    eps = _episodes(out)
    by_rank = {r: [e["episode_seed"] for e in eps if e["rank"] == r] for r in (0, 1)}
    assert by_rank[0] and by_rank[1] and not set(by_rank[0]) & set(by_rank[1])


def test_bad_input_is_refused_before_training(tmp_path):
    from envs import ConfigError

    with pytest.raises(ConfigError, match="valid: slow-leader, fast-approach"):
        train_ppo.main(["--scenario", "nope", "--timesteps", "10", "--out", str(tmp_path / "a")])
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(UsageError, match="cannot write"):
        train_ppo.main(["--timesteps", "10", "--out", str(blocker)])
    with pytest.raises(UsageError, match=".zip"):
        train_ppo.main(["--timesteps", "10", "--out", str(tmp_path / "b"), "--export", str(tmp_path / "m.pt")])
    with pytest.raises(UsageError, match="discrete"):
        train_ppo.main(["--timesteps", "10", "--out", str(tmp_path / "c"), "--scenario-config", '{"action_type": "continuous"}'])
    with pytest.raises(UsageError, match="batch-size"):
        train_ppo.main(["--timesteps", "10", "--out", str(tmp_path / "d"), "--envs", "1", "--n-steps", "8", "--batch-size", "64"])
    assert not (tmp_path / "a").exists() and not (tmp_path / "c" / "checkpoints").exists()


def test_missing_model_names_the_command_that_trains_it(tmp_path):
    from agents import LEARNED, make_agent

    assert "ppo" in LEARNED
    with pytest.raises(FileNotFoundError) as exc:
        make_agent("ppo", checkpoint=tmp_path / "none.zip")
    msg = str(exc.value)
    assert str(tmp_path / "none.zip") in msg and SHIPPED.command() in msg
    assert "python -m lanechange.train_ppo --scenario mixed --timesteps 400000" in msg and "--export models/ppo.zip" in msg


def test_the_defaults_are_the_shipped_models_settings():
    args = train_ppo.build_parser().parse_args(["--out", "runs/x"])
    assert PPOSettings(**{f.name: getattr(args, f.name) for f in fields(PPOSettings)}) == SHIPPED
    meta = json.loads((ROOT / "models" / "ppo.json").read_text())
    assert {k: meta[k] for k in ("scenario", "seed", "envs")} == {"scenario": SHIPPED.scenario, "seed": SHIPPED.seed, "envs": SHIPPED.envs}
    assert SHIPPED.timesteps <= meta["timesteps"] < SHIPPED.timesteps + SHIPPED.n_steps * SHIPPED.envs  # whole rollouts
    assert meta["hyperparameters"] == {k: v for k, v in SHIPPED.hyperparameters().items() if k in meta["hyperparameters"]}
    assert meta["commands"] == [SHIPPED.command()]

"""`python -m lanechange.bench env`: policy steps per second of every scenario, without rendering.

Each scenario runs the idm agent (the default agent's continuous action type); only ``env.step``
is timed. highway-env's ``highway-fast-v0`` runs in the same process as a reference, with its own
default (discrete) action IDLE. Medians over ``--repeats`` runs of ``--steps`` steps each.
"""

from __future__ import annotations

import argparse
import statistics
import time

from lanechange.cli import positive_int, seed_value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=positive_int, default=300, help="policy steps per run")
    p.add_argument("--repeats", type=positive_int, default=3, help="runs per scenario (median reported)")
    p.add_argument("--seed", type=seed_value, default=0, help="first seed")


def _steps_per_second(env, act, steps: int, seed: int) -> float:
    obs, _ = env.reset(seed=seed)
    elapsed, done_steps = 0.0, 0
    episode = 0
    while done_steps < steps:
        action = act(env, obs)
        t0 = time.perf_counter()
        obs, _, terminated, truncated, _ = env.step(action)
        elapsed += time.perf_counter() - t0
        done_steps += 1
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + 1000 * episode)
    return done_steps / elapsed


def run(args: argparse.Namespace) -> dict:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-fast-v0)

    from agents import make_agent
    from envs import SCENARIOS, make_env

    result: dict = {}
    agent = make_agent("idm")

    def idm_act(env, obs):
        return agent.act(env, obs)

    for name, (gym_id, _) in SCENARIOS.items():
        env = make_env(name)
        runs = [_steps_per_second(env, idm_act, args.steps, args.seed + r) for r in range(args.repeats)]
        result[gym_id] = round(statistics.median(runs), 1)
        env.close()
    ref = gym.make("highway-fast-v0").unwrapped
    runs = [_steps_per_second(ref, lambda env, obs: 1, args.steps, args.seed + r) for r in range(args.repeats)]
    result["highway-fast-v0 (reference)"] = round(statistics.median(runs), 1)
    ref.close()
    result["unit"] = "policy steps per second (median)"
    return result

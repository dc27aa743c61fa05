"""`python -m lanechange.bench agent`: closed-loop step time of difflane at batch 1.

Times ``DiffLaneAgent.act`` (scene extraction, predictor, optimizer in inference mode, action
mapping) on real testbed states, one torch thread, and reports the median as ``agent_step_ms``
with the predictor and planner parts measured on the same scenes. ``--device`` (default cpu) is
where the predictor and the solver run; the parts are timed on a scene already on that device, up
to the device's finishing its queued work (``torch.cuda.synchronize`` on CUDA), and the step
includes the scene's move there and the action's move back.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

from lanechange.cli import positive_int, seed_value, thread_count
from lanechange.distributed import add_device_argument, resolve_device
from lanechange.errors import ConfigError


def model_file(text: str) -> str:
    """argparse type: the path of a readable file (what is in it is checked when the agent loads it)."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"'{text}' is a directory, not a model file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no model file at '{text}'")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"cannot read the model file '{text}'")
    return text


def difflane_model(text: str) -> str:
    """argparse type for ``--checkpoint``: PATH or ``difflane=PATH`` (the one agent this benchmark times,
    in evaluate's AGENT=PATH form), the path checked by :func:`model_file`."""
    name, sep, path = text.partition("=")
    if sep and not Path(text).is_file():
        if name.strip() != "difflane":
            raise argparse.ArgumentTypeError(f"this benchmark times difflane only; AGENT=PATH must name difflane, got {text!r}")
        if not path.strip():
            raise argparse.ArgumentTypeError(f"difflane=PATH needs a PATH, got {text!r}")
        text = path.strip()
    return model_file(text)


def scenario_name(text: str) -> str:
    """argparse type: a scenario name or gymnasium id."""
    from envs import scenario_id

    try:
        scenario_id(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--checkpoint",
        type=difflane_model,
        default=None,
        help="difflane's model file, PATH or difflane=PATH (default: the shipped one in models/)",
    )
    p.add_argument("--steps", type=positive_int, default=100, help="closed-loop steps timed")
    p.add_argument("--scenario", type=scenario_name, default="mixed", help="scenario name or gymnasium id")
    p.add_argument("--seed", type=seed_value, default=0, help="first episode seed")
    p.add_argument("--threads", type=thread_count, default=1, help="torch threads")
    add_device_argument(p, "the agent's predictor and solver", default="cpu")


def run(args: argparse.Namespace) -> dict:
    import torch

    from agents.difflane import scene_on
    from envs.scene_extraction import scene_from_env
    from lanechange.harness import make_agent_env

    device = resolve_device(args.device)
    torch.set_num_threads(args.threads)
    agent, env = make_agent_env("difflane", args.scenario, checkpoint=args.checkpoint, device=device)
    sync = torch.cuda.synchronize if device.type == "cuda" else lambda: None
    obs, _ = env.reset(seed=args.seed)
    agent.reset(env)
    step_ms, predictor_ms, planner_ms, iterations = [], [], [], []
    episode = 0
    for _ in range(args.steps):
        t0 = time.perf_counter()
        action = agent.act(env, obs)
        step_ms.append(1000 * (time.perf_counter() - t0))
        scene = scene_on(scene_from_env(env), agent.device)
        sync()
        t0 = time.perf_counter()
        preds, u0, d0 = agent.predict(scene)
        sync()
        predictor_ms.append(1000 * (time.perf_counter() - t0))
        t0 = time.perf_counter()
        result = agent.optimize(scene, preds, u0, d0)  # the agent's own starts (one per lane)
        sync()
        planner_ms.append(1000 * (time.perf_counter() - t0))
        iterations.append(int(result.iterations[0]))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=args.seed + episode)
            agent.reset(env)
    return {
        "agent_step_ms": round(statistics.median(step_ms), 2),
        "predictor_ms": round(statistics.median(predictor_ms), 2),
        "planner_ms": round(statistics.median(planner_ms), 2),
        "planner_iterations_median": statistics.median(iterations),
        "steps": args.steps,
        "threads": args.threads,
        "device": str(device),
        "target_ms": 10.0,
    }

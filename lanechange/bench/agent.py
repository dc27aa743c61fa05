"""`python -m lanechange.bench agent`: closed-loop step time of difflane at batch 1.

Times ``DiffLaneAgent.act`` (scene extraction, predictor, optimizer in inference mode, action
mapping) on real testbed states, one torch thread, and reports the median as ``agent_step_ms``
with the predictor and planner parts measured on the same scenes. ``--device`` (default cpu) is
where the predictor and the solver run; the parts are timed on a scene already on that device, up
to the device's finishing its queued work (``torch.cuda.synchronize`` on CUDA), and the step
includes the scene's move there and the action's move back. ``--agent`` times a variant of difflane
instead (e.g. ``difflane-headway``). Iterations: the winning start's (median and mean) and the
solve's batch's (the most any lane start ran, :func:`solve_iterations`).

``--shadow AGENT`` (a variant of difflane, e.g. ``difflane-single-start``) acts on the same states
as the agent, which drives: both are timed at every step, in alternating order, and the report adds
the shadow's step and planner times, the median of the per-step planner-time ratios, and how often
the shadow's executed decision equals the agent's at the steps where the agent's is a lane change,
at that step and within 1 s of it. It also counts the agent's lane-change runs (consecutive steps
deciding the same change), those one step long and the shadow's misses in them, and the median
offset from a run's first step to the shadow's nearest same change within 1 s
(:func:`lane_change_runs`).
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
    p.add_argument(
        "--agent",
        type=driver_agent,
        default="difflane",
        help="the agent that drives and is timed: difflane, a variant of it (e.g. difflane-headway) or a MODULE:CLASS{JSON kwargs} spec",
    )
    p.add_argument("--steps", type=positive_int, default=100, help="closed-loop steps timed")
    p.add_argument("--scenario", type=scenario_name, default="mixed", help="scenario name or gymnasium id")
    p.add_argument("--seed", type=seed_value, default=0, help="first episode seed")
    p.add_argument("--threads", type=thread_count, default=1, help="torch threads")
    p.add_argument(
        "--shadow",
        type=shadow_agent,
        default=None,
        metavar="AGENT",
        help="a difflane variant (e.g. difflane-single-start, same model file) or a MODULE:CLASS{JSON kwargs} "
        "spec of one, timed on the same states and compared with the driving agent's decision at every step (default: none)",
    )
    add_device_argument(p, "the agent's predictor and solver", default="cpu")


def difflane_variant(text: str, option: str, own: bool = False) -> str:
    """A built-in variant of difflane (``difflane-*``, which loads the same model file; ``own``: or
    difflane itself) or a third-party spec ``MODULE:CLASS{JSON kwargs}`` (checked to resolve here; that
    it builds a difflane agent is checked when it is built); else an argparse error naming ``option``."""
    from agents import AGENTS, check_agent_name

    name = text.strip()
    variants = (["difflane"] if own else []) + sorted(n for n in AGENTS if n.startswith("difflane-"))
    if name in variants:
        return name
    if ":" in name and name not in AGENTS:
        try:
            check_agent_name(name)
        except (ConfigError, ValueError) as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return name
    choices = ", ".join(variants)
    which = "difflane or a variant of it" if own else "a variant of difflane"
    raise argparse.ArgumentTypeError(f"{option} takes {which} ({choices}) or MODULE:CLASS{{JSON kwargs}}, got {text!r}")


def driver_agent(text: str) -> str:
    """argparse type for ``--agent``: difflane or a variant of it (see :func:`difflane_variant`)."""
    return difflane_variant(text, "--agent", own=True)


def shadow_agent(text: str) -> str:
    """argparse type for ``--shadow``: a variant of difflane (see :func:`difflane_variant`)."""
    return difflane_variant(text, "--shadow")


def decision_agreement_at_lane_changes(driver: list[int], shadow: list[int]) -> dict[str, float | int | None]:
    """The steps where the driver's executed decision is a lane change (alpha != 0), and the share of
    them where the shadow's equals it; the steps where the shadow's alone is a lane change (from
    :func:`lanechange.metrics.confusion_matrix`, rows the driver's, columns the shadow's)."""
    from lanechange.metrics import confusion_matrix

    c = confusion_matrix(driver, shadow)  # classes left, keep, right
    changes = int(c[0].sum() + c[2].sum())
    same = int(c[0, 0] + c[2, 2])
    return {
        "lane_change_steps": changes,
        "shadow_agreement_at_lane_changes": round(same / changes, 4) if changes else None,
        "shadow_only_lane_change_steps": int(c[1, 0] + c[1, 2]),
    }


def agreement_within(driver: list[int], shadow: list[int], episodes: list[int], window: int) -> float | None:
    """The share of the driver's lane-change steps (alpha != 0) at which the shadow decides the same
    change at some step of the same episode at most ``window`` steps before or after; None without
    a lane-change step."""
    hits = []
    for i, alpha in enumerate(driver):
        if alpha == 0:
            continue
        near = range(max(0, i - window), min(len(driver), i + window + 1))
        hits.append(any(shadow[j] == alpha and episodes[j] == episodes[i] for j in near))
    return round(sum(hits) / len(hits), 4) if hits else None


def lane_change_runs(driver: list[int], shadow: list[int], episodes: list[int], window: int) -> dict[str, int | float | None]:
    """The driver's lane-change runs (maximal runs of steps of one episode with the same decision
    alpha != 0) and how the shadow meets them: the runs one step long (a change begun and dropped at
    the next step), the driver's lane-change steps in them where the shadow's decision differs, and
    the offset in steps from each run's first step to the nearest step of the same episode, at most
    ``window`` away, where the shadow decides the same change (negative: the shadow is earlier); its
    median over the runs that have one, and the runs that have none."""
    runs: list[tuple[int, int]] = []  # (first step, length)
    for i, alpha in enumerate(driver):
        if alpha == 0:
            continue
        if runs and i > 0 and driver[i - 1] == alpha and episodes[i - 1] == episodes[i]:
            runs[-1] = (runs[-1][0], runs[-1][1] + 1)
        else:
            runs.append((i, 1))
    offsets, unmet = [], 0
    for first, _ in runs:
        near = [
            j - first
            for j in range(max(0, first - window), min(len(driver), first + window + 1))
            if shadow[j] == driver[first] and episodes[j] == episodes[first]
        ]
        if near:
            offsets.append(min(near, key=lambda o: (abs(o), o)))
        else:
            unmet += 1
    one_step = [first for first, length in runs if length == 1]
    return {
        "lane_change_runs": len(runs),
        "one_step_runs": len(one_step),
        "shadow_misses_in_one_step_runs": sum(shadow[i] != driver[i] for i in one_step),
        "shadow_onset_offset_median": float(statistics.median(offsets)) if offsets else None,
        "runs_without_shadow_change_within_1s": unmet,
    }


def solve_iterations(result) -> int:
    """The iterations a solve of one scene ran: with lane starts, the most any start ran (the batch
    runs until its last start stops), else the solve's own."""
    if result.start_iterations is not None:
        return int(result.start_iterations[0].max())
    return int(result.iterations[0])


def run(args: argparse.Namespace) -> dict:
    import torch

    from agents import make_agent
    from agents.difflane import DiffLaneAgent, scene_on
    from envs.scene_extraction import scene_from_env
    from lanechange.harness import make_agent_env

    device = resolve_device(args.device)
    torch.set_num_threads(args.threads)
    driver = getattr(args, "agent", "difflane")
    agent, env = make_agent_env(driver, args.scenario, checkpoint=args.checkpoint, device=device)
    if not isinstance(agent, DiffLaneAgent):
        raise ConfigError(f"--agent {driver!r} builds {type(agent).__name__}, not a difflane agent (agents.difflane.DiffLaneAgent)")
    shadow = make_agent(args.shadow, checkpoint=args.checkpoint, device=device) if getattr(args, "shadow", None) else None
    if shadow is not None and not isinstance(shadow, DiffLaneAgent):
        raise ConfigError(f"--shadow {args.shadow!r} builds {type(shadow).__name__}, not a difflane agent (agents.difflane.DiffLaneAgent)")
    timed = [(agent, ""), (shadow, "shadow_")] if shadow is not None else [(agent, "")]  # (agent, key prefix)
    sync = torch.cuda.synchronize if device.type == "cuda" else lambda: None
    obs, _ = env.reset(seed=args.seed)
    per_second = int(env.unwrapped.config["policy_frequency"])  # policy steps in 1 s
    for who, _ in timed:
        who.reset(env)
    times: dict[str, list[float]] = {key: [] for key in ("step", "predictor", "planner", "shadow_step", "shadow_planner")}
    iterations, decisions, shadow_decisions, episode_of_step = [], [], [], []
    batch_iterations: dict[str, list[int]] = {"": [], "shadow_": []}  # per solve, the most any start ran
    episode = 0
    for i in range(args.steps):
        order = timed if i % 2 == 0 else timed[::-1]
        action = None
        for who, prefix in order:
            t0 = time.perf_counter()
            act = who.act(env, obs)
            times[prefix + "step"].append(1000 * (time.perf_counter() - t0))
            if who is agent:
                action = act
        scene = scene_on(scene_from_env(env), agent.device)
        for who, prefix in order:
            sync()
            t0 = time.perf_counter()
            who.held = who.last_held  # the start its act used (DiffLaneSettings.hold)
            try:
                preds, u0, d0 = who.predict(scene)
            finally:
                who.held = None
            sync()
            if who is agent:
                times["predictor"].append(1000 * (time.perf_counter() - t0))
            t0 = time.perf_counter()
            result = who.optimize(scene, preds, u0, d0)  # the agent's own starts (difflane: one per lane)
            sync()
            times[prefix + "planner"].append(1000 * (time.perf_counter() - t0))
            if who is agent:
                iterations.append(int(result.iterations[0]))
            batch_iterations[prefix].append(solve_iterations(result))
        if shadow is not None:
            decisions.append(agent.solves[-1].alpha)
            shadow_decisions.append(shadow.solves[-1].alpha)
            episode_of_step.append(episode)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=args.seed + episode)
            for who, _ in timed:
                who.reset(env)
    out = {
        "agent": driver,
        "agent_step_ms": round(statistics.median(times["step"]), 2),
        "predictor_ms": round(statistics.median(times["predictor"]), 2),
        "planner_ms": round(statistics.median(times["planner"]), 2),
        "planner_iterations_median": statistics.median(iterations),
        "planner_iterations_mean": round(statistics.mean(iterations), 2),
        "planner_batch_iterations_mean": round(statistics.mean(batch_iterations[""]), 2),
        "steps": args.steps,
        "threads": args.threads,
        "device": str(device),
        "target_ms": 10.0,
    }
    if shadow is not None:
        ratios = [s / d for s, d in zip(times["shadow_planner"], times["planner"], strict=True)]
        out.update(
            {
                "shadow": args.shadow,
                "shadow_agent_step_ms": round(statistics.median(times["shadow_step"]), 2),
                "shadow_planner_ms": round(statistics.median(times["shadow_planner"]), 2),
                "shadow_planner_ratio": round(statistics.median(ratios), 3),
                "shadow_planner_batch_iterations_mean": round(statistics.mean(batch_iterations["shadow_"]), 2),
                "episodes": episode + 1,
                **decision_agreement_at_lane_changes(decisions, shadow_decisions),
                "shadow_agreement_within_1s": agreement_within(decisions, shadow_decisions, episode_of_step, per_second),
                **lane_change_runs(decisions, shadow_decisions, episode_of_step, per_second),
            }
        )
    return out

"""`python -m lanechange.bench episodes`: closed-loop throughput, episodes one at a time against
side by side (lanechange.harness.run_episodes_together), on one torch thread.

Each round runs the same ``--episodes`` seeds from ``--seed`` of ``--scenario`` twice, one way then
the other (the order alternating between rounds), and times each; the report gives each way's
median milliseconds per policy step, the median of the rounds' ratios (side by side over one at a
time), how many episodes' records differ between the two ways (a batched plan can differ from its
plan alone in the last bits, and a closed loop can carry that on) and the largest difference in
progress.

``--profile`` adds, after the timed rounds, one more side-by-side run under cProfile and the share
of its time spent in each part of a step (:data:`PARTS`: the predictor's forward passes, the
solves, the env's step, the Scene extraction, the plan checks); cProfile slows Python code more
than torch's kernels, so the shares, not its seconds, are what it gives.
"""

from __future__ import annotations

import argparse
import statistics
import time

from lanechange.bench.agent import scenario_name
from lanechange.cli import positive_int, seed_value
from lanechange.errors import ConfigError

PARTS = {
    "predictions": ("lanechange/model/prediction_requests.py", "answer"),
    "solves": ("lanechange/planner/requests.py", "solve"),
    "env_step": ("envs/lanechange_env.py", "step"),
    "scene_extraction": ("envs/scene_extraction.py", "scene_from_env"),
    "plan_checks": ("lanechange/plan_checks.py", "plan_violations"),
}
"""The parts of a side-by-side step ``--profile`` reports: (file, function) whose calls it sums."""


def agent_name(text: str) -> str:
    """argparse type: an agent name or spec that resolves (agents.check_agent_name)."""
    from agents import check_agent_name

    try:
        check_agent_name(text.strip())
    except (ConfigError, ValueError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text.strip()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agent", type=agent_name, default="difflane", help="the agent (an evaluate name or MODULE:CLASS spec)")
    p.add_argument("--scenario", type=scenario_name, default="interactive", help="scenario name or gymnasium id")
    p.add_argument("--scenario-config", default=None, help="JSON object of scenario config keys, e.g. '{\"duration\": 10}'")
    p.add_argument("--episodes", type=positive_int, default=8, help="episodes stepped side by side (seeds SEED ..)")
    p.add_argument("--seed", type=seed_value, default=5000, help="first seed (5000 and up are tuning seeds)")
    p.add_argument("--rounds", type=positive_int, default=3, help="rounds of both ways (medians reported)")
    p.add_argument("--profile", action="store_true", help="also give each part's share of a side-by-side run's time (cProfile)")


def run(args: argparse.Namespace) -> dict:
    import torch

    from envs import make_env
    from lanechange.cli import parse_json_object
    from lanechange.harness import make_agent_env, run_episode, run_episodes_together, share_models

    config = parse_json_object(args.scenario_config, "--scenario-config")
    try:
        make_env(args.scenario, config).close()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    torch.set_num_threads(1)
    seeds = list(range(args.seed, args.seed + args.episodes))
    pairs = [make_agent_env(args.agent, args.scenario, config) for _ in seeds]
    agents, envs = [a for a, _ in pairs], [e for _, e in pairs]
    share_models(agents)  # as evaluate's workers do
    times: dict[str, list[float]] = {"one_at_a_time": [], "side_by_side": []}
    differing: set[int] = set()
    largest = 0.0
    steps = 0
    for k in range(args.rounds):
        order = ("one_at_a_time", "side_by_side") if k % 2 == 0 else ("side_by_side", "one_at_a_time")
        records = {}
        for way in order:
            started = time.perf_counter()
            if way == "side_by_side":
                records[way] = run_episodes_together(agents, envs, seeds)
            else:
                records[way] = [run_episode(agents[0], envs[0], s)[0] for s in seeds]
            times[way].append(time.perf_counter() - started)
        for one, side in zip(records["one_at_a_time"], records["side_by_side"], strict=True):
            if one != side:
                differing.add(one["seed"])
                largest = max(largest, abs(one["progress_m"] - side["progress_m"]))
        steps = sum(int(r["steps"]) for r in records["one_at_a_time"])
    profile = {"profile": profile_side_by_side(agents, envs, seeds)} if args.profile else {}
    for env in envs:
        env.close()
    ratios = [b / a for a, b in zip(times["one_at_a_time"], times["side_by_side"], strict=True)]
    return {
        "agent": args.agent,
        "scenario": args.scenario,
        "episodes": args.episodes,
        "seeds": f"{seeds[0]}..{seeds[-1]}",
        "steps_per_round": steps,
        "one_at_a_time_ms_per_step": round(1000 * statistics.median(times["one_at_a_time"]) / steps, 2),
        "side_by_side_ms_per_step": round(1000 * statistics.median(times["side_by_side"]) / steps, 2),
        "ratio_side_by_side": round(statistics.median(ratios), 3),
        "episodes_differing": len(differing),
        "largest_progress_difference_m": largest,
        "rounds": args.rounds,
        **profile,
    }


def profile_side_by_side(agents: list, envs: list, seeds: list[int]) -> dict:
    """One side-by-side run of the episodes under cProfile: its seconds, and each of :data:`PARTS`'
    seconds (cumulative, summed over its calls) and share of them."""
    import cProfile
    import pstats

    from lanechange.harness import run_episodes_together

    profiler = cProfile.Profile()
    profiler.enable()
    run_episodes_together(agents, envs, seeds)
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
    total = max(cumulative for (_, _, name), (_, _, _, cumulative, _) in stats.items() if name == "run_episodes_together")
    parts = {}
    for part, (path, function) in PARTS.items():
        seconds = sum(v[3] for (file, _, name), v in stats.items() if name == function and file.replace("\\", "/").endswith(path))
        parts[part] = {"seconds": round(seconds, 3), "share": round(seconds / total, 3)}
    return {"profiled_seconds": round(total, 3), "parts": parts}

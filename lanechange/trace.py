"""One episode of one agent, step by step: what the ego met and what the agent decided.

    python -m lanechange.trace --agent difflane-teacher-single-start --scenario mixed --seed 100000 --from-step 60

One row per policy step (0.1 s): the ego's lane, speed and gap to its leader (the env's info), the
decision head's proposal (its argmax), the decision the solve started from (the proposal, unless a
variant replaced it: lane keeping, a held lane change) with its probability, and the executed
decision (-1 left, 0 keep, +1 right), whether the solve converged and in how many iterations (the
executed plan's solve), for an agent with a fallback (difflane-al) which fallback's plan was executed
("penalty", "braking" or "none") and, on a step of the checked fallback, the first conflicting planned
step of each candidate it chose from ("candidates": "penalty: 12; braking 6: 40; braking 3: 31;
constrained: -", the braking ones by their deceleration in m/s^2, '-' for no conflict; the choice:
lanechange.fallback_plans), and whether the ego crashed; for an agent with one start per lane (difflane), each lane start's final
cost and the decision it ended with ("starts": "-1: 455.6 > 0" is the left lane's start, which
ended keeping the lane; the cheapest start wins); and where the plan overlaps a neighbour's predicted
footprint (lanechange.plan_checks), each such neighbour ("n2 at 26: -0.2, -2.4 m, turned +0.24" is slot 2,
first overlapped at planned step 26 with its predicted centre 0.2 m behind and 2.4 m right of the planned ego
there, its predicted heading 0.24 rad left of the ego's); "flags" names the plan checks that flag the
plan (``--flagged`` shows only those steps). An agent without a plan (idm, ppo) shows '-' for
the plan's columns. ``--json`` prints one JSON object per step instead of the table. For finding out why an episode went wrong: the
evaluate tools give the episode's totals, this gives the steps that made them.

``--beside SEEDS`` steps the episode side by side with those seeds' episodes, its predictions and
solves in one batch with theirs, as ``evaluate --episodes-together K`` runs the block of K seeds it
lies in (the run's seeds SEED..SEED+K-1, then the next K): the steps of an episode whose numbers
differ from its run one at a time.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from itertools import takewhile
from typing import Any

from lanechange.cli import ArgumentParser, UsageError, nonnegative_int, parse_json_object, run_cli, seed_list, seed_value

COLUMNS = (
    "step",
    "lane",
    "speed",
    "gap",
    "proposed",
    "start",
    "p",
    "alpha",
    "converged",
    "fallback",
    "candidates",
    "iterations",
    "starts",
    "flags",
    "overlaps",
    "crashed",
)


def step_row(
    step: int,
    info: dict[str, Any],
    plan_info,
    proposed: int | None = None,
    flags: list[str] | None = None,
    fallback: str | None = None,
) -> dict[str, Any]:
    """The trace's row of one step from the env's ``info``, the agent's ``plan_info`` (None: no plan),
    the decision head's ``proposed`` decision (None: the agent has no head), the plan checks that
    flag the plan (``flags``; None: the agent records no checks) and the fallback whose plan was executed
    (``fallback``: "penalty", "braking" or "none"; None: the agent has no fallback)."""
    row: dict[str, Any] = {
        "step": step,
        "lane": info.get("lane_index"),
        "speed": info.get("speed"),
        "gap": info.get("gap_m"),
        "crashed": bool(info.get("crashed")),
    }
    if plan_info is not None and plan_info.decision_init is not None:
        probs = [float(p) for p in plan_info.decision_init]
        best = max(range(3), key=probs.__getitem__)
        solver = plan_info.solver or {}
        row.update(
            proposed=proposed,
            start=best - 1,
            p=probs[best],
            alpha=int(plan_info.alpha),
            converged=solver.get("converged"),
            iterations=solver.get("iterations"),
        )
        for key in ("starts", "overlaps", "candidates"):
            if key in solver:
                row[key] = solver[key]
        if flags is not None:
            row["flags"] = flags
        if fallback is not None:
            row["fallback"] = fallback
    return row


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.2f}"
    if isinstance(value, list) and all(isinstance(v, str) for v in value):  # the plan's flags
        return ", ".join(value) or "-"
    if isinstance(value, list):  # the plan's overlaps: one dict per neighbour
        return "; ".join(
            f"n{o['slot']} at {o['step']}: {o['offset'][0]:+.1f}, {o['offset'][1]:+.1f} m, turned {o['turned']:+.2f}" for o in value
        )
    if isinstance(value, dict) and all(v is None or isinstance(v, int) for v in value.values()):  # the fallback's candidates
        return "; ".join(f"{name}: {'-' if step is None else step}" for name, step in value.items())
    if isinstance(value, dict):  # the lane starts: lane -> {"cost", "alpha"}
        cells = (f"{lane:+d}: {'failed' if o['cost'] is None else format(o['cost'], '.1f')} > {o['alpha']}" for lane, o in value.items())
        return "; ".join(cells)
    return str(value)


def trace(
    agent, env, seed: int, first: int = 0, last: int | None = None, beside: Sequence[tuple[Any, Any, int]] = (), flagged: bool = False
):
    """Yield the rows of steps ``first`` to ``last`` (inclusive; None: to the end) of one episode,
    stepped alone or side by side with the episodes ``beside`` ((agent, env, seed) each); ``flagged``:
    only the steps whose plan a plan check flags."""
    from lanechange.harness import drive, drive_together

    if beside:
        together = drive_together([agent, *(b[0] for b in beside)], [env, *(b[1] for b in beside)], [seed, *(b[2] for b in beside)])
        infos = takewhile(lambda info: info is not None, (step[0] for step in together))  # to its end
    else:
        infos = drive(agent, env, seed)
    has_fallback = getattr(getattr(agent, "settings", None), "fallback", "none") != "none"
    for step, info in enumerate(infos):
        if step == 0:
            continue  # the reset: nothing decided yet
        if last is not None and step > last:
            break
        if step >= first:
            solves = getattr(agent, "solves", None)  # difflane's records hold the head's own proposal and the plan checks
            flags = solves[-1].plan_flags() if solves else None
            fallback = solves[-1].fallback_kind() if solves and has_fallback else None
            if not flagged or flags:
                yield step_row(step, info, agent.plan_info, solves[-1].proposed if solves else None, flags, fallback)


def build_parser() -> ArgumentParser:
    from agents import AGENTS
    from envs import SCENARIOS

    p = ArgumentParser(prog="python -m lanechange.trace", description="One episode of one agent, step by step.")
    p.add_argument("--agent", default="difflane", help=f"the agent ({', '.join(AGENTS)}) or your own MODULE:CLASS[{{JSON kwargs}}]")
    p.add_argument("--checkpoint", default=None, help="model file for a learned agent (default: its shipped model in models/)")
    p.add_argument("--scenario", default="mixed", help=f"scenario ({', '.join(SCENARIOS)})")
    p.add_argument("--seed", type=seed_value, default=0, help="the episode's seed")
    p.add_argument("--scenario-config", default=None, help="JSON object of scenario config overrides")
    p.add_argument("--from-step", type=nonnegative_int, default=0, help="first step shown")
    p.add_argument("--to-step", type=nonnegative_int, default=None, help="last step shown (default: the episode's end)")
    p.add_argument(
        "--beside",
        type=seed_list,
        default=None,
        metavar="SEEDS",
        help="seeds of episodes stepped side by side with this one, its predictions and solves batched with theirs, e.g. 100049 "
        "(the rest of its block in evaluate --episodes-together); without it the episode runs alone",
    )
    p.add_argument(
        "--flagged",
        action="store_true",
        help="only the steps whose plan a plan check flags (an overlap, a red line, the road edge, the bounds)",
    )
    p.add_argument("--json", action="store_true", help="one JSON object per step instead of the table")
    return p


def main(argv: list[str] | None = None) -> int:
    from envs import make_env
    from lanechange.agent_options import build_agents
    from lanechange.harness import share_models

    args = build_parser().parse_args(argv)
    beside_seeds = args.beside or []
    if args.to_step is not None and args.to_step < args.from_step:
        raise UsageError(f"--to-step {args.to_step} is before --from-step {args.from_step}")
    if args.seed in beside_seeds:
        raise UsageError(f"--beside holds the traced seed {args.seed}: give the other seeds of its block")
    config = parse_json_object(args.scenario_config, "--scenario-config")
    import torch

    torch.set_num_threads(1)  # batch-1 inference

    def agent_env():
        """A new agent and its env (one for each episode)."""
        agent = build_agents([args.agent], {args.agent: args.checkpoint})[args.agent]
        return agent, make_env(args.scenario, {**config, "action_type": agent.action_type})

    agent, env = agent_env()
    beside = [(*agent_env(), seed) for seed in beside_seeds]
    share_models([agent, *(b[0] for b in beside)])  # as evaluate's workers do
    if not args.json:
        print("| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS))
    for row in trace(agent, env, args.seed, args.from_step, args.to_step, beside, args.flagged):
        if args.json:
            print(json.dumps(row))
        else:
            print("| " + " | ".join(_cell(row.get(c)) for c in COLUMNS) + " |")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    run_cli(main)

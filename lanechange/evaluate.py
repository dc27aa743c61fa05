"""Closed-loop evaluation: every agent on the same scenario seeds, with intervals.

    python -m lanechange.evaluate --agents idm --scenario mixed --episodes 50 --seed 1000 \
        --out results/x [--workers 2] [--scenario-config '{"lanes_count": 4}']

Writes ``OUT/results.json`` (schema below), ``OUT/report.md`` (with two or more agents, each agent's
paired difference from ``--reference`` on the same seeds, lanechange.report) and ``OUT/episodes.jsonl`` (one line
per finished episode; an interrupted run with the same arguments continues from it, see
``read_journal``). ``--workers`` is capped to the CPUs and the episodes to run. ``--backend ray
[--address ADDR]`` runs the episodes as Ray tasks, on a Ray cluster or a local Ray, with the same
journal and results (lanechange.backends, docs/cluster.md). ``--device auto|cpu|cuda`` (default cpu)
is where difflane and its variants, dipp, il and il-opt run their predictor and solver (idm and ppo
run on the CPU); each worker process builds its own agents there, so ``--workers N`` on one GPU puts
N copies of each model on it. Ray's episode tasks and log replay run on the CPU.
``--episodes-together K`` (default 8) steps K episodes of an agent whose predictions and solves can
share a batch (difflane and its variants, il-opt, dipp) side by side in each worker, their
predictions at each step in one forward pass and their solves in one batch
(lanechange.harness.run_episodes_together), in blocks of K seeds fixed by the seeds alone: in less
time, reproducibly for the same K; a prediction or a plan can differ from the one made one at a
time in the last bits (a vectorised op rounds an element at a tensor's end otherwise, and torch
computes a matrix product's rows by kernels that depend on how many rows it has).
The same loop as a function: ``run_closed_loop(agents, scenario, config, seed, episodes, out, ...)``
(used by lanechange.compare); ``--open-loop`` runs lanechange.openloop's ``open_loop(built_agents, dataset)``.

results.json schema (version 1):
    {"schema": 1, "scenario", "scenario_config", "seed", "episodes", "agents": [names],
     "agent_sources": {agent: {"source": "built-in"} or a third-party agent's {"source": "module" |
                       "entry point", "spec", "module", "attribute", "file", "sha256", "kwargs", ...},
                       plus "settings" for agents that plan with settings (difflane's DiffLaneSettings.record())
                       and "device" for agents that run on a chosen device (agents.ON_DEVICE)},
     "device": where --device put those agents ("cpu", "cuda:0"),
     "command", "git_commit", "lanechange_version", "python_version", "torch_version", "cpu" (lanechange.provenance),
     "results": {agent: {"episodes": [{"seed", "family", <metric>: value, ...}],
                         "aggregate": {<key>: {"mean", "ci95": [lo, hi], "n"}}}},
     "errors": [{"agent", "seed", "error"}],
     "episodes_together": {agent: K} (the agents whose episodes ran K side by side, their predictions
                          and solves in one batch each; they can differ from one at a time in the last bits),
     "episode_wall": {agent: {"episodes", "steps", "seconds"}} (the wall time of the episodes this run
                     drove, env and agent together, each in its worker; resumed and failed ones are not counted),
     "reference": agent (only where --reference was given: the paired section's reference row)}
Aggregate keys: see lanechange.metrics.AGGREGATE_KEYS (agents may add
per-episode keys, which are aggregated too).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from lanechange.agent_options import agent_list, agent_sources, build_agents, checkpoints_by_agent
from lanechange.backends import LOCAL, Backend, add_backend_arguments, backend_from_args, map_unordered
from lanechange.cli import (
    ArgumentParser,
    UsageError,
    ensure_writable_dir,
    ensure_writable_file,
    git_commit,
    parse_json_object,
    positive_int,
    progress_bar,
    run_cli,
    seed_value,
)
from lanechange.distributed import add_device_argument, cpu_only_device, resolve_device
from lanechange.errors import UserError
from lanechange.journal import read_journal
from lanechange.openloop import OPEN_LOOP_KEYS, decision_report_lines, open_loop, plans_on_scene_batch
from lanechange.prediction_quality import prediction_report_lines
from lanechange.provenance import command_line, run_provenance
from lanechange.report import (
    EPISODE_SECONDS,
    REPORT_DOC_KEYS,
    SCHEMA_VERSION,
    add_episode_wall,
    choose_reference,
    format_cell,
    render_evaluation_report,
    write_results,
)

if TYPE_CHECKING:
    import torch

_CACHE: dict[tuple, list[tuple[Any, Any]]] = {}  # a worker's (agent, env) pairs by key


EPISODES_TOGETHER = 8
"""How many episodes of one agent a worker steps side by side where the agent's predictions and
solves can share a batch (lanechange.harness.run_episodes_together): the same K gives the same
records, which can differ from those of one at a time in the last bits of a prediction or a plan."""


def _task(args: tuple[str, str, str, tuple[int, ...], str | None, str]) -> list[dict[str, Any]]:
    """Worker: the episodes of one agent from ``seeds``, stepped side by side where there are several,
    the agent on the device named last. Errors are returned, not raised, with their seed: where an
    episode fails among others, each of them runs again alone, so that only the failing one is lost."""
    agent_name, scenario, config_json, seeds, checkpoint, device = args
    if len(seeds) > 1:
        from lanechange.harness import run_episodes_together

        try:
            pairs = _agents_envs((agent_name, scenario, config_json, checkpoint, device), len(seeds))
            started = time.perf_counter()
            records = run_episodes_together([a for a, _ in pairs], [e for _, e in pairs], list(seeds))
            seconds = time.perf_counter() - started
            steps = sum(int(r["steps"]) for r in records) or 1
            return [{"agent": agent_name, **r, EPISODE_SECONDS: seconds * int(r["steps"]) / steps} for r in records]
        except Exception:  # noqa: BLE001 - each episode again alone, each with its own error
            pass
    return [_episode(agent_name, scenario, config_json, seed, checkpoint, device) for seed in seeds]


def _episode(agent_name: str, scenario: str, config_json: str, seed: int, checkpoint: str | None, device: str) -> dict[str, Any]:
    """One (agent, seed) episode's record, or its error with its seed."""
    from lanechange.harness import run_episode

    try:
        agent, env = _agents_envs((agent_name, scenario, config_json, checkpoint, device), 1)[0]
        started = time.perf_counter()
        record, _ = run_episode(agent, env, seed)
        return {"agent": agent_name, **record, EPISODE_SECONDS: time.perf_counter() - started}
    except Exception as exc:  # noqa: BLE001 - reported with its seed; the other results are kept
        return {"agent": agent_name, "seed": seed, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=4)}


def _agents_envs(key: tuple[str, str, str, str | None, str], n: int) -> list[tuple[Any, Any]]:
    """``n`` (agent, env) pairs of the key (agent, scenario, config, checkpoint, device), built once
    per worker process and kept for its later episodes, the agents sharing one copy of their model."""
    from lanechange.harness import make_agent_env, share_models

    pairs = _CACHE.setdefault(key, [])
    if not pairs:
        import torch

        torch.set_num_threads(1)  # batch-1 inference: threads only add contention
    agent_name, scenario, config_json, checkpoint, device = key
    while len(pairs) < n:
        pairs.append(make_agent_env(agent_name, scenario, json.loads(config_json), checkpoint=checkpoint, device=device))
    share_models([a for a, _ in pairs])  # at once where they already share it
    return pairs[:n]


def add_together_argument(p: argparse.ArgumentParser) -> None:
    """``--episodes-together K``: :data:`EPISODES_TOGETHER` by default."""
    p.add_argument(
        "--episodes-together",
        type=positive_int,
        default=EPISODES_TOGETHER,
        metavar="K",
        help="episodes of one agent a worker steps side by side, so that the predictions and solves of "
        "difflane, its variants and dipp are made in one batch each (faster; the same results for the same K; 1: one at a time)",
    )


def episode_tasks(agents: list[str], seeds: range, done: set, together: dict[str, int]) -> list[tuple[str, tuple[int, ...]]]:
    """(agent, seeds) of each worker task: each agent's seeds in blocks of ``together[agent]`` (default 1)
    from the first, every block with a seed not ``done``, whole. The blocks are fixed by the seeds
    alone, so that an episode is stepped beside the same others however many workers there are and
    after a resume (its plans can differ from its plans beside others in the last bits)."""
    tasks = []
    for a in agents:
        size = max(1, together.get(a, 1))
        blocks = [tuple(seeds[i : i + size]) for i in range(0, len(seeds), size)]
        tasks += [(a, block) for block in blocks if any((a, s) not in done for s in block)]
    return tasks


def build_parser() -> argparse.ArgumentParser:
    from agents import AGENTS
    from envs import SCENARIOS

    p = ArgumentParser(
        prog="python -m lanechange.evaluate", description="Run agents on the same scenario seeds; write results.json and report.md."
    )
    p.add_argument(
        "--agents",
        default="idm",
        help=f"comma-separated agent names ({', '.join(AGENTS)}) or your own MODULE:CLASS[{{JSON kwargs}}]",
    )
    p.add_argument(
        "--scenario",
        default="mixed",
        help=f"scenario name ({', '.join(SCENARIOS)}), a gymnasium id, or waymo (log replay of --waymo-files)",
    )
    p.add_argument(
        "--waymo-files",
        metavar="GLOB",
        default=None,
        help="with --scenario waymo: WOMD scenario files, quoted (e.g. 'womd/validation/*.tfrecord*'); "
        "an episode is a scenario, the first EPISODES in file order",
    )
    p.add_argument("--episodes", type=positive_int, default=50, help="episodes per agent (seeds SEED .. SEED+EPISODES-1)")
    p.add_argument("--seed", type=seed_value, default=1000, help="first episode seed")
    p.add_argument("--out", default="results/eval", help="output directory")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel worker processes (at most one per CPU and episode)")
    add_together_argument(p)
    add_backend_arguments(p)
    p.add_argument("--scenario-config", default=None, help="JSON object overriding scenario config keys, e.g. '{\"lanes_count\": 4}'")
    p.add_argument(
        "--checkpoint",
        default=None,
        help="model file for the learned agents, or AGENT=PATH[,AGENT=PATH] per agent (default: each agent's shipped model in models/)",
    )
    p.add_argument("--open-loop", action="store_true", help="evaluate plans against held-out expert data (--data) instead of driving")
    p.add_argument("--no-verify", action="store_true", help="--open-loop: skip the dataset's content-hash check (every other check stays)")
    p.add_argument("--data", default="data/synth/val", help="held-out split for --open-loop")
    p.add_argument("--batch-size", type=positive_int, default=32, help="batch size for --open-loop")
    add_device_argument(p, "the predictor and solver of difflane and its variants, dipp, il and il-opt", default="cpu")
    p.add_argument(
        "--reference",
        metavar="AGENT",
        default=None,
        help="closed loop: the agent every other agent is compared with on the same seeds in report.md "
        "(default: difflane when it is one of them, else the first)",
    )
    p.add_argument(
        "--report-from",
        metavar="DIR",
        default=None,
        help="only rewrite DIR/report.md from DIR/results.json (a closed-loop run's), running nothing",
    )
    return p


def validate_inputs(
    agents: list[str], scenario: str, config: dict, checkpoints: dict[str, str | None], device: Any = "cpu"
) -> dict[str, Any]:
    """Fail fast, before any simulation: unknown names, config keys or models give a clear error.
    Returns the agents, built once in this process (on ``device``)."""
    from envs import make_env, scenario_id

    scenario_id(scenario)
    built = build_agents(agents, checkpoints, device=device)
    make_env(scenario, config).close()
    return built


def read_results(out: Path) -> tuple[Path, dict[str, Any]]:
    """``out/results.json`` as a JSON object, for ``--report-from``; a one-line UsageError where the
    folder or the file is missing, unreadable or not a JSON object."""
    if not out.is_dir():
        raise UsageError(f"--report-from: {out} is {'a file' if out.exists() else 'missing'}; give the folder of a run")
    path = out / "results.json"
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"--report-from: no results.json in {out}") from None
    except (OSError, ValueError) as e:  # a directory, unreadable, not UTF-8 or not JSON
        raise UsageError(f"--report-from: {path} is not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise UsageError(f"--report-from: {path} is not a run's results.json (not a JSON object)")
    return path, doc


def rewrite_report(out: Path, reference: str | None = None, rendered: tuple[str, str | None] | None = None) -> int:
    """Render ``out/report.md`` again from ``out/results.json`` (e.g. after the report gained a
    section), with ``reference`` as the paired section's reference agent if given; the results
    themselves are not touched. Only a closed-loop evaluation's folder is
    accepted: an open-loop one or a comparison's (``compare --report-from`` renders those) is refused.
    ``rendered``: (this command, its commit), stated in the report."""
    path, doc = read_results(out)
    not_closed_loop = f"--report-from: {path} is not a closed-loop evaluation's results.json"
    if doc.get("mode") == "open_loop":
        raise UsageError(f"--report-from: {path} is an open-loop evaluation's; only closed-loop reports are re-rendered")
    if "preset" in doc:
        raise UsageError(f"--report-from: {path} is a comparison's; render it with python -m lanechange.compare --report-from {out}")
    missing = [k for k in REPORT_DOC_KEYS if k not in doc]
    if missing or not isinstance(doc["results"], dict):
        raise UsageError(f"{not_closed_loop} (no {', '.join(missing) or 'results by agent'})")
    return write_report(out, doc, lambda d: render_evaluation_report(d, reference, rendered), not_closed_loop)


def write_report(out: Path, doc: dict[str, Any], render: Callable[[dict[str, Any]], str], refusal: str) -> int:
    """``out/report.md`` from ``render(doc)``; a document the renderer cannot read raises UsageError
    ``refusal (the reason)``."""
    try:
        report = render(doc)
    except UserError:  # a refusal of the renderer's own (an unknown --reference): as it is
        raise
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
        raise UsageError(f"{refusal} ({type(e).__name__}: {e})") from None
    ensure_writable_file(out / "report.md").write_text(report)
    print(f"wrote {out / 'report.md'}")
    return 0


def _same_run(key_file: Path, run_key: dict[str, Any]) -> bool:
    """Whether ``key_file`` (OUT/run.json) records ``run_key``; an unreadable one records no run."""
    try:
        return json.loads(key_file.read_text()) == run_key
    except FileNotFoundError:
        return False
    except (OSError, ValueError):
        print(f"{key_file} is unreadable; its journal cannot be matched to this run", file=sys.stderr)
        return False


def run_closed_loop(
    agents: list[str],
    scenario: str,
    config: dict[str, Any],
    seed: int,
    episodes: int,
    out: str | Path,
    workers: int = 1,
    checkpoints: dict[str, str | None] | None = None,
    command: str | None = None,
    checkpoint_spec: Any = None,
    validate: bool = True,
    progress: str = "episodes",
    backend: Backend = LOCAL,
    built: dict[str, Any] | None = None,
    reference: str | None = None,
    device: Any = "cpu",
    together: int = EPISODES_TOGETHER,
) -> dict[str, Any]:
    """Every agent on seeds ``seed .. seed+episodes-1`` of ``scenario``; writes ``out``'s results.json,
    report.md and episodes.jsonl, and returns the results.json document.

    The journal ``episodes.jsonl`` makes an interrupted run resumable: a run with the same agents,
    scenario, config, seeds and ``checkpoint_spec`` continues from its finished episodes (failed ones
    are retried; ``read_journal`` says which lines it drops or refuses). An agent given twice is
    refused; ``workers`` is capped to the CPUs and the episodes to run. ``backend`` says where the
    episodes run (lanechange.backends; the results are the same on each). ``built``: the agents as
    built in this process (``validate`` builds them), whose settings results.json records under
    ``agent_sources``. ``reference``: the report's reference agent, recorded when given. ``device``: where
    the agents that choose one run (agents.make_agent), in every worker; recorded, and part of the
    journal's key. ``together``: how many episodes of an agent whose predictions and solves
    can share a batch (``act_requests``, e.g. difflane's) a worker steps side by side (lanechange.harness.run_episodes_together,
    in the fixed blocks of :func:`episode_tasks`; 1: one at a time); recorded, and part of the
    journal's key. A failing episode does not
    stop the run: it is returned under ``errors`` with its agent and seed, and every other episode
    is kept.
    """
    agent_list(",".join(agents))  # each agent once
    if seed < 0 or episodes < 1:
        raise UsageError(f"seeds must be >= 0 and episodes >= 1, got seed {seed}, episodes {episodes}")
    if workers < 1:
        raise UsageError(f"--workers must be at least 1, got {workers}")
    checkpoints = checkpoints if checkpoints is not None else {a: None for a in agents}
    if validate:
        built = validate_inputs(agents, scenario, config, checkpoints, device)
    out = ensure_writable_dir(out)
    for name in ("episodes.jsonl", "run.json", "results.json", "report.md"):
        ensure_writable_file(out / name)
    meta = {
        "schema": SCHEMA_VERSION,
        "scenario": scenario,
        "scenario_config": config,
        "seed": seed,
        "episodes": episodes,
        "agents": agents,
        **run_provenance("lanechange.evaluate", command=command or None),
    }
    meta["checkpoint"] = checkpoint_spec
    meta["device"] = str(device)
    meta["agent_sources"] = agent_sources(agents, built)
    if reference is not None:
        meta["reference"] = choose_reference(agents, reference)
    # the agents whose episodes are stepped side by side, and how many at a time
    meta["episodes_together"] = {a: together for a in agents if together > 1 and hasattr((built or {}).get(a), "act_requests")}
    # the code's commit is part of the key: episodes driven by other code are never mixed in
    keys = ("scenario", "scenario_config", "seed", "episodes", "agents", "checkpoint", "device", "git_commit", "episodes_together")
    run_key = {k: meta[k] for k in keys}
    external = {a: src for a, src in meta["agent_sources"].items() if src["source"] != "built-in"}
    if external:  # a third-party agent's file (its sha256) is part of the key too
        run_key["agent_sources"] = external
    journal = out / "episodes.jsonl"
    key_file = out / "run.json"
    records: list[dict[str, Any]] = []
    if journal.exists() and _same_run(key_file, run_key):
        records = read_journal(journal, agents, range(seed, seed + episodes))
        if records:
            print(f"resuming: {len(records)} episodes already done in {journal}", file=sys.stderr)
    else:
        if journal.exists() and journal.read_bytes().strip():
            print(f"starting afresh: {journal} holds another run (other agents, seeds, config or commit)", file=sys.stderr)
        journal.write_text("")
    key_file.write_text(json.dumps(run_key))
    journal.write_text("".join(json.dumps(r) + "\n" for r in records))

    done = {(r["agent"], r["seed"]) for r in records}
    config_json = json.dumps(config, sort_keys=True)
    seeds = range(seed, seed + episodes)
    blocks = episode_tasks(agents, seeds, done, meta["episodes_together"])
    tasks = [(a, scenario, config_json, block, checkpoints[a], str(device)) for a, block in blocks]
    wall: dict[str, dict[str, float]] = {}
    to_run = sum((a, s) not in done for a, block in blocks for s in block)
    with open(journal, "a") as fh, progress_bar(total=to_run, desc=progress, unit="ep") as bar:

        def collect(rec: dict[str, Any]) -> None:
            if (rec["agent"], rec["seed"]) in done:  # run again beside its block's others; journaled before
                return
            records.append(add_episode_wall(wall, rec))
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            bar.update(1)
            if "error" in rec:
                tqdm.write(f"episode failed: agent {rec['agent']} seed {rec['seed']}: {rec['error']}", file=sys.stderr)

        for recs in map_unordered(_task, tasks, workers, backend):
            for rec in recs:
                collect(rec)
    meta["episode_wall"] = wall
    doc = write_results(out, meta, records, agents)
    doc["resumed_episodes"] = len(done)
    return doc


def run_device(args: argparse.Namespace) -> torch.device:
    """The device of ``--device`` for this run: resolved (lanechange.distributed.resolve_device) for
    the local closed loop and the open loop; the CPU for Ray's episode tasks and for log replay,
    where ``cuda`` is refused in one line."""
    if args.scenario == "waymo" or args.waymo_files is not None:
        return cpu_only_device(args.device, "log replay's agents")
    if args.backend == "ray" and not args.open_loop:
        return cpu_only_device(args.device, "Ray's episode tasks", "Ray gives a task no GPU unless it asks for one")
    return resolve_device(args.device)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    device = run_device(args)
    if args.report_from:
        return rewrite_report(Path(args.report_from), args.reference, (command_line("lanechange.evaluate", argv), git_commit()))
    if args.reference is not None and (args.open_loop or args.scenario == "waymo" or args.waymo_files is not None):
        raise UsageError("--reference is for closed-loop reports; --open-loop and --scenario waymo have no paired section")
    if args.open_loop and (args.backend != "local" or args.address is not None):
        raise UsageError("--open-loop runs in this process; --backend and --address are for the closed loop's episodes")
    backend = backend_from_args(args)
    agents = agent_list(args.agents)
    if not agents:
        raise UsageError("--agents needs at least one agent name")
    choose_reference(agents, args.reference)
    if args.open_loop:
        return open_loop_main(args, agents, argv, device)
    if args.scenario == "waymo" or args.waymo_files is not None:
        return log_replay_main(args, agents, argv)
    config = parse_json_object(args.scenario_config, "--scenario-config")
    checkpoints = checkpoints_by_agent(args.checkpoint, agents)
    built = validate_inputs(agents, args.scenario, config, checkpoints, device)
    out = ensure_writable_dir(args.out)
    doc = run_closed_loop(
        agents,
        args.scenario,
        config,
        args.seed,
        args.episodes,
        out,
        workers=args.workers,
        checkpoints=checkpoints,
        command=command_line("lanechange.evaluate", argv),
        checkpoint_spec=args.checkpoint,
        validate=False,
        backend=backend,
        built=built,
        reference=args.reference,
        device=device,
        together=args.episodes_together,
    )
    print((out / "report.md").read_text())
    if doc["errors"]:
        print(f"{len(doc['errors'])} episode(s) failed; see {out / 'results.json'}", file=sys.stderr)
        return 1
    return 0


def log_replay_main(args: argparse.Namespace, agents: list[str], argv: list[str] | None) -> int:
    """``--scenario waymo``: the agents on WOMD scenarios, the other agents replaying their logs
    (lanechange.waymo.replay)."""
    if args.scenario != "waymo" or args.waymo_files is None:
        raise UsageError("log replay needs both --scenario waymo and --waymo-files GLOB")
    if args.backend != "local" or args.address is not None:
        raise UsageError("--scenario waymo replays logs in this process; --backend and --address do not apply")
    from lanechange.waymo.reader import expand_inputs
    from lanechange.waymo.replay import make_policies, replay_options, run_replay

    options = replay_options(parse_json_object(args.scenario_config, "--scenario-config"))
    policies = make_policies(agents, checkpoints_by_agent(args.checkpoint, agents))
    paths = expand_inputs(args.waymo_files)
    out = ensure_writable_dir(args.out)
    doc = run_replay(paths, policies, args.episodes, out, argv, command="lanechange.evaluate", **options)
    print((out / "report.md").read_text())
    if doc["episodes"] < args.episodes:
        print(f"warning: {doc['episodes']} of {args.episodes} episodes ({doc['scenarios_skipped']} scenarios skipped)", file=sys.stderr)
    return 0


def open_loop_main(args: argparse.Namespace, agents: list[str], argv: list[str] | None, device: Any = "cpu") -> int:
    """Plans of each learned agent (on ``device``) on held-out samples, against the expert's futures."""
    from lanechange.data import DatasetError, SceneDataset

    checkpoints = checkpoints_by_agent(args.checkpoint, agents)
    built = build_agents(agents, checkpoints, device=device)
    no_plan = [a for a, agent in built.items() if not plans_on_scene_batch(agent)]
    if no_plan:
        raise UsageError(
            f"--open-loop needs agents that plan on a Scene batch (difflane and its variants, dipp, il, il-opt); not: {', '.join(no_plan)}"
        )
    try:
        data = SceneDataset(args.data, verify_hash=not args.no_verify)
    except DatasetError as exc:
        raise UsageError(str(exc)) from None
    out = ensure_writable_dir(args.out)
    results = open_loop(built, data, args.batch_size)
    doc = {
        "schema": SCHEMA_VERSION,
        "mode": "open_loop",
        "data": str(args.data),
        "data_hash": data.content_hash,
        "checkpoint": args.checkpoint,
        "agents": agents,
        "agent_sources": agent_sources(agents),
        "device": str(device),
        **run_provenance("lanechange.evaluate", argv),
        "results": results,
    }
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    lines = [
        f"# Open-loop evaluation on {args.data} ({len(data)} samples)",
        "",
        f"Command: `{doc['command']}`  ",
        f"Commit: `{doc['git_commit']}`",
        "",
    ]
    lines.append("| agent | " + " | ".join(OPEN_LOOP_KEYS) + " |")
    lines.append("|---" * (len(OPEN_LOOP_KEYS) + 1) + "|")
    for name, r in results.items():
        lines.append(f"| {name} | " + " | ".join(format_cell(r["aggregate"].get(k)) for k in OPEN_LOOP_KEYS) + " |")
    lines += ["", "Metrics: " + "; ".join(f"`{k}` {v}" for k, v in OPEN_LOOP_KEYS.items()) + "."]
    lines += decision_report_lines(results)
    lines += prediction_report_lines(results)
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print((out / "report.md").read_text())
    return 0


if __name__ == "__main__":
    run_cli(main)

"""The comparison report: every row (agent) on the same seeds, tables that mirror the paper, plots.

    python -m lanechange.compare --preset paper --episodes N --seed S --out results/compare [--workers 2]
        [--scenario mixed] [--scenario-config JSON] [--extra-agents A,B] [--data data/synth/val]
        [--checkpoint AGENT=PATH,...] [--video] [--video-agents difflane,dipp] [--backend ray [--address ADDR]]
    python -m lanechange.compare --agents A,B[,...] --episodes N --out results/mine [...]
    python -m lanechange.compare ... --training-seeds 0,1,2 [--single-model ppo]
    python -m lanechange.compare --report-from DIR [--reference AGENT]

The rows: ``--preset``'s (paper by default), then ``--extra-agents`` not already among them. ``--agents``
names every row itself, as in lanechange.evaluate and lanechange.play: it replaces the preset, and
giving both ``--agents`` and ``--preset`` is refused (``--extra-agents`` adds rows to a preset);
``--extra-agents`` may follow ``--agents`` too.

Writes into OUT:
    results.json      the closed-loop harness's document (lanechange.evaluate's schema, every row),
                      plus "preset", "open_loop" (Table II: data, data_hash, per-row aggregates, or
                      "skipped" with the reason), "timing" (wall seconds per phase) and "plots";
                      "episode_wall" sums each row's over its training seeds
    episodes.jsonl    the harness's journal: an interrupted compare with the same arguments resumes
    report.md         Tables II-V, the paired differences from the reference row, the per-family
                      breakdown, failed episodes (agent, seed, error), timing (per phase, and
                      each row's wall time per episode and per step)
    closed_loop.png   bar charts with 95% intervals of the closed-loop metrics
    paired.png        each row's paired difference from the reference row per Table III metric
    families.png      collision rate and progress per scenario family
    fig3.png          the paper's Fig. 3: difflane and dipp planned on one testbed scene
    video_seed<S>.mp4 with --video: the chosen agents side by side on seed S
    training-seed-S/  with --training-seeds: the rows that load a model, run with training seed S's
                      models (lanechange.training_seeds), each folder its own resumable evaluation;
                      their rows in results.json hold the per-episode mean over the seeds

Every cell is "mean [lo, hi]" (95% bootstrap interval); the best mean of each column is bold. The
paired section compares every row with ``--reference`` (difflane when it is a row, else the first row)
on the seeds both finished: "diff [lo, hi]", a paired 95% bootstrap interval (lanechange.paired),
marked where it excludes 0. It is computed from the stored episodes whenever the report is rendered,
so ``--report-from DIR`` redraws it (and paired.png) from DIR/results.json alone.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np

from agents import ABLATIONS
from lanechange.agent_options import agent_list, build_agents, checkpoints_by_agent
from lanechange.backends import add_backend_arguments, backend_from_args
from lanechange.cli import (
    ArgumentParser,
    UsageError,
    ensure_writable_dir,
    git_commit,
    nonnegative_int,
    parse_json_object,
    positive_int,
    run_cli,
    seed_value,
    thread_count,
)
from lanechange.evaluate import add_together_argument, read_results, run_closed_loop, write_report
from lanechange.metrics import AGGREGATE_KEYS, OPTIMIZER_KEYS, decision_section
from lanechange.openloop import OPEN_LOOP_KEYS, decision_report_lines, open_loop, plans_on_scene_batch
from lanechange.prediction_quality import prediction_report_lines
from lanechange.provenance import command_line
from lanechange.recipes import RECIPES
from lanechange.report import (
    HIGHER,
    LOWER,
    TABLE_III,
    choose_reference,
    doc_reference,
    episode_wall_lines,
    failed_episode_lines,
    family_section,
    format_cell,
    merge_episode_wall,
    paired_rows,
    paired_section,
    render_table,
    rendered_again_lines,
)
from lanechange.training_seeds import SINGLE_MODEL_DEFAULT, merge_training_seeds, seed_models, training_seed_list, training_seed_section

PRESETS: dict[str, list[str]] = {
    "paper": [
        "idm",
        "ppo",
        "il",
        "il-opt",
        "dipp",
        "difflane",
        "difflane-single-start",
        "difflane-no-decision-init",
        "difflane-no-action-init",
        "difflane-fixed-weights",
        "difflane-cv-prediction",
        *(f"difflane-single-start-{ablation}" for ablation in ABLATIONS),
        "difflane-wbi1-weq1000",
    ],
    "quick": ["idm", "dipp", "difflane"],
}
# the rows of the paper's Table V, (w_bi, w_eq); difflane itself is (10, 1000)
TABLE_V_ROWS = {"difflane-wbi1-weq1000": "(1, 1000)", "difflane-wbi10-weq100": "(10, 100)", "difflane": "(10, 1000)"}
# rows that equal another by construction: row -> (the row it equals, why); not run by the presets,
# shown as that row's values with the reason (tests/planner/test_planner_solver.py holds the claim)
EQUAL_BY_CONSTRUCTION = {
    "difflane-wbi10-weq100": (
        "difflane",
        "the solver keeps every b(t) an exact convex combination (sum 1), so the equality residual is 0 and w_eq enters no step",
    ),
}
# the paper's setting, the reference of its ablations' paired section
PAPER_SETTING = "difflane-single-start"
FIG3_AGENTS = ("difflane", "dipp")

# (key, header, better): the columns of each table
TABLE_II = [
    ("collision_rate", "collision", LOWER),
    ("off_route_rate", "off-route", LOWER),
    ("acc_mps2", "acc (m/s²)", LOWER),
    ("lat_acc_mps2", "lat acc (m/s²)", LOWER),
    ("plan_err_1s", "error 1 s (m)", LOWER),
    ("plan_err_3s", "error 3 s (m)", LOWER),
    ("plan_err_5s", "error 5 s (m)", LOWER),
]
# TABLE_III: lanechange.report's (the paired section's columns too)
PAIRED_PLOT = "paired.png"
TABLE_IV = [
    ("olc_rate", "OLC", HIGHER),
    ("completion_rate", "completion", HIGHER),
    ("convergence_rate", "convergence", HIGHER),
    ("progress_m", "progress (m)", HIGHER),
]
TABLE_V = [
    ("compliance_rate", "compliance", HIGHER),
    ("completion_rate", "completion", HIGHER),
    ("progress_m", "progress (m)", HIGHER),
]


# ---------------------------------------------------------------------------------------- rows
DEFAULT_PRESET = "paper"


def resolve_rows(preset: str | None, extra: str | None, agents: str | None = None) -> list[str]:
    """The rows: ``agents`` (every row, in order) or else the preset's, then the ``extra`` agents not
    already among them; unknown names list the valid ones, and a name given twice in ``agents`` or
    ``extra`` is refused."""
    rows: list[str] = []
    if agents is not None:
        if preset:
            raise UsageError(
                f"--agents names every row and replaces --preset {preset}; give one of them (--extra-agents adds rows to a preset)"
            )
        rows = _checked_agents(agents, "--agents")
    elif preset:
        if preset not in PRESETS:
            raise UsageError(f"unknown preset '{preset}'; valid: {', '.join(PRESETS)}")
        rows = list(PRESETS[preset])
    for name in _checked_agents(extra or "", "--extra-agents"):
        if name not in rows:
            rows.append(name)
    if not rows:
        raise UsageError(f"no rows: give --preset ({', '.join(PRESETS)}), --agents and/or --extra-agents")
    return rows


def _checked_agents(text: str, what: str) -> list[str]:
    """``agent_list(text)``, each name built in or a third-party MODULE:CLASS spec that resolves."""
    from agents import check_agent_name
    from lanechange.errors import UserError

    names = agent_list(text, what)
    for name in names:
        try:
            check_agent_name(name)
        except UserError as exc:
            raise UsageError(str(exc)) from None
    return names


# ---------------------------------------------------------------------------------------- tables
TARGET_BASELINES = ("idm", "ppo", "il", "il-opt", "dipp")


def target_lines(closed: dict[str, dict]) -> list[str]:
    """The comparison target: difflane has the lowest collision rate and the highest progress among the
    baselines present, within its speeding bound. Stated as measured, met or not."""
    base = [n for n in TARGET_BASELINES if n in closed and closed[n]]
    if "difflane" not in closed or not closed["difflane"] or not base:
        return []
    me = closed["difflane"]
    out = []
    for key, what, better in (("collision_rate", "lowest collision rate", LOWER), ("progress_m", "highest progress", HIGHER)):
        if key not in me:
            continue
        others = {n: closed[n][key]["mean"] for n in base if key in closed[n]}
        best_name = (min if better == LOWER else max)(others, key=others.get)
        met = me[key]["mean"] <= others[best_name] if better == LOWER else me[key]["mean"] >= others[best_name]
        out.append(
            f"- difflane {what} among {', '.join(base)}: **{'met' if met else 'not met'}** "
            f"(difflane {me[key]['mean']:.3f}; best baseline {best_name} {others[best_name]:.3f})"
        )
    if "speeding_rate" in me:
        out.append(f"- difflane speeding rate: {format_cell(me['speeding_rate'], 3)} (share of time over its lane's limit + 1 m/s)")
    return out


def render_report(doc: dict[str, Any], reference: str | None = None, rendered: tuple[str, str | None] | None = None) -> str:
    """The comparison's report.md from its results.json document; the paired section's reference row is
    ``reference``, else the document's "reference", else difflane when it is a row, else the first row;
    ``rendered``: see :func:`lanechange.report.rendered_again_lines`."""
    results = doc["results"]
    closed = {n: r["aggregate"] for n, r in results.items()}
    n_err = len(doc["errors"])
    wall_lines = episode_wall_lines(doc)
    lines = [
        f"# Comparison: preset `{doc.get('preset')}` on `{doc['scenario']}`, {doc['episodes']} episodes per row from seed {doc['seed']}",
        "",
        f"Command: `{doc['command']}`  ",
        *rendered_again_lines(rendered),
        f"Commit: `{doc['git_commit']}`, lanechange {doc['lanechange_version']}  ",
        f"Wall time: {doc['timing']['total_s']:.1f} s ({_timing_line(doc['timing'])})" + ("  " if wall_lines else ""),
        *wall_lines,
        "",
        f"Rows: {', '.join(results)}. Every row ran on the same seeds and the same traffic. Each cell is the mean "
        "[95% bootstrap interval]; **bold** is the best mean of its column (↓ lower is better, ↑ higher is better; "
        "ties all bold; no mark when every row ties or fewer than two have a value).",
    ]
    if n_err:
        lines += ["", f"**{n_err} episode(s) failed** (listed under *Failed episodes*); their rows keep every other episode."]

    lines += ["", "## Table II: open loop (held-out expert data)", ""]
    ol = doc.get("open_loop", {})
    if ol.get("skipped"):
        lines.append(f"Skipped: {ol['skipped']}")
    else:
        lines.append(f"On `{ol['data']}` ({ol['samples']} samples, data hash `{ol['data_hash']}`).")
        lines.append("")
        lines += render_table({n: r["aggregate"] for n, r in ol["results"].items()}, TABLE_II)
        if ol.get("not_planning"):
            lines += ["", f"Not in Table II (no plan on a Scene batch): {', '.join(ol['not_planning'])}."]
        for name, err in ol.get("errors", {}).items():
            lines += ["", f"Open loop failed for {name}: {err}"]
        lines += ["", "dipp plans along the lane the expert drove (its reference lane); the others choose their lane."]
        lines += prediction_report_lines(ol["results"])
        lines += decision_report_lines(ol["results"])

    lines += ["", "## Table III: closed loop", ""]
    lines += render_table(closed, TABLE_III)
    lines += ["", "Episodes per row: " + ", ".join(f"{n} {len(r['episodes'])}" for n, r in results.items()) + "."]
    seed_lines = training_seed_section(doc, TABLE_III)
    if seed_lines:
        lines += [""] + seed_lines
    targets = target_lines(closed)
    if targets:
        lines += ["", "Target check (the paper's claim; measured, not tuned for):", ""] + targets
    if len(results) > 1:
        ref = doc_reference(doc, reference)
        lines += [""] + paired_section(doc, ref, TABLE_III) + ["", f"![paired differences from {ref}]({PAIRED_PLOT})"]
    paper_ablations = [f"{PAPER_SETTING}-{a}" for a in ABLATIONS if f"{PAPER_SETTING}-{a}" in results]
    if PAPER_SETTING in results and paper_ablations:
        title = f"The ablations in the paper's setting: paired differences from {PAPER_SETTING}"
        lines += [""] + paired_section(doc, PAPER_SETTING, TABLE_III, only=paper_ablations, title=title)
    lines += decision_section(results)

    opt_rows = {n: a for n, a in closed.items() if any(k in a for k in OPTIMIZER_KEYS)}
    lines += ["", "## Table IV: optimizer (rows with an optimizer)", ""]
    lines += render_table(opt_rows, TABLE_IV) if opt_rows else ["No row with an optimizer."]
    lines += [
        "",
        "OLC: share of executed lane changes whose optimized decision differs from the initial one"
        " (n/a: no lane change, or an agent whose lane is given, as dipp's).",
    ]

    v_rows = {n: closed[n] for n in TABLE_V_ROWS if n in closed}
    derived = {n: eq for n, (eq, _) in EQUAL_BY_CONSTRUCTION.items() if n in TABLE_V_ROWS and n not in closed and eq in closed}
    v_rows.update({n: closed[eq] for n, eq in derived.items()})
    lines += ["", "## Table V: constraint weights (w_bi, w_eq)", ""]
    if v_rows:
        labels = {n: f"{n} {TABLE_V_ROWS[n]}" + (f" = {derived[n]} ‡" if n in derived else "") for n in v_rows}
        lines += render_table({n: v_rows[n] for n in TABLE_V_ROWS if n in v_rows}, TABLE_V, labels=labels)
        lines += [f"\n‡ not run: equal to {derived[n]} by construction ({EQUAL_BY_CONSTRUCTION[n][1]})." for n in derived]
    else:
        lines.append("No constraint-weight row in this run.")

    lines += ["", "## Per scenario family", ""] + family_section(doc)

    plots = doc.get("plots", {})
    if plots:
        lines += ["", "## Plots", ""]
        for title, name in plots.items():
            lines.append(f"![{title}]({name})" if name.endswith(".png") else f"- {title}: [{name}]({name})")
    if doc.get("fig3"):
        lines += ["", f"Fig. 3 scene: {doc['fig3']}."]

    lines += failed_episode_lines(doc["errors"])
    keys = [k for k, _, _ in TABLE_III + TABLE_IV + TABLE_V]
    lines += ["", "Metrics: " + "; ".join(f"`{k}` {AGGREGATE_KEYS[k][1]}" for k in dict.fromkeys(keys)) + "."]
    lines += ["Open loop: " + "; ".join(f"`{k}` {v}" for k, v in OPEN_LOOP_KEYS.items()) + "."]
    return "\n".join(lines) + "\n"


def _timing_line(timing: dict[str, float]) -> str:
    parts = [f"{k.removesuffix('_s').replace('_', ' ')} {v:.1f} s" for k, v in timing.items() if k.endswith("_s") and k != "total_s"]
    if timing.get("resumed_episodes"):
        parts.append(f"{timing['resumed_episodes']} episodes resumed from the journal")
    return "; ".join(parts)


# ---------------------------------------------------------------------------------------- fig 3
def scene_at(scenario: str, config: dict, seed: int, step: int):
    """The env of ``scenario`` at ``seed`` after ``step`` policy steps driven by the idm expert (or the
    last step before the episode ended), with its Scene."""
    from envs.scene_extraction import scene_from_env
    from lanechange.harness import drive, make_agent_env

    agent, env = make_agent_env("idm", scenario, config)
    infos = islice(drive(agent, env, seed), step + 1)  # the reset's info, then one per step: no step past `step`
    taken = sum(1 for _ in infos) - 1
    return env, scene_from_env(env), taken


def plan_on_env(agent, env, scene):
    """(trajectory (T, 4), controls (T, 2)) of ``agent``'s plan on this scene, as it would plan it in
    closed loop (dipp: the expert's lane at this step as its one reference lane)."""
    result = agent.plan_step(env, scene).result
    return result.trajectory[0].numpy(), result.controls[0].numpy()


# ---------------------------------------------------------------------------------------- video
def _label_strip(text: str, width: int) -> np.ndarray:
    import pygame

    pygame.font.init()
    font = pygame.font.Font(None, 26)
    surf = pygame.Surface((width, 28))
    surf.fill((30, 30, 30))
    surf.blit(font.render(text, True, (255, 255, 255)), (8, 5))
    return np.ascontiguousarray(pygame.surfarray.array3d(surf).transpose(1, 0, 2))


def side_by_side_video(
    names: list[str], scenario: str, config: dict, seed: int, checkpoints: dict[str, str | None], path: Path, fps: int = 10
) -> int:
    """Each agent's episode of ``seed`` rendered by lanechange.play's Player/Renderer, in lockstep,
    labelled and tiled (side by side; two columns beyond two agents); an agent whose episode ended
    holds its last frame. Returns the number of frames."""
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    import imageio.v2 as imageio

    from lanechange.harness import make_agent_env
    from lanechange.play import Player

    class _Player(Player):  # Player with a model file per agent
        def __init__(self, agent: str, checkpoint: str | None) -> None:
            self._checkpoint = checkpoint
            super().__init__(agent, scenario, seed, config, agent_names=[agent])

        def _build(self, agent_name: str) -> None:
            agent, env = make_agent_env(agent_name, self.scenario, self.config, checkpoint=self._checkpoint)
            self.agent_name, self.agent, self.env, self.renderer = agent_name, agent, env, None
            self.restart(self.seed)

    players = [_Player(n, checkpoints.get(n)) for n in names]
    last: list[np.ndarray | None] = [None] * len(players)
    labels: list[np.ndarray | None] = [None] * len(players)
    frames = 0
    cols = len(players) if len(players) <= 2 else 2
    with imageio.get_writer(str(path), fps=fps, macro_block_size=1, codec="libx264", quality=6) as writer:
        first = True
        while first or not all(p.done for p in players):
            tiles = []
            for i, p in enumerate(players):
                if first or not p.done:
                    if not first:
                        p.step()
                    last[i] = p.render()
                frame = last[i]
                if labels[i] is None:
                    labels[i] = _label_strip(f"{p.agent_name}  (seed {seed})", frame.shape[1])
                tiles.append(np.vstack([labels[i], frame]))
            first = False
            while len(tiles) % cols:
                tiles.append(np.zeros_like(tiles[0]))
            grid = np.vstack([np.hstack(tiles[r : r + cols]) for r in range(0, len(tiles), cols)])
            writer.append_data(grid)
            frames += 1
    for p in players:
        p.env.close()
    return frames


# ---------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    from agents import AGENTS
    from envs import SCENARIOS

    p = ArgumentParser(
        prog="python -m lanechange.compare",
        description="Run every row on the same seeds; write results.json, report.md (Tables II-V), plots and optionally a video.",
    )
    p.add_argument(
        "--preset",
        default=None,
        help="row set ("
        + "; ".join(f"{k}: {', '.join(v)}" for k, v in PRESETS.items())
        + f"), '' for none (default: {DEFAULT_PRESET}, unless --agents is given)",
    )
    agents = f"{', '.join(AGENTS)}, or MODULE:CLASS[{{JSON kwargs}}]"
    p.add_argument("--agents", default=None, help=f"comma-separated: every row, in place of the preset's ({agents})")
    p.add_argument("--extra-agents", default=None, help=f"comma-separated rows after the preset's (or --agents') ({agents})")
    p.add_argument("--episodes", type=positive_int, default=20, help="closed-loop episodes per row (seeds SEED .. SEED+EPISODES-1)")
    p.add_argument("--seed", type=seed_value, default=100000, help="first episode seed (never used for training)")
    p.add_argument("--out", default="results/compare", help="output directory")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel worker processes for the closed loop")
    add_together_argument(p)
    add_backend_arguments(p, "closed loop's episodes")
    p.add_argument("--scenario", default="mixed", help=f"scenario ({', '.join(SCENARIOS)})")
    p.add_argument("--scenario-config", default=None, help="JSON object of scenario config overrides, e.g. '{\"duration\": 10.0}'")
    p.add_argument("--checkpoint", default=None, help="model files: PATH for every learned row, or AGENT=PATH[,AGENT=PATH]")
    p.add_argument(
        "--training-seeds",
        type=training_seed_list,
        default=None,
        metavar="S,S,...",
        help="run every row that loads a model once per training seed, with the model in seeds/STEM-seedS.pt beside its "
        "model file (make models-seeds), and show each such row as the mean over the seeds (default: one model per row)",
    )
    p.add_argument(
        "--single-model",
        metavar="AGENT,...",
        default=",".join(SINGLE_MODEL_DEFAULT),
        help="with --training-seeds: rows that keep their one model",
    )
    p.add_argument("--no-verify", action="store_true", help="skip the --data content-hash check (every other check stays)")
    p.add_argument("--data", default="data/synth/val", help="held-out split for Table II (skipped when missing)")
    p.add_argument("--batch-size", type=positive_int, default=32, help="open-loop batch size")
    p.add_argument("--max-open-loop-batches", type=positive_int, default=None, help="cap on open-loop batches per row (default: all)")
    p.add_argument("--fig3-seed", type=seed_value, default=None, help="seed of the Fig. 3 scene (default: --seed)")
    p.add_argument("--fig3-step", type=nonnegative_int, default=30, help="policy step (0.1 s each, idm driving) of the Fig. 3 scene")
    p.add_argument("--video", action="store_true", help="also write a side-by-side mp4 of one seed for --video-agents")
    p.add_argument("--video-agents", default="difflane,dipp", help="agents of the video")
    p.add_argument("--video-seed", type=seed_value, default=None, help="seed of the video (default: --seed)")
    p.add_argument("--threads", type=thread_count, default=1, help="torch threads of the main process (open loop, Fig. 3)")
    p.add_argument(
        "--reference",
        metavar="AGENT",
        default=None,
        help="the row every other row is compared with on the same seeds (default: difflane when it is a row, else the first row)",
    )
    p.add_argument(
        "--report-from",
        metavar="DIR",
        default=None,
        help="only rewrite DIR/report.md and DIR/paired.png from DIR/results.json (a comparison's), running nothing",
    )
    return p


def write_paired_plot(out: Path, doc: dict[str, Any], reference: str | None = None) -> Path | None:
    """``out/paired.png`` (lanechange.plots.paired_plot) of the rows' paired differences from the
    reference row; None (nothing written) with fewer than two rows."""
    if len(doc["results"]) < 2:
        return None
    from lanechange import plots

    ref = doc_reference(doc, reference)
    title = f"Paired differences from {ref} on {doc['scenario']}, seeds from {doc['seed']} (row - {ref}; 95% interval; red: excludes 0)"
    return plots.paired_plot(paired_rows(doc, ref, TABLE_III), TABLE_III, ref, out / PAIRED_PLOT, title=title)


def rewrite_report(out: Path, reference: str | None = None, rendered: tuple[str, str | None] | None = None) -> int:
    """Render ``out/report.md`` and ``out/paired.png`` again from ``out/results.json`` (a comparison's
    own output), with ``reference`` as the paired section's reference row if given; nothing is re-run.
    ``rendered``: (this command, its commit), stated in the report."""
    path, doc = read_results(out)
    refusal = f"--report-from: {path} is not a comparison's results.json"
    if "preset" not in doc:
        raise UsageError(f"{refusal}; an evaluation's: python -m lanechange.evaluate --report-from {out}")
    code = write_report(out, doc, lambda d: render_report(d, reference, rendered), refusal)
    write_paired_plot(out, doc, reference)
    return code


def main(argv: list[str] | None = None) -> int:
    t_start = time.perf_counter()
    args = build_parser().parse_args(argv)
    if args.report_from:
        return rewrite_report(Path(args.report_from), args.reference, (command_line("lanechange.compare", argv), git_commit()))
    from agents import check_agent_name
    from envs import make_env, scenario_id
    from lanechange.errors import UserError

    backend = backend_from_args(args)
    preset = args.preset if args.preset is not None else (DEFAULT_PRESET if args.agents is None else None)
    rows = resolve_rows(preset, args.extra_agents, args.agents)
    choose_reference(rows, args.reference)
    video_agents = agent_list(args.video_agents, "--video-agents") if args.video else []
    if args.video and not video_agents:
        raise UsageError("--video needs at least one agent in --video-agents")
    for name in video_agents:
        try:
            check_agent_name(name)
        except UserError as exc:
            raise UsageError(f"--video-agents: {exc}") from None
    config = parse_json_object(args.scenario_config, "--scenario-config")
    scenario_id(args.scenario)
    make_env(args.scenario, config).close()
    checkpoints = checkpoints_by_agent(args.checkpoint, list(dict.fromkeys(rows + video_agents)))
    import torch

    torch.set_num_threads(args.threads)
    built = build_agents(list(dict.fromkeys(rows + video_agents)), checkpoints, what="row")
    seeded: dict[str, dict[int, str]] = {}
    if args.training_seeds:
        seeded = seed_models(rows, built, args.training_seeds, set(_checked_agents(args.single_model, "--single-model")))
        if not seeded:
            raise UsageError("--training-seeds: no row loads a model outside --single-model, so there is nothing to run per seed")
        for s in args.training_seeds:  # every seed's model loads before anything runs
            build_agents(list(seeded), {r: m[s] for r, m in seeded.items()}, what=f"training seed {s} row")
    held_out = open_held_out(args)  # verified before the closed loop, so a bad --data costs no episodes
    out = ensure_writable_dir(args.out)
    command = command_line("lanechange.compare", argv)
    timing: dict[str, Any] = {}

    # closed loop: the evaluate harness, the same seeds for every row, journal and resume
    t = time.perf_counter()

    def closed_loop(names: list[str], models: dict[str, str | None], folder: Path, what: str) -> dict[str, Any]:
        return run_closed_loop(
            names,
            args.scenario,
            config,
            args.seed,
            args.episodes,
            folder,
            workers=args.workers,
            checkpoints=models,
            command=command,
            checkpoint_spec=models,
            validate=False,
            progress=what,
            backend=backend,
            built={r: built[r] for r in names},
            together=args.episodes_together,
        )

    single = [r for r in rows if r not in seeded]
    seed_docs = {
        s: closed_loop(list(seeded), {r: m[s] for r, m in seeded.items()}, out / f"training-seed-{s}", f"closed loop, training seed {s}")
        for s in args.training_seeds or ()
    }
    resumed = sum(d.pop("resumed_episodes", 0) for d in seed_docs.values())
    walls = [d.get("episode_wall", {}) for d in seed_docs.values()]
    if single:
        doc = closed_loop(single, {r: checkpoints[r] for r in single}, out, "closed loop")
        walls.append(doc.get("episode_wall", {}))
    else:  # every row is seeded: the first seed's document gives the run's metadata
        doc = {**next(iter(seed_docs.values())), "results": {}, "errors": []}
    doc["episode_wall"] = merge_episode_wall(walls)
    resumed += doc.pop("resumed_episodes", 0)
    if seed_docs:
        merge_training_seeds(doc, seed_docs, seeded, rows)
    timing["closed_loop_s"] = time.perf_counter() - t
    timing["resumed_episodes"] = resumed
    doc["preset"] = preset or ""  # "" where --agents named the rows
    if args.reference is not None:
        doc["reference"] = args.reference

    # Table II: open loop on held-out data, for the rows that plan on a Scene batch
    t = time.perf_counter()
    doc["open_loop"] = open_loop_section(args, {r: built[r] for r in rows}, held_out)
    timing["open_loop_s"] = time.perf_counter() - t

    # plots
    from lanechange import plots

    t = time.perf_counter()
    doc["plots"] = {"closed-loop metrics": "closed_loop.png", "per family": "families.png"}
    plots.closed_loop_bars(doc, out / "closed_loop.png")
    plots.family_bars(doc, out / "families.png")
    write_paired_plot(out, doc)
    fig3_rows = [a for a in FIG3_AGENTS if a in rows]
    if fig3_rows:
        seed = args.seed if args.fig3_seed is None else args.fig3_seed
        env, scene, taken = scene_at(args.scenario, config, seed, args.fig3_step)
        planned = {a: plan_on_env(built[a], env, scene) for a in fig3_rows}
        title = f"{' vs '.join(fig3_rows)}: {env.unwrapped.family} seed {seed}, step {taken} ({taken / 10:.1f} s)"
        env.close()
        plots.plan_figure(scene, planned, out / "fig3.png", title=title)
        doc["plots"]["Fig. 3"] = "fig3.png"
        doc["fig3"] = f"{args.scenario} seed {seed} at step {taken}, the ego driven by idm until then; {', '.join(fig3_rows)} planned on it"
    timing["plots_s"] = time.perf_counter() - t

    if args.video:
        t = time.perf_counter()
        seed = args.seed if args.video_seed is None else args.video_seed
        name = f"video_seed{seed}.mp4"
        frames = side_by_side_video(video_agents, args.scenario, config, seed, checkpoints, out / name)
        doc["plots"][f"video ({', '.join(video_agents)}, seed {seed}, {frames} frames)"] = name
        timing["video_s"] = time.perf_counter() - t

    timing["total_s"] = time.perf_counter() - t_start
    doc["timing"] = timing
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    (out / "report.md").write_text(render_report(doc))
    print((out / "report.md").read_text())
    if doc["errors"]:
        print(f"{len(doc['errors'])} episode(s) failed; see {out / 'report.md'}", file=sys.stderr)
        return 1
    return 0


def open_held_out(args: argparse.Namespace):
    """The held-out split of ``--data`` for Table II, verified (lanechange.data); a one-line reason
    (str) where there is none to open. Data that are there but fail verification raise DatasetError."""
    from lanechange.data import SceneDataset

    if not Path(args.data).exists():
        return f"no held-out data at `{args.data}` (make it with `{RECIPES['data'].command}`, then pass --data data/synth/val)"
    return SceneDataset(args.data, verify_hash=not args.no_verify)


def open_loop_section(args: argparse.Namespace, built: dict[str, Any], data) -> dict[str, Any]:
    """Table II's part of results.json, on ``data`` (from :func:`open_held_out`; a str skips the table with that reason)."""
    planning = {n: a for n, a in built.items() if plans_on_scene_batch(a)}
    not_planning = [n for n in built if n not in planning]
    if not planning:
        return {"skipped": "no row plans on a Scene batch (difflane and its variants, dipp, il, il-opt)"}
    if isinstance(data, str):
        return {"skipped": data}
    results, errors = {}, {}
    for name, agent in planning.items():
        try:
            results.update(open_loop({name: agent}, data, args.batch_size, args.max_open_loop_batches))
        except Exception as exc:  # noqa: BLE001 - one row's failure must not lose the others
            errors[name] = f"{type(exc).__name__}: {exc}"
    samples = len(data)
    if args.max_open_loop_batches is not None:
        samples = min(samples, args.max_open_loop_batches * args.batch_size)
    return {
        "data": str(args.data),
        "data_hash": data.content_hash,
        "samples": samples,
        "results": results,
        "not_planning": not_planning,
        "errors": errors,
    }


if __name__ == "__main__":
    run_cli(main)

"""The journal of a closed-loop run (``OUT/episodes.jsonl``): one JSON record per finished or failed
episode, appended as episodes end, from which lanechange.evaluate resumes a run and
lanechange.paired reads a stopped run's episodes. The run it belongs to is ``OUT/run.json``
beside it (written by lanechange.evaluate: its ``agents``, first ``seed`` and ``episodes``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from lanechange.errors import UsageError
from lanechange.metrics import AGGREGATE_KEYS, CORE_KEYS

# what every finished episode's journal record carries (lanechange.harness.run_episode's record)
JOURNAL_RECORD_KEYS = ("family", "steps", *(AGGREGATE_KEYS[k][0] for k in CORE_KEYS))


def record_problem(rec: Any, agents: list[str], seeds: range) -> str | None:
    """Why a parsed journal line is not a record of this run, or None when it is one."""
    if not isinstance(rec, dict):
        return "is not a JSON object"
    if rec.get("agent") not in agents:
        return f"has agent {rec.get('agent')!r}, not one of this run's ({', '.join(agents)})"
    seed = rec.get("seed")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed not in seeds:
        return f"has seed {seed!r}, outside this run's seeds {seeds.start}..{seeds.stop - 1}"
    missing = [k for k in JOURNAL_RECORD_KEYS if k not in rec] if "error" not in rec else []
    return f"lacks {', '.join(missing)}" if missing else None


def read_journal(path: Path, agents: list[str], seeds: range) -> list[dict[str, Any]]:
    """The finished episodes recorded in the journal ``path``, one per (agent, seed), in file order;
    failed episodes are left out (a resumed run runs them again). A last line cut short (a run
    stopped while writing it) is dropped, so its episode counts as not finished; a repeated
    identical record is ignored; both are said on stderr. Any other line that is not a record of
    this run (not JSON, another agent or seed, missing metrics, a second and different record of an
    episode) is refused with the file and line: the journal was changed by something else, and its
    episodes cannot be trusted."""
    lines = [(n, line) for n, line in enumerate(path.read_bytes().split(b"\n"), start=1) if line.strip()]
    records: dict[tuple[str, int], dict[str, Any]] = {}
    duplicates = 0
    keep = "; remove that line to keep the other episodes, or the file to start afresh"
    for i, (n, line) in enumerate(lines):
        try:
            rec = json.loads(line)
        except ValueError as exc:  # not JSON, or not UTF-8
            if i == len(lines) - 1:
                print(f"dropped line {n} of {path}: cut short (a run stopped while writing it)", file=sys.stderr)
                break
            raise UsageError(f"{path} line {n} is not a journal record ({exc}){keep}") from None
        problem = record_problem(rec, agents, seeds)
        if problem:
            raise UsageError(f"{path} line {n} {problem}{keep}")
        if "error" in rec:
            continue
        key = (rec["agent"], rec["seed"])
        if key in records:
            if records[key] != rec:
                raise UsageError(f"{path} line {n} is a second, different record of agent {key[0]} seed {key[1]}{keep}")
            duplicates += 1
            continue
        records[key] = rec
    if duplicates:
        print(f"ignored {duplicates} repeated record(s) in {path}", file=sys.stderr)
    return list(records.values())


def journal_episodes(path: Path, agent: str) -> dict[int, dict[str, Any]]:
    """The finished episodes of ``agent`` in the journal ``path`` by seed (without the ``agent`` key),
    read by :func:`read_journal` against the run of the ``run.json`` beside it; a one-line UsageError
    where either is missing or unreadable, or the run has no finished episode of ``agent``."""
    run_file = path.with_name("run.json")
    try:
        run = json.loads(run_file.read_text())
        agents, seeds = list(run["agents"]), range(int(run["seed"]), int(run["seed"]) + int(run["episodes"]))
    except FileNotFoundError:
        raise UsageError(f"no run.json beside {path}: a journal is read with the run it belongs to") from None
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise UsageError(f"{run_file} is not a readable run.json ({exc})") from None
    if not path.exists():
        raise UsageError(f"no journal at {path}")
    records = read_journal(path, agents, seeds)
    episodes = {rec["seed"]: {k: v for k, v in rec.items() if k != "agent"} for rec in records if rec["agent"] == agent}
    if not episodes:
        raise UsageError(f"{path} has no finished episodes of agent '{agent}' (its run's agents: {', '.join(agents)})")
    return episodes

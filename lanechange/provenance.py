"""What a run records about itself: its command line and the code and versions that ran it.

Every CLI that writes results (evaluate, compare, datagen, train, train_ppo) stamps its output with
``run_provenance(module, argv)``, merged with its own fields; the command is ``command_line``'s,
quoted so that ``shlex.split`` gives back the arguments (a JSON ``--scenario-config`` included).
"""

from __future__ import annotations

import platform
import shlex
import sys
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import lanechange
from lanechange.cli import git_commit


def command_line(module: str, argv: list[str] | None = None) -> str:
    """``python -m MODULE ARGS``, shell-quoted; ``argv`` defaults to this process's arguments."""
    args = sys.argv[1:] if argv is None else argv
    return shlex.join(["python", "-m", module, *args])


def _torch_version() -> str | None:
    try:
        return version("torch")
    except PackageNotFoundError:
        return None


def cpu_model() -> str:
    """The processor's model name (Linux's /proc/cpuinfo, else ``platform.processor()``, else the
    machine type): closed-loop results agree bit for bit on one processor model, and only up to
    float rounding (which a closed loop can amplify) on another."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def run_provenance(module: str, argv: list[str] | None = None, *, command: str | None = None, **fields: Any) -> dict[str, Any]:
    """The keys every run records: ``command`` (``command`` if given, e.g. the command of the tool
    that called this one, else ``command_line(module, argv)``), ``git_commit`` (see
    lanechange.cli.git_commit, taken now), ``lanechange_version``, ``python_version``,
    ``torch_version`` and ``cpu`` (:func:`cpu_model`); then ``fields``."""
    return {
        "command": command if command is not None else command_line(module, argv),
        "git_commit": git_commit(),
        "lanechange_version": lanechange.__version__,
        "python_version": platform.python_version(),
        "torch_version": _torch_version(),
        "cpu": cpu_model(),
        **fields,
    }

"""Small helpers shared by the command-line tools: clean errors, path checks, JSON arguments."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from lanechange.allocator import keep_freed_memory
from lanechange.errors import CleanFailure, UsageError, UserError


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with each option's default appended by argparse, ``(default: X)``; options whose
    default is None or a flag's False show none (their help says what happens without them)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or action.default is False:
            return action.help or ""
        return super()._get_help_string(action)


class RawHelpFormatter(argparse.RawDescriptionHelpFormatter, HelpFormatter):
    """:class:`HelpFormatter` that keeps the description and epilog as written (e.g. a table of keys)."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors: ``error: argument --fps: must be a positive number, got '0'``
    on stderr and exit code 2, with no usage block before it (``--help`` still prints the usage).
    ``--help`` shows every default through :class:`HelpFormatter` (help texts do not repeat them)."""

    def __init__(self, *args: Any, formatter_class: type[argparse.HelpFormatter] = HelpFormatter, **kwargs: Any) -> None:
        super().__init__(*args, formatter_class=formatter_class, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        # ``--x=--``: argparse (3.11) drops the "--" and would give a one-value option an empty list
        if action.option_strings and action.nargs is None and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected one argument")
        return super()._get_values(action, arg_strings)


def _number(text: str, kind: type, what: str, ok: Callable[[Any], bool]) -> Any:
    try:
        value = kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _number(text, int, "an integer >= 1", lambda v: v >= 1)


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0 (seeds, counts that may be zero)."""
    return _number(text, int, "an integer >= 0", lambda v: v >= 0)


def int_in_range(low: int, high: int) -> Callable[[str], int]:
    """argparse type factory: an integer from ``low`` to ``high``."""

    def parse(text: str) -> int:
        return _number(text, int, f"an integer from {low} to {high}", lambda v: low <= v <= high)

    parse.__name__ = f"int_{low}_to_{high}"
    return parse


MAX_SEED = 2**32 - 1  # numpy's legacy seeding (used by SB3) accepts no more; one bound for every CLI
MAX_THREADS = 1024  # far above any useful count; torch's own limit (2**31 - 1) fails with a traceback
seed_value = int_in_range(0, MAX_SEED)
thread_count = int_in_range(1, MAX_THREADS)


def seed_list(text: str) -> list[int]:
    """argparse type: comma-separated distinct seeds (each a :data:`seed_value`), e.g. ``100049,100050``."""
    try:
        seeds = [seed_value(part.strip()) for part in text.split(",")]
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be comma-separated seeds from 0 to {MAX_SEED}, got {text!r}") from None
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"must name each seed once, got {text!r}")
    return seeds


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    return _number(text, float, "a finite number > 0", lambda v: math.isfinite(v) and v > 0)


def finite_float(text: str) -> float:
    """argparse type: a finite number."""
    return _number(text, float, "a finite number", math.isfinite)


def fraction(text: str) -> float:
    """argparse type: a number in [0, 1]."""
    return _number(text, float, "a number in [0, 1]", lambda v: 0.0 <= v <= 1.0)


def fraction_below_one(text: str) -> float:
    """argparse type: a number in [0, 1) (a share that must leave something over)."""
    return _number(text, float, "a number in [0, 1)", lambda v: 0.0 <= v < 1.0)


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def cap_workers(requested: int, tasks: int, what: str = "--workers") -> int:
    """The worker processes to start: ``requested``, at most one per CPU and one per task (each worker
    holds its own simulator and models, so extra ones only cost memory); says so on stderr when it
    starts fewer. ``requested`` below 1 is refused."""
    if requested < 1:
        raise UsageError(f"{what} must be at least 1, got {requested}")
    cpus = available_cpus()
    workers = max(1, min(requested, cpus, tasks))
    if workers < requested and tasks > 0:
        print(f"{what} {requested} capped to {workers} ({cpus} CPU(s), {tasks} task(s) to run)", file=sys.stderr)
    return workers


LOG_PROGRESS_S = 30.0  # seconds between progress lines when stderr is not a terminal


class _LineStream:
    """A stream for tqdm off a terminal: each refresh is written as one whole line (a log file gets
    no carriage returns and no half-drawn bars)."""

    def __init__(self, stream) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip("\n")
        if line.strip():
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(**kwargs):
    """A tqdm bar on stderr for long work: live on a terminal; elsewhere (a log file, CI) one line
    when it starts, one every LOG_PROGRESS_S seconds, and one at the end."""
    from tqdm import tqdm

    if sys.stderr.isatty():
        return tqdm(**kwargs)
    # miniters=1: tqdm would otherwise learn to skip checks from a fast start and go quiet when work slows
    return tqdm(file=_LineStream(sys.stderr), mininterval=LOG_PROGRESS_S, maxinterval=LOG_PROGRESS_S, miniters=1, ascii=True, **kwargs)


def run_cli(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> None:
    """Run ``main``; turn user errors into 'error: ...' on stderr with exit code 2, and a stdout
    closed by its reader into a quiet exit with code 1. The C allocator keeps freed memory
    (:func:`lanechange.allocator.keep_freed_memory`)."""
    keep_freed_memory()
    try:
        code = main(argv)
        sys.stdout.flush()  # a closed pipe shows here, not at the interpreter's exit
    except BrokenPipeError:  # the reader of stdout left (`... | head`): not an error of this command
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # Python's recipe: no second error at exit
        sys.exit(1)
    except (UserError, FileNotFoundError) as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        sys.exit(2)
    except CleanFailure as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted; completed work is kept", file=sys.stderr)
        sys.exit(130)
    sys.exit(code or 0)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def parse_json_object(text: str | None, what: str) -> dict[str, Any]:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"{what} is not valid JSON ({exc.msg} at character {exc.pos}): {text!r}") from None
    if not isinstance(value, dict):
        raise UsageError(f"{what} must be a JSON object like '{{\"lanes_count\": 4}}', got {text!r}")
    return value


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` as a directory if needed and check that files can be written in it."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write to output directory '{p}': {exc.strerror or exc}") from None
    return p


def ensure_writable_file(path: str | os.PathLike) -> Path:
    """Check that ``path`` can be created (its folder is made if needed) before any work starts."""
    p = Path(path)
    ensure_writable_dir(p.parent if str(p.parent) else ".")
    if p.exists() and (p.is_dir() or not os.access(p, os.W_OK)):
        raise UsageError(f"cannot write to '{p}': it is a directory or read-only")
    return p


OUTPUT_DIRS = ("results", "videos")  # what the tools write; a change there is no change of the code


def git_commit(path: str | Path | None = None) -> str | None:
    """The commit of the working tree, "-dirty" where a tracked file outside OUTPUT_DIRS differs
    from it (the results a run writes do not make the next run's commit dirty); None outside a git
    checkout. ``path``: a directory inside the checkout (default: this package's)."""
    import subprocess

    here = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=here)
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True, check=True, cwd=here).stdout.strip()
        excluded = [f":(exclude){d}" for d in OUTPUT_DIRS]
        status = ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", *excluded]
        dirty = subprocess.run(status, capture_output=True, text=True, cwd=top)
        return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def _start_worker(parent_pid: int, poll_s: float) -> None:
    """Pool initializer: a daemon thread ends this worker once its parent has gone; the C allocator
    keeps freed memory, as in the parent (:func:`lanechange.allocator.keep_freed_memory`)."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()
    keep_freed_memory()


def worker_pool(workers: int, poll_s: float = 1.0):
    """A spawn-context ``multiprocessing.Pool`` whose workers keep the memory they free, as the
    parent does, and exit within ``poll_s`` seconds of their parent's death. A parent killed by a
    signal (SIGTERM, SIGKILL) never closes its pool, and the plain pool's workers went on running the
    episodes already queued to them."""
    import multiprocessing as mp

    return mp.get_context("spawn").Pool(workers, initializer=_start_worker, initargs=(os.getpid(), poll_s))

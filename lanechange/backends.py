"""Where the episodes of evaluate, compare and datagen run: the local spawn pool or Ray tasks.

``map_unordered(fn, tasks, workers, backend)`` calls ``fn`` on each task and yields the results as
they finish, whatever the backend:

- ``local`` (the default): in this process for one worker, else lanechange.cli.worker_pool (spawned
  processes on this machine); ``workers`` is capped to the CPUs and the tasks.
- ``ray``: one Ray task per item, one CPU each. With an address (``auto``, ``HOST:PORT``) on that
  Ray cluster, using every CPU it has; without one on a local Ray started for the run with
  ``workers`` CPUs (and shut down after). A Ray already initialised in this process (a script that
  called ``ray.init``) is used as it is.

``fn`` must be a module-level function and return a JSON-like value. Ray workers get this
process's ``sys.path`` (through PYTHONPATH: what the driver imports, third-party agents included,
the workers import too, as a spawned pool's workers do) and run in its working directory when
their machine has it (relative paths mean the same). Ray is an optional extra; the CLIs check it
(``check_backend``) before any work starts.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lanechange.allocator import keep_freed_memory
from lanechange.cli import cap_workers, worker_pool
from lanechange.errors import UsageError

BACKENDS = ("local", "ray")
RAY_EXTRA = "pip install -e '.[distributed]'"
CONNECT_TIMEOUT_S = 10.0  # seconds to wait for a Ray head to answer at --address
IN_FLIGHT_PER_CPU = 2  # Ray tasks submitted ahead per cluster CPU (the rest wait in this process)


@dataclass(frozen=True)
class Backend:
    """A backend name and, for Ray, the cluster address (None: a local Ray for the run)."""

    name: str = "local"
    address: str | None = None


LOCAL = Backend()


def add_backend_arguments(parser: argparse.ArgumentParser, what: str = "episodes") -> None:
    """``--backend`` and ``--address`` on ``parser``."""
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="local",
        help=f"where the {what} run: local (worker processes on this machine) or ray (Ray tasks; see docs/cluster.md)",
    )
    parser.add_argument(
        "--address",
        metavar="ADDR",
        default=None,
        help="--backend ray: the Ray cluster to run on, HEAD:PORT or auto (the one this machine joined with `ray start`),"
        " using all its CPUs; without it a local Ray with --workers CPUs",
    )


def backend_from_args(args: argparse.Namespace) -> Backend:
    """The backend that ``--backend`` and ``--address`` name, checked (see ``check_backend``)."""
    if args.address is not None and args.backend != "ray":
        raise UsageError(f"--address {args.address} needs --backend ray (the local backend runs on this machine only)")
    backend = Backend(args.backend, args.address)
    check_backend(backend)
    return backend


def check_backend(backend: Backend) -> None:
    """Refuse, in one line and before any work, a Ray backend without Ray installed, with an
    address where nothing answers (within CONNECT_TIMEOUT_S seconds) or a cluster that does not
    let this process in; a cluster's connection is kept for the run (``map_unordered``)."""
    if backend.name not in BACKENDS:
        raise UsageError(f"backend '{backend.name}' is not one of {', '.join(BACKENDS)}")
    if backend.name != "ray":
        return
    ray = _import_ray()
    if backend.address is None:
        return
    _probe(backend.address)
    if not ray.is_initialized():
        _connect(ray, backend.address)  # connected now, so that a cluster that refuses us costs no work


def map_unordered(fn: Callable[[Any], Any], tasks: Iterable[Any], workers: int, backend: Backend = LOCAL) -> Iterator[Any]:
    """``fn(task)`` for every task, yielded as each finishes (in no set order)."""
    tasks = list(tasks)
    if backend.name == "ray":
        yield from _ray_map(fn, tasks, workers, backend.address)
        return
    workers = cap_workers(workers, len(tasks))
    if workers == 1:
        for task in tasks:
            yield fn(task)
    else:
        with worker_pool(workers) as pool:
            yield from pool.imap_unordered(fn, tasks)


# ---------------------------------------------------------------------------------------- Ray
def _import_ray():
    try:
        import ray
    except ImportError:
        raise UsageError(f"--backend ray needs Ray, which is not installed; install it with {RAY_EXTRA}") from None
    return ray


def _host_port(address: str) -> tuple[str, int]:
    """(host, port) of ``HOST:PORT`` or ``ray://HOST:PORT``."""
    text = address.removeprefix("ray://")
    host, colon, port = text.rpartition(":")
    if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UsageError(f"--address must be auto or HOST:PORT (e.g. head-node:6379), got '{address}'")
    return host.strip("[]"), int(port)


def _probe(address: str) -> None:
    """A TCP connection to ``address`` (not for ``auto``), so that a wrong address fails at once
    instead of in Ray's own retries (a minute and more)."""
    if address == "auto":
        return
    host, port = _host_port(address)
    try:
        socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        reason = f"no answer within {CONNECT_TIMEOUT_S:g} s" if isinstance(exc, TimeoutError) else exc.strerror or str(exc)
        raise UsageError(
            f"--address {address}: no Ray head there ({reason}); start one with `ray start --head --port={port}` on {host}"
        ) from None


def worker_paths() -> list[str]:
    """The folders of this process's import path that Ray workers need on theirs: this package's
    root first, then every ``sys.path`` entry outside the interpreter's own (stdlib, site-packages)."""
    own = {Path(p).resolve() for p in (sys.prefix, sys.base_prefix, sys.exec_prefix) if p}
    root = Path(__file__).resolve().parents[1]
    paths: list[str] = []
    for entry in [str(root), *sys.path]:
        path = Path(entry or os.getcwd()).resolve()
        if not path.exists() or any(path == p or p in path.parents for p in own) or str(path) in paths:
            continue
        paths.append(str(path))
    return paths


def runtime_env() -> dict[str, Any]:
    """The Ray runtime environment of the tasks: PYTHONPATH set to ``worker_paths()``."""
    return {"env_vars": {"PYTHONPATH": os.pathsep.join(worker_paths())}}


def _call(fn: Callable[[Any], Any], cwd: str, task: Any) -> Any:
    """A Ray task: ``fn(task)`` in the driver's working directory where this machine has it, the C
    allocator keeping freed memory as in a local worker (:func:`lanechange.allocator.keep_freed_memory`)."""
    keep_freed_memory()
    if os.path.isdir(cwd) and os.getcwd() != cwd:
        os.chdir(cwd)
    return fn(task)


def _connect(ray, address: str) -> None:
    """``ray.init`` on the cluster at ``address``; a refusal (no Ray there, another Ray version, a
    missing authentication token) in one line, without the retries Ray's core logs meanwhile."""
    import logging

    with _captured_stderr() as log:
        try:
            ray.init(address=address, logging_level=logging.WARNING)
            return
        except (ConnectionError, RuntimeError) as exc:
            failure = " ".join(str(exc).split())
    if "InvalidAuthToken" in "".join(log):
        failure += "; the cluster wants an authentication token: set RAY_AUTH_MODE=token here as on its nodes (see docs/cluster.md)"
    raise UsageError(f"--address {address}: {failure}")


def _start_local(ray, workers: int, tasks: int) -> None:
    """``ray.init`` of a Ray on this machine with ``workers`` CPUs (capped to the CPUs and tasks)."""
    import logging

    ray.init(address="local", num_cpus=cap_workers(workers, tasks), include_dashboard=False, logging_level=logging.WARNING)


@contextlib.contextmanager
def _captured_stderr() -> Iterator[list[str]]:
    """File descriptor 2 (where Ray's core logs its retries) sent to a temporary file for the
    block; what was written there is appended to the yielded list when the block ends."""
    captured: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as fh:
        os.dup2(fh.fileno(), 2)
        try:
            yield captured
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            fh.seek(0)
            captured.append(fh.read().decode(errors="replace"))


_NO_TASK = object()


def _ray_map(fn: Callable[[Any], Any], tasks: list[Any], workers: int, address: str | None) -> Iterator[Any]:
    if not tasks:
        return
    ray = _import_ray()
    started = not ray.is_initialized()
    if started and address is None:
        _start_local(ray, workers, len(tasks))
    elif started:
        _connect(ray, address)
    pending: list[Any] = []
    try:
        remote = ray.remote(_call).options(num_cpus=1, runtime_env=runtime_env())
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        cwd = os.getcwd()
        queue = iter(tasks)

        def submit_next() -> None:
            task = next(queue, _NO_TASK)
            if task is not _NO_TASK:
                pending.append(remote.remote(fn, cwd, task))

        for _ in range(IN_FLIGHT_PER_CPU * cpus):
            submit_next()
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            result = ray.get(ready[0])
            submit_next()
            yield result
    finally:
        for ref in pending:
            ray.cancel(ref)
        if started:
            ray.shutdown()

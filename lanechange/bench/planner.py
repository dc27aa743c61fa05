"""`python -m lanechange.bench planner`: wall time of the optimiser.

(a) inference, 10 iterations, no grad, at batch 1 and each batch size of ``--batches`` (keys
``infer_b1_ms``, ``infer_b32_ms``, ...: batch 1 on ``--infer-threads``, larger batches on
``--threads``); (b) training, batch 32, 2 iterations, forward and
backward (gradients to u_init, b_init, the predictions and the learnable weights); ``infer_b1_first_ms``
is the process's first solve (with ``LANECHANGE_PLANNER_COMPILE=1``, see
:mod:`lanechange.planner.compiled`, it includes the compile; ``compiled_stages`` says whether it
was on; ``keeps_freed_memory`` whether the C allocator keeps freed memory, :mod:`lanechange.allocator`); (c)
``scipy.optimize.least_squares`` (trf, the project's analytic Jacobian) on the batch-1 problem of (a), from
the same initial point, in the same run. Medians over ``--repeats``. ``--device`` (default cpu)
is where (a) and (b) run: their scenes, predictions, initial points and weights are made there, and
each timed call ends when the device has finished its work (``torch.cuda.synchronize`` on CUDA);
(c) runs on the CPU (scipy works on numpy arrays).

``--profile`` adds where the time of (a) goes: the wall time per solve of each stage of the solver
(measured by wrapping the solver's functions, so the stages sum to a little more than the plain
solve), the number of torch calls per solve and their mean cost.

``--against PATH`` compares this checkout with another one (PATH: its root, e.g. a ``git worktree``
of another commit): the benchmark runs ``--rounds`` times in each, alternately (this, other, other,
this, ...), in subprocesses
whose working directory is the checkout (so each imports its own code), and reports each side's
median of the per-round medians of (a) and (b), their ratio (this / other), and the median of the
rounds' own ratios (each round's two runs are next to each other in time). ``--batches`` other than
the default is passed on, so the other checkout must know it too.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from lanechange.allocator import keep_freed_memory
from lanechange.cli import positive_int, thread_count
from lanechange.distributed import add_device_argument, resolve_device
from lanechange.errors import CleanFailure, UsageError
from lanechange.planner import SolverSettings
from lanechange.planner.compiled import compile_requested
from lanechange.scene import Scene, constant_velocity_prediction, make_straight_scene


def add_arguments(parser) -> None:
    parser.add_argument("--repeats", type=positive_int, default=20, help="timed repetitions per measurement (median reported)")
    parser.add_argument("--threads", type=thread_count, default=2, help="torch intra-op threads for the batch-32 training measurement")
    parser.add_argument("--infer-threads", type=thread_count, default=1, help="torch intra-op threads for batch-1 inference and scipy")
    parser.add_argument("--scipy-repeats", type=positive_int, default=3, help="repetitions of the scipy reference")
    parser.add_argument("--profile", action="store_true", help="also break the inference time of (a) down by solver stage")
    parser.add_argument(
        "--against",
        metavar="PATH",
        type=checkout_root,
        default=None,
        help="another checkout of the project: run the benchmark alternately there and here",
    )
    parser.add_argument("--rounds", type=positive_int, default=3, help="--against: runs of the benchmark in each checkout, alternating")
    parser.add_argument(
        "--batches",
        type=batch_sizes,
        default=(1,),
        metavar="N[,N...]",
        help="inference batch sizes, comma-separated (e.g. 1,32,1024; batch 1 is always measured)",
    )
    add_device_argument(parser, "the solves of (a) and (b)", default="cpu")


def batch_sizes(text: str) -> tuple[int, ...]:
    """argparse type: comma-separated batch sizes, each an integer >= 1, without repeats."""
    sizes = []
    for part in text.split(","):
        try:
            n = int(part.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"batch sizes must be integers >= 1, got {part.strip()!r} in {text!r}") from None
        if n < 1:
            raise argparse.ArgumentTypeError(f"batch sizes must be integers >= 1, got {n} in {text!r}")
        if n in sizes:
            raise argparse.ArgumentTypeError(f"batch size {n} is given twice in {text!r}")
        sizes.append(n)
    return tuple(sizes)


def bench_scene(i: int) -> Scene:
    """The benchmark's scene ``i``: a straight three-lane road with four neighbours, drawn from seed ``i``."""
    rng = np.random.default_rng(i)
    nbs = [(20.0 + 5 * rng.random(), 0.0, 12.0), (-15.0 - 5 * rng.random(), 4.0, 24.0), (35.0, -4.0, 22.0), (60.0, 4.0, 25.0)]
    return make_straight_scene(float(rng.uniform(15, 25)), neighbors=nbs, speed_limits=(27.0, 25.0, 23.0))


def _median_ms(fn, repeats: int, sync=None) -> float:
    """Median wall time of ``fn()`` in ms, after one warm-up call; ``sync()`` (where given) ends each
    timed call, e.g. ``torch.cuda.synchronize`` so that queued GPU work counts."""
    sync = sync or (lambda: None)
    fn()  # warm-up
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


# the solver's stages, by the functions that compute them (module, function name, what it is)
PROFILE_STAGES = (
    ("lanechange.planner.solver", "_check_inputs", "checks and PlannerContext.from_scene"),
    ("lanechange.planner.solver", "step_constants", "StepConstants of the solve"),
    ("lanechange.planner.solver", "rollout", "bicycle-model rollouts"),
    ("lanechange.planner.solver", "step_terms", "residuals of a trial point (step_terms)"),
    ("lanechange.planner.objective", "jacobian", "their state Jacobian"),
    ("lanechange.planner.solver", "rollout_jacobian_factors", "rollout Jacobian factors U, V"),
    ("lanechange.planner.solver", "normal_equations", "normal equations (without the Jacobian above)"),
    ("lanechange.planner.solver", "damped_step", "damped Cholesky solve"),
    ("lanechange.planner.solver", "decision_step", "decision steps"),
    ("lanechange.planner.solver", "_lane_cost", "costs"),
    ("lanechange.planner.solver", "_control_cost", "costs"),
    ("lanechange.planner.solver", "_decision_penalty", "costs"),
)


@contextlib.contextmanager
def _stage_timer(totals: dict):
    """Wrap the solver's stage functions so that their wall time adds up in ``totals`` (nested
    stages are subtracted from their callers)."""
    import importlib

    from lanechange.planner import objective

    stack: list[float] = []  # child time of the open calls
    patched = []

    def wrap(fn, label):
        def timed(*a, **k):
            stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter() - t0
                child = stack.pop()
                totals[label] += dt - child
                if stack:
                    stack[-1] += dt

        return timed

    for module_name, name, label in PROFILE_STAGES:
        if name == "jacobian":  # the lazily evaluated Jacobian of StepTerms
            prop = objective.StepTerms.J
            get = wrap(prop.fget, label)
            patched.append((objective.StepTerms, "J", prop))
            objective.StepTerms.J = property(get)
            continue
        module = importlib.import_module(module_name)
        fn = getattr(module, name)
        patched.append((module, name, fn))
        setattr(module, name, wrap(fn, label))
    try:
        yield
    finally:
        for owner, name, original in reversed(patched):
            setattr(owner, name, original)


def _count_torch_calls(fn) -> int:
    """The number of torch functions and tensor methods one call of ``fn`` makes."""
    from torch.overrides import TorchFunctionMode

    class Count(TorchFunctionMode):
        calls = 0

        def __torch_function__(self, func, types, args=(), kwargs=None):
            Count.calls += 1
            return func(*args, **(kwargs or {}))

    with Count():
        fn()
    return Count.calls


TARGETS_MS = {"infer_b1_ms": 5.0, "train_b32_ms": 50.0}
"""The issue's targets: inference at batch 1 and training at batch 32, per solve."""


def bare_call_us(calls: int = 20000) -> float:
    """Median time (us) of one trivial torch call made from Python (``x.add(1.0)`` on a (1, 50) float32
    tensor under inference mode), over five loops of ``calls``: the least any torch call costs here."""
    x = torch.zeros(1, 50)
    loops = []
    with torch.inference_mode():
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(calls):
                x.add(1.0)
            loops.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(loops)


def profile_inference(solve_once, repeats: int, target_ms: float = TARGETS_MS["infer_b1_ms"]) -> dict:
    """Per-solve wall time of each solver stage (ms), the rest of the solve, and the torch calls: how many,
    what each costs on average, what a bare call costs here (:func:`bare_call_us`), the time the solve's calls
    would take if each were bare, and how many bare calls fit in ``target_ms``."""
    totals: dict = collections.defaultdict(float)
    solve_once()
    with _stage_timer(totals):
        t0 = time.perf_counter()
        for _ in range(repeats):
            solve_once()
        wall = (time.perf_counter() - t0) / repeats * 1e3
    stages = {label: round(v / repeats * 1e3, 3) for label, v in sorted(totals.items(), key=lambda kv: -kv[1])}
    stages["iteration bookkeeping (the rest)"] = round(wall - sum(stages.values()), 3)
    calls = _count_torch_calls(solve_once)
    plain = _median_ms(solve_once, repeats)
    bare = bare_call_us()
    return {
        "stages_ms": stages,
        "profiled_solve_ms": round(wall, 3),
        "torch_calls_per_solve": calls,
        "us_per_torch_call": round(plain * 1e3 / calls, 2),
        "us_per_bare_call": round(bare, 2),
        "calls_as_bare_ms": round(calls * bare / 1e3, 2),
        "bare_calls_in_target": int(target_ms * 1e3 / bare),
    }


COMPARED = ("infer_b1_ms", "train_b32_ms")  # what --against compares (with the other --batches' keys)


def checkout_root(path: str) -> Path:
    """argparse type: the root of a checkout of the project (it has lanechange/bench/planner.py)."""
    root = Path(path).expanduser().resolve()
    if not (root / "lanechange" / "bench" / "planner.py").is_file():
        raise argparse.ArgumentTypeError(f"{path!r} is not a checkout of the project (no lanechange/bench/planner.py in it)")
    return root


def _bench_in(root: Path, args) -> dict:
    """One run of this benchmark (without scipy's reference beyond one repeat) in the checkout at ``root``."""
    cmd = [sys.executable, "-m", "lanechange.bench", "planner", "--json", "--repeats", str(args.repeats), "--scipy-repeats", "1"]
    cmd += ["--threads", str(args.threads), "--infer-threads", str(args.infer_threads)]
    if getattr(args, "device", "cpu") != "cpu":  # a checkout from before --device runs on the CPU only
        cmd += ["--device", args.device]
    if tuple(getattr(args, "batches", (1,))) != (1,):  # likewise one from before --batches
        cmd += ["--batches", ",".join(map(str, args.batches))]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # each side imports the code under its cwd
    out = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        last = out.stderr.strip().splitlines()[-1:] or [f"exit status {out.returncode}"]
        raise CleanFailure(f"the planner benchmark failed in {root}: {last[0]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_against(args) -> dict:
    """The benchmark alternately here and in ``args.against``, ``args.rounds`` times each: medians and ratios."""
    other = args.against
    here = Path(__file__).resolve().parents[2]
    runs: dict[str, list[dict]] = {"this": [], "other": []}
    for i in range(args.rounds):
        order = (("this", here), ("other", other)) if i % 2 == 0 else (("other", other), ("this", here))  # ABBA...
        for side, root in order:
            runs[side].append(_bench_in(root, args))
    out: dict = {"this": str(here), "other": str(other), "rounds": args.rounds, "repeats": args.repeats}
    keys = dict.fromkeys(list(COMPARED) + [f"infer_b{n}_ms" for n in getattr(args, "batches", (1,))])
    for key in keys:
        mine = statistics.median(r[key] for r in runs["this"])
        theirs = statistics.median(r[key] for r in runs["other"])
        pairs = statistics.median(a[key] / b[key] for a, b in zip(runs["this"], runs["other"], strict=True))
        out[key] = {"this": round(mine, 3), "other": round(theirs, 3), "ratio": round(mine / theirs, 3), "round_ratio": round(pairs, 3)}
        out[key + "_runs"] = {"this": [r[key] for r in runs["this"]], "other": [r[key] for r in runs["other"]]}
    return out


def run(args) -> dict:
    device = resolve_device(getattr(args, "device", "cpu"))  # --device cuda without CUDA: refused before any run
    if args.profile and device.type != "cpu":
        raise UsageError("--profile times the solver's stages as CPU calls; on CUDA they run asynchronously: pass --device cpu")
    if getattr(args, "against", None):
        return run_against(args)
    return run_here(args, device)


def run_here(args, device: torch.device | None = None) -> dict:
    from lanechange.planner import RESIDUALS_PER_STEP, PlannerContext, PlannerWeights, solve
    from lanechange.planner.bounds import control_extremes
    from lanechange.planner.reference import scipy_least_squares
    from lanechange.planner.solver import initial_decisions

    device = device or torch.device("cpu")
    sync = torch.cuda.synchronize if device.type == "cuda" else None
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(args.infer_threads)  # batch 1: ops too small to gain from threads
    try:
        T = 50
        infer, train = SolverSettings.inference(), SolverSettings.train()
        # problem (a), made on the CPU (scipy's reference solves it there) and moved to the device
        scene1_cpu = bench_scene(0)
        pred1_cpu, u1_cpu, b1_cpu = constant_velocity_prediction(scene1_cpu), torch.zeros(1, T, 2), torch.tensor([[0.3, 0.5, 0.2]])
        scene1 = scene1_cpu if device.type == "cpu" else scene1_cpu.to(device)
        pred1, u1, b1 = pred1_cpu.to(device), u1_cpu.to(device), b1_cpu.to(device)
        weights = PlannerWeights().to(device)
        t0 = time.perf_counter()
        with torch.no_grad():
            res1 = solve(scene1, pred1, u1, b1, weights, settings=infer)
        first_ms = (time.perf_counter() - t0) * 1e3  # with LANECHANGE_PLANNER_COMPILE=1: the compile
        infer_ms = {}
        for n in dict.fromkeys((1, *getattr(args, "batches", (1,)))):  # batch 1 always
            if n == 1:
                infer_ms[n] = _median_ms(lambda: solve(scene1, pred1, u1, b1, weights, settings=infer), args.repeats, sync)
                continue
            scene_n = Scene.stack([bench_scene(i) for i in range(n)]).to(device)
            pred_n, u_n, b_n = constant_velocity_prediction(scene_n), torch.zeros(n, T, 2, device=device), b1.expand(n, 3).contiguous()
            torch.set_num_threads(args.threads)
            infer_ms[n] = _median_ms(functools.partial(solve, scene_n, pred_n, u_n, b_n, weights, settings=infer), args.repeats, sync)
            torch.set_num_threads(args.infer_threads)

        scene32 = Scene.stack([bench_scene(i) for i in range(32)]).to(device)
        pred32 = constant_velocity_prediction(scene32)

        planned = [res1.controls]  # every solve's controls, for the largest planned |a|, |delta| and rate

        def train_step():
            pred = pred32.clone().requires_grad_(True)
            u0 = torch.zeros(32, T, 2, device=device, requires_grad=True)
            b0 = torch.full((32, 3), 1 / 3, device=device, requires_grad=True)
            weights.zero_grad(set_to_none=True)
            res = solve(scene32, pred, u0, b0, weights, settings=train)
            planned.append(res.controls)
            loss = res.final_cost.mean() + res.trajectory[..., :2].square().mean()
            loss.backward()

        torch.set_num_threads(args.threads)
        train_ms = _median_ms(train_step, max(3, args.repeats // 2), sync)
        torch.set_num_threads(args.infer_threads)

        # scipy reference, on the CPU: same residuals, same start, analytic Jacobian
        ctx = PlannerContext.from_scene(scene1_cpu.to(dtype=torch.float64), pred1_cpu.double())
        s0 = initial_decisions(b1_cpu.double(), ctx.lane_mask, T, infer.b_floor).sqrt()
        cpu_weights = weights if device.type == "cpu" else PlannerWeights()
        sols = []

        def scipy_solve():
            sols.append(scipy_least_squares(ctx, u1_cpu.double(), s0, cpu_weights, bounds=infer.bounds))

        scipy_ms = _median_ms(scipy_solve, args.scipy_repeats)
        sol = sols[-1]
        profile = {}
        if args.profile:

            def infer_once():
                return solve(scene1, pred1, u1, b1, weights, settings=infer)

            profile = {"profile": profile_inference(infer_once, args.repeats)}
        return {
            **{f"infer_b{n}_ms": round(ms, 3) for n, ms in infer_ms.items()},
            "infer_b1_first_ms": round(first_ms, 3),
            "compiled_stages": compile_requested(),
            "keeps_freed_memory": keep_freed_memory(),  # run_cli's call, remembered
            "train_b32_ms": round(train_ms, 3),
            "scipy_b1_ms": round(scipy_ms, 3),
            "infer_iterations": infer.iterations,
            "train_iterations": train.iterations,
            "infer_beta": infer.beta,
            "train_beta": train.beta,
            "T": T,
            "variables": 5 * T,
            "residuals": RESIDUALS_PER_STEP * T,
            "infer_final_cost": round(float(res1.final_cost[0]), 4),
            "scipy_final_cost": round(float(2 * sol.cost), 4),
            "scipy_nfev": int(sol.nfev),
            **control_extremes(*planned),
            "threads_train": args.threads,
            "threads_infer": args.infer_threads,
            "device": str(device),
            "targets_ms": dict(TARGETS_MS),
            **profile,
        }
    finally:
        torch.set_num_threads(prev_threads)

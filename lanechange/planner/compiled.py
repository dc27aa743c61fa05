"""Opt-in ``torch.compile`` of the solver's pure stages, for inference.

With the environment variable ``LANECHANGE_PLANNER_COMPILE=1``, the stages that are pure tensor
functions without data-dependent Python tests and with enough small ops to pay a compiled call's
own overhead (about 70 us per call here; the bicycle-model rollout alone does not: 78 us compiled
against 66 us eager) run compiled while autograd is off: the step residuals with their state
Jacobian, the rollout Jacobian factors and the normal equations (in ``solve``'s inference mode);
training and everything with autograd stay eager. Each stage is
compiled once per process and input shape (the first solves pay it: seconds to tens of seconds);
off by default, so tests and one-off runs never pay it. The compiled stages compute the same
values up to float rounding (fused kernels sum in another order).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable

import torch

ENV = "LANECHANGE_PLANNER_COMPILE"


def compile_requested() -> bool:
    """Whether the environment opts in (``LANECHANGE_PLANNER_COMPILE=1``)."""
    return os.environ.get(ENV, "") == "1"


def compile_enabled() -> bool:
    """Whether the current call may use a compiled stage: opted in and autograd off."""
    return compile_requested() and not torch.is_grad_enabled()


@functools.cache
def compiled(fn: Callable) -> Callable:
    """``torch.compile`` of ``fn``, made once per function (shapes that change are recompiled, then dynamic)."""
    return torch.compile(fn, dynamic=None)

"""Solves asked for one at a time, run one at a time or together in one batch.

An agent that plans states each solve it needs as a :class:`SolveRequest` (a batch of scenes with its
inputs, its weights and settings), a request as lanechange.batching drives them: ``answer()`` solves
it alone; :func:`solve_requests` (``SolveRequest.answer_all``) solves many requests, e.g. those of
several episodes at the same step, as few batches as their settings allow, and gives each request
its own rows. The solver plans each request's rows in a batch as it plans them alone: each row with its
own steering in effect (``ControlBounds.of_rows``), each request's rows tested together by the map
into the bounds and multiplied by the steering-rate Hessian together (``ControlBounds.coupling``).
Only the rounding can differ, so a plan can differ from its plan alone in the last bits: a
vectorised elementwise op (e.g. a softplus) computes the elements at a tensor's end by another code
path, and torch computes the matrix products of a batch of one (a request of one row solved alone)
by other kernels than those of a larger batch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from lanechange.batching import answer_in_batches, same_weights

from .config import ControlBounds, SolverSettings
from .solver import PlanResult, solve, solve_lane_starts


@dataclass(frozen=True)
class SolveRequest:
    """One solve: ``solve_lane_starts`` (``lane_starts``) or ``solve`` of a batch of scenes with these
    inputs, cost weights and settings (inference)."""

    scene: Any
    predictions: torch.Tensor
    u_init: torch.Tensor
    b_init: torch.Tensor
    weights: Any
    settings: SolverSettings
    lane_starts: bool

    def solve(self) -> PlanResult:
        """The plan of this request alone."""
        plan = solve_lane_starts if self.lane_starts else solve
        return plan(self.scene, self.predictions, self.u_init, self.b_init, self.weights, settings=self.settings)

    def answer(self) -> PlanResult:
        """The plan of this request alone (lanechange.batching's request)."""
        return self.solve()

    @classmethod
    def answer_all(cls, requests: list[SolveRequest]) -> list[PlanResult]:
        """Each request's plan, solved together where they allow (:func:`solve_requests`)."""
        return solve_requests(requests)


def solve_requests(requests: list[SolveRequest]) -> list[PlanResult]:
    """Each request's plan, the requests that can share a batch (the same kind of solve, settings
    apart from the steering in effect, and equal weights) solved in one."""
    return answer_in_batches(requests, _batchable, lambda r: r.solve(), lambda group: _stacked(group).solve(), plan_rows)


def plan_rows(result: PlanResult, rows: slice) -> PlanResult:
    """The PlanResult of the batch rows ``rows`` of ``result``."""
    fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    picked = {k: v[rows] for k, v in fields.items() if isinstance(v, torch.Tensor)}
    return dataclasses.replace(result, **picked, cost_terms={k: v[rows] for k, v in result.cost_terms.items()})


def plan_rows_where(mask: torch.Tensor, a: PlanResult, b: PlanResult) -> PlanResult:
    """The PlanResult of ``a``'s rows where ``mask`` (B,) holds and ``b``'s elsewhere (``b``'s per-term costs
    and optional fields where only it has them)."""

    def pick(x, y):
        if not isinstance(x, torch.Tensor) or not isinstance(y, torch.Tensor):
            return y
        return torch.where(mask.reshape(-1, *([1] * (y.dim() - 1))), x, y)

    fields = {f.name: pick(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(b) if f.name != "cost_terms"}
    costs = {k: pick(a.cost_terms.get(k), v) for k, v in b.cost_terms.items()}
    return dataclasses.replace(b, **fields, cost_terms=costs)


def _stacked(requests: list[SolveRequest]) -> SolveRequest:
    """One request of all the requests' rows, each row with its own steering in effect, each
    request's rows one group of the bounds (``ControlBounds.coupling``: mapped as that request alone)."""
    first = requests[0]
    bounds = first.settings.bounds
    if bounds is not None:
        coupling = [k for k, r in enumerate(requests) for _ in range(r.scene.batch_size)]
        if bounds.steering_now is None:
            bounds = dataclasses.replace(bounds, coupling=tuple(coupling))
        else:
            bounds = ControlBounds.of_rows([row for r in requests for row in _row_bounds(r.settings.bounds, r.scene.batch_size)], coupling)
    return dataclasses.replace(
        first,
        scene=type(first.scene).stack([r.scene for r in requests]),
        predictions=torch.cat([r.predictions for r in requests]),
        u_init=torch.cat([r.u_init for r in requests]),
        b_init=torch.cat([r.b_init for r in requests]),
        settings=dataclasses.replace(first.settings, bounds=bounds),
    )


def _row_bounds(bounds: ControlBounds, rows: int) -> list[ControlBounds]:
    """The bounds of each of a request's ``rows``, with one steering in effect each."""
    now = bounds.steering_now
    values = now if isinstance(now, tuple) else (now,) * rows
    return [dataclasses.replace(bounds, steering_now=float(v)) for v in values]


def _batchable(a: SolveRequest, b: SolveRequest) -> bool:
    """The two requests can be solved in one batch: the same kind of solve, the same settings apart
    from each row's steering in effect (both set or both unset), the same scene fields and dtype,
    and equal weights."""
    if a.lane_starts != b.lane_starts or _without_steering(a.settings) != _without_steering(b.settings):
        return False  # (equal settings have bounds on both or on neither)
    if a.settings.bounds is not None and (a.settings.bounds.steering_now is None) != (b.settings.bounds.steering_now is None):
        return False
    if a.settings.bounds is not None and (a.settings.bounds.coupling is not None or b.settings.bounds.coupling is not None):
        return False
    if a.scene.tensor_fields().keys() != b.scene.tensor_fields().keys() or a.u_init.dtype != b.u_init.dtype:
        return False
    if a.u_init.device != b.u_init.device or a.predictions.shape[1:] != b.predictions.shape[1:]:
        return False
    return same_weights(a.weights, b.weights)


def _without_steering(settings: SolverSettings) -> SolverSettings:
    """The settings with no steering in effect."""
    if settings.bounds is None:
        return settings
    return dataclasses.replace(settings, bounds=dataclasses.replace(settings.bounds, steering_now=None))

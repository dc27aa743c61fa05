"""Control bounds by construction: the planned controls u (B, T, 2) = (a, delta) lie in a
:class:`lanechange.planner.config.ControlBounds` at every iterate.

The solver's control step is a projected (box-constrained) Levenberg-Marquardt step:

* :func:`feasible_controls` maps any controls into the feasible set (the acceleration and the
  steering clamped to their ranges, then the steering clamped forward in time to within the rate
  bound of the step before, the first step's of the steering in effect now where the bounds know
  it: ``ControlBounds.steering_now``); it is the identity on feasible controls, so where no bound
  is active the solver's iterates, values and gradients are those of the unbounded solver. It is
  applied to the initial controls and to every trial point.
* :func:`hold_at_bounds` holds the variables at a range's end whose gradient pushes outward (their
  rows and columns of the normal equations become the identity, their gradient 0), so the step
  moves the free variables only.

:func:`bound_violation` and :func:`within_bounds` check a control tensor against the bounds (the
tests, and the agents' ``plan_bound_violation_rate``).
"""

from __future__ import annotations

import functools

import torch

from .config import ControlBounds
from .terms.base import const_tensor

BOUND_TOL = 1e-6
"""The tolerance of :func:`within_bounds` (m/s^2, rad, rad per step)."""


def bound_violation(u: torch.Tensor, bounds: ControlBounds) -> torch.Tensor:
    """(B,): the largest amount by which the controls u (B, T, 2) leave the bounds (0 where inside):
    acceleration and steering outside their ranges, a steering change between consecutive steps
    above the rate bound (and, where ``bounds.steering_now`` is set, between it and the first step).
    Non-finite controls count as infinitely far outside."""
    a, delta = u[..., 0], u[..., 1]
    (a_lo, a_hi), (d_lo, d_hi) = bounds.acceleration, bounds.steering
    out = torch.stack(((a - a_hi).amax(-1), (a_lo - a).amax(-1), (delta - d_hi).amax(-1), (d_lo - delta).amax(-1)), -1).amax(-1)
    if u.shape[1] > 1:
        out = torch.maximum(out, ((delta[:, 1:] - delta[:, :-1]).abs() - bounds.steering_rate).amax(-1))
    if bounds.steering_now is not None:
        out = torch.maximum(out, (delta[:, 0] - _steering_now(bounds, u)).abs() - bounds.steering_rate)
    out = out.clamp_min(0.0)
    return torch.where(torch.isfinite(u).all(-1).all(-1), out, torch.full_like(out, float("inf")))


def within_bounds(u: torch.Tensor, bounds: ControlBounds, tol: float = BOUND_TOL) -> torch.Tensor:
    """(B,) bool: the controls u (B, T, 2) lie within the bounds, up to ``tol``."""
    return bound_violation(u, bounds) <= tol


def feasible_controls(u: torch.Tensor, bounds: ControlBounds | None) -> torch.Tensor:
    """u (B, T, 2) mapped into the bounds: acceleration and steering clamped to their ranges, then
    each steering clamped to within ``steering_rate`` of the (already mapped) one before, forward in
    time, the first within ``steering_rate`` of ``bounds.steering_now`` where that is set. Feasible
    controls are returned unchanged (the same tensor); differentiable (a clamped entry passes no
    gradient). ``bounds`` None: u itself."""
    if bounds is None:
        return u
    if bounds.coupling is not None:
        return _feasible_by_group(u, bounds)
    if _inside(u, bounds):
        return u
    a, delta = _clamped(u, bounds)
    if bool(((delta[:, 1:] - delta[:, :-1]).abs() > bounds.steering_rate).any()):
        delta = _rate_clamped(delta, bounds)
    return torch.stack((a, delta), -1)


def _feasible_by_group(u: torch.Tensor, bounds: ControlBounds) -> torch.Tensor:
    """:func:`feasible_controls` of each group of rows (``bounds.coupling``) as of that group alone:
    the same tests over the group's rows, and the same values."""
    groups = torch.tensor(bounds.coupling, device=u.device)
    inside = _in_group(_inside_rows(u, bounds), groups, every=True)
    if bool(inside.all()):
        return u
    a, delta = _clamped(u, bounds)
    fast = _in_group(((delta[:, 1:] - delta[:, :-1]).abs() > bounds.steering_rate).any(-1), groups, every=False)
    if bool(fast.any()):
        delta = torch.where(fast[:, None], _rate_clamped(delta, bounds), delta)
    return torch.where(inside[:, None, None], u, torch.stack((a, delta), -1))


def _in_group(flags: torch.Tensor, groups: torch.Tensor, every: bool) -> torch.Tensor:
    """(B,) bool: for each row, whether every (``every``) or any row of its group has the flag."""
    counted = ~flags if every else flags
    per_group = torch.zeros(int(groups.max()) + 1, dtype=torch.long, device=flags.device).index_add_(0, groups, counted.long())
    return (per_group == 0)[groups] if every else (per_group > 0)[groups]


def _clamped(u: torch.Tensor, bounds: ControlBounds) -> tuple[torch.Tensor, torch.Tensor]:
    """The acceleration and steering (B, T) of u clamped to their ranges, the first steering to its
    range now (:func:`first_steering_range`)."""
    (a_lo, a_hi), (d_lo, d_hi) = bounds.acceleration, bounds.steering
    a = u[..., 0].clamp(a_lo, a_hi)
    delta = u[..., 1].clamp(d_lo, d_hi)
    if bounds.steering_now is not None:
        first_lo, first_hi = first_steering_range(bounds)
        if isinstance(first_lo, tuple):  # each row its own (the float values a scalar bound would be cast from)
            first_lo, first_hi = (torch.tensor(v, dtype=u.dtype, device=u.device)[:, None] for v in (first_lo, first_hi))
        delta = torch.cat((delta[:, :1].clamp(first_lo, first_hi), delta[:, 1:]), 1)
    return a, delta


def _rate_clamped(delta: torch.Tensor, bounds: ControlBounds) -> torch.Tensor:
    """The steering (B, T) with each step clamped to within ``steering_rate`` of the (already
    clamped) one before, forward in time, within the steering range."""
    (d_lo, d_hi), rate = bounds.steering, bounds.steering_rate
    steps = [delta[:, 0]]
    for t in range(1, delta.shape[1]):
        prev = steps[-1]
        steps.append(torch.minimum(torch.maximum(delta[:, t], (prev - rate).clamp_min(d_lo)), (prev + rate).clamp_max(d_hi)))
    return torch.stack(steps, 1)


def _inside(u: torch.Tensor, bounds: ControlBounds) -> bool:
    """Every control of u (B, T, 2) lies within the bounds exactly (``within_bounds`` with tol 0, by
    the same comparisons: a difference of two floats is <= 0 exactly where the first is <= the second)."""
    return bool(_inside_rows(u, bounds).all())


def _inside_rows(u: torch.Tensor, bounds: ControlBounds) -> torch.Tensor:
    """(B,) bool: :func:`_inside` of each row alone."""
    lo, hi = _range_ends(bounds, u.dtype, u.device)
    inside = ((u >= lo) & (u <= hi)).all(-1).all(-1)
    delta = u[..., 1]
    if u.shape[1] > 1:
        inside = inside & ((delta[:, 1:] - delta[:, :-1]).abs() <= bounds.steering_rate).all(-1)
    if bounds.steering_now is not None:
        inside = inside & ((delta[:, 0] - _steering_now(bounds, u)).abs() <= bounds.steering_rate)
    return inside


def _steering_now(bounds: ControlBounds, u: torch.Tensor) -> float | torch.Tensor:
    """The steering in effect of the bounds: a float, or with one per row a tensor (B,) of u's dtype
    (each value rounded as an op rounds a float it is given)."""
    if isinstance(bounds.steering_now, tuple):
        return torch.tensor(bounds.steering_now, dtype=u.dtype, device=u.device)
    return bounds.steering_now


@functools.lru_cache(maxsize=64)
def _range_ends(bounds: ControlBounds, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The lowest and highest (acceleration, steering) (2,) of the ranges."""
    lo = const_tensor((bounds.acceleration[0], bounds.steering[0]), dtype, device)
    hi = const_tensor((bounds.acceleration[1], bounds.steering[1]), dtype, device)
    return lo, hi


@functools.lru_cache(maxsize=64)
def _held_ends(bounds: ControlBounds, T: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The lowest and highest (acceleration, steering) of every step (T, 2), the first steering's
    range narrowed (:func:`first_steering_range`; (B, T, 2) where each row has its own); normal
    tensors even when made under inference mode."""
    lo, hi = _range_ends(bounds, dtype, device)
    if bounds.steering_now is None:
        return lo, hi
    with torch.inference_mode(False):
        first_lo, first_hi = first_steering_range(bounds)
        rows = len(first_lo) if isinstance(first_lo, tuple) else None
        shape = (T, 2) if rows is None else (rows, T, 2)
        lo = lo.expand(shape).clone()
        hi = hi.expand(shape).clone()
        if rows is None:
            lo[0, 1], hi[0, 1] = first_lo, first_hi
        else:
            lo[:, 0, 1] = torch.tensor(first_lo, dtype=dtype, device=device)
            hi[:, 0, 1] = torch.tensor(first_hi, dtype=dtype, device=device)
    return lo, hi


def first_steering_range(bounds: ControlBounds) -> tuple[float, float] | tuple[tuple[float, ...], tuple[float, ...]]:
    """(low, high) of the first planned steering: the steering range, narrowed to within
    ``steering_rate`` of ``steering_now`` where that is set; with a steering in effect per row, the
    rows' lows and highs."""
    lo, hi = bounds.steering
    now, rate = bounds.steering_now, bounds.steering_rate
    if now is None:
        return lo, hi
    if isinstance(now, tuple):
        return tuple(max(lo, v - rate) for v in now), tuple(min(hi, v + rate) for v in now)
    return max(lo, now - rate), min(hi, now + rate)


def hold_at_bounds(A: torch.Tensor, g: torch.Tensor, u: torch.Tensor, bounds: ControlBounds | None) -> tuple[torch.Tensor, torch.Tensor]:
    """The normal equations A (B, 2T, 2T), g (B, 2T) of the controls u (B, T, 2) with the variables
    held that sit at an end of their range (:func:`first_steering_range` for the first steering) and
    whose gradient g pushes outward (at the low end g > 0, at the high end g < 0): their rows and
    columns of A become those of the identity and their entries of g 0, so the step leaves them
    where they are. Unchanged where none is held."""
    if bounds is None:
        return A, g
    B, T = u.shape[:2]
    lo, hi = _held_ends(bounds, T, u.dtype, u.device)
    gu = g.detach().view(B, T, 2)
    held = (((u <= lo) & (gu > 0)) | ((u >= hi) & (gu < 0))).reshape(B, 2 * T)
    if not bool(held.any()):
        return A, g
    free = ~held
    A = torch.where(free[:, :, None] & free[:, None, :], A, 0.0)
    A.diagonal(dim1=-2, dim2=-1).add_(held.to(A.dtype))  # a fresh tensor: the held diagonal 0 -> 1, the rest + 0
    return A, g * free.to(g.dtype)


def control_extremes(*controls: torch.Tensor) -> dict[str, float]:
    """The largest planned |a| (m/s^2), |delta| (rad) and |delta(t) - delta(t-1)| (rad per step) over
    control tensors (B, T, 2): what a benchmark reports next to the bounds."""
    u = torch.cat([c.detach().reshape(-1, c.shape[-2], 2).float().cpu() for c in controls])
    return {
        "max_abs_accel_planned": float(u[..., 0].abs().max()),
        "max_abs_steer_planned": float(u[..., 1].abs().max()),
        "max_steer_rate_planned": float((u[:, 1:, 1] - u[:, :-1, 1]).abs().max()) if u.shape[1] > 1 else 0.0,
    }

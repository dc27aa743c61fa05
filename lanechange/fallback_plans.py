"""Fallback plans for a step whose constrained solve did not converge, and the choice among them.

:func:`braking_plan` brakes along the ego's current lane: the speed falls at a constant
deceleration to a stop and stays there, and the steering is pure pursuit of the lane's centreline
(slot 1 of ``Scene.lanes``), every control within the solver's :class:`ControlBounds` (the first
steering within the rate bound of the steering in effect).

:func:`latest_conflict` picks, per row, the candidate plan whose first imminent conflict comes
latest: a step flagged by :func:`lanechange.plan_checks.first_conflict_step` (an overlap of the
ego's footprint, ``CONFLICT_CLEARANCE_M`` wider on every side, with a predicted one, a red-line
crossing or a road-edge exit) within the first ``IMMINENT_S`` of the plan. A plan without one beats
every plan with one, and a tie goes to the earlier candidate: the first candidate is kept unless it
conflicts within ``IMMINENT_S`` and another conflicts later or not at all. Candidates named as
``ranked`` are ranked over the whole horizon too: among the plans without a conflict within
``IMMINENT_S``, one of them whose first conflict comes later (or never) beats the others.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from lanechange.dynamics import DT, WHEELBASE, rollout, step
from lanechange.plan_checks import first_conflict_step
from lanechange.planner import ControlBounds, PlanResult
from lanechange.planner.bounds import feasible_controls
from lanechange.planner.requests import plan_rows_where
from lanechange.scene import Scene

CONFLICT_CLEARANCE_M = 0.5  # m: the ego's footprint is checked this much wider on every side
IMMINENT_S = 1.5  # s: only conflicts this soon count in the choice
PURSUIT_PREVIEW_S = 1.5  # s: the pursued centreline point lies this far ahead at the current speed...
PURSUIT_MIN_PREVIEW_M = 10.0  # ...and at least this far (m)


def braking_controls(scene: Scene, deceleration: float, bounds: ControlBounds, steps: int, dt: float = DT) -> torch.Tensor:
    """(B, steps, 2): brake at ``deceleration`` (m/s^2, > 0) to a stop along the current lane, within ``bounds``."""
    if not (math.isfinite(deceleration) and deceleration > 0):
        raise ValueError(f"deceleration must be a finite number of m/s^2 > 0, got {deceleration!r}")
    deceleration = min(deceleration, -bounds.acceleration[0])
    state = scene.ego_state
    centreline = scene.lanes[:, 1, :, :2]  # (B, P, 2)
    lo, hi = bounds.steering
    now = bounds.steering_now
    previous = None if now is None else torch.as_tensor(now, dtype=state.dtype, device=state.device).expand(state.shape[0])
    controls = []
    for _ in range(steps):
        x, y, heading, speed = state.unbind(-1)
        a = (torch.clamp(speed - deceleration * dt, min=0.0) - speed.clamp_min(0.0)) / dt
        delta = _pursuit_steering(centreline, x, y, heading, speed).clamp(lo, hi)
        if previous is not None:
            delta = torch.maximum(torch.minimum(delta, previous + bounds.steering_rate), previous - bounds.steering_rate)
        control = torch.stack((a.clamp(bounds.acceleration[0], bounds.acceleration[1]), delta), -1)
        controls.append(control)
        state = step(state, control, dt=dt)
        previous = delta
    return feasible_controls(torch.stack(controls, 1), bounds)


def _pursuit_steering(
    centreline: torch.Tensor, x: torch.Tensor, y: torch.Tensor, heading: torch.Tensor, speed: torch.Tensor
) -> torch.Tensor:
    """(B,) the steering of the circle through the pose and the first centreline point ahead at least the preview away."""
    cos, sin = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
    dx, dy = centreline[..., 0] - x[:, None], centreline[..., 1] - y[:, None]
    ahead = dx * cos + dy * sin  # (B, P) along the heading
    left = -dx * sin + dy * cos
    preview = (speed.clamp_min(0.0) * PURSUIT_PREVIEW_S).clamp_min(PURSUIT_MIN_PREVIEW_M)
    far = (ahead > 0) & (dx * dx + dy * dy >= (preview * preview)[:, None])
    k = torch.where(far.any(-1), far.int().argmax(-1), centreline.shape[1] - 1)
    rows = torch.arange(centreline.shape[0], device=centreline.device)
    lx, ly = ahead[rows, k], left[rows, k]
    return torch.atan(2.0 * WHEELBASE * ly / (lx * lx + ly * ly).clamp_min(1e-6))


def braking_plan(scene: Scene, deceleration: float, bounds: ControlBounds, like: PlanResult) -> PlanResult:
    """A PlanResult (the shape of ``like``) of :func:`braking_controls`: lane keeping (alpha 0), not
    converged (no solve made it), its costs NaN, no lane starts."""
    T = like.controls.shape[1]
    controls = braking_controls(scene, deceleration, bounds, T).to(like.controls.dtype)
    keep = torch.zeros_like(like.decisions)
    keep[..., 1] = 1.0
    nan = torch.full_like(like.final_cost, float("nan"))
    return PlanResult(
        controls=controls,
        trajectory=rollout(scene.ego_state.to(controls.dtype), controls),
        decisions=keep,
        alpha_star=torch.zeros_like(like.alpha_star),
        cost_terms={k: nan.clone() for k in like.cost_terms},
        final_cost=nan,
        iterations=torch.zeros_like(like.iterations),
        converged=torch.zeros_like(like.converged),
        failed=torch.zeros_like(like.failed),
        b_init=keep.clone(),
    )


def latest_conflict(
    scene: Scene, predictions: torch.Tensor, candidates: Sequence[PlanResult], ranked: Sequence[int] = ()
) -> tuple[PlanResult, torch.Tensor, torch.Tensor]:
    """Per row, the candidate whose first conflict within ``IMMINENT_S`` comes latest (none: latest of
    all; ties: the earlier candidate), (B,) the index of the candidate picked and (K, B) each
    candidate's first conflict step (:func:`lanechange.plan_checks.first_conflict_step` with
    ``CONFLICT_CLEARANCE_M``; T where none). Among those without a conflict within ``IMMINENT_S``,
    the candidates of the indices ``ranked`` are ranked by their first conflict over the whole
    horizon: one whose conflict comes later (or never) beats the others. The candidates' optional
    fields (lane starts) are the first candidate's."""
    imminent = round(IMMINENT_S / DT)
    steps = torch.stack([first_conflict_step(scene, c.trajectory, predictions, CONFLICT_CLEARANCE_M) for c in candidates])  # (K, B)
    is_ranked = torch.tensor([k in ranked for k in range(len(candidates))], device=steps.device)[:, None]
    later = torch.where(is_ranked, steps.clamp(min=imminent), imminent)  # beyond IMMINENT_S: only the ranked ones differ
    key = steps.clamp(max=imminent) * (candidates[0].trajectory.shape[1] + 1) + later
    # the first maximum along K: the earliest candidate among those that rank highest
    best = key.max(0).values
    picked = (key == best).int().argmax(0)
    result = candidates[0]
    for k in range(1, len(candidates)):
        result = plan_rows_where(picked == k, candidates[k], result)
    return result, picked, steps

"""The planner's settings, one frozen dataclass per layer, with the paper's values as defaults.

* :class:`PlannerGeometry`: the objective's fixed (not learned) constants, carried by
  :class:`lanechange.planner.PlannerWeights`;
* :class:`ControlBounds`: the ranges every planned control lies in (acceleration, steering, steering
  rate), a field of :class:`SolverSettings`;
* :class:`SolverSettings`: the solver's step size, iterations, stopping rule and the behaviour that
  differs between training and inference (:meth:`SolverSettings.train`,
  :meth:`SolverSettings.inference`).

The objective's weights are declared, with their defaults, by the cost terms themselves
(:mod:`lanechange.planner.terms`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class PlannerGeometry:
    """Constants of the objective's residuals (not learned)."""

    eps: float = 1.0
    """m: the eps of the LV / NV distance residuals ``1 / sqrt(dd^2 + eps^2)``."""
    gap_lon: float = 2.0
    """m: added to the sum of the half-lengths of ego and agent for the collision ellipse."""
    headway_s: float = 0.0
    """s: a time headway at the ego's current speed, added to ``gap_lon`` (0: the fixed margin alone)."""
    gap_lat: float = 0.9
    """m: added to the sum of the half-widths; 0.9 puts the corners of two 5 x 2 m footprints inside the ellipse."""
    stop_margin: float = 1.0
    """m: kept between the ego's stopping point and the stop line at a red light."""
    red_smooth: float = 0.5
    """m: width of the red-light hinge's smoothed (softplus) corner."""
    red_decel: float = 4.0
    """m/s^2: the red-light hinge is on the point where the ego would stop braking at this deceleration
    (or at the deceleration the stop needs, up to ``red_decel_max``)."""
    red_decel_max: float = 6.0
    """m/s^2: the hardest braking the red-light term asks for (the default braking bound; a solve
    within bounds that brake less uses theirs, :meth:`braking_within`); a stop that needs more is
    planned at this deceleration beyond the line."""
    speeding_gain: float = 4.0
    """G: the efficiency's speeding hinge weighs G^2 times the efficiency weight."""
    lane_gate_smooth: float = 0.25
    """m: a stop line that holds one lane only (a lane's end) fades out over this lateral distance as
    the ego's centre leaves that lane (:mod:`lanechange.planner.terms.red_light`)."""

    def braking_within(self, bounds: ControlBounds | None) -> PlannerGeometry:
        """These constants with ``red_decel_max`` no harder than the braking ``bounds`` allow (None:
        unchanged)."""
        if bounds is None or -bounds.acceleration[0] >= self.red_decel_max:
            return self
        return dataclasses.replace(self, red_decel_max=max(-bounds.acceleration[0], 0.1))


CONSTRAINT_MODES = ("penalty", "augmented-lagrangian")

STEERING_RATE = 0.1
"""rad per 0.1 s step: the default bound on |delta(t) - delta(t-1)| (the reason: docs/design-notes.md)."""


@dataclass(frozen=True)
class ControlBounds:
    """The box every planned control lies in, in the planner's ego frame (y left, steering positive to
    the left). Defaults: the env's ranges (``envs.config`` ``acceleration_range``, ``steering_range``)."""

    acceleration: tuple[float, float] = (-6.0, 4.0)
    """m/s^2: (lowest, highest) acceleration."""
    steering: tuple[float, float] = (-0.5, 0.5)
    """rad: (lowest, highest) steering angle (positive: to the left)."""
    steering_rate: float = STEERING_RATE
    """rad per step: the largest |delta(t) - delta(t-1)| between consecutive planned steps."""
    steering_now: float | tuple[float, ...] | None = None
    """rad: the steering in effect now (the control executed last); the first planned steering lies
    within ``steering_rate`` of it. A tuple gives each row of the batch its own (:meth:`of_rows`).
    None: the first step is free (a batch of unrelated scenes)."""
    coupling: tuple[int, ...] | None = None
    """The group of each row: rows of one group are mapped into the bounds together, as the rows of a
    batch without groups are (:func:`lanechange.planner.bounds.feasible_controls` tests the group's
    rows together), so that a batch of groups maps each group as that group alone. None: the batch
    is one group."""

    def at(self, steering_now: float | None) -> ControlBounds:
        """These bounds with the steering in effect now set to ``steering_now`` (clamped into the
        steering range)."""
        if steering_now is not None:
            steering_now = min(max(float(steering_now), self.steering[0]), self.steering[1])
        return dataclasses.replace(self, steering_now=steering_now)

    @staticmethod
    def of_rows(rows: Sequence[ControlBounds], coupling: Sequence[int] | None = None) -> ControlBounds:
        """The bounds of a batch whose row i has ``rows[i]``: the same ranges, each row's steering in
        effect (a float each), and the rows' groups (``coupling``); a ValueError where the ranges
        differ or a row has no steering in effect."""
        first = dataclasses.replace(rows[0], steering_now=None)
        if any(dataclasses.replace(r, steering_now=None) != first for r in rows):
            raise ValueError("ControlBounds.of_rows: the rows' bounds have different ranges")
        if any(not isinstance(r.steering_now, float) for r in rows):
            raise ValueError("ControlBounds.of_rows: every row needs one steering in effect (a float)")
        groups = None if coupling is None else tuple(int(g) for g in coupling)
        return dataclasses.replace(first, steering_now=tuple(r.steering_now for r in rows), coupling=groups)

    def rows(self, index: Sequence[int]) -> ControlBounds:
        """These bounds for the batch of rows ``index`` of this one's (a per-row steering in effect
        and the rows' groups selected; a single steering in effect, or none, kept)."""
        now = tuple(self.steering_now[i] for i in index) if isinstance(self.steering_now, tuple) else self.steering_now
        coupling = None if self.coupling is None else tuple(self.coupling[i] for i in index)
        return dataclasses.replace(self, steering_now=now, coupling=coupling)

    def per_row_count(self) -> int | None:
        """How many rows these bounds describe one by one (None: any batch)."""
        if isinstance(self.steering_now, tuple):
            return len(self.steering_now)
        return None if self.coupling is None else len(self.coupling)

    @classmethod
    def from_env_config(cls, config: dict, steering_rate: float = STEERING_RATE) -> ControlBounds:
        """The bounds of an env's ``acceleration_range`` and ``steering_range`` (highway-env's positive
        steering turns right, the planner's left: the steering range is mirrored)."""
        a_lo, a_hi = (float(v) for v in config["acceleration_range"])
        s_lo, s_hi = (float(v) for v in config["steering_range"])
        return cls(acceleration=(a_lo, a_hi), steering=(-s_hi, -s_lo), steering_rate=float(steering_rate)).validated()

    def validated(self) -> ControlBounds:
        """Self, or :class:`lanechange.errors.PlannerInputError` naming the bound out of range."""
        import math

        from lanechange.errors import PlannerInputError

        for name, (lo, hi) in (("acceleration", self.acceleration), ("steering", self.steering)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise PlannerInputError(f"bounds.{name} must be finite (low, high) with low < high, got {(lo, hi)}")
        if not (math.isfinite(self.steering_rate) and self.steering_rate > 0):
            raise PlannerInputError(f"bounds.steering_rate must be finite and > 0, got {self.steering_rate}")
        now = self.steering_now if isinstance(self.steering_now, tuple) else () if self.steering_now is None else (self.steering_now,)
        if not all(self.steering[0] <= v <= self.steering[1] for v in now):
            raise PlannerInputError(f"bounds.steering_now must lie in the steering range {self.steering}, got {self.steering_now}")
        if isinstance(self.steering_now, tuple) and self.coupling is not None and len(self.coupling) != len(self.steering_now):
            raise PlannerInputError(f"bounds.coupling has {len(self.coupling)} rows and bounds.steering_now {len(self.steering_now)}")
        return self


@dataclass(frozen=True)
class SolverSettings:
    """How :func:`lanechange.planner.solve` iterates. Defaults: inference, the paper's beta 0.5 and 10 iterations."""

    beta: float = 0.5
    """Step size of both the control and the decision step, in (0, 1]."""
    iterations: int = 10
    """Iterations (block Gauss-Seidel sweeps) at most."""
    ftol: float = 1e-3
    """Converged when an iteration lowers the cost by at most ftol * cost (and every b(t) is near a vertex)."""
    b_tol: float = 0.01
    """Converged decisions: every b(t) within this distance of its target vertex."""
    damping: float = 1e-2
    """Initial Levenberg-Marquardt lambda."""
    b_floor: float = 0.02
    """Share of the uniform distribution over the available lanes mixed into the initial decision."""
    backtracks: int = 2
    """Halvings of a rejected control step tried within an iteration."""
    differentiable: bool = False
    """Run with autograd (the unrolled iterations are differentiable); else under ``torch.inference_mode``."""
    early_stop: bool = True
    """Stop once every element of the batch has converged (else run every iteration)."""
    snap_decisions: bool = True
    """Snap the final decisions to the exact minimiser at the final controls (the cheapest lane of every step)."""
    constraints: str = "penalty"
    """How collision, red light and road edge enter: "penalty" (the paper's soft hinges, weight 200) or
    "augmented-lagrangian" (hard constraints c <= 0 per step, :mod:`lanechange.planner.augmented_lagrangian`;
    ``iterations`` is then unused: the solve runs ``al_outer_iterations`` x ``al_inner_iterations``)."""
    al_penalty: float = 100.0
    """Augmented Lagrangian: the initial penalty rho (a cost (rho / 2) max(0, c + lambda / rho)^2, c in m)."""
    al_growth: float = 10.0
    """Augmented Lagrangian: rho is multiplied by this after a round whose largest violation did not shrink enough."""
    al_outer_iterations: int = 4
    """Augmented Lagrangian: rounds of multiplier (and penalty) updates at most (inference stops at the first feasible one)."""
    al_inner_iterations: int = 5
    """Augmented Lagrangian: Gauss-Newton iterations per round (at fixed multipliers and penalty)."""
    al_tol: float = 0.05
    """Augmented Lagrangian, m: every constraint within this of c <= -al_margin is feasible (inference stops early there)."""
    al_margin: float = 0.05
    """Augmented Lagrangian, m: the constraints are asked for as c <= -al_margin, so that a plan feasible
    within ``al_tol`` keeps c <= al_tol - al_margin (0 at the defaults)."""
    bounds: ControlBounds | None = ControlBounds()
    """The ranges every planned control lies in (:mod:`lanechange.planner.bounds`); None: unbounded."""
    stop_beaten_starts: bool = False
    """:func:`lanechange.planner.solve_lane_starts` only: a lane start stops iterating once another start
    of the same scene has converged at a lower cost than its current one (its cost could still have
    fallen below: this can change the winner). False: every start runs until it converges."""

    @classmethod
    def inference(cls, **changes) -> SolverSettings:
        """The paper's inference settings: beta 0.5, 10 iterations, early stop, no autograd."""
        return dataclasses.replace(cls(), **changes)

    @classmethod
    def train(cls, **changes) -> SolverSettings:
        """The paper's training settings: beta 0.4, 2 unrolled iterations with autograd, every iteration run,
        no backtracking and no final snap (each would make the number of steps depend on the data)."""
        base = cls(beta=0.4, iterations=2, backtracks=0, differentiable=True, early_stop=False, snap_decisions=False)
        return dataclasses.replace(base, **changes)

    def validated(self) -> SolverSettings:
        """Self, or :class:`lanechange.errors.PlannerInputError` naming the setting out of range."""
        from lanechange.errors import PlannerInputError

        if not 0 < self.beta <= 1:
            raise PlannerInputError(f"beta must be in (0, 1], got {self.beta}")
        if self.iterations < 0:
            raise PlannerInputError(f"iterations must be >= 0, got {self.iterations}")
        if self.backtracks < 0:
            raise PlannerInputError(f"backtracks must be >= 0, got {self.backtracks}")
        if self.constraints not in CONSTRAINT_MODES:
            raise PlannerInputError(f"constraints must be one of {', '.join(CONSTRAINT_MODES)}, got {self.constraints!r}")
        if not self.al_penalty > 0 or not self.al_growth >= 1 or not self.al_tol >= 0 or not self.al_margin >= 0:
            raise PlannerInputError(
                "al_penalty must be > 0, al_growth >= 1 and al_tol, al_margin >= 0, got "
                f"{self.al_penalty}, {self.al_growth}, {self.al_tol}, {self.al_margin}"
            )
        if self.al_outer_iterations < 1 or self.al_inner_iterations < 0:
            raise PlannerInputError(
                f"al_outer_iterations must be >= 1 and al_inner_iterations >= 0, got {self.al_outer_iterations}, {self.al_inner_iterations}"
            )
        if self.bounds is not None:
            if not isinstance(self.bounds, ControlBounds):
                raise PlannerInputError(f"bounds must be a ControlBounds or None, got {type(self.bounds).__name__}")
            self.bounds.validated()
        return self

    def record(self) -> dict:
        """The settings as a JSON-ready dict (what a run records about its solver; the bounds' ranges as
        lists, without the steering in effect, which changes every step)."""
        out = dataclasses.asdict(self)
        if out["bounds"] is not None:
            per_row = ("steering_now", "coupling")
            out["bounds"] = {k: list(v) if isinstance(v, tuple) else v for k, v in out["bounds"].items() if k not in per_row}
        return out

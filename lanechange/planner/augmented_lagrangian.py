"""Hard constraints by augmented Lagrangian (``SolverSettings(constraints="augmented-lagrangian")``).

The paper's hard terms are soft hinges of a fixed weight (200): a large enough gain in progress or
comfort buys a violation. Here three of them are inequality constraints ``c(x(t)) <= 0`` per step,
each in metres:

* ``collision``: ``(L_x / 2) (1 - rho^2)`` of the nearest interacting agent, on an ellipse that holds
  the two footprints apart as they turn (:mod:`lanechange.planner.terms.collision`);
* ``red_light``: the point where the ego would stop braking at ``red_decel`` beyond the stop target
  (:mod:`lanechange.planner.terms.red_light`), where the light is red;
* ``road_edge``: the ego's outermost corner beyond the outer edge of the outermost lane
  (:mod:`lanechange.planner.terms.road_edge`).

A constrained term declares ``constraint(g, c) -> (c (B, T), saved)`` and
``constraint_jacobian(g, c, saved) -> dc/dx (B, T, 4)``; its constants carry ``al``, None in the
penalty mode (the term's residual is then the paper's hinge, unchanged) or a :class:`ConstraintShift`.
With multiplier lambda (B, T) and penalty rho (B,) the augmented-Lagrangian cost of a constraint is
``(rho / 2) max(0, c + lambda / rho)^2`` (the classic form for inequalities, less a constant
``lambda^2 / (2 rho)``), i.e. the least-squares residual ``sqrt(rho / 2) max(0, c + lambda / rho)``:
the hinge row with a per-step shift and weight, so the Gauss-Newton inner loop runs unchanged.
Each constraint is asked for with the margin ``al_margin`` (``c + al_margin <= 0``, the shift carries
it), so that a plan accepted within ``al_tol`` of that still has ``c <= 0`` at the defaults.

The loop (:func:`lanechange.planner.solver._solve`): ``outer_iterations`` rounds, each of
``inner_iterations`` Gauss-Newton iterations at fixed (lambda, rho); after each round
``lambda <- max(0, lambda + rho (c + al_margin))`` and, where the largest violation of an element did
not shrink below ``VIOLATION_SHRINK`` of the previous round's, ``rho <- growth * rho`` (capped at
``MAX_PENALTY``). Inference stops once every element's violation is within ``tol`` and its inner
loop converged; training (``mode="train"``) runs every round, and the multiplier updates are part of
the unrolled, differentiable computation (the growth of rho is a discrete choice, not
differentiated). In this mode the three terms' penalty weights are not used; the reported costs of
those terms are their augmented-Lagrangian costs at the final multipliers (what
:func:`lanechange.planner.solve_lane_starts` compares across its starts, each with its own
multipliers and penalty).

What the constraints do not cover, by the terms' design: a vehicle behind the ego in its path now
is not in the collision constraint (it follows the ego and brakes for it), and a red line out of
braking reach cannot be kept (:mod:`lanechange.plan_checks` counts both, the last as
``plan_red_light_out_of_reach_rate``). The collision constraint is on an ellipse that holds the two
footprints apart at the ego's heading and the neighbour's predicted one, and the road-edge
constraint is on the ego's corners, as the checks test them. Where no plan meets the constraints
the multipliers and the penalty grow round by round and the plan is no compromise between them
(agents.difflane's ``fallback`` plans such a step with the penalty hinges instead, or brakes along the lane). The reasons and
the measurements: docs/design-notes.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from .config import SolverSettings
from .terms.base import StepGeometry

VIOLATION_SHRINK = 0.25
"""rho grows where an element's largest violation is not below this share of the previous round's."""
MAX_PENALTY = 1e6
"""rho is never raised above this (the normal equations' conditioning)."""


class ConstraintShift(NamedTuple):
    """A constraint's augmented-Lagrangian row ``w max(0, c + shift)``: shift = lambda / rho (B, T), w = sqrt(rho / 2) (B, 1)."""

    shift: torch.Tensor
    w: torch.Tensor


def is_constraint(term) -> bool:
    """The term declares a constraint (``constraint`` and ``constraint_jacobian``)."""
    return callable(getattr(term, "constraint", None)) and callable(getattr(term, "constraint_jacobian", None))


def al_residual(term, g: StepGeometry, c) -> tuple[list[torch.Tensor], tuple]:
    """A constrained term's residual row in the augmented-Lagrangian mode, and what its Jacobian reuses."""
    value, saved = term.constraint(g, c)
    z = value + c.al.shift
    return [z.clamp_min(0.0) * c.al.w], (z, saved)


def al_jacobian(term, g: StepGeometry, c, saved) -> list[torch.Tensor]:
    """d row / d(x, y, heading, v) (B, T, 4) of :func:`al_residual`."""
    z, inner = saved
    return [((z > 0) * c.al.w)[..., None] * term.constraint_jacobian(g, c, inner)]


def constraint_values(states: torch.Tensor, sc) -> dict[str, torch.Tensor]:
    """Every constrained term's c(x(t)) (B, T), by term name, at the states (B, T, 4) for the solve's
    step constants ``sc`` (a :class:`lanechange.planner.objective.StepConstants`)."""
    g = StepGeometry(states, sc)
    return {
        term.rows[0].term: term.constraint(g, c)[0]
        for term, c in zip(sc.objective.state_terms, sc.state, strict=True)
        if is_constraint(term)
    }


def max_violation(values: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B,) the largest max(0, c) over the constraints and steps."""
    if not values:
        raise ValueError("the objective has no constrained term")
    return torch.stack([v.clamp_min(0.0).amax(-1) for v in values.values()], -1).amax(-1)


@dataclass
class AugmentedLagrangian:
    """The multipliers (one (B, T) tensor per constrained term, by name), the penalty rho (B,) and the
    previous round's largest violation (B,)."""

    lam: dict[str, torch.Tensor]
    rho: torch.Tensor
    violation: torch.Tensor
    settings: SolverSettings

    @staticmethod
    def start(sc, settings: SolverSettings) -> AugmentedLagrangian:
        """Zero multipliers and the initial penalty, for the solve's step constants ``sc``."""
        names = [t.rows[0].term for t in sc.objective.state_terms if is_constraint(t)]
        if not names:
            raise ValueError("constraints='augmented-lagrangian' needs an objective with a constrained term")
        B, T = sc.one.shape[:2]
        zeros = sc.one[..., 0] * 0
        rho = sc.one[:, 0, 0] * settings.al_penalty
        return AugmentedLagrangian({n: zeros for n in names}, rho, torch.full_like(rho, math.inf), settings)

    def constants(self, sc):
        """``sc`` with every constrained term's constants carrying this round's :class:`ConstraintShift`."""
        w = torch.sqrt(self.rho / 2)[:, None]
        margin = self.settings.al_margin
        state = tuple(
            c._replace(al=ConstraintShift(self.lam[t.rows[0].term] / self.rho[:, None] + margin, w)) if is_constraint(t) else c
            for t, c in zip(sc.objective.state_terms, sc.state, strict=True)
        )
        return sc._replace(state=state)

    def update(self, states: torch.Tensor, sc) -> torch.Tensor:
        """One outer update at the round's final states: the multipliers, then the penalty where the
        violation did not shrink enough. Returns the round's largest violation of ``c + al_margin <= 0`` (B,)."""
        values = {n: v + self.settings.al_margin for n, v in constraint_values(states, sc).items()}
        rho = self.rho[:, None]
        self.lam = {n: (self.lam[n] + rho * v).clamp_min(0.0) for n, v in values.items()}
        violation = max_violation(values)
        with torch.no_grad():
            grow = violation.detach() > VIOLATION_SHRINK * self.violation
        self.rho = torch.where(grow, (self.rho * self.settings.al_growth).clamp_max(MAX_PENALTY), self.rho)
        self.violation = violation.detach()
        return violation

    def feasible(self, violation: torch.Tensor) -> torch.Tensor:
        """(B,) bool: every constraint holds within the tolerance (of c <= -al_margin)."""
        return violation <= self.settings.al_tol

"""The integrated decision-making and trajectory optimiser (paper Sec. III-C, III-D, IV).

Public API::

    ctx = PlannerContext.from_scene(scene, predictions)          # LV / NV per lane, futures
    r = objective_residuals(u, b, ctx, weights)                  # (B, M), cost = (r**2).sum(-1)
    terms = objective_terms(u, b, ctx, weights)                  # name -> (B,) cost
    plan = solve(scene, predictions, u_init, b_init, weights, mode="infer")   # PlanResult
    plan = solve(..., settings=SolverSettings.inference(beta=1.0))       # the solver's settings
    plan = solve(..., settings=SolverSettings.inference(bounds=ControlBounds(acceleration=(-3, 2))))  # control bounds
    ok = within_bounds(plan.controls, ControlBounds())           # (B,) every control inside the bounds
    plan = solve_lane_starts(scene, predictions, u_init, b_init, weights)   # one start per lane, best kept
    alpha = decision_from_b(plan.decisions)                      # (B,) in {-1, 0, 1}
    weights = PlannerWeights(objective=DIPP_OBJECTIVE)           # DIPP's objective, for only_lane scenes
"""

from .bounds import bound_violation, within_bounds
from .config import ControlBounds, PlannerGeometry, SolverSettings
from .context import PlannerContext, PlannerInputError
from .objective import (
    DIPP_OBJECTIVE,
    OBJECTIVE,
    OBJECTIVES,
    RESIDUALS_PER_STEP,
    TERM_NAMES,
    TERM_SLICES,
    Objective,
    PlannerWeights,
    cost_terms_from_residuals,
    objective_residuals,
    objective_terms,
    residuals_from_root,
)
from .solver import (
    PlanResult,
    decision_from_b,
    dense_jacobian,
    rollout_jacobian,
    rollout_jacobian_factors,
    solve,
    solve_lane_starts,
)

__all__ = [
    "ControlBounds",
    "DIPP_OBJECTIVE",
    "OBJECTIVE",
    "OBJECTIVES",
    "RESIDUALS_PER_STEP",
    "TERM_NAMES",
    "TERM_SLICES",
    "bound_violation",
    "Objective",
    "PlanResult",
    "PlannerContext",
    "PlannerGeometry",
    "PlannerInputError",
    "PlannerWeights",
    "SolverSettings",
    "cost_terms_from_residuals",
    "decision_from_b",
    "dense_jacobian",
    "objective_residuals",
    "objective_terms",
    "residuals_from_root",
    "rollout_jacobian",
    "rollout_jacobian_factors",
    "solve",
    "solve_lane_starts",
    "within_bounds",
]

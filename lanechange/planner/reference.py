"""scipy's least_squares on the planner's residuals: the reference the tests and the benchmark
compare the project's solver with (same residuals, analytic Jacobian, variables (u, s = sqrt(b)))."""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import OptimizeResult, least_squares

from .config import ControlBounds
from .context import PlannerContext
from .objective import residuals_from_root
from .solver import dense_jacobian


def scipy_least_squares(
    ctx: PlannerContext, u0: torch.Tensor, s0: torch.Tensor, weights, bounds: ControlBounds | None = None, **options
) -> OptimizeResult:
    """Minimise ``sum(residuals_from_root(u, s, ctx, weights) ** 2)`` for one scene (batch of 1) from
    ``(u0, s0)`` with scipy's trust-region reflective method; ``options`` go to ``least_squares``.
    ``bounds``: the controls kept in its acceleration and steering ranges (scipy's box bounds; the
    steering rate is not a box and is not imposed). The final cost is ``2 * result.cost`` (scipy halves it)."""
    T = u0.shape[1]

    def split(x: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        t = torch.from_numpy(x)
        return t[: 2 * T].reshape(1, T, 2), t[2 * T :].reshape(1, T, 3)

    def fun(x: np.ndarray) -> np.ndarray:
        return residuals_from_root(*split(x), ctx, weights).detach().numpy()[0]

    def jac(x: np.ndarray) -> np.ndarray:
        return dense_jacobian(*split(x), ctx, weights)[1].detach().numpy()[0]

    x0 = np.concatenate([u0.double().flatten().numpy(), s0.double().flatten().numpy()])
    box = (-np.inf, np.inf)
    if bounds is not None:
        n_s = x0.size - 2 * T
        lo = np.concatenate([np.tile([bounds.acceleration[0], bounds.steering[0]], T), np.full(n_s, -np.inf)])
        hi = np.concatenate([np.tile([bounds.acceleration[1], bounds.steering[1]], T), np.full(n_s, np.inf)])
        box = (lo, hi)
    return least_squares(fun, x0, jac=jac, bounds=box, method=options.pop("method", "trf"), **options)

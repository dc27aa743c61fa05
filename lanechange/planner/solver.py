"""Batched solver over the controls and the relaxed decisions (paper Sec. IV-B).

Variables per batch element: the controls u (T x 2) and the decisions b (T x 3). Each iteration is
one block Gauss-Seidel sweep, controls first, with the paper's step size beta for both blocks:

1. **controls** -- a damped Gauss-Newton step at the current decisions: roll the bicycle model out
   (:func:`lanechange.dynamics.rollout`), take its Jacobian ``G = dx(t)/du(j)`` in closed form
   (lower triangular in time: a control acts on later states only; a product ``U(t) V(j)``,
   :func:`rollout_jacobian_factors`), evaluate the decision-independent residual pieces of every
   step and their analytic state derivatives once (:func:`lanechange.planner.objective.step_terms`),
   weight them by b and form the normal equations without ever building the (M x 2T) Jacobian or
   G itself (``A = sum_t G_t^T (J_x^T J_x)_t G_t``, from the factors by reverse cumulative sums,
   :func:`normal_equations`), solve the damped (2T x 2T)
   system by Cholesky and take ``beta * du`` (Levenberg-Marquardt damping ``lambda diag(A)``,
   adapted per element: a step that does not lower the cost is rejected and lambda grows, so the
   current iterate is always the best one so far). A non-finite step (or a failed factorisation)
   keeps the last good iterate and sets ``failed``. The step is projected onto the settings'
   :class:`lanechange.planner.config.ControlBounds` (:mod:`lanechange.planner.bounds`): the initial
   and every trial control lie within them, and the variables at a bound pushed outward are held.
2. **decisions** -- a step at the new controls, :func:`decision_step`: b(t) moves by beta towards
   the vertex that a step of that size lowers the cost of step t the most towards. At fixed
   controls the decision part of the objective is exactly linear lane costs plus the concave
   binary term, so the step never raises the cost and b reaches a vertex as (1 - beta)^n (in
   inference the last decisions are snapped to the exact minimiser at the final controls, the
   cheapest lane of every step, see ``_solve``).

Controls first: the decisions' first step then judges each lane at a plan that has already moved
towards the initial decision. Decisions first (this solver's first order), a start in another lane
was judged at the initial controls, which are still in the current lane, where that lane costs its
whole tracking error, and it fell back at once (see :func:`solve_lane_starts`).

Why a block scheme rather than Gauss-Newton on the decisions too: Gauss-Newton cannot see the
binary term's concavity, and a rejected joint step would lose the decision step with it
(measurements: docs/design-notes.md).

How it iterates is a :class:`lanechange.planner.config.SolverSettings`. Training
(``SolverSettings.train()``, ``mode="train"``) runs the fixed number of iterations with autograd on
(the unrolled iterations are differentiable: gradients reach the initial controls and decision, the
predictions and the learnable weights; the vertex each decision step heads for is a discrete
choice, so the decisions' gradient flows through the convex combination and the controls, not
through that choice); inference (``SolverSettings.inference()``, ``mode="infer"``) runs under
``torch.inference_mode`` (no autograd bookkeeping at all), halves a rejected control step up to
``backtracks`` times, and stops once every element has converged (relative cost decrease below
``ftol`` and every b(t) within ``b_tol`` of its vertex).

The loop of :func:`_solve` is: :func:`control_step`, :func:`decision_update`, :func:`converged_now`
per iteration, then :func:`snap_decisions` and :func:`finalise`. With
``SolverSettings(constraints="augmented-lagrangian")`` those iterations run in rounds, the
multipliers and penalty of the hard constraints updated after each round
(:mod:`lanechange.planner.augmented_lagrangian`).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import torch

from lanechange.dynamics import DT, WHEELBASE, rollout
from lanechange.scene import Scene

from .augmented_lagrangian import AugmentedLagrangian
from .bounds import feasible_controls, hold_at_bounds
from .compiled import compile_enabled, compiled
from .config import ControlBounds, SolverSettings
from .context import PlannerContext, PlannerInputError, check_tensor
from .objective import (
    PlannerWeights,
    StepConstants,
    StepTerms,
    geometry_of,
    objective_of,
    sqrt_weights,
    step_constants,
    step_terms,
)
from .terms.base import const_tensor


def decision_from_b(b: torch.Tensor) -> torch.Tensor:
    """The one decision alpha* in {-1, 0, +1} (B,) from per-step decisions b (B, T, 3) or (B, 3):
    the lane with the largest time-averaged b (ties: the lowest slot, i.e. leftmost)."""
    if b.dim() == 3:
        b = b.mean(1)
    return b.argmax(-1) - 1


@dataclass
class PlanResult:
    """Output of :func:`solve`. B batch, T horizon.

    controls    (B, T, 2)  optimised (a, delta), within the settings' ControlBounds
    trajectory  (B, T, 4)  ``rollout(x0, controls)``: states x(1..T) = (x, y, heading, v)
    decisions   (B, T, 3)  optimised b per step (lanes alpha = -1, 0, +1), b = s^2
    alpha_star  (B,)       :func:`decision_from_b` of ``decisions``, in {-1, 0, 1}
    cost_terms  dict name -> (B,) cost of each term at the result
    final_cost  (B,)       total cost sum(r^2) at the result
    iterations  (B,)       iterations run before the element converged (or the cap)
    converged   (B,)       bool: every b(t) is within 0.01 of a vertex and either an iteration lowered
                           the cost by at most ftol (relative) or its control step was rejected where
                           the Gauss-Newton model promised no more than that
                           (with constraints="augmented-lagrangian": in the last round run, and every
                           constraint within al_tol of c <= -al_margin; cost_terms and final_cost are then those of the
                           augmented-Lagrangian rows at the final multipliers)
                           (False for a lane start stopped because another beat it,
                           ``SolverSettings.stop_beaten_starts``)
    failed      (B,)       bool: some step was non-finite (the last good iterate was kept)
    b_init      (B, T, 3)  the initial decision as used (masked, renormalised, floored)
    start_costs (B, 3)     :func:`solve_lane_starts` only (else None): the final cost of each lane's
                           start (lanes alpha = -1, 0, +1; inf where it failed, nan where the lane has
                           no start)
    start_alphas (B, 3)    :func:`solve_lane_starts` only: the decision alpha* each start ended with
                           (0 where the lane has no start)
    start_iterations (B, 3) :func:`solve_lane_starts` only: the iterations each start ran (0 where the
                           lane has no start); the batch ran as many as the most of them
    """

    controls: torch.Tensor
    trajectory: torch.Tensor
    decisions: torch.Tensor
    alpha_star: torch.Tensor
    cost_terms: dict
    final_cost: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    failed: torch.Tensor
    b_init: torch.Tensor
    start_costs: torch.Tensor | None = None
    start_alphas: torch.Tensor | None = None
    start_iterations: torch.Tensor | None = None


# ---------------------------------------------------------------------- rollout Jacobian
def rollout_jacobian_factors(x0: torch.Tensor, u: torch.Tensor, states: torch.Tensor, dt: float = DT, wheelbase: float = WHEELBASE):
    """The factors of :func:`rollout_jacobian`: ``dx(t)/du(j) = U(t) V(j)`` for t >= j (0 for j > t).

    ``states`` is ``rollout(x0, u)``. Returns U (B, T, 4, 4) and V (B, T, 4, 2).

    With v_b, theta_b the speed and heading before step i, kappa_i = tan(delta_i) dt / L, K its
    cumulative sum, p the positions: a steering change at j turns every later displacement about
    p(j) by g_j = v_b(j) dt / L sec^2: dp(t)/d delta_j = g_j R90 (p(t) - p(j)), d theta(t)/d delta_j
    = g_j; an acceleration change at j raises every later speed by dt, hence dv(t)/da_j = dt,
    d theta(t)/da_j = dt (K_t - K_j) and dp(t)/da_j = dt^2 (c_t - c_j) + dt R90 [(Q_t - Q_j) - K_j
    (p(t) - p(j))], with c the cumulative sum of (cos, sin) theta_b and Q that of the displacements
    times K_{i-1}. Every entry is a sum of products of a function of t and a function of j: for
    ``r(t) = -R90 p(t) = (p_y, -p_x)`` and ``A(t) = dt^2 c_t - dt R90 Q_t``,
    ``U = [[1, 0, r_x, A_x], [0, 1, r_y, A_y], [0, 0, -1, dt K], [0, 0, 0, dt]]`` and
    ``V = [[-A_x - dt K r_x, g r_x], [-A_y - dt K r_y, g r_y], [dt K, -g], [1, 0]]``.
    """
    if compile_enabled():
        return compiled(_rollout_jacobian_factors)(x0, u, states, dt, wheelbase)
    return _rollout_jacobian_factors(x0, u, states, dt, wheelbase)


def _rollout_jacobian_factors(x0: torch.Tensor, u: torch.Tensor, states: torch.Tensor, dt: float, wheelbase: float):
    B, T = u.shape[:2]
    tan = torch.tan(u[..., 1])
    before = torch.cat((x0[:, None], states[:, :-1]), 1)  # the state before each step
    pos = states[..., :2]
    Kfull = torch.cumsum(torch.cat((torch.zeros_like(tan[:, :1]), tan * (dt / wheelbase)), 1), 1)
    K, Kprev = Kfull[:, 1:], Kfull[:, :-1]
    th_b = before[..., 2]
    cs = torch.cumsum(torch.stack((torch.cos(th_b), torch.sin(th_b)), -1), 1)
    Q = torch.cumsum((pos - before[..., :2]) * Kprev[..., None], 1)
    g = before[..., 3] * (dt / wheelbase) * (1 + tan * tan)  # (B,T)
    r, rQ = (torch.stack((pos, Q), 2).flip(-1) * const_tensor((1.0, -1.0), u.dtype, u.device)).unbind(2)  # (p_y, -p_x), (Q_y, -Q_x)
    A = (dt * dt) * cs - dt * rQ  # (B,T,2)
    dtK = dt * K
    one, zero = torch.ones_like(dtK), torch.zeros_like(dtK)
    (r_x, r_y), (A_x, A_y) = r.unbind(-1), A.unbind(-1)
    U = torch.stack((one, zero, r_x, A_x, zero, one, r_y, A_y, zero, zero, -one, dtK, zero, zero, zero, one * dt), -1).view(B, T, 4, 4)
    Vp = torch.stack((-A - dtK[..., None] * r, g[..., None] * r), -1)  # (B,T,2,2): rows x, y
    Vr = torch.stack((dtK, -g, one, zero), -1).view(B, T, 2, 2)
    return U, torch.cat((Vp, Vr), 2)


def rollout_jacobian(x0: torch.Tensor, u: torch.Tensor, states: torch.Tensor, dt: float = DT, wheelbase: float = WHEELBASE) -> torch.Tensor:
    """dx(t)/du(j) of :func:`lanechange.dynamics.rollout`, in closed form: (B, T, 4, T, 2).

    ``states`` is ``rollout(x0, u)``. Zero for j > t (a control acts on later states only); the lower
    triangle is the product of :func:`rollout_jacobian_factors`. For tests and the dense reference:
    the solver forms its normal equations from the factors without building it.
    """
    B, T = u.shape[:2]
    U, V = rollout_jacobian_factors(x0, u, states, dt, wheelbase)
    G = (U.view(B, T * 4, 4) @ V.transpose(1, 2).reshape(B, 4, T * 2)).view(B, T, 4, T, 2)
    return G * _tril(T, u.dtype, u.device)


@functools.lru_cache(maxsize=16)
def _tril(T: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(T, 1, T, 1): 1 where t >= j (a control acts on later states only); a normal tensor even
    when first made under inference mode (see ``const_tensor``)."""
    with torch.inference_mode(False):
        return torch.ones(T, T, dtype=dtype, device=device).tril()[:, None, :, None]


@functools.lru_cache(maxsize=16)
def _upper_ones(T: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(T, T) ones on and above the diagonal: ``_upper_ones @ x`` sums x over t >= j."""
    with torch.inference_mode(False):
        return torch.ones(T, T, dtype=dtype, device=device).triu()


@functools.lru_cache(maxsize=16)
def _upper_blocks(T: int, device: torch.device) -> torch.Tensor:
    """(2T, 2T) bool: True in the 2 x 2 blocks (j, k) with j <= k."""
    with torch.inference_mode(False):
        blocks = torch.ones(T, T, dtype=torch.bool, device=device).triu()
        return blocks.repeat_interleave(2, 0).repeat_interleave(2, 1)


# ---------------------------------------------------------------------- linear algebra
def normal_equations(
    factors: tuple[torch.Tensor, torch.Tensor],
    st: StepTerms,
    b: torch.Tensor,
    u: torch.Tensor,
    sc: StepConstants,
    groups: tuple[int, ...] | None = None,
):
    """J_u^T J_u and J_u^T r of the controls at fixed decisions b, without building J (M x 2T).

    The residuals of step t depend on the controls only through the state x(t+1) (and, for
    the control terms, u(t) itself), so with ``G_t = dx(t+1)/du`` and the step's state Jacobian ``J_x(t)``:
    ``A = sum_t G_t^T (J_x^T J_x)_t G_t + W_u`` and ``g = sum_t G_t^T (J_x^T r)_t + W_u u``.
    The lane rows enter as ``sqrt(b_k) R_k``, so ``(J_x^T J_x)_t = sum_k b_k dR_k^T dR_k + dQ^T dQ``.
    With the factors ``G_t(j) = U(t) V(j)`` (t >= j, :func:`rollout_jacobian_factors`), the 2 x 2 block
    (j, k) of A is ``V(j)^T C(max(j, k)) V(k)`` and the block j of g is ``V(j)^T c(j)``, where
    ``C(j) = sum_{t >= j} U(t)^T (J_x^T J_x)_t U(t)`` and ``c(j) = sum_{t >= j} U(t)^T (J_x^T r)_t``
    (reverse cumulative sums), so A costs O(T^2) small products instead of O(T^3).
    ``groups`` (one per row, in contiguous runs; ``ControlBounds.coupling``): the product with the
    steering-rate Hessian is taken one group of rows at a time, as for that group alone (the rounding
    of a matrix product depends on its number of rows). Returns A (B, 2T, 2T), g (B, 2T).
    """
    U, V = factors
    T = U.shape[1]
    masks = _upper_ones(T, U.dtype, U.device), _upper_blocks(T, U.device)
    args = (U, V, st.J, st.r, b, u, sc.state_ones, sc.control_diag, sc.w_control2, masks, st.lane_rows, sc.rate_hessian, groups)
    return (compiled(_normal_equations) if compile_enabled() else _normal_equations)(*args)


def _by_group(x: torch.Tensor, H: torch.Tensor, groups: tuple[int, ...]) -> torch.Tensor:
    """``x @ H`` (x (B, n)) taken one contiguous run of equal ``groups`` at a time."""
    out, start = [], 0
    for end in range(1, len(groups) + 1):
        if end == len(groups) or groups[end] != groups[start]:
            out.append(x[start:end] @ H)
            start = end
    return torch.cat(out)


def _normal_equations(U, V, J, r, b, u, state_ones, control_diag, w_control2, masks, lane_rows: int, rate_hessian=None, groups=None):
    """:func:`normal_equations` from tensors (J (B,T,27,4) the step terms' state Jacobian, r their residuals)."""
    B, T = U.shape[:2]
    upper_ones, upper = masks
    w = torch.cat((b[..., None].expand(B, T, 3, lane_rows).reshape(B, T, -1), state_ones), -1)  # row weights
    Jw = (J * w[..., None]).mT
    Hg = Jw @ torch.cat((J, r[..., None]), -1)  # (B,T,4,5): J_x^T J_x | J_x^T r
    UH = U.mT @ Hg  # (B,T,4,5)
    Mt = torch.cat((UH[..., :4] @ U, UH[..., 4:]), -1)  # U^T H U | U^T (J^T r)
    Cc = (upper_ones @ Mt.reshape(B, T, 20)).view(B, T, 4, 5)  # sums over t >= j
    P = Cc[..., :4] @ V  # C(k) V(k), (B,T,4,2)
    Vf = V.transpose(1, 2).reshape(B, 4, 2 * T)
    X = Vf.mT @ P.transpose(1, 2).reshape(B, 4, 2 * T)  # block (j, k): V(j)^T C(k) V(k), right for j <= k
    A = torch.where(upper, X, X.mT) + control_diag  # A is symmetric: the blocks j > k mirror those above
    g = (V.mT @ Cc[..., 4:]).reshape(B, 2 * T) + (u * w_control2).reshape(B, 2 * T)
    if rate_hessian is not None:
        flat = u.reshape(B, 2 * T)
        g = g + (flat @ rate_hessian if groups is None else _by_group(flat, rate_hessian, groups))
    return A, g


def damped_step(A: torch.Tensor, g: torch.Tensor, lam: torch.Tensor):
    """Solve (A + lam (diag(A) + 1e-6)) du = -g by Cholesky (Levenberg-Marquardt, scale-free).
    Returns du (B, 2T) and ok (B,): the factorisation succeeded and du is finite."""
    n = g.shape[1]
    d = torch.diagonal(A, dim1=-2, dim2=-1)
    S = torch.diagonal_scatter(A, d + lam[:, None] * (d + 1e-6), dim1=-2, dim2=-1)
    L, info = torch.linalg.cholesky_ex(S)
    ok = info == 0
    if not bool(ok.all()):
        L = torch.where(ok[:, None, None], L, torch.eye(n, dtype=A.dtype, device=A.device))
    du = torch.cholesky_solve(-g[..., None], L).squeeze(-1)
    return du, ok & torch.isfinite(du).all(-1)


def decision_step(b: torch.Tensor, lane_cost: torch.Tensor, lane_mask: torch.Tensor, w_bi, gamma: float):
    """One step of the decisions at fixed controls: b(t) moves by ``gamma`` towards the best vertex.

    At fixed controls the decision part of the objective is, per step t and exactly,
    ``f_t(b) = sum_k b_k c_k(t) + 2 w_bi sum_{k<j} b_k b_j`` (+ the equality term, 0 on the simplex),
    i.e. ``b . c + w_bi (1 - |b|^2)`` on the simplex: linear lane costs plus the concave binary term,
    so its minimisers over the simplex are vertices. Along a step of size gamma towards the vertex
    e_k, ``f_t(b + gamma (e_k - b)) = const + gamma (c_k - 2 w_bi (1 - gamma) b_k)``, so the vertex
    that the step lowers f_t the most towards is ``k* = argmin_k (c_k(t) - 2 w_bi (1 - gamma)
    b_k(t))`` over the available lanes, picked exactly per step. The step never raises the cost: the
    conditional-gradient target, the argmin of the linearisation ``c_k - 2 w_bi b_k``, is one of the
    candidates and, f_t being concave, does not raise it, and k* lowers it at least as much. It
    needs no acceptance test, keeps b an exact convex
    combination (sum 1, in [0, 1], unavailable lanes at 0), and reaches the vertex geometrically, as
    ``(1 - gamma)^n``. At gamma = 1 it is the exact minimiser, the cheapest lane of every step. The
    binary term's barrier ``2 w_bi (1 - gamma) (b_k - b_j)`` keeps the current majority lane of a
    step unless another is cheaper by more. (The conditional-gradient step alone, with the barrier
    ``2 w_bi (b_k - b_j)``, changes lane later and ends at higher costs; restricting the targets to
    at most one lane change over the horizon costs progress in closed loop. Measurements:
    docs/design-notes.md, section lanechange/planner/solver.py.)
    Returns the new b and the largest distance (B,) of any b(t) to its target vertex.
    """
    key = torch.where(lane_mask[:, None, :], lane_cost - (2 * (1 - gamma)) * w_bi * b, float("inf"))
    target = torch.nn.functional.one_hot(key.detach().argmin(-1), 3).to(b.dtype)
    b_new = b + gamma * (target - b)
    gap = (1 - (b_new * target).sum(-1)).amax(-1)
    return b_new, gap


def total_cost(st: StepTerms, u: torch.Tensor, b: torch.Tensor, sc: StepConstants) -> torch.Tensor:
    """sum(r^2) (B,) from the step terms, the controls and the decisions (equal to the squared norm
    of :meth:`lanechange.planner.objective.Objective.assemble_residuals`, computed without the layout)."""
    return _lane_cost(st, b) + _control_cost(st, u, sc) + _decision_penalty(b, sc)


def _lane_cost(st: StepTerms, b: torch.Tensor) -> torch.Tensor:
    """The lane terms' cost sum_t sum_k b_k(t) c_k(t) (B,)."""
    return (b * st.lane_cost).sum((1, 2))


def _control_cost(st: StepTerms, u: torch.Tensor, sc: StepConstants) -> torch.Tensor:
    """The cost of the decision-independent rows (state and control terms) (B,)."""
    return st.hard_cost + sc.objective.control_cost(u, sc)


def _decision_penalty(b: torch.Tensor, sc: StepConstants) -> torch.Tensor:
    """The decision terms' cost (B,) (binary and equality: 2 w_bi (b0 b1 + b1 b2 + b2 b0) + w_eq (sum b - 1)^2 per step)."""
    return sc.objective.decision_cost(b, sc)


def _safe_sqrt(b: torch.Tensor) -> torch.Tensor:
    return torch.where(b > 0, b.clamp_min(1e-30).sqrt(), torch.zeros_like(b))


# ---------------------------------------------------------------------- inputs
def initial_decisions(b_init: torch.Tensor, lane_mask: torch.Tensor, T: int, floor: float) -> torch.Tensor:
    """b_init (B,3) or (B,T,3) probabilities -> (B,T,3): masked lanes 0, renormalised, and mixed with
    ``floor`` of the uniform distribution over the available lanes (so that no available lane starts
    exactly at b = 0, a stationary point of the root parametrisation s = sqrt(b) that generic
    solvers such as scipy's use; the solver's own decision step does not need it)."""
    m = lane_mask[:, None, :].to(b_init.dtype)
    b = (b_init[:, None, :] if b_init.dim() == 2 else b_init).clamp_min(0.0).expand(-1, T, -1) * m
    tot = b.sum(-1, keepdim=True)
    uniform = m / m.sum(-1, keepdim=True)
    b = torch.where(tot > 1e-12, b / tot.clamp_min(1e-12), uniform)
    return (1 - floor) * b + floor * uniform


def _check_inputs(scene, predictions, u_init, b_init, context):
    if not isinstance(scene, Scene):
        raise PlannerInputError(f"scene must be a lanechange.scene.Scene, got {type(scene).__name__}")
    B = scene.batch_size
    dtype = scene.ego_history.dtype
    if context is None:
        context = PlannerContext.from_scene(scene, predictions)
    T = context.horizon
    check_tensor("u_init", u_init, (B, T, 2), dtype)
    if isinstance(b_init, torch.Tensor) and b_init.dim() == 2:
        check_tensor("b_init", b_init, (B, 3), dtype)
    else:
        check_tensor("b_init", b_init, (B, T, 3), dtype)
    if (b_init < 0).any():
        raise PlannerInputError("b_init has negative entries; it must hold probabilities")
    return context


# ---------------------------------------------------------------------- solve
def solver_settings(mode: str = "infer", settings: SolverSettings | None = None, **changes) -> SolverSettings:
    """``settings`` (else the paper's of ``mode``: ``SolverSettings.train()`` or ``.inference()``) with
    the given non-None ``changes``, validated. Raises PlannerInputError for an unknown mode or a setting
    out of range."""
    if mode not in ("train", "infer"):
        raise PlannerInputError(f"mode must be 'train' or 'infer', got {mode!r}")
    if settings is None:
        settings = SolverSettings.train() if mode == "train" else SolverSettings.inference()
    given = {k: v for k, v in changes.items() if v is not None}
    if "beta" in given:
        given["beta"] = float(given["beta"])
    if "iterations" in given:
        given["iterations"] = int(given["iterations"])
    return dataclasses.replace(settings, **given).validated()


def solve(
    scene: Scene,
    predictions: torch.Tensor,
    u_init: torch.Tensor,
    b_init: torch.Tensor,
    weights: PlannerWeights | dict | None = None,
    mode: str = "infer",
    beta: float | None = None,
    iterations: int | None = None,
    *,
    settings: SolverSettings | None = None,
    context: PlannerContext | None = None,
    groups: torch.Tensor | None = None,
    ftol: float | None = None,
    damping: float | None = None,
    b_floor: float | None = None,
) -> PlanResult:
    """Optimise the lane decision and the controls jointly.

    Args:
        scene: the batch of scenes (ego frame).
        predictions: (B, N, T, 3) predicted (x, y, heading) of the scene's neighbours.
        u_init: (B, T, 2) initial controls (a, delta).
        b_init: (B, T, 3) or (B, 3) initial decision probabilities (e.g. the predictor's softmax).
        weights: :class:`PlannerWeights` (learnable; it names its objective and geometry), a
            name->value map, or None for defaults.
        mode: "train" (``SolverSettings.train()``: differentiable, unrolled) or "infer"
            (``SolverSettings.inference()``: no grad, stops early once all elements converged);
            ignored when ``settings`` is given.
        beta, iterations, ftol, damping, b_floor: override those of the settings (None: keep).
        settings: the :class:`SolverSettings` to start from.
        context: a precomputed :class:`PlannerContext` (else built from scene and predictions).
        groups: (B,) long, rows with the same value are starts of one scene: with
            ``settings.stop_beaten_starts`` a row stops once another of its group has converged at a
            lower cost (:func:`beaten_starts`). None: every row is its own scene.
    Raises:
        PlannerInputError (a ValueError) naming the bad tensor or setting.
    """
    settings = solver_settings(mode, settings, beta=beta, iterations=iterations, ftol=ftol, damping=damping, b_floor=b_floor)
    context = _check_inputs(scene, predictions, u_init, b_init, context)
    rows = settings.bounds.per_row_count() if settings.bounds is not None else None
    if rows is not None and rows != scene.batch_size:
        raise PlannerInputError(f"bounds give {rows} rows their own steering in effect or group; the batch has {scene.batch_size}")
    if groups is not None:
        check_tensor("groups", groups, (scene.batch_size,), torch.long, float_ok=False)
        if bool((groups < 0).any() | (groups >= scene.batch_size).any()):
            raise PlannerInputError(f"groups values must lie in 0..{scene.batch_size - 1}, got {groups.tolist()}")
    if settings.differentiable:
        return _solve(context, u_init, b_init, weights, settings, groups)
    with torch.inference_mode():
        return _solve(context, u_init, b_init, weights, settings, groups)


def solve_lane_starts(
    scene: Scene,
    predictions: torch.Tensor,
    u_init: torch.Tensor,
    b_init: torch.Tensor,
    weights: PlannerWeights | dict | None = None,
    beta: float | None = None,
    iterations: int | None = None,
    *,
    settings: SolverSettings | None = None,
) -> PlanResult:
    """Inference from one decision start per available lane; the lowest final cost wins.

    Not in the paper (Algorithm 1 starts from the predicted decision only). Each element is solved,
    in one batch, from ``b_init`` itself and from the vertex of every other available lane, all
    with the same initial controls ``u_init``; the result of the start that ends with the lowest
    cost is returned (a failed start never wins unless all fail). Why: from the predicted lane
    keeping, the first decision step sees the plan still in the current lane, where every other
    lane costs its full tracking error and its follower's speed penalty, so a lane change that the
    objective prefers is never reached (an example episode: docs/design-notes.md). Each solve
    steps the controls before the decisions, so a start's
    lane is tried by the controls before the decision step judges it.

    ``b_init`` is (B, 3). The returned ``b_init`` is the start that won. ``settings``: as
    :func:`solve`'s (default ``SolverSettings.inference()``), ``beta`` and ``iterations`` override it.
    """
    check_tensor("b_init", b_init, (scene.batch_size, 3), scene.ego_history.dtype)
    mask = scene.lane_mask
    first = b_init.argmax(-1)
    owners, lanes, starts = [], [], []
    for i in range(scene.batch_size):
        for k in range(3):
            if bool(mask[i, k]) or k == int(first[i]):
                owners.append(i)
                lanes.append(k)
                if k == int(first[i]):
                    starts.append(b_init[i])
                else:
                    starts.append(torch.nn.functional.one_hot(torch.tensor(k, device=b_init.device), 3).to(b_init))
    idx = torch.tensor(owners, device=b_init.device)
    if settings is not None and settings.bounds is not None:  # a steering in effect per scene goes to each of its starts
        settings = dataclasses.replace(settings, bounds=settings.bounds.rows(owners))
    res = solve(
        scene[idx],
        predictions[idx],
        u_init[idx],
        torch.stack(starts),
        weights,
        mode="infer",
        beta=beta,
        iterations=iterations,
        settings=settings,
        groups=idx if settings is not None and settings.stop_beaten_starts else None,
    )
    cost = torch.where(res.failed | ~torch.isfinite(res.final_cost), torch.full_like(res.final_cost, float("inf")), res.final_cost)
    best = []
    for i in range(scene.batch_size):
        rows = (idx == i).nonzero().squeeze(-1)
        best.append(int(rows[cost[rows].argmin()]) if bool(torch.isfinite(cost[rows]).any()) else int(rows[0]))
    pick = torch.tensor(best, device=b_init.device)
    lane = torch.tensor(lanes, device=b_init.device)
    start_costs = torch.full((scene.batch_size, 3), float("nan"), dtype=cost.dtype, device=cost.device)
    start_costs[idx, lane] = cost
    start_alphas = torch.zeros((scene.batch_size, 3), dtype=res.alpha_star.dtype, device=cost.device)
    start_alphas[idx, lane] = res.alpha_star
    start_iterations = torch.zeros((scene.batch_size, 3), dtype=res.iterations.dtype, device=cost.device)
    start_iterations[idx, lane] = res.iterations
    return PlanResult(
        controls=res.controls[pick],
        trajectory=res.trajectory[pick],
        decisions=res.decisions[pick],
        alpha_star=res.alpha_star[pick],
        cost_terms={k: v[pick] for k, v in res.cost_terms.items()},
        final_cost=res.final_cost[pick],
        iterations=res.iterations[pick],
        converged=res.converged[pick],
        failed=res.failed[pick],
        b_init=res.b_init[pick],
        start_costs=start_costs,
        start_alphas=start_alphas,
        start_iterations=start_iterations,
    )


def _where(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a where the batch mask (B,) holds, else b (a itself when it holds everywhere)."""
    if bool(mask.all()):
        return a
    return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)


def _select_terms(mask: torch.Tensor, new: StepTerms, old: StepTerms) -> StepTerms:
    """The step terms of ``new`` where the batch mask (B,) holds, else those of ``old`` (without a
    Jacobian if ``new`` has none)."""
    if bool(mask.all()):
        return new
    if not new.has_jacobian:
        return StepTerms(_where(mask, new.r, old.r), None, new.lane_rows)
    if not bool(mask.any()):
        return old
    return StepTerms(torch.where(mask[:, None, None], new.r, old.r), torch.where(mask[:, None, None, None], new.J, old.J), new.lane_rows)


@dataclass
class Trial:
    """The controls of a trial point, their rollout, step terms, control cost and total cost."""

    u: torch.Tensor
    states: torch.Tensor
    st: StepTerms
    ctrl: torch.Tensor
    cost: torch.Tensor

    def select(self, mask: torch.Tensor, other: Trial) -> Trial:
        """This trial where the batch mask (B,) holds, else ``other``."""
        return Trial(
            _where(mask, self.u, other.u),
            _where(mask, self.states, other.states),
            _select_terms(mask, self.st, other.st),
            torch.where(mask, self.ctrl, other.ctrl),
            torch.where(mask, self.cost, other.cost),
        )


@dataclass
class Iterate:
    """The solver's state over a batch: the current (best) point, its costs and the bookkeeping.

    u (B, T, 2), states (B, T, 4), st its step terms, b (B, T, 3); ctrl_cost, penalty (the decision
    terms' cost) and cost (B,); lam the per-element damping; failed, done (bool), iters (long) (B,);
    stopped (bool) (B,): done because beaten (:func:`beaten_starts`), not converged."""

    u: torch.Tensor
    states: torch.Tensor
    st: StepTerms
    b: torch.Tensor
    ctrl_cost: torch.Tensor
    penalty: torch.Tensor
    cost: torch.Tensor
    lam: torch.Tensor
    failed: torch.Tensor
    done: torch.Tensor
    iters: torch.Tensor
    stopped: torch.Tensor


def trial_point(
    ctx: PlannerContext, sc: StepConstants, x: Iterate, u: torch.Tensor, jac: bool, bounds: ControlBounds | None = None
) -> Trial:
    """Evaluate the controls ``u``, mapped into ``bounds`` (:func:`lanechange.planner.bounds.feasible_controls`),
    at the iterate's decisions: rollout, step terms (with a lazy Jacobian if ``jac``) and costs."""
    u = feasible_controls(u, bounds)
    states = rollout(ctx.x0, u)
    st = step_terms(states, sc, jac=jac)
    ctrl = _control_cost(st, u, sc)
    return Trial(u, states, st, ctrl, _lane_cost(st, x.b) + ctrl + x.penalty)


def start(ctx: PlannerContext, u: torch.Tensor, b_init: torch.Tensor, sc: StepConstants, settings: SolverSettings) -> Iterate:
    """The iterate at the initial controls, mapped into the settings' bounds, and decisions (:func:`initial_decisions`)."""
    B = ctx.batch_size
    b = initial_decisions(b_init, ctx.lane_mask, ctx.horizon, settings.b_floor)
    u = feasible_controls(u + 0, settings.bounds)  # a fresh tensor (with autograd still connected to u_init)
    states = rollout(ctx.x0, u)
    st = step_terms(states, sc, jac=settings.iterations > 0)
    penalty = _decision_penalty(b, sc)
    ctrl_cost = _control_cost(st, u, sc)
    cost = _lane_cost(st, b) + ctrl_cost + penalty
    dev = u.device
    return Iterate(
        u=u,
        states=states,
        st=st,
        b=b,
        ctrl_cost=ctrl_cost,
        penalty=penalty,
        cost=cost,
        lam=torch.full((B,), settings.damping, dtype=ctx.dtype, device=dev),
        failed=~torch.isfinite(cost),
        done=torch.zeros(B, dtype=torch.bool, device=dev),
        iters=torch.zeros(B, dtype=torch.long, device=dev),
        stopped=torch.zeros(B, dtype=torch.bool, device=dev),
    )


def control_step(ctx: PlannerContext, sc: StepConstants, x: Iterate, settings: SolverSettings, active: torch.Tensor, last: bool):
    """The controls' damped Gauss-Newton step at the current decisions, kept where it lowers the
    cost (halved and retried up to ``settings.backtracks`` times where it does not); updates ``x``
    (controls, states, step terms, control cost, damping, failed). ``last``: no Jacobian is needed
    after this step. Returns (accept, stationary) (B,): the step was taken; it was rejected where
    the Gauss-Newton model itself promises at most ftol (a stationary point of the controls' problem).
    Within ``settings.bounds``: the variables at a bound that the gradient pushes outward are held and
    every trial point is mapped into the bounds (:mod:`lanechange.planner.bounds`)."""
    B, T = ctx.batch_size, ctx.horizon
    beta, bounds = settings.beta, settings.bounds
    groups = bounds.coupling if bounds is not None else None
    A, g = normal_equations(rollout_jacobian_factors(ctx.x0, x.u, x.states), x.st, x.b, x.u, sc, groups)
    A, g = hold_at_bounds(A, g, x.u, bounds)
    du, ok = damped_step(A, g, x.lam)
    du = _where(ok, du, torch.zeros_like(du))
    step = beta * du.reshape(B, T, 2)
    new = trial_point(ctx, sc, x, x.u + step, jac=not last, bounds=bounds)
    accept = ok & torch.isfinite(new.cost) & (new.cost <= x.cost) & active
    backtracked = None  # (B,) bool once a halved step was tried
    all_accepted = bool(accept.all())
    for _ in range(settings.backtracks):
        # a rejected step is halved and retried within the iteration (a hinge that is inactive at the
        # iterate, e.g. the red light's, makes the full step overshoot)
        if all_accepted:
            break
        retry = ok & active & ~accept
        if not bool(retry.any()):
            break
        step = 0.5 * step
        trial = trial_point(ctx, sc, x, x.u + step, jac=not last, bounds=bounds)
        good = retry & torch.isfinite(trial.cost) & (trial.cost <= x.cost)
        new = trial.select(good, new)
        accept, backtracked = accept | good, good if backtracked is None else backtracked | good
        all_accepted = bool(accept.all())
    lam = x.lam
    if all_accepted:  # every element takes its step (the selections below would all pick it)
        stationary = torch.zeros_like(accept)
        x.u, x.states, x.st, x.ctrl_cost = new.u, new.states, new.st, new.ctrl
    else:
        if bool((accept | ~active).all()):
            stationary = torch.zeros_like(accept)
        else:  # the damped step's predicted decrease, scaled by (1 + lambda) to bound the undamped one's
            pred = -beta * (g * du).sum(-1) - 0.5 * beta * beta * (du * (A @ du[..., None]).squeeze(-1)).sum(-1)
            stationary = ok & active & ~accept & ((1 + x.lam) * pred <= settings.ftol * x.cost)
        x.u = _where(accept, new.u, x.u)
        x.states = _where(accept, new.states, x.states)
        x.st = _select_terms(accept, new.st, x.st)  # (the last iteration keeps R and Q only)
        x.ctrl_cost = _where(accept, new.ctrl, x.ctrl_cost)
    if all_accepted and backtracked is None:  # every step taken whole: the damping shrinks everywhere
        x.lam = (lam * 0.3).clamp_min(1e-6)
    else:
        lam_up = torch.where(accept, 2.0, 10.0)  # a step that had to be halved: the model was optimistic
        smaller = accept if backtracked is None else accept & ~backtracked
        x.lam = torch.where(smaller, (lam * 0.3).clamp_min(1e-6), torch.where(active, (lam * lam_up).clamp_max(1e6), lam))
    x.failed = x.failed | (active & ~ok)
    return accept, stationary


def decision_update(
    ctx: PlannerContext, sc: StepConstants, x: Iterate, w_bi: torch.Tensor, gamma: float, active: torch.Tensor
) -> torch.Tensor:
    """The decisions' step towards the best vertex at the current controls (:func:`decision_step`,
    never raises the cost), for the active elements; updates ``x`` (b, penalty, cost). Returns the
    largest distance (B,) of any b(t) to its target vertex."""
    b_new, gap = decision_step(x.b, x.st.lane_cost, ctx.lane_mask, w_bi, gamma)
    all_active = bool(active.all())
    x.b = b_new if all_active else _where(active, b_new, x.b)
    x.penalty = _decision_penalty(x.b, sc)
    cost = _lane_cost(x.st, x.b) + x.ctrl_cost + x.penalty
    x.cost = cost if all_active else _where(active, cost, x.cost)
    return gap


def converged_now(settings: SolverSettings, gap, accept, stationary, cost_start, cost) -> torch.Tensor:
    """(B,) bool: every b(t) is within b_tol of its vertex and either the iteration lowered the cost
    by at most ftol (relative) or the controls' step was rejected at a stationary point."""
    return (gap <= settings.b_tol) & ((accept & ((cost_start - cost) <= settings.ftol * cost_start)) | stationary)


def snap_decisions(ctx: PlannerContext, sc: StepConstants, x: Iterate, w_bi: torch.Tensor) -> None:
    """Snap the decisions to the exact minimiser at the final controls (the decision step with
    gamma = 1: the cheapest lane of every step; the decision cost is concave on the simplex, so a
    vertex is optimal), kept unless it costs more (only rounding can); updates ``x`` (b, cost)."""
    b_v, _ = decision_step(x.b, x.st.lane_cost, ctx.lane_mask, w_bi, 1.0)
    cost_v = _lane_cost(x.st, b_v) + x.ctrl_cost + _decision_penalty(b_v, sc)
    take = torch.isfinite(cost_v) & (cost_v <= x.cost)
    x.b = _where(take, b_v, x.b)
    x.cost = torch.where(take, cost_v, x.cost)


def finalise(sc: StepConstants, x: Iterate, b0: torch.Tensor) -> PlanResult:
    """The :class:`PlanResult` of the iterate (its per-term costs from the documented residuals)."""
    objective = sc.objective
    r = objective.assemble_residuals(x.st, x.u, _safe_sqrt(x.b), sc)
    return PlanResult(
        controls=x.u,
        trajectory=x.states,
        decisions=x.b,
        alpha_star=decision_from_b(x.b),
        cost_terms=objective.cost_terms_from_residuals(r),
        final_cost=x.cost,
        iterations=x.iters,
        converged=x.done & ~x.stopped,
        failed=x.failed,
        b_init=b0,
    )


def _solve(
    ctx: PlannerContext, u: torch.Tensor, b_init: torch.Tensor, weights, settings: SolverSettings, groups: torch.Tensor | None = None
) -> PlanResult:
    objective = objective_of(weights)
    sw = sqrt_weights(weights, ctx.dtype, objective, ctx.x0.device)
    sc = step_constants(ctx, sw, geometry_of(weights).braking_within(settings.bounds), objective)
    w_bi = sw["binary"] ** 2 if "binary" in sw else 0.0  # the decision step is exact for the binary term's form
    al = AugmentedLagrangian.start(sc, settings) if settings.constraints == "augmented-lagrangian" else None
    if al is not None:  # hard constraints: rounds of Gauss-Newton iterations, the multipliers updated after each
        sc = al.constants(sc)
    x = start(ctx, u, b_init, sc, settings)
    b0 = x.b
    rounds, inner = (settings.al_outer_iterations, settings.al_inner_iterations) if al is not None else (1, settings.iterations)
    for k in range(rounds):
        if al is not None and not x.st.has_jacobian:
            _refresh(ctx, sc, x)
        _iterate(ctx, sc, x, settings, w_bi, inner, last=k == rounds - 1, groups=groups if settings.stop_beaten_starts else None)
        if al is not None:
            feasible = al.feasible(al.update(x.states, sc))
            x.done = (x.done & feasible) | x.stopped
            if k == rounds - 1 or (settings.early_stop and bool(x.done.all())):
                break
            sc = al.constants(sc)
            _refresh(ctx, sc, x)
    if settings.snap_decisions and inner * rounds > 0:
        snap_decisions(ctx, sc, x, w_bi)
    return finalise(sc, x, b0)


def _iterate(
    ctx: PlannerContext,
    sc: StepConstants,
    x: Iterate,
    settings: SolverSettings,
    w_bi,
    n: int,
    last: bool,
    groups: torch.Tensor | None = None,
) -> None:
    """``n`` iterations (:func:`control_step`, :func:`decision_update`, :func:`converged_now`) on the
    elements not done; ``last``: no Jacobian is needed after the final one. ``groups`` (B,) given:
    the starts that another of their group has beaten stop (:func:`beaten_starts`)."""
    for it in range(n):
        active = ~x.done
        cost_start = x.cost
        accept, stationary = control_step(ctx, sc, x, settings, active, last=last and it == n - 1)
        gap = decision_update(ctx, sc, x, w_bi, settings.beta, active)
        conv_now = converged_now(settings, gap, accept, stationary, cost_start, x.cost)
        x.iters = x.iters + active.long()
        x.done = x.done | conv_now
        if groups is not None:
            beaten = beaten_starts(groups, x.cost, x.done & ~x.stopped, ~x.done)
            x.stopped, x.done = x.stopped | beaten, x.done | beaten
        if settings.early_stop and bool(x.done.all()):
            break


def beaten_starts(groups: torch.Tensor, cost: torch.Tensor, converged: torch.Tensor, running: torch.Tensor) -> torch.Tensor:
    """(B,) bool: the running rows whose cost is above that of a converged row of the same group
    (``groups`` (B,) long, values 0..B-1)."""
    best = torch.full_like(cost, float("inf")).scatter_reduce(0, groups, torch.where(converged, cost, float("inf")), "amin")
    return running & (cost > best[groups])


def _refresh(ctx: PlannerContext, sc: StepConstants, x: Iterate) -> None:
    """Re-evaluate the iterate's step terms and costs for new step constants (the next round's multipliers)."""
    now = trial_point(ctx, sc, x, x.u, jac=True)
    x.st, x.ctrl_cost, x.cost = now.st, now.ctrl, now.cost


# ---------------------------------------------------------------------- dense reference
def dense_jacobian(u: torch.Tensor, s: torch.Tensor, ctx: PlannerContext, weights=None) -> tuple[torch.Tensor, torch.Tensor]:
    """The full residual vector (B, M) and its Jacobian (B, M, 5T) with respect to
    (u flattened (T*2), s flattened (T*3)), assembled from the analytic pieces. For tests and for
    the scipy reference; the solver never builds it."""
    B, T = u.shape[:2]
    objective = objective_of(weights)
    sc = step_constants(ctx, sqrt_weights(weights, ctx.dtype, objective, ctx.x0.device), geometry_of(weights), objective)
    states = rollout(ctx.x0, u)
    loc = objective.local_terms(states, u, s, sc, jac=True)
    G = rollout_jacobian(ctx.x0, u, states)  # (B,T,4,T,2)
    m = objective.residuals_per_step
    Jxu = torch.einsum("btmi,btiju->btmju", loc.Jx, G).reshape(B, T * m, T * 2)
    eyeT = torch.eye(T, dtype=u.dtype, device=u.device)
    Jdu = loc.Ju.reshape(T * m, T * 2)
    Jsf = (loc.Js[:, :, :, None, :] * eyeT[None, :, None, :, None]).reshape(B, T * m, T * 3)
    return loc.r.reshape(B, T * m), torch.cat((Jxu + Jdu, Jsf), -1)

"""Batched damped Gauss-Newton over the controls and the relaxed decisions (paper Sec. IV-B).

Variables per batch element: the controls u (T x 2) and the decision roots s = sqrt(b) (T x 3),
``5 T`` in all (250 for T = 50). Each iteration:

1. roll the bicycle model out (:func:`lanechange.dynamics.rollout`) and take its Jacobian
   ``G = dx(t)/du(j)`` in closed form (:func:`rollout_jacobian`; lower triangular in time: a control
   acts on later states only);
2. evaluate the residuals of every step and their analytic derivatives with respect to that step's
   state and decision (:func:`lanechange.planner.objective.local_terms`);
3. form the normal equations without ever building the (M x 5T) Jacobian: with ``J_x(t)`` the
   residual-by-state block of step t, the control block is ``A = sum_t G_t^T (J_x^T J_x)_t G_t``
   (a 4-row-per-step compressed Jacobian), the coupling ``C_t = G_t^T (J_x^T J_s)_t`` and the
   decision block is block-diagonal, one 3 x 3 block ``(J_s^T J_s)_t`` per step, because b(t) only
   touches the residuals of step t;
4. eliminate the decisions (Schur complement, 3 x 3 inverses), solve the (2T x 2T) damped system
   for the controls by Cholesky, back-substitute the decisions;
5. take the step ``beta * delta`` (Levenberg-Marquardt damping ``lambda diag(J^T J)``, adapted per element: an
   iterate that does not lower the cost is rejected and lambda grows, so the current iterate is
   always the best one so far). A non-finite step (or a failed factorisation) keeps the last good
   iterate and sets ``failed``.

``mode="train"`` runs the fixed number of iterations with autograd on (the unrolled iterations are
differentiable: gradients reach the initial controls and decision, the predictions and the
learnable weights); ``mode="infer"`` runs under ``torch.no_grad`` and stops once every element has
converged (relative cost decrease below ``ftol``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from lanechange.dynamics import DT, WHEELBASE, rollout
from lanechange.scene import Scene

from .context import PlannerContext, PlannerInputError, check_tensor
from .objective import RESIDUALS_PER_STEP, Local, PlannerWeights, _constants, cost_terms_from_residuals, local_terms, sqrt_weights

TRAIN_DEFAULTS = {"beta": 0.4, "iterations": 2}
INFER_DEFAULTS = {"beta": 0.5, "iterations": 10}


def decision_from_b(b: torch.Tensor) -> torch.Tensor:
    """The one decision alpha* in {-1, 0, +1} (B,) from per-step decisions b (B, T, 3) or (B, 3):
    the lane with the largest time-averaged b (ties: the lowest slot, i.e. leftmost)."""
    if b.dim() == 3:
        b = b.mean(1)
    return b.argmax(-1) - 1


@dataclass
class PlanResult:
    """Output of :func:`solve`. B batch, T horizon.

    controls    (B, T, 2)  optimised (a, delta)
    trajectory  (B, T, 4)  ``rollout(x0, controls)``: states x(1..T) = (x, y, heading, v)
    decisions   (B, T, 3)  optimised b per step (lanes alpha = -1, 0, +1), b = s^2
    alpha_star  (B,)       :func:`decision_from_b` of ``decisions``, in {-1, 0, 1}
    cost_terms  dict name -> (B,) cost of each term at the result
    final_cost  (B,)       total cost sum(r^2) at the result
    iterations  (B,)       iterations run before the element converged (or the cap)
    converged   (B,)       bool: the last accepted step lowered the cost by at most ftol (relative)
    failed      (B,)       bool: some step was non-finite (the last good iterate was kept)
    b_init      (B, T, 3)  the initial decision as used (masked, renormalised, floored)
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


# ---------------------------------------------------------------------- rollout Jacobian
def rollout_jacobian(x0: torch.Tensor, u: torch.Tensor, states: torch.Tensor, dt: float = DT, wheelbase: float = WHEELBASE) -> torch.Tensor:
    """dx(t)/du(j) of :func:`lanechange.dynamics.rollout`, in closed form: (B, T, 4, T, 2).

    ``states`` is ``rollout(x0, u)``. Zero for j > t. With v_b, theta_b the speed and heading
    before step i, kappa_i = tan(delta_i) dt / L, K its cumulative sum, p the positions:
    a steering change at j turns every later displacement about p(j) by g_j = v_b(j) dt / L sec^2:
    dp(t)/d delta_j = g_j R90 (p(t) - p(j)), d theta(t)/d delta_j = g_j; an acceleration change at j
    raises every later speed by dt, hence dv(t)/da_j = dt, d theta(t)/da_j = dt (K_t - K_j) and
    dp(t)/da_j = dt^2 (c_t - c_j) + dt R90 [(Q_t - Q_j) - K_j (p(t) - p(j))], with c the cumulative
    sum of (cos, sin) theta_b and Q that of the displacements times K_{i-1}.
    """
    B, T = u.shape[:2]
    tan = torch.tan(u[..., 1])
    v_b = torch.cat((x0[:, 3:4], states[:, :-1, 3]), 1)
    th_b = torch.cat((x0[:, 2:3], states[:, :-1, 2]), 1)
    pos = states[..., :2]
    dpos = pos - torch.cat((x0[:, None, :2], pos[:, :-1]), 1)
    K = torch.cumsum(tan * (dt / wheelbase), 1)
    Kprev = torch.cat((torch.zeros_like(K[:, :1]), K[:, :-1]), 1)
    cs = torch.cumsum(torch.stack((torch.cos(th_b), torch.sin(th_b)), -1), 1)
    Q = torch.cumsum(dpos * Kprev[..., None], 1)
    g = v_b * (dt / wheelbase) * (1 + tan * tan)  # (B,T)

    def diff(x):  # x(t) - x(j) -> (B, T, T, ...)
        return x[:, :, None] - x[:, None, :]

    dP = diff(pos)  # (B,T,T,2)
    W = diff(Q) - K[:, None, :, None] * dP
    dpa = (dt * dt) * diff(cs) + dt * torch.stack((-W[..., 1], W[..., 0]), -1)
    dpd = g[:, None, :, None] * torch.stack((-dP[..., 1], dP[..., 0]), -1)
    tril = torch.ones(T, T, dtype=torch.bool, device=u.device).tril()
    dth_a = dt * diff(K)
    dth_d = g[:, None, :].expand(B, T, T)
    dv_a = torch.full_like(dth_a, dt)
    ga = torch.stack((dpa[..., 0], dpa[..., 1], dth_a, dv_a), 2)  # (B,T,4,T)
    gd = torch.stack((dpd[..., 0], dpd[..., 1], dth_d, torch.zeros_like(dth_d)), 2)
    G = torch.stack((ga, gd), -1)
    return G * tril[None, :, None, :, None]


# ---------------------------------------------------------------------- linear algebra
def normal_equations(G: torch.Tensor, loc: Local):
    """The pieces of J^T J and J^T r, structured (see the module docstring).

    Returns A (B,2T,2T), C (B,2T,T,3), D (B,T,3,3), g_u (B,2T), g_s (B,T,3).
    """
    B, T = G.shape[:2]
    Jl = torch.cat((loc.Jx, loc.Js), -1)  # (B,T,m,7)
    JlT = Jl.transpose(-1, -2)
    Nl = JlT @ Jl  # (B,T,7,7)
    gl = (JlT @ loc.r[..., None]).squeeze(-1)  # (B,T,7)
    H, Cx, D = Nl[..., :4, :4], Nl[..., :4, 4:], Nl[..., 4:, 4:]
    Gt = G.reshape(B, T, 4, 2 * T)
    HG = (H @ Gt).reshape(B, 4 * T, 2 * T)
    Gf = Gt.reshape(B, 4 * T, 2 * T)
    A = Gf.transpose(1, 2) @ HG
    JuTJu = loc.Ju.T @ loc.Ju  # (2,2), comfort only: no cross terms with Jx, Js
    A = A + torch.kron(torch.eye(T, dtype=A.dtype, device=A.device), JuTJu)[None]
    g_u = (Gf.transpose(1, 2) @ gl[..., :4].reshape(B, 4 * T, 1)).squeeze(-1) + (loc.r @ loc.Ju).reshape(B, 2 * T)
    C = torch.einsum("btiu,btic->butc", Gt, Cx)
    return A, C, D, g_u, gl[..., 4:]


def damped_step(A, C, D, g_u, g_s, lam, lane_mask):
    """Solve (N + lam diag(N)) delta = -g with the decisions eliminated. Returns du (B,2T), ds (B,T,3), ok (B,)."""
    B, n_u = g_u.shape
    T = D.shape[1]
    eye3 = torch.eye(3, dtype=D.dtype, device=D.device)
    free = lane_mask[:, None, :].to(D.dtype)  # (B,1,3)
    # masked lanes: identity rows/cols, zero right-hand side -> zero step
    # Levenberg-Marquardt damping lam * (diag(N) + 1e-6): scale-free across the very differently
    # scaled control and decision blocks (the equality term alone puts ~4 w_eq on diag(D))
    lam4 = lam[:, None, None, None]
    Dm = D * free[..., :, None] * free[..., None, :]
    Dm = Dm + eye3 * (lam4 * (torch.diagonal(Dm, dim1=-2, dim2=-1)[..., None, :] + 1e-6) + (1 - free)[..., None, :])
    g_s = g_s * free
    C = C * free[:, None]
    Dinv = torch.linalg.inv(Dm)
    CD = torch.einsum("butc,btcd->butd", C, Dinv).reshape(B, n_u, 3 * T)
    Cf = C.reshape(B, n_u, 3 * T)
    S = A - CD @ Cf.transpose(1, 2) + torch.diag_embed(lam[:, None] * (torch.diagonal(A, dim1=-2, dim2=-1) + 1e-6))
    rhs = -g_u + (CD @ g_s.reshape(B, 3 * T, 1)).squeeze(-1)
    L, info = torch.linalg.cholesky_ex(S)
    ok = info == 0
    if not bool(ok.all()):
        L = torch.where(ok[:, None, None], L, torch.eye(n_u, dtype=A.dtype, device=A.device))
    du = torch.cholesky_solve(rhs[..., None], L).squeeze(-1)
    ds = (Dinv @ (-g_s - torch.einsum("butc,bu->btc", C, du))[..., None]).squeeze(-1) * free
    ok = ok & torch.isfinite(du).all(-1) & torch.isfinite(ds).all((1, 2))
    return du, ds, ok


def project_roots(s: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """Project decision roots back onto the feasible set: s >= 0, masked lanes 0, and
    sum(s^2) = sum(b) = 1 (s / |s|). The equality residual keeps the Gauss-Newton step tangent to
    that sphere; the projection removes the second-order drift of a finite step (beta * delta),
    so every iterate is an exact convex combination and b is held in [0, 1]."""
    s = s.abs() * free
    s = torch.where(s > 1e-6, s, torch.zeros_like(s))  # b < 1e-12 is 0 (and no denormals downstream)
    norm = torch.linalg.vector_norm(s, dim=-1, keepdim=True)
    uniform = free / free.sum(-1, keepdim=True).sqrt()
    return torch.where(norm > 1e-9, s / norm.clamp_min(1e-9), uniform)


# ---------------------------------------------------------------------- inputs
def initial_decisions(b_init: torch.Tensor, lane_mask: torch.Tensor, T: int, floor: float) -> torch.Tensor:
    """b_init (B,3) or (B,T,3) probabilities -> (B,T,3): masked lanes 0, renormalised, and mixed with
    ``floor`` of the uniform distribution over the available lanes (so that no available lane starts
    exactly at b = 0, a stationary point of the root parametrisation)."""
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
    context: PlannerContext | None = None,
    ftol: float = 1e-3,
    damping: float = 1e-2,
    b_floor: float = 0.02,
) -> PlanResult:
    """Optimise the lane decision and the controls jointly.

    Args:
        scene: the batch of scenes (ego frame).
        predictions: (B, N, T, 3) predicted (x, y, heading) of the scene's neighbours.
        u_init: (B, T, 2) initial controls (a, delta).
        b_init: (B, T, 3) or (B, 3) initial decision probabilities (e.g. the predictor's softmax).
        weights: :class:`PlannerWeights` (learnable), a name->value map, or None for defaults.
        mode: "train" (differentiable, unrolled; defaults beta 0.4, 2 iterations) or "infer"
            (no grad; beta 0.5, 10 iterations, stops early once all elements converged).
        beta: step size (None: the mode's default). iterations: cap (None: the mode's default).
        context: a precomputed :class:`PlannerContext` (else built from scene and predictions).
        ftol: converged when an accepted step lowers the cost by at most ftol * cost.
        damping: initial Levenberg lambda. b_floor: mix of uniform in the initial decision.
    Raises:
        PlannerInputError (a ValueError) naming the bad tensor.
    """
    if mode not in ("train", "infer"):
        raise PlannerInputError(f"mode must be 'train' or 'infer', got {mode!r}")
    defaults = TRAIN_DEFAULTS if mode == "train" else INFER_DEFAULTS
    beta = defaults["beta"] if beta is None else float(beta)
    iterations = defaults["iterations"] if iterations is None else int(iterations)
    if not 0 < beta <= 1:
        raise PlannerInputError(f"beta must be in (0, 1], got {beta}")
    if iterations < 0:
        raise PlannerInputError(f"iterations must be >= 0, got {iterations}")
    context = _check_inputs(scene, predictions, u_init, b_init, context)
    if mode == "infer":
        with torch.no_grad():
            return _solve(context, u_init, b_init, weights, beta, iterations, ftol, damping, b_floor, train=False)
    return _solve(context, u_init, b_init, weights, beta, iterations, ftol, damping, b_floor, train=True)


def _where(mask, a, b):
    return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)


def _solve(ctx: PlannerContext, u, b_init, weights, beta, iterations, ftol, damping, b_floor, train):
    B, T = ctx.batch_size, ctx.horizon
    dtype = ctx.dtype
    sw = sqrt_weights(weights, dtype)
    consts = _constants(weights)
    lane_mask = ctx.lane_mask
    b0 = initial_decisions(b_init, lane_mask, T, b_floor)
    # masked lanes have b0 = 0 exactly; sqrt's infinite slope there would turn their (zero)
    # gradient into NaN, so take the root of the available lanes only
    s = torch.where(b0 > 0, b0.clamp_min(1e-12).sqrt(), torch.zeros_like(b0))
    u = u + 0  # a fresh tensor (in train mode still connected to u_init)
    states = rollout(ctx.x0, u)
    loc = local_terms(states, u, s, ctx, sw, consts, jac=iterations > 0)
    cost = (loc.r * loc.r).sum((1, 2))
    failed = ~torch.isfinite(cost)
    lam = torch.full((B,), damping, dtype=dtype, device=u.device)
    done = torch.zeros(B, dtype=torch.bool, device=u.device)
    iters = torch.zeros(B, dtype=torch.long, device=u.device)
    free = lane_mask[:, None, :].to(dtype)
    for it in range(iterations):
        G = rollout_jacobian(ctx.x0, u, states)
        A, C, D, g_u, g_s = normal_equations(G, loc)
        du, ds, ok = damped_step(A, C, D, g_u, g_s, lam, lane_mask)
        du = torch.where(ok[:, None], du, torch.zeros_like(du))
        ds = _where(ok, ds, torch.zeros_like(ds))
        u_new = u + beta * du.reshape(B, T, 2)
        s_new = project_roots(s + beta * ds, free)
        states_new = rollout(ctx.x0, u_new)
        last = it == iterations - 1
        loc_new = local_terms(states_new, u_new, s_new, ctx, sw, consts, jac=not last)
        cost_new = (loc_new.r * loc_new.r).sum((1, 2))
        active = ~done
        accept = ok & torch.isfinite(cost_new) & (cost_new <= cost) & active
        conv_now = accept & ((cost - cost_new) <= ftol * cost)
        u = _where(accept, u_new, u)
        s = _where(accept, s_new, s)
        states = _where(accept, states_new, states)
        if last:
            loc = Local(_where(accept, loc_new.r, loc.r), None, None, None)
        else:
            loc = Local(*(_where(accept, n, o) for n, o in zip(loc_new[:3], loc[:3], strict=True)), loc.Ju)
        cost = torch.where(accept, cost_new, cost)
        lam = torch.where(accept, (lam * 0.3).clamp_min(1e-6), torch.where(active, (lam * 10).clamp_max(1e6), lam))
        failed = failed | (active & ~ok)
        iters = iters + active.long()
        done = done | conv_now
        if not train and bool(done.all()):
            break
    b = s * s
    return PlanResult(
        controls=u,
        trajectory=states,
        decisions=b,
        alpha_star=decision_from_b(b),
        cost_terms=cost_terms_from_residuals(loc.r),
        final_cost=cost,
        iterations=iters,
        converged=done,
        failed=failed,
        b_init=b0,
    )


# ---------------------------------------------------------------------- dense reference
def dense_jacobian(u: torch.Tensor, s: torch.Tensor, ctx: PlannerContext, weights=None) -> tuple[torch.Tensor, torch.Tensor]:
    """The full residual vector (B, M) and its Jacobian (B, M, 5T) with respect to
    (u flattened (T*2), s flattened (T*3)), assembled from the analytic pieces. For tests and for
    the scipy reference; the solver never builds it."""
    B, T = u.shape[:2]
    sw = sqrt_weights(weights, ctx.dtype)
    states = rollout(ctx.x0, u)
    loc = local_terms(states, u, s, ctx, sw, _constants(weights), jac=True)
    G = rollout_jacobian(ctx.x0, u, states)  # (B,T,4,T,2)
    m = RESIDUALS_PER_STEP
    Jxu = torch.einsum("btmi,btiju->btmju", loc.Jx, G).reshape(B, T * m, T * 2)
    eyeT = torch.eye(T, dtype=u.dtype, device=u.device)
    Jdu = (eyeT[:, None, :, None] * loc.Ju[None, :, None, :]).reshape(T * m, T * 2)
    Jsf = (loc.Js[:, :, :, None, :] * eyeT[None, :, None, :, None]).reshape(B, T * m, T * 3)
    return loc.r.reshape(B, T * m), torch.cat((Jxu + Jdu, Jsf), -1)

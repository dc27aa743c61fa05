"""The integrated decision-making and trajectory-planning objective (paper Sec. IV-A), as residuals.

The cost of a plan is ``sum(r ** 2)`` over the stacked residual vector ``r`` of
:func:`objective_residuals`: every weight multiplies a *squared* residual (``cost = w * e ** 2``,
the Theseus convention), so a residual is ``sqrt(w) * e``. Per time step ``t`` (the state
``x(t+1)`` that control ``u(t)`` leads to, the control ``u(t)`` and the decision ``b(t)``) the
residuals are, in this order (27 per step, ``M = 27 T``):

====================  =====  ===========================================================
term                  count  residual (lane k = slot 0/1/2 = alpha -1/0/+1)
====================  =====  ===========================================================
per lane k, x3:
  tracking (Eq. 5-6)   2     lateral offset d_k to lane k's centreline along its normal n:
                             sqrt(w_tr_x) d n_x, sqrt(w_tr_y) d n_y
  lv_safety (Eq. 7-10) 2     sqrt(w_v_lon) min(0, v_LV - v_x)  (= xi * (v_LV - v_x)),
                             sqrt(w_d_lon) / sqrt(dd^2 + eps^2), dd = max(0, |p_LV - p| - l)
  efficiency (Eq. 16)  1     sqrt(w_velo) (v_x - v_limit_k)
adjacent lanes k=0,2:
  nv_safety (Eq.11-14) 2     sqrt(w_v_lat) max(0, v_NV - v_x),  sqrt(w_d_lat) / sqrt(dd^2+eps^2)
comfort               2     sqrt(w_a) a, sqrt(w_delta) delta
collision (Eq. 15-16) 1     sqrt(w_col) (L_x / 2) max(0, 1 - rho^2), rho = normalised distance to
                             the nearest interacting agent (ellipse L_x x L_y around it)
red_light (Eq. 17)    1     sqrt(w_red) max(0, x + l/2 - (x_stop - margin)) when the signal is red
binary                3     sqrt(2 w_bi) s_k s_j for the lane pairs k < j (s = sqrt(b)), i.e.
                             a cost w_bi sum_k b_k (1 - b_k) on the simplex
equality              1     sqrt(w_eq) (b_-1 + b_0 + b_1 - 1)
====================  =====  ===========================================================

Decision weighting (Eq. 6, 10, 14, 16). The paper weights each lane's cost by ``b_k``: the cost is
*linear* in b. We keep it linear, so a lane's residuals are ``sqrt(b_k) * R_k`` (cost
``b_k * R_k ** 2``). The alternative ``b_k * R_k`` would make the cost quadratic in b, whose
minimum over the simplex is an interior mix (b_k proportional to 1 / R_k^2) that the binary term
(at most w_bi / 16 per lane and step) cannot undo when the soft costs are large; the linear
weighting has its minimum at a vertex of the simplex, which is what the decision needs.
``sqrt(b)`` has an infinite slope at 0, so the solver does not optimise b itself but its root
``s = sqrt(b)`` (``b = s ** 2``): every residual is then a polynomial in s, ``s * R_k`` with the
smooth Jacobian ``R_k``, b >= 0 holds by construction, and the equality term keeps b <= 1.
:func:`objective_residuals` takes b and :func:`residuals_from_root` takes s; they are the same
residuals.

Binary and equality terms. The printed Eq. (17)-(18), ``max(0, b(b-1))`` and
``max(0, sum b - 1)``, only keep b in [0, 1] with sum <= 1, and since every soft cost is weighted
by b they would let every b fall to 0. We implement the intent (DESIGN.md): a binary cost
``w_bi * b (1 - b)`` per lane, zero only at b in {0, 1}, and a **two-sided** equality residual
``sqrt(w_eq) (sum(b) - 1)``, with the paper's w_bi = 10 and w_eq = 1000. Like Eq. (17) the binary
cost is ``w_bi b (1 - b)`` itself, not its square: on the simplex ``sum_k b_k (1 - b_k) =
2 sum_{k<j} b_k b_j``, so it is written exactly as the three least-squares residuals
``sqrt(2 w_bi) s_k s_j`` (polynomial in s, smooth). This matters for the decision: a squared
``(b (1 - b))^2`` grows like p^2 away from a vertex and loses against any linear cost difference
Delta, leaving b stuck at p ~ Delta / (4 w_bi), neither 0 nor 1; the unsquared cost grows like
2 w_bi p, so a vertex is either kept exactly (Delta < 2 w_bi) or left for the cheaper lane.
b is held in [0, 1] with sum(b) = 1: b = s^2 >= 0 by the parametrisation, and the solver
projects each iterate back onto sum(s^2) = 1 (:func:`lanechange.planner.solver.project_roots`);
the equality residual keeps the Gauss-Newton step tangent to that sphere.

Other choices, documented: the LV/NV velocity indicators xi of Eq. (9), (13) times the velocity
difference are written as the equivalent hinges ``min(0, .)`` / ``max(0, .)`` (continuous); the
distance gap dd is clamped at 0 (an overlap is the collision hinge's business, while the printed
``1 / (dd^2 + eps^2)`` would *decrease* as vehicles overlap more); the ego's longitudinal velocity
is ``v_x = v cos(theta)``, the neighbours' is the x component of the finite-difference velocity of
their predicted positions; tracking uses the perpendicular offset to the nearest centreline
segment (the paper's x and y errors to the lane centre, with the reference point the foot of the
perpendicular); the collision distance is measured in the ego frame's axes (the Frenet frame of a
straight road), the red-light distance as the ego's front bumper x against the stop line minus a
margin. A lane that does not exist contributes zeros (its b is held at 0 by the solver).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

import torch
from torch import nn

from lanechange.dynamics import rollout

from .context import PlannerContext, PlannerInputError, check_tensor

# ---------------------------------------------------------------------- weights
SOFT_WEIGHTS: dict[str, float] = {
    "tracking_x": 0.5,  # w_tr,x
    "tracking_y": 0.5,  # w_tr,y
    "lv_speed": 0.3,  # w_v-lon
    "lv_distance": 20.0,  # w_d-lon
    "nv_speed": 1.0,  # w_v-lat
    "nv_distance": 20.0,  # w_d-lat
    "efficiency": 0.1,  # w_velo
    "acceleration": 0.1,  # w_rc,1
    "steering": 500.0,  # w_rc,2
}
HARD_WEIGHTS: dict[str, float] = {
    "collision": 200.0,  # w_safe
    "red_light": 200.0,  # w_stop
    "binary": 10.0,  # w_bi (paper)
    "equality": 1000.0,  # w_eq (paper)
}
TERM_NAMES = ("tracking", "lv_safety", "efficiency", "nv_safety", "comfort", "collision", "red_light", "binary", "equality")
LANE_RESIDUALS = 5  # tracking x/y, lv speed/distance, efficiency: per lane
NV_RESIDUALS = 2  # nv speed/distance: per adjacent lane
RESIDUALS_PER_STEP = 3 * LANE_RESIDUALS + 2 * NV_RESIDUALS + 2 + 1 + 1 + 3 + 1  # 27
# slices of the per-step residual vector, by term
TERM_SLICES: dict[str, list[int]] = {
    "tracking": [k * 5 + j for k in range(3) for j in (0, 1)],
    "lv_safety": [k * 5 + j for k in range(3) for j in (2, 3)],
    "efficiency": [k * 5 + 4 for k in range(3)],
    "nv_safety": list(range(15, 19)),
    "comfort": [19, 20],
    "collision": [21],
    "red_light": [22],
    "binary": [23, 24, 25],
    "equality": [26],
}


class PlannerWeights(nn.Module):
    """The objective's weights: learnable soft terms, fixed hard terms, and geometric constants.

    Soft weights are stored as logarithms (``log_soft``, an ``nn.Parameter``), so they stay
    positive under any optimiser; hard weights are buffers (fixed, moved with ``.to()``). Every
    weight multiplies a squared residual. All are configurable: ``PlannerWeights(soft={...},
    hard={...}, learnable=False)``; unknown names raise ``ValueError``.

    Constants (not learned): ``eps`` (m) of the LV/NV distance terms, ``gap_lon`` / ``gap_lat``
    (m) added to the half-sizes of ego and agent for the collision ellipse, ``stop_margin`` (m)
    kept before the stop line.
    """

    def __init__(
        self,
        soft: Mapping[str, float] | None = None,
        hard: Mapping[str, float] | None = None,
        learnable: bool = True,
        eps: float = 1.0,
        gap_lon: float = 2.0,
        gap_lat: float = 0.5,
        stop_margin: float = 1.0,
    ):
        super().__init__()
        soft_v = dict(SOFT_WEIGHTS)
        hard_v = dict(HARD_WEIGHTS)
        for given, table, kind in ((soft, soft_v, "soft"), (hard, hard_v, "hard")):
            for k, v in (given or {}).items():
                if k not in table:
                    raise ValueError(f"unknown {kind} weight {k!r}; valid: {sorted(table)}")
                if not v > 0:
                    raise ValueError(f"weight {k!r} must be positive, got {v}")
                table[k] = float(v)
        self.soft_names = tuple(SOFT_WEIGHTS)
        self.hard_names = tuple(HARD_WEIGHTS)
        log_soft = torch.tensor([math.log(soft_v[k]) for k in self.soft_names])
        if learnable:
            self.log_soft = nn.Parameter(log_soft)
        else:
            self.register_buffer("log_soft", log_soft)
        self.register_buffer("hard", torch.tensor([hard_v[k] for k in self.hard_names]))
        self.eps, self.gap_lon, self.gap_lat, self.stop_margin = float(eps), float(gap_lon), float(gap_lat), float(stop_margin)

    def values(self) -> dict[str, torch.Tensor]:
        """Every weight by name, as 0-dim tensors (soft ones carry the gradient)."""
        soft = self.log_soft.exp()
        out = {k: soft[i] for i, k in enumerate(self.soft_names)}
        out.update({k: self.hard[i] for i, k in enumerate(self.hard_names)})
        return out

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={float(v):.3g}" for k, v in self.values().items())


def _constants(weights) -> dict[str, float]:
    base = PlannerWeights.__init__.__defaults__  # (soft, hard, learnable, eps, gap_lon, gap_lat, stop_margin)
    return {
        "eps": getattr(weights, "eps", base[3]),
        "gap_lon": getattr(weights, "gap_lon", base[4]),
        "gap_lat": getattr(weights, "gap_lat", base[5]),
        "stop_margin": getattr(weights, "stop_margin", base[6]),
    }


def sqrt_weights(weights, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """sqrt of every weight (what multiplies a residual), from a PlannerWeights or a name->value map.

    A map may give any subset of the weights; the rest take their defaults.
    """
    if isinstance(weights, PlannerWeights):
        vals = weights.values()
    elif weights is None or isinstance(weights, Mapping):
        vals = {**SOFT_WEIGHTS, **HARD_WEIGHTS}
        for k, v in (weights or {}).items():
            if k not in vals:
                raise PlannerInputError(f"weights: unknown weight {k!r}; valid: {sorted(vals)}")
            vals[k] = v
    else:
        raise PlannerInputError(f"weights must be a PlannerWeights or a mapping, got {type(weights).__name__}")
    return {k: torch.as_tensor(v, dtype=dtype).sqrt() for k, v in vals.items()}


# ---------------------------------------------------------------------- terms
class Local(NamedTuple):
    """Residuals of every step and their analytic derivatives with respect to that step's state
    x(t+1) = (x, y, heading, v) and decision root s(t) = sqrt(b(t)).

    r (B, T, m); Jx (B, T, m, 4); Js (B, T, m, 3); Ju (m, 2) the derivative with respect to u(t),
    the same for every step (only the comfort rows depend on u directly).
    """

    r: torch.Tensor
    Jx: torch.Tensor | None
    Js: torch.Tensor | None
    Ju: torch.Tensor | None


def _nearest_segment(p: torch.Tensor, lanes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed lateral offset d (B,T,3) of points p (B,T,2) to each lane and the unit left normal
    n (B,T,3,2) of the nearest segment (the segment choice is piecewise constant)."""
    a = lanes[:, None, :, :-1, :2]  # (B,1,3,S,2)
    d = lanes[:, None, :, 1:, :2] - a
    rel = p[:, :, None, None, :] - a  # (B,T,3,S,2)
    seg2 = (d * d).sum(-1).clamp_min(1e-9)
    proj = (rel * d).sum(-1)
    tt = (proj / seg2).clamp(0.0, 1.0)
    dist2 = (rel * rel).sum(-1) - 2 * tt * proj + tt * tt * seg2  # |rel - tt d|^2
    idx = dist2.argmin(dim=-1, keepdim=True)  # (B,T,3,1)
    d_sel = torch.gather(d.expand(rel.shape), 3, idx[..., None].expand(-1, -1, -1, -1, 2)).squeeze(3)
    a_sel = torch.gather(a.expand(rel.shape), 3, idx[..., None].expand(-1, -1, -1, -1, 2)).squeeze(3)
    n = torch.stack((-d_sel[..., 1], d_sel[..., 0]), -1)
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(1e-9)
    off = ((p[:, :, None, :] - a_sel) * n).sum(-1)
    return off, n


def tracking_terms(p, ctx: PlannerContext, sw):
    """Eq. (5): per lane (B,T,3,2) residuals and their position derivative (B,T,3,2,2)."""
    off, n = _nearest_segment(p, ctx.lanes)
    wv = torch.stack((sw["tracking_x"], sw["tracking_y"]))  # (2,)
    R = off[..., None] * n * wv
    dR_dp = (n * wv)[..., :, None] * n[..., None, :]
    return R, dR_dp


def _gap_terms(p, other_pos, other_len, mask, ego_len, sw_d, eps):
    """sqrt(w) / sqrt(dd^2 + eps^2) with dd = max(0, |p_o - p| - (l_ego + l_o)/2): (B,T,3), d/dp (B,T,3,2)."""
    diff = other_pos.transpose(1, 2) - p[:, :, None, :]  # (B,T,3,2)
    dist = torch.sqrt((diff * diff).sum(-1) + 1e-12)
    gap = dist - (ego_len[:, None] + other_len)[:, None, :] / 2
    dd = gap.clamp_min(0.0)
    q = dd * dd + eps * eps
    inv = torch.rsqrt(q)
    m = mask[:, None, :].to(p.dtype)
    R = sw_d * inv * m
    # dR/dp = dR/d(dd) * d(dist)/dp = (-sw dd / q^1.5) * (-diff / dist); zero where dd = 0
    dR_dp = (sw_d * m * dd * inv / q / dist)[..., None] * diff
    return R, dR_dp


def local_terms(states: torch.Tensor, u: torch.Tensor, s: torch.Tensor, ctx: PlannerContext, sw, consts, jac: bool = True) -> Local:
    """All residuals of every step, and (``jac=True``) their analytic local derivatives."""
    B, T = states.shape[:2]
    dtype = states.dtype
    p = states[..., :2]
    th = states[..., 2]
    v = states[..., 3]
    cos, sin = torch.cos(th), torch.sin(th)
    vx = v * cos  # (B,T)
    dvx = torch.stack((torch.zeros_like(v), torch.zeros_like(v), -v * sin, cos), -1)  # d vx / d state (B,T,4)

    # --- per lane: tracking (2), lv speed, lv distance, efficiency ---------------------------
    R_tr, dtr_dp = tracking_terms(p, ctx, sw)  # (B,T,3,2), (B,T,3,2,2)
    lane_m = ctx.lane_mask[:, None, :].to(dtype)
    dv_lv = ctx.lv_vel.transpose(1, 2) - vx[..., None]  # (B,T,3)
    act_lv = (dv_lv < 0) & ctx.lv_mask[:, None, :]
    R_lvv = sw["lv_speed"] * torch.where(act_lv, dv_lv, torch.zeros_like(dv_lv))
    R_lvd, dlvd_dp = _gap_terms(p, ctx.lv_pos, ctx.lv_length, ctx.lv_mask, ctx.ego_length, sw["lv_distance"], consts["eps"])
    R_eff = sw["efficiency"] * (vx[..., None] - ctx.speed_limit[:, None, :])
    R_lane = torch.cat((R_tr, R_lvv[..., None], R_lvd[..., None], R_eff[..., None]), -1) * lane_m[..., None]  # (B,T,3,5)

    # --- adjacent lanes: nv speed, nv distance -------------------------------------------------
    dv_nv = ctx.nv_vel.transpose(1, 2) - vx[..., None]
    act_nv = (dv_nv > 0) & ctx.nv_mask[:, None, :]
    R_nvv = sw["nv_speed"] * torch.where(act_nv, dv_nv, torch.zeros_like(dv_nv))
    R_nvd, dnvd_dp = _gap_terms(p, ctx.nv_pos, ctx.nv_length, ctx.nv_mask, ctx.ego_length, sw["nv_distance"], consts["eps"])
    R_nv = torch.stack((R_nvv, R_nvd), -1)[:, :, (0, 2)]  # (B,T,2,2)

    # --- lane-weighted residuals: s_k * R_k ----------------------------------------------------
    s_nv = s[:, :, (0, 2)]
    r_lane = s[..., None] * R_lane
    r_nv = s_nv[..., None] * R_nv

    # --- comfort ---------------------------------------------------------------------------------
    wc = torch.stack((sw["acceleration"], sw["steering"]))
    r_comf = u * wc

    # --- collision hinge to the nearest interacting agent ----------------------------------------
    N = ctx.obs_pos.shape[1]
    if N:
        diff = ctx.obs_pos.transpose(1, 2) - p[:, :, None, :]  # (B,T,N,2)
        lx = (ctx.ego_length[:, None] + ctx.obs_size[..., 0]) / 2 + consts["gap_lon"]  # (B,N)
        ly = (ctx.ego_width[:, None] + ctx.obs_size[..., 1]) / 2 + consts["gap_lat"]
        inv_l = torch.stack((1 / lx, 1 / ly), -1)[:, None]  # (B,1,N,2)
        z = diff * inv_l
        rho2 = (z * z).sum(-1)
        rho2 = torch.where(ctx.obs_mask[:, None, :], rho2, torch.full_like(rho2, 1e6))
        rho2_min, idx = rho2.min(dim=-1)  # (B,T)
        lx_sel = torch.gather(lx[:, None, :].expand(-1, T, -1), 2, idx[..., None]).squeeze(-1)
        act_c = rho2_min < 1
        r_col = (sw["collision"] * lx_sel / 2 * (1 - rho2_min).clamp_min(0.0))[..., None]
    else:
        r_col = torch.zeros(B, T, 1, dtype=dtype, device=states.device)

    # --- red light hinge --------------------------------------------------------------------------
    front = p[..., 0] + ctx.ego_length[:, None] / 2
    over = front - (ctx.stop_x[:, None] - consts["stop_margin"])
    act_r = (over > 0) & ctx.stop_active[:, None]
    r_red = (sw["red_light"] * torch.where(act_r, over, torch.zeros_like(over)))[..., None]

    # --- decision terms ---------------------------------------------------------------------------
    b = s * s
    # pairwise products: on the simplex sum_{k<j} 2 b_k b_j = sum_k b_k (1 - b_k)
    r_bin = (sw["binary"] * math.sqrt(2.0)) * torch.stack((s[..., 0] * s[..., 1], s[..., 0] * s[..., 2], s[..., 1] * s[..., 2]), -1)
    r_eq = (sw["equality"] * (b.sum(-1) - 1))[..., None]

    r = torch.cat((r_lane.flatten(2), r_nv.flatten(2), r_comf, r_col, r_red, r_bin, r_eq), -1)
    if not jac:
        return Local(r, None, None, None)

    # ================================ analytic local Jacobians ====================================
    def pos4(d):  # a derivative w.r.t. position (..., 2) as one w.r.t. the state (..., 4)
        return torch.cat((d, torch.zeros_like(d)), -1)

    # per lane, derivative of R_lane w.r.t. the state (B,T,3,5,4): rows tr_x, tr_y, lv_v, lv_d, eff
    dlvv = torch.where(act_lv[..., None], -sw["lv_speed"] * dvx[:, :, None, :], torch.zeros((), dtype=dtype))  # (B,T,3,4)
    deff = (sw["efficiency"] * dvx)[:, :, None, :].expand(-1, -1, 3, -1)
    dR_lane = torch.cat((pos4(dtr_dp), dlvv[:, :, :, None], pos4(dlvd_dp)[:, :, :, None], deff[:, :, :, None]), 3)
    dR_lane = dR_lane * lane_m[..., None, None]
    dnvv = torch.where(act_nv[..., None], -sw["nv_speed"] * dvx[:, :, None, :], torch.zeros((), dtype=dtype))
    dnvd = pos4(dnvd_dp)
    dR_nv = torch.stack((dnvv, dnvd), 3)[:, :, (0, 2)]  # (B,T,2,2,4)

    Jx_lane = s[..., None, None] * dR_lane
    Jx_nv = s_nv[..., None, None] * dR_nv
    Jx = [Jx_lane.flatten(2, 3), Jx_nv.flatten(2, 3), torch.zeros(B, T, 2, 4, dtype=dtype, device=states.device)]
    if N:
        grad_p = torch.stack((diff[..., 0] / lx[:, None, :], diff[..., 1] * lx[:, None, :] / (ly * ly)[:, None, :]), -1)  # (B,T,N,2)
        g_sel = torch.gather(grad_p, 2, idx[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
        g_col = torch.where(act_c[..., None], sw["collision"] * g_sel, torch.zeros((), dtype=dtype))
        Jx.append(torch.cat((g_col, torch.zeros(B, T, 2, dtype=dtype, device=states.device)), -1)[:, :, None, :])
    else:
        Jx.append(torch.zeros(B, T, 1, 4, dtype=dtype, device=states.device))
    j_red = torch.zeros(B, T, 1, 4, dtype=dtype, device=states.device)
    j_red[..., 0, 0] = torch.where(act_r, sw["red_light"], torch.zeros((), dtype=dtype))
    Jx.append(j_red)
    Jx.append(torch.zeros(B, T, 4, 4, dtype=dtype, device=states.device))
    Jx = torch.cat(Jx, 2)

    # derivative w.r.t. s (B,T,m,3): lane rows -> R_k in column k; binary/equality rows
    eye3 = torch.eye(3, dtype=dtype, device=states.device)
    Js_lane = (R_lane[..., None] * eye3[:, None, :]).flatten(2, 3)  # (B,T,15,3)
    Js_nv = (R_nv[..., None] * eye3[(0, 2), None, :]).flatten(2, 3)  # (B,T,4,3)
    zs = torch.zeros_like(s[..., 0])
    s0, s1, s2 = s.unbind(-1)
    Js_bin = (sw["binary"] * math.sqrt(2.0)) * torch.stack(
        (torch.stack((s1, s0, zs), -1), torch.stack((s2, zs, s0), -1), torch.stack((zs, s2, s1), -1)), -2
    )  # (B,T,3 pairs,3)
    Js_eq = (2 * sw["equality"] * s)[:, :, None, :]
    Js = torch.cat((Js_lane, Js_nv, torch.zeros(B, T, 4, 3, dtype=dtype, device=states.device), Js_bin, Js_eq), 2)

    Ju = torch.zeros(RESIDUALS_PER_STEP, 2, dtype=dtype, device=states.device)
    Ju[19, 0] = sw["acceleration"]
    Ju[20, 1] = sw["steering"]
    return Local(r, Jx, Js, Ju)


# ---------------------------------------------------------------------- public pure functions
def _check_uv(u, s_or_b, ctx: PlannerContext, name: str):
    if not isinstance(ctx, PlannerContext):
        raise PlannerInputError(f"context must be a PlannerContext, got {type(ctx).__name__}")
    B, T = ctx.batch_size, ctx.horizon
    check_tensor("u", u, (B, T, 2), ctx.dtype)
    check_tensor(name, s_or_b, (B, T, 3), ctx.dtype)


def residuals_from_root(u: torch.Tensor, s: torch.Tensor, context: PlannerContext, weights=None) -> torch.Tensor:
    """The stacked residuals (B, M) for controls ``u`` (B,T,2) and decision roots ``s = sqrt(b)``."""
    _check_uv(u, s, context, "s")
    sw = sqrt_weights(weights, context.dtype)
    states = rollout(context.x0, u)
    return local_terms(states, u, s, context, sw, _constants(weights), jac=False).r.flatten(1)


def objective_residuals(u: torch.Tensor, b: torch.Tensor, context: PlannerContext, weights=None) -> torch.Tensor:
    """The objective as stacked least-squares residuals: cost = ``(r ** 2).sum(-1)``.

    Args:
        u: (B, T, 2) controls (acceleration m/s^2, steering rad) over the horizon.
        b: (B, T, 3) relaxed decisions in [0, 1] per step for lanes alpha = -1, 0, +1.
        context: :class:`PlannerContext` (``PlannerContext.from_scene(scene, predictions)``).
        weights: :class:`PlannerWeights`, a name->value mapping, or None for the defaults.
    Returns:
        (B, M) with M = 27 T, step-major: residual ``t * 27 + i`` is entry i of the table in this
        module's docstring at step t (``TERM_SLICES`` names the entries of each term).

    Pure: no state, no side effects; any least-squares solver can minimise it. The lane-weighted
    terms enter as ``sqrt(b_k) * R_k`` (cost linear in b, as in the paper); use
    :func:`residuals_from_root` with ``s = sqrt(b)`` for a parametrisation that is smooth at b = 0.
    """
    _check_uv(u, b, context, "b")
    # a safe root: b = 0 (a masked or abandoned lane) gets s = 0 with a zero, not NaN, gradient
    root = torch.where(b > 0, b.clamp_min(1e-12).sqrt(), torch.zeros_like(b))
    return residuals_from_root(u, root, context, weights)


def cost_terms_from_residuals(r: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-term cost (B,) from residuals (B, M) or (B, T, 27)."""
    r = r.reshape(r.shape[0], -1, RESIDUALS_PER_STEP)
    sq = r * r
    return {name: sq[..., idx].sum((1, 2)) for name, idx in TERM_SLICES.items()}


def objective_terms(u: torch.Tensor, b: torch.Tensor, context: PlannerContext, weights=None) -> dict[str, torch.Tensor]:
    """The per-term breakdown: term name -> cost (B,) (sum of that term's squared residuals)."""
    return cost_terms_from_residuals(objective_residuals(u, b, context, weights))


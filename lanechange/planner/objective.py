"""The integrated decision-making and trajectory-planning objective (paper Sec. IV-A), as residuals.

The cost of a plan is ``sum(r ** 2)`` over the stacked residual vector ``r`` of
:func:`objective_residuals`: every weight multiplies a *squared* residual (``cost = w * e ** 2``,
the Theseus convention), so a residual is ``sqrt(w) * e``. Per time step ``t`` (the state
``x(t+1)`` that control ``u(t)`` leads to, the control ``u(t)`` and the decision ``b(t)``) the
residuals are, in this order (28 per step, ``M = 28 T``):

====================  =====  ===========================================================
term                  count  residual (lane k = slot 0/1/2 = alpha -1/0/+1)
====================  =====  ===========================================================
per lane k, x3:
  tracking (Eq. 5-6)   2     lateral offset d_k to lane k's centreline along its normal n:
                             sqrt(w_tr_x) d n_x, sqrt(w_tr_y) d n_y
  lv_safety (Eq. 7-10) 2     sqrt(w_v_lon) min(0, v_LV - v_x)  (= xi * (v_LV - v_x)),
                             sqrt(w_d_lon) (1 / sqrt(dd^2 + eps^2) + o / eps^2),
                             dd = max(0, |p_LV - p| - l), o = max(0, l - (p_LV - p) . t_k)
  efficiency (Eq. 16)  1     sqrt(w_velo) (v_x - v_limit_k)
adjacent lanes k=0,2:
  nv_safety (Eq.11-14) 2     sqrt(w_v_lat) max(0, v_NV - v_x),
                             sqrt(w_d_lat) (1 / sqrt(dd^2 + eps^2) + o / eps^2), o = max(0, l - (p - p_NV) . t_k)
comfort               2     sqrt(w_a) a, sqrt(w_delta) delta
collision (Eq. 15-16) 1     sqrt(w_col) (L_x / 2) max(0, 1 - rho^2), rho = normalised distance to
                             the nearest interacting agent (ellipse L_x x L_y around it), its
                             longitudinal part clamped to the side of the agent the ego is on now
red_light (Eq. 17)    1     sqrt(w_red) max(0, x + l/2 - (x_stop - margin)) when the signal is red
road_edge             1     sqrt(w_edge) (max(0, d_L + w/2 - W_L/2) + max(0, W_R/2 - d_R + w/2)):
                             the ego's sides beyond the outer edge of the leftmost (d_L, W_L) or
                             rightmost (d_R, W_R) candidate lane (not in the paper: see below)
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
The decisions are stepped directly in b by the solver (a conditional-gradient step on the simplex,
:func:`lanechange.planner.solver.decision_step`), so the infinite slope of ``sqrt(b)`` at 0 never
enters a derivative there; :func:`residuals_from_root` takes the root ``s = sqrt(b)`` instead of b
(every residual is then a polynomial in s, smooth at b = 0), for generic least-squares solvers
such as scipy's; :func:`objective_residuals` takes b; they are the same residuals.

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
The solver keeps every b(t) an exact convex combination (sum 1, in [0, 1]), so the equality
residual is 0 along its iterates; it matters for generic solvers of the residuals.

Other choices, documented: the LV/NV velocity indicators xi of Eq. (9), (13) times the velocity
difference are written as the equivalent hinges ``min(0, .)`` / ``max(0, .)`` (continuous); the
distance gap dd is clamped at 0 (the printed ``1 / (dd^2 + eps^2)`` would *decrease* as vehicles
overlap more).

No passing through a vehicle (not in the paper, added after closed-loop failures on the testbed's
tuning seeds): the paper's distance terms and the collision hinge are symmetric, so a plan whose
initial guess runs *through* a slow leader is pushed out in front of it by the Gauss-Newton step
(accelerating into the leader) rather than back behind it. Two changes break the symmetry, both
zero whenever the ego stays on its side: the LV / NV distance residuals add ``o / eps^2``, linear
in the overlap o of the signed gap along lane k's tangent t_k at the ego (l the sum of the two
half-lengths); the collision hinge clamps the longitudinal offset to an agent at 0 once the plan
is past it (its sign is fixed by the agent being ahead or behind now, ``PlannerContext.obs_ahead``),
so inside the ellipse it pushes back or sideways, never through. The ego's longitudinal velocity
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
    "road_edge": 200.0,  # not in the paper: keeps plans on the candidate lanes
    "binary": 10.0,  # w_bi (paper)
    "equality": 1000.0,  # w_eq (paper)
}
TERM_NAMES = ("tracking", "lv_safety", "efficiency", "nv_safety", "comfort", "collision", "red_light", "road_edge", "binary", "equality")
LANE_RESIDUALS = 5  # tracking x/y, lv speed/distance, efficiency: per lane
NV_RESIDUALS = 2  # nv speed/distance: per adjacent lane
HARD_RESIDUALS = 3  # collision, red light, road edge
RESIDUALS_PER_STEP = 3 * LANE_RESIDUALS + 2 * NV_RESIDUALS + 2 + HARD_RESIDUALS + 3 + 1  # 28
# slices of the per-step residual vector, by term
TERM_SLICES: dict[str, list[int]] = {
    "tracking": [k * 5 + j for k in range(3) for j in (0, 1)],
    "lv_safety": [k * 5 + j for k in range(3) for j in (2, 3)],
    "efficiency": [k * 5 + 4 for k in range(3)],
    "nv_safety": list(range(15, 19)),
    "comfort": [19, 20],
    "collision": [21],
    "red_light": [22],
    "road_edge": [23],
    "binary": [24, 25, 26],
    "equality": [27],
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


class StepTerms(NamedTuple):
    """The residuals of every step before the decision weighting, and their state derivatives.

    R (B, T, 3, 7): per lane k, the rows (tracking x, tracking y, LV speed, LV distance,
    efficiency, NV speed, NV distance) *without* the factor sqrt(b_k) (lane 1's NV rows are 0);
    Q (B, T, 3): the unweighted collision, red-light and road-edge hinges; dR (B, T, 3, 7, 4) and
    dQ (B, T, 3, 4): their derivatives with respect to the step's state x(t+1) = (x, y, heading, v)
    (None when ``jac=False``). The lane cost of step t is ``c_k(t) = |R_k(t)|^2``, so the lane part of
    the objective is exactly ``sum_t sum_k b_k(t) c_k(t)`` (linear in b).
    """

    R: torch.Tensor
    Q: torch.Tensor
    dR: torch.Tensor | None
    dQ: torch.Tensor | None


def step_terms(states: torch.Tensor, ctx: PlannerContext, sw, consts, jac: bool = True) -> StepTerms:
    """All decision-independent pieces of the residuals of every step (see :class:`StepTerms`)."""
    B, T = states.shape[:2]
    dtype = states.dtype
    p = states[..., :2]
    th = states[..., 2]
    v = states[..., 3]
    cos, sin = torch.cos(th), torch.sin(th)
    vx = (v * cos)[..., None]  # (B,T,1)
    lane_m = ctx.lane_mask[:, None, :].to(dtype)  # (B,1,3)

    # tracking (Eq. 5): offset to the nearest segment of each lane along its unit left normal
    off, n = _nearest_segment(p, ctx.lanes)  # (B,T,3), (B,T,3,2)
    wtr = torch.stack((sw["tracking_x"], sw["tracking_y"]))
    ntr = n * wtr  # (B,T,3,2)
    # LV speed hinge min(0, v_LV - v_x) and NV speed hinge max(0, v_NV - v_x)
    dv_lv = ctx.lv_vel.transpose(1, 2) - vx
    act_lv = (dv_lv < 0) & ctx.lv_mask[:, None, :]
    dv_nv = ctx.nv_vel.transpose(1, 2) - vx
    act_nv = (dv_nv > 0) & ctx.nv_mask[:, None, :]
    zero = torch.zeros((), dtype=dtype, device=states.device)
    lvv = torch.where(act_lv, dv_lv, zero) * sw["lv_speed"]
    nvv = torch.where(act_nv, dv_nv, zero) * sw["nv_speed"]
    # LV / NV distance terms sqrt(w) / sqrt(dd^2 + eps^2), one pass for both (B,T,6,.)
    other = torch.cat((ctx.lv_pos, ctx.nv_pos), 1).transpose(1, 2)  # (B,T,6,2)
    diff = other - p[:, :, None, :]
    dist = torch.sqrt((diff * diff).sum(-1) + 1e-12)
    half = (ctx.ego_length[:, None] + torch.cat((ctx.lv_length, ctx.nv_length), 1)) / 2  # (B,6)
    dd = (dist - half[:, None, :]).clamp_min(0.0)
    eps2 = consts["eps"] * consts["eps"]
    q = dd * dd + eps2
    inv = torch.rsqrt(q)
    # the plan past its leader (or behind its follower) along the lane: a linear penalty on the
    # overlap of the signed gap, measured along the lane's tangent at the ego (see the docstring)
    tan = torch.stack((n[..., 1], -n[..., 0]), -1)  # (B,T,3,2) unit tangent of each lane
    tan6 = torch.cat((tan, -tan), 2)  # LV gap = (p_LV - p) . t, NV gap = (p - p_NV) . t
    overlap = (half[:, None, :] - (diff * tan6).sum(-1)).clamp_min(0.0)  # (B,T,6)
    swd = torch.cat((sw["lv_distance"].expand(3), sw["nv_distance"].expand(3)))
    m_d = torch.cat((ctx.lv_mask, ctx.nv_mask), 1)[:, None, :].to(dtype) * swd  # (B,1,6)
    Rd = (inv + overlap / eps2) * m_d  # (B,T,6)
    eff = (vx - ctx.speed_limit[:, None, :]) * sw["efficiency"]
    R = torch.stack(
        (off * ntr[..., 0], off * ntr[..., 1], lvv, Rd[..., :3], eff, nvv, Rd[..., 3:]), -1
    ) * lane_m[..., None]  # (B,T,3,7)

    # collision hinge to the nearest interacting agent
    N = ctx.obs_pos.shape[1]
    if N:
        cdiff = ctx.obs_pos.transpose(1, 2) - p[:, :, None, :]  # (B,T,N,2)
        # no passing *through* an agent: the longitudinal offset keeps the side it has now (clamped
        # at 0), so inside the ellipse the hinge pushes the plan back (or sideways), never through
        dx = cdiff[..., 0]
        dx = torch.where(ctx.obs_ahead[:, None, :], dx.clamp_min(0.0), dx.clamp_max(0.0))
        cdiff = torch.stack((dx, cdiff[..., 1]), -1)
        lx = (ctx.ego_length[:, None] + ctx.obs_size[..., 0]) / 2 + consts["gap_lon"]  # (B,N)
        ly = (ctx.ego_width[:, None] + ctx.obs_size[..., 1]) / 2 + consts["gap_lat"]
        inv_l = torch.stack((1 / lx, 1 / ly), -1)[:, None]  # (B,1,N,2)
        z = cdiff * inv_l
        rho2 = (z * z).sum(-1)
        rho2 = torch.where(ctx.obs_mask[:, None, :], rho2, torch.full_like(rho2, 1e6))
        rho2_min, idx = rho2.min(dim=-1)  # (B,T)
        lx_sel = torch.gather(lx, 1, idx)  # (B,T)
        act_c = rho2_min < 1
        r_col = sw["collision"] * lx_sel / 2 * (1 - rho2_min).clamp_min(0.0)
    else:
        r_col = torch.zeros(B, T, dtype=dtype, device=states.device)
    # red-light hinge
    over = p[..., 0] + (ctx.ego_length / 2 - ctx.stop_x + consts["stop_margin"])[:, None]
    act_r = (over > 0) & ctx.stop_active[:, None]
    r_red = torch.where(act_r, over, zero) * sw["red_light"]
    # road edges: the ego's sides stay inside the outer edges of the outermost candidate lanes. Not
    # in the paper (lane tracking keeps its plans on the road); without it the collision hinge can
    # push a plan sideways off the road, which the testbed showed at red lights with queues.
    rows = torch.arange(B, device=states.device)
    left = torch.where(ctx.lane_mask[:, 0], 0, 1)
    right = torch.where(ctx.lane_mask[:, 2], 2, 1)
    half_w = (ctx.ego_width / 2)[:, None]
    e_left = off[rows, :, left] + half_w - (ctx.lane_width[rows, left] / 2)[:, None]  # (B,T) > 0: beyond the left edge
    e_right = -off[rows, :, right] + half_w - (ctx.lane_width[rows, right] / 2)[:, None]
    act_el, act_er = e_left > 0, e_right > 0
    r_edge = (torch.where(act_el, e_left, zero) + torch.where(act_er, e_right, zero)) * sw["road_edge"]
    Q = torch.stack((r_col, r_red, r_edge), -1)
    if not jac:
        return StepTerms(R, Q, None, None)

    # ---- analytic derivatives with respect to the state (x, y, heading, v)
    dR = torch.zeros(B, T, 3, 7, 4, dtype=dtype, device=states.device)
    dR[..., 0:2, 0:2] = ntr[..., :, None] * n[..., None, :]  # d(off n_i w_i)/dp = w_i n_i n^T
    # d vx / d(heading, v) = (-v sin, cos); the speed hinges carry -sqrt(w) * that where active
    dvx = torch.stack((-v * sin, cos), -1)[:, :, None, :]  # (B,T,1,2)
    dR[..., 2, 2:] = torch.where(act_lv[..., None], -sw["lv_speed"] * dvx, zero)
    dR[..., 5, 2:] = torch.where(act_nv[..., None], -sw["nv_speed"] * dvx, zero)
    dR[..., 4, 2:] = sw["efficiency"] * dvx
    # distance rows: dR/dp = (-sw dd / q^1.5) * (-diff / dist); zero where dd = 0
    gd = (m_d * dd * inv / q / dist)[..., None] * diff  # (B,T,6,2)
    gd = gd + (m_d * (overlap > 0).to(dtype) / eps2)[..., None] * tan6  # d overlap / dp = t (LV), -t (NV)
    dR[..., 3, 0:2] = gd[:, :, :3]
    dR[..., 6, 0:2] = gd[:, :, 3:]
    dR = dR * lane_m[..., None, None]
    dQ = torch.zeros(B, T, HARD_RESIDUALS, 4, dtype=dtype, device=states.device)
    if N:
        grad_p = torch.stack((cdiff[..., 0] / lx[:, None, :], cdiff[..., 1] * lx[:, None, :] / (ly * ly)[:, None, :]), -1)
        g_sel = torch.gather(grad_p, 2, idx[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
        dQ[..., 0, 0:2] = torch.where(act_c[..., None], sw["collision"] * g_sel, zero)
    dQ[..., 1, 0] = torch.where(act_r, sw["red_light"], zero)
    n_left, n_right = n[rows, :, left], n[rows, :, right]  # (B,T,2): d off / d p = n
    dQ[..., 2, 0:2] = sw["road_edge"] * (torch.where(act_el[..., None], n_left, zero) - torch.where(act_er[..., None], n_right, zero))
    return StepTerms(R, Q, dR, dQ)


def assemble_residuals(st: StepTerms, u: torch.Tensor, s: torch.Tensor, sw) -> torch.Tensor:
    """The per-step residual vector (B, T, 28) in the documented layout, from the step terms, the
    controls and the decision roots s = sqrt(b)."""
    r_lane = (s[..., None] * st.R[..., :5]).flatten(2)  # (B,T,15)
    r_nv = (s[:, :, (0, 2), None] * st.R[:, :, (0, 2), 5:]).flatten(2)  # (B,T,4)
    r_comf = u * torch.stack((sw["acceleration"], sw["steering"]))
    s0, s1, s2 = s.unbind(-1)
    r_bin = (sw["binary"] * math.sqrt(2.0)) * torch.stack((s0 * s1, s0 * s2, s1 * s2), -1)
    r_eq = (sw["equality"] * ((s * s).sum(-1) - 1))[..., None]
    return torch.cat((r_lane, r_nv, r_comf, st.Q, r_bin, r_eq), -1)


def local_terms(states: torch.Tensor, u: torch.Tensor, s: torch.Tensor, ctx: PlannerContext, sw, consts, jac: bool = True) -> Local:
    """All residuals of every step, and (``jac=True``) their analytic local derivatives."""
    B, T = states.shape[:2]
    dtype = states.dtype
    st = step_terms(states, ctx, sw, consts, jac=jac)
    r = assemble_residuals(st, u, s, sw)
    if not jac:
        return Local(r, None, None, None)
    m = RESIDUALS_PER_STEP
    dev = states.device
    Jx = torch.zeros(B, T, m, 4, dtype=dtype, device=dev)
    Jx[:, :, :15] = (s[..., None, None] * st.dR[:, :, :, :5]).flatten(2, 3)
    Jx[:, :, 15:19] = (s[:, :, (0, 2), None, None] * st.dR[:, :, (0, 2), 5:]).flatten(2, 3)
    Jx[:, :, 21 : 21 + HARD_RESIDUALS] = st.dQ
    Js = torch.zeros(B, T, m, 3, dtype=dtype, device=dev)
    for k in range(3):
        Js[:, :, 5 * k : 5 * k + 5, k] = st.R[:, :, k, :5]
    Js[:, :, 15:17, 0] = st.R[:, :, 0, 5:]
    Js[:, :, 17:19, 2] = st.R[:, :, 2, 5:]
    a = sw["binary"] * math.sqrt(2.0)
    s0, s1, s2 = s.unbind(-1)
    Js[:, :, 24, 0], Js[:, :, 24, 1] = a * s1, a * s0
    Js[:, :, 25, 0], Js[:, :, 25, 2] = a * s2, a * s0
    Js[:, :, 26, 1], Js[:, :, 26, 2] = a * s2, a * s1
    Js[:, :, 27] = 2 * sw["equality"] * s
    Ju = torch.zeros(m, 2, dtype=dtype, device=dev)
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
        (B, M) with M = 28 T, step-major: residual ``t * 28 + i`` is entry i of the table in this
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
    """Per-term cost (B,) from residuals (B, M) or (B, T, 28)."""
    r = r.reshape(r.shape[0], -1, RESIDUALS_PER_STEP)
    sq = r * r
    return {name: sq[..., idx].sum((1, 2)) for name, idx in TERM_SLICES.items()}


def objective_terms(u: torch.Tensor, b: torch.Tensor, context: PlannerContext, weights=None) -> dict[str, torch.Tensor]:
    """The per-term breakdown: term name -> cost (B,) (sum of that term's squared residuals)."""
    return cost_terms_from_residuals(objective_residuals(u, b, context, weights))


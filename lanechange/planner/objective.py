"""The integrated decision-making and trajectory-planning objective (paper Sec. IV-A), as residuals.

The cost of a plan is ``sum(r ** 2)`` over the stacked residual vector ``r`` of
:func:`objective_residuals`: every weight multiplies a *squared* residual (``cost = w * e ** 2``,
the Theseus convention), so a residual is ``sqrt(w) * e``. Per time step ``t`` (the state
``x(t+1)`` that control ``u(t)`` leads to, the control ``u(t)`` and the decision ``b(t)``) the
residuals are, in this order (31 per step, ``M = 31 T``):

====================  =====  ===========================================================
term                  count  residual (lane k = slot 0/1/2 = alpha -1/0/+1)
====================  =====  ===========================================================
per lane k, x3:
  tracking (Eq. 5-6)   2     lateral offset d_k to lane k's centreline along its normal n:
                             sqrt(w_tr_x) d n_x, sqrt(w_tr_y) d n_y
  lv_safety (Eq. 7-10) 2     sqrt(w_v_lon) min(0, v_LV - v_x)  (= xi * (v_LV - v_x)),
                             sqrt(w_d_lon) (1 / sqrt(dd^2 + eps^2) + o / eps^2), dd = max(0,
                             |p_LV - p| - l), o = max(0, l - (p_LV - p) . t_k) for the current lane only
  efficiency (Eq. 16)  2     sqrt(w_velo) (v_x - v_top),  sqrt(w_velo) G max(0, v_x - v_limit_k):
                             v_top the highest limit of the candidate lanes (capped at a red
                             light), G = 4 (not the paper's single residual: see below)
adjacent lanes k=0,2:
  nv_safety (Eq.11-14) 2     sqrt(w_v_lat) max(0, v_NV - v_x),  sqrt(w_d_lat) / sqrt(dd^2+eps^2)
comfort               2     sqrt(w_a) a, sqrt(w_delta) delta
collision (Eq. 15-16) 1     sqrt(w_col) (L_x / 2) max(0, 1 - rho^2), rho = normalised distance to
                             the nearest interacting agent (ellipse L_x x L_y around it), its
                             longitudinal part clamped at >= 0 for a vehicle ahead in the ego's
                             path now; a vehicle behind in the ego's path is left out
red_light (Eq. 17)    1     sqrt(w_red) s softplus((x + l/2 + v^2 / (2 d) - (x_stop - margin)) / s)
                             when the signal is red: the hinge max(0, .) on the point where the ego
                             would stop braking at d = 4 m/s^2, its corner smoothed over s = 0.5 m
road_edge             1     sqrt(w_edge) (max(0, d_L + w/2 - W_L/2 - s_L) + max(0, W_R/2 - d_R + w/2 - s_R)):
                             the ego's sides beyond the outer edge of the leftmost (d_L, W_L) or
                             rightmost (d_R, W_R) candidate lane, by more than the ego is now
                             (s_L, s_R; not in the paper: see below)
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
The decisions are stepped directly in b by the solver (a step towards a vertex of the simplex,
:func:`lanechange.planner.solver.decision_step`), so the infinite slope of ``sqrt(b)`` at 0 never
enters a derivative there; :func:`residuals_from_root` takes the root ``s = sqrt(b)`` instead of b
(every residual is then a polynomial in s, smooth at b = 0), for generic least-squares solvers
such as scipy's; :func:`objective_residuals` takes b; they are the same residuals.

Binary and equality terms. The printed Eq. (17)-(18), ``max(0, b(b-1))`` and
``max(0, sum b - 1)``, only keep b in [0, 1] with sum <= 1, and since every soft cost is weighted
by b they would let every b fall to 0. We implement their intent: a binary cost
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

Efficiency with per-lane speed limits (Eq. 16). The printed residual ``v_x - v_limit_k``, weighted
by b_k, prices each lane by the distance to *its own* limit, so whenever the ego cannot reach every
limit a lane with a lower limit looks cheaper, and at a red light, which slows every lane alike,
the plan moves into the slowest lane (the episodes: docs/design-notes.md). Here the term is two
residuals per lane:
``sqrt(w_velo) (v_x - v_top)``, with v_top the highest limit among the candidate lanes, the same
for every lane (lanes are ranked by the speed they allow), and the speeding hinge
``sqrt(w_velo) G max(0, v_x - v_limit_k)``, G = 4, so the plan's steady speed in lane k is
``v_limit_k + (v_top - v_limit_k) / (1 + G^2)``: within 0.5 m/s of its limit for limits up to
8 m/s apart. While the light is red v_top is capped by :func:`red_light_speed_cap`, the highest
constant speed the ego could hold over the horizon and still stop at ``RED_DECEL`` before the line.
With one candidate lane, or equal limits, and no red light, the first residual is the paper's.

Other choices, documented: the LV/NV velocity indicators xi of Eq. (9), (13) times the velocity
difference are written as the equivalent hinges ``min(0, .)`` / ``max(0, .)`` (continuous); the
distance gap dd is clamped at 0 (the printed ``1 / (dd^2 + eps^2)`` would *decrease* as vehicles
overlap more).

No passing through a vehicle (not in the paper; the closed-loop episodes behind this and the
choices below: docs/design-notes.md): the paper's distance terms and the collision hinge are symmetric, so a plan whose
initial guess runs *through* a slow leader is pushed out in front of it by the Gauss-Newton step
(accelerating into the leader) rather than back behind it. Two changes break the symmetry, both
zero whenever the ego stays on its side: the current lane's LV distance residual adds
``o / eps^2``, linear in the overlap o of the signed gap along the lane's tangent t at the ego (l
the sum of the two half-lengths); the collision hinge clamps the longitudinal offset to an agent in
the ego's path now (ahead of it: ``PlannerContext.obs_side``) at 0 once the plan is past it, so
inside the ellipse it pushes back or sideways, never through. A vehicle *behind* the ego in its
path is left out of the collision hinge: it follows the ego and brakes for it, and its predicted
future running into a braking ego would make the plan dodge sideways. Both are limited to what is
in the ego's lane now: applied to the adjacent lanes' LV / NV and to every agent, they would forbid
merging behind a vehicle that passes the ego and overtaking one before merging in front of it. The
ego's longitudinal velocity for lane k is its velocity along the lane's tangent at the ego,
``v_x = v cos(theta - theta_k)`` (along the ego frame's x axis, the speed terms would hold the
ego's current heading),
the neighbours' is the x component of the finite-difference velocity of their predicted
positions; tracking uses the perpendicular offset to the nearest centreline segment (the paper's x
and y errors to the lane centre, with the reference point the foot of the perpendicular); the
collision distance is measured in the ego frame's axes (the Frenet frame of a straight road); the
red-light hinge is on the ego's front bumper x *plus its braking distance at 4 m/s^2* against the
stop line minus a margin (on the position alone, a plan can reach the line at speed as the
horizon ends), with its corner smoothed over 0.5 m (a sharp hinge is blind until entered, and full
Gauss-Newton steps can then run the plan far over the line). A lane that does not
exist contributes zeros (its b is held at 0 by the solver).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from lanechange.dynamics import DT, rollout

from .context import PlannerContext, PlannerInputError, check_tensor, lateral_offsets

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
LANE_RESIDUALS = 6  # tracking x/y, lv speed/distance, efficiency below / above the limit: per lane
NV_RESIDUALS = 2  # nv speed/distance: per adjacent lane
HARD_RESIDUALS = 3  # collision, red light, road edge
RESIDUALS_PER_STEP = 3 * LANE_RESIDUALS + 2 * NV_RESIDUALS + 2 + HARD_RESIDUALS + 3 + 1  # 31
_NV0 = 3 * LANE_RESIDUALS  # 18: the first NV row
_COMFORT0 = _NV0 + 2 * NV_RESIDUALS  # 22
_HARD0 = _COMFORT0 + 2  # 24: collision, red light, road edge
_BINARY0 = _HARD0 + HARD_RESIDUALS  # 27
_EQUALITY = _BINARY0 + 3  # 30
# slices of the per-step residual vector, by term
TERM_SLICES: dict[str, list[int]] = {
    "tracking": [k * LANE_RESIDUALS + j for k in range(3) for j in (0, 1)],
    "lv_safety": [k * LANE_RESIDUALS + j for k in range(3) for j in (2, 3)],
    "efficiency": [k * LANE_RESIDUALS + j for k in range(3) for j in (4, 5)],
    "nv_safety": list(range(_NV0, _COMFORT0)),
    "comfort": [_COMFORT0, _COMFORT0 + 1],
    "collision": [_HARD0],
    "red_light": [_HARD0 + 1],
    "road_edge": [_HARD0 + 2],
    "binary": [_BINARY0, _BINARY0 + 1, _BINARY0 + 2],
    "equality": [_EQUALITY],
}


RED_SMOOTH = 0.5  # m: width of the red-light hinge's smooth corner
RED_DECEL = 4.0  # m/s^2: the red-light hinge is on the stopping point at this deceleration
SPEEDING_GAIN = 4.0  # G: the efficiency's speeding hinge weighs G^2 = 16 times w_velo


class PlannerWeights(nn.Module):
    """The objective's weights: learnable soft terms, fixed hard terms, and geometric constants.

    Soft weights are stored as logarithms (``log_soft``, an ``nn.Parameter``), so they stay
    positive under any optimiser; hard weights are buffers (fixed, moved with ``.to()``). Every
    weight multiplies a squared residual. All are configurable: ``PlannerWeights(soft={...},
    hard={...}, learnable=False)``; unknown names raise ``ValueError``.

    Constants (not learned): ``eps`` (m) of the LV/NV distance terms, ``gap_lon`` / ``gap_lat``
    (m) added to the half-sizes of ego and agent for the collision ellipse, ``stop_margin`` (m)
    kept before the stop line. ``gap_lat`` 0.9 puts the corners of two 5 x 2 m footprints inside
    the ellipse ((5 / 7)^2 + (2 / 2.9)^2 < 1), so the hinge sees an overlap near a corner (the
    episode that showed it: docs/design-notes.md).
    """

    def __init__(
        self,
        soft: Mapping[str, float] | None = None,
        hard: Mapping[str, float] | None = None,
        learnable: bool = True,
        eps: float = 1.0,
        gap_lon: float = 2.0,
        gap_lat: float = 0.9,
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
        soft = weights.log_soft.exp().to(dtype).sqrt()
        hard = weights.hard.to(dtype).sqrt()
        return dict(zip(weights.soft_names + weights.hard_names, soft.unbind() + hard.unbind(), strict=True))
    if weights is None or isinstance(weights, Mapping):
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


@functools.lru_cache(maxsize=32)
def _const(values: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A small constant tensor, made once per dtype and device (a normal tensor even when first made
    under the solver's inference mode, so that training may use it too)."""
    with torch.inference_mode(False):
        return torch.tensor(values, dtype=dtype, device=device)


class StepConstants(NamedTuple):
    """What :func:`step_terms` and the solver's cost and normal equations read that does not change
    during a solve, prepared once by :func:`step_constants`: the weights as ready tensors (already
    multiplied by the lane / vehicle masks), the lane segment geometry and the neighbours' futures
    in step-major layout. B batch, T horizon, S segments per lane, N neighbours; the (LV, NV) pair
    of each lane is the last axis of the ``pair_*`` fields and of ``w_speed*``, ``half``, ``w_dist*``.
    """

    sw: dict[str, torch.Tensor]  # sqrt of every weight, 0-dim (see sqrt_weights)
    eps2: float  # eps^2 of the LV / NV distance terms
    # lanes: (p_x, p_y, 1) @ seg_mat = (p . d - a . d | |a|^2 - 2 p . a) per segment (start a, direction d)
    seg_mat: torch.Tensor  # (B, 3, 2 * 3 * S)
    seg2: torch.Tensor  # (B, 1, 3, S) squared segment lengths (clamped)
    seg_table: torch.Tensor  # (B, 3 * S, 4): a_x, a_y and the unit left normal n of every segment
    seg_base: torch.Tensor  # (3,) index of each lane's first segment in seg_table
    one: torch.Tensor  # (B, T, 1) ones
    w_track: torch.Tensor  # (B, 1, 3, 2) sqrt(w_tr_x), sqrt(w_tr_y) where the lane exists
    pair_vel: torch.Tensor  # (B, T, 3, 2) longitudinal velocities of each lane's LV and NV
    pair_pos: torch.Tensor  # (B, T, 3, 2, 2) their positions
    pair_sign: torch.Tensor  # (2,) -1 (LV: min(0, .)), +1 (NV: max(0, .))
    w_speed: torch.Tensor  # (B, 1, 3, 2) sign * sqrt(w_v) where the vehicle (and lane) exists
    w_speed_grad: torch.Tensor  # (B, 1, 3, 2) -sqrt(w_v) there: d hinge / d v_x where active
    half: torch.Tensor  # (B, 1, 3, 2) sum of the half-lengths of ego and vehicle
    w_dist: torch.Tensor  # (B, 1, 3, 2) sqrt(w_d) where the vehicle (and lane) exists
    w_dist_eps: torch.Tensor  # (B, 1, 3, 2) w_dist / eps^2
    tangent: torch.Tensor  # (2, 2): (n_y, n_x) * tangent = (t, -t), t the lane's unit tangent (LV, NV gaps)
    w_eff: torch.Tensor  # (B, 1, 3) sqrt(w_velo) where the lane exists
    w_eff_col: torch.Tensor  # (B, T, 3, 1) the same, expanded
    w_speeding: torch.Tensor  # (B, 1, 3) G sqrt(w_velo) where the lane exists
    speed_limit: torch.Tensor  # (B, 1, 3) each lane's limit
    speed_top: torch.Tensor  # (B, 1, 1) the efficiency term's common reference (efficiency_reference)
    obs_pos: torch.Tensor  # (B, T, N, 2) every neighbour (N may be 0), for the collision hinge
    obs_lo: torch.Tensor  # (B, 1, N, 2) lower bound of the offset: 0 longitudinally for a vehicle ahead in the path
    obs_inv_l: torch.Tensor  # (B, 1, N, 2) 1 / L_x, 1 / L_y
    obs_mask: torch.Tensor  # (B, 1, N) bool
    obs_grad: torch.Tensor  # (B, 1, N, 2) sqrt(w_col) (1 / L_x, L_x / L_y^2): d r_col / d p per offset
    obs_w: torch.Tensor  # (B, N) sqrt(w_col) L_x / 2
    red_offset: torch.Tensor  # (B, 1) l / 2 - (x_stop - margin)
    w_red: torch.Tensor  # (B, 1) sqrt(w_red) where the light is red and ahead
    edge_lanes: torch.Tensor  # (B, 1, 2) the leftmost and rightmost existing lane
    edge_offset: torch.Tensor  # (B, 1, 2) w / 2 - W / 2 of those lanes, less the ego's current excess
    edge_sign: torch.Tensor  # (2,) (1, -1): the left edge is crossed at d > 0, the right at d < 0
    w_comfort: torch.Tensor  # (2,) sqrt(w_a), sqrt(w_delta)
    w_comfort2: torch.Tensor  # (2,) w_a, w_delta
    comfort_diag: torch.Tensor  # (2T, 2T) the comfort rows' J_u^T J_u
    w_binary2: torch.Tensor  # 2 w_bi: the binary cost per pair of lanes
    w_equality2: torch.Tensor  # w_eq
    hard_ones: torch.Tensor  # (B, T, 3) ones: the weight of the hard rows in the normal equations


def red_light_speed_cap(ctx: PlannerContext, stop_margin: float, dt: float = DT) -> torch.Tensor:
    """(B,) the highest constant speed the ego could hold over the whole horizon and still stop at
    ``RED_DECEL`` before the stop line (``inf`` where no red light is active): the root v of
    ``v T dt + v^2 / (2 RED_DECEL) = D``, D the distance from the front bumper to the line less the
    margin (0 where D <= 0)."""
    room = (ctx.stop_x - ctx.x0[:, 0] - ctx.ego_length / 2 - stop_margin).clamp_min(0.0)
    horizon_s = ctx.horizon * dt
    cap = RED_DECEL * (torch.sqrt(horizon_s * horizon_s + 2 * room / RED_DECEL) - horizon_s)
    return torch.where(ctx.stop_active, cap, torch.full_like(cap, float("inf")))


def efficiency_reference(ctx: PlannerContext, stop_margin: float, dt: float = DT) -> torch.Tensor:
    """(B,) the speed the efficiency term pulls every lane towards: the highest limit among the
    available lanes, capped while the light is red by :func:`red_light_speed_cap`."""
    limits = torch.where(ctx.lane_mask, ctx.speed_limit, torch.zeros_like(ctx.speed_limit))
    return torch.minimum(limits.amax(-1), red_light_speed_cap(ctx, stop_margin, dt))


def step_constants(ctx: PlannerContext, sw: Mapping[str, torch.Tensor], consts: Mapping[str, float]) -> StepConstants:
    """Prepare the :class:`StepConstants` of a solve (differentiable in the weights and the
    predicted futures)."""
    B, T = ctx.batch_size, ctx.horizon
    dtype, dev = ctx.dtype, ctx.x0.device
    sw = {k: v.to(dev) for k, v in sw.items()}
    lane_m = ctx.lane_mask.to(dtype)  # (B,3)
    # lane segments: start a, direction d, squared length and unit left normal
    a, d = ctx.segments  # (B,3,S,2): the lanes' segments, straight runs merged
    S = a.shape[2]
    seg2 = (d * d).sum(-1).clamp_min(1e-9)
    n = torch.stack((-d[..., 1], d[..., 0]), -1)
    n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(1e-9)
    proj_coef = torch.cat((d, -(a * d).sum(-1, keepdim=True)), -1)  # (B,3,S,3)
    dist_coef = torch.cat((-2 * a, (a * a).sum(-1, keepdim=True)), -1)
    seg_mat = torch.stack((proj_coef, dist_coef), 1).reshape(B, 2 * 3 * S, 3).transpose(1, 2)
    # LV / NV of each lane
    pair_mask = torch.stack((ctx.lv_mask, ctx.nv_mask), -1).to(dtype) * lane_m[..., None]  # (B,3,2)
    w_v = torch.stack((sw["lv_speed"], sw["nv_speed"]))
    pair_sign = _const((-1.0, 1.0), dtype, dev)
    w_dist = (pair_mask * torch.stack((sw["lv_distance"], sw["nv_distance"])))[:, None]
    lengths = torch.stack((ctx.lv_length, ctx.nv_length), -1)  # (B,3,2)
    eps2 = consts["eps"] * consts["eps"]
    w_eff = (lane_m * sw["efficiency"])[:, None]
    # collision
    lx = (ctx.ego_length[:, None] + ctx.obs_size[..., 0]) / 2 + consts["gap_lon"]  # (B,N)
    ly = (ctx.ego_width[:, None] + ctx.obs_size[..., 1]) / 2 + consts["gap_lat"]
    inf = torch.full_like(lx, float("inf"))
    zero = torch.zeros_like(lx)
    side = ctx.obs_side  # +1 / -1: in the ego's path now, ahead / behind; 0: elsewhere
    # red light and road edges
    w_red = (sw["red_light"] * ctx.stop_active.to(dtype))[:, None]
    edge_lanes = torch.stack((torch.where(ctx.lane_mask[:, 0], 0, 1), torch.where(ctx.lane_mask[:, 2], 2, 1)), -1)  # (B,2)
    edge_offset = (ctx.ego_width / 2)[:, None] - torch.gather(ctx.lane_width, 1, edge_lanes) / 2  # (B,2)
    edge_sign = _const((1.0, -1.0), dtype, dev)
    # as far beyond an edge as the ego is now is allowed (usually 0): the edge term at the ego's
    # current position, so a DIPP reference lane next to the ego does not put it off the road
    with torch.no_grad():
        ego_off = lateral_offsets(torch.zeros(B, 1, 2, dtype=dtype, device=dev), (a, d))[..., 0]  # (B,3)
        edge_slack = (torch.gather(ego_off, 1, edge_lanes) * edge_sign + edge_offset).clamp_min(0.0)
    w_c = torch.stack((sw["acceleration"], sw["steering"]))
    return StepConstants(
        sw=sw,
        eps2=eps2,
        seg_mat=seg_mat,
        seg2=seg2[:, None],
        seg_table=torch.cat((a, n), -1).reshape(B, 3 * S, 4),
        seg_base=torch.arange(3, device=dev) * S,
        one=torch.ones(B, T, 1, dtype=dtype, device=dev),
        w_track=(lane_m[..., None] * torch.stack((sw["tracking_x"], sw["tracking_y"])))[:, None],
        pair_vel=torch.stack((ctx.lv_vel, ctx.nv_vel), -1).transpose(1, 2),
        pair_pos=torch.stack((ctx.lv_pos, ctx.nv_pos), 2).permute(0, 3, 1, 2, 4),
        pair_sign=pair_sign,
        w_speed=(pair_mask * w_v * pair_sign)[:, None],
        w_speed_grad=(pair_mask * -w_v)[:, None],
        half=((ctx.ego_length[:, None, None] + lengths) / 2)[:, None],
        w_dist=w_dist,
        w_dist_eps=w_dist / eps2 * OVERLAP_PAIRS.to(dtype=dtype, device=dev),
        tangent=_const(((1.0, -1.0), (-1.0, 1.0)), dtype, dev),
        w_eff=w_eff,
        w_eff_col=w_eff[..., None].expand(B, T, 3, 1),
        w_speeding=SPEEDING_GAIN * w_eff,
        speed_limit=ctx.speed_limit[:, None],
        speed_top=efficiency_reference(ctx, consts["stop_margin"])[:, None, None],
        obs_pos=ctx.obs_pos.transpose(1, 2),
        obs_lo=torch.stack((torch.where(side > 0, zero, -inf), -inf), -1)[:, None],
        obs_inv_l=torch.stack((1 / lx, 1 / ly), -1)[:, None],
        # a vehicle behind the ego in its path is left out: it follows the ego (and brakes for it);
        # its predicted future running into the ego made the plan dodge sideways, off the road
        obs_mask=(ctx.obs_mask & (side >= 0))[:, None],
        obs_grad=(sw["collision"] * torch.stack((1 / lx, lx / (ly * ly)), -1))[:, None],
        obs_w=sw["collision"] * lx / 2,
        red_offset=(ctx.ego_length / 2 - ctx.stop_x + consts["stop_margin"])[:, None],
        w_red=w_red,
        edge_lanes=edge_lanes[:, None],
        edge_offset=(edge_offset - edge_slack)[:, None],
        edge_sign=edge_sign,
        w_comfort=w_c,
        w_comfort2=w_c * w_c,
        comfort_diag=torch.diag_embed((w_c * w_c).repeat(T)),
        w_binary2=2 * sw["binary"] ** 2,
        w_equality2=sw["equality"] ** 2,
        hard_ones=torch.ones(B, T, HARD_RESIDUALS, dtype=dtype, device=dev),
    )


def _nearest_segment(p: torch.Tensor, sc: StepConstants) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed lateral offset d (B,T,3) of points p (B,T,2) to each lane and the unit left normal
    n (B,T,3,2) of the nearest segment (the segment choice is piecewise constant)."""
    B, T = p.shape[:2]
    # p . d - a . d and |p - a|^2 - |p|^2 for every segment, by one matmul
    proj, rel2 = (torch.cat((p, sc.one), -1) @ sc.seg_mat).view(B, T, 2, 3, -1).unbind(2)  # (B,T,3,S)
    tt = (proj / sc.seg2).clamp(0.0, 1.0)
    dist2 = rel2 + tt * (tt * sc.seg2 - 2 * proj)  # |p - a - tt d|^2 - |p|^2
    idx = dist2.argmin(dim=-1) + sc.seg_base  # (B,T,3)
    sel = torch.gather(sc.seg_table, 1, idx.view(B, T * 3, 1).expand(-1, -1, 4)).view(B, T, 3, 4)
    n = sel[..., 2:]
    off = ((p[:, :, None, :] - sel[..., :2]) * n).sum(-1)
    return off, n


LANE_ROWS = 8  # rows of StepTerms.R per lane
# (lane, LV / NV) pairs with the overlap penalty: the current lane's leader only
OVERLAP_PAIRS = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
# StepTerms.R's rows per lane: tracking x, tracking y, LV distance, NV distance (these depend on the
# position only), LV speed, NV speed, efficiency, speeding (on heading and speed only, through v_x);
# the rows of the documented layout: lane rows (tracking x/y, LV speed/distance, efficiency,
# speeding), NV rows
LAYOUT_LANE_ROWS = (0, 1, 4, 2, 6, 7)
LAYOUT_NV_ROWS = (5, 3)


class StepTerms:
    """The residuals of every step before the decision weighting, and their state derivatives.

    r (B, T, 27): per lane k (8 rows each, k-major), the rows (tracking x, tracking y, LV distance,
    NV distance, LV speed, NV speed, efficiency, speeding) *without* the factor sqrt(b_k) (lane 1's
    NV rows are 0), then the unweighted collision, red-light and road-edge hinges; J (B, T, 27, 4): their
    derivatives with respect to the step's state x(t+1) = (x, y, heading, v), or None. Views:
    R (B, T, 3, 8), Q (B, T, 3), dR (B, T, 3, 8, 4), dQ (B, T, 3, 4). The lane cost of step t is
    ``c_k(t) = |R_k(t)|^2``, so the lane part of the objective is exactly
    ``sum_t sum_k b_k(t) c_k(t)`` (linear in b).

    J may be given as a function that computes it: it is then evaluated on first use (a rejected
    solver step never needs it).
    """

    __slots__ = ("r", "_J", "_lane_cost", "_hard_cost")

    def __init__(self, r: torch.Tensor, J: torch.Tensor | Callable[[], torch.Tensor] | None):
        self.r = r
        self._J = J
        self._lane_cost: torch.Tensor | None = None
        self._hard_cost: torch.Tensor | None = None

    @property
    def lane_cost(self) -> torch.Tensor:
        """c_k(t) = |R_k(t)|^2 (B, T, 3), computed once."""
        if self._lane_cost is None:
            R = self.R
            self._lane_cost = (R * R).sum(-1)
        return self._lane_cost

    @property
    def hard_cost(self) -> torch.Tensor:
        """sum_t |Q(t)|^2 (B,), computed once."""
        if self._hard_cost is None:
            Q = self.Q
            self._hard_cost = (Q * Q).sum((1, 2))
        return self._hard_cost

    @property
    def has_jacobian(self) -> bool:
        return self._J is not None

    @property
    def J(self) -> torch.Tensor | None:
        if callable(self._J):
            self._J = self._J()
        return self._J

    @property
    def R(self) -> torch.Tensor:
        return self.r[..., : 3 * LANE_ROWS].unflatten(-1, (3, LANE_ROWS))

    @property
    def Q(self) -> torch.Tensor:
        return self.r[..., 3 * LANE_ROWS :]

    @property
    def dR(self) -> torch.Tensor | None:
        J = self.J
        return None if J is None else J[:, :, : 3 * LANE_ROWS].unflatten(2, (3, LANE_ROWS))

    @property
    def dQ(self) -> torch.Tensor | None:
        J = self.J
        return None if J is None else J[:, :, 3 * LANE_ROWS :]


def step_terms(states: torch.Tensor, sc: StepConstants, jac: bool = True) -> StepTerms:
    """All decision-independent pieces of the residuals of every step (see :class:`StepTerms`),
    from the states (B, T, 4) and the solve's :class:`StepConstants`. With ``jac`` the state
    derivatives come as a function, evaluated on first use of ``J``."""
    B, T = states.shape[:2]
    p = states[..., :2]
    th, v = states[..., 2], states[..., 3]
    cos, sin = torch.cos(th), torch.sin(th)
    pp = p[:, :, None, None, :]  # (B,T,1,1,2)

    # tracking (Eq. 5): offset to the nearest segment of each lane along its unit left normal
    off, n = _nearest_segment(p, sc)  # (B,T,3), (B,T,3,2)
    # the ego's velocity along each lane: v (cos, sin)(theta) . t_k, t_k = (n_y, -n_x) the lane's unit
    # tangent at the ego (along the ego frame's x axis, the speed terms would hold the ego's current
    # heading and resist turning back to the lane's)
    t_x, t_y = n[..., 1], -n[..., 0]  # (B,T,3)
    along = cos[..., None] * t_x + sin[..., None] * t_y  # (B,T,3): cos(theta - theta_k)
    vx = v[..., None] * along  # (B,T,3)
    ntr = n * sc.w_track  # (B,T,3,2)
    # LV / NV distance terms sqrt(w) / sqrt(dd^2 + eps^2), (B,T,3,2)
    diff = sc.pair_pos - pp  # (B,T,3,2,2)
    dist = torch.sqrt((diff * diff).sum(-1) + 1e-12)
    dd = (dist - sc.half).clamp_min(0.0)
    q = dd * dd + sc.eps2
    inv = torch.rsqrt(q)
    # the plan past the current lane's leader: a linear penalty on the overlap of the signed gap,
    # measured along the lane's tangent t at the ego (see the docstring; the adjacent lanes' LV and
    # NV may be passed or let by from the current lane, so w_dist_eps is 0 for them)
    tan = n.flip(-1)[:, :, :, None, :] * sc.tangent  # (B,T,3,2,2): LV t, NV -t
    overlap = (sc.half - (diff * tan).sum(-1)).clamp_min(0.0)
    Rd = inv * sc.w_dist + overlap * sc.w_dist_eps
    # LV speed hinge min(0, v_LV - v_x) and NV speed hinge max(0, v_NV - v_x), (B,T,3,2)
    dv = (sc.pair_vel - vx[..., None]) * sc.pair_sign  # > 0: the hinge is active, (B,T,3,2)
    hinge = dv.clamp_min(0.0) * sc.w_speed
    # efficiency: towards the common reference speed, and a hinge above the lane's own limit
    eff = (vx - sc.speed_top) * sc.w_eff  # (B,T,3)
    over_limit = vx - sc.speed_limit
    speeding = over_limit.clamp_min(0.0) * sc.w_speeding
    R = torch.cat((off[..., None] * ntr, Rd, hinge, eff[..., None], speeding[..., None]), -1)  # (B,T,3,8)

    # collision hinge to the nearest interacting agent
    N = sc.obs_pos.shape[2]
    if N:
        # no passing *through* a vehicle ahead in the ego's path now: the longitudinal offset stays
        # >= 0, so inside the ellipse the hinge pushes the plan back (or sideways), never through;
        # vehicles in other lanes may be passed, and merged behind or before
        cdiff = torch.maximum(sc.obs_pos - pp[:, :, 0], sc.obs_lo)  # (B,T,N,2)
        z = cdiff * sc.obs_inv_l
        rho2 = torch.where(sc.obs_mask, (z * z).sum(-1), 1e6)
        rho2_min, idx = rho2.min(dim=-1)  # (B,T)
        r_col = torch.gather(sc.obs_w, 1, idx) * (1 - rho2_min).clamp_min(0.0)
    else:
        r_col = sc.one[..., 0] * 0
    # red-light hinge
    # red-light hinge, smoothed over RED_SMOOTH metres (softplus): Gauss-Newton sees the line before
    # the plan crosses it (a sharp hinge is blind until entered, and the speed terms' full steps ran
    # the plan far over the line, were rejected and stalled the solve)
    # the hinge is on the point where the ego would stop braking at RED_DECEL from that state, so a
    # plan cannot reach the line at speed when the horizon ends
    vpos = v.clamp_min(0.0)
    over = (p[..., 0] + vpos * vpos / (2 * RED_DECEL) + sc.red_offset) / RED_SMOOTH
    r_red = RED_SMOOTH * F.softplus(over) * sc.w_red
    # road edges: the ego's sides stay inside the outer edges of the outermost candidate lanes. Not
    # in the paper (lane tracking keeps its plans on the road); without it the collision hinge can
    # push a plan sideways off the road, which the testbed showed at red lights with queues.
    edge_idx = sc.edge_lanes.expand(B, T, 2)
    e = torch.gather(off, 2, edge_idx) * sc.edge_sign + sc.edge_offset  # (B,T,2) > 0: beyond the edge
    r_edge = e.clamp_min(0.0).sum(-1) * sc.sw["road_edge"]
    r = torch.cat((R.flatten(2), torch.stack((r_col, r_red, r_edge), -1)), -1)
    if not jac:
        return StepTerms(r, None)

    def jacobian() -> torch.Tensor:
        """The analytic derivatives of r with respect to the state (x, y, heading, v)."""
        nn_ = ntr[..., :, None] * n[..., None, :]  # d(off n_i w_i)/dp = w_i n_i n^T, (B,T,3,2,2)
        # distance rows: dR/dp = (-sw dd / q^1.5) * (-diff / dist); zero where dd = 0
        gd = (sc.w_dist * dd * inv / q / dist)[..., None] * diff
        gd = gd + ((overlap > 0) * sc.w_dist_eps)[..., None] * tan  # d overlap / dp = t (LV), -t (NV)
        # d vx_k / d(heading, v) = (v (-sin, cos) . t_k, (cos, sin) . t_k); the speed hinges carry
        # -sqrt(w) * that where active
        across = -sin[..., None] * t_x + cos[..., None] * t_y  # (B,T,3)
        dvx = torch.stack((v[..., None] * across, along), -1)[:, :, :, None, :]  # (B,T,3,1,2)
        c_vel = torch.cat(((dv > 0) * sc.w_speed_grad, sc.w_eff_col, ((over_limit > 0) * sc.w_speeding)[..., None]), -1)  # (B,T,3,4)
        J_lane = torch.cat((F.pad(torch.cat((nn_, gd), 3), (0, 2)), F.pad(c_vel[..., None] * dvx, (2, 0))), 3)
        if N:
            g_sel = torch.gather(cdiff * sc.obs_grad, 2, idx[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
            d_col = torch.where((rho2_min < 1)[..., None], g_sel, 0.0)
        else:
            d_col = torch.zeros_like(p)
        sig_red = torch.sigmoid(over) * sc.w_red  # (B,T)
        d_red = torch.stack((sig_red, torch.zeros_like(sig_red), torch.zeros_like(sig_red), sig_red * vpos / RED_DECEL), -1)
        n_edge = torch.gather(n, 2, edge_idx[..., None].expand(-1, -1, -1, 2))  # (B,T,2,2): d off / d p = n
        d_edge = (((e > 0) * sc.edge_sign)[..., None] * n_edge).sum(-2) * sc.sw["road_edge"]
        dQ = torch.cat((F.pad(d_col, (0, 2))[..., None, :], d_red[..., None, :], F.pad(d_edge, (0, 2))[..., None, :]), -2)  # (B,T,3,4)
        return torch.cat((J_lane.flatten(2, 3), dQ), 2)  # (B,T,27,4)

    return StepTerms(r, jacobian)


def assemble_residuals(st: StepTerms, u: torch.Tensor, s: torch.Tensor, sw) -> torch.Tensor:
    """The per-step residual vector (B, T, 31) in the documented layout, from the step terms, the
    controls and the decision roots s = sqrt(b)."""
    R = st.R
    r_lane = (s[..., None] * R[..., LAYOUT_LANE_ROWS]).flatten(2)  # (B,T,18)
    r_nv = (s[:, :, (0, 2), None] * R[:, :, (0, 2)][..., LAYOUT_NV_ROWS]).flatten(2)  # (B,T,4)
    r_comf = u * torch.stack((sw["acceleration"], sw["steering"]))
    s0, s1, s2 = s.unbind(-1)
    r_bin = (sw["binary"] * math.sqrt(2.0)) * torch.stack((s0 * s1, s0 * s2, s1 * s2), -1)
    r_eq = (sw["equality"] * ((s * s).sum(-1) - 1))[..., None]
    return torch.cat((r_lane, r_nv, r_comf, st.Q, r_bin, r_eq), -1)


def local_terms(states: torch.Tensor, u: torch.Tensor, s: torch.Tensor, ctx: PlannerContext, sw, consts, jac: bool = True) -> Local:
    """All residuals of every step, and (``jac=True``) their analytic local derivatives."""
    B, T = states.shape[:2]
    dtype = states.dtype
    st = step_terms(states, step_constants(ctx, sw, consts), jac=jac)
    r = assemble_residuals(st, u, s, sw)
    if not jac:
        return Local(r, None, None, None)
    m = RESIDUALS_PER_STEP
    dev = states.device
    R, dR = st.R, st.dR
    Jx = torch.zeros(B, T, m, 4, dtype=dtype, device=dev)
    L, nv = LANE_RESIDUALS, _NV0
    Jx[:, :, :nv] = (s[..., None, None] * dR[:, :, :, LAYOUT_LANE_ROWS]).flatten(2, 3)
    Jx[:, :, nv:_COMFORT0] = (s[:, :, (0, 2), None, None] * dR[:, :, (0, 2)][:, :, :, LAYOUT_NV_ROWS]).flatten(2, 3)
    Jx[:, :, _HARD0 : _HARD0 + HARD_RESIDUALS] = st.dQ
    Js = torch.zeros(B, T, m, 3, dtype=dtype, device=dev)
    for k in range(3):
        Js[:, :, L * k : L * k + L, k] = R[:, :, k, LAYOUT_LANE_ROWS]
    Js[:, :, nv : nv + 2, 0] = R[:, :, 0, LAYOUT_NV_ROWS]
    Js[:, :, nv + 2 : nv + 4, 2] = R[:, :, 2, LAYOUT_NV_ROWS]
    a = sw["binary"] * math.sqrt(2.0)
    s0, s1, s2 = s.unbind(-1)
    i = _BINARY0
    Js[:, :, i, 0], Js[:, :, i, 1] = a * s1, a * s0
    Js[:, :, i + 1, 0], Js[:, :, i + 1, 2] = a * s2, a * s0
    Js[:, :, i + 2, 1], Js[:, :, i + 2, 2] = a * s2, a * s1
    Js[:, :, _EQUALITY] = 2 * sw["equality"] * s
    Ju = torch.zeros(m, 2, dtype=dtype, device=dev)
    Ju[_COMFORT0, 0] = sw["acceleration"]
    Ju[_COMFORT0 + 1, 1] = sw["steering"]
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
        (B, M) with M = 31 T, step-major: residual ``t * 31 + i`` is entry i of the table in this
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
    """Per-term cost (B,) from residuals (B, M) or (B, T, 31)."""
    r = r.reshape(r.shape[0], -1, RESIDUALS_PER_STEP)
    sq = r * r
    return {name: sq[..., idx].sum((1, 2)) for name, idx in TERM_SLICES.items()}


def objective_terms(u: torch.Tensor, b: torch.Tensor, context: PlannerContext, weights=None) -> dict[str, torch.Tensor]:
    """The per-term breakdown: term name -> cost (B,) (sum of that term's squared residuals)."""
    return cost_terms_from_residuals(objective_residuals(u, b, context, weights))

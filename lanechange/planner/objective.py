"""The integrated decision-making and trajectory-planning objective (paper Sec. IV-A), as residuals.

The cost of a plan is ``sum(r ** 2)`` over the stacked residual vector ``r`` of
:func:`objective_residuals`: every weight multiplies a *squared* residual (``cost = w * e ** 2``,
the Theseus convention), so a residual is ``sqrt(w) * e``. Per time step ``t`` (the state
``x(t+1)`` that control ``u(t)`` leads to, the control ``u(t)`` and the decision ``b(t)``) the
residuals are, in this order (31 per step, ``M = 31 T``), the layout :class:`Objective` derives from
the terms of :mod:`lanechange.planner.terms` (one module per term, each with its residuals, analytic
state Jacobian, weights and constants; ``TERM_SLICES`` and ``RESIDUALS_PER_STEP`` come from it):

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
8 m/s apart. While the light is red v_top is capped by :func:`lanechange.planner.terms.red_light_speed_cap`, the highest
constant speed the ego could hold over the horizon and still stop at ``PlannerGeometry.red_decel`` before the line.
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
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from lanechange.dynamics import DT, rollout

from .compiled import compile_enabled, compiled
from .config import PlannerGeometry
from .context import PlannerContext, PlannerInputError, check_tensor
from .terms import ALL_LANES, DEFAULT_TERMS, Shared, StepGeometry, Term, Weight
from .terms.dipp import DIPP_TERMS


# ---------------------------------------------------------------------- layout
@dataclass(frozen=True)
class Block:
    """A run of consecutive entries of the documented per-step residual vector.

    kind "lane": rows ``rows`` (indices into a lane's internal rows) of each lane in ``lanes``, lane-major,
    each times sqrt(b_k); "state": internal state rows ``rows``; "control" / "decision": the rows of
    term ``term`` (its index among the terms of that kind)."""

    kind: str
    start: int
    size: int
    lanes: tuple[int, ...] = ()
    rows: tuple[int, ...] = ()
    term: int = -1


class Objective:
    """The objective composed of an ordered list of cost terms (:mod:`lanechange.planner.terms`),
    with both residual layouts derived from their declarations.

    Internal layout (what the solver works with, :class:`StepTerms`): per lane k (k-major), the lane
    terms' position rows, then their speed rows, each in term order (``lane_rows`` per lane); then
    the state terms' rows. Documented layout (:func:`objective_residuals`, ``term_slices``): the
    rows of the lane terms that appear on every lane, lane-major; then, per set of fewer lanes (in
    order of first appearance), the rows on those lanes, lane-major; then the control, control-rate,
    state and decision terms' rows in term order (consecutive state terms as one run). The paper's
    objective is :data:`OBJECTIVE`, DIPP's :data:`DIPP_OBJECTIVE` (state, control and control-rate
    terms only: no lane to choose).
    """

    def __init__(self, terms: Iterable[Term]):
        self.terms = tuple(terms)
        by_kind = {k: [t for t in self.terms if t.kind == k] for k in ("lane", "state", "control", "rate", "decision")}
        if sum(len(v) for v in by_kind.values()) != len(self.terms):
            raise ValueError("every term must be a LaneTerm, StateTerm, ControlTerm, ControlRateTerm or DecisionTerm")
        self.lane_terms = tuple(by_kind["lane"])
        self.state_terms = tuple(by_kind["state"])
        self.control_terms = tuple(by_kind["control"])
        self.rate_terms = tuple(by_kind["rate"])
        self.decision_terms = tuple(by_kind["decision"])
        weights: list[Weight] = [w for t in self.terms for w in t.weights]
        names = [w.name for w in weights]
        if len(set(names)) != len(names):
            raise ValueError(f"weight names must be unique over the terms, got {names}")
        self.weights = tuple(weights)
        self.soft_weights = {w.name: w.default for w in weights if w.soft}
        self.hard_weights = {w.name: w.default for w in weights if not w.soft}
        # internal lane rows: position rows, then speed rows
        lane_rows = [r for t in self.lane_terms for r in t.rows]
        internal = [i for i, r in enumerate(lane_rows) if r.depends == "position"] + [
            i for i, r in enumerate(lane_rows) if r.depends == "speed"
        ]
        if len(internal) != len(lane_rows):
            raise ValueError("a lane term's rows must depend on 'position' or 'speed'")
        where = {i: j for j, i in enumerate(internal)}  # declared lane row -> internal index
        self.lane_rows = len(lane_rows)
        self.state_rows = sum(len(t.rows) for t in self.state_terms)
        # documented layout
        blocks, labels, start = [], [], 0
        lane_sets = [ALL_LANES] + [s for s in dict.fromkeys(r.lanes for r in lane_rows) if s != ALL_LANES]
        for lanes in lane_sets:
            chosen = [i for i, r in enumerate(lane_rows) if r.lanes == lanes]
            if not chosen:
                continue
            blocks.append(Block("lane", start, len(lanes) * len(chosen), lanes=lanes, rows=tuple(where[i] for i in chosen)))
            labels += [(lane_rows[i], k) for k in lanes for i in chosen]
            start += blocks[-1].size
        state_start = 0
        for t in self.terms:
            n = len(t.rows)
            if t.kind == "lane":
                continue
            if t.kind == "state":
                rows = tuple(range(state_start, state_start + n))
                state_start += n
                if blocks and blocks[-1].kind == "state" and blocks[-1].start + blocks[-1].size == start:
                    prev = blocks.pop()
                    blocks.append(Block("state", prev.start, prev.size + n, rows=prev.rows + rows))
                else:
                    blocks.append(Block("state", start, n, rows=rows))
            else:
                group = {"control": self.control_terms, "rate": self.rate_terms, "decision": self.decision_terms}[t.kind]
                blocks.append(Block(t.kind, start, n, term=group.index(t)))
            labels += [(r, None) for r in t.rows]
            start += n
        self.blocks = tuple(blocks)
        self.residuals_per_step = start
        self.row_labels = tuple(f"{r.term}.{r.name}" + ("" if k is None else f"[{k}]") for r, k in labels)
        slices: dict[str, list[int]] = {}
        for i, (r, _) in enumerate(labels):
            slices.setdefault(r.term, []).append(i)
        self.term_slices = slices
        self.term_names = tuple(slices)

    def __deepcopy__(self, memo) -> Objective:
        return self  # immutable once built: copies of a PlannerWeights share it

    # ------------------------------------------------------------------ constants
    def constants(self, ctx: PlannerContext, sw: Mapping[str, torch.Tensor], geometry: PlannerGeometry) -> StepConstants:
        """Prepare the :class:`StepConstants` of a solve (differentiable in the weights and the
        predicted futures)."""
        B, T = ctx.batch_size, ctx.horizon
        dtype, dev = ctx.dtype, ctx.x0.device
        sw = {k: v.to(dev) for k, v in sw.items()}
        shared = Shared(B, T, dtype, dev, sw, ctx.lane_mask.to(dtype), ctx.segments)
        seg = shared.segment_constants
        lane_c = tuple(t.constants(ctx, shared, geometry) for t in self.lane_terms)
        state_c = tuple(t.constants(ctx, shared, geometry) for t in self.state_terms)
        control_c = tuple(t.constants(ctx, shared, geometry) for t in self.control_terms)
        rate_c = tuple(t.constants(ctx, shared, geometry) for t in self.rate_terms)
        decision_c = tuple(t.constants(ctx, shared, geometry) for t in self.decision_terms)
        control_diag = torch.diag_embed(self._control_weights2(control_c, dtype, dev).repeat(T))
        w_rate2 = rate_hessian = None
        if rate_c:
            w_rate2 = functools.reduce(torch.add, (w * w for w in rate_c)) / (DT * DT)
            rate_hessian = torch.kron(_difference_gram(T, dtype, dev), torch.diag(w_rate2))
            control_diag = control_diag + rate_hessian
        return StepConstants(
            objective=self,
            sw=sw,
            geometry=geometry,
            seg_mat=seg.seg_mat,
            seg2=seg.seg2,
            seg_table=seg.seg_table,
            seg_base=seg.seg_base,
            one=seg.one,
            lane=lane_c,
            state=state_c,
            control=control_c,
            decision=decision_c,
            w_control2=self._control_weights2(control_c, dtype, dev),
            control_diag=control_diag,
            state_ones=torch.ones(B, T, self.state_rows, dtype=dtype, device=dev),
            rate=rate_c,
            w_rate2=w_rate2,
            rate_hessian=rate_hessian,
        )

    @staticmethod
    def _control_weights2(control_c: tuple[torch.Tensor, ...], dtype: torch.dtype, dev: torch.device) -> torch.Tensor:
        """The sum of the control terms' w^2 (2,), each call a new product (as many autograd nodes)."""
        if not control_c:
            return torch.zeros(2, dtype=dtype, device=dev)
        return functools.reduce(torch.add, (w * w for w in control_c))

    # ------------------------------------------------------------------ residuals
    def step_terms(self, states: torch.Tensor, sc: StepConstants, jac: bool = True) -> StepTerms:
        """All decision-independent residual rows of every step (see :class:`StepTerms`), from the
        states (B, T, 4). With ``jac`` the state derivatives come as a function, evaluated on first
        use of ``J`` (computed with the residuals, in one compiled stage, where
        :func:`lanechange.planner.compiled.compile_enabled`)."""
        if compile_enabled():
            r, J = compiled(_step_rows)(self, states, sc, jac)
            return StepTerms(r, J, self.lane_rows)
        return self._step_terms(states, sc, jac)

    def _step_terms(self, states: torch.Tensor, sc: StepConstants, jac: bool) -> StepTerms:
        """:meth:`step_terms`, eager."""
        g = StepGeometry(states, sc)
        pos: list[torch.Tensor] = []
        spd: list[torch.Tensor] = []
        saved_lane = []
        for term, c in zip(self.lane_terms, sc.lane, strict=True):
            p_rows, s_rows, saved = term.residual(g, c)
            pos += p_rows
            spd += s_rows
            saved_lane.append(saved)
        rows: list[torch.Tensor] = []
        saved_state = []
        for term, c in zip(self.state_terms, sc.state, strict=True):
            q_rows, saved = term.residual(g, c)
            rows += q_rows
            saved_state.append(saved)
        parts = []
        if pos or spd:
            parts.append(torch.cat(pos + spd, -1).flatten(2))  # (B,T,3 * lane_rows), k-major
        if rows:
            parts.append(torch.stack(rows, -1))
        r = torch.cat(parts, -1) if len(parts) > 1 else parts[0]
        if not jac:
            return StepTerms(r, None, self.lane_rows)

        def jacobian() -> torch.Tensor:
            """The analytic derivatives of r with respect to the state (x, y, heading, v)."""
            d_pos: list[torch.Tensor] = []
            d_spd: list[torch.Tensor] = []
            for term, c, saved in zip(self.lane_terms, sc.lane, saved_lane, strict=True):
                a, b = term.jacobian(g, c, saved)
                d_pos += a
                d_spd += b
            lane_parts = []
            if d_pos:
                lane_parts.append(F.pad(torch.cat(d_pos, 3), (0, 2)))
            if d_spd:
                lane_parts.append(F.pad(torch.cat(d_spd, -1)[..., None] * g.speed_derivative(), (2, 0)))
            J_parts = []
            if lane_parts:
                J_parts.append((torch.cat(lane_parts, 3) if len(lane_parts) > 1 else lane_parts[0]).flatten(2, 3))
            d_state = [
                d for term, c, saved in zip(self.state_terms, sc.state, saved_state, strict=True) for d in term.jacobian(g, c, saved)
            ]
            if d_state:
                J_parts.append(torch.stack(d_state, -2))
            return torch.cat(J_parts, 2) if len(J_parts) > 1 else J_parts[0]  # (B,T,3 lane_rows + state_rows,4)

        return StepTerms(r, jacobian, self.lane_rows)

    def assemble_residuals(self, st: StepTerms, u: torch.Tensor, s: torch.Tensor, sc: StepConstants) -> torch.Tensor:
        """The per-step residual vector (B, T, M) in the documented layout, from the step terms, the
        controls and the decision roots s = sqrt(b)."""
        R = st.R
        Q = st.Q
        parts = []
        for blk in self.blocks:
            if blk.kind == "lane":
                if blk.lanes == ALL_LANES:
                    parts.append((s[..., None] * R[..., blk.rows]).flatten(2))
                else:
                    parts.append((s[:, :, blk.lanes, None] * R[:, :, blk.lanes][..., blk.rows]).flatten(2))
            elif blk.kind == "state":
                parts.append(Q if blk.size == self.state_rows else Q[..., blk.rows[0] : blk.rows[-1] + 1])
            elif blk.kind == "control":
                parts.append(u * self.control_terms[blk.term].weight_vector(sc.sw))
            elif blk.kind == "rate":
                parts.append(control_rate(u) * self.rate_terms[blk.term].weight_vector(sc.sw))
            else:
                parts.append(self.decision_terms[blk.term].residual(s, sc.decision[blk.term]))
        return torch.cat(parts, -1)

    def local_terms(self, states: torch.Tensor, u: torch.Tensor, s: torch.Tensor, sc: StepConstants, jac: bool = True) -> Local:
        """All residuals of every step, and (``jac=True``) their analytic local derivatives."""
        B, T = states.shape[:2]
        dtype, dev = states.dtype, states.device
        st = self.step_terms(states, sc, jac=jac)
        r = self.assemble_residuals(st, u, s, sc)
        if not jac:
            return Local(r, None, None, None)
        m = self.residuals_per_step
        R, dR = st.R, st.dR
        Jx = torch.zeros(B, T, m, 4, dtype=dtype, device=dev)
        Js = torch.zeros(B, T, m, 3, dtype=dtype, device=dev)
        Ju = torch.zeros(T, m, T, 2, dtype=dtype, device=dev)
        steps = torch.arange(T, device=dev)
        for blk in self.blocks:
            i, n = blk.start, blk.size
            if blk.kind == "lane":
                L, rows = blk.lanes, blk.rows
                if L == ALL_LANES:
                    Jx[:, :, i : i + n] = (s[..., None, None] * dR[:, :, :, rows]).flatten(2, 3)
                else:
                    Jx[:, :, i : i + n] = (s[:, :, L, None, None] * dR[:, :, L][:, :, :, rows]).flatten(2, 3)
                for j, k in enumerate(L):
                    Js[:, :, i + j * len(rows) : i + (j + 1) * len(rows), k] = R[:, :, k, rows]
            elif blk.kind == "state":
                Jx[:, :, i : i + n] = st.dQ[:, :, blk.rows[0] : blk.rows[-1] + 1]
            elif blk.kind == "control":
                w = sc.control[blk.term]
                Ju[steps, i, steps, 0] = w[0]
                Ju[steps, i + 1, steps, 1] = w[1]
            elif blk.kind == "rate":
                w = sc.rate[blk.term] / DT
                for c in (0, 1):
                    Ju[steps[1:], i + c, steps[1:], c] = w[c]
                    Ju[steps[1:], i + c, steps[:-1], c] = -w[c]
            else:
                Js[:, :, i : i + n] = self.decision_terms[blk.term].jacobian(s, sc.decision[blk.term])
        return Local(r, Jx, Js, Ju)

    def control_cost(self, u: torch.Tensor, sc: StepConstants) -> torch.Tensor:
        """The control and control-rate terms' cost (B,)."""
        cost = (u * u * sc.w_control2).sum((1, 2))
        if sc.w_rate2 is not None:
            du = torch.diff(u, dim=1)
            cost = cost + (du * du * sc.w_rate2).sum((1, 2))
        return cost

    def decision_cost(self, b: torch.Tensor, sc: StepConstants) -> torch.Tensor:
        """The decision terms' cost (B,) as a function of b (0 for an objective without decision terms)."""
        if not self.decision_terms:
            return torch.zeros(b.shape[0], dtype=b.dtype, device=b.device)
        return functools.reduce(torch.add, (t.cost(b, c) for t, c in zip(self.decision_terms, sc.decision, strict=True)))

    # ------------------------------------------------------------------ public pure functions
    def residuals_from_root(self, u: torch.Tensor, s: torch.Tensor, context: PlannerContext, weights=None) -> torch.Tensor:
        """The stacked residuals (B, M) for controls ``u`` (B,T,2) and decision roots ``s = sqrt(b)``."""
        _check_uv(u, s, context, "s")
        sc = self.constants(context, sqrt_weights(weights, context.dtype, self, context.x0.device), geometry_of(weights))
        return self.local_terms(rollout(context.x0, u), u, s, sc, jac=False).r.flatten(1)

    def objective_residuals(self, u: torch.Tensor, b: torch.Tensor, context: PlannerContext, weights=None) -> torch.Tensor:
        """:func:`objective_residuals` of this objective."""
        _check_uv(u, b, context, "b")
        # a safe root: b = 0 (a masked or abandoned lane) gets s = 0 with a zero, not NaN, gradient
        root = torch.where(b > 0, b.clamp_min(1e-12).sqrt(), torch.zeros_like(b))
        return self.residuals_from_root(u, root, context, weights)

    def cost_terms_from_residuals(self, r: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-term cost (B,) from residuals (B, M) or (B, T, M / T)."""
        r = r.reshape(r.shape[0], -1, self.residuals_per_step)
        sq = r * r
        return {name: sq[..., idx].sum((1, 2)) for name, idx in self.term_slices.items()}


def control_rate(u: torch.Tensor) -> torch.Tensor:
    """(u(t) - u(t-1)) / dt (B, T, 2), 0 at t = 0: what a control-rate term's rows weight."""
    return F.pad(torch.diff(u, dim=1), (0, 0, 1, 0)) / DT


@functools.lru_cache(maxsize=16)
def _difference_gram(T: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """D^T D (T, T) of the first difference D ((T - 1) x T): ``|D u|^2 = u^T D^T D u``."""
    with torch.inference_mode(False):
        D = torch.diff(torch.eye(T, dtype=dtype, device=device), dim=0)
        return D.mT @ D


def _step_rows(objective: Objective, states: torch.Tensor, sc: StepConstants, jac: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The residuals r and (``jac``) their state Jacobian J of :meth:`Objective.step_terms`, as tensors."""
    st = objective._step_terms(states, sc, jac)
    return st.r, st.J if jac else None


class StepConstants(NamedTuple):
    """What the residuals and the solver's costs and normal equations read that does not change
    during a solve, prepared once by :meth:`Objective.constants`: the objective, the weights, the
    lane segment geometry (:class:`lanechange.planner.terms.base.SegmentConstants`' fields) and each
    term's constants (by kind, in term order)."""

    objective: Objective
    sw: dict[str, torch.Tensor]  # sqrt of every weight, 0-dim (see sqrt_weights)
    geometry: PlannerGeometry
    seg_mat: torch.Tensor
    seg2: torch.Tensor
    seg_table: torch.Tensor
    seg_base: torch.Tensor
    one: torch.Tensor
    lane: tuple[Any, ...]
    state: tuple[Any, ...]
    control: tuple[torch.Tensor, ...]  # each (2,): w per control
    decision: tuple[Any, ...]
    w_control2: torch.Tensor  # (2,) sum of the control terms' w^2
    control_diag: torch.Tensor  # (2T, 2T) the control and control-rate rows' J_u^T J_u
    state_ones: torch.Tensor  # (B, T, state rows) ones: the weight of the state rows in the normal equations
    rate: tuple[torch.Tensor, ...] = ()  # each (2,): w per control of a control-rate term
    w_rate2: torch.Tensor | None = None  # (2,) sum of the control-rate terms' (w / dt)^2; None: no such term
    rate_hessian: torch.Tensor | None = None  # (2T, 2T) the control-rate rows' J_u^T J_u (in control_diag too)


class StepTerms:
    """The residuals of every step before the decision weighting, and their state derivatives.

    r (B, T, 3 L + H) in the internal layout (:class:`Objective`): per lane k (L rows each, k-major)
    the lane terms' rows *without* the factor sqrt(b_k), then the H state rows; J (B, T, 3 L + H, 4):
    their derivatives with respect to the step's state x(t+1) = (x, y, heading, v), or None. Views:
    R (B, T, 3, L), Q (B, T, H), dR (B, T, 3, L, 4), dQ (B, T, H, 4). The lane cost of step t is
    ``c_k(t) = |R_k(t)|^2``, so the lane part of the objective is exactly
    ``sum_t sum_k b_k(t) c_k(t)`` (linear in b).

    J may be given as a function that computes it: it is then evaluated on first use (a rejected
    solver step never needs it).
    """

    __slots__ = ("r", "_J", "_lane_cost", "_hard_cost", "lane_rows")

    def __init__(self, r: torch.Tensor, J: torch.Tensor | Callable[[], torch.Tensor] | None, lane_rows: int):
        self.r = r
        self._J = J
        self.lane_rows = lane_rows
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
        return self.r[..., : 3 * self.lane_rows].unflatten(-1, (3, self.lane_rows))

    @property
    def Q(self) -> torch.Tensor:
        return self.r[..., 3 * self.lane_rows :]

    @property
    def dR(self) -> torch.Tensor | None:
        J = self.J
        return None if J is None else J[:, :, : 3 * self.lane_rows].unflatten(2, (3, self.lane_rows))

    @property
    def dQ(self) -> torch.Tensor | None:
        J = self.J
        return None if J is None else J[:, :, 3 * self.lane_rows :]


class Local(NamedTuple):
    """Residuals of every step and their analytic derivatives with respect to that step's state
    x(t+1) = (x, y, heading, v) and decision root s(t) = sqrt(b(t)).

    r (B, T, m); Jx (B, T, m, 4); Js (B, T, m, 3); Ju (T, m, T, 2) the derivative of step t's rows with
    respect to u(j), the same for every batch element (only the control and control-rate rows depend on
    u directly: on u(t), and the rate rows also on u(t-1)).
    """

    r: torch.Tensor
    Jx: torch.Tensor | None
    Js: torch.Tensor | None
    Ju: torch.Tensor | None


OBJECTIVE = Objective(DEFAULT_TERMS)
"""The paper's objective (the terms of ``lanechange.planner.terms.DEFAULT_TERMS``)."""
DIPP_OBJECTIVE = Objective(DIPP_TERMS)
"""DIPP's objective (:mod:`lanechange.planner.terms.dipp`): one route, no decision variables."""
OBJECTIVES: dict[str, Objective] = {"difflane": OBJECTIVE, "dipp": DIPP_OBJECTIVE}
"""The objectives by the name a checkpoint records (``planner``)."""
TERM_NAMES = OBJECTIVE.term_names
TERM_SLICES = OBJECTIVE.term_slices
RESIDUALS_PER_STEP = OBJECTIVE.residuals_per_step


# ---------------------------------------------------------------------- weights
class PlannerWeights(nn.Module):
    """The objective's weights: learnable soft terms, fixed hard terms, and the geometry constants.

    Soft weights are stored as logarithms (``log_soft``, an ``nn.Parameter``), so they stay
    positive under any optimiser; hard weights are buffers (fixed, moved with ``.to()``). Every
    weight multiplies a squared residual. Names and defaults are the terms' (``objective.weights``).
    All are configurable: ``PlannerWeights(soft={...}, hard={...}, learnable=False)``; unknown names
    raise ``ValueError``. ``geometry``: the residuals' fixed constants (:class:`PlannerGeometry`).
    """

    def __init__(
        self,
        soft: Mapping[str, float] | None = None,
        hard: Mapping[str, float] | None = None,
        learnable: bool = True,
        geometry: PlannerGeometry | None = None,
        objective: Objective | None = None,
    ):
        super().__init__()
        objective = objective or OBJECTIVE
        soft_v = dict(objective.soft_weights)
        hard_v = dict(objective.hard_weights)
        for given, table, kind in ((soft, soft_v, "soft"), (hard, hard_v, "hard")):
            for k, v in (given or {}).items():
                if k not in table:
                    raise ValueError(f"unknown {kind} weight {k!r}; valid: {sorted(table)}")
                if not v > 0:
                    raise ValueError(f"weight {k!r} must be positive, got {v}")
                table[k] = float(v)
        self.objective = objective
        self.soft_names = tuple(objective.soft_weights)
        self.hard_names = tuple(objective.hard_weights)
        log_soft = torch.tensor([math.log(soft_v[k]) for k in self.soft_names])
        if learnable:
            self.log_soft = nn.Parameter(log_soft)
        else:
            self.register_buffer("log_soft", log_soft)
        self.register_buffer("hard", torch.tensor([hard_v[k] for k in self.hard_names]))
        self.geometry = geometry or PlannerGeometry()

    def soft_values(self) -> torch.Tensor:
        """The soft weights (S,), positive, in ``soft_names`` order (carrying the gradient)."""
        return self.log_soft.exp()

    def values(self) -> dict[str, torch.Tensor]:
        """Every weight by name, as 0-dim tensors (soft ones carry the gradient)."""
        soft = self.soft_values()
        out = {k: soft[i] for i, k in enumerate(self.soft_names)}
        out.update({k: self.hard[i] for i, k in enumerate(self.hard_names)})
        return out

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={float(v):.3g}" for k, v in self.values().items())


def geometry_of(weights) -> PlannerGeometry:
    """The :class:`PlannerGeometry` of a PlannerWeights; the defaults for a mapping or None."""
    return weights.geometry if isinstance(weights, PlannerWeights) else PlannerGeometry()


def objective_of(weights) -> Objective:
    """The objective a PlannerWeights was made for; the paper's for a mapping or None."""
    return weights.objective if isinstance(weights, PlannerWeights) else OBJECTIVE


def sqrt_weights(
    weights, dtype: torch.dtype, objective: Objective | None = None, device: torch.device | None = None
) -> dict[str, torch.Tensor]:
    """sqrt of every weight (what multiplies a residual), from a PlannerWeights or a name->value map,
    as ``dtype`` tensors on ``device`` (None: a PlannerWeights' own device, the CPU for a map).

    A map may give any subset of the objective's weights; the rest take their defaults.
    """
    objective = objective or OBJECTIVE
    if isinstance(weights, PlannerWeights):
        if (weights.soft_names, weights.hard_names) != (tuple(objective.soft_weights), tuple(objective.hard_weights)):
            raise PlannerInputError("weights: a PlannerWeights made for another objective (its weight names differ)")
        soft = weights.soft_values().to(dtype=dtype, device=device).sqrt()
        hard = weights.hard.to(dtype=dtype, device=device).sqrt()
        return dict(zip(weights.soft_names + weights.hard_names, soft.unbind() + hard.unbind(), strict=True))
    if weights is None or isinstance(weights, Mapping):
        vals = {**objective.soft_weights, **objective.hard_weights}
        for k, v in (weights or {}).items():
            if k not in vals:
                raise PlannerInputError(f"weights: unknown weight {k!r}; valid: {sorted(vals)}")
            vals[k] = v
    else:
        raise PlannerInputError(f"weights must be a PlannerWeights or a mapping, got {type(weights).__name__}")
    return {k: torch.as_tensor(v, dtype=dtype, device=device).sqrt() for k, v in vals.items()}


# ---------------------------------------------------------------------- the paper's objective, as functions
def step_constants(
    ctx: PlannerContext, sw: Mapping[str, torch.Tensor], geometry: PlannerGeometry, objective: Objective | None = None
) -> StepConstants:
    """:meth:`Objective.constants` of ``objective`` (default: the paper's)."""
    return (objective or OBJECTIVE).constants(ctx, sw, geometry)


def step_terms(states: torch.Tensor, sc: StepConstants, jac: bool = True) -> StepTerms:
    """:meth:`Objective.step_terms` of the solve's objective."""
    return sc.objective.step_terms(states, sc, jac)


def _check_uv(u, s_or_b, ctx: PlannerContext, name: str):
    if not isinstance(ctx, PlannerContext):
        raise PlannerInputError(f"context must be a PlannerContext, got {type(ctx).__name__}")
    B, T = ctx.batch_size, ctx.horizon
    check_tensor("u", u, (B, T, 2), ctx.dtype)
    check_tensor(name, s_or_b, (B, T, 3), ctx.dtype)


def residuals_from_root(u: torch.Tensor, s: torch.Tensor, context: PlannerContext, weights=None) -> torch.Tensor:
    """The stacked residuals (B, M) for controls ``u`` (B,T,2) and decision roots ``s = sqrt(b)``."""
    return objective_of(weights).residuals_from_root(u, s, context, weights)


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
    return objective_of(weights).objective_residuals(u, b, context, weights)


def cost_terms_from_residuals(r: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-term cost (B,) from residuals (B, M) or (B, T, 31) of the paper's objective."""
    return OBJECTIVE.cost_terms_from_residuals(r)


def objective_terms(u: torch.Tensor, b: torch.Tensor, context: PlannerContext, weights=None) -> dict[str, torch.Tensor]:
    """The per-term breakdown: term name -> cost (B,) (sum of that term's squared residuals)."""
    obj = objective_of(weights)
    return obj.cost_terms_from_residuals(obj.objective_residuals(u, b, context, weights))

"""What a cost term of the planner's objective declares, and what it reads.

A term is one unit of computation of the objective (:class:`lanechange.planner.objective.Objective`
composes an ordered list of them). It declares its residual rows per step (:class:`Row`), its
weights (:class:`Weight`, with the paper's defaults), prepares once per solve the constants it reads
(``constants``), and computes its residuals and their analytic derivatives. Five kinds:

* :class:`LaneTerm`: rows per candidate lane k, weighted by ``sqrt(b_k)`` in the objective; each row
  is a function of the position (derivative with respect to (x, y)) or of the ego's speed along the
  lane, ``v_x`` (derivative with respect to v_x, the chain rule to (heading, v) is shared);
* :class:`StateTerm`: rows of the step's state x(t+1) that no decision weights (hard hinges),
  derivative with respect to the whole state (x, y, heading, v);
* :class:`ControlTerm`: ``w * u(t)`` per control (a diagonal linear function of the controls);
* :class:`ControlRateTerm`: ``w * (u(t) - u(t-1)) / dt`` per control for t >= 1, 0 at t = 0 (the
  rate of change of the controls within the plan);
* :class:`DecisionTerm`: rows of the decision roots ``s = sqrt(b)`` only; the solver also reads
  their cost as a function of b.

The state derivatives are analytic; the tests compare them with autograd.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, NamedTuple

import torch

from ..config import PlannerGeometry
from ..context import PlannerContext

ALL_LANES = (0, 1, 2)


@functools.lru_cache(maxsize=32)
def const_tensor(values: tuple, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A small constant tensor, made once per dtype and device (a normal tensor even when first made
    under the solver's inference mode, so that training may use it too)."""
    with torch.inference_mode(False):
        return torch.tensor(values, dtype=dtype, device=device)


@dataclass(frozen=True)
class Weight:
    """A weight of the objective: it multiplies a squared residual (a residual is ``sqrt(w) * e``)."""

    name: str
    """Unique over the objective: how PlannerWeights and the ``weights`` mappings name it."""
    default: float
    """The paper's value (or the project's, where the paper has none)."""
    soft: bool
    """Soft weights are learnable (PlannerWeights.log_soft); hard ones are fixed buffers."""
    doc: str = ""
    """One line: the paper's symbol or what the weight is for."""


@dataclass(frozen=True)
class Row:
    """One residual row per step (per lane, for a lane term)."""

    term: str
    """The cost term the row's cost is reported under (``TERM_SLICES``, ``cost_terms``)."""
    name: str
    """What the row is, within its term."""
    depends: Literal["position", "speed", "state", "control", "rate", "decision"] = "state"
    """What the row is a function of: lane rows are ``position`` or ``speed`` (v_x) rows."""
    lanes: tuple[int, ...] = ALL_LANES
    """Lane rows: the lanes whose rows appear in the documented residual layout. The term must make its
    rows on the other lanes 0 (through its weights): the solver's costs include every lane's rows."""


@dataclass
class Shared:
    """What the terms' ``constants`` share, prepared once per solve: sizes, dtype, device, the
    sqrt of every weight (0-dim tensors), the lane mask as floats and the lanes' segments."""

    B: int
    T: int
    dtype: torch.dtype
    device: torch.device
    sw: dict[str, torch.Tensor]
    lane_m: torch.Tensor  # (B, 3)
    segments: tuple[torch.Tensor, torch.Tensor]  # (B, 3, S, 2) start points a, directions d

    @functools.cached_property
    def segment_constants(self) -> SegmentConstants:
        """:meth:`SegmentConstants.of` these lanes, computed once per solve."""
        return SegmentConstants.of(self)


class SegmentConstants(NamedTuple):
    """The lanes' segments, prepared for :func:`nearest_segment`. S segments per lane."""

    seg_mat: torch.Tensor  # (B, 3, 2 * 3 * S): (p_x, p_y, 1) @ seg_mat = (p . d - a . d | |a|^2 - 2 p . a) per segment
    seg2: torch.Tensor  # (B, 1, 3, S) squared segment lengths (clamped)
    seg_table: torch.Tensor  # (B, 3 * S, 4): a_x, a_y and the unit left normal n of every segment
    seg_base: torch.Tensor  # (3,) index of each lane's first segment in seg_table
    one: torch.Tensor  # (B, T, 1) ones

    @staticmethod
    def of(shared: Shared) -> SegmentConstants:
        """From the lanes' segments (start a, direction d, straight runs merged)."""
        B, T, dev = shared.B, shared.T, shared.device
        a, d = shared.segments  # (B,3,S,2)
        S = a.shape[2]
        seg2 = (d * d).sum(-1).clamp_min(1e-9)
        n = torch.stack((-d[..., 1], d[..., 0]), -1)
        n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(1e-9)
        proj_coef = torch.cat((d, -(a * d).sum(-1, keepdim=True)), -1)  # (B,3,S,3)
        dist_coef = torch.cat((-2 * a, (a * a).sum(-1, keepdim=True)), -1)
        return SegmentConstants(
            seg_mat=torch.stack((proj_coef, dist_coef), 1).reshape(B, 2 * 3 * S, 3).transpose(1, 2),
            seg2=seg2[:, None],
            seg_table=torch.cat((a, n), -1).reshape(B, 3 * S, 4),
            seg_base=torch.arange(3, device=dev) * S,
            one=torch.ones(B, T, 1, dtype=shared.dtype, device=dev),
        )


def nearest_segment(p: torch.Tensor, sc) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed lateral offset d (B,T,3) of points p (B,T,2) to each lane and the unit left normal
    n (B,T,3,2) of the nearest segment (the segment choice is piecewise constant); ``sc`` has the
    fields of :class:`SegmentConstants`."""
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


class StepGeometry:
    """The step states and the pieces every term reads: positions, heading, speed, the offset to
    each lane and its normal, and the ego's speed along each lane. B batch, T horizon.

    p (B, T, 2), th, v, cos, sin (B, T); off (B, T, 3) the signed offset to each lane's nearest
    segment along its unit left normal n (B, T, 3, 2); t_x, t_y (B, T, 3) the lane's unit tangent
    at the ego; along (B, T, 3) = cos(theta - theta_k); vx (B, T, 3) = v along.
    """

    __slots__ = ("states", "p", "th", "v", "cos", "sin", "pp", "off", "n", "t_x", "t_y", "along", "vx")

    def __init__(self, states: torch.Tensor, sc):
        """From the states (B, T, 4) and the solve's constants (the fields of :class:`SegmentConstants`)."""
        self.states = states
        self.p = states[..., :2]
        off, n = nearest_segment(self.p, sc)
        self.th, self.v = states[..., 2], states[..., 3]
        self.cos, self.sin = torch.cos(self.th), torch.sin(self.th)
        self.pp = self.p[:, :, None, None, :]  # (B,T,1,1,2)
        self.off, self.n = off, n
        # v (cos, sin)(theta) . t_k, t_k = (n_y, -n_x) the lane's unit tangent at the ego (along the ego
        # frame's x axis, the speed terms would hold the ego's current heading)
        self.t_x, self.t_y = n[..., 1], -n[..., 0]
        self.along = self.cos[..., None] * self.t_x + self.sin[..., None] * self.t_y
        self.vx = self.v[..., None] * self.along

    def speed_derivative(self) -> torch.Tensor:
        """d v_x / d(heading, v) = (v (-sin, cos) . t_k, (cos, sin) . t_k): (B, T, 3, 1, 2)."""
        across = -self.sin[..., None] * self.t_x + self.cos[..., None] * self.t_y
        return torch.stack((self.v[..., None] * across, self.along), -1)[:, :, :, None, :]


class Term:
    """Base of the four kinds; a subclass sets ``rows`` and ``weights`` and implements the methods of its kind."""

    kind: ClassVar[str]
    rows: ClassVar[tuple[Row, ...]]
    weights: ClassVar[tuple[Weight, ...]]

    def constants(self, ctx: PlannerContext, shared: Shared, geometry: PlannerGeometry) -> Any:
        """What the term reads that does not change during a solve (differentiable in the weights
        and the predicted futures)."""
        raise NotImplementedError


class LaneTerm(Term):
    """Rows per lane, before the sqrt(b_k) weighting; lane k is slot k of axis 2."""

    kind = "lane"

    def residual(self, g: StepGeometry, c) -> tuple[list[torch.Tensor], list[torch.Tensor], Any]:
        """(position rows, speed rows, saved): lists of (B, T, 3, k) tensors, each list in the order
        of the term's rows of that dependency, and what ``jacobian`` reuses."""
        raise NotImplementedError

    def jacobian(self, g: StepGeometry, c, saved) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """(d position rows / d(x, y): (B, T, 3, k, 2) tensors, d speed rows / d v_x: (B, T, 3, k))."""
        raise NotImplementedError


class StateTerm(Term):
    """Rows of the step state that no decision weights."""

    kind = "state"

    def residual(self, g: StepGeometry, c) -> tuple[list[torch.Tensor], Any]:
        """(rows: one (B, T) tensor per row, saved)."""
        raise NotImplementedError

    def jacobian(self, g: StepGeometry, c, saved) -> list[torch.Tensor]:
        """d row / d(x, y, heading, v): one (B, T, 4) tensor per row."""
        raise NotImplementedError


class ControlTerm(Term):
    """Rows ``w * u(t)``, w (2,) per control (acceleration, steering) from the weights alone."""

    kind = "control"

    def weight_vector(self, sw: dict[str, torch.Tensor]) -> torch.Tensor:
        """w (2,) from the sqrt of the weights (the documented residuals build it again from ``sw``)."""
        raise NotImplementedError

    def constants(self, ctx, shared, geometry) -> torch.Tensor:
        return self.weight_vector(shared.sw)


class ControlRateTerm(Term):
    """Rows ``w * (u(t) - u(t-1)) / dt`` (0 at t = 0), w (2,) per control from the weights alone."""

    kind = "rate"

    def weight_vector(self, sw: dict[str, torch.Tensor]) -> torch.Tensor:
        """w (2,) from the sqrt of the weights (without the 1 / dt)."""
        raise NotImplementedError

    def constants(self, ctx, shared, geometry) -> torch.Tensor:
        return self.weight_vector(shared.sw)


class DecisionTerm(Term):
    """Rows of the decision roots s = sqrt(b) (B, T, 3)."""

    kind = "decision"

    def residual(self, s: torch.Tensor, c) -> torch.Tensor:
        """(B, T, k)."""
        raise NotImplementedError

    def jacobian(self, s: torch.Tensor, c) -> torch.Tensor:
        """d rows / d s: (B, T, k, 3)."""
        raise NotImplementedError

    def cost(self, b: torch.Tensor, c) -> torch.Tensor:
        """The term's cost (B,) as a function of b = s^2 (what the solver evaluates)."""
        raise NotImplementedError

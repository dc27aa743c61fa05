"""DIPP's planner objective (Huang et al., "Differentiable Integrated Motion Prediction and Planning
with Learnable Cost Function for Autonomous Driving"): its nine cost terms, one route and no
decision variables, composed in DIPP's order (``DIPP_TERMS``).

========================  ======================================================================
DIPP cost term            residual per step t (the state x(t+1), the controls u(t))
========================  ======================================================================
speed                     sqrt(w) (v - v_limit): the route's speed limit
acceleration, steering    sqrt(w) a, sqrt(w) delta
jerk, steering_change     sqrt(w) (a(t) - a(t-1)) / dt, the same for delta (0 at t = 0)
lane_xy                   sqrt(w) d n: the position's offset to the route's centreline, odd steps
lane_theta                sqrt(w) (theta - theta_route), odd steps
red_light                 sqrt(w) max(0, x - (x_stop - 3 m)) while the route's light is red
safety                    sqrt(w) max(0, s_eps - |p - p_j|) at DIPP's ten key frames, j the nearest
                          vehicle ahead along the route and laterally within l_eps of the ego
========================  ======================================================================

The route is the scene's only candidate lane (slot 1: :func:`lanechange.scene.only_lane` puts the
route there); the planner has no lane to choose. DIPP learns the first seven weights and fixes the
last two at 10; its initial weights (a softmax of a random layer, about 1/7 each, times its scale
(1, 1, 1, 1, 1, 10, 100)) are the defaults here. Where this differs from DIPP's code, and why:
docs/baselines.md.
"""

from __future__ import annotations

from ..base import Term
from .comfort import DIPPComfort, DIPPControlRates
from .red_light import DIPPRedLight
from .route import RouteTracking
from .safety import KEY_FRAMES, DIPPSafety
from .speed import RouteSpeed

DIPP_TERMS: tuple[Term, ...] = (
    RouteSpeed(),
    DIPPComfort(),
    DIPPControlRates(),
    RouteTracking(),
    DIPPRedLight(),
    DIPPSafety(),
)

__all__ = ["DIPP_TERMS", "KEY_FRAMES", "DIPPComfort", "DIPPControlRates", "DIPPRedLight", "DIPPSafety", "RouteSpeed", "RouteTracking"]

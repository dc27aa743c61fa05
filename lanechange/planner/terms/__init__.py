"""The cost terms of the planner's objective, one module each, and their order (``DEFAULT_TERMS``).

The order fixes the residual layouts (:class:`lanechange.planner.objective.Objective` derives
them): adding a term is its module plus its entry here. :mod:`.base` says what a term declares.
"""

from .base import ALL_LANES, ControlRateTerm, ControlTerm, DecisionTerm, LaneTerm, Row, Shared, StateTerm, StepGeometry, Term, Weight
from .binary import Binary
from .collision import Collision
from .comfort import Comfort
from .efficiency import Efficiency, efficiency_reference, red_light_speed_cap
from .equality import Equality
from .red_light import RedLight
from .road_edge import RoadEdge
from .tracking import Tracking
from .vehicles import VehicleSafety

DEFAULT_TERMS: tuple[Term, ...] = (
    Tracking(),
    VehicleSafety(),
    Efficiency(),
    Comfort(),
    Collision(),
    RedLight(),
    RoadEdge(),
    Binary(),
    Equality(),
)

__all__ = [
    "ALL_LANES",
    "DEFAULT_TERMS",
    "Binary",
    "Collision",
    "Comfort",
    "ControlRateTerm",
    "ControlTerm",
    "DecisionTerm",
    "Efficiency",
    "Equality",
    "LaneTerm",
    "RedLight",
    "RoadEdge",
    "Row",
    "Shared",
    "StateTerm",
    "StepGeometry",
    "Term",
    "Tracking",
    "VehicleSafety",
    "Weight",
    "efficiency_reference",
    "red_light_speed_cap",
]

"""lanechange: end-to-end planning with lane decisions inside a differentiable optimizer."""

__version__ = "0.1.0"

"""Predictor sizes: :class:`PredictorConfig` and the named presets in :data:`CONFIGS`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from lanechange.scene import FUTURE_STEPS


@dataclass(frozen=True)
class PredictorConfig:
    """Hyper-parameters of :class:`~lanechange.model.Predictor`.

    ``K`` joint futures over ``T`` steps; ``layers`` agent-to-agent self-attention layers and
    ``map_layers`` agent-to-map cross-attention layers of width ``d_model``. The scales normalise
    the inputs inside the model (metres, m/s, vehicle metres); the control bounds shape the tanh
    squashing of the ego's initial controls. ``decision_lane_end``: the decision head also reads
    whether the ego's lane ends ahead, and how far (:func:`lanechange.model.decoders.lane_end_features`).
    """

    d_model: int = 64
    heads: int = 4
    layers: int = 2
    map_layers: int = 1
    K: int = 3
    T: int = FUTURE_STEPS
    dropout: float = 0.1
    ff_mult: int = 2
    pos_scale: float = 50.0
    speed_scale: float = 30.0
    size_scale: float = 5.0
    acc_min: float = -6.0
    acc_max: float = 4.0
    steer_max: float = 0.5
    decision_lane_end: bool = False

    def __post_init__(self) -> None:
        if self.d_model % self.heads:
            raise ValueError(f"PredictorConfig: d_model={self.d_model} must be divisible by heads={self.heads}")
        if self.K < 1 or self.T < 1 or self.layers < 1 or self.map_layers < 1:
            raise ValueError(f"PredictorConfig: K, T, layers and map_layers must be >= 1, got {self}")
        if not (self.acc_min < 0 < self.acc_max and self.steer_max > 0):
            raise ValueError("PredictorConfig: need acc_min < 0 < acc_max and steer_max > 0")

    def to_dict(self) -> dict[str, Any]:
        """Plain values (for checkpoints)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PredictorConfig:
        """The inverse of :meth:`to_dict`; unknown keys raise a ValueError naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - names
        if unknown:
            raise ValueError(f"PredictorConfig: unknown fields {sorted(unknown)}")
        return cls(**values)

    def differences(self, other: PredictorConfig) -> list[str]:
        """Human-readable ``name: mine != other`` lines, empty when the configs match."""
        mine, theirs = self.to_dict(), other.to_dict()
        return [f"{k}: {mine[k]!r} != {theirs[k]!r}" for k in mine if mine[k] != theirs[k]]


CONFIGS: dict[str, PredictorConfig] = {
    "tiny": PredictorConfig(d_model=32, heads=2, layers=1, map_layers=1, dropout=0.0),
    "small": PredictorConfig(d_model=64, heads=4, layers=2, map_layers=1, dropout=0.1),
    "paper": PredictorConfig(d_model=256, heads=8, layers=2, map_layers=1, dropout=0.1, ff_mult=4),
}


def get_config(config: PredictorConfig | str) -> PredictorConfig:
    """A config by value or by preset name (a ValueError lists the names)."""
    if isinstance(config, PredictorConfig):
        return config
    if config not in CONFIGS:
        raise ValueError(f"unknown predictor config {config!r}; choose one of {sorted(CONFIGS)}")
    return CONFIGS[config]

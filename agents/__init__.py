"""Every policy behind one protocol (agents.base.Agent), by name."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from agents.base import Agent, PlanInfo, normalize_continuous
from agents.idm import IDMAgent


def _difflane(**variant) -> Callable[..., Agent]:
    def build(checkpoint: str | Path | None = None) -> Agent:
        from agents.difflane import DiffLaneAgent

        return DiffLaneAgent(checkpoint, **variant)

    return build


AGENTS: dict[str, Callable[..., Agent]] = {
    "idm": lambda checkpoint=None: IDMAgent(),
    "difflane": _difflane(),
}
LEARNED = {"difflane"}  # agents that load a checkpoint (models/ by default, or --checkpoint)


class UnknownAgentError(ValueError):
    pass


def make_agent(name: str, checkpoint: str | Path | None = None) -> Agent:
    """Build an agent by name; an unknown name gives an error listing the valid ones. ``checkpoint``
    overrides a learned agent's default model file."""
    if name not in AGENTS:
        raise UnknownAgentError(f"unknown agent '{name}'; valid: {', '.join(AGENTS)}")
    return AGENTS[name](checkpoint=checkpoint)


__all__ = ["AGENTS", "LEARNED", "Agent", "PlanInfo", "make_agent", "normalize_continuous", "UnknownAgentError"]

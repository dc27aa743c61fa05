"""Every policy behind one protocol (agents.base.Agent), by name."""

from __future__ import annotations

from collections.abc import Callable

from agents.base import Agent, PlanInfo, normalize_continuous
from agents.idm import IDMAgent

AGENTS: dict[str, Callable[[], Agent]] = {
    "idm": IDMAgent,
}


class UnknownAgentError(ValueError):
    pass


def make_agent(name: str, **kwargs) -> Agent:
    """Build an agent by name; an unknown name gives an error listing the valid ones."""
    if name not in AGENTS:
        raise UnknownAgentError(f"unknown agent '{name}'; valid: {', '.join(AGENTS)}")
    return AGENTS[name](**kwargs)


__all__ = ["AGENTS", "Agent", "PlanInfo", "make_agent", "normalize_continuous", "UnknownAgentError"]

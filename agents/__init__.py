"""Every policy behind one protocol (agents.base.Agent), by name."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from agents.base import Agent, PlanInfo, normalize_continuous
from agents.idm import IDMAgent
from lanechange.errors import UnknownAgentError


def _difflane(**variant) -> Callable[..., Agent]:
    def build(checkpoint: str | Path | None = None) -> Agent:
        from agents.difflane import DiffLaneAgent

        return DiffLaneAgent(checkpoint, **variant)

    return build


def _il(checkpoint: str | Path | None = None) -> Agent:
    from agents.imitation import ILAgent

    return ILAgent(checkpoint)


def _il_opt(checkpoint: str | Path | None = None) -> Agent:
    from agents.difflane import DiffLaneAgent
    from agents.imitation import il_checkpoint

    return DiffLaneAgent(il_checkpoint(checkpoint), name="il-opt")


AGENTS: dict[str, Callable[..., Agent]] = {
    "idm": lambda checkpoint=None: IDMAgent(),
    "difflane": _difflane(),
    # the paper's settings: one solve from the predicted decision (Algorithm 1), beta 0.5; difflane
    # solves from every lane's start with beta 1 (agents/difflane.py says why)
    "difflane-single-start": _difflane(starts="predicted", beta=None, name="difflane-single-start"),
    "difflane-no-decision-init": _difflane(decision_init=False, name="difflane-no-decision-init"),
    "difflane-no-action-init": _difflane(action_init=False, name="difflane-no-action-init"),
    "difflane-fixed-weights": _difflane(fixed_weights=True, name="difflane-fixed-weights"),
    "difflane-cv-prediction": _difflane(cv_prediction=True, name="difflane-cv-prediction"),
    "dipp": _difflane(reference_lane=True, name="dipp"),
    "difflane-wbi1-weq1000": _difflane(constraint_weights={"binary": 1.0, "equality": 1000.0}, name="difflane-wbi1-weq1000"),
    "difflane-wbi10-weq100": _difflane(constraint_weights={"binary": 10.0, "equality": 100.0}, name="difflane-wbi10-weq100"),
    # not in the paper: pure pursuit of the planned path instead of the first control
    "difflane-track": _difflane(execute="track", name="difflane-track"),
    "il": _il,
    "il-opt": _il_opt,
    "ppo": lambda checkpoint=None: __import__("agents.ppo", fromlist=["PPOAgent"]).PPOAgent(checkpoint),  # lazy: SB3 loads on use
}
# agents that load a checkpoint (models/ by default, or --checkpoint); all but idm
LEARNED = {name for name in AGENTS if name != "idm"}




def make_agent(name: str, checkpoint: str | Path | None = None) -> Agent:
    """Build an agent by name; an unknown name gives an error listing the valid ones. ``checkpoint``
    overrides a learned agent's default model file."""
    if name not in AGENTS:
        raise UnknownAgentError(f"unknown agent '{name}'; valid: {', '.join(AGENTS)}")
    return AGENTS[name](checkpoint=checkpoint)


__all__ = ["AGENTS", "LEARNED", "Agent", "PlanInfo", "make_agent", "normalize_continuous", "UnknownAgentError"]

"""Every policy behind one protocol (agents.base.Agent), by name."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents import external
from agents.base import Agent, PlanInfo, normalize_continuous
from agents.external import AgentSpecError
from agents.idm import IDMAgent
from lanechange.errors import UnknownAgentError

if TYPE_CHECKING:
    import torch

    Device = str | torch.device


def _difflane(teacher: bool = False, **variant) -> Callable[..., Agent]:
    """A DiffLaneAgent variant; ``teacher``: its default model is the one whose decision head learned the teacher's labels."""

    def build(checkpoint: str | Path | None = None, device: Device = "cpu") -> Agent:
        from agents.difflane import TEACHER_CHECKPOINT, DiffLaneAgent

        return DiffLaneAgent(checkpoint or (TEACHER_CHECKPOINT if teacher else None), device=device, **variant)

    return build


def _oracle(checkpoint: str | Path | None = None, device: Device = "cpu") -> Agent:
    from agents.difflane_oracle import OracleFuturesAgent

    return OracleFuturesAgent(checkpoint, device=device)


def _il(checkpoint: str | Path | None = None, device: Device = "cpu") -> Agent:
    from agents.imitation import ILAgent

    return ILAgent(checkpoint, device=device)


def _il_opt(checkpoint: str | Path | None = None, device: Device = "cpu") -> Agent:
    from agents.difflane import DiffLaneAgent
    from agents.imitation import il_checkpoint

    return DiffLaneAgent(il_checkpoint(checkpoint), name="il-opt", device=device)


def _dipp(checkpoint: str | Path | None = None, device: Device = "cpu") -> Agent:
    from agents.dipp import DIPPAgent

    return DIPPAgent(checkpoint, device=device)


def _reference_lane(checkpoint: str | Path | None = None, device: Device = "cpu") -> Agent:
    from agents.dipp import ReferenceLaneAgent

    return ReferenceLaneAgent(checkpoint, device=device)


# the paper's ablations: variant suffix -> the DiffLaneAgent arguments it changes
ABLATIONS: dict[str, dict[str, Any]] = {
    "no-decision-init": {"decision_init": False},
    "no-action-init": {"action_init": False},
    "fixed-weights": {"fixed_weights": True},
    "cv-prediction": {"cv_prediction": True},
}

# the collision margin's time headway of the -headway variants (PlannerGeometry.headway_s; not in the
# paper; why this value: docs/experiments.md)
HEADWAY_S = 0.25

# the policy steps between two solves of the -replan-1s variants (DiffLaneSettings.replan_every): 1 s at 10 Hz
REPLAN_STEPS = 10

# the variants of models/difflane-small-teacher.pt (the shipped model, its decision head retrained on
# the privileged teacher's lane labels): name -> the DiffLaneAgent arguments it changes
TEACHER_VARIANTS: dict[str, dict[str, Any]] = {
    "difflane-teacher": {},
    "difflane-teacher-no-decision-init": {"decision_init": False},
    "difflane-teacher-single-start": {"starts": "predicted"},
    "difflane-teacher-single-start-no-decision-init": {"starts": "predicted", "decision_init": False},
    # the single start that holds a lane change under way as its next start (DiffLaneSettings.hold)
    "difflane-teacher-single-start-hold": {"starts": "predicted", "hold": True},
    "difflane-teacher-single-start-hold-no-decision-init": {"starts": "predicted", "hold": True, "decision_init": False},
    # ... with a collision margin that grows with the ego's speed (HEADWAY_S)
    "difflane-teacher-single-start-hold-headway": {"starts": "predicted", "hold": True, "headway_s": HEADWAY_S},
    "difflane-teacher-single-start-hold-headway-no-decision-init": {
        "starts": "predicted",
        "hold": True,
        "headway_s": HEADWAY_S,
        "decision_init": False,
    },
}

AGENTS: dict[str, Callable[..., Agent]] = {
    "idm": lambda checkpoint=None: IDMAgent(),
    "difflane": _difflane(),
    # the paper's settings: one solve from the predicted decision (Algorithm 1), beta 0.5; difflane
    # solves from every lane's start with beta 1 (agents/difflane.py says why)
    "difflane-single-start": _difflane(starts="predicted", beta=None, name="difflane-single-start"),
    **{f"difflane-{ablation}": _difflane(**change, name=f"difflane-{ablation}") for ablation, change in ABLATIONS.items()},
    # the ablations in the paper's own setting: each from difflane-single-start
    **{
        f"difflane-single-start-{ablation}": _difflane(starts="predicted", beta=None, **change, name=f"difflane-single-start-{ablation}")
        for ablation, change in ABLATIONS.items()
    },
    # the model whose decision head learned the teacher's labels: one start per lane, and one start
    # from the predicted decision with difflane's beta 1; each also from lane keeping
    **{name: _difflane(teacher=True, name=name, **change) for name, change in TEACHER_VARIANTS.items()},
    "dipp": _dipp,  # DIPP's objective and its own model, along the expert's lane
    "difflane-reference-lane": _reference_lane,  # difflane's model and objective along the expert's lane
    "difflane-wbi1-weq1000": _difflane(constraint_weights={"binary": 1.0, "equality": 1000.0}, name="difflane-wbi1-weq1000"),
    "difflane-wbi10-weq100": _difflane(constraint_weights={"binary": 10.0, "equality": 100.0}, name="difflane-wbi10-weq100"),
    # not in the paper: pure pursuit of the planned path instead of the first control
    "difflane-track": _difflane(execute="track", name="difflane-track"),
    # not in the paper: the collision margin grows with the ego's speed (HEADWAY_S)
    "difflane-headway": _difflane(headway_s=HEADWAY_S, name="difflane-headway"),
    # not in the paper (its future work): collision, red light and road edge as hard constraints (augmented
    # Lagrangian); a step whose constrained solve does not converge executes the penalty hinges' plan, the
    # unconverged plan or braking along the lane, whichever is predicted to conflict latest (fallback_plans)
    "difflane-al": _difflane(constraints="augmented-lagrangian", fallback="checked", name="difflane-al"),
    # not in the paper: a lane start stops once another has converged at a lower cost (faster, not exact)
    "difflane-stop-beaten": _difflane(stop_beaten_starts=True, name="difflane-stop-beaten"),
    # not in the paper: a solve every REPLAN_STEPS policy steps (1 s), its planned controls executed in
    # between, with the predictions and with constant velocity (how much re-planning hides prediction errors)
    "difflane-replan-1s": _difflane(replan_every=REPLAN_STEPS, name="difflane-replan-1s"),
    "difflane-cv-prediction-replan-1s": _difflane(replan_every=REPLAN_STEPS, cv_prediction=True, name="difflane-cv-prediction-replan-1s"),
    # not in the paper: the neighbours' true futures (a copy of the env run ahead) in place of the
    # predictions, an upper bound for what prediction can give the planner
    "difflane-oracle-prediction": _oracle,
    "il": _il,
    "il-opt": _il_opt,
    "ppo": lambda checkpoint=None: __import__("agents.ppo", fromlist=["PPOAgent"]).PPOAgent(checkpoint),  # lazy: SB3 loads on use
}
# agents that load a checkpoint (models/ by default, or --checkpoint); all but idm
LEARNED = {name for name in AGENTS if name != "idm"}
# agents whose predictor (and solver) run on a chosen device: the learned ones but ppo
ON_DEVICE = LEARNED - {"ppo"}


def make_agent(name: str, checkpoint: str | Path | None = None, device: Device = "cpu") -> Agent:
    """Build an agent by name; an unknown name gives an error listing the valid ones. ``checkpoint``
    overrides a learned agent's default model file. ``device``: where the agents of ``ON_DEVICE``
    (difflane and its variants, dipp, il, il-opt) run their predictor and solver (their ``device``
    attribute); idm, ppo and third-party agents run where they do, on the CPU for the built-in ones.
    A name that is not built in is a third-party spec (``module:Class[{JSON kwargs}]`` or a
    ``lanechange.agents`` entry point, see agents.external); it loads what it needs from its own
    keyword arguments, not ``checkpoint``."""
    if name in ON_DEVICE:
        return AGENTS[name](checkpoint=checkpoint, device=device)
    if name in AGENTS:
        return AGENTS[name](checkpoint=checkpoint)
    return external.build(name, builtin=AGENTS)


def check_agent_name(name: str) -> None:
    """Refuse, in one line, a name that is neither built in nor a third-party spec that resolves
    (its module imported, its attribute found); nothing is built."""
    if name not in AGENTS:
        external.resolve(name, builtin=AGENTS)


def agent_source(name: str) -> dict[str, Any]:
    """Where an agent comes from, for a run's provenance: built in, or the third-party spec's module,
    attribute, file and sha256 (and entry point and distribution) with its keyword arguments."""
    if name in AGENTS:
        return {"source": "built-in"}
    return {"spec": name, **external.resolve(name, builtin=AGENTS).source}


split_agent_list = external.split_agent_list

__all__ = [
    "AGENTS",
    "LEARNED",
    "ON_DEVICE",
    "Agent",
    "AgentSpecError",
    "PlanInfo",
    "UnknownAgentError",
    "agent_source",
    "check_agent_name",
    "make_agent",
    "normalize_continuous",
    "split_agent_list",
]

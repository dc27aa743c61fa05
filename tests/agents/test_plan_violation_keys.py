"""difflane's per-episode shares of plans with a violation, and the difflane-al variant."""

from __future__ import annotations

import pytest
from repo import ROOT

from agents.difflane import DiffLaneAgent, SolveRecord
from lanechange.metrics import AGGREGATE_KEYS, CORE_KEYS, OPTIMIZER_KEYS

SHIPPED = ROOT / "models" / "difflane-small.pt"
PLAN_KEYS = (
    "plan_collision_rate",
    "plan_collision_from_behind_rate",
    "plan_collision_not_from_behind_rate",
    "plan_red_light_rate",
    "plan_red_light_out_of_reach_rate",
    "plan_road_edge_rate",
)


def test_episode_metrics_count_the_plans_with_each_violation():
    agent = DiffLaneAgent(SHIPPED)
    agent.solves = [
        SolveRecord(1, 0, 0, True, True, False, plan_collision=True, plan_collision_from_behind=True),
        SolveRecord(1, 0, 0, True, True, False, plan_collision=True, plan_road_edge=True),
        SolveRecord(1, 0, 0, True, True, False),
        SolveRecord(1, 0, 0, True, True, False, plan_red_light=True),
        SolveRecord(1, 0, 0, True, True, False, plan_red_light=True, plan_red_light_out_of_reach=True),
    ]
    m = agent.episode_metrics()
    assert (m["plan_collision_rate"], m["plan_red_light_rate"], m["plan_road_edge_rate"]) == (0.4, 0.4, 0.2)
    assert m["plan_red_light_out_of_reach_rate"] == 0.2
    assert m["plan_collision_from_behind_rate"] == 0.2
    assert m["plan_collision_not_from_behind_rate"] == 0.2  # the overlap of the second plan, not from behind


def test_the_keys_are_optimizer_keys_not_core_keys():
    for key in PLAN_KEYS:
        assert key in AGGREGATE_KEYS and key in OPTIMIZER_KEYS and key not in CORE_KEYS


def test_difflane_al_solves_with_hard_constraints():
    from agents import AGENTS, make_agent

    assert "difflane-al" in AGENTS
    agent = make_agent("difflane-al", checkpoint=SHIPPED)
    assert agent.name == "difflane-al"
    assert agent.settings.solver().constraints == "augmented-lagrangian"
    assert agent.settings.record()["solver"]["constraints"] == "augmented-lagrangian"
    assert agent.settings.fallback == "checked"  # the penalty plan, the unconverged one or braking: the latest to conflict
    assert make_agent("difflane", checkpoint=SHIPPED).settings.solver().constraints == "penalty"


def test_an_unknown_constraints_mode_is_refused_when_the_agent_is_built():
    from lanechange.planner import PlannerInputError

    with pytest.raises(PlannerInputError, match="constraints"):
        DiffLaneAgent(SHIPPED, constraints="hard")

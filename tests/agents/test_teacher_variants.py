"""The registered variants of the model whose decision head learned the teacher's labels: each loads
that model (the shipped predictor's trunk and cost weights, another decision head) and solves as named."""

import dataclasses

import torch
from model_checks import assert_only_the_decision_head_differs

from agents import HEADWAY_S, TEACHER_VARIANTS, make_agent


def _state(agent) -> dict:
    return {"model": agent.model.state_dict(), "weights": agent.weights.state_dict()}


def test_each_teacher_variant_loads_the_teacher_model_and_solves_as_its_name_says():
    shipped = make_agent("difflane")
    for name, change in TEACHER_VARIANTS.items():
        agent = make_agent(name)
        assert agent.name == name
        assert agent.starts == change.get("starts", "lanes") and agent.beta == 1.0 and agent.iterations == shipped.iterations
        assert agent.decision_init == change.get("decision_init", True)
        assert agent.settings.hold == change.get("hold", False)
        assert agent.settings.headway_s == change.get("headway_s", 0.0) == agent.weights.geometry.headway_s
        assert_only_the_decision_head_differs(_state(shipped), _state(agent))


def test_the_headway_variant_is_difflane_with_the_chosen_margin_and_nothing_else():
    shipped, agent = make_agent("difflane"), make_agent("difflane-headway")
    assert agent.name == "difflane-headway" and agent.settings.headway_s == HEADWAY_S == agent.weights.geometry.headway_s > 0
    assert dataclasses.replace(agent.settings, headway_s=0.0) == shipped.settings
    assert dataclasses.replace(agent.weights.geometry, headway_s=0.0) == shipped.weights.geometry
    assert all(torch.equal(a, b) for a, b in zip(_state(shipped)["model"].values(), _state(agent)["model"].values(), strict=True))

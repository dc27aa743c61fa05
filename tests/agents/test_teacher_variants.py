"""The registered variants of the model whose decision head learned the teacher's labels: each loads
that model (the shipped predictor's trunk and cost weights, another decision head) and solves as named."""

from model_checks import assert_only_the_decision_head_differs

from agents import TEACHER_VARIANTS, make_agent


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
        assert_only_the_decision_head_differs(_state(shipped), _state(agent))

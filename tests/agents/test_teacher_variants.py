"""The registered variants of the model whose decision head learned the teacher's labels: each loads
that model (the shipped predictor's trunk and cost weights, another decision head) and solves as named."""

import torch

from agents import TEACHER_VARIANTS, make_agent


def test_each_teacher_variant_loads_the_teacher_model_and_solves_as_its_name_says():
    shipped = make_agent("difflane")
    for name, change in TEACHER_VARIANTS.items():
        agent = make_agent(name)
        assert agent.name == name
        assert agent.starts == change.get("starts", "lanes") and agent.beta == 1.0 and agent.iterations == shipped.iterations
        assert agent.decision_init == change.get("decision_init", True)
        ours, theirs = agent.model.state_dict(), shipped.model.state_dict()
        heads = [k for k in ours if k.startswith("decision_decoder.")]
        assert heads and any(not torch.equal(ours[k], theirs[k]) for k in heads)
        assert all(torch.equal(v, theirs[k]) for k, v in ours.items() if k not in heads)
        assert all(torch.equal(v, shipped.weights.state_dict()[k]) for k, v in agent.weights.state_dict().items())

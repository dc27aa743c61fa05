"""difflane's ``headway_s``: the collision margin of its planner grows with the ego's speed; a bad value
is refused when the agent is built."""

from __future__ import annotations

import math

import pytest

from agents.difflane import DiffLaneAgent


def test_the_headway_reaches_the_planners_geometry_and_the_default_keeps_the_papers_margin():
    assert DiffLaneAgent().weights.geometry.headway_s == 0.0
    agent = DiffLaneAgent(headway_s=0.5)
    assert agent.weights.geometry.headway_s == 0.5
    assert agent.settings.record()["headway_s"] == 0.5  # what run.json records


@pytest.mark.parametrize("bad", [-0.1, math.inf, math.nan, "0.5"])
def test_a_headway_that_is_not_a_finite_number_of_seconds_is_refused(bad):
    with pytest.raises(ValueError, match="headway_s must be a finite number of seconds >= 0"):
        DiffLaneAgent(headway_s=bad)

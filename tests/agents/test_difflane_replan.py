"""difflane's ``replan_every``: a solve every N policy steps, the plan's next controls executed one per
step in between; a bad value, or one with the tracking execution, is refused when the agent is built."""

from __future__ import annotations

import pytest
from repo import ROOT

import agents.difflane as difflane
from lanechange.harness import make_agent_env, run_episode

SHIPPED = str(ROOT / "models" / "difflane-small.pt")


def test_between_solves_the_agent_executes_the_last_plans_controls_in_order(monkeypatch):
    executed, plans = [], []
    real_normalize = difflane.normalize_continuous

    def recording(env, acceleration, steering):
        executed.append((acceleration, -steering))  # back into the planner's sign
        return real_normalize(env, acceleration, steering)

    monkeypatch.setattr(difflane, "normalize_continuous", recording)
    spec = 'agents.difflane:DiffLaneAgent{"replan_every": 3}'
    agent, env = make_agent_env(spec, "slow-leader", {"duration": 0.7}, checkpoint=SHIPPED)
    real_plan = agent.plan_requests

    def plan_requests(scene):
        out = yield from real_plan(scene)
        plans.append(out[0].controls[0].tolist())
        return out

    agent.plan_requests = plan_requests
    try:
        record, _ = run_episode(agent, env, seed=7)
    finally:
        env.close()
    assert record["steps"] == 7 and len(executed) == 7
    assert len(plans) == len(agent.solves) == 3  # solves at steps 0, 3 and 6
    for step, control in enumerate(executed):
        solve, k = divmod(step, 3)
        assert control == tuple(plans[solve][k])


def test_the_default_solves_at_every_step():
    assert difflane.DEFAULT_SETTINGS.replan_every == 1
    agent = difflane.DiffLaneAgent(checkpoint=SHIPPED)
    assert agent.settings.record()["replan_every"] == 1


@pytest.mark.parametrize("bad", [0, -1, 2.5, "3", True])
def test_a_replan_interval_that_is_not_a_whole_number_of_steps_is_refused(bad):
    with pytest.raises(ValueError, match="replan_every must be a whole number of policy steps >= 1"):
        difflane.DiffLaneAgent(checkpoint=SHIPPED, replan_every=bad)


def test_replanning_less_often_with_the_tracking_execution_is_refused():
    with pytest.raises(ValueError, match="needs execute='first-control'"):
        difflane.DiffLaneAgent(checkpoint=SHIPPED, replan_every=5, execute="track")


def test_the_registered_replan_variants_solve_once_a_second_with_and_without_the_predictions():
    from agents import REPLAN_STEPS, make_agent

    assert REPLAN_STEPS == 10  # 1 s at the env's 10 Hz policy
    learned, cv = make_agent("difflane-replan-1s", checkpoint=SHIPPED), make_agent("difflane-cv-prediction-replan-1s", checkpoint=SHIPPED)
    assert (learned.name, cv.name) == ("difflane-replan-1s", "difflane-cv-prediction-replan-1s")
    assert learned.settings.replan_every == cv.settings.replan_every == REPLAN_STEPS
    assert not learned.cv_prediction and cv.cv_prediction
    assert learned.settings.starts == "lanes" and learned.settings.beta == difflane.DEFAULT_SETTINGS.beta

"""difflane plans within its env's action ranges: the executed first control is the planned one, never
clipped by the action's mapping, and the episode records plan_bound_violation_rate."""

from __future__ import annotations

import pytest
import torch
from repo import ROOT

import agents.difflane as difflane
from lanechange.harness import make_agent_env, run_episode
from lanechange.metrics import AGGREGATE_KEYS, OPTIMIZER_KEYS
from lanechange.planner import ControlBounds

SHIPPED = ROOT / "models" / "difflane-small.pt"


def _recording_plans(agent) -> list[torch.Tensor]:
    """The list that every plan's controls are appended to from now on."""
    plans, real_plan = [], agent.plan_requests

    def plan_requests(scene):
        out = yield from real_plan(scene)
        plans.append(out[0].controls.clone())
        return out

    agent.plan_requests = plan_requests
    return plans


def _episode(monkeypatch, agent_name: str, config: dict, seed: int, checkpoint=SHIPPED):
    """A short episode; every (acceleration, steering) the agent hands to normalize_continuous, with the
    env's ranges, and every solve's planned controls."""
    seen = []
    real = difflane.normalize_continuous

    def recording(env, acceleration, steering):
        cfg = env.unwrapped.config
        seen.append((acceleration, steering, tuple(cfg["acceleration_range"]), tuple(cfg["steering_range"])))
        return real(env, acceleration, steering)

    monkeypatch.setattr(difflane, "normalize_continuous", recording)
    agent, env = make_agent_env(agent_name, "slow-leader", {"duration": 0.5, **config}, checkpoint=checkpoint and str(checkpoint))
    plans = _recording_plans(agent)
    try:
        record, _ = run_episode(agent, env, seed=seed)
    finally:
        env.close()
    return agent, record, seen, plans


@pytest.mark.parametrize("config", [{}, {"acceleration_range": [-3.0, 1.0], "steering_range": [-0.3, 0.3]}])
def test_executed_control_is_the_planned_one_inside_the_envs_ranges(monkeypatch, config):
    agent, record, seen, plans = _episode(monkeypatch, "difflane", config, seed=7)
    (a_lo, a_hi), (s_lo, s_hi) = seen[0][2], seen[0][3]
    assert agent.bounds == ControlBounds(acceleration=(a_lo, a_hi), steering=(-s_hi, -s_lo))
    assert len(seen) == len(plans) == record["steps"] == 5
    for (a, steer, _, _), u in zip(seen, plans, strict=True):
        # what the agent executes is the plan's first control (steering mirrored into highway-env's sign) ...
        assert (a, -steer) == tuple(u[0, 0].tolist())
        # ... and it lies within the env's range, so normalize_continuous does not clip it
        assert a_lo - 1e-6 <= a <= a_hi + 1e-6 and s_lo - 1e-6 <= steer <= s_hi + 1e-6
    assert record["plan_bound_violation_rate"] == 0.0 and record["solver_failures"] == 0
    if config:  # the narrower range binds in this episode
        assert max(abs(u[0, :, 0]).max().item() for u in plans) == pytest.approx(3.0)


def test_plan_bound_violation_rate_counts_the_solves_outside_the_bounds():
    agent = difflane.DiffLaneAgent(SHIPPED)
    record = difflane.SolveRecord(lane=1, alpha_init=0, alpha=0, converged=True, compliant=True, failed=False, proposed=0)
    agent.solves = [record, record, difflane.SolveRecord(**{**record.__dict__, "within_bounds": False}), record]
    assert agent.episode_metrics()["plan_bound_violation_rate"] == 0.25
    assert "plan_bound_violation_rate" in AGGREGATE_KEYS and "plan_bound_violation_rate" in OPTIMIZER_KEYS


@pytest.mark.parametrize(
    "name, checkpoint, low, top, binds",
    # each range binds in this episode (slow-leader 7): il-opt and difflane along the reference lane
    # plan above 0.2 m/s^2, dipp brakes harder than 0.5 m/s^2 behind the slow leader
    [("dipp", None, -0.5, 4.0, -0.5), ("difflane-reference-lane", SHIPPED, -2.0, 0.2, 0.2), ("il-opt", None, -2.0, 0.2, 0.2)],
)
def test_dipp_and_il_opt_plan_within_their_envs_ranges_too(monkeypatch, name, checkpoint, low, top, binds):
    _, record, seen, plans = _episode(monkeypatch, name, {"acceleration_range": [low, top]}, seed=7, checkpoint=checkpoint)
    assert record["plan_bound_violation_rate"] == 0.0
    assert all(low - 1e-6 <= a <= top + 1e-6 for a, *_ in seen)
    assert all(bool(((u[..., 0] >= low - 1e-6) & (u[..., 0] <= top + 1e-6)).all()) for u in plans)
    planned = torch.cat(plans)[..., 0]
    assert (planned.max() if binds == top else planned.min()).item() == pytest.approx(binds)


def test_the_steering_in_effect_bounds_the_first_planned_one_in_closed_loop():
    # the ego steers 0.4 rad to the right (highway-env's sign) when the agent plans: the plan's first
    # steering unwinds it by at most the rate bound, and the agent's own bounds stay the env's
    agent, env = make_agent_env("difflane", "slow-leader", checkpoint=str(SHIPPED))
    try:
        obs, _ = env.reset(seed=7)
        agent.reset(env)
        env.unwrapped.vehicle.action = {"acceleration": 0.0, "steering": 0.4}
        plans = _recording_plans(agent)
        agent.act(env, obs)
    finally:
        env.close()
    assert plans[0][0, 0, 1].item() == pytest.approx(-0.3, abs=1e-5)  # as far from -0.4 as the rate allows
    assert agent.bounds.steering_now is None and agent.solves[-1].within_bounds

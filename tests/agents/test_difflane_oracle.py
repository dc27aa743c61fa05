"""The privileged futures of ``difflane-oracle-prediction``: a copy of the env run ahead gives exactly
where the env's own vehicles then go, leaves the env as it was, and is what the agent's planner reads."""

from __future__ import annotations

import numpy as np
import torch
from repo import ROOT

from agents import make_agent
from agents.difflane_oracle import OracleFuturesAgent
from envs.scene_extraction import ego_frame, scene_from_env, to_right_handed
from envs.simulated_futures import simulated_futures
from lanechange.harness import make_agent_env, run_episode

SHIPPED = str(ROOT / "models" / "difflane-small.pt")


def _vehicle_state(v) -> tuple:
    return (v.position[0], v.position[1], v.heading, v.velocity[0], v.velocity[1])


def test_the_copy_run_ahead_gives_where_the_envs_vehicles_go_and_leaves_the_env_alone():
    agent, env = make_agent_env("difflane-oracle-prediction", "cut-in", checkpoint=SHIPPED)
    try:
        env.reset(seed=3)
        for _ in range(5):
            env.step(np.zeros(2, dtype=np.float32))
        _, vehicles = scene_from_env(env, return_vehicles=True)
        actions = [np.array([0.6 if t < 10 else -0.2, 0.05], dtype=np.float32) for t in range(20)]
        before = [_vehicle_state(v) for v in env.unwrapped.road.vehicles]
        frame = ego_frame(env)
        futures = simulated_futures(env, vehicles, actions)
        assert [_vehicle_state(v) for v in env.unwrapped.road.vehicles] == before  # the env did not move
        assert futures.shape == (len(vehicles), 20, 3)
        seen = []
        for action in actions:  # the env itself, the same actions: the same futures
            env.step(action)
            seen.append([_vehicle_state(v) for v in vehicles])
        true = frame.states_to_ego(to_right_handed(np.array(seen).transpose(1, 0, 2)))[..., :3]
        assert np.array_equal(futures, true)
        assert np.abs(futures[..., 0] - futures[:, :1, 0]).max() > 10.0  # they moved
    finally:
        env.close()


def test_the_agents_planner_reads_the_simulated_futures_of_its_neighbours(monkeypatch):
    agent, env = make_agent_env("difflane-oracle-prediction", "slow-leader", {"duration": 0.3}, checkpoint=SHIPPED)
    assert isinstance(agent, OracleFuturesAgent) and agent.name == "difflane-oracle-prediction"
    read, made = [], []
    real_request, real_futures = agent.solve_request, simulated_futures

    def solve_request(scene, preds, u0, d0):
        read.append(preds.clone())
        return real_request(scene, preds, u0, d0)

    def futures(env, vehicles, actions):
        out = real_futures(env, vehicles, actions)
        made.append((out, len(actions)))
        return out

    agent.solve_request = solve_request
    monkeypatch.setattr("envs.simulated_futures.simulated_futures", futures)
    try:
        record, _ = run_episode(agent, env, seed=1)
    finally:
        env.close()
    assert record["steps"] == 3 and len(read) == len(made) == 3
    for preds, (out, steps) in zip(read, made, strict=True):
        assert steps == preds.shape[2] == 50
        assert torch.equal(preds[0, : len(out)], torch.as_tensor(out, dtype=preds.dtype))


def test_open_loop_it_reads_the_recorded_futures_where_they_are_valid():
    from lanechange.scene import FUTURE_STEPS, constant_velocity_prediction, make_straight_scene

    scene = make_straight_scene(20.0, neighbors=[(30.0, 0.0, 15.0), (-20.0, 4.0, 25.0)])
    true = torch.zeros(1, scene.neighbor_history.shape[1], FUTURE_STEPS, 5)
    true[0, 0, :, 0] = torch.linspace(31.0, 60.0, FUTURE_STEPS)
    mask = torch.zeros(1, scene.neighbor_history.shape[1], FUTURE_STEPS, dtype=torch.bool)
    mask[0, 0] = True  # only the first neighbour's future is recorded
    scene = scene.replace(
        ego_future=torch.zeros(1, FUTURE_STEPS, 5),
        ego_future_mask=torch.ones(1, FUTURE_STEPS, dtype=torch.bool),
        neighbor_future=true,
        neighbor_future_mask=mask,
    )
    agent = make_agent("difflane-oracle-prediction", checkpoint=SHIPPED)
    agent.reset(None)
    preds, _, _ = agent.predict(scene)
    assert torch.equal(preds[0, 0], true[0, 0, :, :3])
    assert torch.equal(preds[0, 1], constant_velocity_prediction(scene)[0, 1])

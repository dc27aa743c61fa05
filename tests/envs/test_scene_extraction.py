import numpy as np
import pytest
import torch

from agents import make_agent
from envs import make_env
from envs.scene_extraction import ego_frame, scene_from_env
from lanechange.scene import HISTORY_STEPS, MAX_NEIGHBORS


def _env(**config):
    env = make_env("dense", {"traffic_density": 0.0, **config})
    env.reset(seed=0)
    return env


def test_ego_at_origin_heading_zero_and_left_lane_at_positive_y():
    env = _env(ego_lane=1)
    scene = scene_from_env(env)
    assert torch.allclose(scene.ego_history[0, -1, :3], torch.zeros(3), atol=1e-5)
    assert scene.lane_mask.tolist() == [[True, True, True]]
    left, current, right = scene.lanes[0, :, 10, 1].tolist()
    assert left == pytest.approx(4.0) and current == pytest.approx(0.0) and right == pytest.approx(-4.0)
    assert torch.all(scene.lanes[0, :, 1:, 0] > scene.lanes[0, :, :-1, 0])  # polylines run forward
    assert scene.lane_speed_limit[0].tolist() == [30.0, 26.0, 22.0]


def test_missing_lane_is_masked_at_the_road_edge():
    left_edge = scene_from_env(_env(ego_lane=0))
    assert left_edge.lane_mask.tolist() == [[False, True, True]]
    assert torch.all(left_edge.lanes[0, 0] == 0) and left_edge.lane_speed_limit[0, 0] == 0
    right_edge = scene_from_env(_env(ego_lane=2))
    assert right_edge.lane_mask.tolist() == [[True, True, False]]


def test_neighbours_are_ordered_by_distance_masked_and_on_the_correct_side():
    env = _env(ego_lane=1)
    env.add_traffic(0, 30.0, 0.8)  # ahead, left lane (world y = 0, i.e. left of the ego)
    env.add_traffic(2, -15.0, 0.8)  # behind, right lane
    env.record_history()
    scene = scene_from_env(env)
    now = scene.neighbor_history[0, :, -1]
    mask = scene.neighbor_mask[0]
    assert mask.tolist() == [True, True] + [False] * (MAX_NEIGHBORS - 2)
    assert now[0, 0] == pytest.approx(-15.0, abs=1e-4) and now[0, 1] == pytest.approx(-4.0)
    assert now[1, 0] == pytest.approx(30.0, abs=1e-4) and now[1, 1] == pytest.approx(4.0)
    assert torch.all(scene.neighbor_history[0, 2:] == 0)


def test_history_matches_what_the_simulator_did():
    env = _env(ego_lane=1)
    agent = make_agent("idm")
    xs = [env.vehicle.position[0]]
    for _ in range(HISTORY_STEPS + 5):
        env.step(agent.act(env, None))
        xs.append(env.vehicle.position[0])
    scene = scene_from_env(env)
    expected = np.array(xs[-HISTORY_STEPS:]) - xs[-1]
    assert np.allclose(scene.ego_history[0, :, 0].numpy(), expected, atol=1e-3)
    assert scene.ego_history_mask.all()
    assert scene.ego_history[0, -1, 3] == pytest.approx(env.vehicle.speed, abs=1e-4)


def test_vehicle_that_appears_mid_episode_has_a_masked_past():
    env = _env(ego_lane=1)
    agent = make_agent("idm")
    for _ in range(3):
        env.step(agent.act(env, None))
    env.spawn_slow_vehicle_ahead(distance=30.0)
    env.step(agent.act(env, None))
    scene = scene_from_env(env)
    assert scene.neighbor_history_mask[0, 0].sum() == 2  # spawn step + one step


def test_stop_line_and_signal_state():
    env = make_env("signal", {"signal": {"position": 80.0, "red": 5.0, "green": 50.0, "offset": 0.0}, "traffic_density": 0.0})
    env.reset(seed=0)
    scene = scene_from_env(env)
    assert scene.stop_line_mask.item() and scene.signal_red.item()
    assert not scene.stop_line_lane_only.item()  # a signal's line holds every lane
    assert scene.stop_line[0, 0] == pytest.approx(80.0, abs=1e-3) and scene.stop_line[0, 1] == pytest.approx(0.0, abs=1e-4)
    assert not scene_from_env(_env()).stop_line_mask.item()


def test_ego_frame_maps_scene_points_back_to_the_world():
    env = _env(ego_lane=2)
    frame = ego_frame(env)
    world = frame.to_world(np.array([[10.0, 4.0]]))  # 10 m ahead, one lane to the left
    assert np.allclose(world, [[env.vehicle.position[0] + 10.0, env.vehicle.position[1] - 4.0]])

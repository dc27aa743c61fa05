import numpy as np
import pytest
import torch

from lanechange import dynamics
from lanechange.scene import (
    Scene,
    SceneError,
    anchor_predictions,
    constant_velocity_prediction,
    ego_to_world,
    make_straight_scene,
    world_to_ego,
)


def test_rollout_matches_stepwise_eq2_and_inverts():
    torch.manual_seed(0)
    x0 = torch.tensor([[0.0, 0.0, 0.1, 15.0], [5.0, -2.0, -0.2, 3.0]], dtype=torch.float64)
    u = torch.stack((torch.randn(2, 30) * 2, torch.randn(2, 30) * 0.05), dim=-1).double()
    states = dynamics.rollout(x0, u)
    s = x0
    for t in range(30):
        s = dynamics.step(s, u[:, t])
        assert torch.allclose(s, states[:, t], atol=1e-9)
    recovered = dynamics.controls_from_states(torch.cat((x0[:, None], states), dim=1))
    assert torch.allclose(recovered, u, atol=1e-6)


def test_rollout_is_differentiable_and_turns_left_for_positive_steering():
    x0 = torch.tensor([[0.0, 0.0, 0.0, 10.0]])
    u = torch.zeros(1, 20, 2)
    u[..., 1] = 0.05
    u.requires_grad_(True)
    states = dynamics.rollout(x0, u)
    assert states[0, -1, 1] > 0  # y left: positive steering turns left in the ego frame
    states[0, -1, 1].backward()
    assert u.grad is not None and torch.all(u.grad[0, :-2, 1] > 0)


def test_scene_validation_names_the_bad_tensor():
    scene = make_straight_scene()
    with pytest.raises(SceneError, match="lane_mask"):
        scene.replace(lane_mask=scene.lane_mask.float()).validate()
    with pytest.raises(SceneError, match="neighbor_history "):
        scene.replace(neighbor_history=scene.neighbor_history[:, :, :5]).validate()
    with pytest.raises(SceneError, match="ego_size.*NaN"):
        scene.replace(ego_size=torch.full((1, 2), float("nan"))).validate()
    with pytest.raises(SceneError, match="current lane"):
        scene.replace(lane_mask=torch.tensor([[True, False, True]])).validate()
    with pytest.raises(SceneError, match="stop_line_lane_only must be bool"):
        scene.replace(stop_line_lane_only=torch.ones(1)).validate()
    with pytest.raises(SceneError, match="stop_line_lane_only has shape"):
        scene.replace(stop_line_lane_only=torch.ones(1, 3, dtype=torch.bool)).validate()


def test_a_stop_line_holds_the_whole_road_unless_the_scene_says_it_holds_one_lane():
    assert make_straight_scene(stop_line_x=20.0, signal_red=True).lane_only_stop_line.tolist() == [False]
    lane_end = make_straight_scene(stop_line_x=20.0, signal_red=True, stop_line_lane_only=True)
    assert lane_end.lane_only_stop_line.tolist() == [True]
    assert Scene.from_numpy(lane_end.to_numpy()).lane_only_stop_line.tolist() == [True]
    with pytest.raises(SceneError, match="stop_line_lane_only set in some, not in others"):
        Scene.stack([lane_end, make_straight_scene()])


def test_scene_stack_index_and_numpy_round_trip():
    a = make_straight_scene(ego_speed=10.0, neighbors=[(20.0, 0.0, 5.0)])
    b = make_straight_scene(ego_speed=20.0, lanes_available=(False, True, True))
    both = Scene.stack([a, b])
    assert both.batch_size == 2
    assert both[1].lane_mask.tolist() == [[False, True, True]]
    again = Scene.from_numpy(both.to_numpy())
    assert torch.equal(again.ego_history, both.ego_history)
    assert torch.allclose(both.ego_state[:, 3], torch.tensor([10.0, 20.0]))


def test_constant_velocity_prediction_moves_neighbours_along_their_velocity():
    scene = make_straight_scene(neighbors=[(20.0, 4.0, 10.0)])
    pred = constant_velocity_prediction(scene)
    assert pred.shape == (1, 10, 50, 3)
    assert torch.allclose(pred[0, 0, -1, :2], torch.tensor([70.0, 4.0]), atol=1e-4)


def test_frame_transforms_invert_each_other():
    pts = np.random.default_rng(0).normal(size=(7, 2)) * 10
    origin, heading = np.array([3.0, -1.0]), 0.7
    assert np.allclose(ego_to_world(world_to_ego(pts, origin, heading), origin, heading), pts)
    ahead = world_to_ego(origin + 5 * np.array([np.cos(heading), np.sin(heading)]), origin, heading)
    assert np.allclose(ahead, [5.0, 0.0])


def test_anchor_predictions_removes_the_first_step_jump_and_keeps_the_shape():
    scene = make_straight_scene(20.0, neighbors=[(60.0, 0.0, 10.0), (-20.0, 4.0, 25.0)])
    cv = constant_velocity_prediction(scene)
    assert torch.allclose(anchor_predictions(scene, cv), cv, atol=1e-5)  # already anchored
    # a prediction 3 m behind where the vehicle can be after 0.1 s, with a bend later on
    bent = cv.clone()
    bent[..., 20:, 1] += torch.linspace(0.0, 2.0, 30)
    off = bent.clone()
    off[..., :2] += torch.tensor([-3.0, 0.5])
    anchored = anchor_predictions(scene, off)
    assert torch.allclose(anchored, bent, atol=1e-5)
    # the planner reads the first velocity from (first point - now) / dt: back to the true 10 m/s
    now_x = scene.neighbor_history[0, 0, -1, 0]
    assert abs(float((anchored[0, 0, 0, 0] - now_x) / dynamics.DT) - 10.0) < 1e-3
    assert float((off[0, 0, 0, 0] - now_x) / dynamics.DT) < -15.0

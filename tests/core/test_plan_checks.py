"""Plan-level violation checks (lanechange.plan_checks)."""

from __future__ import annotations

import math

import torch

from lanechange.plan_checks import box_corners, boxes_overlap, overlap_details, plan_violations, planned_overlaps
from lanechange.scene import constant_velocity_prediction, make_straight_scene

T = 50


def straight_plan(x_end: float, y: float = 0.0, heading: float = 0.0) -> torch.Tensor:
    """(1, T, 4): from x = 0.2 to x_end at constant y and heading."""
    x = torch.linspace(0.2, x_end, T)
    return torch.stack((x, torch.full((T,), y), torch.full((T,), heading), torch.zeros(T)), -1)[None]


def flags(scene, plan, pred=None) -> dict[str, bool]:
    pred = constant_velocity_prediction(scene) if pred is None else pred
    return {k: bool(v[0]) for k, v in plan_violations(scene, plan, pred).items()}


def test_box_corners_and_overlap():
    a = box_corners(torch.tensor([0.0, 0.0, 0.0]), torch.tensor([4.0, 2.0]))
    assert torch.allclose(a, torch.tensor([[2.0, 1.0], [2.0, -1.0], [-2.0, -1.0], [-2.0, 1.0]]))
    size = torch.tensor([4.0, 2.0])
    assert boxes_overlap(a, box_corners(torch.tensor([3.9, 0.0, 0.0]), size))
    assert not boxes_overlap(a, box_corners(torch.tensor([4.1, 0.0, 0.0]), size))
    assert not boxes_overlap(a, box_corners(torch.tensor([4.0, 0.0, 0.0]), size))  # touching is not overlapping
    # a 2 x 2 box turned by 45 degrees at 3.2 m: its corner reaches 3.2 - sqrt(2) = 1.79 < 2 (overlap); 1.6 m to
    # the side its nearest edge passes the corner (2, 1) at y 1.39 (no overlap, though the axis-aligned boxes would)
    square = torch.tensor([2.0, 2.0])
    assert boxes_overlap(a, box_corners(torch.tensor([3.2, 0.0, math.pi / 4]), square))
    assert not boxes_overlap(a, box_corners(torch.tensor([3.2, 1.6, math.pi / 4]), square))
    assert not boxes_overlap(a, box_corners(torch.tensor([3.5, 0.0, math.pi / 4]), square))


def test_a_plan_into_a_stopped_vehicle_is_flagged_and_one_behind_it_is_not():
    scene = make_straight_scene(10.0, neighbors=[(20.0, 0.0, 0.0)])  # 5 m long: its rear at 17.5 m
    assert flags(scene, straight_plan(15.1))["collision"]  # the ego's front at 17.6 m
    assert not flags(scene, straight_plan(14.9))["collision"]
    assert not flags(scene, straight_plan(30.0, y=4.0))["collision"]  # passing it in the next lane


def test_only_valid_neighbours_count():
    scene = make_straight_scene(10.0, neighbors=[(20.0, 0.0, 0.0)])
    scene.neighbor_mask[0, 0] = False
    assert not flags(scene, straight_plan(30.0))["collision"]


def test_a_red_line_crossing_is_flagged():
    red = make_straight_scene(10.0, stop_line_x=30.0, signal_red=True)
    assert flags(red, straight_plan(27.6))["red_light"]  # the front bumper at 30.1 m
    assert not flags(red, straight_plan(27.4))["red_light"]
    assert not flags(make_straight_scene(10.0, stop_line_x=30.0, signal_red=False), straight_plan(40.0))["red_light"]
    # a line already under the front bumper is not a planned crossing
    assert not flags(make_straight_scene(10.0, stop_line_x=1.0, signal_red=True), straight_plan(20.0))["red_light"]


def test_a_red_line_crossing_is_out_of_reach_where_no_braking_within_the_bound_stops_before_it():
    # at 20 m/s a stop needs 400 / (2 a) m: 33.3 m at 6 m/s^2, 50 m at 4 m/s^2; the front bumper is at 2.5 m
    for stop_x, braking, out in [(30.0, 6.0, True), (40.0, 6.0, False), (40.0, 4.0, True), (60.0, 4.0, False)]:
        scene = make_straight_scene(20.0, stop_line_x=stop_x, signal_red=True)
        pred = constant_velocity_prediction(scene)
        got = {k: bool(v[0]) for k, v in plan_violations(scene, straight_plan(stop_x + 10), pred, max_braking=braking).items()}
        assert got["red_light"] and got["red_light_out_of_reach"] is out, (stop_x, braking)
    # only a crossing counts: a plan that stops short of an unreachable line is no violation at all
    scene = make_straight_scene(20.0, stop_line_x=30.0, signal_red=True)
    assert not any(flags(scene, straight_plan(20.0)).values())


def test_a_road_edge_exit_is_flagged_at_the_corners():
    # lanes: current (centre y 0) and right (y -4), 4 m wide: the edges at y 2 and y -6
    scene = make_straight_scene(20.0, lanes_available=(False, True, True))
    assert not flags(scene, straight_plan(30.0, y=0.9))["road_edge"]
    assert flags(scene, straight_plan(30.0, y=1.1))["road_edge"]  # the left side at 2.1 m
    assert not flags(scene, straight_plan(30.0, y=-4.9))["road_edge"]
    assert flags(scene, straight_plan(30.0, y=-5.1))["road_edge"]
    # at y = 0.5 the sides are inside, but heading 0.3 rad puts a front corner at 0.5 + 2.5 sin 0.3 + cos 0.3 > 2
    assert flags(scene, straight_plan(30.0, y=0.5, heading=0.3))["road_edge"]
    assert not flags(scene, straight_plan(30.0, y=0.5))["road_edge"]


def test_a_batch_is_checked_per_plan():
    from lanechange.scene import Scene

    scenes = Scene.stack([make_straight_scene(10.0, neighbors=[(20.0, 0.0, 0.0)])] * 2)
    plans = torch.cat((straight_plan(20.0), straight_plan(10.0)))
    out = plan_violations(scenes, plans, constant_velocity_prediction(scenes))
    assert out["collision"].tolist() == [True, False]


def test_passing_a_lane_only_line_beside_its_lane_is_no_planned_violation():
    # the end of the ego's lane: a plan that has merged right when it passes the line does not cross it
    x = torch.linspace(1.0, 60.0, T)
    merging = torch.stack((x, torch.clamp(-(x - 5.0) * 0.4, -4.0, 0.0), torch.zeros(T), torch.full((T,), 12.0)), -1)[None]
    in_lane = merging.clone()
    in_lane[..., 1] = 0.0
    for lane_only, path, expected in ((True, merging, False), (True, in_lane, True), (False, merging, True)):
        scene = make_straight_scene(
            12.0, lanes_available=(False, True, True), stop_line_x=40.0, signal_red=True, stop_line_lane_only=lane_only
        )
        assert flags(scene, path)["red_light"] is expected, (lane_only, expected)


def test_the_details_of_an_overlap_name_the_neighbour_its_first_step_and_its_turn_modulo_pi():
    # a stopped 5 x 2 m vehicle 2.6 m to the right of the plan at x = 20 m, predicted turned by pi - 0.4 rad:
    # aligned the boxes would clear (2.6 > 1 + 1), turned its corner reaches 2.5 sin 0.4 + cos 0.4 = 1.89 m
    # toward the plan, past the ego's right side (2.6 - 1.89 < 1)
    scene = make_straight_scene(10.0, neighbors=[(20.0, -2.6, 0.0), (60.0, 0.0, 0.0)])
    pred = constant_velocity_prediction(scene)
    pred[0, 0, :, 2] = math.pi - 0.4
    plan = straight_plan(30.0)
    hit = planned_overlaps(scene, plan, pred)
    assert hit.shape == (1, scene.neighbor_mask.shape[1], T) and not hit[0, 1:].any()  # the plan ends 30 m short of the second
    first = int(torch.nonzero(hit[0, 0])[0])
    (detail,) = overlap_details(scene, plan, pred)[0]
    assert detail["slot"] == 0 and detail["step"] == first + 1 and detail["speed"] == 0.0
    assert detail["turned"] == -0.4  # pi - 0.4 is the same box as -0.4
    assert detail["offset"][1] == -2.6 and detail["offset"][0] == round(20.0 - float(plan[0, first, 0]), 3)
    assert flags(scene, plan, pred)["collision"]
    pred[0, 0, :, 2] = 0.0
    assert overlap_details(scene, plan, pred) == [[]] and not flags(scene, plan, pred)["collision"]


def test_an_overlap_only_with_a_follower_driving_into_the_plan_comes_from_behind():
    # the plan stops at once; a follower 8 m behind at 10 m/s is predicted to drive on into it
    stop = torch.zeros(1, T, 4)
    follower = make_straight_scene(10.0, neighbors=[(-8.0, 0.0, 10.0)])
    got = flags(follower, stop)
    assert got["collision"] and got["collision_from_behind"]
    # a car stopped 10 m ahead of a plan that drives on into it: not from behind
    leader = make_straight_scene(10.0, neighbors=[(10.0, 0.0, 0.0)])
    drive = straight_plan(40.0)
    got = flags(leader, drive)
    assert got["collision"] and not got["collision_from_behind"]
    # both at once: not only from behind
    both = make_straight_scene(10.0, neighbors=[(-8.0, 0.0, 10.0), (10.0, 0.0, 0.0)])
    got = flags(both, straight_plan(12.0))
    assert got["collision"] and not got["collision_from_behind"]
    assert not flags(make_straight_scene(10.0), stop)["collision_from_behind"]

"""The end of the ego's own lane (a lane drop): a stop line that holds that lane only.

The Scene shows the ego's ending lane with its speed limit tapered towards 0 at the end and, in the
last 80 m, a red stop line at the end with ``stop_line_lane_only`` set (envs.scene_extraction). Such a
line holds a plan only while the ego's centre is in the lane, and caps the efficiency reference of
that lane only; a signal's line holds every lane.
"""

from __future__ import annotations

import pytest
import torch

from lanechange.planner import PlannerContext, solve_lane_starts
from lanechange.planner.config import PlannerGeometry
from lanechange.planner.terms import efficiency_reference
from lanechange.scene import constant_velocity_prediction, make_straight_scene

ENDING = (0.0, 9.5, 25.0)  # no left lane; the ending lane's limit tapered 40 m before its end; a free right lane


def _merge_decision(ego_speed: float, **scene_kwargs):
    scene = make_straight_scene(ego_speed, lanes_available=(False, True, True), **scene_kwargs)
    result = solve_lane_starts(scene, constant_velocity_prediction(scene), torch.zeros(1, 50, 2), torch.tensor([[0.0, 1.0, 0.0]]), beta=1.0)
    return int(result.alpha_star[0]), float(result.trajectory[0, -1, 1])


def test_the_tapered_limit_alone_makes_a_stopped_ego_merge_into_the_free_lane():
    alpha, y_end = _merge_decision(0.1, speed_limits=(0.0, 0.0, 25.0))
    assert alpha == 1
    assert y_end < -3.0  # the plan ends in the right lane (its centre at y = -4)


@pytest.mark.parametrize("ego_speed", [8.0, 15.0])
def test_an_ego_merges_out_of_its_ending_lane_before_the_lane_end_line(ego_speed):
    alpha, y_end = _merge_decision(ego_speed, speed_limits=ENDING, stop_line_x=40.0, signal_red=True, stop_line_lane_only=True)
    assert alpha == 1 and y_end < -3.0


@pytest.mark.parametrize("lane_only", [None, False])
def test_a_red_signal_holds_every_lane(lane_only):
    # the same scene with a signal's line: changing lanes does not pass a red signal
    alpha, y_end = _merge_decision(15.0, speed_limits=ENDING, stop_line_x=40.0, signal_red=True, stop_line_lane_only=lane_only)
    assert alpha == 0 and abs(y_end) < 1.0


def test_the_efficiency_reference_is_capped_only_in_the_lanes_the_line_holds():
    def reference(lane_only):
        scene = make_straight_scene(15.0, speed_limits=(20.0, 15.0, 25.0), stop_line_x=30.0, signal_red=True, stop_line_lane_only=lane_only)
        return float(efficiency_reference(PlannerContext.from_scene(scene, constant_velocity_prediction(scene)), PlannerGeometry())[0])

    assert reference(False) < 5.0  # a signal: every lane must stop within 30 m
    assert reference(True) == 25.0  # the end of the current lane: the fastest other lane's limit


STALL = "a lane start from near standstill gives up before its plan can leave the lane (docs/experiments.md, 'The lane-drop stall')"


@pytest.mark.xfail(strict=True, reason=STALL)
def test_a_stopped_ego_merges_out_of_its_ending_lane_before_the_lane_end_line():
    alpha, y_end = _merge_decision(0.1, speed_limits=(0.0, 5.5, 25.0), stop_line_x=20.0, signal_red=True, stop_line_lane_only=True)
    assert alpha == 1 and y_end < -3.0

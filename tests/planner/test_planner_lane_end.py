"""The ego stopped at the end of its own ending lane (a lane drop), the lane to its right free.

The Scene shows the ego's ending lane with its speed limit tapered to 0 at the end and, in the last
80 m, a red stop line at the end (envs.scene_extraction). The planner's red-light terms act on every
lane alike, so the line also holds a plan that merges right: the known failure of docs/experiments.md
("The lane-drop stall").
"""

from __future__ import annotations

import pytest
import torch

from lanechange.planner import solve_lane_starts
from lanechange.scene import constant_velocity_prediction, make_straight_scene


def _merge_decision(**scene_kwargs):
    scene = make_straight_scene(0.1, lanes_available=(False, True, True), **scene_kwargs)
    result = solve_lane_starts(
        scene, constant_velocity_prediction(scene), torch.zeros(1, 50, 2), torch.tensor([[0.0, 1.0, 0.0]]), beta=1.0
    )
    return int(result.alpha_star[0]), float(result.trajectory[0, -1, 1])


def test_the_tapered_limit_alone_makes_a_stopped_ego_merge_into_the_free_lane():
    alpha, y_end = _merge_decision(speed_limits=(0.0, 0.0, 25.0))
    assert alpha == 1
    assert y_end < -3.0  # the plan ends in the right lane (its centre at y = -4)


STALL = "the lane end's stop line is a road-wide red light to the planner (docs/experiments.md, 'The lane-drop stall')"


@pytest.mark.xfail(strict=True, reason=STALL)
def test_a_stopped_ego_merges_out_of_its_ending_lane_before_the_lane_end_line():
    alpha, y_end = _merge_decision(speed_limits=(0.0, 0.0, 25.0), stop_line_x=5.0, signal_red=True)
    assert alpha == 1 and y_end < -3.0

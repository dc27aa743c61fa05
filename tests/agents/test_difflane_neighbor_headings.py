"""difflane's neighbor_headings="turn-bounded": the predicted paths with headings a car could turn to."""

from __future__ import annotations

import pytest
import torch

from agents.difflane import DiffLaneAgent
from lanechange.headings import MAX_CURVATURE
from lanechange.scene import make_straight_scene


def test_turn_bounded_headings_follow_the_predicted_paths_and_change_no_penalty_plan():
    # a stopped car beside the ego, a slow one ahead in the next lane, a leader: the shipped predictor's paths
    scene = make_straight_scene(15.0, neighbors=[(2.0, 4.0, 0.0), (20.0, -4.0, 1.0), (30.0, 0.0, 14.0)])
    raw, bounded = DiffLaneAgent(), DiffLaneAgent(neighbor_headings="turn-bounded")
    plan_raw, preds_raw, _ = raw.plan(scene)
    plan_bounded, preds_bounded, _ = bounded.plan(scene)
    assert torch.equal(preds_raw[..., :2], preds_bounded[..., :2])  # the same paths
    now = scene.neighbor_history[:, :, -1]
    step = torch.diff(torch.cat((now[:, :, None, :2], preds_bounded[..., :2]), 2), dim=2)
    travelled = torch.linalg.vector_norm(step, dim=-1).cumsum(-1)
    turned = (preds_bounded[..., 2] - now[:, :, None, 2]).abs()
    assert (turned <= MAX_CURVATURE * travelled + 1e-5).all()
    assert not torch.equal(preds_raw[..., 2], preds_bounded[..., 2])
    for field in ("controls", "trajectory", "decisions", "final_cost"):  # the penalty hinges read no heading
        assert torch.equal(getattr(plan_raw, field), getattr(plan_bounded, field))


def test_an_unknown_heading_mode_is_refused():
    with pytest.raises(ValueError, match="neighbor_headings must be one of"):
        DiffLaneAgent(neighbor_headings="smoothed")

"""The decision head that reads where the ego's lane ends (PredictorConfig.decision_lane_end)."""

import dataclasses

import pytest
import torch

from lanechange.errors import ModelFileError
from lanechange.model import CONFIGS, Predictor
from lanechange.model.checkpoint import config_from_checkpoint
from lanechange.model.decoders import lane_end_features
from lanechange.model.predictor import with_lane_end_inputs
from lanechange.scene import make_straight_scene

LANE_END = dataclasses.replace(CONFIGS["tiny"], decision_lane_end=True)


def lane_end_scene(lane_only: bool, distance: float = 40.0):
    """A three-lane scene with a red stop line ``distance`` m ahead: the end of the ego's lane
    (``lane_only``) or a road-wide line."""
    return make_straight_scene(20.0, neighbors=[(30.0, 4.0, 20.0)], stop_line_x=distance, signal_red=True, stop_line_lane_only=lane_only)


def test_the_lane_end_features_mark_the_current_lane_only_and_its_distance():
    ends, road_wide = lane_end_features(lane_end_scene(True), 50.0), lane_end_features(lane_end_scene(False), 50.0)
    assert ends[0].tolist() == [[0.0, 0.0], [1.0, pytest.approx(40.0 / 50.0)], [0.0, 0.0]]
    assert not road_wide.any()  # a red light holds every lane: no lane ends
    assert not lane_end_features(make_straight_scene(20.0), 50.0).any()  # no stop line at all


def test_a_head_widened_at_zero_weight_decides_as_its_parent_and_its_new_inputs_then_tell_a_lane_end_from_a_light():
    torch.manual_seed(0)
    model = Predictor(CONFIGS["tiny"]).eval()
    wider = with_lane_end_inputs(model)
    assert wider.config == LANE_END and not wider.training
    for scene in (lane_end_scene(True), lane_end_scene(False)):
        before, after = model(scene), wider(scene)
        assert torch.allclose(before.decision_logits, after.decision_logits, atol=1e-6)
        assert torch.equal(before.neighbor_futures, after.neighbor_futures)  # only the head changed
    with torch.no_grad():
        wider.decision_decoder.head[0].weight[:, -2:] = 1.0
    ends, light = wider(lane_end_scene(True)), wider(lane_end_scene(False))
    assert not torch.allclose(ends.decision_logits, light.decision_logits)
    with pytest.raises(ValueError, match="already"):
        with_lane_end_inputs(wider)


def test_the_setting_travels_in_the_checkpoint_config_and_a_file_without_it_reads_with_the_setting_off():
    assert config_from_checkpoint({"config": LANE_END.to_dict()}, "f.pt").decision_lane_end
    old = {k: v for k, v in CONFIGS["tiny"].to_dict().items() if k != "decision_lane_end"}
    assert not config_from_checkpoint({"config": old}, "old.pt").decision_lane_end
    with pytest.raises(ModelFileError, match="'decision_lane_end' is 1, not true or false"):
        config_from_checkpoint({"config": {**old, "decision_lane_end": 1}}, "bad.pt")

"""The predictor's requests (lanechange.model.prediction_requests): several episodes' scenes in one
forward pass give each the most likely future it gets alone, up to rounding; only requests of the
same weights share a pass."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from planner_scenes import random_scene

from lanechange.batching import answer_together
from lanechange.model import Predictor
from lanechange.model.prediction_requests import PredictRequest


def _scenes(n: int):
    rng = np.random.default_rng(7)
    return [random_scene(rng) for _ in range(n)]


def _model(seed: int) -> Predictor:
    torch.manual_seed(seed)
    return Predictor("tiny").eval()


def test_a_batch_of_requests_gives_each_its_prediction_alone(monkeypatch):
    model = _model(0)
    copy_of_it = copy.deepcopy(model)  # another agent's copy of one model file: the same weights
    scenes = _scenes(4)
    requests = [PredictRequest(m, s) for m, s in zip([model, copy_of_it, model, copy_of_it], scenes, strict=True)]
    passes = []
    forward = Predictor.forward

    def counted(self, scene):
        passes.append(scene.batch_size)
        return forward(self, scene)

    monkeypatch.setattr(Predictor, "forward", counted)
    together = answer_together(requests)
    assert passes == [4]  # one forward pass of the four scenes
    for request, got in zip(requests, together, strict=True):
        alone = request.answer()
        for field in dataclasses.fields(alone):
            a, b = getattr(got, field.name), getattr(alone, field.name)
            assert a.shape == b.shape and a.dtype == b.dtype
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)  # rounding only
        assert torch.equal(got.index, alone.index)


def test_requests_of_other_weights_are_not_batched_together(monkeypatch):
    first, other = _model(0), _model(1)
    scenes = _scenes(3)
    passes = []
    forward = Predictor.forward

    def counted(self, scene):
        passes.append((id(self), scene.batch_size))
        return forward(self, scene)

    monkeypatch.setattr(Predictor, "forward", counted)
    together = answer_together([PredictRequest(first, scenes[0]), PredictRequest(other, scenes[1]), PredictRequest(first, scenes[2])])
    assert sorted(passes) == sorted([(id(first), 2), (id(other), 1)])
    torch.testing.assert_close(together[1].neighbor_futures, PredictRequest(other, scenes[1]).answer().neighbor_futures)

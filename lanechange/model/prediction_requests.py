"""The predictor's most likely future asked for as a request (lanechange.batching): alone, or the
requests of several episodes at one step in one forward pass.

A batch's rows are predicted as each alone, up to the rounding: torch computes a linear layer's
rows by other kernels depending on how many rows it has, so a prediction made in a batch can
differ from the one made alone in the last bits.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from lanechange.batching import answer_in_batches, same_weights
from lanechange.scene import Scene

from .predictor import MostLikely, Predictor


@dataclass(frozen=True)
class PredictRequest:
    """The most likely future of ``model`` (in inference) on a batch of scenes, on the model's device."""

    model: Predictor
    scene: Scene

    def answer(self) -> MostLikely:
        """The most likely future of this request alone."""
        with torch.inference_mode():
            return self.model(self.scene).most_likely()

    @classmethod
    def answer_all(cls, requests: list[PredictRequest]) -> list[MostLikely]:
        """Each request's most likely future, the requests with the same weights and scene layout
        predicted in one forward pass, each given its own rows."""
        return answer_in_batches(requests, _batchable, lambda r: r.answer(), _predicted_together, most_likely_rows)


def _predicted_together(requests: list[PredictRequest]) -> MostLikely:
    """The most likely future of the requests' scenes in one forward pass of the first's model."""
    return PredictRequest(requests[0].model, Scene.stack([r.scene for r in requests])).answer()


def most_likely_rows(most_likely: MostLikely, rows: slice) -> MostLikely:
    """The MostLikely of the batch rows ``rows``."""
    return MostLikely(**{f.name: getattr(most_likely, f.name)[rows] for f in dataclasses.fields(most_likely)})


def _batchable(a: PredictRequest, b: PredictRequest) -> bool:
    """The two requests can share a forward pass: the same scene fields with the same shapes
    (apart from the batch), dtypes and devices, and the same weights."""
    fa, fb = a.scene.tensor_fields(), b.scene.tensor_fields()
    if fa.keys() != fb.keys():
        return False
    for name, x in fa.items():
        y = fb[name]
        if x.shape[1:] != y.shape[1:] or x.dtype != y.dtype or x.device != y.device:
            return False
    return same_weights(a.model, b.model)

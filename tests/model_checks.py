"""Checks on model files shared by the tests: which parts of a model changed between two of them."""

from __future__ import annotations

import torch

HEAD_PREFIX = "decision_decoder."  # the decision head's parameters in a Predictor's state dict


def assert_only_the_decision_head_differs(parent: dict, child: dict) -> None:
    """``parent`` and ``child`` hold ``"model"`` and ``"weights"`` state dicts (a checkpoint, or an agent's):
    every tensor but the decision head's is equal, and some tensor of the head is not."""
    for part in ("model", "weights"):
        frozen = [k for k in parent[part] if not k.startswith(HEAD_PREFIX)]
        assert frozen and all(torch.equal(parent[part][k], child[part][k]) for k in frozen), part
    head = [k for k in parent["model"] if k.startswith(HEAD_PREFIX)]
    assert head and any(not torch.equal(parent["model"][k], child["model"][k]) for k in head)

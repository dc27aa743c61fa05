"""Computations that ask for their batched work (a prediction, a solve) one request at a time.

A computation that needs such work is a generator (:data:`Asks`): it yields each request and is
sent its answer. A request has ``answer()`` (its answer alone) and its class ``answer_all(requests)``
(the answers of many requests of that class, batched where they allow). :func:`answer_each` drives
one computation, answering each request alone (an agent acting alone); :func:`answer_together`
answers the requests of several computations at once (e.g. the episodes of a block at one step),
each class's requests batched by that class.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from typing import Any, TypeVar

import torch

T = TypeVar("T")

Asks = Generator[Any, Any, T]
"""A computation that yields each request it needs and is sent its answer; returns T."""


def answer_each(steps: Asks[T]) -> T:
    """The value of ``steps``, each of its requests answered alone as it comes."""
    try:
        request = next(steps)
        while True:
            request = steps.send(request.answer())
    except StopIteration as done:
        return done.value


def answer_together(requests: list[Any]) -> list[Any]:
    """Each request's answer, in order, the requests of each class answered by its ``answer_all``."""
    kinds: dict[type, list[int]] = {}
    for i, request in enumerate(requests):
        kinds.setdefault(type(request), []).append(i)
    answers: list[Any] = [None] * len(requests)
    for kind, rows in kinds.items():
        for i, answer in zip(rows, kind.answer_all([requests[i] for i in rows]), strict=True):
            answers[i] = answer
    return answers


def _batch_groups(items: list[Any], together: Callable[[Any, Any], bool]) -> list[list[int]]:
    """The indices of ``items`` in groups, each item in the first group whose first item it can
    share a batch with (``together(first, item)``), in order."""
    groups: list[list[int]] = []
    for i, item in enumerate(items):
        for group in groups:
            if together(items[group[0]], item):
                group.append(i)
                break
        else:
            groups.append([i])
    return groups


def answer_in_batches(
    requests: list[Any],
    together: Callable[[Any, Any], bool],
    alone: Callable[[Any], Any],
    stacked: Callable[[list[Any]], Any],
    rows_of: Callable[[Any, slice], Any],
) -> list[Any]:
    """Each request's answer, in order: the requests that can share a batch with a group's first
    (``together``) answered as one (``stacked(group)``), each given its own rows of that answer
    (``rows_of(answer, rows)``, by its scene's batch size); a request with no other in its group
    answered alone (``alone``)."""
    answers: list[Any] = [None] * len(requests)
    for group in _batch_groups(requests, together):
        if len(group) == 1:
            answers[group[0]] = alone(requests[group[0]])
            continue
        answer = stacked([requests[i] for i in group])
        start = 0
        for i in group:
            rows = requests[i].scene.batch_size
            answers[i] = rows_of(answer, slice(start, start + rows))
            start += rows
    return answers


def same_weights(a: Any, b: Any) -> bool:
    """The two hold the same weights: one object, equal name->value maps, or modules of one type
    with equal tensors and equal plain settings (e.g. two agents' copies of one model file)."""
    if a is b:
        return True
    if isinstance(a, torch.nn.Module) and type(a) is type(b):
        sa, sb = a.state_dict(), b.state_dict()
        same_tensors = sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
        return same_tensors and _module_settings(a) == _module_settings(b)
    if isinstance(a, dict) and isinstance(b, dict):
        return a == b
    return False


def _module_settings(weights: torch.nn.Module) -> dict[str, Any]:
    """The plain (non-tensor, non-module) attributes of a module, e.g. its objective or config."""
    return {k: v for k, v in vars(weights).items() if not k.startswith("_") and not isinstance(v, (torch.Tensor, torch.nn.Module))}

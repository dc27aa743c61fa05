"""Reading a torch tensor file that a user handed us, without running anything from it."""

from __future__ import annotations

import io
import math
import pickle
import re
import warnings
from pathlib import Path
from typing import Any

from lanechange.errors import ModelFileError


def load_tensor_file(source: str | Path | bytes, what: str) -> Any:
    """``torch.load(source, weights_only=True)`` on the CPU: tensors and plain containers only.

    ``what`` names the file in messages (e.g. "checkpoint runs/x/checkpoint.pt"). A file holding
    pickled Python objects, or one that cannot be read, raises a one-line :class:`ModelFileError`
    of our own: torch's text for an unsafe file advises loading it unsafely, which is not passed on.
    """
    import torch

    data = io.BytesIO(source) if isinstance(source, bytes) else source
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. about the pickle protocol of a foreign file
            return torch.load(data, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        if found is None:
            raise ModelFileError(f"{what} cannot be read (not a plain tensor file); it is truncated, corrupt or of another kind") from None
        raise ModelFileError(
            f"{what} is refused: it holds pickled Python objects (such as {found.group(1)}), not only tensors and plain values, "
            "and unpickling those can run arbitrary code"
        ) from None
    except Exception as exc:  # noqa: BLE001 - whatever torch raises on a truncated or foreign file is the file's
        reason = " ".join(str(exc).split(". ")[0].split())[:120]  # the first sentence, on one line
        detail = f"{type(exc).__name__}: {reason}" if reason else type(exc).__name__
        raise ModelFileError(f"{what} cannot be read ({detail}); it is truncated, corrupt or of another kind") from None


def first_nonfinite(tree: Any, where: str) -> str | None:
    """The place (e.g. ``model['layer.weight']``) of the first NaN or inf in ``tree``: a floating
    tensor or a float, inside nested dicts, lists and tuples; None where every value is finite."""
    import torch

    if isinstance(tree, torch.Tensor):
        return where if tree.is_floating_point() and not bool(torch.isfinite(tree).all()) else None
    if isinstance(tree, float):
        return None if math.isfinite(tree) else where
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, (list, tuple)) else ()
    for k, v in items:
        found = first_nonfinite(v, f"{where}[{k!r}]")
        if found:
            return found
    return None

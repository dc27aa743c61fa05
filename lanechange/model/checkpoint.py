"""Checkpoint files of the predictor and its cost weights: reading, checking, rebuilding, writing.

A checkpoint is a dict saved with ``torch.save``: the model's and the cost weights' state dicts, the
predictor config, the epoch, the data hash, the metric history and provenance (``CHECKPOINT_KEYS``),
and the name of the planner objective the cost weights are of (``planner``; absent: the paper's);
a run's own checkpoint adds the optimizer state, the torch RNG state and the run's settings
(``RESUME_KEYS``), which an export drops. Files are read with the weights-only loader
(:func:`lanechange.tensor_file.load_tensor_file`) and every key, type and tensor is checked before
use: a bad file is refused in one line naming it (and the key) as a ModelFileError.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import torch

from lanechange.errors import ModelFileError, UsageError
from lanechange.model.config import PredictorConfig
from lanechange.model.predictor import Predictor
from lanechange.planner import OBJECTIVES, PlannerWeights
from lanechange.planner.learned_weights import planner_weights
from lanechange.recipes import how_to_make, model_recipe
from lanechange.tensor_file import first_nonfinite, load_tensor_file

CHECKPOINT_FORMAT = 1
# keys of every checkpoint, exported ones included, and their types
CHECKPOINT_KEYS: dict[str, type] = {
    "model": dict,
    "weights": dict,
    "config": dict,
    "epoch": int,
    "config_name": str,
    "data_hash": str,
    "history": list,
    "meta": dict,
}
# keys of a run's own checkpoint only (an export drops the first two); what --resume needs
RESUME_KEYS: dict[str, type] = {"optimizer": dict, "torch_rng": torch.Tensor, "settings": dict}
# optional keys: "planner" names the objective the cost weights are of (lanechange.planner.OBJECTIVES);
# checkpoints without it are of the paper's ("difflane")
OPTIONAL_KEYS: dict[str, type] = {"planner": str}
DEFAULT_PLANNER = "difflane"


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` to ``path`` atomically (to a .tmp file beside it, then renamed)."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def load_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint safely (``weights_only=True``) and check its contents (:func:`check_checkpoint`);
    a ModelFileError of one line naming the file (and the key) where it is unreadable, unsafe or incomplete."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}; {how_to_make(model_recipe(path))}")
    if path.is_dir():
        raise ModelFileError(f"checkpoint {path} is a directory, not a checkpoint file")
    return check_checkpoint(load_tensor_file(path, f"checkpoint {path}"), path)


def check_checkpoint(state: object, source: str | Path) -> dict:
    """Refuse a checkpoint whose keys are missing or of the wrong type, whose tensors are not finite
    or whose config is not a predictor config: a ModelFileError naming ``source`` and the key."""
    if not isinstance(state, dict):
        raise ModelFileError(f"checkpoint {source} holds a {type(state).__name__}, not a lanechange checkpoint (a dict)")
    if "format" not in state:
        raise ModelFileError(f"checkpoint {source} lacks the key 'format'; it is not a lanechange checkpoint")
    if state["format"] != CHECKPOINT_FORMAT:
        raise ModelFileError(f"checkpoint {source}: key 'format' is {state['format']!r}; this version reads format {CHECKPOINT_FORMAT}")
    for key, kind in CHECKPOINT_KEYS.items():
        _check_key(state, key, kind, source)
    for key, kind in {**RESUME_KEYS, **OPTIONAL_KEYS}.items():
        if key in state:
            _check_key(state, key, kind, source)
    if state.get("planner", DEFAULT_PLANNER) not in OBJECTIVES:
        raise ModelFileError(f"checkpoint {source}: key 'planner' is {state['planner']!r}; known: {', '.join(OBJECTIVES)}")
    if state["epoch"] < 1 or len(state["history"]) != state["epoch"] or not all(isinstance(h, dict) for h in state["history"]):
        raise ModelFileError(f"checkpoint {source}: key 'history' must hold one record (a dict) per epoch, {state['epoch']} epochs")
    for key in ("model", "weights"):
        for name, value in state[key].items():
            if not isinstance(value, torch.Tensor):
                raise ModelFileError(f"checkpoint {source}: key '{key}' entry {name!r} is a {type(value).__name__}, not a tensor")
    for key in ("model", "weights", "optimizer"):
        where = first_nonfinite(state.get(key), key)
        if where:
            raise ModelFileError(f"checkpoint {source}: key '{key}' holds NaN or infinite values (at {where})")
    if "torch_rng" in state and state["torch_rng"].dtype != torch.uint8:
        raise ModelFileError(f"checkpoint {source}: key 'torch_rng' is a {state['torch_rng'].dtype} tensor, not torch.uint8")
    config_from_checkpoint(state, source)
    return state


def _check_key(state: dict, key: str, kind: type, source: str | Path) -> None:
    if key not in state:
        raise ModelFileError(f"checkpoint {source} lacks the key '{key}'")
    value = state[key]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ModelFileError(f"checkpoint {source}: key '{key}' is of type {type(value).__name__}, expected {kind.__name__}")


def config_from_checkpoint(state: dict, source: str | Path) -> PredictorConfig:
    """The checkpoint's predictor config; a ModelFileError naming the field where it is not one."""
    fields = {f.name: f for f in dataclasses.fields(PredictorConfig)}
    for name, value in state["config"].items():
        if name not in fields:
            raise ModelFileError(f"checkpoint {source}: key 'config' has an unknown field {name!r}")
        kind = type(fields[name].default)
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if kind is bool:
            if not isinstance(value, bool):
                raise ModelFileError(f"checkpoint {source}: key 'config' field {name!r} is {value!r}, not true or false")
        elif not (number and (math.isfinite(value) if kind is float else isinstance(value, int))):
            raise ModelFileError(f"checkpoint {source}: key 'config' field {name!r} is {value!r}, not a finite {kind.__name__}")
    try:
        return PredictorConfig.from_dict(state["config"])
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"checkpoint {source}: key 'config' is not a valid predictor config ({exc})") from None


def load_into(module: torch.nn.Module, values: dict, key: str, source: str | Path) -> None:
    """``module.load_state_dict(values)``; a mismatch as a ModelFileError naming the file and the key."""
    try:
        module.load_state_dict(values)
    except (RuntimeError, TypeError, ValueError, KeyError) as exc:
        first = str(exc).strip().splitlines()[-1].strip()
        raise ModelFileError(
            f"checkpoint {source}: key '{key}' does not fit this version of the model or planner ({first}); "
            "retrain it with `python -m lanechange.train`"
        ) from None


def planner_of(state: dict) -> str:
    """The name of the objective a checkpoint's cost weights are of ("difflane" where it names none)."""
    return state.get("planner", DEFAULT_PLANNER)


def cost_weights_of(state: dict, source: str | Path, learnable: bool = True) -> PlannerWeights:
    """The checkpoint's cost weights, for the objective it names (:func:`planner_of`)."""
    weights = planner_weights(planner_of(state), learnable=learnable)
    load_cost_weights(weights, state, source)
    return weights


def load_cost_weights(weights: PlannerWeights, state: dict, source: str | Path) -> None:
    """Load the checkpoint's cost weights into ``weights``; each must come out finite and positive."""
    load_into(weights, state["weights"], "weights", source)
    with torch.no_grad():
        bad = [k for k, v in weights.values().items() if not (bool(torch.isfinite(v)) and float(v) > 0)]
    if bad:
        raise ModelFileError(f"checkpoint {source}: key 'weights' gives cost weights {bad} that are not finite and positive")


def model_from_checkpoint(
    state: dict, expect: PredictorConfig | None = None, source: str | Path = "(in memory)"
) -> tuple[Predictor, PlannerWeights]:
    """Rebuild the predictor and the cost weights (``source``: the file, for messages); refuses a
    config that differs from ``expect``, and a state that :func:`check_checkpoint` refuses."""
    check_checkpoint(state, source)
    config = config_from_checkpoint(state, source)
    if expect is not None and config != expect:
        raise UsageError(f"checkpoint {source} config does not match: " + "; ".join(config.differences(expect)))
    model = Predictor(config)
    load_into(model, state["model"], "model", source)
    weights = cost_weights_of(state, source)
    model.eval()
    return model, weights


def export_checkpoint(ckpt_path: Path, dest: Path) -> None:
    """Copy a finished run's checkpoint without optimizer state, and write its provenance beside it."""
    state = load_checkpoint(ckpt_path)
    slim = {k: v for k, v in state.items() if k not in ("optimizer", "torch_rng")}
    dest.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(dest, slim)
    provenance = {**state["meta"], "epochs": state["epoch"], "config_name": state["config_name"], "final": state["history"][-1]}
    dest.with_suffix(".json").write_text(json.dumps(provenance, indent=1) + "\n")

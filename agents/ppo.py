"""ppo: the stable-baselines3 PPO baseline, trained by ``python -m lanechange.train_ppo``.

Discrete meta-actions (highway-env's DiscreteMetaAction: 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT,
3 FASTER, 4 SLOWER) on the testbed's LaneObservation; the policy acts deterministically (its most
likely action), exactly as SB3's ``PPO.load(path).predict(obs, deterministic=True)`` would.

The model file is SB3's zip (``PPO.save``), read without unpickling anything: SB3's own loader
cloudpickles parts of the zip's ``data`` entry back into Python objects, so a crafted file would run
code. Here only the plain JSON fields of ``data`` are read (its ``:serialized:`` entries are skipped,
never decoded), the tensors are read with ``torch.load(..., weights_only=True)``, and the MlpPolicy is
rebuilt from the known spaces (``Discrete(5)`` and LaneObservation's Box) with the layer sizes that the
tensors' shapes give.
"""

from __future__ import annotations

import json
import lzma
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.base import PlanInfo
from lanechange import recipes
from lanechange.errors import ModelFileError
from lanechange.ppo_settings import SHIPPED
from lanechange.tensor_file import first_nonfinite, load_tensor_file

if TYPE_CHECKING:
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy
    from torch.optim import Optimizer

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "models" / "ppo.zip"
TRAIN_COMMAND = SHIPPED.command()  # the command that trained the shipped model
LANE_LEFT, LANE_RIGHT = 0, 2
N_ACTIONS = 5  # DiscreteMetaAction
OBS_FEATURES = 6  # LaneObservation's columns
MAX_DATA_BYTES = 64 << 20  # the zip's JSON entry
MAX_TENSOR_FILE_BYTES = 1 << 30  # one .pth entry, uncompressed
MAX_PARAMETERS = 50_000_000  # numbers in the policy's tensors together
# policy_kwargs that change neither the tensors' layout nor how the policy acts on LaneObservation
HARMLESS_POLICY_KWARGS = {"net_arch", "ortho_init", "share_features_extractor"}
POLICY_ENTRY, OPTIMIZER_ENTRY = "policy.pth", "policy.optimizer.pth"
# what zipfile raises on a damaged archive (RuntimeError: an encrypted entry)
ZIP_ERRORS = (zipfile.BadZipFile, zlib.error, lzma.LZMAError, EOFError, NotImplementedError, RuntimeError, OSError)


@dataclass
class PPOZip:
    """What a PPO zip holds, read safely: ``data`` the plain JSON fields of its ``data`` entry,
    ``pickled`` the names of the fields stored pickled (never decoded), and the state dicts."""

    path: Path
    data: dict[str, Any]
    pickled: frozenset[str]
    policy: dict[str, Any]
    optimizer: dict[str, Any] | None = None


@dataclass
class PolicyShape:
    """The MlpPolicy layout that a policy state dict describes."""

    obs_rows: int
    pi: list[int]
    vf: list[int]


# ---------------------------------------------------------------------- reading the zip
def read_ppo_zip(path: str | Path, optimizer: bool = False) -> PPOZip:
    """Read an SB3 PPO zip without unpickling: plain ``data`` fields, ``policy.pth`` (and, with
    ``optimizer``, ``policy.optimizer.pth``) through torch's weights-only loader. Any problem is a
    :class:`ModelFileError` naming the file."""
    path = Path(path)
    if path.is_dir():
        raise ModelFileError(f"ppo model {path} is a directory, not an SB3 model zip")
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            for needed in ("data", POLICY_ENTRY, *([OPTIMIZER_ENTRY] if optimizer else [])):
                if needed not in names:
                    raise ModelFileError(f"ppo model {path} is incomplete: the zip has no '{needed}' entry (is it an SB3 model zip?)")
            data, pickled = _plain_fields(_read_entry(archive, "data", MAX_DATA_BYTES, path), path)
            policy = _load_tensor_file(archive, POLICY_ENTRY, path)
            optim = _load_tensor_file(archive, OPTIMIZER_ENTRY, path) if optimizer else None
    except ZIP_ERRORS as exc:
        raise ModelFileError(f"ppo model {path} is not a readable zip file ({type(exc).__name__}: {exc})") from None
    if not isinstance(policy, dict) or not all(isinstance(k, str) for k in policy):
        raise ModelFileError(f"ppo model {path}: {POLICY_ENTRY} is not a state dict (name -> tensor)")
    _check_tensors(policy, f"ppo model {path}: {POLICY_ENTRY}")
    if optim is not None:
        if not isinstance(optim, dict) or not {"state", "param_groups"} <= set(optim):
            raise ModelFileError(f"ppo model {path}: {OPTIMIZER_ENTRY} is not an optimizer state dict")
        _check_tensors(optim, f"ppo model {path}: {OPTIMIZER_ENTRY}")
    return PPOZip(path=path, data=data, pickled=pickled, policy=policy, optimizer=optim)


def _read_entry(archive: zipfile.ZipFile, name: str, limit: int, path: Path) -> bytes:
    with archive.open(name) as f:
        raw = f.read(limit + 1)
    if len(raw) > limit:
        raise ModelFileError(f"ppo model {path}: its '{name}' entry is larger than {limit >> 20} MiB")
    return raw


def _plain_fields(raw: bytes, path: Path) -> tuple[dict[str, Any], frozenset[str]]:
    """The ``data`` entry's JSON fields, minus the cloudpickled ones (whose names are returned)."""
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"ppo model {path}: its 'data' entry is not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise ModelFileError(f"ppo model {path}: its 'data' entry is not a JSON object")
    pickled = frozenset(k for k, v in doc.items() if isinstance(v, dict) and ":serialized:" in v)
    return {k: v for k, v in doc.items() if k not in pickled}, pickled


def _load_tensor_file(archive: zipfile.ZipFile, name: str, path: Path) -> Any:
    """One tensor entry of the zip, through the weights-only loader (lanechange.tensor_file)."""
    raw = _read_entry(archive, name, MAX_TENSOR_FILE_BYTES, path)
    return load_tensor_file(raw, f"ppo model {path}: {name}")


def _check_tensors(obj: Any, where: str) -> None:
    """Every tensor in a (nested) state dict is dense and every number finite; the policy's numbers
    are bounded (a stride trick can give a tiny file a huge shape)."""
    import torch

    total = 0

    def visit(value: Any, key: str) -> None:
        nonlocal total
        if isinstance(value, torch.Tensor):
            if value.layout != torch.strided:
                raise ModelFileError(f"{where}: tensor '{key}' is not a dense tensor")
            total += value.numel()
            if total > MAX_PARAMETERS:
                raise ModelFileError(f"{where}: more than {MAX_PARAMETERS} numbers; not a model this testbed trains")
        elif isinstance(value, dict):
            for k, v in value.items():
                visit(v, f"{key}.{k}" if key else str(k))
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                visit(v, f"{key}[{i}]")

    visit(obj, "")
    found = first_nonfinite(obj, "")
    if found:
        raise ModelFileError(f"{where}: holds non-finite values (NaN or inf) at {found}")


# ---------------------------------------------------------------------- rebuilding the policy
def policy_shape(model: PPOZip) -> PolicyShape:
    """The layer sizes that ``policy.pth``'s tensors give, checked against the testbed (5 actions,
    LaneObservation rows of 6 features) and against the plain ``policy_kwargs`` of ``data``."""
    where = f"ppo model {model.path}: {POLICY_ENTRY}"
    state = model.policy
    for key in ("action_net.weight", "value_net.weight"):
        if key not in state:
            raise ModelFileError(f"{where} has no '{key}' (not an SB3 MlpPolicy state dict)")
        if not isinstance(state[key], _tensor_type()) or state[key].ndim != 2:
            raise ModelFileError(f"{where}: '{key}' is not a matrix")
    first = state.get("mlp_extractor.policy_net.0.weight", state["action_net.weight"])
    if not isinstance(first, _tensor_type()) or first.ndim != 2:
        raise ModelFileError(f"{where}: 'mlp_extractor.policy_net.0.weight' is not a matrix")
    n_in = int(first.shape[1])
    if n_in < 2 * OBS_FEATURES or n_in % OBS_FEATURES:
        raise ModelFileError(
            f"{where}: the policy reads {n_in} inputs, not a LaneObservation (rows of {OBS_FEATURES} features, at least 2 rows)"
        )
    pi = _hidden_sizes(state, "mlp_extractor.policy_net", n_in, where)
    shape = PolicyShape(n_in // OBS_FEATURES, pi, _hidden_sizes(state, "mlp_extractor.value_net", n_in, where))
    n_actions = int(state["action_net.weight"].shape[0])
    if n_actions != N_ACTIONS:
        raise ModelFileError(f"{where}: the policy has {n_actions} actions; the testbed's discrete action space has {N_ACTIONS}")
    _check_policy_kwargs(model, shape)
    return shape


def _tensor_type() -> type:
    import torch

    return torch.Tensor


def _hidden_sizes(state: dict[str, Any], prefix: str, n_in: int, where: str) -> list[int]:
    """The Linear layers ``prefix.0``, ``prefix.2``, ... (Tanh between them) and their widths."""
    sizes, width, i = [], n_in, 0
    while f"{prefix}.{i}.weight" in state:
        w = state[f"{prefix}.{i}.weight"]
        if not isinstance(w, _tensor_type()) or w.ndim != 2 or w.shape[1] != width or w.shape[0] < 1:
            got = tuple(w.shape) if isinstance(w, _tensor_type()) else type(w).__name__
            raise ModelFileError(f"{where}: '{prefix}.{i}.weight' has shape {got}; expected (N >= 1, {width})")
        width = int(w.shape[0])
        sizes.append(width)
        i += 2
    return sizes


def _check_policy_kwargs(model: PPOZip, shape: PolicyShape) -> None:
    """The policy settings must be ones this loader rebuilds (MlpPolicy, Tanh, no gSDE)."""
    where = f"ppo model {model.path}"
    if "policy_kwargs" in model.pickled:
        raise ModelFileError(
            f"{where}: its policy_kwargs are stored as pickled objects (a setting such as activation_fn), which are never "
            "read; this loader rebuilds SB3's default MlpPolicy with net_arch only"
        )
    kwargs = model.data.get("policy_kwargs", {})
    if not isinstance(kwargs, dict) or not set(kwargs) <= HARMLESS_POLICY_KWARGS:
        raise ModelFileError(f"{where}: policy_kwargs {kwargs!r} hold settings this loader cannot rebuild (only net_arch)")
    if model.data.get("use_sde", False) is not False:
        raise ModelFileError(f"{where}: trained with use_sde, which the discrete testbed does not use")
    arch = kwargs.get("net_arch")
    if arch is None:
        return
    pi, vf = (arch.get("pi", []), arch.get("vf", [])) if isinstance(arch, dict) else (arch, arch)
    if pi != shape.pi or vf != shape.vf:
        raise ModelFileError(f"{where}: data says net_arch {arch!r}, but {POLICY_ENTRY} holds layers pi={shape.pi}, vf={shape.vf}")


def observation_space(rows: int) -> spaces.Box:
    """LaneObservation's space with ``rows`` rows (the ego, the road, then ``rows - 2`` vehicles)."""
    from envs.lanechange_env import LaneObservation

    return LaneObservation(None, vehicles=rows - 2).space()


def build_policy(model: PPOZip) -> ActorCriticPolicy:
    """SB3's MlpPolicy (ActorCriticPolicy) with the file's layout and weights, on the CPU, in eval mode.
    Building it leaves the global torch generator as it was."""
    import torch
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    shape = policy_shape(model)
    with torch.random.fork_rng(devices=[]):  # the random initial weights are overwritten below
        policy = ActorCriticPolicy(
            observation_space(shape.obs_rows), spaces.Discrete(N_ACTIONS), lambda _: 0.0, net_arch={"pi": shape.pi, "vf": shape.vf}
        )
    load_policy_state(policy, model)
    policy.set_training_mode(False)
    return policy


def load_policy_state(policy: ActorCriticPolicy, model: PPOZip) -> None:
    """Copy ``policy.pth`` into ``policy``; every name and shape must match."""
    where = f"ppo model {model.path}: {POLICY_ENTRY}"
    expected = policy.state_dict()
    missing = sorted(set(expected) - set(model.policy))
    extra = sorted(set(model.policy) - set(expected))
    if missing or extra:
        raise ModelFileError(f"{where} does not match SB3's MlpPolicy: missing {missing[:3]}, unexpected {extra[:3]}")
    for key, ref in expected.items():
        got = model.policy[key]
        if not isinstance(got, _tensor_type()) or tuple(got.shape) != tuple(ref.shape) or not got.is_floating_point():
            desc = f"shape {tuple(got.shape)} {got.dtype}" if isinstance(got, _tensor_type()) else type(got).__name__
            raise ModelFileError(f"{where}: '{key}' has {desc}; expected a float tensor of shape {tuple(ref.shape)}")
    policy.load_state_dict(model.policy, strict=True)


def load_optimizer_state(optimizer: Optimizer, model: PPOZip) -> None:
    """Copy ``policy.optimizer.pth`` (read with ``optimizer=True``) into ``optimizer``: the same
    parameter groups and settings (the learning rate aside), every state tensor the shape of its parameter."""
    where = f"checkpoint {model.path}: {OPTIMIZER_ENTRY}"
    fresh = [{k: v for k, v in g.items() if k not in ("params", "lr")} for g in optimizer.param_groups]
    saved = model.optimizer["param_groups"] if model.optimizer is not None else None
    if not isinstance(saved, list) or len(saved) != len(fresh) or not all(isinstance(g, dict) for g in saved):
        raise ModelFileError(
            f"{where} has {len(saved) if isinstance(saved, list) else 'no'} parameter groups; this run's optimizer has {len(fresh)}"
        )
    for mine, theirs in zip(fresh, saved, strict=True):
        differ = [k for k in mine if k in theirs and theirs[k] != mine[k]]
        if differ or not isinstance(theirs.get("lr"), float):
            raise ModelFileError(f"{where}: optimizer settings {differ or ['lr']} differ from this run's")
    try:
        optimizer.load_state_dict(model.optimizer)
    except (ValueError, KeyError, TypeError, IndexError, RuntimeError) as exc:
        raise ModelFileError(f"{where} does not fit this run's optimizer ({type(exc).__name__})") from None
    for param, state in optimizer.state.items():
        for key, value in state.items():
            if key != "step" and getattr(value, "shape", param.shape) != param.shape:
                raise ModelFileError(
                    f"{where}: optimizer state '{key}' has shape {tuple(value.shape)}; its parameter has {tuple(param.shape)}"
                )


# ---------------------------------------------------------------------- the agent
class PPOAgent:
    name = "ppo"
    action_type = "discrete"

    def __init__(self, checkpoint: str | Path | None = None) -> None:
        path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
        if not path.exists():
            raise FileNotFoundError(f"no ppo model at {path}; {recipes.how_to_make('ppo')}")
        self.model_path = path
        self.policy = build_policy(read_ppo_zip(path))
        self.observation_space = self.policy.observation_space
        self.plan_info: PlanInfo | None = None

    def reset(self, env) -> None:
        self.plan_info = None

    def act(self, env, obs) -> int:
        if obs.shape != self.observation_space.shape:
            raise ValueError(
                f"ppo model {self.model_path} expects observations of shape {self.observation_space.shape}, got {obs.shape} "
                "(was it trained with another observation_vehicles?)"
            )
        action, _ = self.policy.predict(obs, deterministic=True)
        action = int(action)
        ego = env.unwrapped.vehicle
        lanes = env.unwrapped.road.network.lanes_count
        shift = {LANE_LEFT: -1, LANE_RIGHT: 1}.get(action, 0)
        target = int(np.clip(ego.target_lane_index[2] + shift, 0, lanes - 1))
        alpha = int(np.sign(target - ego.lane_index[2]))  # -1 left, +1 right (lane indices grow to the right)
        onehot = np.eye(3)[alpha + 1]
        self.plan_info = PlanInfo(decision_init=onehot, decision_final=onehot, alpha=alpha)
        return action

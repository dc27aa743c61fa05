"""Agents from outside this package, named where a built-in agent name is accepted.

A spec is ``TARGET`` or ``TARGET{JSON object}``, the JSON giving the keyword arguments the agent is
built with (``my_pkg.planners:MyAgent{"gain": 2}``). TARGET is either

- ``module.path:Attribute`` (a class or a factory), imported with :func:`importlib.import_module`:
  the module must be importable, i.e. installed, or on ``sys.path`` (``PYTHONPATH``, or the current
  directory under ``python -m``; spawned worker processes get the parent's ``sys.path``), or
- the name of an entry point of the group ``lanechange.agents`` of an installed distribution, whose
  value is ``module:Attribute``.

Built-in names always mean the built-in agents. Whatever the spec builds must follow the
agents.base.Agent protocol; a spec that cannot be read, imported or built, or that builds something
else, is refused in one line.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import re
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from lanechange.errors import UnknownAgentError, UsageError

ENTRY_POINT_GROUP = "lanechange.agents"
REQUIRED_MEMBERS = ("name", "action_type", "plan_info", "reset", "act")
ACTION_TYPES = ("continuous", "discrete")
_TARGET = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")
SPEC_HELP = 'or MODULE:CLASS[{JSON kwargs}] of your own agent, e.g. my_pkg.mod:MyAgent{"gain": 2}'


class AgentSpecError(UnknownAgentError):
    """A third-party agent spec that cannot be read, imported or built, or builds no agent."""


@dataclass(frozen=True)
class ExternalAgent:
    """A resolved spec: what builds the agent, with which keyword arguments, and where it came from."""

    spec: str
    factory: Callable[..., Any]
    kwargs: dict[str, Any] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)


def split_agent_list(text: str, what: str = "--agents") -> list[str]:
    """``text`` split at the commas outside braces, brackets and JSON strings, so that a spec's JSON
    keyword arguments may hold commas; each part stripped, blanks dropped."""
    parts, depth, start, in_string, escaped = [], 0, 0, False, False
    for i, ch in enumerate(text):
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "{[":
            depth += 1
        elif ch in "}]":
            depth -= 1
            if depth < 0:
                raise UsageError(f"{what}: unbalanced '{ch}' at character {i + 1} of '{text}'")
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    if depth or in_string:
        raise UsageError(f"{what}: unclosed {'string' if in_string else 'brace or bracket'} in '{text}'")
    parts.append(text[start:])
    return [p.strip() for p in parts if p.strip()]


def split_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """(TARGET, keyword arguments) of ``TARGET`` or ``TARGET{JSON object}``."""
    base, brace, rest = spec.partition("{")
    if not brace:
        return spec.strip(), {}
    try:
        kwargs = json.loads(brace + rest)
    except ValueError as exc:
        raise AgentSpecError(f"agent '{spec}': its keyword arguments are not a JSON object ({exc})") from None
    if not isinstance(kwargs, dict):  # pragma: no cover - text starting with '{' parses to a dict or fails
        raise AgentSpecError(f"agent '{spec}': its keyword arguments must be a JSON object")
    return base.strip(), kwargs


def agent_entry_points(builtin: Iterable[str] = ()) -> dict[str, metadata.EntryPoint]:
    """The installed distributions' ``lanechange.agents`` entry points, by name (the first of a name
    wins; a built-in name is left out: it always means the built-in agent)."""
    found: dict[str, metadata.EntryPoint] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in builtin:
            found.setdefault(ep.name, ep)
    return found


def _file_record(module_name: str) -> dict[str, Any]:
    """The file a module was loaded from and its sha256 (None for a module without one)."""
    path = getattr(sys.modules.get(module_name), "__file__", None)
    if not path:
        return {"file": None, "sha256": None}
    try:
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        digest = None
    return {"file": str(Path(path).resolve()), "sha256": digest}


def _load_target(spec: str, target: str) -> tuple[Callable[..., Any], str, str]:
    """The attribute ``target`` (``module:attr.path``) names, imported; (object, module, attribute)."""
    module_name, _, attribute = target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        where = "install it, or put its folder on PYTHONPATH (or run from the folder that holds it)"
        raise AgentSpecError(f"agent '{spec}': cannot import module '{module_name}' ({exc}); {where}") from None
    except Exception as exc:  # noqa: BLE001 - any failure inside the user's module, in one line
        raise AgentSpecError(f"agent '{spec}': importing module '{module_name}' failed: {type(exc).__name__}: {exc}") from None
    for part in attribute.split("."):
        if not hasattr(obj, part):
            raise AgentSpecError(f"agent '{spec}': module '{module_name}' has no attribute '{attribute}'")
        obj = getattr(obj, part)
    if not callable(obj):
        raise AgentSpecError(f"agent '{spec}': '{target}' is a {type(obj).__name__}, not a class or factory that builds an agent")
    return obj, module_name, attribute


def resolve(spec: str, builtin: Iterable[str] = ()) -> ExternalAgent:
    """The spec resolved (imported, not built); an unknown plain name lists ``builtin``, the
    installed entry points and the MODULE:CLASS form."""
    target, kwargs = split_spec(spec)
    builtin = list(builtin)
    if target in builtin:
        raise AgentSpecError(f"agent '{spec}': the built-in agent '{target}' takes no keyword arguments")
    if _TARGET.fullmatch(target):
        factory, module_name, attribute = _load_target(spec, target)
        source = {"source": "module", "module": module_name, "attribute": attribute, **_file_record(module_name)}
        return ExternalAgent(spec, factory, kwargs, {**source, "kwargs": kwargs})
    entry_points = agent_entry_points(builtin)
    if target in entry_points:
        ep = entry_points[target]
        if not _TARGET.fullmatch(ep.value.strip()):
            raise AgentSpecError(f"agent '{spec}': entry point '{ep.name}' ({ENTRY_POINT_GROUP}) is '{ep.value}', not module:Class")
        factory, module_name, attribute = _load_target(spec, ep.value.strip())
        dist = getattr(ep, "dist", None)
        source = {
            "source": "entry point",
            "group": ENTRY_POINT_GROUP,
            "entry_point": ep.name,
            "value": ep.value,
            "distribution": f"{dist.name} {dist.version}" if dist is not None else None,
            "module": module_name,
            "attribute": attribute,
            **_file_record(module_name),
        }
        return ExternalAgent(spec, factory, kwargs, {**source, "kwargs": kwargs})
    if ":" in target:
        raise AgentSpecError(f"agent '{spec}': '{target}' is not MODULE:CLASS (dotted names, one colon)")
    valid = ", ".join(builtin + sorted(entry_points))
    raise UnknownAgentError(f"unknown agent '{target}'; valid: {valid}; {SPEC_HELP}")


def check_agent(obj: Any, spec: str) -> Any:
    """``obj`` when it follows the agents.base.Agent protocol; otherwise a one-line refusal naming what it lacks."""
    missing = [m for m in REQUIRED_MEMBERS if not hasattr(obj, m)]
    not_callable = [m for m in ("reset", "act") if hasattr(obj, m) and not callable(getattr(obj, m))]
    if missing or not_callable:
        what = ", ".join([f"no '{m}'" for m in missing] + [f"'{m}' not callable" for m in not_callable])
        raise AgentSpecError(f"agent '{spec}' built a {type(obj).__name__}, not an agent ({what}; see agents.base.Agent)")
    if obj.action_type not in ACTION_TYPES:
        raise AgentSpecError(f"agent '{spec}': action_type is {obj.action_type!r}; must be one of {', '.join(ACTION_TYPES)}")
    return obj


def build(spec: str, builtin: Iterable[str] = ()) -> Any:
    """The agent a third-party spec names, built with its keyword arguments and checked."""
    ext = resolve(spec, builtin)
    try:
        agent = ext.factory(**ext.kwargs)
    except Exception as exc:  # noqa: BLE001 - the user's constructor, in one line
        raise AgentSpecError(f"agent '{spec}': building it failed: {type(exc).__name__}: {exc}") from None
    return check_agent(agent, spec)

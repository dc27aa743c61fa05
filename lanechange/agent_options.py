"""The CLIs' agent options: ``--agents`` lists, ``--checkpoint`` maps, and the agents built from them
(with every failure reported before anything runs), and where each agent came from."""

from __future__ import annotations

from typing import Any

from lanechange.errors import UsageError, UserError


def agent_list(text: str, what: str = "--agents") -> list[str]:
    """A comma-separated list of agent names (blanks dropped; commas inside a spec's JSON keyword
    arguments do not split); a name given twice is refused (it would count every seed twice)."""
    from agents import split_agent_list

    names = split_agent_list(text, what)
    twice = sorted({a for a in names if names.count(a) > 1})
    if twice:
        raise UsageError(f"{what} names {', '.join(twice)} more than once; give each agent once")
    return names


def checkpoints_by_agent(spec: str | None, agents: list[str]) -> dict[str, str | None]:
    """``--checkpoint`` as a map agent -> model file: one PATH for every agent, or AGENT=PATH pairs
    (each AGENT one of ``agents`` that loads a model)."""
    from agents import LEARNED

    if not spec:
        return {a: None for a in agents}
    if "=" not in spec:
        return {a: spec for a in agents}
    out: dict[str, str | None] = {a: None for a in agents}
    seen: set[str] = set()
    for part in spec.split(","):
        name, _, path = part.partition("=")
        if name.strip() not in out or not path.strip():
            raise UsageError(f"--checkpoint entry '{part}' must be AGENT=PATH with AGENT one of {', '.join(agents)}")
        if name.strip() in seen:
            raise UsageError(f"--checkpoint gives agent '{name.strip()}' more than one model file")
        if name.strip() not in LEARNED:
            raise UsageError(f"--checkpoint names agent '{name.strip()}', which loads no model file")
        seen.add(name.strip())
        out[name.strip()] = path.strip()
    return out


def build_agents(names: list[str], checkpoints: dict[str, str | None], what: str = "agent", device: Any = "cpu") -> dict[str, Any]:
    """Every agent built once, before anything runs (on ``device``, those that choose one: see
    agents.make_agent). An unknown name is refused first; all agents whose model file is missing,
    unreadable or unloadable are then reported together in one error, each with its reason (a
    missing model's text names the command that trains it)."""
    from agents import AgentSpecError, check_agent_name, make_agent

    for name in names:
        check_agent_name(name)
    built, failed = {}, []
    for name in names:
        try:
            built[name] = make_agent(name, checkpoint=checkpoints.get(name), device=device)
        except AgentSpecError:  # a third-party agent that builds no agent: one line, at once
            raise
        except (UserError, FileNotFoundError) as exc:
            failed.append(f"  {name}: {exc}")
        except Exception as exc:  # noqa: BLE001 - a model file a loader cannot read (e.g. SB3's ValueError), named with its agent
            failed.append(f"  {name}: cannot load its model {checkpoints.get(name) or '(the default)'}: {type(exc).__name__}: {exc}")
    if failed:
        raise UsageError(f"{len(failed)} {what}(s) cannot be built; nothing was run:\n" + "\n".join(failed))
    return built


def agent_sources(agents: list[str], built: dict[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    """Where each agent comes from (agents.agent_source), for results.json; with the ``built`` agents,
    also the planning settings of those that have them (``agent.settings.record()``) and the device
    of those that run on a chosen one (``agent.device``, e.g. "cpu" or "cuda:0")."""
    from agents import ON_DEVICE, agent_source

    out = {}
    for name in agents:
        source = agent_source(name)
        agent = (built or {}).get(name)
        settings = getattr(agent, "settings", None)
        if callable(getattr(settings, "record", None)):
            source = {**source, "settings": settings.record()}
        if name in ON_DEVICE and agent is not None:
            source = {**source, "device": str(agent.device)}
        out[name] = source
    return out

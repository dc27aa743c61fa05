"""Running one agent for one episode of one scenario seed: the loop every tool shares."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import torch

from agents import make_agent
from envs import make_env
from lanechange.batching import answer_together, same_weights


def make_agent_env(
    agent_name: str, scenario: str, scenario_config: dict | None = None, render_mode: str | None = None, checkpoint=None, device="cpu"
):
    """The agent (on ``device``, see agents.make_agent), and its env built with the action type the agent needs."""
    agent = make_agent(agent_name, checkpoint=checkpoint, device=device)
    config = {**(scenario_config or {}), "action_type": agent.action_type}
    return agent, make_env(scenario, config, render_mode=render_mode)


def drive(agent, env, seed: int) -> Iterator[dict]:
    """Reset ``env`` with ``seed`` and ``agent`` on it, then let the agent act until the episode ends;
    yields the info after the reset and after every step."""
    obs, info = env.reset(seed=seed)
    agent.reset(env)
    yield info
    done = False
    while not done:
        action = agent.act(env, obs)
        obs, _, terminated, truncated, info = env.step(action)
        yield info
        done = terminated or truncated


def run_episode(agent, env, seed: int, on_step: Callable[[Any, Any, dict], None] | None = None) -> tuple[dict[str, Any], list[dict]]:
    """Run one episode; returns the episode record (metrics, seed, family) and the per-step infos.

    ``on_step(env, agent, info)`` is called after reset and after every step (for rendering).
    """
    infos = []
    for info in drive(agent, env, seed):
        infos.append(info)
        if on_step:
            on_step(env, agent, info)
    return episode_record(agent, env, seed, infos), infos


def episode_record(agent, env, seed: int, infos: list[dict]) -> dict[str, Any]:
    """The record of a finished episode: its seed and family, the metrics of its per-step ``infos``
    and the agent's own episode metrics."""
    from lanechange.metrics import episode_metrics

    extra = agent.episode_metrics() if hasattr(agent, "episode_metrics") else {}
    record = {"seed": int(seed), "family": env.unwrapped.family}
    record.update(episode_metrics(infos, solver_failures=int(extra.get("solver_failures", 0))))
    record.update(extra)
    return record


def run_episodes_together(agents: list, envs: list, seeds: list[int]) -> list[dict[str, Any]]:
    """Episodes stepped side by side (``agents[i]`` on ``envs[i]`` from ``seeds[i]``, :func:`drive_together`),
    their records in that order, as :func:`run_episode` makes them."""
    infos: list[list[dict]] = [[] for _ in seeds]
    for step in drive_together(agents, envs, seeds):
        for kept, info in zip(infos, step, strict=True):
            if info is not None:
                kept.append(info)
    return [episode_record(agent, env, seed, steps) for agent, env, seed, steps in zip(agents, envs, seeds, infos, strict=True)]


def drive_together(agents: list, envs: list, seeds: list[int]) -> Iterator[list[dict | None]]:
    """:func:`drive` of several episodes side by side (``agents[i]`` on ``envs[i]`` from ``seeds[i]``)
    until each has ended: yields each episode's info after the resets and after every step (None for
    an episode that has ended). At each step the predictions and solves the agents ask for
    (``act_requests``, e.g. difflane's) run in as few batches as they allow (lanechange.batching: each
    as its agent gets it alone, up to the last bits); every other agent acts as alone."""
    obs, first = [], []
    for agent, env, seed in zip(agents, envs, seeds, strict=True):
        o, info = env.reset(seed=seed)
        agent.reset(env)
        obs.append(o)
        first.append(info)
    yield first
    running = list(range(len(seeds)))
    while running:
        actions = act_together([agents[i] for i in running], [envs[i] for i in running], [obs[i] for i in running])
        step: list[dict | None] = [None] * len(seeds)
        still = []
        for i, action in zip(running, actions, strict=True):
            obs[i], _, terminated, truncated, step[i] = envs[i].step(action)
            if not (terminated or truncated):
                still.append(i)
        running = still
        yield step


def share_models(agents: list) -> None:
    """Give agents whose predictor models (``model``) hold the same weights, e.g. copies of one model
    file, one of those models, so that their prediction requests share a batch without comparing
    weights at every step (an agent only reads its model in inference)."""
    kept: list[torch.nn.Module] = []
    for agent in agents:
        model = getattr(agent, "model", None)
        if not isinstance(model, torch.nn.Module):
            continue
        same = next((other for other in kept if same_weights(other, model)), None)
        if same is None:
            kept.append(model)
        else:
            agent.model = same


def act_together(agents: list, envs: list, obs: list) -> list:
    """Each agent's action on its env, the requests they make at this step answered together."""
    steps = [_acting(agent, env, o) for agent, env, o in zip(agents, envs, obs, strict=True)]
    actions: list = [None] * len(steps)
    pending: dict[int, Any] = {}
    for i, step in enumerate(steps):
        _advance(step, None, i, pending, actions)
    while pending:
        asking = list(pending)
        answers = answer_together([pending.pop(i) for i in asking])
        for i, answer in zip(asking, answers, strict=True):
            _advance(steps[i], answer, i, pending, actions)
    return actions


def _acting(agent, env, obs) -> Iterator:
    """The agent's action as a generator of its requests: ``act_requests`` where it has one, else
    ``act`` (nothing to share)."""
    if hasattr(agent, "act_requests"):
        return agent.act_requests(env, obs)
    return _at_once(agent, env, obs)


def _at_once(agent, env, obs) -> Iterator:
    return agent.act(env, obs)
    yield  # a generator that asks for nothing


def _advance(step, value, i: int, pending: dict, actions: list) -> None:
    """Send ``value`` (None: start) to agent i's step: its next request goes to ``pending``, its
    action, once it returns one, to ``actions``."""
    try:
        pending[i] = next(step) if value is None else step.send(value)
    except StopIteration as done:
        actions[i] = done.value

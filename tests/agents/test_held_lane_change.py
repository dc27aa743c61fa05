"""difflane's ``hold``: in closed loop, while the lane change of the last executed plan is under way,
the solve starts from that lane's vertex instead of the head's proposal."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from agents.difflane import SolveRecord, held_lane_change
from envs.scene_extraction import scene_from_env
from lanechange.harness import make_agent_env

ALL_LANES = torch.tensor([True, True, True])


def _solve(lane: int, alpha: int) -> SolveRecord:
    return SolveRecord(lane=lane, alpha_init=0, alpha=alpha, converged=True, compliant=True, failed=False)


@pytest.mark.parametrize("alpha", [-1, 1])
def test_a_lane_change_under_way_is_held(alpha):
    assert held_lane_change(_solve(lane=1, alpha=alpha), lane=1, lane_mask=ALL_LANES) == alpha


@pytest.mark.parametrize(
    ("last", "lane", "mask", "why"),
    [
        (None, 1, ALL_LANES, "the episode's first solve"),
        (_solve(1, 0), 1, ALL_LANES, "the last plan kept its lane"),
        (_solve(1, -1), 0, ALL_LANES, "the ego has reached the new lane"),
        (_solve(1, -1), 1, torch.tensor([False, True, True]), "the target lane does not exist here"),
    ],
)
def test_nothing_is_held(last, lane, mask, why):
    assert held_lane_change(last, lane, mask) is None, why


def _second_start(agent_name: str) -> tuple[torch.Tensor, torch.Tensor, int, int | None]:
    """(the head's proposal probabilities, the initial decision) of the second closed-loop solve after
    a first solve whose executed decision is replaced by a lane change (towards a lane that exists,
    the ego still in its lane), that change, and the start the agent records as held (``last_held``,
    what ``bench agent`` re-solves from)."""
    agent, env = make_agent_env(agent_name, "slow-leader", {"duration": 1.0})
    seen = []
    real = agent.from_most_likely

    def from_most_likely(scene, ml):
        out = real(scene, ml)
        seen.append((ml.decision_probs[0], out[2][0]))
        return out

    agent.from_most_likely = from_most_likely
    try:
        obs, _ = env.reset(seed=3)
        agent.reset(env)
        agent.act(env, obs)
        lanes = scene_from_env(env).lane_mask[0]
        change = -1 if bool(lanes[0]) else 1
        agent.solves[-1] = dataclasses.replace(agent.solves[-1], lane=env.unwrapped.vehicle.lane_index[2], alpha=change)
        agent.act(env, obs)
    finally:
        env.close()
    head, start = seen[-1]
    return head, start, change, agent.last_held


def test_the_held_change_is_the_next_start_and_without_hold_the_heads_proposal_is():
    head, start, change, held = _second_start("difflane-teacher-single-start-hold")
    assert torch.equal(start, torch.nn.functional.one_hot(torch.tensor(change + 1), 3).to(start))
    assert not torch.allclose(start, head)  # the head proposed something else: the hold decided
    assert held == change
    head, start, _, held = _second_start("difflane-teacher-single-start")
    torch.testing.assert_close(start, head)
    assert held is None

"""The decision head's quality: confusion matrices and scores, the first-lane-change label, the
closed-loop decision counts of difflane, and the open-loop decision section."""

import dataclasses

import numpy as np
import pytest
import torch
from repo import ROOT

from agents.difflane import DiffLaneAgent, SolveRecord
from agents.dipp import DIPPAgent
from agents.imitation import ILAgent
from lanechange import openloop
from lanechange.data import SceneDataset, decision_from_lanes, decision_label
from lanechange.harness import make_agent_env, run_episode
from lanechange.metrics import (
    AGGREGATE_KEYS,
    DECISION_CLASSES,
    DECISION_KEYS,
    confusion_matrix,
    decision_scores,
    decision_section,
)
from lanechange.report import render_evaluation_report

SHIPPED = ROOT / "models" / "difflane-small.pt"
IL_SHIPPED = ROOT / "models" / "il-small.pt"
OLD_SOLVER_KEYS = {
    "convergence_rate",
    "compliance_rate",
    "solver_failures",
    "olc_rate",
    "plan_collision_rate",
    "plan_collision_from_behind_rate",
    "plan_collision_not_from_behind_rate",
    "plan_red_light_rate",
    "plan_red_light_out_of_reach_rate",
    "plan_road_edge_rate",
    "plan_bound_violation_rate",
}


# ---------------------------------------------------------------- confusion matrix and scores
def test_scores_of_a_hand_example_with_a_class_that_never_occurs():
    # targets: 2 left, 4 keep, no right; one left decided keep, one keep decided right
    target = [-1, -1, 0, 0, 0, 0]
    decided = [-1, 0, 0, 0, 1, 0]
    c = confusion_matrix(target, decided)
    assert c.tolist() == [[1, 1, 0], [0, 3, 1], [0, 0, 0]]
    s = decision_scores(c)
    assert s["n"] == 6 and s["support"] == {"left": 2, "keep": 4, "right": 0}
    assert s["recall"] == {"left": 0.5, "keep": 0.75, "right": None}  # right never a target: n/a, no 0/0
    assert s["precision"] == {"left": 1.0, "keep": 0.75, "right": 0.0}  # right decided once, wrongly
    assert s["balanced_accuracy"] == pytest.approx((0.5 + 0.75) / 2)  # over the classes that occur
    assert s["accuracy"] == pytest.approx(4 / 6)


def test_a_class_never_decided_has_no_precision_and_no_samples_give_no_scores():
    s = decision_scores(confusion_matrix([-1, 0, 1], [0, 0, 0]))
    assert s["precision"] == {"left": None, "keep": pytest.approx(1 / 3), "right": None}
    assert s["recall"] == {"left": 0.0, "keep": 1.0, "right": 0.0} and s["balanced_accuracy"] == pytest.approx(1 / 3)
    empty = decision_scores(confusion_matrix([], []))
    assert empty["n"] == 0 and empty["balanced_accuracy"] is None and empty["accuracy"] is None
    assert set(empty["recall"].values()) == {None}


def test_confusion_matrix_refuses_decisions_outside_the_three_lanes():
    with pytest.raises(ValueError, match=r"target must hold decisions in \{-1, 0, 1\}, got \[2\]"):
        confusion_matrix([2], [0])
    with pytest.raises(ValueError, match="differ in length"):
        confusion_matrix([0, 0], [0])


# ---------------------------------------------------------------- the first-lane-change label
def test_first_lane_change_within_the_horizon_is_the_label():
    late = [0] * 40 + [1] * 10  # a change to the right at step 40 of 50
    back = [0] * 10 + [-1] * 5 + [0] * 35  # to the left and back within the horizon
    none = [0] * 50
    at_once = [-1] * 50
    lanes = np.array([late, back, none, at_once], dtype=np.int8)
    assert decision_label(lanes).tolist() == [1, -1, 0, -1]
    assert decision_from_lanes(lanes).tolist() == [0, 0, 0, -1]  # the stored label: the lane held longest
    assert decision_label(torch.from_numpy(lanes)).tolist() == [1, -1, 0, -1]
    assert decision_label(lanes[0]).shape == ()


# ---------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def episode():
    """A real short difflane episode with the shipped model, with each step's plan_info."""
    agent, env = make_agent_env("difflane", "stalled", {"duration": 2.0}, checkpoint=str(SHIPPED))
    infos = []
    record, steps = run_episode(agent, env, seed=5004, on_step=lambda env, agent, info: infos.append(agent.plan_info))
    env.close()
    return agent, record, steps, infos[1:]  # plan_info after every step (none after the reset)


def test_closed_loop_counts_are_those_of_the_plan_info_of_each_step(episode):
    agent, record, steps, plan_infos = episode
    assert len(plan_infos) == record["steps"] == 20
    proposed = [int(np.argmax(p.decision_init)) - 1 for p in plan_infos]  # difflane starts from its head's decision
    executed = [p.alpha for p in plan_infos]
    assert len(set(executed)) > 1 and proposed != executed  # the episode tells the two apart
    lanes = [info["lane_index"] for info in steps[:-1]]  # the lane at each solve
    changes = [int(np.sign(b - a)) for a, b in zip(lanes[:-1], lanes[1:], strict=True) if b != a]
    assert changes and record["lane_changes_started_left"] == changes.count(-1) and record["lane_changes_started_right"] == changes.count(1)
    for i, c in enumerate(DECISION_CLASSES):
        assert record[f"decision_proposed_{c}"] == sum(a == i - 1 for a in proposed)
        assert record[f"decision_executed_{c}"] == sum(a == i - 1 for a in executed)
        steps = [t for t, a in enumerate(executed) if a == i - 1]
        if steps:
            assert record[f"decision_agreement_{c}"] == pytest.approx(sum(proposed[t] == executed[t] for t in steps) / len(steps))
        else:
            assert f"decision_agreement_{c}" not in record
    assert sum(record[f"decision_proposed_{c}"] for c in DECISION_CLASSES) == 20


def test_existing_episode_keys_are_untouched_by_the_decision_keys(episode):
    agent, record, steps, _ = episode
    new = {k for k in record if k in DECISION_KEYS}
    assert new and not new & {ep_key for ep_key, _ in AGGREGATE_KEYS.values()}
    expected_old = {"seed", "family", "steps", "offroad"} | {ep_key for ep_key, _ in AGGREGATE_KEYS.values()}
    optional = ("olc_rate", "penalty_fallback_rate", "braking_fallback_rate")
    conditional = {k for k in optional if k not in record}  # keys some agents or episodes lack
    assert set(record) - new == expected_old - conditional
    # the solver statistics are what they were without any proposal recorded
    plain = [dataclasses.replace(r, proposed=None) for r in agent.solves]
    agent_plain = DiffLaneAgent(SHIPPED)
    agent_plain.solves = plain
    assert agent_plain.episode_metrics() == {k: v for k, v in agent.episode_metrics().items() if k not in DECISION_KEYS}
    assert set(agent_plain.episode_metrics()) <= OLD_SOLVER_KEYS


def test_lane_change_counts_on_scripted_solves():
    # (lane, alpha_init, alpha, proposed): a change to the left the optimizer made against the head's
    # 'keep', then a change to the right the head proposed
    steps = [(1, 0, 0, 0), (1, 0, -1, 0), (1, -1, -1, -1), (0, 0, 0, 0), (0, 1, 1, 1), (1, 0, 0, 0)]
    agent = DiffLaneAgent(SHIPPED)
    agent.solves = [SolveRecord(lane, a0, a, True, True, False, proposed=p) for lane, a0, a, p in steps]
    m = agent.episode_metrics()
    assert m["olc_rate"] == 0.5
    assert m["lane_changes_started_left"] == 1 and m["lane_changes_started_right"] == 1
    assert m["lane_change_proposed_rate"] == 0.5  # the left change started at step 1, proposed keep
    assert (m["decision_proposed_left"], m["decision_proposed_keep"], m["decision_proposed_right"]) == (1, 4, 1)
    assert (m["decision_executed_left"], m["decision_executed_keep"], m["decision_executed_right"]) == (2, 3, 1)
    assert m["decision_agreement_left"] == 0.5 and m["decision_agreement_keep"] == 1.0 and m["decision_agreement_right"] == 1.0


def test_the_head_proposal_is_recorded_before_the_variant_zeroes_the_initial_decision():
    agent = DiffLaneAgent(SHIPPED, decision_init=False)
    scene = _first_scene()
    _, _, d0 = agent.predict(scene)
    head = agent.model(scene).most_likely().decision_probs.argmax(-1) - 1
    assert d0[0].tolist() == [0.0, 1.0, 0.0] and torch.equal(agent.head_decision, head)


def _first_scene():
    from envs.scene_extraction import scene_from_env

    _, env = make_agent_env("difflane", "slow-leader", {"duration": 2.0}, checkpoint=str(SHIPPED))
    env.reset(seed=5004)
    scene = scene_from_env(env)
    env.close()
    return scene


def test_closed_loop_section_totals_the_episodes_and_says_n_a_for_a_class_never_executed():
    def ep(proposed, executed, agreement, left, right, rate=None):
        e = {f"decision_proposed_{c}": float(v) for c, v in zip(DECISION_CLASSES, proposed, strict=True)}
        e.update({f"decision_executed_{c}": float(v) for c, v in zip(DECISION_CLASSES, executed, strict=True)})
        e.update({f"decision_agreement_{c}": v for c, v in agreement.items()})
        e.update(lane_changes_started_left=float(left), lane_changes_started_right=float(right))
        if rate is not None:
            e["lane_change_proposed_rate"] = rate
        return e

    episodes = [
        ep((0, 10, 0), (2, 8, 0), {"left": 0.0, "keep": 1.0}, 1, 0, 0.0),
        ep((1, 9, 0), (3, 7, 0), {"left": 1 / 3, "keep": 1.0}, 1, 0, 1.0),
    ]
    lines = decision_section({"idm": {"episodes": [{"seed": 1}]}, "difflane": {"episodes": episodes}})
    assert "| difflane | left | 1 | 5 | 20.0% (1 of 5) | 2 |" in lines
    assert "| difflane | keep | 19 | 15 | 100.0% (15 of 15) |  |" in lines
    assert "| difflane | right | 0 | 0 | n/a | 0 |" in lines
    assert "- difflane: the head proposed 1 of its 2 lane changes at the step they started." in lines
    assert not any("| idm |" in line for line in lines)
    assert decision_section({"idm": {"episodes": [{"seed": 1}]}}) == []
    doc = {
        "scenario": "mixed",
        "episodes": 2,
        "seed": 5000,
        "command": "c",
        "git_commit": "g",
        "lanechange_version": "v",
        "errors": [],
        "results": {"difflane": {"episodes": episodes, "aggregate": {}}},
    }
    assert "## Decision head (closed loop)" in render_evaluation_report(doc)


# ---------------------------------------------------------------- open loop
def test_open_loop_decision_scores_are_those_of_the_head_the_plan_and_both_labels(tiny_dataset):
    data = SceneDataset(tiny_dataset / "val", verify_hash=False)
    built = {
        "difflane": DiffLaneAgent(SHIPPED),
        "il": ILAgent(IL_SHIPPED),
        "dipp": DIPPAgent(),
    }
    results = openloop.open_loop(built, data, batch_size=6, max_batches=1)
    batch = next(data.batches(6))
    agent = DiffLaneAgent(SHIPPED)
    head = (agent.model(batch.scene).most_likely().decision_probs.argmax(-1) - 1).tolist()
    optimized = agent.plan_batch(batch).alpha_star.tolist()
    labels = {"expert_alpha": batch.expert_alpha.tolist(), "first_change": decision_label(batch.expert_lanes).tolist()}
    d = results["difflane"]["decision"]
    for name, label in labels.items():
        assert d["predicted"][name]["confusion"] == confusion_matrix(label, head).tolist()
        assert d["optimized"][name]["confusion"] == confusion_matrix(label, optimized).tolist()
        assert d["predicted"][name]["n"] == 6
    assert d["optimized_vs_predicted"]["confusion"] == confusion_matrix(head, optimized).tolist()
    assert set(d["predicted"]) == set(labels)  # no teacher's label in this data, so no row for it
    il = results["il"]["decision"]  # no optimizer: its decision is its head's
    assert il["predicted"] == il["optimized"] and np.trace(np.array(il["optimized_vs_predicted"]["confusion"])) == 6
    assert "decision" not in results["dipp"]  # its lane is given, not decided
    for r in results.values():  # the aggregate keeps its keys
        assert set(r["aggregate"]) <= set(openloop.OPEN_LOOP_KEYS) and "decision_accuracy" in r["aggregate"]
    lines = openloop.decision_report_lines(results)
    assert "### difflane" in lines and "### il" in lines and "### dipp" not in lines
    sc = d["predicted"]["expert_alpha"]
    confusion = "; ".join(" ".join(str(v) for v in row) for row in sc["confusion"])
    assert any(line.startswith(f"| head vs `expert_alpha` | [{confusion}] |") for line in lines)
    assert openloop.decision_report_lines({"dipp": results["dipp"]}) == []

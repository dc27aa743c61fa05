"""lanechange.paired: per-seed differences between two evaluations, and its refusals."""

import json

import pytest
from cli_checks import refusal

from lanechange import paired


def _results(path, agent, progress, collision):
    episodes = [{"seed": 100 + i, "progress_m": p, "collision": c} for i, (p, c) in enumerate(zip(progress, collision, strict=True))]
    path.write_text(json.dumps({"results": {agent: {"episodes": episodes}}}))
    return f"{path}:{agent}"


def test_a_shift_on_every_seed_is_real_and_noise_around_zero_is_not(tmp_path):
    rng = [3.0, -2.0, 1.0, -1.0, 2.0, -3.0, 0.5, -0.5, 1.5, -1.5] * 3
    a = _results(tmp_path / "a.json", "x", [500.0 + 10 * i for i in range(30)], [0] * 30)
    b = _results(tmp_path / "b.json", "x", [510.0 + 10 * i + r for i, r in enumerate(rng)], [int(i == 4) for i in range(30)])
    (_, sa), (_, sb) = paired.load_side(a), paired.load_side(b)
    out = paired.compare_sides(sa, sb, ("progress_m", "collision"))
    progress, collision = out["metrics"]["progress_m"], out["metrics"]["collision"]
    assert out["seeds"] == 30 and not out["identical"]
    assert progress["diff"] == pytest.approx(10.0) and progress["real"] and progress["ci95"][0] > 8 and progress["ci95"][1] < 12
    assert not collision["real"] and collision["ci95"][0] <= 0 <= collision["ci95"][1]


def test_identical_evaluations_differ_by_exactly_zero(tmp_path):
    a = _results(tmp_path / "a.json", "x", [500.0, 620.0, 580.0], [0, 1, 0])
    out = paired.compare_sides(paired.load_side(a)[1], paired.load_side(a)[1], ("progress_m",))
    assert out["identical"] and out["metrics"]["progress_m"]["diff"] == 0 and out["metrics"]["progress_m"]["ci95"] == [0, 0]


def test_only_shared_seeds_are_paired(tmp_path):
    a = _results(tmp_path / "a.json", "x", [500.0, 600.0, 700.0], [0, 0, 0])
    b = json.loads((tmp_path / "a.json").read_text())
    b["results"]["x"]["episodes"] = b["results"]["x"]["episodes"][1:]
    (tmp_path / "b.json").write_text(json.dumps(b))
    out = paired.compare_sides(paired.load_side(a)[1], paired.load_side(f"{tmp_path / 'b.json'}:x")[1], ("progress_m",))
    assert out["seeds"] == 2 and out["identical"]


def test_bad_sides_are_one_line(tmp_path):
    a = _results(tmp_path / "a.json", "x", [500.0], [0])
    assert "RESULTS_JSON:AGENT" in refusal(paired.main, ["nocolon", a])
    assert "no results file" in refusal(paired.main, [f"{tmp_path / 'missing.json'}:x", a])
    assert "no episodes of agent 'y'" in refusal(paired.main, [f"{tmp_path / 'a.json'}:y", a])
    (tmp_path / "bad.json").write_text("{not json")
    assert "not a readable results.json" in refusal(paired.main, [f"{tmp_path / 'bad.json'}:x", a])


def test_keys_one_side_lacks_are_listed_and_identity_holds_on_the_shared_ones(tmp_path):
    a = _results(tmp_path / "a.json", "x", [500.0, 600.0], [0, 1])
    newer = json.loads((tmp_path / "a.json").read_text())
    for ep in newer["results"]["x"]["episodes"]:
        ep["lane_changes_started_left"] = 2  # a metric a newer version records
    (tmp_path / "b.json").write_text(json.dumps(newer))
    side_a, side_b = paired.load_side(a)[1], paired.load_side(f"{tmp_path / 'b.json'}:x")[1]
    out = paired.compare_sides(side_a, side_b, ("progress_m",))
    assert out["identical"] and out["only_a"] == [] and out["only_b"] == ["lane_changes_started_left"]
    newer["results"]["x"]["episodes"][1]["progress_m"] = 600.5  # a shared value differs
    (tmp_path / "b.json").write_text(json.dumps(newer))
    assert not paired.compare_sides(side_a, paired.load_side(f"{tmp_path / 'b.json'}:x")[1], ("progress_m",))["identical"]


def test_an_agent_spec_with_colons_is_one_agent(tmp_path):
    spec = 'agents.difflane:DiffLaneAgent{"starts":"predicted","name":"x"}'
    side = _results(tmp_path / "a.json", spec, [500.0, 600.0], [0, 0])
    assert side == f"{tmp_path / 'a.json'}:{spec}"
    assert sorted(paired.load_side(side)[1]) == [100, 101]


def test_a_journal_side_pairs_its_finished_episodes_with_a_results_file(tmp_path):
    from lanechange.journal import JOURNAL_RECORD_KEYS

    a = _results(tmp_path / "a.json", "x", [500.0, 600.0, 700.0], [0, 0, 0])
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"agents": ["x", "y"], "seed": 100, "episodes": 3}))
    full = dict.fromkeys(JOURNAL_RECORD_KEYS, 0)
    lines = [
        {**full, "agent": "x", "seed": 100, "progress_m": 500.0, "collision": 0},
        {**full, "agent": "y", "seed": 100, "progress_m": 1.0, "collision": 1},  # another agent
        {"agent": "x", "seed": 101, "error": "boom"},  # a failed episode
        {**full, "agent": "x", "seed": 102, "progress_m": 759.0, "collision": 0},
    ]
    journal = run / "episodes.jsonl"
    journal.write_text("\n".join(json.dumps(r) for r in lines) + '\n{"agent": "x", "se')  # the last line cut short
    side = paired.load_side(f"{journal}:x")[1]
    assert sorted(side) == [100, 102] and "agent" not in side[100]
    out = paired.compare_sides(paired.load_side(a)[1], side, ("progress_m",))
    progress = out["metrics"]["progress_m"]
    # one seed equal, one a whole different episode: the largest per-seed difference says which
    assert out["seeds"] == 2 and not out["identical"] and progress["max_abs"] == 59.0 and progress["diff"] == 29.5
    journal.write_text("\n".join(json.dumps(r) for r in lines) + "\n")  # the refusals below, each one line, without the cut line's note
    assert "no finished episodes of agent 'z' (its run's agents: x, y)" in refusal(paired.main, [f"{journal}:z", a])
    assert "no journal at" in refusal(paired.main, [f"{run / 'missing.jsonl'}:x", a])
    assert "no run.json beside" in refusal(paired.main, [f"{tmp_path / 'episodes.jsonl'}:x", a])
    (run / "episodes.jsonl").write_text(json.dumps({**full, "agent": "x", "seed": 7}) + "\n")  # not a seed of the run
    assert "outside this run's seeds 100..102" in refusal(paired.main, [f"{journal}:x", a])


def test_an_agent_given_by_a_spec_is_found_by_the_name_in_its_spec(tmp_path):
    spec = 'agents.difflane:DiffLaneAgent{"replan_every": 5, "name": "difflane-r5"}'
    twin = 'agents.difflane:DiffLaneAgent{"replan_every": 1, "name": "difflane-r5"}'
    _results(tmp_path / "a.json", spec, [500.0, 600.0], [0, 0])
    _, by_name = paired.load_side(f"{tmp_path / 'a.json'}:difflane-r5")
    _, by_spec = paired.load_side(f"{tmp_path / 'a.json'}:{spec}")
    assert by_name == by_spec and sorted(by_name) == [100, 101]
    assert "(it has: difflane-r5)" in refusal(paired.main, [f"{tmp_path / 'a.json'}:other", f"{tmp_path / 'a.json'}:difflane-r5"])
    doc = json.loads((tmp_path / "a.json").read_text())
    doc["results"][twin] = doc["results"][spec]
    (tmp_path / "b.json").write_text(json.dumps(doc))
    both = [f"{tmp_path / 'b.json'}:difflane-r5", f"{tmp_path / 'a.json'}:difflane-r5"]
    assert "names 2 of the run's agents" in refusal(paired.main, both)

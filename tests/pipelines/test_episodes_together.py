"""Episodes stepped side by side (lanechange.harness.run_episodes_together), their predictions and
solves in one batch each: the records are those of one episode at a time (up to rounding: a batch's
matrix products round otherwise), and evaluate's chunks keep that."""

import json

import pytest
import torch

from lanechange import evaluate, harness
from lanechange.harness import make_agent_env, run_episode, run_episodes_together
from lanechange.model.prediction_requests import PredictRequest
from lanechange.planner import requests

SHORT = {"duration": 3.0}
SEEDS = [5000, 5001, 5002]


@pytest.fixture(autouse=True)
def one_thread():
    """Batch-1 inference on one thread, as evaluate's workers run it."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("name", ["difflane", "difflane-replan-1s", "dipp", "difflane-single-start", "idm"])
def test_episodes_side_by_side_give_the_records_of_one_at_a_time(name, monkeypatch):
    asked, solved, predicted = [], [], []
    solve_requests, solve = requests.solve_requests, requests.SolveRequest.solve
    predict = PredictRequest.answer

    def counted_requests(these):
        asked.append(len(these))
        return solve_requests(these)

    def counted_solve(request):
        solved.append(request.scene.batch_size)
        return solve(request)

    def counted_prediction(request):
        predicted.append(request.scene.batch_size)
        return predict(request)

    monkeypatch.setattr(requests, "solve_requests", counted_requests)
    monkeypatch.setattr(requests.SolveRequest, "solve", counted_solve)
    monkeypatch.setattr(PredictRequest, "answer", counted_prediction)
    pairs = [make_agent_env(name, "interactive", SHORT) for _ in SEEDS]
    together = run_episodes_together([a for a, _ in pairs], [e for _, e in pairs], SEEDS)
    asked_together, solved_together = sum(asked), len(solved)
    passes, scenes_predicted = len(predicted), sum(predicted)
    agent, env = make_agent_env(name, "interactive", SHORT)
    alone = [run_episode(agent, env, seed)[0] for seed in SEEDS]
    assert [r["seed"] for r in together] == SEEDS
    if name == "idm":
        assert not asked and not solved and not predicted  # an agent without act_requests acts on its own
        assert together == alone
        return
    assert max(asked) == len(SEEDS) and solved_together < asked_together and max(solved) == len(SEEDS)
    assert max(predicted) == len(SEEDS) and passes < scenes_predicted  # one forward pass a step
    assert (name == "difflane-replan-1s") == (asked_together < 30)  # it solves once a second
    for row_together, row_alone in zip(together, alone, strict=True):  # a batch rounds otherwise, and the
        assert _exact(row_together) == _exact(row_alone)  # closed loop carries it on: the same decisions...
        assert _numbers(row_together) == pytest.approx(_numbers(row_alone), rel=1e-4, abs=1e-3)  # ...and numbers


def _numbers(record: dict) -> dict:
    """The record's real-valued fields."""
    return {k: v for k, v in record.items() if isinstance(v, float)}


def _exact(record: dict) -> dict:
    """The record's other fields: counts, flags, the seed and the family."""
    return {k: v for k, v in record.items() if not isinstance(v, float)}


def test_an_episode_that_fails_among_others_is_the_only_one_lost(monkeypatch):
    real = harness.run_episode

    def crashing(agent, env, seed, *rest, **kw):
        if seed == SEEDS[1]:
            raise RuntimeError("boom")
        return real(agent, env, seed, *rest, **kw)

    def together_fails(*args, **kw):
        raise RuntimeError("boom among others")

    monkeypatch.setattr(harness, "run_episode", crashing)
    monkeypatch.setattr(harness, "run_episodes_together", together_fails)
    evaluate._CACHE.clear()
    out = evaluate._task(("difflane", "interactive", json.dumps(SHORT, sort_keys=True), tuple(SEEDS), None, "cpu"))
    assert [r["seed"] for r in out] == SEEDS
    assert [("error" in r) for r in out] == [False, True, False] and "RuntimeError: boom" in out[1]["error"]


@pytest.mark.parametrize(("together", "sizes"), [(8, [8, 8, 8, 6]), (7, [7, 7, 7, 7, 2]), (1, [1] * 28)])
def test_an_agents_seeds_go_to_the_workers_in_blocks_fixed_by_the_seeds(together, sizes):
    done = {("a", 101), ("a", 102)} | {("b", s) for s in range(100, 110)}  # finished before
    tasks = evaluate.episode_tasks(["a", "b"], range(100, 130), done, {"a": together})
    blocks = [seeds for a, seeds in tasks if a == "a"]
    assert [len(b) for b in blocks] == sizes
    assert blocks[0][:3] == ((100, 101, 102) if together > 1 else (100,))  # a block with done seeds runs whole
    assert [seeds for a, seeds in tasks if a == "b"] == [(s,) for s in range(110, 130)]  # not side by side: one each
    finished = done | {("a", s) for s in range(116, 124)}  # a whole block done is left out
    assert evaluate.episode_tasks(["a"], range(100, 130), finished, {"a": 8})[2:] == [("a", tuple(range(124, 130)))]


def test_a_resumed_run_steps_each_block_beside_the_same_episodes(tmp_path, capsys):
    args = ["--agents", "difflane", "--scenario", "interactive", "--episodes", "4", "--seed", "5000", "--scenario-config"]
    args += [json.dumps(SHORT), "--episodes-together", "2", "--out", str(tmp_path / "r")]
    assert evaluate.main(args) == 0
    first = json.loads((tmp_path / "r" / "results.json").read_text())
    assert first["episodes_together"] == {"difflane": 2}
    journal = tmp_path / "r" / "episodes.jsonl"
    journal.write_text(journal.read_text().splitlines()[0] + "\n")  # as if stopped after one episode
    assert evaluate.main(args) == 0
    again = json.loads((tmp_path / "r" / "results.json").read_text())
    assert "resuming: 1 episodes" in capsys.readouterr().err and again["episode_wall"]["difflane"]["episodes"] == 3
    assert again["results"] == first["results"] and len(journal.read_text().splitlines()) == 4

import json
import shlex
import shutil
import subprocess
import sys

import pytest
from cli_checks import refusal

from lanechange import agent_options, evaluate, provenance
from lanechange.metrics import AGGREGATE_KEYS, CORE_KEYS, aggregate, bootstrap_ci, episode_metrics, summary

SHORT = '{"duration": 3.0}'


def _args(out, *extra) -> list[str]:
    return [
        "--agents",
        "idm",
        "--scenario",
        "mixed",
        "--episodes",
        "4",
        "--seed",
        "1000",
        "--out",
        str(out),
        "--scenario-config",
        SHORT,
        *extra,
    ]


def _run(tmp_path, name, *extra):
    out = tmp_path / name
    code = evaluate.main(_args(out, *extra))
    assert code == 0
    return json.loads((out / "results.json").read_text()), out


def test_results_schema_and_identical_aggregates_across_runs_and_workers(tmp_path):
    a, out = _run(tmp_path, "a")
    b, _ = _run(tmp_path, "b", "--workers", "2")
    agg = a["results"]["idm"]["aggregate"]
    assert set(CORE_KEYS) <= set(agg) and not any(k.startswith("convergence") for k in agg)
    episodes = a["results"]["idm"]["episodes"]
    for key in CORE_KEYS:  # each is the mean over the four episodes of its per-episode value
        values = [float(e[AGGREGATE_KEYS[key][0]]) for e in episodes]
        assert agg[key]["n"] == 4 and agg[key]["mean"] == pytest.approx(sum(values) / 4), key
        assert agg[key]["ci95"][0] <= agg[key]["mean"] <= agg[key]["ci95"][1], key
    assert agg == b["results"]["idm"]["aggregate"]
    assert [e["seed"] for e in a["results"]["idm"]["episodes"]] == [1000, 1001, 1002, 1003]
    report = (out / "report.md").read_text()
    assert "| idm |" in report and "collision_rate" in report


def test_report_from_rewrites_the_report_of_a_run_with_its_family_tables(tmp_path):
    doc, out = _run(tmp_path, "a")
    assert {e["family"] for e in doc["results"]["idm"]["episodes"]} == {"slow_leader", "stalled"}
    report = (out / "report.md").read_text()
    assert "## Per scenario family" in report and "| row | slow_leader ↑ | stalled ↑ |" in report
    (out / "report.md").unlink()
    assert evaluate.main(["--report-from", str(out)]) == 0
    again = (out / "report.md").read_text().splitlines()
    said = [line for line in again if line.startswith("Report rendered again from results.json")]
    assert len(said) == 1 and f"`python -m lanechange.evaluate --report-from {out}`" in said[0]
    assert [line for line in again if line not in said] == report.splitlines()  # the run's report, and that line
    assert json.loads((out / "results.json").read_text()) == doc  # the results are not touched
    with pytest.raises(evaluate.UsageError, match="nowhere is missing; give the folder of a run"):
        evaluate.main(["--report-from", str(tmp_path / "nowhere")])
    (out / "results.json").write_text("{")
    with pytest.raises(evaluate.UsageError, match="is not valid JSON"):
        evaluate.main(["--report-from", str(out)])


def test_interrupted_run_resumes_from_its_journal(tmp_path, capsys):
    first, out = _run(tmp_path, "r")
    assert shlex.split(first["command"]) == ["python", "-m", "lanechange.evaluate", *_args(out)]  # the JSON config, quoted
    journal = out / "episodes.jsonl"
    lines = journal.read_text().splitlines()
    journal.write_text("\n".join(lines[:2]) + "\n")  # as if killed after two episodes
    (out / "results.json").unlink()
    again, _ = _run(tmp_path, "r")
    assert "resuming: 2 episodes" in capsys.readouterr().err
    assert again["results"]["idm"]["aggregate"] == first["results"]["idm"]["aggregate"]
    assert again["results"]["idm"]["episodes"] == first["results"]["idm"]["episodes"]
    assert again["episode_wall"]["idm"]["episodes"] == 2  # only the episodes this run drove are timed


def test_the_wall_time_of_each_agents_episodes_is_reported_but_kept_out_of_the_episodes(tmp_path):
    doc, out = _run(tmp_path, "w")
    episodes = doc["results"]["idm"]["episodes"]
    wall = doc["episode_wall"]["idm"]
    assert wall["episodes"] == 4 and wall["steps"] == sum(e["steps"] for e in episodes) and wall["seconds"] > 0
    journal = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(journal) == 4 and not any("episode_s" in r for r in journal + episodes)  # re-runs stay identical
    line = next(line for line in (out / "report.md").read_text().splitlines() if line.startswith("Wall time per episode"))
    assert f"idm {wall['seconds'] / 4:.1f} s (" in line and "100%" in line


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished four-episode run: its results.json document and its folder (copy it to change it)."""
    return _run(tmp_path_factory.mktemp("finished"), "run")


def _with_journal(finished, tmp_path, lines: list[str], end: str = "\n"):
    """A copy of the finished run whose journal holds ``lines``; returns the copy and its journal."""
    out = tmp_path / "run"
    shutil.copytree(finished[1], out)
    (out / "results.json").unlink()
    journal = out / "episodes.jsonl"
    journal.write_text("\n".join(lines) + end)
    return out, journal


def _lines(finished) -> list[str]:
    return (finished[1] / "episodes.jsonl").read_text().splitlines()


def test_a_journal_cut_in_the_middle_of_its_last_line_is_resumed(finished, tmp_path, capsys):
    lines = _lines(finished)
    out, journal = _with_journal(finished, tmp_path, [*lines[:2], lines[2][:25]], end="")  # killed while writing line 3
    again, _ = _run(tmp_path, "run")
    err = capsys.readouterr().err
    assert f"dropped line 3 of {journal}: cut short" in err and "resuming: 2 episodes" in err
    assert again["results"] == finished[0]["results"]
    assert len(journal.read_text().splitlines()) == 4 and all(json.loads(line) for line in journal.read_text().splitlines())


def test_repeated_records_in_the_journal_count_once(finished, tmp_path, capsys):
    lines = _lines(finished)
    _with_journal(finished, tmp_path, lines + lines)
    again, _ = _run(tmp_path, "run")
    err = capsys.readouterr().err
    assert "ignored 4 repeated record(s)" in err and "resuming: 4 episodes" in err
    assert again["results"] == finished[0]["results"]
    assert again["results"]["idm"]["aggregate"]["collision_rate"]["n"] == 4


def _changed(line: str, **fields) -> str:
    return json.dumps({**json.loads(line), **fields})


@pytest.mark.parametrize(
    "bad, message",
    [
        (lambda line: "{not json", "line 2 is not a journal record (Expecting"),
        (lambda line: b"\xff\xfe".decode("latin-1"), "line 2 is not a journal record"),
        (lambda line: "[1, 2]", "line 2 is not a JSON object"),
        (lambda line: _changed(line, agent="ppo"), "line 2 has agent 'ppo', not one of this run's (idm)"),
        (lambda line: _changed(line, seed=5), "line 2 has seed 5, outside this run's seeds 1000..1003"),
        (lambda line: json.dumps({"agent": "idm", "seed": 1003}), "line 2 lacks family, steps, collision"),
        (lambda line: _changed(line, progress_m=-1.0), "line 2 is a second, different record of agent idm seed 1000"),
    ],
)
def test_a_journal_line_that_is_no_record_of_the_run_is_refused_with_file_and_line(finished, tmp_path, bad, message):
    lines = _lines(finished)
    out, journal = _with_journal(finished, tmp_path, [lines[0], bad(lines[0]), *lines[1:]])
    before = journal.read_bytes()
    line = refusal(evaluate.main, _args(out))
    assert f"{journal} {message}" in line and "remove that line to keep the other episodes, or the file to start afresh" in line
    assert journal.read_bytes() == before and not (out / "results.json").exists()  # nothing rewritten, nothing run


def test_an_unreadable_run_key_starts_afresh(finished, tmp_path, capsys):
    out, _ = _with_journal(finished, tmp_path, _lines(finished))
    (out / "run.json").write_text('{"scenario": "mi')
    again, _ = _run(tmp_path, "run")
    err = capsys.readouterr().err
    assert "run.json is unreadable" in err and "starting afresh" in err and "resuming" not in err
    assert again["results"] == finished[0]["results"]


def test_a_journal_from_other_code_is_not_resumed(tmp_path, capsys, monkeypatch):
    _, out = _run(tmp_path, "r")
    monkeypatch.setattr(provenance, "git_commit", lambda: "another-commit")
    _run(tmp_path, "r")
    err = capsys.readouterr().err
    assert "resuming" not in err and "starting afresh" in err


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "lanechange.evaluate", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--agents", "nobody"], "unknown agent 'nobody'; valid: idm"),
        (["--scenario", "autobahn"], "unknown scenario 'autobahn'; valid: slow-leader"),
        (["--scenario-config", '{"lanes_count": 9}'], "'lanes_count' must be an integer from 2 to 5"),
        (["--scenario-config", '{"lane": 2}'], "unknown scenario config key(s) ['lane']; valid keys:"),
        (["--scenario-config", "{oops"], "--scenario-config is not valid JSON"),
        (["--out", "/proc/forbidden"], "cannot write to output directory"),
    ],
)
def test_bad_input_gives_one_clear_line_and_no_traceback(args, message):
    res = _cli("--episodes", "1", *args)
    assert res.returncode == 2
    assert message in res.stderr
    assert "Traceback" not in res.stderr


def test_episode_metrics_from_infos():
    base = {
        "x": 0.0,
        "speed": 10.0,
        "lon_acc": 1.0,
        "lat_acc": -0.5,
        "lane_index": 1,
        "speeding": False,
        "crashed": False,
        "offroad": False,
        "red_light_violation": False,
        "relevant_gaps_m": [20.0, 35.0],
    }
    infos = [base, {**base, "x": 1.0}, {**base, "x": 2.0, "lane_index": 0, "speeding": True, "relevant_gaps_m": []}]
    m = episode_metrics(infos)
    assert m["progress_m"] == 2.0 and m["lane_changes"] == 1 and m["speeding_rate"] == 0.5
    assert m["safety_index"] == pytest.approx(2.0)  # the step without a relevant agent has no value, not a cap's
    assert m["acc_mps2"] == 1.0 and m["lat_acc_mps2"] == 0.5 and m["completed"] == 1.0
    assert episode_metrics(infos, solver_failures=1)["completed"] == 0.0


def test_safety_index_scores_the_nearest_relevant_agent_without_rewarding_an_empty_road_or_a_standstill():
    from lanechange.metrics import safety_index, step_safety_index

    assert step_safety_index([30.0, 12.0], speed_mps=6.0) == pytest.approx(2.0)  # the nearest agent decides
    assert step_safety_index([], speed_mps=20.0) is None  # empty road: no value
    assert step_safety_index([5.0], speed_mps=0.2) is None  # standstill: undefined, not 25 s
    assert step_safety_index([5.0], speed_mps=10.0, crashed=True) == 0.0
    assert step_safety_index([-1.0], speed_mps=10.0) == 0.0  # overlapping bumpers
    assert safety_index([None, 1.0, 3.0, None]) == pytest.approx(2.0)
    assert safety_index([None, None]) is None
    crash = [
        {
            "x": 0.0,
            "speed": 10.0,
            "lon_acc": 0.0,
            "lat_acc": 0.0,
            "lane_index": 1,
            "speeding": False,
            "crashed": False,
            "offroad": False,
            "red_light_violation": False,
            "relevant_gaps_m": [40.0],
        }
    ]
    crash.append({**crash[0], "x": 1.0})
    crash.append({**crash[0], "x": 2.0, "crashed": True, "relevant_gaps_m": [0.0]})
    assert episode_metrics(crash)["safety_index"] == pytest.approx(2.0)  # (4 + 0) / 2: the collision counts


def test_bootstrap_interval_is_deterministic_and_brackets_the_mean():
    vals = [0, 0, 1, 0, 1, 1, 0, 0, 0, 1] * 5
    lo, hi = bootstrap_ci(vals)
    assert (lo, hi) == bootstrap_ci(vals)
    assert lo < 0.4 < hi and hi - lo < 0.35
    assert bootstrap_ci([3.0, 3.0]) == (3.0, 3.0)
    agg = aggregate([{"seed": 1, "collision": 1.0, "custom_rate": 0.5}, {"seed": 2, "collision": 0.0, "custom_rate": 1.0}])
    assert agg["collision_rate"]["mean"] == 0.5 and agg["custom_rate"]["mean"] == 0.75 and "seed" not in agg
    assert agg["custom_rate"] == summary([0.5, 1.0]) == {"mean": 0.75, "ci95": list(bootstrap_ci([0.5, 1.0])), "n": 2}


def test_open_loop_aggregates_are_the_plain_per_sample_summary(monkeypatch):
    """Batches of 2 and 1 samples: each sample weighs the same (the mean is 3, not the batch means' 3.75)."""
    from types import SimpleNamespace

    import torch

    import lanechange.openloop as ol

    batches = [SimpleNamespace(scene=None, expert_alpha=torch.tensor(v)) for v in ([1.0, 2.0], [6.0])]

    class Data:
        def __len__(self) -> int:
            return 3

        def batches(self, size):
            return iter(batches)

    plan = SimpleNamespace(trajectory=None, controls=None, alpha_star=None)
    monkeypatch.setattr(ol, "plan_batch", lambda agent, batch: (plan, None))  # no predictions
    monkeypatch.setattr(ol, "open_loop_metrics", lambda *a: {"plan_err_1s": a[-1], "collision": (a[-1] > 1.5).float()})
    agg = ol.open_loop({"a": object()}, Data(), batch_size=2)["a"]["aggregate"]
    assert agg["plan_err_1s"] == summary([1.0, 2.0, 6.0]) and agg["plan_err_1s"]["mean"] == 3.0
    assert agg["collision_rate"] == summary([0.0, 1.0, 1.0]) and set(agg) == {"plan_err_1s", "collision_rate"}


def test_checkpoint_option_maps_models_to_agents():
    assert agent_options.checkpoints_by_agent(None, ["idm", "difflane"]) == {"idm": None, "difflane": None}
    assert agent_options.checkpoints_by_agent("m.pt", ["difflane", "il-opt"]) == {"difflane": "m.pt", "il-opt": "m.pt"}
    assert agent_options.checkpoints_by_agent("ppo=p.zip,difflane=d.pt", ["idm", "ppo", "difflane"]) == {
        "idm": None,
        "ppo": "p.zip",
        "difflane": "d.pt",
    }
    with pytest.raises(evaluate.UsageError, match="AGENT=PATH with AGENT one of idm"):
        agent_options.checkpoints_by_agent("dipp=x.pt", ["idm"])


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as fh:
            return not any(line.startswith("State:") and "Z" in line.split()[1] for line in fh)
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_exit_when_their_parent_is_killed():
    # a parent killed by SIGKILL never closes its pool; a worker busy with a task (here a 60 s
    # sleep; in evaluate, an episode and those queued behind it) must not run on without it
    import os
    import signal
    import time

    script = (
        "import os, time\n"
        "from lanechange.cli import worker_pool\n"
        "if __name__ == '__main__':\n"
        "    pool = worker_pool(1, poll_s=0.2)\n"
        "    pid = pool.apply(os.getpid)\n"
        "    pool.apply_async(time.sleep, (60,))\n"
        "    time.sleep(0.5)\n"
        "    print(pid, flush=True)\n"
        "    time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        assert _alive(worker)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 10.0
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(worker)
    finally:
        parent.kill()


def test_written_results_do_not_make_the_commit_dirty_but_code_changes_do(tmp_path):
    # a second evaluation from the same checkout must not record "-dirty" because the first
    # rewrote tracked results/ files
    from lanechange.cli import git_commit

    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.json").write_text("{}")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", ".")
    git("commit", "-q", "-m", "init")
    clean = git_commit(tmp_path / "results")
    assert clean and len(clean) == 40
    (tmp_path / "results" / "r.json").write_text('{"new": 1}')
    assert git_commit(tmp_path) == clean
    (tmp_path / "code.py").write_text("x = 2\n")
    assert git_commit(tmp_path) == clean + "-dirty"


def test_results_record_each_built_agents_planning_settings():
    agents = ["idm", "difflane", "difflane-single-start"]
    built = agent_options.build_agents(agents, {a: None for a in agents})
    sources = agent_options.agent_sources(agents, built)
    assert sources["idm"] == {"source": "built-in"}  # no planner, nothing to record
    default, single = sources["difflane"]["settings"], sources["difflane-single-start"]["settings"]
    assert (default["starts"], default["solver"]["beta"]) == ("lanes", 1.0)
    assert (single["starts"], single["beta"], single["solver"]["beta"], single["solver"]["iterations"]) == ("predicted", None, 0.5, 10)
    assert json.loads(json.dumps(sources)) == sources  # JSON-ready, as results.json stores it

"""lanechange.compare: one run of the quick preset plus il / il-opt (--extra-agents) on tiny models trained here, with
short episodes and one crashing episode; and the bad-input messages."""

import json
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest
from tiny_runs import QUICK_TRAIN_ARGS as QUICK

from lanechange import compare, harness, train
from lanechange.cli import UsageError
from lanechange.prediction_quality import GROUPS
from lanechange.recipes import RECIPES
from lanechange.report import HIGHER, LOWER, best_rows, render_table

SHORT = '{"duration": 2.0}'
SEED = 100
CRASH = ("il", SEED + 1)


@pytest.fixture(scope="module")
def models(tmp_path_factory, tiny_dataset):
    root = tmp_path_factory.mktemp("cmp")
    data = tiny_dataset
    dl, il, dp = root / "difflane.pt", root / "il.pt", root / "dipp.pt"
    base = [*QUICK, "--data", str(data)]
    assert train.main([*base, "--out", str(root / "dl"), "--epochs", "1", "--pretrain-epochs", "0", "--export", str(dl)]) == 0
    assert train.main([*base, "--out", str(root / "il"), "--epochs", "1", "--imitation-only", "--export", str(il)]) == 0
    assert (
        train.main([*base, "--out", str(root / "dp"), "--epochs", "1", "--pretrain-epochs", "0", "--planner", "dipp", "--export", str(dp)])
        == 0
    )
    return {"data": data, "difflane": dl, "il": il, "dipp": dp}


@pytest.fixture(scope="module")
def report(models, tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    real = harness.run_episode

    def crashing(agent, env, seed, *rest, **kw):
        if (agent.name, seed) == CRASH:
            raise RuntimeError("boom in the worker")
        return real(agent, env, seed, *rest, **kw)

    mp = pytest.MonkeyPatch()
    mp.setattr(harness, "run_episode", crashing)
    dl, il, dp = models["difflane"], models["il"], models["dipp"]
    try:
        code = compare.main(
            [
                "--preset",
                "quick",
                "--extra-agents",
                "il,il-opt",
                "--episodes",
                "2",
                "--seed",
                str(SEED),
                "--scenario",
                "slow-leader",
                "--scenario-config",
                SHORT,
                "--out",
                str(out),
                "--checkpoint",
                f"difflane={dl},dipp={dp},il={il},il-opt={il}",
                "--data",
                str(models["data"] / "val"),
                "--max-open-loop-batches",
                "2",
                "--fig3-step",
                "5",
                "--video",
                "--video-agents",
                "difflane,dipp",
            ]
        )
    finally:
        mp.undo()
    assert code == 1  # one episode failed
    return out, (out / "report.md").read_text(), json.loads((out / "results.json").read_text())


ROWS = ["idm", "dipp", "difflane", "il", "il-opt"]


def _table(md: str, title: str) -> list[list[str]]:
    """The rows of the markdown table under the heading that starts with ``title``: cells split."""
    section = md.split(f"## {title}")[1].split("\n## ")[0]
    lines = [ln for ln in section.splitlines() if ln.startswith("| ") and not ln.startswith("| row")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]


def test_the_command_is_recorded_so_that_it_splits_back_into_its_arguments(report):
    out, text, doc = report
    argv = shlex.split(doc["command"])
    assert argv[:3] == ["python", "-m", "lanechange.compare"] and argv[argv.index("--scenario-config") + 1] == SHORT
    assert argv[argv.index("--out") + 1] == str(out) and f"Command: `{doc['command']}`" in text


def test_results_json_has_every_row_on_the_same_seeds_and_the_crash_with_its_seed(report):
    _, md, doc = report
    assert doc["agents"] == ROWS and list(doc["results"]) == ROWS and doc["schema"] == 1
    for name in ROWS:
        seeds = [e["seed"] for e in doc["results"][name]["episodes"]]
        assert seeds == ([SEED] if name == CRASH[0] else [SEED, SEED + 1])
        assert doc["results"][name]["aggregate"]["collision_rate"]["n"] == len(seeds)
    assert [(e["agent"], e["seed"]) for e in doc["errors"]] == [CRASH]
    assert "boom in the worker" in doc["errors"][0]["error"]
    assert f"- il seed {SEED + 1}: RuntimeError: boom in the worker" in md
    timing = doc["timing"]  # the phases run one after the other inside the total
    phases = [timing[k] for k in ("closed_loop_s", "open_loop_s", "plots_s", "video_s")]
    assert min(phases) > 0 and timing["total_s"] >= sum(phases) and f"Wall time: {timing['total_s']:.1f} s (" in md
    wall = doc["episode_wall"]  # one worker: the episodes ran one after the other inside the closed loop
    assert {row: w["episodes"] for row, w in wall.items()} == {r: 1 if r == CRASH[0] else 2 for r in ROWS}  # a crash is not timed
    assert "Wall time per episode, by agent" in md and sum(w["seconds"] for w in wall.values()) < timing["closed_loop_s"]


def test_tables_contain_every_row_and_bold_marks_the_best_cell(report):
    _, md, doc = report
    table3 = _table(md, "Table III")
    assert [r[0] for r in table3] == ROWS
    for col, (key, _, better) in enumerate(compare.TABLE_III, start=1):
        means = {n: round(doc["results"][n]["aggregate"][key]["mean"], 2) for n in ROWS}  # compared as shown
        best = max(means.values()) if better == HIGHER else min(means.values())
        winners = {n for n, m in means.items() if m == best}
        for row in table3:
            is_best = row[0] in winners and len(winners) < len(means)  # no mark when every row ties
            assert row[col].startswith("**") == is_best, (key, row)
            assert re.fullmatch(r"\**-?\d+\.\d\d \[-?\d+\.\d\d, -?\d+\.\d\d\]\**", row[col])
    table2 = _table(md, "Table II")
    assert [r[0] for r in table2] == ["dipp", "difflane", "il", "il-opt"]  # the rows that plan on a Scene batch
    assert "Not in Table II (no plan on a Scene batch): idm" in md
    assert set(doc["open_loop"]["results"]["difflane"]["aggregate"]) >= {"plan_err_1s", "plan_err_5s", "collision_rate"}
    predictions = [r for r in _table(md, "Predictions against constant velocity") if r[0] != "agent"]
    assert sorted({r[0] for r in predictions}) == ["difflane", "dipp", "il-opt"]  # il's own plan reads no predictions
    assert {r[1] for r in predictions} == set(GROUPS)
    table4 = _table(md, "Table IV")
    assert {r[0] for r in table4} == {"dipp", "difflane", "il-opt"}
    table5 = _table(md, "Table V")  # the w_eq row, equal to difflane by construction, is not run but shown with the reason
    assert [r[0] for r in table5] == ["difflane-wbi10-weq100 (10, 100) = difflane ‡", "difflane (10, 1000)"]
    assert table5[0][1:] == table5[1][1:] and "‡ not run: equal to difflane by construction (the solver keeps" in md
    assert "## Per scenario family" in md and "slow_leader" in md
    assert "difflane highest progress among idm, il, il-opt, dipp" in md


def test_best_cell_marking():
    stat = lambda m: {"mean": m, "ci95": [m, m], "n": 1}  # noqa: E731
    assert best_rows({"a": stat(1.0), "b": stat(2.0), "c": None}, LOWER) == {"a"}
    assert best_rows({"a": stat(1.0), "b": stat(2.0), "c": stat(2.0)}, HIGHER) == {"b", "c"}
    assert best_rows({"a": stat(0.0), "b": stat(0.0)}, LOWER) == set()
    assert best_rows({"a": stat(0.831), "b": stat(0.829), "c": stat(0.9)}, LOWER) == {"a", "b"}  # equal as shown
    lines = render_table({"a": {"x": stat(1.0)}, "b": {"x": stat(3.0)}}, [("x", "x", HIGHER)])
    assert lines[2] == "| a | 1.00 [1.00, 1.00] |" and lines[3] == "| b | **3.00 [3.00, 3.00]** |"


def test_plots_and_video_are_written(report):
    import imageio.v2 as imageio

    out, md, doc = report
    for name in ("closed_loop.png", "families.png", "fig3.png"):
        img = imageio.imread(out / name)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200 and np.std(img) > 5, name
        assert f"]({name})" in md
    video = out / f"video_seed{SEED}.mp4"
    frames = imageio.mimread(video, memtest=False)
    assert 2 <= len(frames) <= 21 and frames[0].shape[1] >= 2 * 600  # at most 20 steps + the reset frame; two tiles wide


def test_interrupted_compare_resumes_from_the_journal(report, models, capsys):
    out, _, doc = report
    dl, dp = models["difflane"], models["dipp"]
    args = ["--preset", "quick", "--episodes", "2", "--seed", str(SEED), "--scenario", "slow-leader", "--scenario-config", SHORT]
    args += ["--out", str(out / "r"), "--checkpoint", f"difflane={dl},dipp={dp}", "--data", str(out / "nowhere")]
    assert compare.main(args) == 0
    journal = out / "r" / "episodes.jsonl"
    lines = journal.read_text().splitlines()
    journal.write_text("\n".join([*lines[:2], lines[2][:20]]))  # as if killed while writing the third record
    assert compare.main(args) == 0
    err = capsys.readouterr().err
    assert "resuming: 2 episodes" in err and f"dropped line 3 of {journal}: cut short" in err
    again = json.loads((out / "r" / "results.json").read_text())
    for name in ("idm", "dipp", "difflane"):
        assert again["results"][name]["aggregate"] == doc["results"][name]["aggregate"]
    md = (out / "r" / "report.md").read_text()
    assert "Skipped: no held-out data at" in md and f"make it with `{RECIPES['data'].command}`" in md


def test_unknown_preset_or_agent_lists_the_valid_ones():
    with pytest.raises(UsageError, match="unknown preset 'nope'; valid: paper, quick"):
        compare.main(["--preset", "nope"])
    with pytest.raises(UsageError, match="unknown agent 'robot'; valid: idm, difflane"):
        compare.main(["--preset", "quick", "--extra-agents", "robot"])
    with pytest.raises(UsageError, match="unknown agent 'robot'; valid: idm, difflane"):
        compare.main(["--agents", "idm,robot"])


def test_every_missing_model_is_named_with_its_command_before_anything_runs(tmp_path):
    nowhere = tmp_path / "none"
    spec = ",".join(f"{a}={nowhere}/{a}.pt" for a in ("ppo", "il", "dipp", "difflane"))
    with pytest.raises(UsageError) as err:
        compare.main(["--preset", "quick", "--extra-agents", "ppo,il", "--checkpoint", spec, "--out", str(tmp_path / "o")])
    msg = str(err.value)
    assert "4 row(s) cannot be built; nothing was run" in msg
    rows = {line.split(": ", 1)[0].strip(): line for line in msg.splitlines() if line.startswith("  ")}
    made_by = {"ppo": "ppo", "il": "il-small", "dipp": "dipp-small", "difflane": "difflane-small"}
    assert set(rows) == set(made_by)
    for agent, recipe in made_by.items():
        assert f"{nowhere}/{agent}.pt" in rows[agent] and f"`{RECIPES[recipe].command}`" in rows[agent], rows[agent]
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "argv, rows",
    [
        ([], compare.PRESETS["paper"]),
        (["--preset", "quick", "--extra-agents", "il,idm"], ["idm", "dipp", "difflane", "il"]),
        (["--agents", "il,idm"], ["il", "idm"]),  # every row, in this order; no preset
        (["--preset", "", "--agents", "il"], ["il"]),
        (["--agents", "il", "--extra-agents", "idm,il"], ["il", "idm"]),
    ],
)
def test_agents_names_every_row_and_extra_agents_adds_rows(monkeypatch, tmp_path, argv, rows):
    built = []

    def stop(names, checkpoints, what="agent"):
        built.append(names)
        raise UsageError("stopped before building")

    monkeypatch.setattr(compare, "build_agents", stop)
    with pytest.raises(UsageError, match="stopped before building"):
        compare.main([*argv, "--out", str(tmp_path / "o")])
    assert built == [rows] and not (tmp_path / "o").exists()


def test_agents_with_a_preset_is_refused_pointing_at_extra_agents(tmp_path):
    with pytest.raises(UsageError, match="--agents names every row and replaces --preset quick.*--extra-agents adds rows"):
        compare.main(["--preset", "quick", "--agents", "il", "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_cli_bad_input_is_one_clean_error():
    res = subprocess.run([sys.executable, "-m", "lanechange.compare", "--preset", "huge"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "unknown preset 'huge'; valid: paper, quick" in res.stderr and "Traceback" not in res.stderr

"""Refusals of bad command-line input by lanechange.evaluate, lanechange.compare and lanechange.datagen:
each is one line naming the argument (or file), exit code 2, before any work starts."""

from __future__ import annotations

import argparse
import importlib
import io
import json
import subprocess
import sys
from contextlib import redirect_stdout

import pytest
from cli_checks import bad_positive_floats, ints_below, not_a_number, refusal
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lanechange import agent_options, backends, cli, compare, datagen, evaluate, report

SHORT = '{"duration": 2.0}'
CHECKS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _bad_value(minimums: dict[str, int], extra: dict[str, st.SearchStrategy[str]] | None = None) -> st.SearchStrategy[tuple[str, str]]:
    """(argument, value) pairs, each value invalid for its argument by construction."""
    pairs = [st.tuples(st.just(name), ints_below(low)) for name, low in minimums.items()]
    pairs += [st.tuples(st.just(name), values) for name, values in (extra or {}).items()]
    return st.one_of(*pairs)


def _refused(main, tmp_path, arg: str, value: str, *rest: str) -> None:
    out = tmp_path / f"out{len(list(tmp_path.iterdir()))}"  # one per example: tmp_path is shared by them
    line = refusal(main, [f"{arg}={value}", "--out", str(out), *rest])
    assert line.startswith(f"error: argument {arg}: "), line
    assert not out.exists()


# ---------------------------------------------------------------------------------------- numbers
@CHECKS
@given(_bad_value({"--episodes": 1, "--seed": 0, "--workers": 1, "--batch-size": 1}))
def test_evaluate_refuses_every_bad_number_naming_its_argument(tmp_path, bad):
    _refused(evaluate.main, tmp_path, *bad)


COMPARE_MINIMUMS = {
    "--episodes": 1,
    "--seed": 0,
    "--workers": 1,
    "--batch-size": 1,
    "--max-open-loop-batches": 1,
    "--fig3-seed": 0,
    "--fig3-step": 0,
    "--video-seed": 0,
    "--threads": 1,
}


@CHECKS
@given(_bad_value(COMPARE_MINIMUMS))
def test_compare_refuses_every_bad_number_naming_its_argument(tmp_path, bad):
    _refused(compare.main, tmp_path, *bad, "--preset", "quick")


def _bad_fractions_below_one() -> st.SearchStrategy[str]:
    """Values outside [0, 1): negative, one or more, not finite, not numbers."""
    return st.one_of(
        st.floats(max_value=-1e-9, allow_nan=False, allow_infinity=False).map(repr),
        st.floats(min_value=1.0, allow_nan=False, allow_infinity=False).map(repr),
        st.sampled_from(["nan", "inf", "-inf", "1"]),
        not_a_number(),
    )


@CHECKS
@given(
    _bad_value(
        {"--episodes": 1, "--seed": 0, "--workers": 1, "--stride": 1, "--episodes-per-shard": 1},
        {"--val-fraction": _bad_fractions_below_one()},
    )
)
def test_datagen_refuses_every_bad_number_naming_its_argument(tmp_path, bad):
    _refused(datagen.main, tmp_path, *bad)


def test_the_number_types_accept_their_bounds():
    assert cli.fraction_below_one("0") == 0.0 and cli.fraction_below_one("0.999") == 0.999
    assert cli.nonnegative_int("0") == 0 and cli.positive_int("1") == 1


def test_an_option_given_only_a_double_dash_is_refused(tmp_path):
    # argparse alone turns ``--out=--`` into an empty list, which then failed deep inside
    assert refusal(evaluate.main, ["--out=--"]).startswith("error: argument --out: expected one argument")


@settings(max_examples=15, deadline=None)
@given(bad_positive_floats())
def test_positive_floats_refuse_zero_negative_and_non_finite(text):
    with pytest.raises(Exception, match="must be a finite number > 0"):
        cli.positive_float(text)


# ---------------------------------------------------------------------------------------- workers
def test_workers_are_capped_to_the_cpus_and_the_tasks(monkeypatch, capsys):
    monkeypatch.setattr(cli, "available_cpus", lambda: 4)
    assert cli.cap_workers(2, 10) == 2 and capsys.readouterr().err == ""
    assert cli.cap_workers(100, 10) == 4
    assert capsys.readouterr().err.strip() == "--workers 100 capped to 4 (4 CPU(s), 10 task(s) to run)"
    assert cli.cap_workers(100, 3) == 3
    assert "capped to 3" in capsys.readouterr().err
    assert cli.cap_workers(8, 0) == 1  # nothing to run: no pool, nothing said
    assert capsys.readouterr().err == ""
    for bad in (0, -3):
        with pytest.raises(cli.UsageError, match="--workers must be at least 1"):
            cli.cap_workers(bad, 5)


class _FakePool:
    """Stands in for worker_pool: records the size asked for and runs the tasks in this process."""

    sizes: list[int] = []

    def __init__(self, workers: int) -> None:
        _FakePool.sizes.append(workers)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def imap_unordered(self, fn, tasks):
        return map(fn, tasks)


def test_evaluate_starts_no_more_workers_than_episodes(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "available_cpus", lambda: 64)
    monkeypatch.setattr(backends, "worker_pool", _FakePool)
    _FakePool.sizes = []
    args = ["--agents", "idm", "--episodes", "2", "--seed", "7", "--scenario-config", SHORT, "--out", str(tmp_path / "o")]
    assert evaluate.main([*args, "--workers", "100"]) == 0
    assert _FakePool.sizes == [2]
    assert "--workers 100 capped to 2 (64 CPU(s), 2 task(s) to run)" in capsys.readouterr().err


def test_datagen_starts_no_more_workers_than_shards(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "available_cpus", lambda: 64)
    monkeypatch.setattr(backends, "worker_pool", _FakePool)
    _FakePool.sizes = []
    args = ["--scenario", "slow-leader", "--episodes", "2", "--episodes-per-shard", "1", "--val-fraction", "0.5"]
    args += ["--scenario-config", SHORT, "--out", str(tmp_path / "d"), "--workers", "100"]
    assert datagen.main(args) == 0
    assert _FakePool.sizes == [2]
    assert "--workers 100 capped to 2 (64 CPU(s), 2 task(s) to run)" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------- agents
def test_evaluate_refuses_an_agent_given_twice(tmp_path):
    line = refusal(evaluate.main, ["--agents", "idm,difflane,idm", "--out", str(tmp_path / "o")])
    assert "--agents names idm more than once" in line
    assert not (tmp_path / "o").exists()


def test_compare_refuses_an_agent_given_twice(tmp_path):
    assert "--extra-agents names il more than once" in refusal(
        compare.main, ["--preset", "quick", "--extra-agents", "il,il", "--out", str(tmp_path / "o")]
    )
    assert "--agents names il more than once" in refusal(compare.main, ["--agents", "il,idm,il", "--out", str(tmp_path / "o")])
    line = refusal(compare.main, ["--preset", "quick", "--video", "--video-agents", "dipp,dipp", "--out", str(tmp_path / "o")])
    assert "--video-agents names dipp more than once" in line
    assert not (tmp_path / "o").exists()


def test_checkpoint_refuses_two_model_files_for_one_agent():
    with pytest.raises(cli.UsageError, match="gives agent 'difflane' more than one model file"):
        agent_options.checkpoints_by_agent("difflane=a.pt,difflane=b.pt", ["difflane"])


@pytest.mark.parametrize(
    "agent, content, message",
    [
        ("difflane", None, "no difflane checkpoint at"),
        ("difflane", b"not a model", "is truncated, corrupt or of another kind"),
        ("ppo", b"not a zip", ""),  # the loader's own words; one line, with the agent and the file
    ],
)
def test_an_agent_that_cannot_be_built_is_one_line_before_any_episode(tmp_path, agent, content, message):
    model = tmp_path / f"model.{'zip' if agent == 'ppo' else 'pt'}"
    if content is not None:
        model.write_bytes(content)
    argv = ["--agents", f"idm,{agent}", "--episodes", "3", "--checkpoint", f"{agent}={model}", "--out", str(tmp_path / "o")]
    line = refusal(evaluate.main, argv)
    assert f"1 agent(s) cannot be built; nothing was run: {agent}: " in line and message in line and str(model) in line
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------- --report-from
def test_report_from_refuses_a_file_and_a_missing_folder(tmp_path):
    (tmp_path / "results.json").write_text("{}")
    assert "is a file; give the folder of a run" in refusal(evaluate.main, ["--report-from", str(tmp_path / "results.json")])
    assert "is missing; give the folder of a run" in refusal(evaluate.main, ["--report-from", str(tmp_path / "nowhere")])
    (tmp_path / "empty").mkdir()
    assert "no results.json in" in refusal(evaluate.main, ["--report-from", str(tmp_path / "empty")])


@pytest.mark.parametrize(
    "doc, message",
    [
        (
            {"schema": 1, "mode": "open_loop", "data": "d", "agents": ["difflane"], "command": "c", "results": {}},
            "is an open-loop evaluation's",
        ),
        ({"preset": "quick", "scenario": "mixed", "command": "c", "results": {}}, "is a comparison's"),
        ({"command": "c", "results": {}}, "is not a closed-loop evaluation's results.json (no scenario, episodes"),
        ([1, 2], "is not a run's results.json (not a JSON object)"),
    ],
)
def test_report_from_refuses_results_it_cannot_render(tmp_path, doc, message):
    (tmp_path / "results.json").write_text(json.dumps(doc))
    line = refusal(evaluate.main, ["--report-from", str(tmp_path)])
    assert message in line and str(tmp_path / "results.json") in line
    assert not (tmp_path / "report.md").exists()


def test_report_from_refuses_a_results_json_with_broken_rows(tmp_path):
    doc = {k: "x" for k in report.REPORT_DOC_KEYS} | {"results": {"idm": {"episodes": []}}, "errors": []}
    (tmp_path / "results.json").write_text(json.dumps(doc))
    line = refusal(evaluate.main, ["--report-from", str(tmp_path)])
    assert "is not a closed-loop evaluation's results.json (KeyError" in line
    assert not (tmp_path / "report.md").exists()


def test_checkpoint_for_an_agent_without_a_model_is_refused(tmp_path):
    line = refusal(evaluate.main, ["--agents", "idm", "--checkpoint", "idm=models/ppo.zip", "--out", str(tmp_path / "o")])
    assert "--checkpoint" in line and "'idm'" in line and "loads no model" in line and not (tmp_path / "o").exists()


def test_progress_off_a_terminal_is_written_as_whole_lines(monkeypatch):
    import io
    import sys

    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with cli.progress_bar(total=3, desc="work", unit="ep") as bar:
        for _ in range(3):
            bar.update(1)
    text = err.getvalue()
    lines = text.splitlines()
    assert "\r" not in text and text.endswith("\n")
    assert lines[0].startswith("work:") and "0/3" in lines[0] and "3/3" in lines[-1]


# ---------------------------------------------------------------------------------------- --help
def _help_text(main, argv: list[str]) -> str:
    """What ``--help`` prints, whitespace collapsed (argparse wraps lines)."""
    out = io.StringIO()
    with redirect_stdout(out), pytest.raises(SystemExit) as exit_info:
        main([*argv, "--help"])
    assert exit_info.value.code == 0
    return " ".join(out.getvalue().split())


def _bench_actions(which: str) -> list:
    parser = cli.ArgumentParser(prog="x")
    importlib.import_module(f"lanechange.bench.{which}").add_arguments(parser)
    return parser._actions


def _cli_helps():
    """(name, help text, the parser's actions) of every CLI and bench subcommand."""
    from lanechange import label_counts, paired, play, trace, train, train_ppo
    from lanechange.bench.__main__ import SUBCOMMANDS
    from lanechange.bench.__main__ import main as bench_main

    for module in (evaluate, compare, datagen, train, train_ppo, play, paired, trace, label_counts):
        yield module.__name__, _help_text(module.main, []), module.build_parser()._actions
    for which in SUBCOMMANDS:
        yield f"bench {which}", _help_text(bench_main, [which]), _bench_actions(which)


def test_help_of_every_cli_shows_each_default_once():
    for name, text, actions in _cli_helps():
        assert "; default" not in text, name
        for action in actions:
            if action.help in (None, argparse.SUPPRESS):
                continue
            if action.default in (None, False, argparse.SUPPRESS):  # no value for argparse to show
                assert action.help.count("default") <= 1, (name, action.option_strings)
            else:
                assert "default" not in action.help, (name, action.option_strings, action.help)  # argparse appends it
                shown = "".join(f"(default: {action.default})".split())
                assert shown in "".join(text.split()), (name, action.option_strings)  # argparse may break a long value


def test_a_stdout_closed_by_its_reader_ends_the_command_without_a_traceback():
    program = "from lanechange.cli import run_cli\nrun_cli(lambda argv: [print('row ' * 20) for _ in range(200000)] and 0)\n"
    proc = subprocess.Popen([sys.executable, "-c", program], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout.readline().startswith(b"row ")
    proc.stdout.close()  # what `| head -1` does
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert b"Traceback" not in err and b"BrokenPipe" not in err, err.decode()

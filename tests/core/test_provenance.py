"""lanechange.provenance: the recorded command line and the keys every run records."""

import shlex
import sys

from lanechange import provenance
from lanechange.provenance import command_line, run_provenance

ARGV = ["--agents", "idm,difflane", "--scenario-config", '{"lanes_count": 4, "duration": 3.0}', "--out", "results/a b", "--note", "it's"]


def test_a_json_argument_is_quoted_so_that_the_command_splits_back_into_its_argv():
    command = command_line("lanechange.evaluate", ARGV)
    assert command.startswith("python -m lanechange.evaluate --agents idm,difflane --scenario-config '{")
    assert shlex.split(command) == ["python", "-m", "lanechange.evaluate", *ARGV]


def test_the_command_defaults_to_this_process_arguments(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["evaluate.py", "--seed", "3", "--scenario-config", '{"x": 1}'])
    assert shlex.split(command_line("lanechange.evaluate", None))[3:] == ["--seed", "3", "--scenario-config", '{"x": 1}']
    assert command_line("lanechange.train", []) == "python -m lanechange.train"


def test_run_provenance_records_the_command_the_commit_the_versions_and_the_cpu_then_the_tool_fields(monkeypatch):
    import lanechange

    monkeypatch.setattr(provenance, "git_commit", lambda: "abc123")
    doc = run_provenance("lanechange.datagen", ["--seed", "0"], seed=0, data_hash="h")
    assert list(doc)[:6] == ["command", "git_commit", "lanechange_version", "python_version", "torch_version", "cpu"]
    assert doc["cpu"] == provenance.cpu_model() and doc["cpu"].strip() == doc["cpu"] != ""
    assert doc["command"] == "python -m lanechange.datagen --seed 0" and doc["git_commit"] == "abc123"
    assert doc["lanechange_version"] == lanechange.__version__ and doc["python_version"].count(".") == 2
    assert doc["seed"] == 0 and doc["data_hash"] == "h"
    given = run_provenance("lanechange.evaluate", ["--seed", "0"], command="python -m lanechange.compare --seed 0")
    assert given["command"] == "python -m lanechange.compare --seed 0"  # a calling tool's command is kept


def test_the_cpu_model_falls_back_to_the_platform_where_there_is_no_cpuinfo(monkeypatch):
    import builtins

    real_open = builtins.open

    def no_cpuinfo(path, *args, **kwargs):
        if path == "/proc/cpuinfo":
            raise FileNotFoundError(path)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", no_cpuinfo)
    monkeypatch.setattr(provenance.platform, "processor", lambda: "")
    monkeypatch.setattr(provenance.platform, "machine", lambda: "x86_64")
    assert provenance.cpu_model() == "x86_64"

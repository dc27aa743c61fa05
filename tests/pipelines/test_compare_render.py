"""lanechange.compare --report-from: report.md is rewritten from a comparison's results.json alone, and nothing is run."""

import json
import shutil

from cli_checks import refusal
from repo import ROOT

from lanechange import compare, evaluate
from lanechange.cli import git_commit

SHIPPED = ROOT / "results"


def test_report_from_rewrites_the_report_from_the_results(tmp_path):
    shutil.copy(SHIPPED / "compare-paper-20" / "results.json", tmp_path / "results.json")
    doc = json.loads((tmp_path / "results.json").read_text())
    doc["results"]["difflane"]["aggregate"]["progress_m"]["mean"] = 12345.678
    (tmp_path / "results.json").write_text(json.dumps(doc))
    before = (tmp_path / "results.json").read_bytes()

    assert compare.main(["--report-from", str(tmp_path)]) == 0

    report = (tmp_path / "report.md").read_text()
    assert "12345.68" in report  # the edited value, so the report came from this results.json
    command = f"python -m lanechange.compare --report-from {tmp_path}"
    assert f"rendered again from results.json by `{command}` at commit `{git_commit()}`" in report
    assert f"Commit: `{doc['git_commit']}`" in report  # the run's own commit stays
    assert report == compare.render_report(doc, rendered=(command, git_commit()))
    assert (tmp_path / "results.json").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["paired.png", "report.md", "results.json"]  # no episode or journal


def test_report_from_refuses_a_folder_without_results(tmp_path):
    line = refusal(compare.main, ["--report-from", str(tmp_path)])
    assert "no results.json" in line and str(tmp_path) in line


def test_each_cli_refuses_the_others_results_and_names_the_right_command(tmp_path):
    comparison, evaluation = tmp_path / "c", tmp_path / "e"
    comparison.mkdir()
    evaluation.mkdir()
    shutil.copy(SHIPPED / "compare-paper-20" / "results.json", comparison / "results.json")
    shutil.copy(SHIPPED / "mixed-100" / "results.json", evaluation / "results.json")
    line = refusal(compare.main, ["--report-from", str(evaluation)])
    assert "not a comparison's" in line and "lanechange.evaluate --report-from" in line
    line = refusal(evaluate.main, ["--report-from", str(comparison)])
    assert "a comparison's" in line and "lanechange.compare --report-from" in line


def _section(report: str, title: str) -> str:
    """The text of the report's section ``## title``, up to the next section of that level."""
    return report.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]


def test_the_report_shows_the_decision_heads_confusion_open_loop_and_its_decisions_in_closed_loop():
    doc = json.loads((SHIPPED / "compare-paper-20" / "results.json").read_text())
    report = compare.render_report(doc)

    open_loop = _section(report, "Decision head")
    head = doc["open_loop"]["results"]["difflane-single-start"]["decision"]["predicted"]["expert_alpha"]
    confusion = "; ".join(" ".join(str(v) for v in row) for row in head["confusion"])
    assert f"| head vs `expert_alpha` | [{confusion}] |" in open_loop.split("### difflane-single-start\n", 1)[1]
    assert "### dipp" not in open_loop  # its lane is given: no decision to score

    closed_loop = _section(report, "Decision head (closed loop)")
    episodes = doc["results"]["difflane"]["episodes"]
    executed = sum(e["decision_executed_left"] for e in episodes)
    proposed = sum(e["decision_proposed_left"] for e in episodes)
    assert f"| difflane | left | {proposed:.0f} | {executed:.0f} |" in closed_loop
    assert "| idm |" not in closed_loop  # no decision head

"""The paired section of the reports: each row's difference from a reference row on the same seeds
(lanechange.paired.paired_differences), marked where its 95% interval excludes 0, in the comparison and
the evaluation reports, re-rendered from a results.json alone; and --reference's refusals."""

import copy
import json
import shutil
import warnings

import numpy as np
import pytest
from cli_checks import refusal
from repo import ROOT
from scipy.stats import bootstrap

from lanechange import compare, evaluate
from lanechange.metrics import AGGREGATE_KEYS, BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED, aggregate
from lanechange.paired import paired_difference, paired_differences
from lanechange.report import TABLE_III, paired_rows

SHIPPED = ROOT / "results"
COMPARISON = SHIPPED / "compare-paper-20"
EVALUATION = SHIPPED / "mixed-100"
EPISODE_KEYS = [AGGREGATE_KEYS[k][0] for k, _, _ in TABLE_III]


def _episodes(progress: list[float], seed0: int = 100) -> list[dict]:
    return [{"seed": seed0 + i, "family": "slow_leader", "progress_m": p, "collision": 0.0} for i, p in enumerate(progress)]


# ---------------------------------------------------------------------------------------- the paired function
def test_identical_rows_differ_by_zero_with_a_zero_interval_that_does_not_exclude_it():
    ref = _episodes([500.0, 620.0, 580.0, 610.0])
    out = paired_differences(ref, copy.deepcopy(ref), ("progress_m", "collision"))
    for m in ("progress_m", "collision"):
        assert out[m]["diff"] == 0 and out[m]["ci95"] == [0, 0] and not out[m]["real"] and out[m]["n"] == 4


def test_a_row_one_better_on_every_seed_differs_by_one_and_excludes_zero():
    ref = _episodes([500.0, 620.0, 580.0, 610.0])
    out = paired_differences(ref, _episodes([501.0, 621.0, 581.0, 611.0]), ("progress_m",))["progress_m"]
    assert out["diff"] == 1 and out["ci95"] == [1, 1] and out["real"]
    assert out["a"] == pytest.approx(577.5) and out["b"] == pytest.approx(578.5)


def test_seeds_are_matched_by_seed_not_by_position():
    ref = _episodes([500.0, 620.0, 580.0, 610.0, 540.0])
    other = _episodes([501.0, 621.0, 581.0, 611.0, 541.0])
    shuffled = [other[i] for i in (3, 0, 4, 2, 1)]
    out = paired_differences(ref, shuffled, ("progress_m",))["progress_m"]
    assert out["diff"] == 1 and out["ci95"] == [1, 1] and out["real"]  # by position it would spread around +/-100
    only_some = paired_differences(ref, shuffled[:3], ("progress_m",))["progress_m"]  # seeds 103, 100, 104
    assert only_some["n"] == 3 and only_some["a"] == pytest.approx((610 + 500 + 540) / 3)
    with pytest.raises(ValueError, match="seed 100 appears twice"):
        paired_differences(ref, [other[0], other[0]], ("progress_m",))


def test_the_interval_is_scipys_paired_bca_bootstrap_and_deterministic():
    a = [500.0, 620.0, 580.0, 610.0, 540.0, 700.0, 450.0, 590.0]
    b = [505.0, 611.0, 600.0, 640.0, 541.0, 702.0, 470.0, 580.0]
    d = np.subtract(b, a)  # by hand: 5, -9, 20, 30, 1, 2, 20, -10
    out = paired_difference(a, b)
    assert out["diff"] == pytest.approx(59 / 8) and out["n"] == 8
    ref = bootstrap((d,), np.mean, n_resamples=BOOTSTRAP_SAMPLES, method="BCa", random_state=BOOTSTRAP_SEED)
    assert out["ci95"] == [pytest.approx(ref.confidence_interval.low), pytest.approx(ref.confidence_interval.high)]
    assert out["ci95"][0] < 0 < out["ci95"][1] and not out["real"]
    assert paired_difference(a, b) == out


def test_one_pair_has_no_interval_and_no_pair_no_difference_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one = paired_difference([1.0], [3.0])
        none = paired_difference([], [])
        flat = paired_difference([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
        rare = paired_difference([0.0] * 30, [0.0] * 29 + [1.0])
    assert one["diff"] == 2 and one["ci95"] is None and not one["real"] and one["n"] == 1
    assert np.isnan(none["diff"]) and none["ci95"] is None and none["n"] == 0
    assert flat["ci95"] == [0, 0] and not flat["real"]
    assert rare["ci95"][0] == 0 and not rare["real"]


# ---------------------------------------------------------------------------------------- the reports
def _section(md: str, reference: str) -> str:
    head = f"## Paired differences from {reference} (same seeds)"
    assert md.count(head) == 1, head
    return head + md.split(head)[1].split("\n## ")[0]


def _cells(section: str) -> dict[str, list[str]]:
    """row -> its cells after the seeds column."""
    lines = [ln for ln in section.splitlines() if ln.startswith("| ") and not ln.startswith("| row")]
    return {c[0]: c[1:] for c in ([x.strip() for x in ln.strip("|").split("|")] for ln in lines)}


def _check_marks(md: str, doc: dict, reference: str) -> dict[str, dict]:
    """Every cell of the paired section is marked exactly where its interval excludes 0."""
    cells = _cells(_section(md, reference))
    rows = paired_rows(doc, reference)
    assert list(cells) == [n for n in doc["results"] if n != reference] == list(rows)
    for name, row in rows.items():
        for (key, _, _), cell in zip(TABLE_III, cells[name][1:], strict=True):
            r = row["metrics"][key]
            ep_key = AGGREGATE_KEYS[key][0]
            by_seed = {e["seed"]: e[ep_key] for e in doc["results"][reference]["episodes"]}
            episodes = sorted(doc["results"][name]["episodes"], key=lambda e: e["seed"])
            pairs = [(by_seed[e["seed"]], e[ep_key]) for e in episodes if e["seed"] in by_seed]
            assert r == paired_difference([p for p, _ in pairs], [q for _, q in pairs])  # the one implementation
            assert cell.endswith("†") == r["real"] == cell.startswith("**"), (name, key, cell)
    return rows


def _written(tmp_path, name: str, doc: dict):
    """A folder ``name`` under tmp_path holding ``doc`` as its results.json."""
    out = tmp_path / name
    out.mkdir()
    (out / "results.json").write_text(json.dumps(doc))
    return out


def _comparison_doc(tmp_path):
    """The shipped comparison's results.json with three made-up rows beside difflane: the same episodes,
    +1 m of progress on every seed (listed in reverse), and -5 m on one seed only."""
    doc = json.loads((COMPARISON / "results.json").read_text())
    ref = doc["results"]["difflane"]["episodes"]
    plus = [{**e, "progress_m": e["progress_m"] + 1.0} for e in reversed(ref)]
    once = [{**e, "progress_m": e["progress_m"] - 5.0 * (i == 0)} for i, e in enumerate(ref)]
    doc["results"] = {
        "difflane": doc["results"]["difflane"],
        "same": {"episodes": copy.deepcopy(ref), "aggregate": aggregate(ref)},
        "plus-one": {"episodes": plus, "aggregate": aggregate(plus)},
        "minus-once": {"episodes": once, "aggregate": aggregate(once)},
    }
    return _written(tmp_path, "cmp", doc), doc


def test_the_comparison_report_marks_exactly_the_differences_whose_interval_excludes_zero(tmp_path):
    out, doc = _comparison_doc(tmp_path)
    assert compare.main(["--report-from", str(out)]) == 0
    md = (out / "report.md").read_text()
    rows = _check_marks(md, doc, "difflane")
    cells = _cells(_section(md, "difflane"))
    progress = [k for k, _, _ in TABLE_III].index("progress_m") + 1
    assert cells["same"][0] == "20 (identical)" and not any("†" in c for c in cells["same"])
    assert cells["plus-one"][progress] == "**+1.00 [+1.00, +1.00]** †" and cells["plus-one"][0] == "20"
    assert sum("†" in c for c in cells["plus-one"]) == 1  # progress only: every other metric is unchanged
    assert not rows["minus-once"]["metrics"]["progress_m"]["real"] and "†" not in cells["minus-once"][progress]
    assert md.index("## Table III") < md.index("## Paired differences") < md.index("## Table IV")
    assert "](paired.png)" in md and (out / "paired.png").stat().st_size > 10_000


def test_the_evaluation_report_has_the_section_with_two_agents_and_none_with_one(tmp_path):
    base = json.loads((EVALUATION / "results.json").read_text())
    ref = base["results"]["difflane"]["episodes"]
    worse = [{**e, "collision": 1.0} if i % 2 else e for i, e in enumerate(ref)]
    doc = {**base, "results": {"idm": base["results"]["idm"], "difflane": base["results"]["difflane"]}}
    doc["results"]["worse"] = {"episodes": worse, "aggregate": aggregate(worse)}
    out = _written(tmp_path, "ev", doc)
    assert evaluate.main(["--report-from", str(out)]) == 0
    md = (out / "report.md").read_text()
    assert f"rendered again from results.json by `python -m lanechange.evaluate --report-from {out}`" in md
    rows = _check_marks(md, doc, "difflane")  # difflane by default, though not the first agent
    assert rows["worse"]["metrics"]["collision_rate"]["diff"] == pytest.approx(0.5) and rows["worse"]["metrics"]["collision_rate"]["real"]
    assert evaluate.main(["--report-from", str(out), "--reference", "idm"]) == 0
    _check_marks((out / "report.md").read_text(), doc, "idm")
    one = {**doc, "results": {"idm": doc["results"]["idm"]}}
    (out / "results.json").write_text(json.dumps(one))
    assert evaluate.main(["--report-from", str(out)]) == 0
    assert "Paired differences" not in (out / "report.md").read_text()
    assert not (out / "paired.png").exists()  # the evaluation report has no plots


def test_the_first_agent_is_the_reference_without_difflane_and_a_stored_reference_is_used(tmp_path):
    out, doc = _comparison_doc(tmp_path)
    del doc["results"]["difflane"]
    doc["reference"] = "plus-one"
    (out / "results.json").write_text(json.dumps(doc))
    assert compare.main(["--report-from", str(out)]) == 0
    _check_marks((out / "report.md").read_text(), doc, "plus-one")
    del doc["reference"]
    (out / "results.json").write_text(json.dumps(doc))
    assert compare.main(["--report-from", str(out)]) == 0
    _check_marks((out / "report.md").read_text(), doc, "same")


def test_an_unknown_reference_is_a_one_line_refusal_naming_it_before_anything_runs(tmp_path):
    out, _ = _comparison_doc(tmp_path)
    before = (out / "results.json").read_bytes()
    line = refusal(compare.main, ["--report-from", str(out), "--reference", "robot"])
    assert "--reference: 'robot' is not a row" in line and "difflane, same" in line
    assert (out / "results.json").read_bytes() == before and not (out / "report.md").exists()
    line = refusal(compare.main, ["--preset", "quick", "--reference", "robot", "--out", str(tmp_path / "c")])
    assert "'robot' is not a row" in line and "idm, dipp, difflane" in line and not (tmp_path / "c").exists()
    line = refusal(evaluate.main, ["--agents", "idm,difflane", "--reference", "robot", "--out", str(tmp_path / "e")])
    assert "'robot' is not a row" in line and not (tmp_path / "e").exists()
    shutil.copy(EVALUATION / "results.json", tmp_path / "results.json")
    assert "'ppo2' is not a row" in refusal(evaluate.main, ["--report-from", str(tmp_path), "--reference", "ppo2"])
    assert "--open-loop" in refusal(evaluate.main, ["--agents", "difflane", "--open-loop", "--reference", "difflane"])


def test_a_stored_reference_that_is_no_row_is_refused_in_one_line(tmp_path):
    out, doc = _comparison_doc(tmp_path)
    doc["reference"] = "gone"
    (out / "results.json").write_text(json.dumps(doc))
    line = refusal(compare.main, ["--report-from", str(out)])
    assert "reference: 'gone' is not a row" in line


@pytest.mark.parametrize(("folder", "cli", "reference"), [(COMPARISON, compare, "difflane"), (EVALUATION, evaluate, "difflane")])
def test_rerendering_a_stored_results_json_gives_the_committed_section(tmp_path, folder, cli, reference):
    shutil.copy(folder / "results.json", tmp_path / "results.json")
    assert cli.main(["--report-from", str(tmp_path)]) == 0
    again = (tmp_path / "report.md").read_text()
    assert _section(again, reference) == _section((folder / "report.md").read_text(), reference)
    assert (tmp_path / "results.json").read_bytes() == (folder / "results.json").read_bytes()
    assert "Paired" not in (folder / "results.json").read_text()  # computed when rendered, not stored


def test_an_evaluation_run_records_its_reference_and_reports_one_pair_without_an_interval(tmp_path):
    out = tmp_path / "run"
    args = ["--agents", "idm,difflane", "--reference", "idm", "--episodes", "1", "--seed", "1000", "--scenario", "slow-leader"]
    assert evaluate.main([*args, "--scenario-config", '{"duration": 1.0}', "--out", str(out)]) == 0
    doc = json.loads((out / "results.json").read_text())
    md = (out / "report.md").read_text()
    assert doc["reference"] == "idm"
    cells = _cells(_section(md, "idm"))
    assert list(cells) == ["difflane"] and cells["difflane"][0] == "1"
    assert all(c.endswith("[no interval: 1 pair]") for c in cells["difflane"][1:])


def test_the_paper_setting_ablations_are_paired_with_the_single_start_agent(tmp_path):
    doc = json.loads((COMPARISON / "results.json").read_text())
    doc["results"] = {k: doc["results"][k] for k in ("difflane", "difflane-single-start", "il")}
    single = doc["results"]["difflane-single-start"]["episodes"]
    minus = [{**e, "progress_m": e["progress_m"] - 2.0} for e in single]
    doc["results"]["difflane-single-start-cv-prediction"] = {"episodes": minus, "aggregate": aggregate(minus)}
    out = _written(tmp_path, "cmp", doc)
    assert compare.main(["--report-from", str(out)]) == 0
    md = (out / "report.md").read_text()
    head = "## The ablations in the paper's setting: paired differences from difflane-single-start (same seeds)"
    cells = _cells(md.split(head)[1].split("\n## ")[0])
    progress = [k for k, _, _ in TABLE_III].index("progress_m") + 1
    assert list(cells) == ["difflane-single-start-cv-prediction"]  # only the paper-setting ablations, against their own setting
    assert cells["difflane-single-start-cv-prediction"][progress] == "**-2.00 [-2.00, -2.00]** †"

"""The result tables in the README and docs are generated from results/benchmark.json and cannot drift."""

import copy
import json
import re
from pathlib import Path

import pytest

from lerobot_endowam.benchmark import report

ROOT = Path(__file__).resolve().parents[2]
RESULTS = json.loads((ROOT / "results/benchmark.json").read_text())


@pytest.mark.parametrize("path", report.GENERATED_FILES)
def test_committed_tables_are_what_the_results_give(path):
    text = (ROOT / path).read_text()
    assert report.MARKER.search(text), f"{path} holds no generated table"
    assert report.fill(text, report.sections(RESULTS), path) == text, (
        f"{path}'s tables differ from results/benchmark.json: run python -m lerobot_endowam.benchmark.report"
    )


def test_a_changed_result_changes_the_readme():
    changed = copy.deepcopy(RESULTS)
    changed["per_policy"]["endowam_map_dagger3"]["ureteroscopy"]["success"] -= 1
    readme = (ROOT / "README.md").read_text()
    assert report.fill(readme, report.sections(changed)) != readme


def test_check_mode_reports_a_stale_file(tmp_path, capsys):
    results = tmp_path / "benchmark.json"
    results.write_text(json.dumps(RESULTS))
    page = tmp_path / "page.md"
    page.write_text("intro\n<!-- endowam:table1 -->\n| typed | by hand |\n<!-- /endowam:table1 -->\n")
    assert report.main(["--results", str(results), "--files", str(page), "--check"]) == 1
    assert "differ" in capsys.readouterr().out
    assert "typed" in page.read_text()  # --check changes nothing
    assert (
        report.main(
            [
                "--results",
                str(results),
                "--files",
                str(page),
                "--figures",
                str(tmp_path),
                "--curves",
                str(tmp_path / "none.json"),
            ]
        )
        == 0
    )
    assert "typed" not in page.read_text() and (tmp_path / "table1.png").is_file()
    assert report.main(["--results", str(results), "--files", str(page), "--check"]) == 0


def test_an_unknown_marker_is_refused():
    with pytest.raises(ValueError, match="unknown tables.*tabel1"):
        report.fill("<!-- endowam:tabel1 -->\nx\n<!-- /endowam:tabel1 -->\n", report.sections(RESULTS))


def test_wilson_interval():
    lo, hi = report.wilson(0, 32)
    assert lo == 0.0 and hi == pytest.approx(10.72, abs=0.01)
    lo, hi = report.wilson(16, 32)
    assert (lo, hi) == (pytest.approx(33.6, abs=0.1), pytest.approx(66.4, abs=0.1))
    assert report.wilson(32, 32)[1] == 100.0
    lo, hi = report.wilson(18, 32)
    assert lo < 100 * 18 / 32 < hi
    with pytest.raises(ValueError, match="successes"):
        report.wilson(33, 32)
    with pytest.raises(ValueError, match="trial"):
        report.wilson(0, 0)


def test_table1_holds_only_rows_on_the_whole_protocol():
    table = report.table1(RESULTS)
    off = report.off_protocol(RESULTS)
    for name in RESULTS["table1"]:
        label = report.label(RESULTS, name)
        if report.on_protocol(RESULTS, name):
            assert label in table and label not in off
        else:
            assert len(RESULTS["per_policy"][name]["ureteroscopy"]["seeds"]) < report.PROTOCOL_TRIALS
            assert label not in table and label in off


def test_a_row_evaluated_on_fewer_seeds_leaves_table1():
    changed = copy.deepcopy(RESULTS)
    per = changed["per_policy"]["endowam_map_dagger3"]["ercp"]
    per["seeds"], per["trials"] = per["seeds"][:12], 12
    assert not report.on_protocol(changed, "endowam_map_dagger3")
    assert report.label(changed, "endowam_map_dagger3") not in report.table1(changed)


def test_each_table1_row_states_its_uses_and_whole_lineage():
    rows = [line for line in report.table1(RESULTS).splitlines()[2:] if "reference" not in line]
    assert rows
    for line in rows:
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] != "?", f"row without a recorded lineage: {line}"
        assert re.search(r"\(\d+-\d+\)", cells[5]), f"average without its interval: {line}"
    best = next(line for line in rows if "3 iterations" in line)
    assert "privileged expert in the data loop" in best and "region map at inference" in best
    assert "16,400 x 16" in best  # every stage's steps, not the last stage's 3,600


def test_table2_says_not_measured_without_a_matched_ablation_and_compares_with_one():
    assert report.table2(RESULTS).startswith("Not measured at a matched budget")
    matched = copy.deepcopy(RESULTS)
    for name in ("endowam_none",):
        matched["per_policy"][name] = copy.deepcopy(matched["per_policy"]["endowam"])
        matched["table1"][name] = copy.deepcopy(matched["table1"]["endowam"])
        matched["meta"]["rows"][name]["lineage"] = copy.deepcopy(
            matched["meta"]["rows"]["endowam"]["lineage"]
        )
        matched["meta"]["rows"][name]["lineage"]["label"] = "w/o Grounding DiT"
    table = report.table2(matched)
    assert "w/o Grounding DiT" in table and "+0.0" in table


def test_the_readme_states_results_only_in_generated_tables():
    readme = (ROOT / "README.md").read_text()
    prose = report.MARKER.sub("", readme)
    rates = re.findall(r"\b\d{1,3}\.\d ?%", prose)
    assert not rates, f"README states result numbers outside the generated tables: {rates}"


@pytest.mark.parametrize(
    "results",
    ["results/benchmark.json", "results/cpu_avx2_float32/benchmark.json", "results/v1/benchmark.json"],
)
def test_the_committed_tables_md_is_what_its_results_give(results):
    data = json.loads((ROOT / results).read_text())
    assert (ROOT / results).with_name("tables.md").read_text() == report.markdown(data)


def test_a_re_evaluated_checkpoint_keeps_its_lineage():
    from lerobot_endowam.benchmark import tables

    name = "endowam_map_dagger3"
    new = copy.deepcopy(RESULTS)
    row = {k: v for k, v in new["meta"]["rows"][name].items() if k != "lineage"}
    new["meta"]["rows"] = {name: row}
    merged = tables.merge(RESULTS, new)
    assert merged["meta"]["rows"][name]["lineage"] == RESULTS["meta"]["rows"][name]["lineage"]
    new["meta"]["rows"][name] = {**row, "checkpoint": "outputs/another/pretrained_model"}
    assert "lineage" not in tables.merge(RESULTS, new)["meta"]["rows"][name]  # another checkpoint's row


def test_a_re_evaluated_checkpoint_keeps_its_zero_shot_row_and_another_checkpoint_drops_it():
    from lerobot_endowam.benchmark import tables

    name = "endowam_map_dagger3"
    new = copy.deepcopy(RESULTS)
    new["table3"] = {}
    new["meta"]["rows"] = {name: copy.deepcopy(RESULTS["meta"]["rows"][name])}
    new["table1"] = {name: RESULTS["table1"][name]}
    assert name in tables.merge(RESULTS, new)["table3"]
    new["meta"]["rows"][name]["checkpoint"] = "outputs/another/pretrained_model"
    assert name not in tables.merge(RESULTS, new)["table3"]

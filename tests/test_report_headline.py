"""The report leads with the Table 1 reading whose labels the run's reward learns from; the others follow as
diagnostics, each with one line on what it is for."""

import json
import shutil
from pathlib import Path

import pytest

from rlaif.eval.report import READINGS, selected_reading, write_report

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "pipeline_cpu"


def _run(tmp_path, verdict, swap):
    run = tmp_path / f"run_{verdict}_{swap}"
    (run / "table1").mkdir(parents=True)
    for stem in READINGS:
        shutil.copy(RESULTS / f"{stem}.json", run / "table1" / f"{stem}.json")
    manifest = {"preset": "cpu", "stages": {"train-reward": {"status": "done", "configs": [
        {"critic_verdict": verdict, "critic_swap": swap}]}}}
    (run / "manifest.json").write_text(json.dumps(manifest))
    return run


@pytest.mark.parametrize("verdict, swap, stem", [("direct", True, "table1_direct_both_orders"),
                                                 ("direct", False, "table1_direct"),
                                                 ("binary", True, "table1_both_orders"),
                                                 ("generate", False, "table1")])
def test_the_report_leads_with_the_reading_the_preset_selects(tmp_path, verdict, swap, stem):
    run = _run(tmp_path, verdict, swap)
    assert selected_reading(run) == stem
    write_report(run)
    md = (run / "report" / "report.md").read_text()
    table1 = md[md.index("## Table 1"):]
    name = READINGS[stem][0]
    first = table1.index(f"This run, {name}")
    assert f"The headline reading is {name}," in table1
    assert first < table1.index("The seed paper") < table1.index("Table 1's other readings (diagnostics)")
    for other, (other_name, purpose) in READINGS.items():  # every other reading follows, with its purpose
        if other != stem:
            assert table1.index(f"This run, {other_name} (") > table1.index("other readings")
            assert purpose in table1

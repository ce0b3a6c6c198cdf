"""benchmarks/publish_pipeline.py copies a finished cpu pipeline run's committed files, and refuses anything else
before copying."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "publish_pipeline.py"
STAGES = ["dataset", "finetune", "evaluate-critic", "train-reward", "compare-rewards", "report"]


def _module(stale=()):
    spec = importlib.util.spec_from_file_location("rlaif_publish_pipeline", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.stale_stages = lambda run, manifest: list(stale)  # these fake runs have no real stages to check
    return module


def _run(tmp_path, preset="cpu", done=STAGES, feedback=True):
    run = tmp_path / "run"
    mod = _module()
    names = [src.format(task="reach") for src in mod.FILES if src != "manifest.json"]
    names += [f"table1/{stem}.{ext}" for stem in mod.TABLE1 for ext in ("json", "md")]
    names += ["report/report.html", "report/figures/00.png"]
    for name in names:
        if feedback or "feedback_rounds" not in name:
            (run / name).parent.mkdir(parents=True, exist_ok=True)
            (run / name).write_text(name)
    manifest = {"preset": preset, "pipeline": {"tasks": ["reach"]}, "stage_order": STAGES,
                "stages": {s: {"status": "done"} for s in done}}
    (run / "manifest.json").write_text(json.dumps(manifest))
    return run


def test_a_finished_run_is_copied_under_the_committed_names(tmp_path):
    run, to = _run(tmp_path, feedback=False), tmp_path / "out"
    mod = _module()
    (run / "table1" / "diagnostics.json").write_text(json.dumps({"dataset": f"{mod.ROOT}/runs/pipeline/dataset"}))
    names = mod.publish(run, to)
    assert json.loads((to / "diagnostics.json").read_text()) == {"dataset": "runs/pipeline/dataset"}
    assert (to / "reward_reach_metrics.json").read_text() == "reward/reach/metrics.json"
    assert (to / "reward_quality_reach.png").exists() and (to / "table1_direct_both_orders.json").exists()
    assert (to / "report" / "figures" / "00.png").exists() and "feedback_rounds.png" not in names
    # an earlier run's files of these names go: a task or a figure this run does not have is not left behind
    (to / "reward_push_metrics.json").write_text("{}")
    (to / "feedback_rounds.png").write_text("old")
    (to / "notes.txt").write_text("kept")
    mod.publish(run, to)
    assert not (to / "reward_push_metrics.json").exists() and not (to / "feedback_rounds.png").exists()
    assert (to / "notes.txt").exists()


def test_a_stale_stage_is_refused_before_copying(tmp_path):
    run, to = _run(tmp_path), tmp_path / "out"
    with pytest.raises(SystemExit, match=r"stages not fresh in .*report \(restart"):
        _module(stale=["report (restart: inputs changed)"]).publish(run, to)
    assert not to.exists()


@pytest.mark.parametrize("kwargs, message", [({"preset": "smoke"}, "'smoke' run"),
                                             ({"done": STAGES[:4]}, "stages not done in")])
def test_an_unfinished_or_other_preset_run_is_refused_before_copying(tmp_path, kwargs, message):
    run, to = _run(tmp_path, **kwargs), tmp_path / "out"
    proc = subprocess.run([sys.executable, str(SCRIPT), str(run), "--to", str(to)], capture_output=True, text=True)
    assert proc.returncode != 0 and message in proc.stderr and "Traceback" not in proc.stderr
    assert not to.exists()


def test_a_missing_file_is_named(tmp_path):
    run = _run(tmp_path)
    (run / "policy" / "results.json").unlink()
    with pytest.raises(SystemExit, match="policy/results.json"):
        _module().publish(run, tmp_path / "out")

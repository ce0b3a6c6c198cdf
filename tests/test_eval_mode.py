"""benchmarks/bench_eval_mode.py: a finished run's final agent, read deterministically and sampled."""

from __future__ import annotations

import json
import subprocess
import sys

from conftest import run_bench


def _bench(*args, results):
    return run_bench("bench_eval_mode.py", *args, results=results, timeout=240)


def test_eval_mode_reloads_the_final_agent_and_reads_it_both_ways(tmp_path):
    out = tmp_path / "sparse" / "seed0"
    run = subprocess.run([sys.executable, "-m", "rlaif_recipes.cli", "train-policy", "--out", str(out), "--task",
                          "reach", "--agent", "sac", "--reward", "sparse", "--frames", "400", "--action-repeat", "4",
                          "--seed-frames", "200", "--eval-every", "400", "--batch-size", "16", "--eval-episodes", "1",
                          "--final-eval-episodes", "1", "--no-progress"], capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    pattern = str(tmp_path / "{row}" / "seed{seed}")
    for name in ("a", "b"):
        done = _bench("--runs", pattern, "--rows", "sparse", "--seeds", "0", "--episodes", "2", "--out-name", name,
                      results=tmp_path / "results")
        assert done.returncode == 0, done.stderr[-3000:]
    a, b = (json.loads((tmp_path / "results" / f"{n}.json").read_text()) for n in ("a", "b"))
    (row,) = a["runs"]
    assert row["task"] == "reach" and row["row"] == "sparse" and row["seed"] == 0
    assert row["recorded_final"] == json.loads((out / "metrics.json").read_text())["final_success_rate"]
    for key in ("deterministic", "sampled", "replay_last_third"):
        assert 0.0 <= row[key] <= 1.0
    assert a["runs"][0]["deterministic"] == b["runs"][0]["deterministic"]  # the same episodes, the mean action
    assert a["summary"][0]["seeds"] == 1 and a["episodes"] == 2


def test_eval_mode_refuses_a_pattern_without_its_fields_or_runs(tmp_path):
    bad = _bench("--runs", str(tmp_path / "{row}"), "--rows", "env", results=tmp_path)
    assert bad.returncode != 0 and "{seed}" in bad.stderr and "Traceback" not in bad.stderr
    missing = _bench("--runs", str(tmp_path / "{row}" / "seed{seed}"), "--rows", "env", "--seeds", "0",
                     results=tmp_path)
    assert missing.returncode != 0 and "no finished run" in missing.stderr and "Traceback" not in missing.stderr

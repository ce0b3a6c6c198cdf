"""benchmarks/bench_reward_precision.py: an online run's replay as the stream of the loop's rounds, per design."""

from __future__ import annotations

import json
import math
import subprocess
import sys

from conftest import run_bench


def _bench(*args, results):
    return run_bench("bench_reward_precision.py", *args, results=results, timeout=300)


def test_the_designs_replay_the_runs_rounds_on_its_stream(tmp_path):
    out = tmp_path / "seed0"
    run = subprocess.run([sys.executable, "-m", "rlaif_recipes.cli", "train-policy", "--out", str(out), "--task",
                          "reach", "--agent", "sac", "--reward", "preference", "--teacher", "oracle", "--oracle-rule",
                          "return", "--oracle-margin", "0", "--reward-input", "state", "--frames", "600",
                          "--seed-frames", "100", "--segment", "25", "--segment-stride", "1", "--feedback-pairs", "16",
                          "--feedback-budget", "48", "--eval-every", "600", "--batch-size", "16", "--eval-episodes",
                          "1", "--final-eval-episodes", "1", "--no-eval-video", "--no-progress"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    done = _bench("--runs", str(tmp_path / "seed{seed}"), "--seeds", "0", "--designs", "run,soft10", "--passes", "2",
                  "--heldout", "64", "--out-name", "precision", results=tmp_path / "results")
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((tmp_path / "results" / "precision.json").read_text())
    rounds = json.loads((out / "metrics.json").read_text())["feedback"]["rounds"]
    assert [r["design"] for r in result["runs"]] == ["run", "soft10"]
    for row in result["runs"]:
        assert row["labels"] == sum(r["queried"] for r in rounds) and len(row["epochs"]) == len(rounds)
        assert 0.0 <= row["agreement"] <= 1.0 and -1.0 <= row["pearson"] <= 1.0
        assert math.isnan(row["near_agreement"]) or 0.0 <= row["near_agreement"] <= 1.0
        assert len(row["map"]["dense"]) == len(row["map"]["learnt"]) >= 1
    assert result["summary"][0]["design"] == "run" and "bench_reward_precision.py" in result["command"]


def test_the_bench_refuses_unfinished_runs_and_unknown_designs(tmp_path):
    missing = _bench("--runs", str(tmp_path / "seed{seed}"), "--seeds", "0", results=tmp_path)
    assert missing.returncode != 0 and "not finished runs" in missing.stderr and "Traceback" not in missing.stderr
    unknown = _bench("--runs", str(tmp_path / "seed{seed}"), "--designs", "bigger", results=tmp_path)
    assert unknown.returncode != 0 and "unknown design" in unknown.stderr and "Traceback" not in unknown.stderr

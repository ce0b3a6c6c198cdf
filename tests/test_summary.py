"""The README's results block is what benchmarks/summary.py writes from the committed JSON."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "summary.py"


def _summary():
    spec = importlib.util.spec_from_file_location("rlaif_benchmarks_summary", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_block_is_what_the_script_writes():
    summary = _summary()
    _, block, _ = summary.split_readme((ROOT / "README.md").read_text())
    assert block == summary.render(), "README.md's summary block is stale: run `python benchmarks/summary.py`"


def test_every_table_names_its_file():
    block = _summary().render()
    for name in ("pipeline_cpu/", _summary().CRITIC_SEEDS, "reward_reach_metrics.json",
                 f"{_summary().POLICY_RESULTS}/results.json", "manifest.json"):
        assert name in block


def test_check_fails_with_a_diff_on_a_stale_block(tmp_path):
    summary = _summary()
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{summary.START}\n{summary.render()}{summary.END}\n")
    ok = subprocess.run([sys.executable, str(SCRIPT), "--check", "--readme", str(readme)], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    table1 = json.loads((summary.RESULTS / "pipeline_cpu" / summary.READINGS[0][0]).read_text())["CriticGPT"]
    test = f"{table1['test']['accuracy']:.3f} ["  # Table 1's Test cell, as the block writes it
    readme.write_text(readme.read_text().replace(test, "0.999 ["))
    stale = subprocess.run([sys.executable, str(SCRIPT), "--check", "--readme", str(readme)], capture_output=True,
                           text=True)
    assert stale.returncode == 1 and "-" in stale.stdout and test in stale.stdout
    assert summary.main(["--readme", str(readme)]) == 0 and summary.main(["--check", "--readme", str(readme)]) == 0


def test_policy_rows_reads_the_runs_list_schema(tmp_path):
    """The policy table reads rows of task, reward, seed, frames, final_success (the file's ``runs`` list)."""
    runs = [{"task": t, "reward": w, "seed": s, "frames": 30000, "final_success": v, "eval_episodes": 5,
             "last5_success": v, "curve": [[0, 0.0]] + [[6000 * k, v] for k in range(1, 6)]}
            for t in ("reach", "reach-wall") for w, v in (("env", 0.8), ("oracle-online", 0.4)) for s in (0, 1)]
    where = tmp_path / _summary().POLICY_RESULTS
    where.mkdir()
    for payload in ({"runs": runs}, runs):
        (where / "results.json").write_text(json.dumps(payload))
        lines = _summary().policy_rows(tmp_path)
        assert "| reach | env | 2 | 0.80 [0.80, 0.80] | 0.80 | – | – | – |" in lines, lines
        assert "| reach-wall | oracle-online | 2 | 0.40 [0.40, 0.40] | 0.40 | 0.50 [0.50, 0.50] | – | – |" in lines
        assert any("30K frames" in line and "over 5 evaluation episodes" in line for line in lines)


def test_online_design_summary_reads_the_policy_entropy_by_third(tmp_path):
    """benchmarks/online_design_summary.py's entropy_by_third: the CSV logger's entropy averaged per third of the
    run and the last temperature; None for a run without those logs."""
    spec = importlib.util.spec_from_file_location("online_design_summary",
                                                  ROOT / "benchmarks" / "online_design_summary.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    scalars = tmp_path / "run" / "logs" / "train_policy" / "scalars" / "train"
    scalars.mkdir(parents=True)
    (scalars / "entropy.csv").write_text("".join(f"{100 * i},{v}\n" for i, v in enumerate([3, 3, 1, 1, -4, -2])))
    (scalars / "alpha.csv").write_text("100,0.1\n200,0.05\n300,0.01\n")
    got = module.entropy_by_third(tmp_path / "run")
    assert got == {"entropy_thirds": [3.0, 1.0, -3.0], "alpha_last": 0.01}
    assert module.entropy_by_third(tmp_path / "missing") is None


def test_reward_by_distance_bins_the_learnt_reward_by_hand_goal_distance(tmp_path):
    """benchmarks/bench_reward_by_distance.py's by_distance: rows binned by the hand (obs[0:3]) to goal (obs[36:39])
    distance, each bin's learnt mean and spread and dense mean; empty bins left out."""
    import pytest
    import torch
    from tensordict import TensorDict

    spec = importlib.util.spec_from_file_location("bench_reward_by_distance",
                                                  ROOT / "benchmarks" / "bench_reward_by_distance.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    obs = torch.zeros(4, 39)
    obs[:, 0] = torch.tensor([0.01, 0.03, 0.04, 0.5])  # hand x; the goal at the origin
    rows = TensorDict({"observation": obs, "env_reward": torch.tensor([[10.0], [8.0], [6.0], [1.0]])}, [4])
    bins = module.by_distance(rows, torch.tensor([1.0, 0.5, 0.3, -1.0], dtype=torch.float64), bins=(0, 0.02, 0.05, 0.1, 1))
    assert [(b["from_m"], b["rows"]) for b in bins] == [(0, 1), (0.02, 2), (0.1, 1)]
    assert bins[1]["learnt_mean"] == pytest.approx(0.4) and bins[1]["learnt_std"] == pytest.approx(0.1)
    assert bins[1]["dense_mean"] == pytest.approx(7.0) and bins[2]["share"] == pytest.approx(0.25)
    (tmp_path / "reward_model").mkdir()
    (tmp_path / "reward_model" / "model.json").write_text("{}")  # a model but no kept replay: refused first
    assert module.main([str(tmp_path)]) == 2


def test_vision_transfer_difference_views_show_what_moved():
    """benchmarks/bench_vision_transfer.py's diff variant: each frame's difference from its episode's first frame
    (pretraining) or its segment's first shown frame (the probe), grey where nothing moved, beside the frame."""
    import torch

    spec = importlib.util.spec_from_file_location("bench_vision_transfer",
                                                  ROOT / "benchmarks" / "bench_vision_transfer.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    owner = torch.tensor([0, 0, 0, 1, 1, 2])
    assert module.first_frames(owner).tolist() == [0, 0, 0, 3, 3, 5]
    a = torch.full((1, 3, 4, 4), 100, dtype=torch.uint8)
    b = a.clone()
    b[..., 0, 0] = 200
    d = module.difference_frames(torch.cat([a, b]), a)
    assert d[0].unique().tolist() == [128] and d[1, :, 0, 0].tolist() == [178] * 3 and d[1, :, 1, 1].tolist() == [128] * 3
    assert module.difference_frames(a, torch.full_like(a, 255)).min() == 50  # signed, halved: no wrap-around
    pairs = torch.randint(0, 256, (2, 2, 3, 3, 64, 64), dtype=torch.uint8)
    seen = module.views(pairs, None, module.VARIANTS["preset-diff"], 64, None, reference=pairs[:, :, :1])
    assert len(seen) == 2 and seen[1].shape == pairs.shape and seen[1][:, :, 0].unique().tolist() == [128]
    assert len(module.views(pairs, None, module.VARIANTS["preset"], 64, None)) == 1

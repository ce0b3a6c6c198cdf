"""Smoke runs of `rlaif train-policy` (both agents) and `rlaif compare-rewards`, and resume after SIGKILL."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_image
import torch

from rlaif.reward import RewardModel, RewardModelConfig, save_reward_model
from rlaif.reward.liv import LIVEncoder, LIVReward, load_liv, save_liv

TINY = ["--task", "reach", "--image-size", "32", "--hidden-dim", "32", "--batch-size", "16", "--eval-episodes", "1",
        "--final-eval-episodes", "1", "--no-progress"]


def _cmd(command, out, *args):
    return [sys.executable, "-m", "rlaif_recipes.cli", command, "--out", str(out), *args]


def _run(command, out, *args, timeout=240):
    proc = subprocess.run(_cmd(command, out, *args), capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _reward_model(path):
    torch.manual_seed(0)
    save_reward_model(path, RewardModel(RewardModelConfig(channels=4, hidden=8, ensemble_size=2)))
    return str(path)


def _liv(path):
    torch.manual_seed(0)
    save_liv(path, LIVReward(LIVEncoder(8, 4), torch.randn(8)))
    return str(path)


def test_save_load_liv_roundtrip(tmp_path):
    reward = LIVReward(LIVEncoder(8, 4), torch.randn(8))
    save_liv(tmp_path / "liv", reward)
    loaded = load_liv(tmp_path / "liv")
    pixels = torch.randint(0, 255, (3, 3, 32, 32), dtype=torch.uint8)
    torch.testing.assert_close(loaded.rewards(pixels), reward.eval().rewards(pixels))


def test_sac_with_reward_model_smoke(tmp_path):
    rm = _reward_model(tmp_path / "rm")
    out = tmp_path / "run"
    # action repeat 4: 125-step episodes; 100 steps in batches of 50, the first 25 uniform
    _run("train-policy", out, "--agent", "sac", "--reward", "reward_model", "--reward-model", rm, "--frames", "400",
         "--seed-frames", "100", "--eval-every", "200", "--action-repeat", "4", "--no-reward-normalise", *TINY)
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 400 and m["agent"] == "sac" and m["reward"] == "reward_model"
    assert [e["frame"] for e in m["evals"]] == [0, 200, 400]
    assert all(e["success_rate"] in (0.0, 1.0) for e in m["evals"])  # one eval episode each (TINY)
    assert m["evals"][-1]["return"] is None  # the state agent's eval env does not render for the reward
    assert m["updates"] == 2 * 25  # one update per 2 steps in each batch once the seed steps are in
    assert m["replay_rows"] == 100 + m["episodes_started"]
    frames = np.load(out / "final_frames.npz")["frames"]
    assert frames.shape == (3, 3, 32, 32) and frames.dtype == np.uint8
    import cv2

    cap = cv2.VideoCapture(str(out / "videos" / "eval_0000400.mp4"))  # the final evaluation episode, decoded
    decoded = []
    ok, frame = cap.read()
    while ok:
        decoded.append(frame)
        ok, frame = cap.read()
    cap.release()
    assert len(decoded) == 126 and decoded[0].shape[:2] == (32, 32)  # 125 steps + the reset frame
    assert max(float(f.std()) for f in decoded) > 1.0  # not blank
    scalars = out / "logs" / "train_policy" / "scalars"
    for name in ("eval/success_rate", "eval/env_return", "train/fps", "train/loss_qvalue", "train/reward"):
        rows = list(csv.reader(open(scalars / f"{name}.csv")))
        assert rows and all(math.isfinite(float(r[-1])) for r in rows), name
    # the learner's reward is the reward model's: the logged training reward lies in its tanh range
    values = [float(r[-1]) for r in csv.reader(open(scalars / "train" / "reward.csv"))]
    assert all(-1.0 <= v <= 1.0 for v in values)


def test_drqv2_with_liv_reward_smoke(tmp_path):
    liv = _liv(tmp_path / "liv")
    out = tmp_path / "run"
    # action repeat 8: 63-step episodes; 50 steps in batches of 10, the first 20 steps uniform
    _run("train-policy", out, "--agent", "drqv2", "--reward", "liv", "--liv", liv, "--frames", "400",
         "--action-repeat", "8", "--seed-frames", "160", "--eval-every", "400", "--feature-dim", "8",
         "--frames-per-batch", "10", "--no-reward-normalise", *TINY)
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 400 and [e["frame"] for e in m["evals"]] == [0, 400]
    assert m["updates"] == 4 * 5  # batches ending at steps 20, 30, 40, 50; one update per 2 steps
    assert m["replay_rows"] == 50 + m["episodes_started"]
    # drqv2 evaluates on rendered frames with the training reward: LIV's cosine similarity, |r| <= 1 per step
    assert m["evals"][-1]["return"] is not None and abs(m["evals"][-1]["return"]) <= 63 + 1e-3
    assert (out / "videos" / "eval_0000000.mp4").exists() and (out / "videos" / "eval_0000400.mp4").exists()
    assert np.load(out / "final_frames.npz")["frames"].shape == (3, 3, 32, 32)


def test_train_policy_resumes_after_sigkill(tmp_path):
    # action repeat 4: 125-step episodes; 400 steps; checkpoints every 100 steps, i.e. inside an episode
    out = tmp_path / "run"
    args = ["--agent", "sac", "--reward", "sparse", "--frames", "1600", "--action-repeat", "4", "--seed-frames", "400",
            "--eval-every", "400", *TINY]
    proc = subprocess.Popen(_cmd("train-policy", out, *args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    state = out / "checkpoint" / "latest" / "state.json"
    deadline = time.time() + 200
    while time.time() < deadline and not (state.exists() and json.loads(state.read_text())["steps"] >= 100):
        time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()[-2000:]
    # killed at a known point: right after the first checkpoint (100 steps), in the collection that follows it;
    # the next checkpoint is 100 steps (seconds) away, far beyond the 50 ms polling
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "metrics.json").exists()
    killed_at = json.loads(state.read_text())["steps"]
    assert killed_at == 100
    resumed = _run("train-policy", out, *args)
    assert f"resumed from {out / 'checkpoint' / 'latest'} at frame {killed_at * 4}" in resumed.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["resumes"] == 1 and m["frames"] == 1600
    # every evaluation exactly once, none lost or repeated across the kill
    assert [e["frame"] for e in m["evals"]] == list(range(0, 1601, 400))
    # updates: 25 per 50-step batch once the 100 seed steps are in, exactly as an uninterrupted run
    assert m["updates"] == 7 * 25
    # replay: one row per step plus one per episode start; the kill cut an episode at killed_at and the
    # resumed env started a new one there
    starts = math.ceil(killed_at / 125) + math.ceil((400 - killed_at) / 125)
    assert m["episodes_started"] == starts
    assert m["replay_rows"] == 400 + starts
    # the CSV log continues the killed run's (TorchRL's CSVLogger appends)
    logged = {int(r[0]) for r in csv.reader(open(out / "logs" / "train_policy" / "scalars" / "eval" / "success_rate.csv"))}
    assert logged == set(range(0, 1601, 400))
    # resuming the run under another budget would mix two runs in one result: refused before any work
    changed = [a if a != "1600" else "3200" for a in args]
    refused = subprocess.run(_cmd("train-policy", out, *changed), capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "other settings (frames: 1600 -> 3200)" in refused.stderr
    assert json.loads((out / "metrics.json").read_text()) == m


def test_train_policy_rejects_bad_arguments(tmp_path):
    from rlaif_recipes.train_policy import TrainPolicyConfig

    cases = [
        ({"reward": "reward_model"}, "needs --reward-model DIR"),
        ({"reward": "reward_model", "reward_model": str(tmp_path)}, "no model.json there"),
        ({"reward": "liv"}, "needs --liv DIR"),
        ({"reward": "dense"}, "reward must be one of"),
        ({"agent": "ppo", "reward": "env"}, "agent must be one of"),
        ({"preset": "gpu", "reward": "env"}, "preset must be one of"),
        ({"reward": "env", "frames": 0}, "frames must be >= 1"),
        ({"task": "no-such-task", "reward": "env"}, "no-such-task"),
        ({"reward": "reward_model", "reward_model": _reward_model(tmp_path / "rm"), "reward_normalise": True},
         "no reward_norm"),
    ]
    for kwargs, message in cases:
        with pytest.raises((ValueError, KeyError), match=message):
            TrainPolicyConfig(out=str(tmp_path / "x"), **kwargs)
    # presets fill what the flags leave unset; flags win
    paper = TrainPolicyConfig(reward="env", preset="paper", batch_size=64)
    assert (paper.frames, paper.image_size, paper.frame_stack, paper.action_repeat, paper.seed_frames,
            paper.n_step, paper.lr, paper.tau, paper.batch_size) == (300_000, 84, 3, 2, 4000, 3, 1e-4, 0.01, 64)
    assert TrainPolicyConfig(reward="env", agent="sac").n_step == 1
    # at the command line the error reaches the user as a message, not a traceback
    proc = subprocess.run(_cmd("train-policy", tmp_path / "x", "--reward", "reward_model"), capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "needs --reward-model DIR" in proc.stderr and "Traceback" not in proc.stderr


def test_the_comparison_summarises_online_feedback_per_row(tmp_path):
    from rlaif.eval.comparison import comparison_table, write_comparison

    def rnd(labels, agreement, decided, heldout, pairs):
        return {"labels_total": labels, "teacher_agreement": agreement, "teacher_decided": decided,
                "heldout_agreement": heldout, "heldout_decided": pairs}

    seed0 = [rnd(32, None, 0, float("nan"), 0), rnd(64, 0.5, 4, 0.6, 10)]
    seed1 = [rnd(32, 1.0, 2, 0.8, 20), rnd(64, 0.75, 4, 0.9, 30)]
    runs = [{"task": "reach", "label": "critic-online", "final_success": f, "final_env_return": 1.0, "feedback": fb}
            for f, fb in ((0.2, seed0), (0.4, seed1))]
    curve = [(0, 0.0), (1000, 0.0), (2000, 0.6), (2500, 0.2), (3000, 1.0)]  # the last third: frames 2000-3000
    runs.append({"task": "reach", "label": "env", "final_success": 1.0, "final_env_return": 2.0, "feedback": None,
                 "curve": curve})
    online, env = comparison_table(runs)
    assert env["late_success_mean"] == pytest.approx(0.6) and "late_success_mean" not in online  # no curves
    # pooled over rounds and seeds: (0.5 * 4 + 1.0 * 2 + 0.75 * 4) / 10 decided pairs; held-out after the last rounds
    assert online["teacher_agreement"] == pytest.approx(0.7) and online["teacher_decided"] == 10
    assert online["reward_heldout_agreement"] == pytest.approx(0.75) and online["reward_heldout_pairs"] == 40
    assert online["labels_per_run"] == 64 and "teacher_agreement" not in env
    text = write_comparison(tmp_path, {"results": [online, env]}, "caption")
    assert "| reach | critic-online | 64 | 0.70 (10) | 0.75 (40) |" in text
    assert "| reach | env | 1 | 1.00 ± 0.00 | 0.36 | – | – | – | 2.0 ± 0.0 | – |" in text  # no seeds: no intervals
    assert len(list(csv.DictReader(open(tmp_path / "results.csv")))) == 2


def test_the_comparison_pairs_rows_with_the_dense_reward_sparse_and_liv_by_seed():
    from rlaif.eval.comparison import comparison_table, paired_bootstrap

    finals = {"env": [0.8, 0.6, 1.0], "sparse": [0.0, 0.2, 0.0], "oracle-online": [0.8, 0.3, 0.9]}
    runs = [{"task": "reach", "label": name, "reward": name, "seed": seed, "final_success": v, "final_env_return": 0.0,
             "curve": [(0, 0.0), (100, v)], "seconds": {"total": 100.0 if name == "env" else 150.0}}
            for name, values in finals.items() for seed, v in enumerate(values)]
    table = {row["reward"]: row for row in comparison_table(runs)}
    online = table["oracle-online"]
    assert online["vs_env"]["value"] == pytest.approx(2.0 / 2.4) and online["vs_env"]["seeds"] == 3
    assert online["vs_sparse"]["value"] == pytest.approx(2.0 / 3 - 0.2 / 3)
    assert online["vs_env"]["lo"] <= online["vs_env"]["value"] <= online["vs_env"]["hi"]
    assert "vs_liv" not in online and "vs_env" not in table["env"]  # no LIV row; no row is its own baseline
    assert online["cost_vs_env"] == pytest.approx(1.5) and online["last5_success_mean"] == pytest.approx(
        (0.4 + 0.15 + 0.45) / 3)
    lo, hi = online["final_success_ci95"]
    assert 0.3 <= lo <= 2.0 / 3 <= hi <= 0.9
    # paired: a row that equals its baseline on every seed has a zero-width difference interval
    same = paired_bootstrap({0: 0.1, 1: 0.9}, {0: 0.1, 1: 0.9}, stat="diff")
    assert (same["lo"], same["value"], same["hi"]) == (0.0, 0.0, 0.0)
    assert paired_bootstrap({0: 0.5}, {1: 0.5}, stat="diff") is None  # no shared seed
    with pytest.raises(ValueError, match="stat must be"):
        paired_bootstrap({0: 0.5}, stat="median")


def test_compare_rewards_workers_run_seed_by_seed_and_match_one_worker(tmp_path):
    from rlaif_recipes.compare_rewards import CompareRewardsConfig, run

    common = dict(tasks=("reach",), seeds=(0, 1), rewards=("env", "sparse"), frames=100, seed_frames=50,
                  eval_every=100, eval_episodes=1, hidden_dim=16, batch_size=8, progress=False)
    two = run(CompareRewardsConfig(out=str(tmp_path / "two"), workers=2, first_seed_only=("sparse",), **common))
    assert sorted((r["reward"], r["seed"]) for r in two["runs"]) == [("env", 0), ("env", 1), ("sparse", 0)]
    assert len({r["final_env_return"] for r in two["runs"]}) == 3  # distinct runs, not one copied
    assert {r["reward"]: r["seeds"] for r in two["results"]} == {"env": 2, "sparse": 1}
    assert "| reach | sparse | 1 |" in (tmp_path / "two" / "results.md").read_text()
    # a run in a worker process is the run of the same seed in this process
    one = run(CompareRewardsConfig(out=str(tmp_path / "one"), **{**common, "seeds": (1,), "rewards": ("env",)}))
    assert [(r["final_env_return"], r["curve"]) for r in one["runs"]] == [
        (r["final_env_return"], r["curve"]) for r in two["runs"] if (r["reward"], r["seed"]) == ("env", 1)]
    # started seed by seed: every reward of seed 0 before any of seed 1
    started = sorted((p.stat().st_mtime_ns, json.loads(p.read_text())["seed"])
                     for p in (tmp_path / "two" / "runs" / "reach").glob("*/seed*/config.json"))
    assert [s for _, s in started] == [0, 0, 1]
    with pytest.raises(ValueError, match="--workers must be >= 1"):
        CompareRewardsConfig(out=str(tmp_path / "bad"), workers=0, **common)
    with pytest.raises(ValueError, match="--first-seed-only names rows"):
        CompareRewardsConfig(out=str(tmp_path / "bad"), first_seed_only=("reward_model",), **common)


def test_compare_rewards_refuses_a_run_it_cannot_resume_before_any_run_starts(tmp_path):
    """A saved run whose settings differ from the command's is refused up front, naming the flag that resumes it,
    not in a worker after the runs before it have taken their hours."""
    from rlaif_recipes._config import InputError, config_to_dict
    from rlaif_recipes.compare_rewards import CompareRewardsConfig, run
    from rlaif_recipes.train_policy import TrainPolicyConfig

    common = dict(tasks=("reach",), rewards=("env",), frames=100, seed_frames=50, eval_every=100, eval_episodes=1,
                  hidden_dim=16, batch_size=8, progress=False)
    saved = tmp_path / "cmp" / "runs" / "reach" / "env" / "seed1"
    (saved / "checkpoint").mkdir(parents=True)  # seed 1 was started at 200 frames and stopped
    earlier = TrainPolicyConfig(out=str(saved), task="reach", agent="sac", reward="env", seed=1, frames=200,
                                seed_frames=50, eval_every=100, eval_episodes=1, hidden_dim=16, batch_size=8,
                                progress=False)
    (saved / "config.json").write_text(json.dumps(config_to_dict(earlier)))
    with pytest.raises(InputError, match=r"seed1 holds a run with other settings \(frames: 200 -> 100\); resume "
                                         r"it with the same flags \(--frames 200\)"):
        run(CompareRewardsConfig(out=str(tmp_path / "cmp"), seeds=(0, 1), **common))
    assert not (tmp_path / "cmp" / "runs" / "reach" / "env" / "seed0").exists()  # nothing ran


def test_compare_rewards_workers_die_with_a_killed_parent(tmp_path):
    """Killing the command alone (SIGKILL, no process group) must not leave runs writing their directories."""
    out = tmp_path / "cmp"
    proc = subprocess.Popen(_cmd("compare-rewards", out, "--tasks", "reach", "--seeds", "0,1", "--rewards", "env",
                                 "--frames", "4000", "--seed-frames", "100", "--eval-every", "4000",
                                 "--eval-episodes", "1", "--hidden-dim", "16", "--batch-size", "8", "--no-progress",
                                 "--workers", "2"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    configs = [out / "runs" / "reach" / "env" / f"seed{s}" / "config.json" for s in (0, 1)]
    deadline = time.time() + 120
    while not all(c.exists() for c in configs) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert all(c.exists() for c in configs), "the two worker runs never started"
    children = [int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()]
    workers = [c for c in children if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
    assert len(workers) >= 2
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    alive = workers
    while alive and time.time() < deadline:
        time.sleep(0.2)
        alive = [w for w in alive if Path(f"/proc/{w}").exists()
                 and Path(f"/proc/{w}/stat").read_text().split()[2] != "Z"]
    assert not alive, f"workers {alive} outlived their killed parent"
    assert not any((c.parent / "metrics.json").exists() for c in configs)  # they were stopped mid-run


@pytest.mark.slow
def test_compare_rewards_table_plots_and_skip_on_rerun(tmp_path):
    rm = _reward_model(tmp_path / "rm")
    liv = _liv(tmp_path / "liv")
    out = tmp_path / "cmp"
    args = ["--tasks", "reach", "--seeds", "0,1", "--rewards", "env,reward_model,liv,preference", "--reward-models",
            f"oracle={rm}", "--liv", liv, "--frames", "200", "--seed-frames", "100", "--eval-every", "200",
            "--eval-episodes", "1", "--image-size", "32", "--hidden-dim", "16", "--batch-size", "8", "--no-progress",
            "--online-teachers", "oracle", "--feedback-every", "50", "--feedback-pairs", "4", "--feedback-budget", "8",
            "--segment", "10", "--segment-stride", "1", "--online-fit-frames", "none", "--online-epochs", "20",
            "--workers", "1"]  # the last four: not the cpu preset's (125-step segments, 5 steps a frame)
    _run("compare-rewards", out, *args, timeout=300)
    result = json.loads((out / "results.json").read_text())
    rows = {r["reward"]: r for r in result["results"]}
    assert set(rows) == {"env", "reward_model (oracle)", "liv (compact)", "oracle-online"}
    # one row per run, in the schema, with the canonical reward names
    assert sorted((r["reward"], r["seed"]) for r in result["runs"]) == sorted(
        (name, seed) for name in ("env", "oracle-offline", "liv", "oracle-online") for seed in (0, 1))
    online = [r for r in result["runs"] if r["reward"] == "oracle-online"]
    # 100 env steps in batches of 50: one round at step 50; none at the last step (nothing would learn from it)
    assert all([x["queried"] for x in r["feedback"]] == [4] and r["frames"] == 200 for r in online)
    assert_image(out / "feedback_rounds.png")
    for r in rows.values():
        assert r["seeds"] == 2 and len(r["final_success_per_seed"]) == 2
        assert abs(r["final_success_mean"] - np.mean(r["final_success_per_seed"])) < 1e-9
    table = (out / "results.md").read_text()
    assert "| reach | reward_model (oracle) |" in table
    assert len(list(csv.DictReader(open(out / "results.csv")))) == 4
    assert_image(out / "success_curves.png")
    assert_image(out / "frames_strip_reach.png", (30, 90))
    run_metrics = out / "runs" / "reach" / "env" / "seed1" / "metrics.json"
    stamp = run_metrics.stat().st_mtime_ns
    start = time.time()
    _run("compare-rewards", out, *args, timeout=120)
    assert run_metrics.stat().st_mtime_ns == stamp  # finished runs are skipped on rerun
    assert time.time() - start < 60
    assert json.loads((out / "results.json").read_text())["results"] == result["results"]


def test_drqv2_checkpoint_roundtrip_restores_everything(tmp_path):
    """Networks, target critic, optimizers, the scheduled std and the replay come back from a checkpoint."""
    from tensordict import TensorDict
    from torchrl.data import Bounded

    from rlaif.agents import DrQV2Agent, latest_checkpoint, load_checkpoint, make_policy_replay, save_checkpoint

    hp = dict(image_size=16, hidden_dim=16, feature_dim=8, std_steps=100)
    spec = Bounded(-1.0, 1.0, (4,))
    torch.manual_seed(0)
    agent = DrQV2Agent(spec, torch.device("cpu"), **hp)
    replay = make_policy_replay("drqv2", 100, scratch=tmp_path / "scratch_a")
    t = 30
    replay.extend_batch(TensorDict({
        "pixels": torch.randint(0, 255, (t, 3, 16, 16), dtype=torch.uint8), "action": torch.rand(t, 4) * 2 - 1,
        "step_count": torch.arange(t).unsqueeze(-1),
        "next": {"pixels": torch.randint(0, 255, (t, 3, 16, 16), dtype=torch.uint8), "reward": torch.randn(t, 1),
                 "env_reward": torch.zeros(t, 1), "success": torch.zeros(t, 1, dtype=torch.bool),
                 "terminated": torch.zeros(t, 1, dtype=torch.bool), "truncated": torch.zeros(t, 1, dtype=torch.bool)},
    }, [t]))
    agent.set_step(40)
    for _ in range(2):
        agent.update(replay.sample(4))
    save_checkpoint(tmp_path / "ckpt", agent, replay, {"steps": 40, "evals": []})
    torch.manual_seed(1)
    fresh = DrQV2Agent(spec, torch.device("cpu"), **hp)
    fresh_replay = make_policy_replay("drqv2", 100, scratch=tmp_path / "scratch_b")
    counters = load_checkpoint(latest_checkpoint(tmp_path / "ckpt"), fresh, fresh_replay)
    assert counters["steps"] == 40
    a, b = agent.loss.state_dict(), fresh.loss.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(k.startswith("target_critic_params") for k in a)
    assert not torch.equal(a["target_critic_params.Q1.0.weight"], a["critic_params.Q1.0.weight"])
    for name, opt in agent.optimizers().items():
        sa, sb = opt.state_dict()["state"], fresh.optimizers()[name].state_dict()["state"]
        assert sa.keys() == sb.keys() and all(torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sa)
    assert math.isclose(fresh.policy.stddev, agent.schedule(40), rel_tol=1e-6) and fresh.policy.stddev < 1.0
    assert fresh_replay.written == replay.written
    g = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    assert (fresh_replay.sample(8, generator=g()) == replay.sample(8, generator=g())).all()


@pytest.mark.slow
def test_two_env_workers_use_a_multisync_collector(tmp_path):
    out = tmp_path / "run"
    _run("train-policy", out, "--agent", "sac", "--reward", "sparse", "--frames", "800", "--action-repeat", "4",
         "--seed-frames", "200", "--eval-every", "800", "--workers", "2", *TINY)
    m = json.loads((out / "metrics.json").read_text())
    # 200 steps in 2 batches of 2 workers x 50 steps; each worker is its own replay stream with its own episode
    assert m["frames"] == 800 and m["updates"] == 2 * 50
    assert m["episodes_started"] == 2 and m["replay_rows"] == 200 + 2


def test_sac_temperature_settings_reach_the_agent():
    """--alpha-lr and --init-alpha set SAC's temperature optimiser and start; a non-positive one is refused."""
    from torchrl.data import Bounded

    from rlaif.agents import make_agent
    from rlaif_recipes.train_policy import TrainPolicyConfig, agent_for

    config = TrainPolicyConfig(agent="sac", reward="env", alpha_lr=1e-3, init_alpha=0.02)
    agent = agent_for(config, Bounded(-1.0, 1.0, (4,)), torch.device("cpu"))
    assert agent.alpha_optim.param_groups[0]["lr"] == pytest.approx(1e-3)
    assert float(agent.loss.log_alpha.exp()) == pytest.approx(0.02)
    default = make_agent("sac", Bounded(-1.0, 1.0, (4,)), torch.device("cpu"), hidden_dim=8)
    assert default.alpha_optim.param_groups[0]["lr"] == pytest.approx(1e-4)  # PEBBLE's
    with pytest.raises(ValueError, match="alpha_lr must be > 0"):
        TrainPolicyConfig(agent="sac", reward="env", alpha_lr=0.0)


def test_a_scheduled_temperature_follows_its_schedule_and_not_its_optimiser():
    """--alpha-end: SAC's temperature goes linearly from --init-alpha to alpha_end over the run's env steps, whatever
    the updates do; the learned one moves with its optimiser. A drqv2 agent or an end above the start is refused."""
    from tensordict import TensorDict
    from torchrl.data import Bounded

    from rlaif_recipes.train_policy import TrainPolicyConfig, agent_for

    config = TrainPolicyConfig(agent="sac", reward="env", frames=400, action_repeat=2, init_alpha=0.1, alpha_end=0.0,
                               alpha_lr=0.1, hidden_dim=16)
    agent = agent_for(config, Bounded(-1.0, 1.0, (4,)), torch.device("cpu"))
    learned = agent_for(TrainPolicyConfig(agent="sac", reward="env", alpha_lr=0.1, hidden_dim=16),
                        Bounded(-1.0, 1.0, (4,)), torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    batch = TensorDict({"observation": torch.randn(16, 39, generator=g),
                        "action": torch.rand(16, 4, generator=g) * 2 - 1,
                        "next": {"observation": torch.randn(16, 39, generator=g),
                                 "reward": torch.randn(16, 1, generator=g),
                                 "done": torch.zeros(16, 1, dtype=torch.bool),
                                 "terminated": torch.zeros(16, 1, dtype=torch.bool)}}, [16])
    for step, alpha in ((0, 0.1), (50, 0.075), (150, 0.025), (200, 0.0), (500, 0.0)):  # 200 env steps in the run
        agent.set_step(step)
        for _ in range(3):
            agent.update(batch)
            learned.update(batch)
        assert float(agent.loss.log_alpha.exp()) == pytest.approx(alpha, abs=1e-7), step
    assert not agent.alpha_optim.state  # never stepped
    assert abs(float(learned.loss.log_alpha.exp()) - 0.1) > 0.01  # 15 steps at lr 0.1 move a learned one
    with pytest.raises(ValueError, match="alpha-end"):
        TrainPolicyConfig(agent="drqv2", reward="env", alpha_end=0.0)
    with pytest.raises(ValueError, match="alpha-end"):
        TrainPolicyConfig(agent="sac", reward="env", init_alpha=0.1, alpha_end=0.2)


def test_a_tampered_checkpoint_is_refused_not_executed(tmp_path):
    """agent.pt is loaded with weights_only=True: a pickle that would run code raises CheckpointError."""
    import pickle

    from torchrl.data import Bounded

    from rlaif.agents import CheckpointError, load_checkpoint, make_agent, make_policy_replay, save_checkpoint

    agent = make_agent("sac", Bounded(-1.0, 1.0, (4,)), torch.device("cpu"), hidden_dim=8)
    replay = make_policy_replay("sac", 10, scratch=tmp_path / "scratch")
    ckpt = save_checkpoint(tmp_path / "ckpt", agent, replay, {"steps": 0})
    marker = tmp_path / "executed"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    (ckpt / "agent.pt").write_bytes(pickle.dumps({"loss": Payload()}))
    with pytest.raises(CheckpointError, match="other than tensors"):
        load_checkpoint(ckpt, agent, replay)
    assert not marker.exists()  # the payload never ran
    (ckpt / "agent.pt").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="agent.pt"):
        load_checkpoint(ckpt, agent, replay)


def test_a_reward_is_refused_on_frames_it_was_not_trained_on(tmp_path):
    """model.json / liv.json carry the frames' size and camera; a mismatch fails at the boundary, naming both."""
    from rlaif_recipes.train_policy import TrainPolicyConfig
    from rlaif.envs import make_metaworld_env
    from rlaif.reward import RewardModelTransform, load_reward_model
    from torchrl.envs import TransformedEnv

    torch.manual_seed(0)
    path = tmp_path / "rm"
    save_reward_model(path, RewardModel(RewardModelConfig(channels=4, hidden=8, ensemble_size=2)),
                      frames={"image_size": 32, "camera": "corner2", "frame_stride": 5})
    with pytest.raises(ValueError, match=r"image_size=32.*image_size=48"):
        TrainPolicyConfig(out=str(tmp_path / "x"), reward="reward_model", reward_model=str(path), image_size=48)
    with pytest.raises(ValueError, match=r"camera='corner2'.*camera='corner3'"):
        TrainPolicyConfig(out=str(tmp_path / "x"), reward="reward_model", reward_model=str(path), image_size=32,
                          camera="corner3")
    TrainPolicyConfig(out=str(tmp_path / "x"), reward="reward_model", reward_model=str(path), image_size=32)
    env = TransformedEnv(make_metaworld_env("reach", image_size=48, seed=0),
                         RewardModelTransform(load_reward_model(path)))
    with pytest.raises(ValueError, match="trained on 32x32 frames, but the env gives 48x48"):
        env.rollout(2)
    env.close()
    ok = TransformedEnv(make_metaworld_env("reach", image_size=32, seed=0), RewardModelTransform(load_reward_model(path)))
    assert ok.rollout(2)["next", "reward"].shape == (2, 1)
    ok.close()
    liv = tmp_path / "liv"
    save_liv(liv, LIVReward(LIVEncoder(8, 4), torch.randn(8)), extra={"frames": {"image_size": 64, "camera": "corner2"}})
    with pytest.raises(ValueError, match="image_size=64"):
        TrainPolicyConfig(out=str(tmp_path / "x"), reward="liv", liv=str(liv), image_size=32)


def test_a_truncated_safetensors_file_names_the_file_and_the_fix(tmp_path):
    path = Path(_reward_model(tmp_path / "rm"))
    data = (path / "model.safetensors").read_bytes()
    (path / "model.safetensors").write_bytes(data[: len(data) // 2])
    from rlaif.reward import load_reward_model

    with pytest.raises(ValueError, match=r"model.safetensors is not a readable safetensors file.*retrain"):
        load_reward_model(path)
    liv = Path(_liv(tmp_path / "liv"))
    (liv / "liv.safetensors").write_bytes(b"\x08\x00")
    with pytest.raises(ValueError, match="liv.safetensors is not a readable safetensors file"):
        load_liv(liv)


def test_a_state_run_keeps_simulator_states_that_render_its_segments_later(tmp_path):
    """--sim-state: a state-only SAC run renders nothing, and every replayed state can be drawn afterwards."""
    from rlaif.agents.checkpoint import latest_checkpoint
    from rlaif.agents.training import make_policy_replay
    from rlaif.envs import StateRenderer
    from rlaif_recipes.train_policy import TrainPolicyConfig, run

    out = tmp_path / "run"
    config = TrainPolicyConfig(out=str(out), task="reach", agent="sac", reward="env", frames=240, seed_frames=120,
                               eval_every=240, eval_episodes=1, hidden_dim=16, batch_size=8, action_repeat=4,
                               progress=False, eval_video=False, sim_state=True, image_size=32)
    assert not config.pixels_needed
    run(config)
    ckpt = latest_checkpoint(out / "checkpoint")
    meta = json.loads((ckpt / "replay" / "replay.json").read_text())
    replay = make_policy_replay("sac", meta["capacity"], streams=meta["streams"], scratch=tmp_path / "scratch",
                                sim_state=True)
    replay.loads(ckpt / "replay")
    from rlaif.reward import ORACLE_KEYS

    pairs = replay.sample_segments(3, 6, generator=torch.Generator().manual_seed(0), stride=2,
                                   keys=["observation", "sim_state"], extra_keys=ORACLE_KEYS)  # the truth's keys too
    states = pairs["segment_0", "sim_state"]
    assert states.shape[:2] == (3, 3) and states.dtype == torch.float64
    renderer = StateRenderer("reach", image_size=32)
    frames = renderer(states)
    assert frames.shape == (3, 3, 3, 32, 32) and frames.float().std() > 5
    for state, obs in zip(states.reshape(-1, states.shape[-1]), pairs["segment_0", "observation"].reshape(-1, 39)):
        renderer.env.set_sim_state(state.numpy())  # the stored state is the one the stored observation saw
        np.testing.assert_allclose(renderer.env._mw._get_obs()[:7], obs[:7].numpy(), atol=1e-5)
    renderer.close()


def test_the_soft_oracle_is_refused_where_it_has_no_meaning():
    """--oracle-temperature softens the segment-return teacher only; elsewhere it is refused before any work."""
    from rlaif_recipes.train_policy import TrainPolicyConfig

    ok = TrainPolicyConfig(agent="sac", reward="preference", teacher="oracle", oracle_rule="return",
                           oracle_temperature=10.0, reward_input="state")
    assert ok.oracle_temperature == 10.0
    with pytest.raises(ValueError, match="needs --teacher oracle --oracle-rule return"):
        TrainPolicyConfig(agent="sac", reward="preference", teacher="oracle", oracle_rule="dataset",
                          oracle_temperature=10.0, reward_input="state")
    with pytest.raises(ValueError, match="must be > 0"):
        TrainPolicyConfig(agent="sac", reward="preference", teacher="oracle", oracle_rule="return",
                          oracle_temperature=-1.0, reward_input="state")

"""`rlaif finetune` / `rlaif evaluate-critic` on a tiny real dataset: smoke, DDP parity (gloo), SIGKILL resume."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from rlaif.collect import RecordingSettings, collect_episodes, plan_episodes
from rlaif.data import DatasetConfig, build_dataset

TINY = ["--vision-steps", "3", "--lm-steps", "3", "--mm-steps", "3", "--vocab-size", "400", "--lm-dim", "32", "--lm-layers", "1",
        "--lm-heads", "2", "--lm-ffn", "64", "--vision-dim", "16", "--vision-channels", "8", "--batch-size", "4",
        "--micro-batch", "2", "--lora-rank", "2", "--tokens-per-frame", "1", "--lora-dropout", "0", "--no-progress",
        "--threads", "1", "--binary-share", "0", "--vision-weighting", "rule", "--no-vision-centre"]
# the last three: these tests count steps of critiques alone (the cpu preset's defaults also train binary judgements)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("critic_data")
    specs = plan_episodes(("plate-slide-side", "reach"), 6, (0.0, 0.5, 1.0), seed=0)
    collect_episodes(str(root / "store"), specs, settings=RecordingSettings(image_size=32, frame_stride=10),
                     workers=2, progress=False)  # the episodes a serial collection records (tests/test_collect.py)
    config = DatasetConfig(pairs_per_task=16, hard_pairs_per_task=4, segment_length=200, frame_stride=20,
                           num_frames=3, train_tasks=("plate-slide-side",), test_tasks=("reach",),
                           per_task_sets=(), video_scale=1, write_videos=False)
    build_dataset(root / "store", root / "dataset", config, progress=False)
    return root / "dataset"


def _finetune(out, dataset, *extra, torchrun=0, check=True):
    if torchrun:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(torchrun), "--master-port",
               str(29500 + os.getpid() % 1000), "-m", "rlaif_recipes.cli", "finetune"]
    else:
        cmd = [sys.executable, "-m", "rlaif_recipes.cli", "finetune"]
    proc = subprocess.run(cmd + ["--out", str(out), "--dataset", str(dataset), *TINY, *extra],
                          capture_output=True, text=True)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _losses(out):
    return [json.loads(x)["loss"] for x in (Path(out) / "loss.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("ft") / "ref"
    _finetune(out, dataset, "--epochs", "2")
    return out


def test_finetune_writes_fraction_checkpoints(reference):
    metrics = json.loads((reference / "metrics.json").read_text())
    assert metrics["total_steps"] == 8 and metrics["steps_per_epoch"] == 4
    for frac, step in (("0.125", 1), ("0.25", 2), ("0.5", 4), ("1", 8)):
        meta = json.loads((reference / "checkpoints" / f"frac_{frac}" / "meta.json").read_text())
        assert meta["step"] == step
        state = load_file(str(reference / "checkpoints" / f"frac_{frac}" / "trainable.safetensors"))
        assert any(".lora_B" in k for k in state) and any(k.startswith("projector.") for k in state)
        assert not any("base" in k.split(".")[-2:] for k in state)  # adapters and projector only
    early = load_file(str(reference / "checkpoints" / "frac_0.125" / "trainable.safetensors"))
    final = load_file(str(reference / "checkpoints" / "frac_1" / "trainable.safetensors"))
    assert any(not torch.equal(early[k], final[k]) for k in final)
    backbone = json.loads((reference / "backbone" / "backbone.json").read_text())
    assert backbone["captions"] > 0 and backbone["caption_check_loss_own_video"] > 0
    assert (reference / "backbone" / "projector.safetensors").exists()  # stage-1 projector starts fine-tuning
    assert len(_losses(reference)) == 8
    # the critic records the camera of its frames, and refuses to be shown another one
    from rlaif.critic.checkpoint import check_critic_camera

    assert json.loads((reference / "critic.json").read_text())["camera"] == "corner2"
    check_critic_camera(reference, "corner2", where="--camera")
    with pytest.raises(ValueError, match=r"fine-tuned on corner2 frames but --camera is 'topview'"):
        check_critic_camera(reference, "topview", where="--camera")


def test_ddp_two_processes_match_one(reference, dataset, tmp_path):
    out = tmp_path / "ddp"
    shutil.copytree(reference / "backbone", out / "backbone")  # same frozen backbone
    _finetune(out, dataset, "--epochs", "2", torchrun=2)
    assert json.loads((out / "metrics.json").read_text())["world_size"] == 2
    one, two = _losses(reference), _losses(out)
    assert len(two) == len(one)
    assert max(abs(a - b) for a, b in zip(one, two)) < 1e-4, (one, two)
    a = load_file(str(reference / "checkpoints" / "frac_1" / "trainable.safetensors"))
    b = load_file(str(out / "checkpoints" / "frac_1" / "trainable.safetensors"))
    assert all(torch.allclose(a[k], b[k], atol=1e-5) for k in a)


def test_sigkill_then_resume_matches_uninterrupted(reference, dataset, tmp_path):
    out = tmp_path / "killed"
    shutil.copytree(reference / "backbone", out / "backbone")
    cmd = [sys.executable, "-m", "rlaif_recipes.cli", "finetune", "--out", str(out), "--dataset", str(dataset), *TINY,
           "--epochs", "2", "--save-every", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "state" / "meta.json").exists():
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (out / "state" / "meta.json").exists()
    stopped = json.loads((out / "state" / "meta.json").read_text())["step"]
    assert stopped < 8
    done = _finetune(out, dataset, "--epochs", "2", "--save-every", "2")
    assert f"resuming from step {stopped}" in done.stderr
    a = load_file(str(reference / "checkpoints" / "frac_1" / "trainable.safetensors"))
    b = load_file(str(out / "checkpoints" / "frac_1" / "trainable.safetensors"))
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)  # nothing lost, nothing repeated
    other = _finetune(out, dataset, "--epochs", "3", check=False)
    assert other.returncode != 0 and "other settings (epochs: 2.0 -> 3.0)" in other.stderr
    assert _losses(out) == pytest.approx(_losses(reference), abs=1e-6)


def test_evaluate_critic_writes_table1(reference, dataset, tmp_path):
    out = tmp_path / "eval"
    cmd = [sys.executable, "-m", "rlaif_recipes.cli", "evaluate-critic", "--out", str(out), "--runs", str(reference),
           "--dataset", str(dataset), "--max-pairs", "3", "--train-max-pairs", "3", "--diagnostic-pairs", "3",
           "--max-new-tokens", "8", "--fractions", "0.5,1", "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads((out / "table1.json").read_text())
    assert list(table) == ["CriticGPT (50%)", "CriticGPT"]
    for row in table.values():
        assert set(row) == {"train", "test"}  # the Table 1 splits this dataset has
        for s in row.values():
            assert 0 < s["pairs"] <= 3 and s["correct"] + s["abstained"] + s["said_tie"] <= s["pairs"]
            assert s["accuracy"] == pytest.approx(s["correct"] / s["pairs"])
    md = (out / "table1.md").read_text()
    assert "| Model \\ Dataset | Train. | Test |" in md and "| CriticGPT |" in md
    replies = [json.loads(r) for r in (out / "replies" / "criticgpt" / "test.jsonl").read_text().splitlines()]
    assert all(r["truth"] in (1, 2) for r in replies)  # ties excluded
    assert all(r["binary_verdict"] in (1, 2) and len(r["binary_logp"]) == 2 for r in replies)
    binary = json.loads((out / "table1_binary.json").read_text())
    assert list(binary) == list(table)
    for name, row in binary.items():
        for split, sc in row.items():
            assert sc["abstained"] == 0 and sc["pairs"] == table[name][split]["pairs"]
    both = json.loads((out / "table1_both_orders.json").read_text())  # the binary verdict read in both orders
    assert list(both) == list(table)
    from rlaif.critic.evaluate import both_orders_verdict

    assert all(len(r["swapped"]["binary_logp"]) == 2 for r in replies)
    assert both["CriticGPT"]["test"]["correct"] == sum(both_orders_verdict(r) == r["truth"] for r in replies)
    # the verdict right after the binary judgement prompt, both orders, recomputed here from the critic itself
    direct = json.loads((out / "table1_direct.json").read_text())
    direct_both = json.loads((out / "table1_direct_both_orders.json").read_text())
    assert list(direct) == list(direct_both) == list(table)
    from rlaif.critic.checkpoint import load_run_critic
    from rlaif.data.dataset import InstructionDataset
    from rlaif.data.templates import ANSWER_PREFIX, binary_prompt

    critic = load_run_critic(reference).eval()
    test_set = InstructionDataset(dataset, "test")
    r = replies[0]
    entry = test_set.entries[r["index"]]
    frames = test_set[r["index"]]["frames"]
    for shown, logp in ((frames, r["direct_logp"]), (frames.flip(0), r["swapped"]["direct_logp"])):
        lp = critic.choice_logits([binary_prompt(entry["question"], entry["video_first"])], [ANSWER_PREFIX],
                                  [" 1", " 2"], frames=shown[None])
        assert lp[0].tolist() == pytest.approx(logp, abs=1e-5)
    assert r["direct_logp"] != pytest.approx(r["binary_logp"], abs=1e-6)  # another prompt, another reading
    said = [1 if x["direct_logp"][0] >= x["direct_logp"][1] else 2 for x in replies]
    assert direct["CriticGPT"]["test"]["correct"] == sum(v == x["truth"] for v, x in zip(said, replies))
    assert direct_both["CriticGPT"]["test"]["correct"] == sum(
        both_orders_verdict(x, "direct_logp") == x["truth"] for x in replies)
    for s in table["CriticGPT"].values():
        lo, hi = s["ci95"]
        assert lo <= s["accuracy"] <= hi and hi - lo > 0.2  # 3 pairs: a wide Wilson interval
    # the diagnostics of the final checkpoint
    diag = json.loads((out / "diagnostics.json").read_text())
    assert set(diag) >= {"frame_oracle", "vision", "feature_probe", "frame_reader", "binding", "verdict_source", "key"}
    assert all(0.0 <= diag["frame_reader"][s]["word_accuracy"] <= 1.0 for s in ("train", "test"))
    test_entries = [e for e in json.loads((dataset / "test.json").read_text()) if e["verdict"] != 0]
    from rlaif.data.outcome import ShownFrames, frame_oracle, preference_to_verdict

    oracle = [preference_to_verdict(frame_oracle(*(ShownFrames.from_dict(x) for x in e["shown"]))) for e in test_entries]
    assert diag["frame_oracle"]["test"]["pairs"] == len(test_entries)
    assert diag["frame_oracle"]["test"]["correct"] == sum(o == e["verdict"] for o, e in zip(oracle, test_entries))
    # the instant oracle reads the stored states at the shown steps; success there is success since the last frame
    from rlaif.collect import TrajectoryStore
    from rlaif.critic.diagnostics import instant_verdicts
    from rlaif.data.dataset import InstructionDataset

    test_set = InstructionDataset(dataset, "test")
    instant = instant_verdicts(test_set, TrajectoryStore(test_set.manifest["store"]["root"]))
    assert diag["instant_oracle"]["test"]["pairs"] == len(test_entries)
    assert diag["instant_oracle"]["test"]["correct"] == sum(instant[i] == test_set.entries[i]["verdict"]
                                                            for i in instant)
    by = diag["decided_by"]["test"]
    assert sum(by[r]["pairs"] for r in ("success", "speed", "progress")) == len(test_entries)
    assert sum(by[r]["share"] for r in by if by[r]["pairs"]) == pytest.approx(1.0)
    judged = sum(by[r]["critic_direct"]["pairs"] for r in by if "critic_direct" in by[r])
    assert judged == 3 and sum(by[r]["critic_direct"]["correct"] for r in by if "critic_direct" in by[r]) == \
        direct_both["CriticGPT"]["test"]["correct"]
    assert "test/reach" in diag["vision"] and 0.0 <= diag["vision"]["test/reach"]["success_accuracy"] <= 1.0
    for split in ("train", "test"):
        b = diag["binding"][split]
        assert b["pairs"] == 3 and b["swap_gap"] == pytest.approx(b["swapped_answer"] - b["true_answer"])
        assert b["true_answer"] > 0 and b["other_answer"] > 0
        own = diag["verdict_source"][split]["after_own_analysis"]
        assert own["correct"] == binary["CriticGPT"][split]["correct"]
    gen = diag["generation"]["test"]  # free generation's errors, split (the records are the replies above)
    assert gen["pairs"] == 3 and gen["accuracy"]["correct"] == table["CriticGPT"]["test"]["correct"]
    assert gen["said_tie"] == pytest.approx(table["CriticGPT"]["test"]["said_tie"] / 3)
    assert "Frame oracle" in (out / "diagnostics.md").read_text() and "Decided by" in (out / "diagnostics.md").read_text()
    assert json.loads((out / "per_task.json").read_text()) == {}  # one task per split here: nothing to split
    again = subprocess.run(cmd, capture_output=True, text=True)  # cached replies: same table, no generation
    assert again.returncode == 0 and json.loads((out / "table1.json").read_text()) == table
    assert json.loads((out / "diagnostics.json").read_text()) == diag


def test_evaluate_tasks_scores_unseen_tasks_and_refuses_training_ones(reference, tmp_path):
    base = [sys.executable, "-m", "rlaif_recipes.cli", "evaluate-tasks", "--critic-run", str(reference),
            "--episodes-per-task", "4", "--pairs-per-task", "6", "--hard-pairs-per-task", "2", "--workers", "1",
            "--no-progress"]
    refused = subprocess.run(base + ["--tasks", "plate-slide-side", "--out", str(tmp_path / "no")],
                             capture_output=True, text=True)
    assert refused.returncode == 2 and "in the training split of this critic's dataset" in refused.stderr
    assert "Traceback" not in refused.stderr
    assert not (tmp_path / "no" / "trajectories").exists()  # refused before any collection
    typo = subprocess.run(base + ["--tasks", "buton-press", "--out", str(tmp_path / "typo")], capture_output=True,
                          text=True)
    assert typo.returncode != 0 and "button-press" in typo.stderr
    out = tmp_path / "transfer"
    proc = subprocess.run(base + ["--tasks", "button-press", "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads((out / "table1" / "table1_binary.json").read_text())
    assert "test" in table["CriticGPT"] and set(table["CriticGPT"]) <= {"test", "hard_test"}
    entries = json.loads((out / "dataset" / "test.json").read_text())
    assert {e["task"] for e in entries} == {"button-press"}
    assert table["CriticGPT"]["test"]["pairs"] == sum(e["verdict"] != 0 for e in entries)  # every non-tie pair
    per_task = json.loads((out / "per_task.json").read_text())
    assert per_task["button-press"]["test_binary"]["correct"] == table["CriticGPT"]["test"]["correct"]
    # same recording settings as the critic's own dataset
    ours = json.loads((out / "dataset" / "dataset.json").read_text())["store"]["settings"]
    theirs = json.loads((reference / "config.json").read_text())["dataset"]
    assert ours == json.loads((Path(theirs) / "dataset.json").read_text())["store"]["settings"]


def test_bad_input_fails_early(dataset, tmp_path):
    proc = _finetune(tmp_path / "x", dataset, "--backbone", "llava", check=False)
    assert proc.returncode != 0 and "--llava-dir" in proc.stderr
    proc = _finetune(tmp_path / "y", tmp_path / "nowhere", check=False)
    assert proc.returncode == 2 and f"--dataset {tmp_path / 'nowhere'}: no dataset.json there" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "y").exists()


def test_criticgpt_backend_labels_pairs_through_the_labeller(reference, dataset, tmp_path):
    from tensordict import TensorDict

    from rlaif.critic.backend import CriticGPTBackend
    from rlaif.data.dataset import InstructionDataset
    from rlaif.reward.labeller import CriticLabeller

    backend = CriticGPTBackend.from_run(reference, task="reach", max_new_tokens=12, batch_size=2)
    assert backend.num_frames == 3 and backend.image_size == 32  # from the run's dataset
    items = InstructionDataset(dataset, "test")
    frames = torch.stack([items[i]["frames"] for i in range(3)])  # (3, 2, K, 3, 32, 32)
    seg = lambda k: {"pixels": torch.cat([frames[:, k], frames[:, k]], 1)}  # 2K frames: subsampled back to K
    pairs = TensorDict({"segment_0": seg(0), "segment_1": seg(1)}, batch_size=[3])
    labeller = CriticLabeller(backend, cache=tmp_path / "labels.jsonl")
    out = labeller(pairs.clone())
    pref = out["preference"]
    assert pref.shape == (3,) and all(p in (0.0, 0.5, 1.0) or p != p for p in pref.tolist())
    assert out["abstained"].tolist() == [p != p for p in pref.tolist()]
    assert all(isinstance(t, str) for t in out["critic_text"].tolist()) and "criticgpt" in out["critic"]
    again = CriticLabeller(backend, cache=tmp_path / "labels.jsonl")(pairs.clone())
    assert again["preference"].nan_to_num(7).tolist() == pref.nan_to_num(7).tolist()
    with pytest.raises(FileNotFoundError, match="no critic.json"):
        CriticGPTBackend.from_run(tmp_path)
    # verdicts read by likelihood after the reply: never an abstention; binary never a tie
    for mode, allowed in (("scored", {0.0, 0.5, 1.0}), ("binary", {0.0, 1.0}), ("direct", {0.0, 1.0})):
        scored = CriticGPTBackend.from_run(reference, task="reach", max_new_tokens=12, batch_size=2, verdict=mode)
        got = CriticLabeller(scored)(pairs.clone())
        assert not got["abstained"].any() and set(got["preference"].tolist()) <= allowed, mode
        assert f"verdict={mode}" in got["critic"]
    # direct: the verdict right after the binary judgement prompt, nothing generated (one forward pass)
    from rlaif.critic.backend import critic_prompt
    from rlaif.data.templates import ANSWER_PREFIX, BINARY_INSTRUCTION

    direct = CriticGPTBackend.from_run(reference, task="reach", batch_size=2, verdict="direct")
    direct.critic.generate = None  # must not be called
    got = CriticLabeller(direct)(pairs.clone())
    prompt = critic_prompt("reach", binary=True)
    assert BINARY_INSTRUCTION in prompt and prompt.startswith("<video>")
    lp = direct.critic.choice_logits([prompt] * 3, [ANSWER_PREFIX] * 3, [" 1", " 2"],
                                     frames=torch.stack([direct._frames(seg(k)["pixels"]) for k in (0, 1)], 1))
    assert got["preference"].tolist() == [0.0 if a >= b else 1.0 for a, b in lp.tolist()]
    with pytest.raises(ValueError, match="verdict must be one of"):
        CriticGPTBackend.from_run(reference, verdict="loudest")
    both = CriticGPTBackend.from_run(reference, task="reach", max_new_tokens=12, batch_size=2, verdict="scored",
                                     swap=True)
    got = CriticLabeller(both)(pairs.clone())
    assert not got["abstained"].any() and "swap" in got["critic"]
    assert all("[trajectory 1 = segment 1]" in t for t in got["critic_text"].tolist())
    # both orders from one encoding of the frames: the same distribution as encoding each order's frames
    from rlaif.critic.backend import _combine

    direct_both = CriticGPTBackend.from_run(reference, task="reach", batch_size=2, verdict="direct", swap=True)
    _, dist = direct_both.distribution(pairs)
    shown = torch.stack([direct_both._frames(seg(k)["pixels"]) for k in (0, 1)], 1)
    expected = []
    for f in (shown, shown.flip(1)):
        d = torch.zeros(3, 3)
        d[:, [0, 2]] = direct_both.critic.choice_logits([prompt] * 3, [ANSWER_PREFIX] * 3, [" 1", " 2"],
                                                        frames=f).softmax(-1)
        expected.append(d)
    assert torch.allclose(dist, _combine(expected[0], expected[1].flip(-1), hard=False), atol=1e-6)


class _PositionBiasedCritic:
    """Always prefers whatever is shown second: what order swapping must cancel."""

    name = "biased"

    def eval(self):
        return self

    def encode_frames(self, frames):  # the frames themselves stand for their features
        return frames

    def generate(self, prompts, features, max_new_tokens):
        # says "2" unless trajectory 1's first pixel is 7 (an unparsable reply then)
        return ["garbled" if int(f[0, 0, 0, 0, 0]) == 7 else "Answer: 2" for f in features]

    def choice_logits(self, prompts, prefixes, choices, features):
        base = {" 0": -3.0, " 1": -2.0, " 2": -0.2}
        return torch.tensor([[base[c] for c in choices]] * len(prompts))


@pytest.mark.parametrize("verdict", ["generate", "scored", "binary", "direct"])
def test_order_swapping_cancels_position_bias(verdict):
    from tensordict import TensorDict

    from rlaif.critic.backend import CriticGPTBackend, _combine, likeliest_preference
    from rlaif.reward.labeller import CriticLabeller

    pix = torch.zeros(3, 2, 4, 3, 8, 8, dtype=torch.uint8)
    pix[:, 1] = 1
    pix[2, 0] = 7  # pair 2: unparsable when segment 0 is shown first
    pairs = TensorDict({"segment_0": {"pixels": pix[:, 0]}, "segment_1": {"pixels": pix[:, 1]}}, batch_size=[3])
    one = CriticLabeller(CriticGPTBackend(_PositionBiasedCritic(), task="reach", num_frames=4, verdict=verdict))
    swapped = CriticLabeller(CriticGPTBackend(_PositionBiasedCritic(), task="reach", num_frames=4, verdict=verdict,
                                              swap=True))
    a, b = one(pairs.clone()), swapped(pairs.clone())
    if verdict == "generate":
        assert a["preference"][:2].tolist() == [1.0, 1.0] and bool(a["abstained"][2])
        # both orders parsed and disagreeing -> tie; one order unparsable -> the other decides ("2" = segment 0)
        assert b["preference"].tolist() == [0.5, 0.5, 0.0]
    else:
        assert a["preference"].tolist() == [1.0] * 3
        # averaged over both orders the two positions weigh the same: a tie where ties exist, never abstention
        assert not b["abstained"].any()
        if verdict in ("scored", "direct"):
            assert b["preference"].tolist() == [0.5] * 3
    # the distribution behind the labels (what bench_segment_labels reads the critic's confidence from)
    _, dist = swapped.backend.distribution(pairs)
    assert dist.shape == (3, 3)
    assert [likeliest_preference(r) for r in dist] == b["preference"].tolist()  # no NaN row: both orders seen
    if verdict in ("scored", "direct"):
        assert torch.allclose(dist[:, 0], dist[:, 2]) and torch.allclose(dist.sum(-1), torch.ones(3))
    hard = _combine(torch.tensor([[1.0, 0, 0], [float("nan")] * 3]), torch.tensor([[1.0, 0, 0], [0, 0, 1.0]]),
                    hard=True)
    assert hard.tolist() == [[1.0, 0, 0], [0, 0, 1.0]]


def test_truncated_adapters_name_the_file_and_the_fix(reference, tmp_path):
    from rlaif.critic.checkpoint import load_run_critic

    ckpt = tmp_path / "run"
    shutil.copytree(reference, ckpt)
    f = ckpt / "checkpoints" / "frac_1" / "trainable.safetensors"
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"trainable.safetensors is not a readable safetensors file.*rlaif finetune"):
        load_run_critic(ckpt)


def test_vision_pretraining_takes_extra_stores_and_refuses_test_tasks(reference, dataset, tmp_path):
    from rlaif.collect import TrajectoryStore
    from rlaif.critic.compact import vision_targets
    from rlaif.data.dataset import InstructionDataset

    settings = RecordingSettings(image_size=32, frame_stride=10)
    other = tmp_path / "other"
    collect_episodes(str(other), plan_episodes(("door-open",), 2, (0.0, 1.0), seed=1), settings=settings,
                     progress=False)
    out = tmp_path / "aux"
    _finetune(out, dataset, "--epochs", "0.5", "--vision-extra-stores", str(other), "--vision-colour", "0.5",
              "--vision-centre", "--vision-adversary", "0.5", "--vision-pairs", "1")
    store = TrajectoryStore(other)
    n_extra = len(vision_targets(store.load(e) for e in store.episode_ids())[0])
    base = json.loads((reference / "backbone" / "backbone.json").read_text())
    got = json.loads((out / "backbone" / "backbone.json").read_text())
    assert n_extra > 0 and got["vision_frames"] == base["vision_frames"] + n_extra
    assert got["recipe"]["vision_colour"] == 0.5 and got["recipe"]["vision_extra_stores"] == [str(other)]
    assert got["recipe"]["vision_centre"] is True and got["recipe"]["vision_adversary"] == 0.5
    # the pair objective takes decided training pairs of fitted episodes only (none with a held-out episode)
    decided = sum(e["verdict"] != 0 for e in InstructionDataset(dataset, "train", check_videos=False).entries)
    assert got["recipe"]["vision_pairs"] == 1.0 and 0 < got["vision_pairs"] <= decided
    assert base["vision_pairs"] == 0
    assert got["vision_heldout"]["episodes"] == base["vision_heldout"]["episodes"]  # held out of the dataset only

    # the dataset's test task (reach) in an extra store, or another recording, is refused before any work
    bad = tmp_path / "bad"
    collect_episodes(str(bad), plan_episodes(("reach",), 1, (1.0,), seed=2), settings=settings, progress=False)
    proc = _finetune(tmp_path / "refused", dataset, "--vision-extra-stores", str(bad), check=False)
    assert proc.returncode == 2 and "holds test tasks ['reach']" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "refused").exists()
    wide = tmp_path / "wide"
    collect_episodes(str(wide), plan_episodes(("door-open",), 1, (1.0,), seed=3),
                     settings=RecordingSettings(image_size=48, frame_stride=10), progress=False)
    proc = _finetune(tmp_path / "refused2", dataset, "--vision-extra-stores", str(wide), check=False)
    assert proc.returncode == 2 and "other settings" in proc.stderr and "image_size" in proc.stderr


def test_an_extra_store_may_be_another_view_of_the_fitted_training_episodes_only(tmp_path):
    """Another camera's store is accepted; of the dataset's own tasks it gives only the fitted episodes (another
    view of a held-out episode would leak it into the vision checks), of other tasks every episode."""
    from rlaif.critic.backbone import extra_vision_episodes

    base = RecordingSettings(image_size=32, frame_stride=10)
    view = tmp_path / "corner3"
    plan = plan_episodes(("door-open", "drawer-open"), 2, (0.0, 1.0), seed=1)
    collect_episodes(str(view), plan, settings=RecordingSettings(camera="corner3", image_size=32, frame_stride=10),
                     progress=False)
    from rlaif.collect import TrajectoryStore

    ids = TrajectoryStore(view).episode_ids()
    door = sorted(e for e in ids if e.startswith("door-open"))
    episodes, tasks = extra_vision_episodes([str(view)], base.to_dict(), {"reach"}, own_tasks={"door-open"},
                                            fitted={door[0]})
    assert tasks.count("door-open") == 1 and tasks.count("drawer-open") == 2 and len(episodes) == 3
    assert episodes[tasks.index("door-open")]["frames", "pixels"].shape[-1] == 32
    with pytest.raises(ValueError, match=r"image_size.*the camera may differ"):
        extra_vision_episodes([str(view)], RecordingSettings(image_size=48, frame_stride=10).to_dict(), set())


def test_per_task_accuracy_splits_a_column_by_task():
    from types import SimpleNamespace

    from rlaif.critic.evaluate import per_task_scores

    entries = [{"task": "a"}, {"task": "a"}, {"task": "b"}, {"task": "b"}, {"task": "b"}]
    truth = [1, 2, 1, 2, 1]
    said = [1, 2, 2, 2, 2]  # a: 2 of 2 right; b: 1 of 3
    records = [{"index": i, "truth": t, "verdict": s, "binary_verdict": s} for i, (t, s) in enumerate(zip(truth, said))]
    got = per_task_scores({"test": SimpleNamespace(entries=entries), "one": SimpleNamespace(entries=entries[:2])},
                          {"test": records, "one": records[:2]})
    assert set(got) == {"test"}  # a split of one task has nothing to split
    assert got["test"]["a"]["binary"]["correct"] == 2 and got["test"]["a"]["binary"]["pairs"] == 2
    assert got["test"]["b"]["binary"]["accuracy"] == pytest.approx(1 / 3)
    assert got["test"]["b"]["generation"]["correct"] == 1


def test_a_seed_ensemble_of_vision_encoders_is_one_frozen_tower(reference, dataset, tmp_path):
    from rlaif.critic.compact import VisionEnsemble, load_compact_critic

    out = tmp_path / "ens"
    _finetune(out, dataset, "--epochs", "0.5", "--vision-members", "2", "--vision-weighting", "positions")
    got = json.loads((out / "backbone" / "backbone.json").read_text())
    assert got["recipe"]["vision_members"] == 2 and len(got["vision_heldout_members"]) == 2
    assert got["recipe"]["vision_weighting"] == "positions"
    assert json.loads((out / "backbone" / "vision.json").read_text())["members"] == 2
    critic = load_compact_critic(out / "backbone", tokens_per_frame=1)
    assert isinstance(critic.vision, VisionEnsemble) and critic.vision.hidden_size == 32
    first, second = critic.vision.members  # two seeds: two different encoders
    assert any(not torch.equal(a, b) for a, b in zip(first.state_dict().values(), second.state_dict().values()))
    proc = _finetune(tmp_path / "bad", dataset, "--vision-members", "0", check=False)
    assert proc.returncode != 0 and "vision_members must be >= 1" in proc.stderr
    proc = _finetune(tmp_path / "bad2", dataset, "--vision-weighting", "position", check=False)
    assert proc.returncode != 0 and "vision_weighting must be one of ['positions', 'rule', 'uniform']" in proc.stderr
    proc = _finetune(tmp_path / "bad3", dataset, "--vision-pairs", "-1", check=False)
    assert proc.returncode != 0 and "vision_pairs must be >= 0, got -1.0" in proc.stderr


def test_binary_judgements_join_the_epoch_beside_the_critiques(reference, dataset, tmp_path):
    from rlaif.critic.data import binary_examples
    from rlaif.data.dataset import InstructionDataset
    from rlaif.data.templates import BINARY_INSTRUCTION, binary_turns, parse_verdict

    train = InstructionDataset(dataset, "train")
    non_tie = [i for i, e in enumerate(train.entries) if e["verdict"] != 0]
    idx, prompts, answers = binary_examples(train, 0.5, seed=3)
    assert len(idx) == round(0.5 * len(non_tie)) and set(idx) <= set(non_tie)
    assert binary_examples(train, 0.5, seed=3)[0] == idx != binary_examples(train, 0.5, seed=4)[0]
    for i, p, a in zip(idx, prompts, answers):
        e = train.entries[i]
        assert BINARY_INSTRUCTION in p and e["question"] in p and "<video>" in p
        assert a == f"Answer: {e['verdict']}" and parse_verdict(a) == e["verdict"]
    with pytest.raises(ValueError, match="ties have no binary answer"):
        binary_turns("q", 0, True)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        binary_examples(train, 1.5)
    # a run with every non-tie pair also as a binary judgement: the epoch holds both formats
    out = tmp_path / "binary"
    shutil.copytree(reference / "backbone", out / "backbone")
    _finetune(out, dataset, "--epochs", "1", "--binary-share", "1")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps_per_epoch"] == (len(train) + len(non_tie)) // 4 > 4  # the reference's epoch: 4 steps
    assert len(_losses(out)) == metrics["total_steps"]
    bad = _finetune(tmp_path / "bad", dataset, "--binary-share", "2", check=False)
    assert bad.returncode != 0 and "binary_share must be in [0, 1]" in bad.stderr


def test_length_grouped_micro_batches_keep_the_step_loss_and_gradients(reference, dataset):
    from rlaif.critic.checkpoint import load_run_critic
    from rlaif.critic.data import binary_examples, encode_split, split_text
    from rlaif.critic.training import micro_batches
    from rlaif.data.dataset import InstructionDataset

    mask = torch.tensor([[1] * n + [0] * (6 - n) for n in (2, 6, 3, 5, 1)])
    assert micro_batches(mask, 2) == [([1, 3], 6), ([2, 0], 3), ([4], 1)]
    critic = load_run_critic(reference)
    critic.eval()  # no dropout: the two ways must compute the same function
    train = InstructionDataset(dataset, "train")
    prompts, answers = split_text(train)
    idx, bp, ba = binary_examples(train, 1.0, seed=0)
    rows = list(range(4)) + [len(prompts) + i for i in range(4)]  # critiques and binary judgements mixed
    features = encode_split(critic, train, progress=False)[[r if r < len(prompts) else idx[r - len(prompts)]
                                                            for r in rows]]
    allp, alla = prompts + bp, answers + ba
    enc = critic.tokenize([allp[r] for r in rows], [alla[r] for r in rows])
    assert len({int(n) for n in enc["attention_mask"].sum(1)}) > 1  # rows of different lengths
    params = [p for p in critic.parameters() if p.requires_grad]

    def step(groups):
        critic.zero_grad(set_to_none=True)
        total = 0.0
        for m, length in groups:
            loss, _ = critic(enc["input_ids"][m, :length], enc["attention_mask"][m, :length],
                             enc["labels"][m, :length], features[m])
            loss.backward()
            total += float(loss)
        return total, [p.grad.clone() for p in params]

    full = enc["input_ids"].shape[1]
    plain_loss, plain_grads = step([(list(range(s, s + 2)), full) for s in range(0, 8, 2)])
    grouped = micro_batches(enc["attention_mask"], 2)
    assert max(length for _, length in grouped) == full > min(length for _, length in grouped)  # padding was cut
    loss, grads = step(grouped)
    assert abs(loss - plain_loss) < 1e-4 * abs(plain_loss)
    assert all(torch.allclose(a, b, atol=1e-6, rtol=1e-4) for a, b in zip(grads, plain_grads))

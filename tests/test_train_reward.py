import json
import math
import os
import signal
import subprocess
import sys
import time

import torch
from conftest import assert_image

from rlaif.reward import load_reward_model

ARGS = ["--task", "reach", "--episodes", "6", "--image-size", "32", "--segment-frames", "5", "--train-pairs", "48",
        "--val-pairs", "24", "--ensemble-size", "2", "--channels", "8", "--hidden", "16", "--batch-size", "16",
        "--workers", "1", "--no-progress"]


def _run(out, epochs, **kw):
    return subprocess.Popen([sys.executable, "-m", "rlaif_recipes.cli", "train-reward", "--out", str(out),
                             "--epochs", str(epochs), *ARGS, *kw.get("extra", [])],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_train_reward_recipe_and_resume_after_sigkill(tmp_path):
    ref = _run(tmp_path / "ref", 4)
    assert ref.wait(timeout=300) == 0, ref.stderr.read()
    metrics = json.loads((tmp_path / "ref" / "metrics.json").read_text())
    assert [h["epoch"] for h in metrics["history"]] == [0, 1, 2, 3]
    assert metrics["label_agreement_with_ground_truth"] == 1.0 and metrics["abstained"] == 0
    # oracle labels on a few pairs: the model agrees with held-out ground truth better than a coin would
    hist = metrics["history"]
    assert metrics["final_val_agreement"] == hist[-1]["val_agreement"] and metrics["final_val_agreement"] > 0.5
    quality = json.loads((tmp_path / "ref" / "reward_quality.json").read_text())["summary"]
    assert set(quality) == {"env dense", "sparse (trivial)", "LIV compact (text goal)", "LIV compact (goal frames)",
                            "reward model (oracle)"}
    assert quality["env dense"]["pairwise_agreement"] > 0.9  # the rule's progress is the dense reward
    assert_image(tmp_path / "ref" / "reward_quality.png")
    from rlaif.reward.liv import load_liv

    liv = load_liv(tmp_path / "ref" / "liv")  # the LIV baseline is kept for `train-policy --reward liv`
    assert liv.rewards(torch.zeros(3, 3, 32, 32, dtype=torch.uint8)).shape == (3,)
    model = load_reward_model(tmp_path / "ref" / "reward_model")
    assert model.config.ensemble_size == 2
    # --reward-normalise's statistics are saved with both rewards: over the training frames, so a real spread
    for meta in ("reward_model/model.json", "liv/liv.json"):
        norm = json.loads((tmp_path / "ref" / meta).read_text())["reward_norm"]
        assert math.isfinite(norm["loc"]) and 1e-6 < norm["scale"] < 2.0, meta  # both rewards lie in [-1, 1]
        # the frames the reward must be shown are its store's
        frames = json.loads((tmp_path / "ref" / meta).read_text())["frames"]
        assert frames == {"image_size": 32, "camera": "corner2", "frame_stride": 5}, meta

    out = tmp_path / "killed"
    proc = _run(out, 4)
    deadline = time.time() + 240
    # Kill right after the first epoch checkpoint (older ones are pruned, so look for any); the run still
    # has epochs, the LIV baseline and the quality figure ahead of it, seconds of work.
    while time.time() < deadline and not any((out / "checkpoint").glob("epoch_*")):
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "metrics.json").exists()
    resumed = _run(out, 4)
    assert resumed.wait(timeout=300) == 0, resumed.stderr.read()
    got = json.loads((out / "metrics.json").read_text())
    # same data, labels from the cache, same per-epoch shuffles: the resumed run matches the uninterrupted one
    assert [h["epoch"] for h in got["history"]] == [0, 1, 2, 3]
    for a, b in zip(got["history"], metrics["history"]):
        assert abs(a["loss"] - b["loss"]) < 1e-5 and abs(a["val_agreement"] - b["val_agreement"]) < 1e-6


def test_train_reward_rejects_bad_arguments(tmp_path):
    proc = _run(tmp_path, 1, extra=["--critic", "gpt4"])
    assert proc.wait(timeout=60) != 0 and "critic must be 'oracle', 'criticgpt' or 'remote'" in proc.stderr.read()
    proc = _run(tmp_path, 1, extra=["--critic", "criticgpt"])
    assert proc.wait(timeout=60) != 0 and "needs --critic-run DIR" in proc.stderr.read()
    critic = tmp_path / "critic"  # a critic of another view: refused before any collection
    critic.mkdir()
    (critic / "critic.json").write_text(json.dumps({"backbone": "compact", "path": "x", "camera": "corner3"}))
    proc = _run(tmp_path / "cam", 1, extra=["--critic", "criticgpt", "--critic-run", str(critic), "--camera",
                                            "corner2"])
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 2 and "fine-tuned on corner3 frames but --camera is 'corner2'" in err, err
    assert "Traceback" not in err and not (tmp_path / "cam").exists()


def test_a_reward_trained_on_a_store_keeps_that_stores_camera(tmp_path):
    """The saved frames contract is the store's recording (a corner3 store gives a corner3 reward), so a policy env
    with another camera is refused where the reward is used."""
    from rlaif.collect import RecordingSettings, collect_episodes, plan_episodes

    store = tmp_path / "store"
    collect_episodes(str(store), plan_episodes(("reach",), 6, (0.0, 0.5, 1.0), seed=0),
                     settings=RecordingSettings(camera="corner3", image_size=32, frame_stride=5), progress=False)
    proc = _run(tmp_path / "out", 1, extra=["--store", str(store), "--liv-steps", "0"])
    assert proc.wait(timeout=300) == 0, proc.stderr.read()
    frames = json.loads((tmp_path / "out" / "reward_model" / "model.json").read_text())["frames"]
    assert frames == {"image_size": 32, "camera": "corner3", "frame_stride": 5}

import os
import signal
import subprocess
import sys
import time

import cv2
import pytest
import torch

from rlaif.collect import (
    RecordingSettings,
    StoreMismatchError,
    TrajectoryStore,
    collect_episodes,
    plan_episodes,
    record_episode,
)
from rlaif.collect.policies import GradedExpertPolicy
from rlaif.envs import make_metaworld_env

SMALL = RecordingSettings(image_size=32, frame_stride=50)
CLI_ARGS = ["--tasks", "reach,push", "--episodes-per-task", "3", "--qualities", "0,0.5,1",
            "--image-size", "32", "--frame-stride", "50", "--max-videos", "2", "--no-progress"]


def _assert_same_episode(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


def test_plan_is_deterministic_and_stable():
    a = plan_episodes(["reach", "push"], 4, [0.0, 1.0], seed=0)
    b = plan_episodes(["reach", "push", "door-open"], 6, [0.0, 1.0], seed=0)
    assert a == [s for s in b if s.task in ("reach", "push") and s.index < 4]
    assert [s.quality for s in a[:4]] == [0.0, 1.0, 0.0, 1.0]
    assert len({s.seed for s in b}) == len(b)
    with pytest.raises(ValueError, match="quality"):
        plan_episodes(["reach"], 1, [2.0], 0)


def test_record_episode_layout_and_metadata():
    env = make_metaworld_env("reach", from_pixels=False, image_size=32, seed=0)
    spec = plan_episodes(["reach"], 1, [1.0], seed=0)[0]
    episode, meta = record_episode(env, GradedExpertPolicy("reach", seed=spec.seed), spec,
                                   frame_stride=7, policy_name="graded")
    steps, frames = episode["steps"], episode["frames"]
    assert steps.shape == (500,) and meta.num_steps == 500
    assert frames["step"].tolist() == list(range(0, 500, 7)) + [500]
    assert frames["pixels"].shape == (len(frames["step"]), 3, 32, 32)
    assert meta.success and steps["next", "success"][meta.first_success_step - 1].item()
    assert not steps["next", "success"][: meta.first_success_step - 1].any()
    assert meta.final_obj_to_target == pytest.approx(steps[-1]["next", "info", "obj_to_target"].item())
    # the last frame is the final state: it equals a fresh render of the env now
    assert torch.equal(frames["pixels"][-1], torch.from_numpy(env.render_frame()).permute(2, 0, 1))
    env.close()


def test_rendering_does_not_perturb_the_physics():
    spec = plan_episodes(["push"], 2, [1.0, 1.0], seed=1)[1]
    env = make_metaworld_env("push", from_pixels=False, image_size=32, seed=spec.seed)
    recorded = record_episode(env, GradedExpertPolicy("push", seed=spec.seed), spec,
                              frame_stride=1, policy_name="graded")[0]["steps"]
    never_rendered = make_metaworld_env("push", from_pixels=False, seed=spec.seed)
    never_rendered.set_seed(spec.seed)
    plain = never_rendered.rollout(500, GradedExpertPolicy("push", seed=spec.seed))
    assert torch.equal(recorded["next", "observation"], plain["next", "observation"])
    assert torch.equal(recorded["action"], plain["action"])


def test_collection_is_deterministic_across_reruns_and_workers(tmp_path):
    specs = plan_episodes(["reach", "push"], 2, [0.5, 1.0], seed=1)
    serial = collect_episodes(str(tmp_path / "a"), specs, settings=SMALL, progress=False)
    parallel = collect_episodes(str(tmp_path / "b"), specs, settings=SMALL, workers=2, progress=False)
    assert serial == parallel
    sa, sb = TrajectoryStore(tmp_path / "a"), TrajectoryStore(tmp_path / "b")
    for eid in sa.episode_ids():
        _assert_same_episode(sa.load(eid), sb.load(eid))


def test_rerun_with_other_arguments_is_refused(tmp_path):
    specs = plan_episodes(["reach"], 1, [1.0], seed=0)
    collect_episodes(str(tmp_path), specs, settings=SMALL, progress=False)
    with pytest.raises(StoreMismatchError):
        collect_episodes(str(tmp_path), plan_episodes(["reach"], 1, [0.0], seed=0), settings=SMALL, progress=False)
    with pytest.raises(StoreMismatchError):
        collect_episodes(str(tmp_path), specs, settings=RecordingSettings(image_size=64), progress=False)


def _cli(out, **kw):
    cmd = [sys.executable, "-m", "rlaif_recipes.cli", "collect", "--out", str(out), *CLI_ARGS]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, **kw)


def test_sigkill_then_resume_gives_exactly_the_planned_episodes(tmp_path):
    reference = _cli(tmp_path / "ref")
    assert reference.wait(timeout=300) == 0, reference.stderr.read()

    killed_dir = tmp_path / "killed"
    for kill_after in (1, 3):  # kill twice, at different points
        proc = _cli(killed_dir)
        episodes = killed_dir / "store" / "episodes"
        deadline = time.time() + 240
        while time.time() < deadline:
            if episodes.exists() and len([p for p in episodes.iterdir() if (p / "episode.json").exists()]) >= kill_after:
                break
            time.sleep(0.05)
        time.sleep(0.4)  # land somewhere inside the next episode
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        # whatever is readable after a kill is complete
        store = TrajectoryStore(killed_dir / "store")
        for meta, ep in store:
            assert ep["steps"].shape[0] == meta.num_steps
            assert ep["frames", "step"][-1].item() == meta.num_steps
        assert 0 < len(store) < 6

    resumed = _cli(killed_dir)
    assert resumed.wait(timeout=300) == 0, resumed.stderr.read()
    ref, got = TrajectoryStore(tmp_path / "ref" / "store"), TrajectoryStore(killed_dir / "store")
    assert got.episode_ids() == ref.episode_ids() and len(got) == 6
    assert not (killed_dir / "store" / ".partial").exists() or not any((killed_dir / "store" / ".partial").iterdir())
    for eid in ref.episode_ids():
        assert got.meta(eid) == ref.meta(eid)
        _assert_same_episode(got.load(eid), ref.load(eid))

    # the recipe's human-facing outputs
    sheet = cv2.imread(str(killed_dir / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[0] > 2 * 64
    videos = sorted((killed_dir / "videos").glob("*.mp4"))
    assert len(videos) == 2
    cap = cv2.VideoCapture(str(videos[0]))
    n_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert n_frames == got.load(videos[0].stem)["frames"].shape[0]


def test_appearance_randomisation_changes_frames_not_states(tmp_path):
    """Render-time domain randomisation: the same episodes, other colours; seeded by the episode, so a rerun
    redraws the same frames; the store records the strength and refuses a store of the model's own colours."""
    specs = plan_episodes(["push"], 2, [1.0], seed=0)
    jittered = RecordingSettings(image_size=32, frame_stride=50, appearance=0.5, camera_jitter=0.02)
    collect_episodes(str(tmp_path / "plain"), specs, settings=SMALL, progress=False)
    collect_episodes(str(tmp_path / "dr"), specs, settings=jittered, progress=False)
    collect_episodes(str(tmp_path / "dr2"), specs[:1], settings=jittered, progress=False)
    plain, dr, dr2 = (TrajectoryStore(tmp_path / n) for n in ("plain", "dr", "dr2"))
    assert dr.settings["appearance"] == 0.5 and "appearance" not in plain.settings
    firsts = []
    for spec in specs:
        a, b = plain.load(spec.episode_id), dr.load(spec.episode_id)
        assert torch.equal(a["steps", "observation"], b["steps", "observation"])  # physics untouched
        diff = (a["frames", "pixels"].float() - b["frames", "pixels"].float()).abs().mean()
        assert diff > 5, diff  # the colours moved
        firsts.append(b["frames", "pixels"][0])
    assert not torch.equal(firsts[0], firsts[1])  # each episode draws its own appearance
    assert torch.equal(dr2.load(specs[0].episode_id)["frames", "pixels"], dr.load(specs[0].episode_id)["frames", "pixels"])
    with pytest.raises(StoreMismatchError, match="appearance"):
        collect_episodes(str(tmp_path / "plain"), specs, settings=jittered, progress=False)


def test_randomise_appearance_restores_and_refuses_bad_strengths():
    env = make_metaworld_env("reach", from_pixels=False, image_size=32, seed=0)
    env.reset()
    own = env.render_frame()
    env.randomise_appearance(3, 0.4)
    assert (own.astype(float) - env.render_frame()).__abs__().mean() > 3
    env.randomise_appearance(None)
    assert (env.render_frame() == own).all()
    with pytest.raises(ValueError, match="strength"):
        env.randomise_appearance(0, 1.5)
    env.close()


def test_segmentation_keeps_each_frames_layout(tmp_path):
    """--segmentation G: every stored frame keeps the shares of its G x G cells showing the arm, the task's bodies
    and its goal (MuJoCo's segmentation pass); the frames and states are those of a store without it, and
    bench_vision_transfer's layout targets line up with the vision targets' frames."""
    import importlib.util
    from pathlib import Path

    from rlaif.critic.compact import vision_targets

    specs = plan_episodes(["push"], 1, [1.0], seed=0)
    collect_episodes(str(tmp_path / "plain"), specs, settings=SMALL, progress=False)
    collect_episodes(str(tmp_path / "seg"), specs, settings=RecordingSettings(image_size=32, frame_stride=50,
                                                                                segmentation=4), progress=False)
    plain, seg = TrajectoryStore(tmp_path / "plain"), TrajectoryStore(tmp_path / "seg")
    a, b = plain.load(specs[0].episode_id), seg.load(specs[0].episode_id)
    assert torch.equal(a["frames", "pixels"], b["frames", "pixels"])
    assert torch.equal(a["steps", "observation"], b["steps", "observation"])
    layout = b["frames", "segments"]
    assert layout.shape == (len(b["frames", "step"]), 3, 4, 4) and layout.dtype == torch.uint8
    arm, task = layout[:, 0].float().sum((1, 2)), layout[:, 1].float().sum((1, 2))
    assert (arm > 0).all() and task[0] > 0  # the arm in every frame, push's puck at the reset (then under the hand)
    assert (layout.float().sum(1) <= 255 + 3).all()  # a pixel has one class (shares rounded to bytes)
    spec = importlib.util.spec_from_file_location(
        "bench_vision_transfer", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_vision_transfer.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    targets = module.segment_targets(seg, [specs[0].episode_id])
    assert targets.shape == (len(vision_targets([b])[0]), 48) and float(targets.max()) <= 1.0

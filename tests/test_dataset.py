import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_refusal
import safetensors.torch as safetensors_torch
import torch

from rlaif.collect import RecordingSettings, TrajectoryStore, collect_episodes, plan_episodes
from rlaif.data import DatasetConfig, build_dataset, plan_dataset
from rlaif.data.dataset import DatasetError, InstructionDataset, collate

TRAIN = ("plate-slide-side", "push")
TEST = ("reach", "button-press-topdown-wall")
CONFIG = DatasetConfig(pairs_per_task=12, hard_pairs_per_task=4, segment_length=250, frame_stride=10, num_frames=6,
                       train_tasks=TRAIN, test_tasks=TEST, per_task_sets=("plate-slide-side", "button-press-topdown-wall"),
                       video_scale=1)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("traj") / "store"
    specs = plan_episodes(TRAIN + TEST, 8, (0.0, 0.25, 0.5, 0.75, 1.0), seed=0)
    # two processes: the episodes are the ones a serial collection records (tests/test_collect.py)
    collect_episodes(str(root), specs, settings=RecordingSettings(image_size=32, frame_stride=5), workers=2,
                     progress=False)
    return root


@pytest.fixture(scope="module")
def built(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "dataset"
    card = build_dataset(store, out, CONFIG, progress=False)
    return out, card


def _records(out):
    splits = json.loads((Path(out) / "dataset.json").read_text())["splits"]
    return {s: json.loads((Path(out) / f"{s}.json").read_text()) for s in splits}


def test_splits_are_disjoint_and_complete(built):
    out, card = built
    recs = _records(out)
    assert set(recs) == {"train", "test", "hard_test", "plate-slide-side", "button-press-topdown-wall"}
    owner = {}
    for split, entries in recs.items():
        for e in entries:
            for eid in e["episodes"]:
                assert owner.setdefault(eid, split) == split, f"{eid} in {owner[eid]} and {split}"
    assert {e["task"] for e in recs["train"]} == set(TRAIN)
    assert {e["task"] for e in recs["test"]} == set(TEST)
    ids = [e["id"] for entries in recs.values() for e in entries]
    assert len(ids) == len(set(ids))
    assert card["total_samples"] == len(ids)


def test_hard_split_has_only_decided_close_pairs(built):
    out, _ = built
    hard = _records(out)["hard_test"]
    assert hard and all(e["hard"] and e["preference"] != 0.5 for e in hard)
    assert all(e["reason"] in ("speed", "progress") for e in hard)


def test_card_is_computed_from_the_data(built):
    out, card = built
    recs = _records(out)
    for split, entries in recs.items():
        verdicts = [e["verdict"] for e in entries]
        labels = card["labels_per_split"][split]
        assert labels.get("traj 1 better", 0) == verdicts.count(1)
        assert labels.get("comparable", 0) == verdicts.count(0)
    assert (out / "card.md").read_text().count("|") > 20
    assert (out / "card_labels.png").stat().st_size > 1000
    assert list((out / "preview").glob("*.png")) and "Answer:" in (out / "preview" / "README.md").read_text()


def test_plan_is_deterministic(store):
    s = TrajectoryStore(store)
    a, seg_a, _ = plan_dataset(s, CONFIG)
    b, seg_b, _ = plan_dataset(s, CONFIG)
    assert [x.record(None) for x in a] == [x.record(None) for x in b]
    assert all(ea == eb and np.array_equal(ia, ib) for (ea, ia), (eb, ib) in zip(seg_a, seg_b))
    other, _, _ = plan_dataset(s, DatasetConfig(**{**CONFIG.__dict__, "seed": 1}))
    assert [x.record(None) for x in other] != [x.record(None) for x in a]


def test_loader_roundtrip_matches_the_store(built, store):
    out, _ = built
    ds = InstructionDataset(out, "train")
    entry = json.loads((out / "train.json").read_text())[0]
    item = ds[0]
    assert item["frames"].shape == (2, 6, 3, 32, 32) and item["frames"].dtype == torch.uint8
    assert item["id"] == entry["id"] and item["answer"].endswith(entry["evaluation"])
    assert item["preference"].item() == entry["preference"]
    # frames are the stored frames of the segment: the first is the frame at the segment's start step
    ep = TrajectoryStore(store).load(entry["episodes"][0])
    k = int((ep["frames", "step"] == entry["starts"][0]).nonzero()[0, 0])
    assert torch.equal(item["frames"][0, 0], ep["frames", "pixels"][k])
    batch = collate([ds[i] for i in range(3)])
    assert batch["frames"].shape[0] == 3 and len(batch["prompt"]) == 3
    ds.verify()  # every mp4 decodes to K frames


def test_agent_episodes_pair_beside_the_experts_and_can_be_kept_out_of_training(store, tmp_path):
    """Snapshot episodes written from --first-index into a copy of the store: entries name each trajectory's
    source; train_sources keeps them out of the train split and leaves the other splits' pairs as they were."""
    import dataclasses

    from rlaif.agents.sac import make_sac_actor
    from rlaif.agents.snapshots import save_policy_snapshot
    from rlaif.critic.diagnostics import verdict_record
    from torchrl.data import Bounded

    mixed = tmp_path / "store"
    shutil.copytree(store, mixed)
    for task in TRAIN:
        torch.manual_seed(0)
        actor = make_sac_actor(39, Bounded(-1.0, 1.0, (4,)), hidden=8, depth=1)
        for frame in (0, 100):
            save_policy_snapshot(tmp_path / "runs" / task / "policies", actor, frame=frame, success_rate=0.0,
                                 meta={"task": task, "total_frames": 100, "action_repeat": 2})
    collect_episodes(str(mixed), plan_episodes(TRAIN, 4, (0.0, 1.0), seed=0, first_index=8),
                     settings=RecordingSettings(image_size=32, frame_stride=5), progress=False,
                     policy=f"snapshots:{tmp_path / 'runs'}")
    config = DatasetConfig(**{**CONFIG.__dict__, "per_task_sets": ()})
    every, _, _ = plan_dataset(TrajectoryStore(mixed), config)
    experts, _, _ = plan_dataset(TrajectoryStore(mixed), dataclasses.replace(config, train_sources=("graded",)))
    kinds = {tuple(sorted(x.sources)) for x in every if x.split == "train"}
    assert ("snapshots", "snapshots") in kinds and ("graded", "snapshots") in kinds
    assert {x.sources for x in experts if x.split == "train"} == {("graded", "graded")}
    def held_out(plan):  # the pairs, not their places in the frame bank
        return [{k: v for k, v in x.record(None).items() if k != "segments"} for x in plan if x.split != "train"]

    assert held_out(every) == held_out(experts)
    assert all(x.record(None)["sources"] == list(x.sources) for x in every)
    # the verdict's record reads each kind of pair when a split mixes them
    entries = [x.record(None) for x in every if x.split == "train"]
    truth = torch.tensor([e["verdict"] for e in entries])
    ids = [i for i, e in enumerate(entries) if e["verdict"] != 0]
    record = verdict_record(truth[ids], entries, ids)
    assert record["accuracy"] == 1.0 and set(record["per_kind"]) >= {"graded", "graded+snapshots"}
    assert sum(r["pairs"] for r in record["per_kind"].values()) == record["pairs"]
    with pytest.raises(ValueError, match="two episodes of the sources snapshots"):
        plan_dataset(TrajectoryStore(store), dataclasses.replace(config, train_sources=("snapshots",)))
    # a build made before train_sources existed keeps its fingerprint
    fields = dataclasses.asdict(CONFIG)
    del fields["train_sources"], fields["verdict_first"]
    from rlaif.data.builder import _jsonable

    assert CONFIG.fingerprint() == hashlib.sha256(json.dumps(_jsonable(fields), sort_keys=True).encode()).hexdigest()[:16]


def test_rebuild_with_other_config_is_refused(built, store):
    out, _ = built
    with pytest.raises(ValueError, match="another config"):
        build_dataset(store, out, DatasetConfig(**{**CONFIG.__dict__, "num_frames": 4}), progress=False)


def test_sigkill_then_resume_builds_the_same_dataset(built, store, tmp_path):
    ref_out, _ = built
    out = tmp_path / "killed"
    args = [sys.executable, "-m", "rlaif_recipes.cli", "dataset", "--store", str(store), "--out", str(out),
            "--pairs-per-task", "12", "--test-pairs-per-task", "12", "--hard-pairs-per-task", "4", "--segment-length", "250", "--frame-stride", "10",
            "--num-frames", "6", "--no-progress", "--train-tasks", ",".join(TRAIN), "--test-tasks", ",".join(TEST),
            "--per-task-sets", "plate-slide-side,button-press-topdown-wall", "--video-scale", "1",
            "--no-verdict-first"]  # the library's order (CONFIG's), not the cpu preset's
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.glob("videos/*/*.mp4"))) < 10:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "dataset.json").exists()  # an unfinished build is not a dataset
    with pytest.raises(DatasetError, match="not a finished dataset"):
        InstructionDataset(out, "train")
    again = subprocess.run(args, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    got, ref = _records(out), _records(ref_out)
    assert got == ref
    assert not list(out.rglob("*.tmp*"))
    for c in sorted((ref_out / "frames").glob("*.npy")):
        assert np.array_equal(np.load(c), np.load(out / "frames" / c.name))


# ----------------------------------------------------------------- bad input
@pytest.fixture
def broken(built, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(built[0], out)
    return out


def _edit(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_bad_schema(broken):
    _edit(broken / "dataset.json", lambda d: d.update(schema=99))
    with pytest.raises(DatasetError, match=r"dataset.json: schema 99"):
        InstructionDataset(broken, "train")


def test_malformed_json_names_the_file(broken):
    (broken / "train.json").write_text('[{"id": "x",')
    with pytest.raises(DatasetError, match=r"train.json: malformed JSON at line 1"):
        InstructionDataset(broken, "train")


def test_missing_field_names_the_entry(broken):
    _edit(broken / "train.json", lambda d: d[3].pop("conversations"))
    with pytest.raises(DatasetError, match=r"train.json entry 3 .*missing field 'conversations'"):
        InstructionDataset(broken, "train")


@pytest.mark.parametrize("path,match", [("../../etc/passwd", "escapes the dataset root"),
                                        ("/etc/passwd", "is absolute")])
def test_media_path_outside_root(broken, path, match):
    _edit(broken / "test.json", lambda d: d[1].update(video=path))
    with pytest.raises(DatasetError, match=rf"test.json entry 1 .*{match}"):
        InstructionDataset(broken, "test")


def test_missing_video(broken):
    video = json.loads((broken / "train.json").read_text())[2]["video"]
    (broken / video).unlink()
    with pytest.raises(DatasetError, match=r"entry 2 .*missing or empty"):
        InstructionDataset(broken, "train")


def test_truncated_video_found_by_verify(broken):
    video = broken / json.loads((broken / "train.json").read_text())[0]["video"]
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    ds = InstructionDataset(broken, "train")  # cheap checks pass: the file exists
    with pytest.raises(DatasetError, match=r"entry 0 .*truncated or corrupt"):
        ds.verify()


def test_truncated_frame_chunk(broken):
    chunk = broken / "frames" / "chunk_00000.npy"
    chunk.write_bytes(chunk.read_bytes()[:1000])
    with pytest.raises(DatasetError, match=r"chunk_00000.npy: frame chunk 0 is truncated"):
        InstructionDataset(broken, "train")


def test_bad_segment_index_and_unknown_split(broken):
    _edit(broken / "train.json", lambda d: d[0].update(segments=[0, 10**6]))
    with pytest.raises(DatasetError, match=r"entry 0 .*'segments'"):
        InstructionDataset(broken, "train")
    with pytest.raises(DatasetError, match="no split 'validation'"):
        InstructionDataset(broken, "validation")


def test_recipe_collects_then_builds(tmp_path):
    out = tmp_path / "ds"
    args = [sys.executable, "-m", "rlaif_recipes.cli", "dataset", "--out", str(out), "--train-tasks", "plate-slide-side",
            "--test-tasks", "reach", "--per-task-sets", "plate-slide-side", "--episodes-per-task", "6",
            "--image-size", "32", "--pairs-per-task", "4", "--test-pairs-per-task", "4", "--hard-pairs-per-task", "2",
            "--workers", "1", "--no-progress"]
    proc = subprocess.run(args, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert len(TrajectoryStore(out / "trajectories")) == 12
    assert len(InstructionDataset(out, "train")) == 4 and len(InstructionDataset(out, "test")) == 4
    config = json.loads((out / "config.json").read_text())
    assert config["preset"] == "cpu" and config["image_size"] == 32 and config["num_frames"] == 8
    bad = subprocess.run(args[:4] + ["--preset", "gpu"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--preset: invalid choice: 'gpu' (choose from 'cpu', 'paper', 'smoke')" in bad.stderr
    from rlaif_recipes.dataset import DatasetRecipeConfig  # in Python, the dataset's own preset field

    with pytest.raises(ValueError, match="unknown preset 'gpu'"):
        DatasetRecipeConfig(preset="gpu")


def test_overwrite_as_the_error_advises_keeps_the_collected_store(store, tmp_path):
    """A rebuild with other settings is refused with advice to use --overwrite; following it rebuilds the
    dataset's own files and keeps the trajectories the build collected into OUT/trajectories."""
    out = tmp_path / "ds"
    shutil.copytree(store, out / "trajectories")  # what `rlaif dataset` without --store collects there
    base = [sys.executable, "-m", "rlaif_recipes.cli", "dataset", "--out", str(out), "--pairs-per-task", "4",
            "--test-pairs-per-task", "4", "--hard-pairs-per-task", "2", "--segment-length", "250", "--frame-stride",
            "10", "--num-frames", "6", "--no-progress", "--train-tasks", ",".join(TRAIN), "--test-tasks",
            ",".join(TEST), "--per-task-sets", "plate-slide-side", "--episodes-per-task", "8", "--image-size", "32",
            "--store-frame-stride", "5", "--workers", "1", "--no-write-videos"]  # the copied store is complete
    first = subprocess.run(base, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr[-2000:]
    episodes = sorted(p.name for p in (out / "trajectories" / "episodes").iterdir())
    refused = subprocess.run(base[:-1] + ["--num-frames", "4"], capture_output=True, text=True)
    assert refused.returncode != 0 and "--overwrite" in refused.stderr
    again = subprocess.run(base + ["--num-frames", "4", "--overwrite"], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr[-2000:]
    assert sorted(p.name for p in (out / "trajectories" / "episodes").iterdir()) == episodes
    assert InstructionDataset(out, "train", check_videos=False)[0]["frames"].shape[1] == 4


def _snapshot_runs(root, tasks):
    """Two saved stages of an untrained SAC actor per task, as `rlaif train-policy --policy-snapshots` leaves."""
    from rlaif.agents.sac import make_sac_actor
    from rlaif.agents.snapshots import save_policy_snapshot
    from torchrl.data import Bounded

    for task in tasks:
        torch.manual_seed(0)
        actor = make_sac_actor(39, Bounded(-1.0, 1.0, (4,)), hidden=8, depth=1)
        for frame in (0, 100):
            save_policy_snapshot(root / task / "policies", actor, frame=frame, success_rate=0.0,
                                 meta={"task": task, "total_frames": 100, "action_repeat": 2})
    return root


def test_snapshots_add_agent_episodes_to_the_training_tasks_of_the_collected_store(store, tmp_path):
    """--snapshots DIR: each training task gets --snapshot-episodes-per-task episodes played by DIR's policies,
    past the graded episodes' indices; the test tasks get none. Refused with --store, or missing a task."""
    from rlaif_recipes.dataset import DatasetRecipeConfig, run

    runs = _snapshot_runs(tmp_path / "runs", TRAIN)
    out = tmp_path / "ds"
    shutil.copytree(store, out / "trajectories")  # the graded episodes, as collected there: only the new ones run
    config = DatasetRecipeConfig(out=str(out), train_tasks=TRAIN, test_tasks=TEST, per_task_sets=(),
                                 episodes_per_task=8, image_size=32, store_frame_stride=5, workers=1,
                                 pairs_per_task=12, test_pairs_per_task=4, hard_pairs_per_task=2, segment_length=250,
                                 frame_stride=10, num_frames=6, write_videos=False, progress=False,
                                 snapshots=str(runs), snapshot_episodes_per_task=2)
    run(config)
    trajectories = TrajectoryStore(out / "trajectories")
    assert len(trajectories) == 8 * 4 + 2 * 2
    assert [trajectories.meta(f"{t}__{i:05d}").policy for t in TRAIN for i in (7, 8, 9)] == \
        ["graded", f"snapshots:{runs}", f"snapshots:{runs}"] * 2
    assert not any(f"{t}__00008" in trajectories for t in TEST)
    sources = {s for e in json.loads((out / "train.json").read_text()) for s in e["sources"]}
    assert sources == {"graded", "snapshots"}
    with pytest.raises(ValueError, match="own store"):
        DatasetRecipeConfig(store=str(store), snapshots=str(runs))
    with pytest.raises(ValueError, match="no snapshots of plate-slide-side"):
        DatasetRecipeConfig(train_tasks=TRAIN, test_tasks=TEST, per_task_sets=(),
                            snapshots=str(_snapshot_runs(tmp_path / "r2", ("push",))))


def test_bad_arguments_are_refused_before_any_collection(tmp_path, capsys):
    out = tmp_path / "never"
    cases = [
        (["--per-task-sets", "none"], "none"),
        (["--test-tasks", "reach,rech"], "rech"),
        (["--train-tasks", "reach", "--test-tasks", "reach"], "in both"),
        (["--per-task-sets", "push-hard", "--train-tasks", "reach", "--test-tasks", "button-press"], "neither"),
        (["--pairs-per-task", "0"], "pairs_per_task must be >= 1"),
        (["--analysis-style", "verbose"], "analysis_style"),
        (["--store", str(tmp_path / "nowhere")], "not a trajectory store"),
        (["--snapshots", str(tmp_path / "no_runs")], "no such directory"),
    ]
    for i, (extra, message) in enumerate(cases):
        if i == 0:  # through a real process once: the exit status and message a shell sees
            proc = subprocess.run([sys.executable, "-m", "rlaif_recipes.cli", "dataset", "--out", str(out), *extra],
                                  capture_output=True, text=True, timeout=120)
            code, err = proc.returncode, proc.stderr
        else:
            code, err = cli_refusal(capsys, "dataset", "--out", str(out), *extra)
        assert code == 2, (extra, err[-500:])
        assert message in err and "Traceback" not in err, (extra, err[-500:])
        assert not out.exists()  # refused before anything was written or collected


def _vision_transfer():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "bench_vision_transfer", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_vision_transfer.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pairs_gathered_from_a_store_are_the_datasets_own(built, store):
    """benchmarks/bench_vision_transfer.py reads the training pairs of a domain-randomised store by the pairs'
    shown steps: gathered from the dataset's own store they are its frames; a store without randomisation is
    refused as an --appearance-store."""
    import argparse

    module = _vision_transfer()
    ds = InstructionDataset(built[0], "train", check_videos=False)
    own = torch.stack([ds[i]["frames"] for i in range(len(ds))])
    assert torch.equal(module.pairs_from_store(ds, TrajectoryStore(store)), own)
    with pytest.raises(SystemExit):
        module.same_episodes_store("--appearance-store", str(store), TrajectoryStore(store), module.episodes_of(ds),
                                   argparse.ArgumentParser(), "appearance")


def test_probe_only_controls_share_the_pretrained_encoders(tmp_path):
    """bench_vision_transfer.py keeps each variant's pretrained encoders under its pretraining settings: runs that
    differ only in the probe's tasks or pair count, or in how the features are pooled, read the same cache (the
    encoders as saved, bit for bit); any other setting gets its own; a cache without its JSON (cut by a kill)
    reads as absent."""
    from rlaif.critic.compact import CompactVisionEncoder

    module = _vision_transfer()
    key = {"dataset": "/d", "encoder_tasks": ["a", "b"], "probe_tasks": ["a", "b"], "seed": 0, "holdout": 0.1}
    variant = module.VARIANTS["preset"]
    stem = module.encoder_cache(str(tmp_path), key, variant)
    assert stem == module.encoder_cache(str(tmp_path), {**key, "probe_tasks": ["a"], "probe_pairs": 10}, variant)
    assert stem == module.encoder_cache(str(tmp_path), key, module.VARIANTS["preset-grid2"])  # read otherwise
    assert stem != module.encoder_cache(str(tmp_path), {**key, "seed": 1}, variant)
    assert stem != module.encoder_cache(str(tmp_path), key, module.VARIANTS["preset-crop64"])
    assert module.load_encoders(stem, variant) is None
    torch.manual_seed(0)
    members = [CompactVisionEncoder(channels=32, dim=128) for _ in range(2)]
    checks = [({"success_balanced_accuracy": 0.8}, {"success_balanced_accuracy": 0.7})] * 2
    module.save_encoders(stem, members, checks, 12.5)
    loaded, got_checks, seconds = module.load_encoders(stem, variant)
    frames = torch.randint(0, 255, (3, 3, 64, 64), dtype=torch.uint8)
    assert len(loaded) == 2 and seconds == 12.5 and got_checks == [tuple(c) for c in checks]
    assert all(torch.equal(a(frames), b(frames)) for a, b in zip(members, loaded))
    Path(stem + ".json").unlink()
    assert module.load_encoders(stem, variant) is None


def test_critic_folds_refits_the_probe_from_kept_features(built, tmp_path):
    """critic_folds.py refits a fold's probe from the pair features bench_vision_transfer.py kept under the same
    pretraining key (the probe of those features, whatever the probe's tasks or pair count), and falls back to
    the benchmark while any variant's features are missing or the fold's dataset was rebuilt since."""
    import importlib.util

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    sys.path.insert(0, str(bench))
    try:
        spec = importlib.util.spec_from_file_location("critic_folds", bench / "critic_folds.py")
        folds = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(folds)
        import bench_vision_transfer as bvt
    finally:
        sys.path.remove(str(bench))
    dataset = tmp_path / "fold0"
    shutil.copytree(built[0], dataset)
    meta = json.loads((dataset / "dataset.json").read_text())["config"]
    fold = {"fold": 0, "dataset": str(dataset), "train_tasks": sorted(meta["train_tasks"])}
    work = str(tmp_path / "work")
    assert folds.cached_probe(fold, "preset", 0, work, 0, 0) is None
    key = bvt.pretraining_key(fold["dataset"], [], fold["train_tasks"], 0, bvt.HOLDOUT)
    stem = bvt.encoder_cache(os.path.join(work, "records"), key, bvt.VARIANTS["preset"])
    _, _, data, _ = bvt.load_validation(fold["dataset"], None)
    torch.manual_seed(0)
    feats = {s: torch.randn(len(d), 2, 6, 1, 8) for s, d in data.items()}
    bvt.save_encoders(stem, [], [], 3.0)
    safetensors_torch.save_file(feats, bvt.features_file(stem, bvt.VARIANTS["preset"]))
    entries = {s: d.entries for s, d in data.items()}
    for tasks, pairs in ((0, 0), (1, 6)):
        [got] = folds.cached_probe(fold, "preset", 0, work, tasks, pairs)
        want = bvt.probe_features(feats, entries, set(folds.chosen_probe_tasks(fold, tasks, 0)), pairs, 0)
        assert got["probe"] == want and got["pretrain_seconds"] == 3.0 and got["features_cached"]
    if len(fold["train_tasks"]) >= 2:  # the probe's decay chosen on groups of its own training tasks
        [inner] = folds.cached_probe(fold, "preset", 0, work, 0, 0, probe_decay="inner")
        from rlaif.critic.diagnostics import PROBE_DECAYS

        assert inner["probe"]["decay"] in PROBE_DECAYS and set(inner["probe"]["decay_scores"]) == {
            str(d) for d in PROBE_DECAYS}
        fixed = bvt.probe_features(feats, entries, set(fold["train_tasks"]), 0, 0, inner["probe"]["decay"])
        assert {k: v for k, v in inner["probe"].items() if k != "decay_scores"} == fixed
    assert folds.cached_probe(fold, "preset,preset-crop64", 0, work, 0, 0) is None  # crop64's are not kept
    assert folds.probe_decay_arg("inner") == "inner" and folds.probe_decay_arg("0.1") == 0.1
    for bad in ("-1", "strong"):  # refused at the boundary, before any fold is built
        with pytest.raises(argparse.ArgumentTypeError, match="a weight decay >= 0, or 'inner'"):
            folds.probe_decay_arg(bad)
    train = json.loads((dataset / "train.json").read_text())
    (dataset / "train.json").write_text(json.dumps(train[::-1], indent=1))  # the fold rebuilt at the same path
    assert folds.cached_probe(fold, "preset", 0, work, 0, 0) is None


def test_a_verdict_first_critique_states_the_verdict_then_the_same_analysis(store):
    """--verdict-first: the same pairs, analyses and verdicts, the reply ``[X_e, X_a]`` under instructions that
    ask for the verdict first; the verdict parsed from it is the pair's; a rebuild of the other order is refused."""
    import dataclasses

    from rlaif.data.templates import VERDICT_FIRST_INSTRUCTIONS, parse_verdict

    config = DatasetConfig(**{**CONFIG.__dict__, "per_task_sets": ()})
    cot, _, _ = plan_dataset(TrajectoryStore(store), config)
    first, _, _ = plan_dataset(TrajectoryStore(store), dataclasses.replace(config, verdict_first=True))
    assert [(x.id, x.preference, x.analysis) for x in cot] == [(x.id, x.preference, x.analysis) for x in first]
    for a, b in zip(cot, first):
        reply = b.conversations[1]["value"]
        assert reply == f"{a.evaluation}\n{a.analysis}" and a.conversations[1]["value"] == f"{a.analysis}\n{a.evaluation}"
        assert b.instruction in VERDICT_FIRST_INSTRUCTIONS and b.instruction in b.conversations[0]["value"]
        assert parse_verdict(reply) == parse_verdict(a.conversations[1]["value"])
    assert dataclasses.replace(config, verdict_first=True).fingerprint() != config.fingerprint()


def test_state_probes_read_the_true_states_at_the_shown_instants(built, store):
    """state_pair_features gives each shown instant's true state (the observation's positions, the step's
    success, the derived distances), and state_probe_scores fits its readers on the training split and reads the
    test split per task."""
    from rlaif.critic.diagnostics import STATE_COLUMNS, STATE_SETS, state_pair_features, state_probe_scores

    train = InstructionDataset(built[0], "train", check_videos=False)
    test = InstructionDataset(built[0], "test", check_videos=False)
    tstore = TrajectoryStore(store)
    feats = state_pair_features(train, tstore, STATE_COLUMNS)
    assert feats.shape == (len(train), 2, CONFIG.num_frames, 1, len(STATE_COLUMNS))
    e = train.entries[0]
    steps = tstore.load(e["episodes"][1])["steps"]
    obs = torch.cat([steps["observation"][:1], steps["next", "observation"]])[:, :7].float()
    success = torch.cat([torch.zeros(1), steps["next", "success"].float().reshape(-1)])
    at = [e["starts"][1] + t for t in e["shown"][1]["steps"]]
    got = feats[0, 1, :, 0]
    col = STATE_COLUMNS.index
    assert torch.allclose(got[:, col("hand_x"):col("obj_z") + 1], obs[at])
    assert torch.equal(got[:, col("success")], success[at])
    assert torch.allclose(got[:, col("hand_obj_distance")], (obs[at, :3] - obs[at, 4:7]).norm(dim=-1))
    assert torch.allclose(got[:, col("obj_moved")], (obs[at, 4:7] - obs[0, 4:7]).norm(dim=-1))
    with pytest.raises(ValueError, match="unknown state columns"):
        state_pair_features(train, tstore, ("success", "colour"))
    probes = state_probe_scores(train, test, tstore)
    assert set(probes) == set(STATE_SETS) and all(set(p) == {"linear", "mlp"} for p in probes.values())
    decided = sum(x["verdict"] != 0 for x in test.entries)
    for readers in probes.values():
        for rec in readers.values():
            assert rec["test"]["pairs"] == decided and set(rec["test"]["per_task"]) == set(TEST)

"""Dataset build throughput (samples/s): ``build_dataset`` vs a naive per-sample writer.

Both write the same planned samples from the same trajectory store in the
same run. The naive baseline does what a first script would: for every sample
it reloads both episodes from the store, slices the shown frames, and writes
one ``.npy`` and one ``.json`` per sample (plus one mp4 when videos are on).
``build_dataset`` loads each episode once, writes every distinct segment once
into chunked frame banks, one JSON per split, and the card (with its plot and
preview). Measured with and without the per-sample mp4s; disk use is shown too.

    python benchmarks/bench_dataset.py [--store DIR] [--episodes 6] [--pairs 30]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import rlaif  # noqa: F401,E402
import numpy as np  # noqa: E402
from _common import print_table, write_json  # noqa: E402

from rlaif.collect import RecordingSettings, TrajectoryStore, collect_episodes, plan_episodes  # noqa: E402
from rlaif.data import DatasetConfig, build_dataset, plan_dataset  # noqa: E402
from rlaif.data.builder import side_by_side  # noqa: E402
from rlaif.utils.video import write_video  # noqa: E402

TRAIN = ("plate-slide-side", "push", "door-open")
TEST = ("reach", "button-press-topdown-wall")


def naive_build(store: TrajectoryStore, out: Path, config: DatasetConfig) -> int:
    samples, segments, _ = plan_dataset(store, config)
    out.mkdir(parents=True)
    for s in samples:
        pair = []
        for seg in s.segments:
            eid, idx = segments[seg]
            pair.append(store.load(eid)["frames", "pixels"].numpy()[idx])  # reload per sample
        np.save(out / f"{s.id}.npy", np.stack(pair))
        if config.write_videos:
            write_video(out / f"{s.id}.mp4", side_by_side(*pair), fps=4, scale=config.video_scale)
        (out / f"{s.id}.json").write_text(json.dumps(s.record(f"{s.id}.mp4")))
    return len(samples)


def _megabytes(root: Path) -> float:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", default=None, help="trajectory store (default: collect a small one)")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--pairs", type=int, default=30)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    try:
        store_root = Path(args.store) if args.store else tmp / "store"
        if not args.store:
            specs = plan_episodes(TRAIN + TEST, args.episodes, (0.0, 0.25, 0.5, 0.75, 1.0), seed=0)
            collect_episodes(str(store_root), specs, settings=RecordingSettings(image_size=64, frame_stride=5),
                             workers=2, progress=False)
        store = TrajectoryStore(store_root)
        rows, payload = [], {}
        for videos in (False, True):
            cfg = DatasetConfig(pairs_per_task=args.pairs, hard_pairs_per_task=args.pairs // 3, segment_length=250,
                                frame_stride=10, num_frames=8, train_tasks=TRAIN, test_tasks=TEST,
                                per_task_sets=("plate-slide-side",), write_videos=videos)
            t = time.perf_counter()
            n = naive_build(store, tmp / f"naive_{videos}", cfg)
            naive = n / (time.perf_counter() - t)
            t = time.perf_counter()
            card = build_dataset(store_root, tmp / f"ours_{videos}", cfg, progress=False)
            ours = card["total_samples"] / (time.perf_counter() - t)
            label = "with mp4" if videos else "frames only"
            naive_mb, ours_mb = (_megabytes(tmp / f"{side}_{videos}") for side in ("naive", "ours"))
            rows += [[f"naive per-sample files ({label}, baseline)", naive, 1.0, naive_mb],
                     [f"build_dataset ({label})", ours, ours / naive, ours_mb]]
            payload[label] = {"samples": n, "naive_samples_per_s": naive, "ours_samples_per_s": ours,
                              "speedup": ours / naive, "naive_mb": naive_mb, "ours_mb": ours_mb}
        print(f"\n{n} samples, 2 x 8 frames of 64x64 each")
        print_table(["path", "samples/s", "ratio", "MB on disk"], rows)
        write_json("dataset", payload)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

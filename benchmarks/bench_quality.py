"""Success rate against the quality knob of ``GradedExpertPolicy``, per task.

For each task and quality level, runs episodes of the state env (no pixels)
and reports the success rate, the mean step of first success, and progress
(1 - final/initial object-to-target distance). The named baseline is the pure
scripted expert (quality 1.0): the last column is each level's success rate
relative to it, averaged over tasks.

    python benchmarks/bench_quality.py [--episodes 6] [--tasks train,test] [--workers 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import rlaif  # noqa: F401,E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import print_table, write_json  # noqa: E402

from rlaif.collect import GradedExpertPolicy, plan_episodes  # noqa: E402
from rlaif.envs import ALL_TASKS, TEST_TASKS, TRAIN_TASKS, make_metaworld_env  # noqa: E402

QUALITIES = (0.0, 0.25, 0.5, 0.75, 1.0)


def _run(spec) -> tuple[str, float, bool, int, float]:
    torch.set_num_threads(1)
    env = make_metaworld_env(spec.task, from_pixels=False, seed=spec.seed)
    env.set_seed(spec.seed)
    with torch.no_grad():
        td = env.rollout(env.max_episode_steps, GradedExpertPolicy(spec.task, quality=spec.quality, seed=spec.seed))
    env.close()
    success = td["next", "success"].reshape(-1)
    first = int(success.float().argmax()) + 1 if bool(success.any()) else -1
    d0 = float(td[0]["info", "obj_to_target"])
    d1 = float(td[-1]["next", "info", "obj_to_target"])
    progress = 1.0 - d1 / d0 if d0 > 1e-6 else float(first > 0)
    return spec.task, spec.quality, first > 0, first, progress


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=6, help="episodes per task and quality")
    parser.add_argument("--tasks", default="train,test", help="task names or the sets train/test/all, comma-separated")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=123)
    args = parser.parse_args()
    sets = {"train": TRAIN_TASKS, "test": TEST_TASKS, "all": ALL_TASKS}
    tasks = [t for name in args.tasks.split(",") for t in sets.get(name, (name,))]
    # episodes_per_task = levels x episodes, so each level gets `episodes` episodes
    specs = plan_episodes(tasks, len(QUALITIES) * args.episodes, QUALITIES, args.seed)
    with mp.get_context("spawn").Pool(args.workers) as pool:
        results = pool.map(_run, specs, chunksize=4)

    table = {}
    for task in tasks:
        row = {}
        for q in QUALITIES:
            rs = [r for r in results if r[0] == task and r[1] == q]
            firsts = [r[3] for r in rs if r[2]]
            row[q] = {
                "success_rate": float(np.mean([r[2] for r in rs])),
                "mean_first_success_step": float(np.mean(firsts)) if firsts else None,
                "mean_progress": float(np.mean([r[4] for r in rs])),
                "episodes": len(rs),
            }
        table[task] = row

    headers = ["task"] + [f"q={q:g}" for q in QUALITIES]
    rows = [[t] + [f"{table[t][q]['success_rate']:.2f}" for q in QUALITIES] for t in tasks]
    rel = []
    for q in QUALITIES:
        ratios = [table[t][q]["success_rate"] / table[t][1.0]["success_rate"] for t in tasks if table[t][1.0]["success_rate"] > 0]
        rel.append(float(np.mean(ratios)) if ratios else float("nan"))
    rows.append(["mean / expert (baseline q=1)"] + [f"{r:.2f}" for r in rel])
    print(f"\nsuccess rate by quality, {args.episodes} episodes per cell")
    print_table(headers, rows)
    steps = [[t] + [("-" if table[t][q]["mean_first_success_step"] is None else f"{table[t][q]['mean_first_success_step']:.0f}")
                    for q in QUALITIES] for t in tasks]
    print("\nmean step of first success")
    print_table(headers, steps)
    write_json("quality", {"qualities": list(QUALITIES), "episodes_per_cell": args.episodes, "seed": args.seed,
                           "table": {t: {str(q): v for q, v in row.items()} for t, row in table.items()},
                           "success_relative_to_expert": dict(zip(map(str, QUALITIES), rel))})


if __name__ == "__main__":
    main()

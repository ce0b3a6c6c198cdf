"""An online run's final learnt reward against the hand's distance to the goal, over the run's own replay: per
distance bin, the rows' share, the learnt reward's mean and spread (std over the other state dimensions) and the
dense reward's mean. Shows whether the learnt reward keeps the dense reward's shape near the goal (the step into
the 5 cm success radius) and how much it varies at one distance. For goal tasks whose 39-dim Meta-World observation
holds the hand at ``[0:3]`` and the goal at ``[36:39]`` (reach, reach-wall, push, ...).

    python benchmarks/bench_reward_by_distance.py RUN [RUN ...] --out-name reward_by_distance_reach

Each RUN is a finished ``train-policy`` run with a reward model and its checkpointed replay (``compare-rewards``'
OUT/runs/TASK/oracle-online/seedN). Writes ``benchmarks/results/<out-name>.json``; seconds per run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, write_json  # noqa: E402
from online_design_summary import REPLAY_STREAM, learnt_on_replay  # noqa: E402

BINS = (0.0, 0.02, 0.05, 0.08, 0.12, 0.2, 0.3, np.inf)
"""Bin edges of the hand-goal distance in metres (reach's success radius is 0.05)."""


def by_distance(rows, learnt, bins=BINS) -> list[dict]:
    """Per bin of the hand-goal distance: rows, their share, the learnt reward's mean and std, the dense mean."""
    obs = rows["observation"].numpy()
    dist = np.linalg.norm(obs[:, :3] - obs[:, 36:39], axis=1)
    learnt = learnt.numpy()
    dense = rows["env_reward"].reshape(-1).numpy()
    out = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        m = (dist >= lo) & (dist < hi)
        if not m.any():
            continue
        out.append({"from_m": float(lo), "to_m": float(hi), "rows": int(m.sum()), "share": float(m.mean()),
                    "learnt_mean": float(learnt[m].mean()), "learnt_std": float(learnt[m].std()),
                    "dense_mean": float(dense[m].mean())})
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished online train-policy runs")
    parser.add_argument("--out-name", default="reward_by_distance", help="benchmarks/results/<out-name>.json")
    args = parser.parse_args(argv)
    for run in args.runs:  # every run checked before any is read
        if not (run / "reward_model" / "model.json").exists() or not (run / REPLAY_STREAM).exists():
            print(f"error: {run} lacks reward_model/model.json or its checkpointed replay ({REPLAY_STREAM}): give a "
                  "finished online run (oracle-online or critic-online) whose checkpoint was kept", file=sys.stderr)
            return 2
    results = {}
    for run in args.runs:
        loaded = learnt_on_replay(run)
        name = "/".join(run.resolve().parts[-3:])  # TASK/REWARD/seedN: no machine path in the results
        results[name] = bins = by_distance(*loaded)
        print(name)
        print_table(["from m", "to m", "rows", "share", "learnt mean", "learnt std", "dense mean"],
                    [[b["from_m"], b["to_m"], b["rows"], b["share"], b["learnt_mean"], b["learnt_std"],
                      b["dense_mean"]] for b in bins])
    write_json(args.out_name, {"bins_m": [b for b in BINS if np.isfinite(b)], "runs": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())

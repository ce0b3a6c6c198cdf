"""How big, and how right, is the reward each agent of a ``rlaif compare-rewards`` run actually got? Read from the
runs' own replay buffers, against the env's dense reward stored beside it in the same rows (the baseline).

Per run (task, reward row, seed), over every filled row of its replay (the reward as last written: a ``preference``
row's replay is relabelled after each round, so it holds the final reward model's values):

- the per-step standard deviation of the reward and its ratio to the dense reward's (the dense reward's own ratio is 1);
- the Spearman rank correlation of the per-step reward with the dense reward, and of the episodes' returns.

A reward the agent can learn from needs both: the right order (correlation) and a size that is not drowned by what
else the learner optimises (SAC's entropy bonus is ``alpha * H``; ``alpha`` starts at 0.1).

    python benchmarks/bench_reward_scale.py OUT [OUT ...] [--out-name reward_scale]   # OUT: a compare-rewards --out

Prints a table; writes ``benchmarks/results/<out-name>.json``. Reads memory-mapped replays only: seconds per run.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, write_json  # noqa: E402


def ranks(x: np.ndarray) -> np.ndarray:
    """Ranks with ties given their average rank (as Spearman's coefficient needs: the sparse reward is mostly ties)."""
    values, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    start = np.cumsum(counts) - counts
    return (start + (counts - 1) / 2.0)[inverse]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = ranks(a), ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")  # a constant reward has no order
    return float(np.corrcoef(ra, rb)[0, 1])


def replay_stats(stream: Path) -> dict | None:
    td = TensorDict.load_memmap(stream)
    first = td["first"].reshape(-1).numpy()
    step = td["step"].reshape(-1).numpy()
    filled = first | (step > 0)  # rows never written are all zeros
    moves = filled & ~first  # rows with an incoming transition (and so a reward)
    if moves.sum() < 2:
        return None
    reward = td["reward"].reshape(-1).numpy().astype(np.float64)
    env = td["env_reward"].reshape(-1).numpy().astype(np.float64)
    episode = np.cumsum(first)[moves]  # the episode each transition belongs to
    r, e = reward[moves], env[moves]
    n_ep = int(episode.max()) + 1
    ret_r, ret_e = np.bincount(episode, r, n_ep), np.bincount(episode, e, n_ep)
    keep = np.bincount(episode, minlength=n_ep) > 0
    return {"steps": int(moves.sum()), "episodes": int(keep.sum()),
            "reward_mean": float(r.mean()), "reward_std": float(r.std()),
            "env_mean": float(e.mean()), "env_std": float(e.std()),
            "std_ratio_to_env": float(r.std() / e.std()) if e.std() > 0 else float("nan"),
            "spearman_step": spearman(r, e), "spearman_episode_return": spearman(ret_r[keep], ret_e[keep])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("outs", nargs="+", help="compare-rewards --out directories")
    parser.add_argument("--out-name", default="reward_scale", help="benchmarks/results/<name>.json")
    args = parser.parse_args()
    results, rows = [], []
    for out in args.outs:
        runs = Path(out) / "runs"
        if not runs.is_dir():
            raise SystemExit(f"{out}: no runs/ directory; pass the --out of a `rlaif compare-rewards` run")
        for stream in sorted(runs.glob("*/*/seed*/replay_scratch/s*")):
            seed_dir = stream.parent.parent
            stats = replay_stats(stream)
            if stats is None:
                continue
            rec = {"run": out, "task": seed_dir.parent.parent.name, "reward": seed_dir.parent.name,
                   "seed": int(seed_dir.name.removeprefix("seed")), "stream": stream.name, **stats}
            results.append(rec)
            rows.append([Path(out).name, rec["task"], rec["reward"], rec["seed"], rec["steps"],
                         f"{rec['reward_std']:.4f}", f"{rec['env_std']:.2f}", f"{rec['std_ratio_to_env']:.4f}",
                         f"{rec['spearman_step']:.2f}", f"{rec['spearman_episode_return']:.2f}"])
    if not results:
        raise SystemExit("no replay with transitions under " + ", ".join(args.outs) +
                         " (a finished run keeps OUT/runs/TASK/REWARD/seedS/replay_scratch/s0)")
    print_table(["out", "task", "reward", "seed", "steps", "std", "env std", "std / env std", "spearman step",
                 "spearman return"], rows)
    write_json(args.out_name, {"baseline": "the env's dense reward in the same replay rows (std ratio 1, spearman 1)",
                               "runs": results})


if __name__ == "__main__":
    main()

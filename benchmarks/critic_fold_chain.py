"""The whole critic chain (dataset, vision backbone, fine-tuning, Table 1) on one fold of the training tasks, per
design: what the probe-level fold study (``critic_folds.py``) cannot read, such as the critique's own text.

The fold's 4 tasks (``critic_folds.task_folds``: the 16 training tasks sorted, task ``i`` in fold ``i % 4``) are the
dataset's ``test`` split, the other 12 its training split; the cpu preset otherwise, no per-task sets. For each
design the script runs

    rlaif dataset --preset cpu --store STORE --train-tasks <12> --test-tasks <4> --per-task-sets '' <design flags>
    rlaif finetune --preset cpu --seed SEED
    rlaif evaluate-critic --preset cpu --splits train,test

into ``WORK/<design>`` (default ``WORK``: ``runs/critic_fold_chain/fold<F>_seed<S>``; a finished stage is kept:
resumable) and reads, on the training pairs and on the held-out
fold's decided pairs: free generation (the verdict parsed from the critique), the binary verdict after the
critique's analysis and right after the binary judgement prompt (one order and both), the "comparable" share, the
position bias and the generation diagnostics, and the binary judgement's accuracy where the free reading says
"comparable" against where it names a trajectory.

    python benchmarks/critic_fold_chain.py --store runs/pipeline/dataset/trajectories [--fold 0] [--seed 0]
        [--designs base,vf] [--work DIR] [--name critic_fold_chain]

Designs: ``base`` (the paper's chain of thought, the analysis then the verdict) and ``vf`` (the verdict first,
then the analysis: ``rlaif dataset --verdict-first``). Writes ``benchmarks/results/<--name>.json`` and prints the
table. The test tasks are never read.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import print_table, write_json  # noqa: E402
from critic_folds import task_folds  # noqa: E402

from rlaif.critic.evaluate import both_orders_verdict  # noqa: E402
from rlaif.envs.tasks import TRAIN_TASKS  # noqa: E402

DESIGNS = {"base": ("--no-verdict-first",), "vf": ("--verdict-first",)}
"""Each design's ``rlaif dataset`` flags (every other setting is the cpu preset's)."""

READINGS = {"free": "table1", "binary": "table1_binary", "binary_both_orders": "table1_both_orders",
            "direct": "table1_direct", "direct_both_orders": "table1_direct_both_orders"}
"""The readings of Table 1's files (``rlaif evaluate-critic``): their key here, their file."""


def tie_split(replies: Path) -> dict:
    """On the decided pairs: the binary judgement (both orders) where free generation says "comparable" and where it
    names a trajectory. Where it says "comparable", is the pair one the critic cannot judge?"""
    rows = [json.loads(line) for line in replies.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r["truth"] != 0]
    out = {}
    for name, keep in (("said_comparable", lambda r: r["verdict"] == 0),
                       ("named_one", lambda r: r["verdict"] in (1, 2))):
        group = [r for r in rows if keep(r)]
        right = sum(both_orders_verdict(r, "direct_logp") == r["truth"] for r in group)
        out[name] = {"pairs": len(group), "direct_both_orders": right / len(group) if group else float("nan")}
    return out


def read_design(eval_dir: Path) -> dict:
    """Per split: every reading's accuracy and pairs, the free reading's "comparable" share, and its diagnostics."""
    out = {}
    generation = json.loads((eval_dir / "diagnostics.json").read_text()).get("generation", {})
    for split in ("train", "test"):
        row = {}
        for key, name in READINGS.items():
            column = json.loads((eval_dir / f"{name}.json").read_text())["CriticGPT"][split]
            row[key] = column["accuracy"]
            row["pairs"] = column["pairs"]
        gen = generation.get(split, {})
        row.update({"said_comparable": gen.get("said_tie"), "committed": gen.get("committed", {}).get("accuracy"),
                    "says_1": gen.get("says_1"), "truth_1": gen.get("truth_1"),
                    "claims_true": gen.get("claims_true"), "follows_claims": gen.get("follows_claims")})
        row["by_free_answer"] = tie_split(eval_dir / "replies" / "criticgpt" / f"{split}.jsonl")
        out["heldout" if split == "test" else "train"] = row
    return out


def run(cmd: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "rlaif_recipes.cli", *cmd], check=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", required=True, help="a trajectory store with every training task "
                        "(e.g. a cpu pipeline's dataset/trajectories)")
    parser.add_argument("--fold", type=int, default=0, help="which of the 4 folds is held out (0-3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the dataset and the critic")
    parser.add_argument("--designs", default="base,vf", help=f"comma-separated, of {', '.join(DESIGNS)}")
    parser.add_argument("--work", default=None, type=Path,
                        help="default runs/critic_fold_chain/fold<F>_seed<S>; each design under WORK/<design>")
    parser.add_argument("--name", default="critic_fold_chain", help="benchmarks/results/<name>.json")
    args = parser.parse_args(argv)
    designs = [d for d in args.designs.split(",") if d]
    unknown = [d for d in designs if d not in DESIGNS]
    if unknown or not designs:
        raise SystemExit(f"--designs: unknown {unknown or designs}; choose from {', '.join(DESIGNS)}")
    folds = task_folds(TRAIN_TASKS, 4)
    if not 0 <= args.fold < len(folds):
        raise SystemExit(f"--fold must be between 0 and {len(folds) - 1}, got {args.fold}")
    if not (Path(args.store) / "store.json").exists():
        raise SystemExit(f"--store {args.store}: no store.json there; pass a trajectory store (rlaif collect --out "
                         "DIR writes DIR/store; a pipeline's is OUT/dataset/trajectories)")
    held = list(folds[args.fold])
    train = [t for t in TRAIN_TASKS if t not in held]
    work = args.work or Path("runs/critic_fold_chain") / f"fold{args.fold}_seed{args.seed}"
    results = {}
    for design in designs:
        out = work / design
        dataset, critic, evaluation = out / "dataset", out / "critic", out / "eval"
        run(["dataset", "--preset", "cpu", "--store", args.store, "--out", str(dataset), "--seed", str(args.seed),
             "--train-tasks", ",".join(train), "--test-tasks", ",".join(held), "--per-task-sets", "",
             *DESIGNS[design], "--no-progress"])
        if not (critic / "metrics.json").exists():  # written last by a finished fine-tuning
            run(["finetune", "--preset", "cpu", "--dataset", str(dataset), "--out", str(critic),
                 "--seed", str(args.seed), "--no-progress"])
        if not (evaluation / "diagnostics.json").exists():  # written last by a finished evaluation
            run(["evaluate-critic", "--preset", "cpu", "--runs", str(critic), "--dataset", str(dataset),
                 "--splits", "train,test", "--out", str(evaluation), "--no-progress"])
        results[design] = {"flags": list(DESIGNS[design]), **read_design(evaluation)}
    keys = ("free", "said_comparable", "committed", "binary_both_orders", "direct", "direct_both_orders")
    print_table(["design", "split", "pairs", *keys, "direct, both orders, where free says comparable / names one"],
                [[d, s, r[s]["pairs"], *(r[s][k] for k in keys),
                  f"{r[s]['by_free_answer']['said_comparable']['direct_both_orders']:.3f} / "
                  f"{r[s]['by_free_answer']['named_one']['direct_both_orders']:.3f}"]
                 for d, r in results.items() for s in ("train", "heldout")])
    write_json(args.name, {"fold": args.fold, "heldout_tasks": held, "train_tasks": train, "seed": args.seed,
                           "designs": results,
                           "command": "python benchmarks/critic_fold_chain.py " + shlex.join(argv or sys.argv[1:])})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

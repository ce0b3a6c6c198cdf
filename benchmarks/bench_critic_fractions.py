"""Does the critic transfer better earlier in fine-tuning? Its binary judgement (the verdict right after the binary
prompt, one order and both) at each saved checkpoint fraction, per split and per held-out task, against the final
checkpoint (``frac_1``, the baseline) of the same run: the question the vision benchmark answered for the encoder
(more pretraining fitted the training tasks better and transferred worse), asked of the fine-tuning itself.

    python benchmarks/bench_critic_fractions.py RUN DATASET [RUN ...]   # e.g. runs/critic_d8 runs/ds_val4

Select on a validation dataset whose Test column holds *training* tasks (e.g. ``runs/ds_val4``), never on the test
tasks. Prints a table; writes ``benchmarks/results/critic_fractions.json``. Nothing is generated: one forward pass per
pair and order, so a run of four checkpoints on ~1,000 pairs takes minutes on one thread.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, write_json  # noqa: E402

from rlaif.critic.checkpoint import load_run_critic  # noqa: E402
from rlaif.critic.evaluate import judge_direct, pick_pairs, score, wilson_interval  # noqa: E402
from rlaif.data.dataset import InstructionDataset  # noqa: E402


def judge(critic, data: InstructionDataset, idx: list[int]) -> list[dict]:
    records = [{"index": i, "truth": int(data.entries[i]["verdict"]), "task": data.entries[i]["task"],
                "swapped": {}} for i in idx]
    with torch.no_grad():
        return judge_direct(critic, data, records, progress=False)


def summarise(split: str, records: list[dict]) -> dict:
    one, both = score(split, records, direct=True), score(split, records, direct=True, both_orders=True)
    by_task = defaultdict(list)
    for r in records:
        by_task[r["task"]].append(r)
    tasks = {t: round(score(t, rs, direct=True, both_orders=True).accuracy, 3) for t, rs in sorted(by_task.items())}
    said2 = sum(r["direct_logp"][1] > r["direct_logp"][0] for r in records) / max(len(records), 1)
    return {"pairs": len(records), "single_order": round(one.accuracy, 4), "both_orders": round(both.accuracy, 4),
            "both_orders_ci95": [round(v, 3) for v in wilson_interval(both.correct, both.pairs)],
            "said_2": round(said2, 3), "per_task_both_orders": tasks}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="+", help="fine-tuning run directories, then the dataset directory last")
    ap.add_argument("--splits", default="train,test,plate-slide-side")
    ap.add_argument("--train-max-pairs", type=int, default=400)
    ap.add_argument("--out-name", default="critic_fractions")
    args = ap.parse_args(argv)
    *runs, ds = args.run
    if not runs:
        ap.error("give at least one fine-tuning run and then the dataset, e.g. runs/critic_d8 runs/ds_val4")
    torch.set_num_threads(1)
    data = {s: InstructionDataset(ds, s, check_videos=False) for s in args.splits.split(",")}
    idx = {s: pick_pairs(d.entries, args.train_max_pairs if s == "train" else None) for s, d in data.items()}
    results, rows = {}, []
    for run in runs:
        fracs = sorted((p.name for p in (Path(run) / "checkpoints").iterdir() if p.name.startswith("frac_")),
                       key=lambda n: float(n.split("_")[1]))
        results[run] = {}
        for frac in fracs:
            t0 = time.perf_counter()
            critic = load_run_critic(run, frac)
            critic.eval()
            results[run][frac] = {s: summarise(s, judge(critic, d, idx[s])) for s, d in data.items()}
            results[run][frac]["seconds"] = round(time.perf_counter() - t0, 1)
            print(f"{run} {frac}: " + ", ".join(f"{s} {v['both_orders']:.3f}" for s, v in results[run][frac].items()
                                                  if isinstance(v, dict)), flush=True)
        base = results[run]["frac_1"]
        for frac, res in results[run].items():
            rows.append([Path(run).name, frac] + [
                f"{res[s]['both_orders']:.3f} (x{res[s]['both_orders'] / max(base[s]['both_orders'], 1e-9):.2f})"
                for s in data])
    print_table(["run", "checkpoint"] + [f"{s} (both orders)" for s in data], rows)
    write_json(args.out_name, {"dataset": ds, "baseline": "frac_1 of the same run", "reading":
                               "binary judgement prompt (direct), one order and both", "runs": results})


if __name__ == "__main__":
    main()

"""Does the critic's verdict depend on the task's words? The binary judgement (both orders) of a fine-tuned critic with
the question's goal sentence as written (the baseline), with the goal replaced by a neutral phrase, and with another
training task's goal, per split and per task.

An unseen task arrives with words the critic's LM never read next to a video (its tokenizer and pretraining saw the
training tasks' text only). If the verdict on held-out tasks moves when only the goal's words change, part of the
transfer loss is in reading the text, not the video; if it does not move, the video decides.

    python benchmarks/bench_task_text.py RUN DATASET   # e.g. runs/critic_d8 runs/ds_val4 (a validation dataset)

Prints a table; writes ``benchmarks/results/task_text.json``. One forward pass per pair, order and wording.
"""
from __future__ import annotations

import argparse
import random
import sys
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, write_json  # noqa: E402

from rlaif.critic.checkpoint import load_run_critic  # noqa: E402
from rlaif.critic.evaluate import both_orders_verdict, pick_pairs, wilson_interval  # noqa: E402
from rlaif.data.dataset import InstructionDataset  # noqa: E402
from rlaif.data.templates import ANSWER_PREFIX, binary_prompt  # noqa: E402
from rlaif.envs.tasks import get_task  # noqa: E402

NEUTRAL = "do the task shown"


def reworded(question: str, task: str, goal: str) -> str:
    own = get_task(task).goal
    if own not in question:
        raise ValueError(f"the question of a {task} pair does not contain its goal {own!r}: {question!r}")
    return question.replace(own, goal)


def judge(critic, data: InstructionDataset, idx: list[int], goals: dict[str, str] | None, batch: int = 16) -> list[dict]:
    """Direct binary judgement in both orders, the goal sentence replaced by ``goals[task]`` (None: as written)."""
    records = []
    for s in range(0, len(idx), batch):
        chunk = idx[s:s + batch]
        entries = [data.entries[i] for i in chunk]
        qs = [e["question"] if goals is None else reworded(e["question"], e["task"], goals[e["task"]]) for e in entries]
        prompts = [binary_prompt(q, e["video_first"]) for q, e in zip(qs, entries)]
        frames = torch.stack([data[i]["frames"] for i in chunk])
        with torch.no_grad():
            lp = critic.choice_logits(prompts, [ANSWER_PREFIX] * len(chunk), [" 1", " 2"], frames=frames).tolist()
            sw = critic.choice_logits(prompts, [ANSWER_PREFIX] * len(chunk), [" 1", " 2"],
                                      frames=frames.flip(1)).tolist()
        for e, a, b in zip(entries, lp, sw):
            records.append({"task": e["task"], "truth": int(e["verdict"]), "direct_logp": a,
                            "swapped": {"direct_logp": b}})
    return records


def summarise(records: list[dict]) -> dict:
    ok = [both_orders_verdict(r, "direct_logp") == r["truth"] for r in records]
    by_task = defaultdict(list)
    for r, k in zip(records, ok):
        by_task[r["task"]].append(k)
    return {"pairs": len(ok), "both_orders": round(sum(ok) / len(ok), 4),
            "ci95": [round(v, 3) for v in wilson_interval(sum(ok), len(ok))],
            "per_task": {t: round(sum(v) / len(v), 3) for t, v in sorted(by_task.items())}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("dataset")
    ap.add_argument("--splits", default="train,test,plate-slide-side")
    ap.add_argument("--train-max-pairs", type=int, default=400)
    ap.add_argument("--checkpoint", default="frac_1")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    critic = load_run_critic(args.run, args.checkpoint)
    critic.eval()
    data = {s: InstructionDataset(args.dataset, s, check_videos=False) for s in args.splits.split(",")}
    train_tasks = sorted({e["task"] for e in data["train"].entries}) if "train" in data else []
    if not train_tasks:
        ap.error("--splits must include train: the 'other task' wording borrows a training task's goal")
    rng = random.Random(0)
    results, rows = {}, []
    for split, d in data.items():
        idx = pick_pairs(d.entries, args.train_max_pairs if split == "train" else None)
        tasks = sorted({d.entries[i]["task"] for i in idx})
        other = {t: get_task(rng.choice([u for u in train_tasks if u != t])).goal for t in tasks}
        wordings = {"as written": None, "neutral": {t: NEUTRAL for t in tasks}, "another training task's goal": other}
        results[split] = {name: summarise(judge(critic, d, idx, goals)) for name, goals in wordings.items()}
        base = results[split]["as written"]["both_orders"]
        for name, res in results[split].items():
            rows.append([split, name, res["pairs"], f"{res['both_orders']:.3f} (x{res['both_orders'] / base:.2f})"])
        print(split, {k: v["both_orders"] for k, v in results[split].items()}, flush=True)
    print_table(["split", "goal sentence", "pairs", "binary judgement, both orders"], rows)
    write_json("task_text", {"run": args.run, "dataset": args.dataset, "checkpoint": args.checkpoint,
                             "baseline": "as written", "neutral": NEUTRAL, "results": results})


if __name__ == "__main__":
    main()

"""Table 1 of the seed paper: the critic's judgement accuracy against ground truth, per dataset split.

Protocol (seed, "Performance of CriticGPT"): pairs whose ground truth is a tie
(verdict 0) are excluded, so every remaining pair has a right answer, 1 or 2.
The verdict is parsed from the generated reply by
:func:`rlaif.data.templates.parse_verdict`; a reply with no parsable verdict is
an *abstention*: it counts as wrong in the accuracy and is reported as its own
rate; a "0" (comparable) answer on a non-tie pair is wrong.

The paper also *prompts for a binary judgement*. Our critics were fine-tuned
with the dataset's instruction, which allows "0", so the binary verdict is
read off the model instead (``binary_verdict``): its reply up to the last
``Answer:`` (or the whole reply plus ``Answer:`` when it gave none) is fed back
and the more likely of the next tokens " 1" and " 2" is the verdict. Both
scores are reported.

Not in the paper: the binary verdict *read in both orders* (``both_orders``):
each pair is judged again with the two videos exchanged, and the verdict is
the sign of the difference of the two margins ``log p(2) - log p(1)``, so a
position bias that is the same in both orders cancels. The compact critics'
bias is large and changes with the seed (said "2" on 35% of the held-out
pairs at seed 0 and 65% at seed 1, against 50% true), which is why it is
reported beside the paper's protocol, never instead of it.

The *binary judgement prompt* (``direct``, :func:`judge_direct`): the pair's
question with :data:`~rlaif.data.templates.BINARY_INSTRUCTION`, which asks for
the verdict alone, and the more likely of " 1" / " 2" right after
``Answer:``, with no analysis before it; in one order and in both. A critic
fine-tuned with ``--binary-share`` learns that format beside the critiques.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import torch
from tqdm.auto import tqdm

from rlaif.critic.model import CriticGPT
from rlaif.data.dataset import InstructionDataset
from rlaif.data.templates import ANSWER_PREFIX, binary_prompt, parse_verdict

__all__ = ["TABLE1_COLUMNS", "SplitScore", "wilson_interval", "pick_pairs", "judge_split", "judge_swapped",
           "judge_direct", "missing_direct", "both_orders_verdict", "binary_prefix", "score", "per_task_scores",
           "table1_markdown",
           "write_table1"]

TABLE1_COLUMNS = {
    "train": "Train.",
    "test": "Test",
    "hard_test": "Hard Test",
    "plate-slide-side": "plate-slide-side",
    "button-press-topdown-wall": "button-press-topdown-wall",
    "button-press-hard": "button-press (hard)",
}
"""Dataset split -> the paper's column name, in the paper's order."""


@dataclass
class SplitScore:
    split: str
    pairs: int
    """Non-tie pairs judged."""
    correct: int
    abstained: int
    said_tie: int
    """Replies answering 0 (comparable) on a pair that has a right answer."""

    @property
    def accuracy(self) -> float:
        return self.correct / self.pairs if self.pairs else float("nan")

    @property
    def ci95(self) -> tuple[float, float]:
        """Wilson 95% interval of the accuracy."""
        return wilson_interval(self.correct, self.pairs)

    @property
    def abstention_rate(self) -> float:
        return self.abstained / self.pairs if self.pairs else float("nan")

    def to_dict(self) -> dict:
        return {**asdict(self), "accuracy": self.accuracy, "ci95": list(self.ci95),
                "abstention_rate": self.abstention_rate}


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a proportion ``k / n`` (``(nan, nan)`` for ``n = 0``)."""
    if n <= 0:
        return float("nan"), float("nan")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def pick_pairs(entries: Sequence[dict], max_pairs: int | None, seed: int = 0) -> list[int]:
    """Indices of the non-tie pairs to judge: all, or ``max_pairs`` drawn evenly across tasks (seeded).

    Splits are stored grouped by task, so a plain prefix would score only the first tasks.
    """
    import random

    by_task: dict[str, list[int]] = {}
    for i, e in enumerate(entries):
        if e["verdict"] != 0:
            by_task.setdefault(e["task"], []).append(i)
    if max_pairs is None:
        return [i for ids in by_task.values() for i in ids]
    rng = random.Random(seed)
    queues = [rng.sample(ids, len(ids)) for _, ids in sorted(by_task.items())]
    picked: list[int] = []
    while len(picked) < max_pairs and any(queues):
        for q in queues:  # round-robin over tasks
            if q and len(picked) < max_pairs:
                picked.append(q.pop())
    return sorted(picked)


def _reply_and_choice(critic: CriticGPT, prompts: list[str], frames: torch.Tensor, max_new_tokens: int):
    """The generated replies and the log-probabilities of " 1" / " 2" after each reply's analysis."""
    features = critic.encode_frames(frames)
    replies = critic.generate(prompts, features=features, max_new_tokens=max_new_tokens)
    logp = critic.choice_logits(prompts, [binary_prefix(r) for r in replies], [" 1", " 2"], features=features)
    return replies, logp.tolist()


def judge_split(critic: CriticGPT, dataset: InstructionDataset, *, max_pairs: int | None = None,
                batch_size: int = 16, max_new_tokens: int = 160, seed: int = 0, both_orders: bool = False,
                progress: bool = True) -> list[dict]:
    """Generate the critic's reply for the split's non-tie pairs (see :func:`pick_pairs`); with
    ``both_orders`` also for each pair shown the other way round (:func:`judge_swapped`)."""
    idx = pick_pairs(dataset.entries, max_pairs, seed)
    records = []
    for s in tqdm(range(0, len(idx), batch_size), desc=f"judge {dataset.split}", disable=not progress):
        chunk = idx[s:s + batch_size]
        items = [dataset[i] for i in chunk]
        replies, logp = _reply_and_choice(critic, [it["prompt"] for it in items],
                                          torch.stack([it["frames"] for it in items]), max_new_tokens)
        for i, it, reply, lp in zip(chunk, items, replies, logp):
            records.append({"index": i, "id": it["id"], "truth": int(it["verdict"]), "reply": reply,
                            "verdict": parse_verdict(reply), "binary_verdict": 1 if lp[0] >= lp[1] else 2,
                            "binary_logp": lp})
    if both_orders:
        judge_swapped(critic, dataset, records, batch_size=batch_size, max_new_tokens=max_new_tokens,
                      progress=progress)
    return records


def judge_swapped(critic: CriticGPT, dataset: InstructionDataset, records: list[dict], *, batch_size: int = 16,
                  max_new_tokens: int = 160, progress: bool = True) -> list[dict]:
    """Add ``record["swapped"]`` (reply, parsed verdict, binary log-probabilities) to every record that lacks
    it: the same pair and prompt with the two trajectories' videos exchanged. Its verdicts name trajectories
    in the swapped order; :func:`both_orders_verdict` maps them back."""
    todo = [r for r in records if "swapped" not in r]
    for s in tqdm(range(0, len(todo), batch_size), desc=f"judge {dataset.split} (swapped)", disable=not progress):
        chunk = todo[s:s + batch_size]
        items = [dataset[r["index"]] for r in chunk]
        replies, logp = _reply_and_choice(critic, [it["prompt"] for it in items],
                                          torch.stack([it["frames"] for it in items]).flip(1), max_new_tokens)
        for r, reply, lp in zip(chunk, replies, logp):
            r["swapped"] = {"reply": reply, "verdict": parse_verdict(reply), "binary_logp": lp}
    return records


def missing_direct(records: Sequence[dict]) -> list[tuple[dict, bool]]:
    """``(record, swapped?)`` for every judged order of every record that has no ``direct_logp`` yet."""
    return [(r, flip) for r in records for flip in (False, True)
            if (r.get("swapped") if flip else r) is not None and "direct_logp" not in (r["swapped"] if flip else r)]


def judge_direct(critic: CriticGPT, dataset: InstructionDataset, records: list[dict], *, batch_size: int = 16,
                 progress: bool = True) -> list[dict]:
    """Add ``record["direct_logp"]`` (and ``record["swapped"]["direct_logp"]`` where the swapped order was
    judged) to every record that lacks it: the log-probabilities of " 1" / " 2" right after the *binary
    judgement* prompt (the pair's question with :data:`~rlaif.data.templates.BINARY_INSTRUCTION`, then
    ``Answer:``), i.e. the verdict with no analysis before it. One forward pass per pair and order, nothing
    generated. Meaningful for a critic trained on that format too (``rlaif finetune --binary-share``); for
    one that never saw it this reads near chance."""
    todo = missing_direct(records)
    for s in tqdm(range(0, len(todo), batch_size), desc=f"judge {dataset.split} (binary prompt)",
                  disable=not progress):
        chunk = todo[s:s + batch_size]
        entries = [dataset.entries[r["index"]] for r, _ in chunk]
        prompts = [binary_prompt(e["question"], e["video_first"]) for e in entries]
        frames = torch.stack([dataset[r["index"]]["frames"].flip(0) if flip else dataset[r["index"]]["frames"]
                              for r, flip in chunk])
        lp = critic.choice_logits(prompts, [ANSWER_PREFIX] * len(chunk), [" 1", " 2"], frames=frames).tolist()
        for (r, flip), row in zip(chunk, lp):
            (r["swapped"] if flip else r)["direct_logp"] = row
    return records


def both_orders_verdict(record: dict, key: str = "binary_logp") -> int:
    """The binary verdict read in both orders: trajectory 2 when the margin ``log p(2) - log p(1)`` shown as
    given exceeds the margin shown swapped (where the same trajectory is "1"), so a constant position bias
    cancels; else 1 (the single-order rule's tie-break). ``key``: ``binary_logp`` (after the critic's own
    analysis) or ``direct_logp`` (after the binary judgement prompt, :func:`judge_direct`)."""
    lp, sw = record[key], record["swapped"][key]
    return 2 if (lp[1] - lp[0]) - (sw[1] - sw[0]) > 0 else 1


def binary_prefix(reply: str) -> str:
    """The reply up to and including its last ``Answer:``; or the reply followed by ``Answer:``."""
    at = reply.rfind(ANSWER_PREFIX)
    return reply[:at + len(ANSWER_PREFIX)] if at >= 0 else reply.rstrip() + "\n" + ANSWER_PREFIX


def score(split: str, records: Sequence[dict], *, binary: bool = False, both_orders: bool = False,
          direct: bool = False) -> SplitScore:
    """Free-generation score, or (``binary``) the forced binary verdict's (no abstentions, no ties), or
    (``both_orders``) the binary verdict read in both orders (:func:`both_orders_verdict`); ``direct``: the
    binary verdict after the binary judgement prompt instead of after the analysis (:func:`judge_direct`),
    in one order or (with ``both_orders``) in both."""
    key = "direct_logp" if direct else "binary_logp"
    if both_orders:
        return SplitScore(split=split, pairs=len(records), abstained=0, said_tie=0,
                          correct=sum(both_orders_verdict(r, key) == r["truth"] for r in records))
    if direct:
        said = [(1 if r[key][0] >= r[key][1] else 2) for r in records]
        return SplitScore(split=split, pairs=len(records), abstained=0, said_tie=0,
                          correct=sum(v == r["truth"] for v, r in zip(said, records)))
    if binary:
        return SplitScore(split=split, pairs=len(records), abstained=0, said_tie=0,
                          correct=sum(r["binary_verdict"] == r["truth"] for r in records))
    return SplitScore(
        split=split, pairs=len(records),
        correct=sum(r["verdict"] == r["truth"] for r in records),
        abstained=sum(r["verdict"] is None for r in records),
        said_tie=sum(r["verdict"] == 0 for r in records),
    )



def per_task_scores(datasets: dict, records: dict) -> dict:
    """Accuracy per task (binary verdict and free generation) in every split with several tasks: ``{split:
    {task: {"binary": ..., "generation": ...}}}`` from ``records`` (per split, :func:`judge_split`'s), so a
    column's mean is not read as each task's."""
    out = {}
    for split, recs in records.items():
        entries = datasets[split].entries
        tasks = sorted({entries[r["index"]]["task"] for r in recs})
        if len(tasks) < 2:
            continue
        out[split] = {}
        for task in tasks:
            sub = [r for r in recs if entries[r["index"]]["task"] == task]
            out[split][task] = {"binary": score(f"{split}:{task}", sub, binary=True).to_dict(),
                                "generation": score(f"{split}:{task}", sub).to_dict()}
            if all("swapped" in r for r in sub):
                out[split][task]["both_orders"] = score(f"{split}:{task}", sub, both_orders=True).to_dict()
            if all("direct_logp" in r for r in sub):
                out[split][task]["direct"] = score(f"{split}:{task}", sub, direct=True).to_dict()
                if all("direct_logp" in r.get("swapped", {}) for r in sub):
                    out[split][task]["direct_both_orders"] = score(f"{split}:{task}", sub, direct=True,
                                                                   both_orders=True).to_dict()
    return out

def table1_markdown(rows: dict[str, dict[str, SplitScore]], columns: dict[str, str] = TABLE1_COLUMNS) -> str:
    """The paper's layout: one row per model, one column per split; accuracy (abstention rate in brackets)."""
    cols = [c for c in columns if any(c in r for r in rows.values())]
    lines = ["| Model \\ Dataset | " + " | ".join(columns[c] for c in cols) + " |",
             "|---|" + "---:|" * len(cols)]
    for name, scores in rows.items():
        cells = []
        for c in cols:
            s = scores.get(c)
            if s is None:
                cells.append("")
                continue
            lo, hi = s.ci95
            cells.append(f"{s.accuracy:.3f} [{lo:.2f}, {hi:.2f}]"
                         + (f" ({s.abstention_rate:.0%} abst.)" if s.abstained else ""))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    n = {c: max((r[c].pairs for r in rows.values() if c in r), default=0) for c in cols}
    lines.append("")
    lines.append("Pairs per column (ties excluded): " + ", ".join(f"{columns[c]} {n[c]}" for c in cols)
                 + ". Brackets: Wilson 95% intervals.")
    return "\n".join(lines)


def write_table1(out: str | Path, rows: dict[str, dict[str, SplitScore]], name: str = "table1") -> dict[str, Path]:
    """``NAME.md``, ``NAME.csv`` (one line per model x split) and ``NAME.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / f"{name}.md", "csv": out / f"{name}.csv", "json": out / f"{name}.json"}
    paths["md"].write_text(table1_markdown(rows) + "\n")
    with paths["csv"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "split", "column", "pairs", "correct", "accuracy", "abstained", "abstention_rate",
                    "said_tie"])
        for name, scores in rows.items():
            for split, s in scores.items():
                w.writerow([name, split, TABLE1_COLUMNS.get(split, split), s.pairs, s.correct, f"{s.accuracy:.4f}",
                            s.abstained, f"{s.abstention_rate:.4f}", s.said_tie])
    paths["json"].write_text(json.dumps({n: {k: v.to_dict() for k, v in r.items()} for n, r in rows.items()},
                                        indent=2))
    return paths

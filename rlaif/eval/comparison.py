"""The reward comparison's files: per-run rows -> the table (mean ± s.e. over seeds), ``results.{json,csv,md}``."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Sequence

from rlaif.eval.curves import mean_and_stderr
from rlaif.utils.io import atomic_write_text

__all__ = ["comparison_table", "feedback_summary", "late_success", "write_comparison"]


def late_success(curve: Sequence[Sequence[float]]) -> float:
    """Mean success rate over the evaluations in the last third of a run's frames (``curve``: ``(frame,
    success)`` pairs): less noisy than the final evaluation alone (5 episodes each in the cpu comparison)."""
    last = max(f for f, _ in curve)
    late = [s for f, s in curve if f >= last * 2 / 3]
    return sum(late) / len(late)


def comparison_table(runs: Sequence[dict]) -> list[dict]:
    """One row per (task, label) of ``runs`` (each with ``task``, ``label``, ``final_success``,
    ``final_env_return`` and, optionally, ``curve``), in first-seen order: seeds, means and standard errors, and
    :func:`late_success` where the runs have curves."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["task"], r["label"]), []).append(r)
    table = []
    for (task, label), rows in groups.items():
        finals = [r["final_success"] for r in rows]
        m, se = mean_and_stderr(finals)
        rm, rse = mean_and_stderr([r["final_env_return"] for r in rows])
        entry = {"task": task, "reward": label, "seeds": len(rows), "final_success_mean": m,
                 "final_success_stderr": se, "final_env_return_mean": rm, "final_env_return_stderr": rse,
                 "final_success_per_seed": finals}
        if all(r.get("curve") for r in rows):
            entry["late_success_mean"], entry["late_success_stderr"] = mean_and_stderr(
                [late_success(r["curve"]) for r in rows])
        if any(r.get("feedback") for r in rows):
            entry.update(feedback_summary([r.get("feedback") or [] for r in rows]))
        table.append(entry)
    return table


def feedback_summary(per_seed_rounds: Sequence[Sequence[dict]]) -> dict:
    """An online row's feedback over its seeds (each a list of ``rounds.jsonl`` records): labels per run; the
    teacher's agreement with the ground truth pooled over every pair the truth decided (and that count); the
    reward model's held-out agreement after each run's last round (mean over seeds, and its pairs)."""
    decided = sum(int(r.get("teacher_decided") or 0) for rounds in per_seed_rounds for r in rounds)
    agreed = sum((r.get("teacher_agreement") or 0.0) * int(r.get("teacher_decided") or 0)
                 for rounds in per_seed_rounds for r in rounds)
    last = [rounds[-1] for rounds in per_seed_rounds if rounds]
    heldout = [r["heldout_agreement"] for r in last if r.get("heldout_agreement") is not None
               and not math.isnan(r["heldout_agreement"])]  # NaN: no decided held-out pair
    return {"labels_per_run": sum(r["labels_total"] for r in last) / len(last) if last else 0,
            "teacher_agreement": agreed / decided if decided else None, "teacher_decided": decided,
            "reward_heldout_agreement": sum(heldout) / len(heldout) if heldout else None,
            "reward_heldout_pairs": sum(int(r.get("heldout_decided") or 0) for r in last)}


def write_comparison(out: str | Path, payload: dict, caption: str) -> str:
    """Write ``results.json`` (``payload``), ``results.csv`` and ``results.md`` (``caption`` then the table) of
    ``payload["results"]``; returns the markdown."""
    out = Path(out)
    table = payload["results"]
    atomic_write_text(out / "results.json", json.dumps(payload, indent=2))
    fields = list(dict.fromkeys(k for row in table for k in row if k != "final_success_per_seed"))
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for row in table:
            writer.writerow({k: row.get(k, "") for k in fields})
    lines = [caption, "", "| task | reward | seeds | final success | success, last third of the run | "
             "final env return |", "|---|---|---:|---|---|---|"]
    for row in table:
        late = (f"{row['late_success_mean']:.2f} ± {row['late_success_stderr']:.2f}"
                if "late_success_mean" in row else "–")
        lines.append(f"| {row['task']} | {row['reward']} | {row['seeds']} | {row['final_success_mean']:.2f} ± "
                     f"{row['final_success_stderr']:.2f} | {late} | {row['final_env_return_mean']:.1f} ± "
                     f"{row['final_env_return_stderr']:.1f} |")
    online = [row for row in table if "teacher_decided" in row]
    if online:
        def num(v, fmt=".2f"):
            return "–" if v is None else format(v, fmt)

        lines += ["", "Online feedback (the teacher's labels pooled over every round and seed; the reward model "
                  "after each run's last round, on fresh replay pairs):", "",
                  "| task | reward | labels per run | teacher agrees with the truth (decided pairs) | "
                  "reward model's held-out agreement (pairs) |", "|---|---|---:|---|---|"]
        for row in online:
            lines.append(f"| {row['task']} | {row['reward']} | {row['labels_per_run']:.0f} | "
                         f"{num(row['teacher_agreement'])} ({row['teacher_decided']}) | "
                         f"{num(row['reward_heldout_agreement'])} ({row['reward_heldout_pairs']}) |")
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "results.md", text)
    return text

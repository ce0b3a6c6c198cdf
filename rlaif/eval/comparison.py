"""The reward comparison's files: per-run rows -> the table (mean ± s.e. over seeds, bootstrap 95% intervals,
each row against the dense reward, sparse and LIV paired by seed), ``results.{json,csv,md}``."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from rlaif.eval.curves import mean_and_stderr
from rlaif.utils.io import atomic_write_text

__all__ = ["comparison_rows", "comparison_table", "feedback_summary", "late_success", "last_evals_success",
           "paired_bootstrap", "write_comparison"]

BASELINES = {"env": "ratio", "sparse": "diff", "liv": "diff"}
"""The rows every other row is compared with, paired by seed: the dense reward as a ratio (the success it
reaches as a share of the dense reward's), sparse and LIV as a difference."""


def late_success(curve: Sequence[Sequence[float]]) -> float:
    """Mean success rate over the evaluations in the last third of a run's frames (``curve``: ``(frame,
    success)`` pairs): less noisy than the final evaluation alone (5 episodes each in the cpu comparison)."""
    last = max(f for f, _ in curve)
    late = [s for f, s in curve if f >= last * 2 / 3]
    return sum(late) / len(late)


def last_evals_success(curve: Sequence[Sequence[float]], k: int = 5) -> float:
    """Mean success rate of a run's last ``k`` evaluations (``curve``: ``(frame, success)`` pairs)."""
    return float(np.mean([s for _, s in curve[-k:]]))


def paired_bootstrap(a: dict, b: dict | None = None, *, stat: str = "mean", n: int = 10_000,
                     seed: int = 0) -> dict | None:
    """A statistic of per-seed values and its 95% percentile-bootstrap interval, resampling seeds.

    ``a`` (and ``b``) map seed -> value. ``stat``: ``mean`` (of ``a``), ``diff`` (mean ``a`` - mean ``b``) or
    ``ratio`` (mean ``a`` / mean ``b``), both over the seeds ``a`` and ``b`` share, resampled together (paired).
    Returns ``{"value", "lo", "hi", "seeds"}``, or None when no seed is shared (or a ratio's baseline is 0)."""
    seeds = sorted(a) if b is None else sorted(set(a) & set(b))
    if not seeds:
        return None
    x = np.array([a[s] for s in seeds], dtype=float)
    y = np.array([b[s] for s in seeds], dtype=float) if b is not None else None

    def value(idx):
        if stat == "mean":
            return x[idx].mean(-1)
        if stat == "diff":
            return x[idx].mean(-1) - y[idx].mean(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            return x[idx].mean(-1) / y[idx].mean(-1)

    if stat not in ("mean", "diff", "ratio"):
        raise ValueError(f"stat must be mean, diff or ratio, got {stat!r}")
    if stat == "ratio" and y.mean() == 0:
        return None
    point = float(value(np.arange(len(seeds))))
    draws = value(np.random.default_rng(seed).integers(0, len(seeds), (n, len(seeds))))
    draws = draws[np.isfinite(draws)]
    lo, hi = (float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))) if draws.size else (point, point)
    return {"value": point, "lo": lo, "hi": hi, "seeds": len(seeds)}


def comparison_table(runs: Sequence[dict]) -> list[dict]:
    """One row per (task, label) of ``runs`` (each with ``task``, ``label``, ``final_success``,
    ``final_env_return`` and, optionally, ``seed``, ``reward`` (the canonical name), ``curve`` and ``seconds``), in
    first-seen order: seeds, means and standard errors, the final success's bootstrap 95% interval
    (``final_success_ci95``), :func:`late_success` and :func:`last_evals_success` where the runs have curves, and,
    where the task has the :data:`BASELINES` rows and the runs have seeds, the paired comparisons
    ``vs_env`` (ratio), ``vs_sparse`` and ``vs_liv`` (differences) of :func:`paired_bootstrap`, and the cost of a
    run against the dense reward's (``cost_vs_env``, from ``seconds["total"]``)."""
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
        if all("seed" in r for r in rows):
            ci = paired_bootstrap({r["seed"]: r["final_success"] for r in rows})
            entry["final_success_ci95"] = [ci["lo"], ci["hi"]]
        if all(r.get("curve") for r in rows):
            entry["late_success_mean"], entry["late_success_stderr"] = mean_and_stderr(
                [late_success(r["curve"]) for r in rows])
            entry["last5_success_mean"] = float(np.mean([last_evals_success(r["curve"]) for r in rows]))
        if all((r.get("seconds") or {}).get("total") for r in rows):
            entry["seconds_mean"] = float(np.mean([r["seconds"]["total"] for r in rows]))
        if any(r.get("feedback") for r in rows):
            entry.update(feedback_summary([r.get("feedback") or [] for r in rows]))
        table.append(entry)
    by_name = {(e["task"], _name(groups[(e["task"], e["reward"])][0])): e for e in table}
    for e in table:
        rows = groups[(e["task"], e["reward"])]
        if not all("seed" in r for r in rows):
            continue
        mine = {r["seed"]: r["final_success"] for r in rows}
        for base, stat in BASELINES.items():
            other = by_name.get((e["task"], base))
            if other is None or other is e:
                continue
            theirs = {r["seed"]: r["final_success"] for r in groups[(e["task"], other["reward"])] if "seed" in r}
            e[f"vs_{base}"] = paired_bootstrap(mine, theirs, stat=stat)
        env = by_name.get((e["task"], "env"))
        if env is not None and "seconds_mean" in e and "seconds_mean" in env:
            e["cost_vs_env"] = e["seconds_mean"] / env["seconds_mean"]
    return table


def _name(run: dict) -> str:
    """A run's canonical reward name (``reward``), else its label."""
    return run.get("reward", run["label"])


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


def comparison_rows(table: Sequence[dict]) -> tuple[list[str], list[list[str]]]:
    """The header and formatted cells of :func:`comparison_table`'s rows, as ``results.md`` and the report show
    them: the final success with its bootstrap 95% interval, the mean of the last 5 evaluations, the paired
    comparisons with the dense, sparse and LIV rows, the env return and the cost of a run."""
    def interval(c, fmt="{:.2f}"):
        return "–" if not c else f"{fmt.format(c['value'])} [{fmt.format(c['lo'])}, {fmt.format(c['hi'])}]"

    header = ["task", "reward", "seeds", "final success [95% CI]", "last 5 evaluations", "x dense [95% CI]",
              "- sparse [95% CI]", "- LIV [95% CI]", "final env return", "s per run (x dense)"]
    rows = []
    for row in table:
        ci = row.get("final_success_ci95")
        final = (f"{row['final_success_mean']:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else
                 f"{row['final_success_mean']:.2f} ± {row['final_success_stderr']:.2f}")
        last5 = f"{row['last5_success_mean']:.2f}" if "last5_success_mean" in row else "–"
        cost = "–" if "seconds_mean" not in row else (
            f"{row['seconds_mean']:.0f}" + (f" ({row['cost_vs_env']:.2f})" if "cost_vs_env" in row else ""))
        rows.append([row["task"], row["reward"], str(row["seeds"]), final, last5, interval(row.get("vs_env")),
                     interval(row.get("vs_sparse")), interval(row.get("vs_liv")),
                     f"{row['final_env_return_mean']:.1f} ± {row['final_env_return_stderr']:.1f}", cost])
    return header, rows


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
    header, rows = comparison_rows(table)
    lines = [caption, "", "| " + " | ".join(header) + " |", "|---|---|---:|" + "---|" * (len(header) - 3)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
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

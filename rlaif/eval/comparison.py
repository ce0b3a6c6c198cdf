"""The reward comparison's files: per-run rows -> the table (mean ± s.e. over seeds), ``results.{json,csv,md}``."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Sequence

from rlaif.eval.curves import mean_and_stderr
from rlaif.utils.io import atomic_write_text

__all__ = ["comparison_table", "write_comparison"]


def comparison_table(runs: Sequence[dict]) -> list[dict]:
    """One row per (task, label) of ``runs`` (each with ``task``, ``label``, ``final_success``,
    ``final_env_return``), in first-seen order: seeds, means and standard errors."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["task"], r["label"]), []).append(r)
    table = []
    for (task, label), rows in groups.items():
        finals = [r["final_success"] for r in rows]
        m, se = mean_and_stderr(finals)
        rm, rse = mean_and_stderr([r["final_env_return"] for r in rows])
        table.append({"task": task, "reward": label, "seeds": len(rows), "final_success_mean": m,
                      "final_success_stderr": se, "final_env_return_mean": rm, "final_env_return_stderr": rse,
                      "final_success_per_seed": finals})
    return table


def write_comparison(out: str | Path, payload: dict, caption: str) -> str:
    """Write ``results.json`` (``payload``), ``results.csv`` and ``results.md`` (``caption`` then the table) of
    ``payload["results"]``; returns the markdown."""
    out = Path(out)
    table = payload["results"]
    atomic_write_text(out / "results.json", json.dumps(payload, indent=2))
    fields = [k for k in table[0] if k != "final_success_per_seed"]
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for row in table:
            writer.writerow({k: row[k] for k in fields})
    lines = [caption, "", "| task | reward | seeds | final success | final env return |", "|---|---|---:|---|---|"]
    for row in table:
        lines.append(f"| {row['task']} | {row['reward']} | {row['seeds']} | {row['final_success_mean']:.2f} ± "
                     f"{row['final_success_stderr']:.2f} | {row['final_env_return_mean']:.1f} ± "
                     f"{row['final_env_return_stderr']:.1f} |")
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "results.md", text)
    return text

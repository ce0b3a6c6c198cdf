"""Shared helpers for the benchmarks: timing, a printed table, a JSON record."""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Callable, Sequence

import torch

RESULTS = Path(os.environ.get("RLAIF_BENCH_RESULTS") or Path(__file__).resolve().parent / "results")
"""Where :func:`write_json` writes (``RLAIF_BENCH_RESULTS`` overrides it: a driver of many runs keeps their files
in its work directory and commits one summary)."""


def best_rate(fn: Callable[[], int], repeats: int) -> float:
    """Items per second of ``fn`` (which returns how many items it processed), best of ``repeats``."""
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        n = fn()
        best = max(best, n / (time.perf_counter() - start))
    return best


def print_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    cells = [[str(h) for h in headers]] + [[f"{c:.2f}" if isinstance(c, float) else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    for j, r in enumerate(cells):
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
        if j == 0:
            print("  ".join("-" * w for w in widths))


def write_json(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__},
        **payload,
    }
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2))
    print(f"wrote {path}")
    return path


PROBE_DECAY = 1e-3
"""The linear probe's default weight decay (``rlaif.critic.diagnostics.feature_probe``'s)."""


def probe_decay_arg(value: str) -> float | str:
    """``--probe-decay``'s argparse type: a weight decay >= 0, or ``"inner"`` (chosen on groups of the probe's own
    training tasks, ``rlaif.critic.diagnostics.select_probe_decay``)."""
    if value == "inner":
        return value
    try:
        decay = float(value)
    except ValueError:
        decay = -1.0
    if decay < 0:
        raise argparse.ArgumentTypeError(f"{value!r}: a weight decay >= 0, or 'inner'")
    return decay

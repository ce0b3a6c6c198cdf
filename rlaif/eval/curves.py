"""Success-rate curves over seeds (the seed paper's Figure 3) and evaluation frame strips (Figure 4)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

__all__ = ["mean_and_stderr", "aggregate_curves", "plot_success_curves", "plot_frames_strip", "plot_feedback_rounds"]

Curve = Sequence[tuple[float, float]]
"""``(frame, success_rate)`` points of one run."""


def mean_and_stderr(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (sample std with ``ddof=1`` over ``sqrt(n)``; 0 for one value)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("mean_and_stderr needs at least one value")
    se = float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0
    return float(x.mean()), se


def aggregate_curves(curves: Sequence[Curve]) -> dict[str, np.ndarray]:
    """Mean ± s.e. over seeds at the frames every seed evaluated at.

    Returns ``{"frame": [F], "mean": [F], "stderr": [F], "n": seeds}``.
    """
    if not curves:
        raise ValueError("aggregate_curves needs at least one curve")
    common = sorted(set.intersection(*(set(float(f) for f, _ in c) for c in curves)))
    if not common:
        raise ValueError("the runs share no evaluation frame; evaluate them on the same schedule")
    table = np.array([[dict((float(f), v) for f, v in c)[f] for f in common] for c in curves])  # (S, F)
    stats = [mean_and_stderr(table[:, j]) for j in range(len(common))]
    return {"frame": np.array(common), "mean": np.array([m for m, _ in stats]),
            "stderr": np.array([s for _, s in stats]), "n": len(curves)}


def plot_success_curves(data: Mapping[str, Mapping[str, Sequence[Curve]]], path: str | Path, *,
                        title: str | None = None) -> Path:
    """One panel per task, one line per reward type: mean success rate with a ± s.e. band over seeds.

    Args:
        data: ``{task: {reward_label: [curve_of_seed_0, curve_of_seed_1, ...]}}``.
        path: the PNG written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(data)
    if not tasks:
        raise ValueError("plot_success_curves: no tasks")
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for label, curves in data[task].items():
            agg = aggregate_curves(curves)
            line, = ax.plot(agg["frame"], agg["mean"], label=f"{label} (n={agg['n']})")
            ax.fill_between(agg["frame"], agg["mean"] - agg["stderr"], agg["mean"] + agg["stderr"],
                            color=line.get_color(), alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("frames")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate")
    axes[0][-1].legend(fontsize=7, loc="best")
    return _save(fig, path, title, dpi=120)


def plot_frames_strip(strips: Mapping[str, np.ndarray], path: str | Path, *,
                      captions: Sequence[str] = ("initial", "intermediate", "final"), title: str | None = None) -> Path:
    """One row per reward type of an evaluation episode's frames (initial / intermediate / final).

    Args:
        strips: ``{reward_label: frames}``, frames uint8 ``[K, 3, H, W]`` or ``[K, H, W, 3]``.
        path: the PNG written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not strips:
        raise ValueError("plot_frames_strip: no strips")
    k = max(f.shape[0] for f in strips.values())
    fig, axes = plt.subplots(len(strips), k, figsize=(2.0 * k, 2.1 * len(strips)), squeeze=False)
    for r, (label, frames) in enumerate(strips.items()):
        frames = np.asarray(frames)
        if frames.ndim != 4:
            raise ValueError(f"strip {label!r}: frames must be [K, 3, H, W] or [K, H, W, 3], got {frames.shape}")
        if frames.shape[1] == 3 and frames.shape[-1] != 3:
            frames = frames.transpose(0, 2, 3, 1)
        for c in range(k):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c < frames.shape[0]:
                ax.imshow(frames[c])
            if r == 0 and c < len(captions):
                ax.set_title(captions[c], fontsize=9)
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
    return _save(fig, path, title, dpi=110)


def plot_feedback_rounds(runs: Sequence[Mapping], path: str | Path, *, title: str | None = None) -> Path:
    """Online feedback per round, one line per run (``{task, reward, seed, feedback: [rounds]}``): the
    teacher's agreement with the ground truth where both decide, and the reward model's agreement on fresh
    held-out replay pairs, against the labels used so far."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for run in runs:
        rounds = run.get("feedback") or []
        x = [r["labels_total"] for r in rounds]
        label = f"{run['task']} {run['reward']} s{run['seed']}"
        for ax, key in zip(axes, ("teacher_agreement_where_both_decide", "heldout_agreement")):
            y = [float("nan") if r.get(key) is None else r[key] for r in rounds]
            ax.plot(x, y, marker="o", ms=3, label=label)
    for ax, name in zip(axes, ("teacher labels vs ground truth (both decided)",
                               "reward model vs ground truth (held-out replay pairs)")):
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("labels used")
        ax.axhline(0.5, color="grey", lw=0.8, ls="--")
        ax.set_ylim(0, 1)
    axes[0].set_ylabel("agreement")
    axes[1].legend(fontsize=7)
    return _save(fig, path, title, dpi=110)


def _save(fig, path: str | Path, title: str | None, *, dpi: int) -> Path:
    import matplotlib.pyplot as plt

    if title:
        fig.suptitle(title, wrap=True)  # wrapped to the figure's width, not cut at its edges
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path

"""Reward quality on held-out episodes (the seed paper's Figure 5), for any per-frame reward.

For each reward type, on episodes of graded quality:

* the normalised episode return (min-max over the episodes, per reward type);
* how well the return separates successful from failed episodes: the ROC AUC
  (Mann-Whitney: the chance that a random success out-scores a random failure);
* pairwise agreement with the ground-truth rule on segment pairs (decided
  pairs only), using the reward's segment sums as the preference.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase

from rlaif.reward.labeller import CriticLabeller, OracleBackend

__all__ = ["auc", "reward_quality", "plot_reward_quality", "write_reward_quality"]

RewardFn = Callable[[TensorDictBase], torch.Tensor]
"""Maps a frames TensorDict ``[..., T]`` (as from :func:`frames_with_info`) to rewards ``[..., T]``."""


def auc(scores: Sequence[float], positive: Sequence[bool]) -> float:
    """ROC AUC of ``scores`` for the ``positive`` class (ties count one half); NaN if a class is empty."""
    pos = [s for s, p in zip(scores, positive) if p]
    neg = [s for s, p in zip(scores, positive) if not p]
    if not pos or not neg:
        return float("nan")
    wins = sum((p > n) + 0.5 * (p == n) for p in pos for n in neg)
    return float(wins / (len(pos) * len(neg)))


def reward_quality(episodes: Sequence[TensorDictBase], successes: Sequence[bool], rewards: Mapping[str, RewardFn],
                   pairs: TensorDictBase) -> dict:
    """Returns, AUC and pairwise agreement per reward type (see the module docstring)."""
    truth = CriticLabeller(OracleBackend())(pairs.clone())["preference"]
    decided = truth != 0.5
    out = {}
    for name, fn in rewards.items():
        with torch.no_grad():
            returns = [float(fn(ep).sum()) for ep in episodes]
            r0 = fn(pairs["segment_0"]).sum(-1)
            r1 = fn(pairs["segment_1"]).sum(-1)
        lo, hi = min(returns), max(returns)
        norm = [(r - lo) / (hi - lo) if hi > lo else 0.5 for r in returns]
        agree = ((r1 > r0).float() == truth)[decided].float().mean() if bool(decided.any()) else torch.tensor(float("nan"))
        out[name] = {"normalized_returns": norm, "success": [bool(s) for s in successes],
                     "auc_success": auc(returns, successes), "pairwise_agreement": float(agree)}
    return out


def plot_reward_quality(result: dict, path: str | Path, title: str = "") -> Path:
    """Figure 5 style: normalised returns per reward type, successes and failures side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result)
    fig, ax = plt.subplots(figsize=(1.8 * len(names) + 1.5, 3.2))
    gen = torch.Generator().manual_seed(0)
    for i, name in enumerate(names):
        r = result[name]
        for success, colour, shift in ((True, "tab:green", 0.15), (False, "tab:red", -0.15)):
            ys = [y for y, s in zip(r["normalized_returns"], r["success"]) if s == success]
            xs = (i + shift + 0.08 * (torch.rand(len(ys), generator=gen) - 0.5)).tolist()
            ax.scatter(xs, ys, s=12, c=colour, alpha=0.7, label=("success" if success else "failure") if i == 0 else None)
        ax.text(i, 1.06, f"AUC {r['auc_success']:.2f}", ha="center", fontsize=8)
    ax.set_xticks(range(len(names)), names, fontsize=8)
    ax.set_ylim(-0.05, 1.15)
    ax.set_ylabel("normalised episode return")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def write_reward_quality(result: dict, out_dir: str | Path, title: str = "") -> None:
    out_dir = Path(out_dir)
    summary = {k: {"auc_success": v["auc_success"], "pairwise_agreement": v["pairwise_agreement"]} for k, v in result.items()}
    (out_dir / "reward_quality.json").write_text(json.dumps({"summary": summary, "per_episode": result}, indent=2))
    plot_reward_quality(result, out_dir / "reward_quality.png", title)

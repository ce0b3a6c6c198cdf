"""Summarise the design runs of ``benchmarks/online_design.sh``: per design and task, the final success (its
last evaluation's episodes), the mean of the last 5 evaluations, their mean over seeds with a bootstrap 95%
interval, the cost of a run beside the dense-reward design of the same task (``env``), where its time went, and
the online rounds' fit and reward scale; with ``--correlation``, how the final learnt reward of each online run
ranks (Spearman) and scales (Pearson) against the dense reward over the run's replay, in its first and last thirds.

    python benchmarks/online_design_summary.py runs/online_design [--json benchmarks/results/online_design.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def bootstrap_ci(values, *, n: int = 10_000, seed: int = 0) -> list[float]:
    """A 95% percentile-bootstrap interval of the mean of ``values`` (resampling seeds)."""
    v = np.asarray(values, dtype=float)
    if len(v) < 2:
        return [float(v.mean()), float(v.mean())] if len(v) else [float("nan")] * 2
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), (n, len(v)))].mean(1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


REPLAY_STREAM = Path("checkpoint") / "latest" / "replay" / "stream_0.safetensors"
"""Where a run keeps its replay rows, relative to the run."""


def learnt_on_replay(run: Path):
    """An online ``run``'s final reward model over its checkpointed replay rows (the episodes' first rows left
    out): ``(rows, learnt)``, the rows as a TensorDict and the model's reward on each; None without them."""
    import torch
    from safetensors.torch import load_file
    from tensordict import TensorDict

    from rlaif.reward import load_reward_model

    stream = run / REPLAY_STREAM
    if not (run / "reward_model" / "model.json").exists() or not stream.exists():
        return None
    flat = load_file(str(stream))
    rows = TensorDict(batch_size=[next(iter(flat.values())).shape[0]])
    for k, v in flat.items():
        rows.set(tuple(k.split("/")), v)
    rows = rows[~rows["first"].squeeze(-1)]
    model = load_reward_model(run / "reward_model")
    with torch.no_grad():
        learnt = model.predict(model.input_of(rows)).squeeze(-1).double()
    return rows, learnt


def reward_correlation(run: Path) -> dict | None:
    """The final reward model of an online ``run`` against the dense reward over its checkpointed replay rows:
    Spearman and Pearson correlations over all rows and over the first and last thirds (by write order)."""
    import torch

    loaded = learnt_on_replay(run)
    if loaded is None:
        return None
    rows, learnt = loaded
    dense = rows["env_reward"].squeeze(-1).double()

    def corr(a, b):
        return float(torch.corrcoef(torch.stack([a, b]))[0, 1])

    def rank(x):
        return x.argsort().argsort().double()

    n, out = len(dense), {}
    for name, part in (("all", slice(0, n)), ("first_third", slice(0, n // 3)), ("last_third", slice(2 * n // 3, n))):
        out[name] = {"spearman": corr(rank(learnt[part]), rank(dense[part])), "pearson": corr(learnt[part], dense[part]),
                     "dense_mean": float(dense[part].mean())}
    return out


def entropy_by_third(run: Path) -> dict | None:
    """SAC's policy entropy (mean over each third of the run's logged updates) and its temperature at the end, from
    the run's CSV logger (``logs/train_policy/scalars/train``); None without them."""
    scalars = run / "logs" / "train_policy" / "scalars" / "train"
    if not (scalars / "entropy.csv").exists() or not (scalars / "alpha.csv").exists():
        return None

    def values(name: str) -> np.ndarray:
        return np.loadtxt(scalars / f"{name}.csv", delimiter=",", ndmin=2)[:, 1]

    entropy = values("entropy")
    thirds = np.array_split(entropy, 3)
    return {"entropy_thirds": [float(t.mean()) for t in thirds], "alpha_last": float(values("alpha")[-1])}


def read_run(path: Path, correlation: bool = False) -> dict:
    m = json.loads((path / "metrics.json").read_text())
    evals = m["evals"]
    row = {"seed": m["seed"], "frames": m["frames"], "final_success": evals[-1]["success_rate"],
           "eval_episodes": evals[-1].get("episodes"), "last5_success": float(np.mean([e["success_rate"]
                                                                                       for e in evals[-5:]])),
           "final_env_return": evals[-1]["env_return"], "seconds": m.get("seconds", {}),
           "temperature": entropy_by_third(path)}
    rounds = (m.get("feedback") or {}).get("rounds") or []
    if rounds:
        last = rounds[-1]
        row["feedback"] = {"labels": last["labels_total"], "rounds": len(rounds),
                           "fit_accuracy_last": last["fit_accuracy"], "fit_epochs_mean": float(np.mean(
                               [r["fit_epochs"] for r in rounds])), "heldout_agreement_last": last["heldout_agreement"],
                           "reward_std_last": last.get("reward_std"), "dense_reward_std_last": last.get("dense_reward_std")}
        if correlation:
            row["feedback"]["reward_vs_dense"] = reward_correlation(path)
    return row


def summarise(root: Path, correlation: bool = False) -> dict:
    out: dict = {}
    for metrics in sorted(root.glob("*/*/seed*/metrics.json")):
        run = metrics.parent
        design, task = run.parent.parent.name, run.parent.name
        out.setdefault(task, {}).setdefault(design, {"runs": []})["runs"].append(read_run(run, correlation))
    for task, designs in out.items():
        base = designs.get("env")
        base_s = np.mean([r["seconds"].get("total", np.nan) for r in base["runs"]]) if base else np.nan
        base_final = np.mean([r["final_success"] for r in base["runs"]]) if base else np.nan
        for d in designs.values():
            finals = [r["final_success"] for r in d["runs"]]
            d["seeds"] = len(finals)
            d["final_success_mean"] = float(np.mean(finals))
            d["final_success_ci95"] = bootstrap_ci(finals)
            d["last5_success_mean"] = float(np.mean([r["last5_success"] for r in d["runs"]]))
            temps = [r["temperature"] for r in d["runs"] if r.get("temperature")]
            d["entropy_thirds_mean"] = np.mean([t["entropy_thirds"] for t in temps], axis=0).tolist() if temps else None
            d["ratio_to_env"] = float(d["final_success_mean"] / base_final) if base_final else None
            secs = {k: float(np.mean([r["seconds"].get(k, 0.0) for r in d["runs"]]))
                    for k in ("total", "update", "feedback", "eval")}
            d["seconds_mean"] = secs
            d["cost_vs_env"] = float(secs["total"] / base_s) if base_s == base_s and base_s else None
    return out


def markdown(summary: dict) -> str:
    lines = ["| task | design | seeds | final success (95% CI) | last 5 evals | x env | policy entropy by third | "
             "s / run (update, feedback, eval) | cost x env |", "|---|---|---:|---|---|---|---|---|---|"]
    for task, designs in summary.items():
        for name, d in sorted(designs.items()):
            s = d["seconds_mean"]
            lo, hi = d["final_success_ci95"]
            ratio = "" if d["ratio_to_env"] is None else f"{d['ratio_to_env']:.2f}"
            cost = "" if d["cost_vs_env"] is None else f"{d['cost_vs_env']:.2f}"
            ent = " / ".join(f"{e:.1f}" for e in d["entropy_thirds_mean"]) if d.get("entropy_thirds_mean") else ""
            lines.append(f"| {task} | {name} | {d['seeds']} | {d['final_success_mean']:.2f} [{lo:.2f}, {hi:.2f}] | "
                         f"{d['last5_success_mean']:.2f} | {ratio} | {ent} | {s['total']:.0f} ({s['update']:.0f}, "
                         f"{s['feedback']:.0f}, {s['eval']:.0f}) | {cost} |")
    corr = [(task, name, r["seed"], r["feedback"]["reward_vs_dense"]) for task, designs in summary.items()
            for name, d in sorted(designs.items()) for r in d["runs"]
            if (r.get("feedback") or {}).get("reward_vs_dense")]
    if corr:
        lines += ["", "| task | design | seed | Spearman / Pearson with the dense reward: all | first third | last "
                  "third | dense mean, last third |", "|---|---|---:|---|---|---|---|"]
        for task, name, seed, c in corr:
            cells = " | ".join(f"{c[k]['spearman']:.2f} / {c[k]['pearson']:.2f}" for k in ("all", "first_third",
                                                                                             "last_third"))
            lines.append(f"| {task} | {name} | {seed} | {cells} | {c['last_third']['dense_mean']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="the OUT directory of benchmarks/online_design.sh")
    ap.add_argument("--json", type=Path, default=None, help="also write the summary (with every run) here")
    ap.add_argument("--correlation", action="store_true", help="score each online run's final reward against the "
                                                               "dense reward over its replay (reads the replays)")
    args = ap.parse_args(argv)
    if not args.root.is_dir():
        print(f"online_design_summary: {args.root} is not a directory of design runs", file=sys.stderr)
        return 2
    summary = summarise(args.root, args.correlation)
    text = markdown(summary)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1))
        args.json.with_suffix(".md").write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

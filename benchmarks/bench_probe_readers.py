"""Does a different *reader* of the frozen vision features transfer better to held-out tasks?

Measured on 2026-12-18 (``bench_vision_transfer --encoder-tasks / --probe-tasks``): the encoder needs few training
tasks and the pair reader many (an encoder pretrained on 3 tasks, read by a probe fitted on 12 tasks' pairs,
transfers as well as the 12-task encoder; both on 3 tasks fall to ~0.62). So the reader is where task diversity is spent. This benchmark pretrains the cpu preset's vision
encoder (``bench_vision_transfer``'s ``preset``: 500 steps, positions weighting, centred targets) once on the
dataset's training tasks, freezes it, and fits several Bradley–Terry readers on the training split's non-tie
pairs, all antisymmetric in the two trajectories:

* ``linear`` (the baseline): the diagnostics' probe, ``w . (f2 - f1)`` on every shown frame's pooled features;
* ``pooled``: the same on the features averaged over the shown frames (one weight per channel, not per frame);
* ``head``: the same on the vision head's per-frame predictions of the god's-eye targets (15 numbers a frame,
  the interface the frame transcript gives the LM) instead of the 128 features;
* ``head-sp``: only the head's success and progress predictions (2 numbers a frame);
* ``linear-wd``: the baseline with 100x its weight decay;
* ``mlp``: a per-trajectory scorer ``s(f)``, a 2-layer MLP over the shown frames' features, ``P = sigmoid(s2 - s1)``.

Scored on the held-out tasks (the dataset's test split: held-out *training* tasks; never a test task), each task
on its own, by what decided the pair (success, speed of success, progress), and the per-task sets. Prints a
table with each reader's ratio to ``linear`` and writes ``benchmarks/results/<name>.json``.

    python benchmarks/bench_probe_readers.py --dataset runs/ds_val4 [--seed 1] [--name probe_readers_s1]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import rlaif  # noqa: F401,E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from _common import print_table, write_json  # noqa: E402
from bench_vision_transfer import (  # noqa: E402
    VARIANTS, episodes_of, heldout_mask, load_validation, pair_features,
)

from rlaif.critic.compact import (  # noqa: E402
    VISION_TARGETS, CompactVisionEncoder, pretrain_vision, vision_targets, weights_for,
)
from rlaif.critic.diagnostics import _non_tie, feature_probe, verdict_record  # noqa: E402

READERS = ("linear", "pooled", "head", "head-sp", "linear-wd", "mlp")


def mlp_reader(train: torch.Tensor, entries, evals: dict, *, steps: int = 600, seed: int = 0) -> dict:
    """``P(2 better) = sigmoid(s(traj 2) - s(traj 1))``, ``s`` a 2-layer MLP over the shown frames' features."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    idx = _non_tie(entries)
    x = train[idx].float().mean(3).flatten(2)  # (N, 2, K*C)
    y = torch.tensor([float(entries[i]["verdict"] == 2) for i in idx])
    std = x.flatten(0, 1).std(0).clamp(min=1e-4)
    mean = x.flatten(0, 1).mean(0)
    score = torch.nn.Sequential(torch.nn.Linear(x.shape[-1], 64), torch.nn.GELU(), torch.nn.Dropout(0.2),
                                torch.nn.Linear(64, 1))
    opt = torch.optim.AdamW(score.parameters(), lr=1e-3, weight_decay=1e-2)
    xs = (x - mean) / std
    for _ in range(steps):
        b = torch.randint(len(xs), (min(256, len(xs)),), generator=g)
        s = score(xs[b]).squeeze(-1)
        loss = F.binary_cross_entropy_with_logits(s[:, 1] - s[:, 0], y[b])
        opt.zero_grad()
        loss.backward()
        opt.step()
    score.eval()
    out = {}
    for name, (feats, ents) in {"train": (train, entries), **evals}.items():
        ids = _non_tie(ents)
        with torch.no_grad():
            s = score((feats[ids].float().mean(3).flatten(2) - mean) / std).squeeze(-1)
        out[name] = verdict_record(torch.where(s[:, 1] > s[:, 0], 2, 1), ents, ids)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True,
                        help="a validation dataset (its test split: held-out training tasks)")
    parser.add_argument("--holdout", type=float, default=0.1, help="share of training episodes held out of pretraining")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--name", default="probe_readers", help="results/<name>.json")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    meta, splits, data, store = load_validation(args.dataset, parser)
    torch.manual_seed(args.seed)
    train_ids = episodes_of(data["train"])
    frames, targets, owner = vision_targets((store.load(e) for e in train_ids), with_episode=True)
    fit = ~heldout_mask(len(train_ids), args.holdout, args.seed)[owner]  # bench_vision_transfer's draw
    tasks = [store.meta(e).task for e in train_ids]
    index = {t: i for i, t in enumerate(dict.fromkeys(tasks))}
    groups = torch.tensor([index[tasks[o]] for o in owner.tolist()])
    v = VARIANTS["preset"]
    start = time.perf_counter()
    encoder = CompactVisionEncoder(channels=32, dim=128)
    _, head = pretrain_vision(encoder, frames[fit], targets[fit], steps=v["steps"], seed=args.seed,
                              weights=weights_for(v["weighting"], targets.shape[1]), groups=groups[fit],
                              centre_groups=v["centre"], progress=False)
    head.eval()
    pretrain_seconds = time.perf_counter() - start
    pairs = {s: torch.stack([d[i]["frames"] for i in range(len(d))]) for s, d in data.items()}
    feats = {s: pair_features(encoder, f) for s, f in pairs.items()}
    heads = {s: pair_features(encoder, f, head=head) for s, f in pairs.items()}
    sp = [VISION_TARGETS.index("success"), VISION_TARGETS.index("progress")]
    inputs = {"linear": feats, "pooled": {s: f.mean(2, keepdim=True) for s, f in feats.items()},
              "head": heads, "head-sp": {s: h[..., sp] for s, h in heads.items()}, "linear-wd": feats, "mlp": feats}

    def evals_of(x: dict) -> dict:
        out = {s: (x[s], data[s].entries) for s in splits if s != "train"}
        for task in sorted({e["task"] for e in data["test"].entries}):
            ids = [i for i, e in enumerate(data["test"].entries) if e["task"] == task]
            out[f"test:{task}"] = (x["test"][ids], [data["test"].entries[i] for i in ids])
        for reason in ("success", "speed", "progress"):  # what decided the pair: which kind is lost on new tasks
            ids = [i for i, e in enumerate(data["test"].entries) if e["reason"] == reason]
            if ids:
                out[f"test-by:{reason}"] = (x["test"][ids], [data["test"].entries[i] for i in ids])
        return out

    records = []
    for name in READERS:
        x = inputs[name]
        if name == "mlp":
            result = mlp_reader(x["train"], data["train"].entries, evals_of(x), seed=args.seed)
        else:
            result = feature_probe(x["train"], data["train"].entries, evals_of(x), seed=args.seed,
                                   weight_decay=1e-1 if name == "linear-wd" else 1e-3)
        records.append({"reader": name, "probe": result})
        print(json.dumps({"reader": name, "train": result["train"]["accuracy"],
                          "heldout_tasks": result["test"]["accuracy"]}), flush=True)
    base = records[0]["probe"]["test"]["accuracy"]
    held_tasks = sorted({e["task"] for e in data["test"].entries})
    rows = []
    for r in records:
        r["ratio_heldout_tasks"] = r["probe"]["test"]["accuracy"] / base
        p = r["probe"]
        rows.append([r["reader"], p["train"]["accuracy"], p["test"]["accuracy"],
                     *[p[f"test:{t}"]["accuracy"] for t in held_tasks], r["ratio_heldout_tasks"]])
    reasons = [k.split(":")[1] for k in records[0]["probe"] if k.startswith("test-by:")]
    for row, r in zip(rows, records):
        row[-1:-1] = [r["probe"][f"test-by:{k}"]["accuracy"] for k in reasons]
    print_table(["reader", "train pairs", "held-out tasks", *held_tasks, *[f"decided by {k}" for k in reasons],
                 "ratio vs linear"], rows)
    write_json(args.name, {"dataset": args.dataset, "seed": args.seed, "baseline": "linear",
                           "encoder": {"variant": "preset", **v, "pretrain_seconds": pretrain_seconds},
                           "train_tasks": meta.get("train_tasks"), "heldout_tasks": meta.get("test_tasks"),
                           "readers": records})


if __name__ == "__main__":
    main()

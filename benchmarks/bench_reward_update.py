"""The online reward update's cost: one Bradley-Terry pass over the labelled pairs, three ways.

    python benchmarks/bench_reward_update.py [--pairs 128] [--frames 25] [--crop 10] [--size 64]

Baseline: the ensemble trained through tensordict's vmapped ``EnsembleModule`` call
(``RewardModel.vmapped_members``, the training path until 2026-12-17). Against it: the grouped-convolution
training pass (``RewardModel.members``, the same function and gradients) on whole segments, and the same on
SURF's temporal crops of ``--crop`` frames (``preference_epoch(crop=...)``). The reward model is the online
mode's (16 channels, hidden 128, 3 members), batches of 32, one thread, random uint8 frames (the cost does not
depend on what they show). Each way runs ``--repeats`` passes in turn with the others; the best is kept. Writes
``benchmarks/results/reward_update.json``.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from _common import print_table, write_json


def _vmapped_epoch(model, optim, pairs, batch_size: int, generator: torch.Generator) -> None:
    for idx in torch.randperm(pairs.shape[0], generator=generator).split(batch_size):
        batch = pairs[idx]
        r0 = model.vmapped_members(batch["segment_0", "pixels"]).squeeze(-1).sum(-1)
        r1 = model.vmapped_members(batch["segment_1", "pixels"]).squeeze(-1).sum(-1)
        y = batch["preference"].expand_as(r0)
        loss = F.binary_cross_entropy_with_logits(r1 - r0, y)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=128)
    parser.add_argument("--frames", type=int, default=25)
    parser.add_argument("--crop", type=int, default=10)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    from rlaif.reward import RewardModel, RewardModelConfig
    from rlaif.reward.training import preference_epoch

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    shape = (args.pairs, args.frames, 3, args.size, args.size)
    pairs = TensorDict({"segment_0": {"pixels": torch.randint(0, 256, shape, dtype=torch.uint8, generator=g)},
                        "segment_1": {"pixels": torch.randint(0, 256, shape, dtype=torch.uint8, generator=g)},
                        "preference": torch.randint(0, 2, (args.pairs,), generator=g).float()}, [args.pairs])
    model = RewardModel(RewardModelConfig(16, 128, 3))
    optim = torch.optim.Adam(model.trainable_parameters(), lr=3e-4)
    ways = {
        "vmapped members, whole segments (baseline)": lambda: _vmapped_epoch(model, optim, pairs, 32, g),
        "grouped members, whole segments": lambda: preference_epoch(model, optim, pairs, batch_size=32,
                                                                    generator=g),
        f"grouped members, crops of {args.crop}": lambda: preference_epoch(model, optim, pairs, batch_size=32,
                                                                           generator=g, crop=args.crop),
    }
    best = {name: float("inf") for name in ways}
    for _ in range(args.repeats):
        for name, fn in ways.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    base = best["vmapped members, whole segments (baseline)"]
    print_table(["one pass over the labels", "s", "x baseline"], [[k, v, v / base] for k, v in best.items()])
    write_json("reward_update", {"pairs": args.pairs, "frames": args.frames, "crop": args.crop, "size": args.size,
                                 "seconds_per_pass": best, "ratio": {k: v / base for k, v in best.items()}})


if __name__ == "__main__":
    main()

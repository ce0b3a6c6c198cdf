"""Feeding the instruction dataset to the critic: frozen-feature caching, batching, data-parallel sharding."""

from __future__ import annotations

from typing import Sequence

import torch
from tqdm.auto import tqdm

from rlaif.critic.model import CriticGPT
from rlaif.data.dataset import InstructionDataset

__all__ = ["binary_examples", "encode_split", "epoch_batches", "split_text"]


@torch.no_grad()
def encode_split(critic: CriticGPT, dataset: InstructionDataset, *, batch_size: int = 16,
                 progress: bool = True, desc: str | None = None) -> torch.Tensor:
    """The frozen vision tower's pooled features of every sample, ``(N, 2, K, P, C)``.

    The tower is frozen and frames are not augmented, so computing this once
    per split is exactly the same as running the tower in every step.
    """
    out = []
    for start in tqdm(range(0, len(dataset), batch_size), desc=desc or f"encode {dataset.split}",
                      disable=not progress):
        frames = torch.stack([dataset[i]["frames"] for i in range(start, min(start + batch_size, len(dataset)))])
        out.append(critic.encode_frames(frames).cpu())
    return torch.cat(out)


def split_text(dataset: InstructionDataset) -> tuple[list[str], list[str]]:
    """(human turns, gpt turns) of every sample."""
    return ([e["conversations"][0]["value"] for e in dataset.entries],
            [e["conversations"][1]["value"] for e in dataset.entries])


def binary_examples(dataset: InstructionDataset, share: float, *,
                    seed: int = 0) -> tuple[list[int], list[str], list[str]]:
    """Binary-judgement examples (:func:`~rlaif.data.templates.binary_turns`) for a seeded ``share`` of the
    split's non-tie samples: (their sample indices, human turns, gpt turns). They train the verdict straight from
    the video, the format Table 1's binary judgement prompts for, beside the full critiques."""
    import random

    from rlaif.data.templates import binary_turns

    if not 0.0 <= share <= 1.0:
        raise ValueError(f"the binary-judgement share must be in [0, 1], got {share}")
    non_tie = [i for i, e in enumerate(dataset.entries) if e["verdict"] in (1, 2)]
    picked = sorted(random.Random(seed).sample(non_tie, int(round(share * len(non_tie)))))
    turns = [binary_turns(dataset.entries[i]["question"], dataset.entries[i]["verdict"],
                          dataset.entries[i]["video_first"]) for i in picked]
    return picked, [t[0]["value"] for t in turns], [t[1]["value"] for t in turns]


def epoch_batches(n: int, batch_size: int, *, seed: int, epoch: int, rank: int = 0, world: int = 1,
                  drop_last: bool = False) -> list[list[int]]:
    """This rank's share of each global batch of one epoch (a seeded permutation; same on every rank).

    Global batch ``b`` holds ``perm[b*batch_size:(b+1)*batch_size]``; rank ``r``
    takes its elements ``r, r+world, ...``, so 1 process and ``world``
    processes see the same global batches.
    """
    if batch_size % world:
        raise ValueError(f"batch_size {batch_size} must be a multiple of the number of processes {world}")
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    stop = n - n % batch_size if drop_last else n
    return [perm[s:min(s + batch_size, stop)][rank::world] for s in range(0, stop, batch_size)]


def take(values: Sequence, idx: Sequence[int]) -> list:
    return [values[i] for i in idx]

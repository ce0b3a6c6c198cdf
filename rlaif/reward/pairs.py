"""Segment pairs for reward learning, cut from stored episodes at their frame rate."""

from __future__ import annotations

import random
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from rlaif.envs.metaworld import INFO_KEYS

__all__ = ["frames_with_info", "sample_segment_pairs"]


def frames_with_info(episode: TensorDictBase) -> TensorDict:
    """The stored frames of an episode with the god's-eye keys at the same rate, ``[F]``.

    Frame ``j`` shows the state after step ``t_j``; it carries ``("next",
    "success")`` OR-ed and ``("next", "env_reward")`` averaged over the steps
    ``(t_{j-1}, t_j]`` since the previous frame, and ``("next", "info", k)``
    of step ``t_j``. The reset frame (``t = 0``) has no step behind it and is
    dropped.
    """
    steps, frames = episode["steps"], episode["frames"]
    t = frames["step"].tolist()
    keep = [j for j in range(len(t)) if t[j] > 0]
    success, reward, info = [], [], {k: [] for k in INFO_KEYS}
    for j in keep:
        lo, hi = (t[j - 1] if j > 0 else 0), t[j]
        nxt = steps["next"][lo:hi]
        success.append(bool(nxt["success"].any()))
        reward.append(float(nxt["env_reward"].float().mean()))
        for k in INFO_KEYS:
            info[k].append(float(nxt["info", k][-1]))
    n = len(keep)
    return TensorDict(
        {
            "pixels": frames["pixels"][torch.tensor(keep)].clone(),
            "next": {
                "success": torch.tensor(success).reshape(n, 1),
                "env_reward": torch.tensor(reward, dtype=torch.float32).reshape(n, 1),
                "info": {k: torch.tensor(v, dtype=torch.float32).reshape(n, 1) for k, v in info.items()},
            },
        },
        batch_size=[n],
    )


def sample_segment_pairs(episodes: Sequence[TensorDictBase], num_pairs: int, segment_frames: int,
                         rng: random.Random) -> TensorDict:
    """``num_pairs`` pairs of ``segment_frames``-frame windows from two different episodes, ``[N]``.

    Args:
        episodes: outputs of :func:`frames_with_info`, one per episode (at least two).
        num_pairs: pairs to draw.
        segment_frames: frames per segment (PEBBLE: 50 steps; here frames at the store's stride).
        rng: the random source (pairs are deterministic for its seed).
    """
    if len(episodes) < 2:
        raise ValueError(f"need at least two episodes to pair, got {len(episodes)}")
    short = [i for i, e in enumerate(episodes) if e.shape[0] < segment_frames]
    if short:
        raise ValueError(f"episodes {short} have fewer than segment_frames={segment_frames} frames")
    seg0, seg1 = [], []
    for _ in range(num_pairs):
        a, b = rng.sample(range(len(episodes)), 2)
        for i, out in ((a, seg0), (b, seg1)):
            start = rng.randint(0, episodes[i].shape[0] - segment_frames)
            out.append(episodes[i][start:start + segment_frames])
    return TensorDict({"segment_0": torch.stack(seg0), "segment_1": torch.stack(seg1)}, batch_size=[num_pairs])

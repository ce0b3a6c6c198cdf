"""LIV (Ma et al., 2023) as a reward baseline: a representation trained with LIV's objective.

LIV learns an image encoder phi (and a language encoder) such that the
similarity ``S(phi(o), phi(g))`` to a goal ``g`` acts as a value function:
the VIP-style temporal objective (with LIV's cosine similarity)::

    L = (1 - gamma) * E[-S(o_0, g)] + log E[exp(-(r + gamma * S(o', g) - S(o, g)))],  r = -1

plus an InfoNCE term aligning each goal frame with its task's goal text. The
reward of a frame is ``S(phi(o), phi(goal))``, the goal being the text of the
task (LIV's language goal) or goal frames (mean embedding of successful final
frames).

The official LIV weights (a CLIP ResNet-50) load with
:func:`rlaif.reward.liv_official.load_liv_official` when a user has them; they
cannot be downloaded here (the loader is tested on small checkpoints of the
same layout). What runs on this CPU is a compact LIV: a small CNN image encoder and a hashed
bag-of-words text encoder trained with LIV's objective on our own trajectory
videos. Any result labelled "LIV" in this project comes from that compact
model unless it says otherwise.
"""

from __future__ import annotations

import random
import re
import zlib
from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["LIVEncoder", "TextEncoder", "liv_loss", "train_liv", "LIVReward", "save_liv", "load_liv", "train_task_liv"]


class LIVEncoder(nn.Module):
    """uint8 frames ``[..., 3, H, W]`` -> unit-norm embeddings ``[..., dim]``."""

    def __init__(self, dim: int = 64, channels: int = 16) -> None:
        super().__init__()
        c = channels
        self.net = nn.Sequential(
            nn.Conv2d(3, c, 3, stride=2), nn.ReLU(), nn.Conv2d(c, c, 3, stride=2), nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=2), nn.ReLU(), nn.AdaptiveAvgPool2d(4), nn.Flatten(), nn.Linear(16 * c, dim),
        )

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        lead = pixels.shape[:-3]
        x = pixels.reshape(-1, *pixels.shape[-3:]).float().div(255.0).sub(0.5)
        return F.normalize(self.net(x), dim=-1).reshape(*lead, -1)


class TextEncoder(nn.Module):
    """Hashed bag-of-words goal text -> unit-norm embedding (a stand-in for CLIP's text tower)."""

    def __init__(self, dim: int = 64, buckets: int = 4096) -> None:
        super().__init__()
        self.buckets = buckets
        self.bag = nn.EmbeddingBag(buckets, dim, mode="mean")

    def forward(self, texts: Sequence[str]) -> torch.Tensor:
        ids, offsets = [], []
        for t in texts:
            offsets.append(len(ids))
            ids += [zlib.crc32(w.encode()) % self.buckets for w in re.findall(r"[a-z]+", t.lower())] or [0]
        return F.normalize(self.bag(torch.tensor(ids), torch.tensor(offsets)), dim=-1)


def liv_loss(encoder: LIVEncoder, text: TextEncoder, batch: dict, *, gamma: float = 0.98, scale: float = 10.0,
             texts: Sequence[str]) -> torch.Tensor:
    """LIV's objective on a batch of ``(o_0, o_t, o_{t+1}, g)`` frames (each ``[B, 3, H, W]``) and goal texts."""
    e0, es, es1, eg = (encoder(batch[k]) for k in ("initial", "current", "next", "goal"))
    sim = lambda a, b: scale * (a * b).sum(-1)  # noqa: E731  (LIV's scaled cosine similarity)
    v0, vs, vs1 = sim(e0, eg), sim(es, eg), sim(es1, eg)
    value = (1 - gamma) * -v0.mean() + torch.logsumexp(-(-1.0 + gamma * vs1 - vs), 0) - torch.log(torch.tensor(float(len(vs))))
    et = text(texts)  # (B, dim): the goal text of each sample's task
    logits = scale * eg @ et.T
    same = torch.tensor([[a == b for b in texts] for a in texts], dtype=torch.float32)
    nce = -(F.log_softmax(logits, -1) * same / same.sum(-1, keepdim=True)).sum(-1).mean()
    return value + nce


def train_liv(episodes: Sequence[TensorDictBase], goal_texts: Sequence[str], *, steps: int = 300, batch_size: int = 32,
              lr: float = 1e-3, seed: int = 0, dim: int = 64) -> tuple[LIVEncoder, TextEncoder]:
    """Train a compact LIV on episodes' frames (``frames_with_info`` outputs; the last frame is the goal).

    Only successful episodes provide goals, as in LIV's use of goal-reaching demonstrations.
    """
    usable = [(ep, t) for ep, t in zip(episodes, goal_texts) if bool(ep["next", "success"].any()) and ep.shape[0] > 2]
    if not usable:
        raise ValueError("train_liv needs at least one successful episode to take goals from")
    torch.manual_seed(seed)
    rng = random.Random(seed)
    encoder, text = LIVEncoder(dim), TextEncoder(dim)
    optim = torch.optim.Adam(list(encoder.parameters()) + list(text.parameters()), lr=lr)
    for _ in range(steps):
        picks = [rng.choice(usable) for _ in range(batch_size)]
        batch = {k: [] for k in ("initial", "current", "next", "goal")}
        for ep, _t in picks:
            px = ep["pixels"]
            i = rng.randrange(0, px.shape[0] - 1)
            batch["initial"].append(px[0])
            batch["current"].append(px[i])
            batch["next"].append(px[i + 1])
            batch["goal"].append(px[-1])
        loss = liv_loss(encoder, text, {k: torch.stack(v) for k, v in batch.items()}, texts=[t for _, t in picks])
        optim.zero_grad()
        loss.backward()
        optim.step()
    return encoder.eval(), text.eval()


class LIVReward(TensorDictModuleBase):
    """Reward ``S(phi(pixels), goal)`` with a LIV encoder; usable in :class:`~rlaif.reward.RewardModelTransform`.

    Args:
        encoder: the image encoder.
        goal: a goal embedding ``[dim]`` (from :meth:`from_text` or :meth:`from_goal_frames`).

    Keyword Args:
        in_key, out_key: TensorDict keys. Defaults to ``"pixels"`` and ``"reward"``.
    """

    def __init__(self, encoder: LIVEncoder, goal: torch.Tensor, *, in_key="pixels", out_key="reward") -> None:
        super().__init__()
        self.encoder = encoder
        self.register_buffer("goal", F.normalize(goal.detach().reshape(-1), dim=0))
        self.in_keys, self.out_keys = [in_key], [out_key]

    @classmethod
    def from_text(cls, encoder: LIVEncoder, text: TextEncoder, goal_text: str, **kw) -> "LIVReward":
        with torch.no_grad():
            return cls(encoder, text([goal_text])[0], **kw)

    @classmethod
    def from_goal_frames(cls, encoder: LIVEncoder, frames: torch.Tensor, **kw) -> "LIVReward":
        with torch.no_grad():
            return cls(encoder, encoder(frames).mean(0), **kw)

    def rewards(self, pixels: torch.Tensor) -> torch.Tensor:
        """``[..., 3, H, W]`` -> ``[...]`` cosine similarity to the goal."""
        return self.encoder(pixels) @ self.goal

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.rewards(tensordict.get(self.in_keys[0])).unsqueeze(-1))
        return tensordict


def save_liv(path, reward: LIVReward, extra: dict | None = None):
    """Write a :class:`LIVReward` (encoder + goal embedding) as ``liv.safetensors`` + ``liv.json`` in ``path``."""
    import json
    from pathlib import Path

    from rlaif.utils.io import atomic_save_tensors, atomic_write_text

    path = Path(path)
    linear = reward.encoder.net[-1]
    meta = {"dim": linear.out_features, "channels": reward.encoder.net[0].out_channels,
            "in_key": reward.in_keys[0], "out_key": reward.out_keys[0], **(extra or {})}
    atomic_save_tensors(path / "liv.safetensors", reward.state_dict())
    atomic_write_text(path / "liv.json", json.dumps(meta, indent=2))
    return path


def load_liv(path) -> LIVReward:
    """Load a :class:`LIVReward` written by :func:`save_liv` (safetensors: no pickle)."""
    import json
    from pathlib import Path

    from safetensors.torch import load_file

    path = Path(path)
    meta_path, weights = path / "liv.json", path / "liv.safetensors"
    if not meta_path.exists() or not weights.exists():
        raise FileNotFoundError(f"{path} is not a LIV reward directory (needs liv.json and liv.safetensors)")
    meta = json.loads(meta_path.read_text())
    reward = LIVReward(LIVEncoder(meta["dim"], meta["channels"]), torch.zeros(meta["dim"]),
                       in_key=meta["in_key"], out_key=meta["out_key"])
    try:
        state = load_file(str(weights))
    except Exception as exc:  # safetensors' SafetensorError: truncated or not a safetensors file
        raise ValueError(f"{weights} is not a readable safetensors file ({exc}); it may be truncated by a killed "
                         "job: retrain the LIV reward or restore the file") from None
    reward.load_state_dict(state)
    reward.frames = meta.get("frames")
    return reward.eval()


def train_task_liv(store, task: str, path, *, steps: int = 300, seed: int = 0):
    """Train a compact LIV on every stored episode of ``task`` (a :class:`~rlaif.collect.TrajectoryStore`) with
    the task's text goal, and save it at ``path`` with its frames contract (the store's recording settings)."""
    import random

    from rlaif.envs import get_task
    from rlaif.reward.model import fit_reward_norm
    from rlaif.reward.pairs import frames_with_info

    ids = sorted(m.episode_id for m in store.metas() if m.task == get_task(task).name)
    if len(ids) < 2:
        raise ValueError(f"the store at {store.root} has {len(ids)} episodes of {task!r}; LIV needs at least 2")
    random.Random(seed).shuffle(ids)
    episodes = [frames_with_info(store.load(i)) for i in ids]
    goal = get_task(task).goal
    encoder, text = train_liv(episodes, [goal] * len(episodes), steps=steps, seed=seed)
    frames = {"image_size": store.settings["image_size"][0], "camera": store.settings["camera"],
              "frame_stride": store.settings["frame_stride"]}
    reward = LIVReward.from_text(encoder, text, goal)
    norm = fit_reward_norm(reward.rewards, torch.cat([ep["pixels"] for ep in episodes]), seed=seed)
    return save_liv(path, reward, extra={"task": task, "goal_text": goal, "episodes": len(episodes), "frames": frames,
                                         "reward_norm": norm})

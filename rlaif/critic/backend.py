"""CriticGPT as a :class:`~rlaif.reward.labeller.CriticLabeller` backend: batched generation on segment pairs."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from rlaif.critic.checkpoint import load_run_critic
from rlaif.critic.evaluate import binary_prefix
from rlaif.critic.model import CriticGPT
from rlaif.data.outcome import verdict_to_preference
from rlaif.data.templates import INSTRUCTIONS, QUESTIONS, VIDEO_TOKEN, parse_verdict
from rlaif.envs.tasks import get_task
from rlaif.reward.labeller import ABSTAIN, Label

__all__ = ["CriticGPTBackend", "critic_prompt", "VERDICT_MODES"]

VERDICT_MODES = {"generate": None, "scored": (0, 1, 2), "binary": (1, 2)}
"""How the verdict is read: parsed from the reply, or the choices scored after the reply's analysis."""


def critic_prompt(task: str) -> str:
    """The human turn the critic was fine-tuned on (first phrasing of each part, video first)."""
    return f"{VIDEO_TOKEN}\n{QUESTIONS[0].format(goal=get_task(task).goal)}\n{INSTRUCTIONS[0]}"


class CriticGPTBackend:
    """Label segment pairs with a fine-tuned :class:`CriticGPT` (greedy, batched, KV-cached).

    Each segment's frames are subsampled evenly to ``num_frames`` (the
    dataset's frames per segment, which the projector's frame positions were
    trained on) and resized to ``image_size`` when given. The verdict comes from
    the generated reply (``verdict="generate"``: an unparsable reply is an
    abstention, ``preference`` NaN, its text kept as provenance) or is scored
    after it (``"scored"``: the likeliest of ``Answer: 0 / 1 / 2`` following the
    reply's analysis, so ties stay possible and nothing abstains; ``"binary"``:
    ``1`` vs ``2`` only, Table 1's forced binary verdict).

    Args:
        critic: the critic (:func:`~rlaif.critic.checkpoint.load_run_critic`, or use :meth:`from_run`).

    Keyword Args:
        task: the Meta-World task of every pair, unless the batch has a ``task`` entry.
        num_frames: frames per segment shown to the critic.
        image_size: frame side the critic expects (``None``: as given).
        batch_size: pairs per generation batch.
        max_new_tokens: tokens per reply.
        verdict: ``"generate"``, ``"scored"`` or ``"binary"`` (above).

    Examples:
        >>> backend = CriticGPTBackend.from_run("runs/critic", task="reach")    # doctest: +SKIP
        >>> labeller = CriticLabeller(backend, cache="labels.jsonl")           # doctest: +SKIP
    """

    def __init__(self, critic: CriticGPT, *, task: str | None = None, num_frames: int = 8,
                 image_size: int | None = None, batch_size: int = 16, max_new_tokens: int = 160,
                 verdict: str = "generate") -> None:
        if num_frames < 1 or batch_size < 1:
            raise ValueError("num_frames and batch_size must be >= 1")
        if verdict not in VERDICT_MODES:
            raise ValueError(f"verdict must be one of {', '.join(VERDICT_MODES)}, got {verdict!r}")
        self.verdict = verdict
        self.critic = critic.eval()
        self.task, self.num_frames, self.image_size = task, num_frames, image_size
        self.batch_size, self.max_new_tokens = batch_size, max_new_tokens
        self.name = f"{critic.name}(frames={num_frames},size={image_size}" + (
            f",verdict={verdict})" if verdict != "generate" else ")")

    @classmethod
    def from_run(cls, run_dir: str | Path, *, checkpoint: str = "frac_1", device: str = "cpu",
                 **kwargs) -> "CriticGPTBackend":
        """The critic of a ``rlaif finetune`` run directory; frames and size default to its dataset's."""
        import json

        run_dir = Path(run_dir)
        critic = load_run_critic(run_dir, checkpoint, device=device)
        shape = json.loads((run_dir / "critic.json").read_text()).get("frames_shape")
        if shape:
            kwargs.setdefault("num_frames", int(shape[0]))
            kwargs.setdefault("image_size", int(shape[-1]))
        return cls(critic, **kwargs)

    def _frames(self, pixels: torch.Tensor) -> torch.Tensor:  # (N, T, 3, H, W) -> (N, K, 3, h, w)
        t = pixels.shape[1]
        idx = torch.linspace(0, t - 1, self.num_frames).round().long()
        x = pixels[:, idx]
        if self.image_size is not None and x.shape[-1] != self.image_size:
            n, k = x.shape[:2]
            x = F.interpolate(x.flatten(0, 1).float(), size=(self.image_size, self.image_size), mode="area")
            x = x.round().clamp(0, 255).to(torch.uint8).reshape(n, k, 3, self.image_size, self.image_size)
        return x

    def label(self, pairs: TensorDictBase, hashes: Sequence[str], segment_keys: tuple, pixels_key) -> list[Label]:
        n = len(hashes)
        if "task" in pairs.keys():
            tasks = pairs.get("task")
            tasks = tasks.tolist() if hasattr(tasks, "tolist") else [tasks] * n
        elif self.task is not None:
            tasks = [self.task] * n
        else:
            raise ValueError("CriticGPTBackend needs the task: pass task=... or put a 'task' entry in the pair batch")
        frames = torch.stack([self._frames(pairs.get((segment_keys[0], pixels_key))),
                              self._frames(pairs.get((segment_keys[1], pixels_key)))], 1)  # (N, 2, K, 3, H, W)
        labels: list[Label] = []
        for s in range(0, n, self.batch_size):
            sl = slice(s, s + self.batch_size)
            prompts = [critic_prompt(t) for t in tasks[sl]]
            replies = self.critic.generate(prompts, frames=frames[sl], max_new_tokens=self.max_new_tokens)
            if self.verdict == "generate":
                verdicts = [parse_verdict(r) for r in replies]
            else:
                choices = VERDICT_MODES[self.verdict]
                logp = self.critic.choice_logits(prompts, [binary_prefix(r) for r in replies],
                                                 [f" {c}" for c in choices], frames=frames[sl])
                verdicts = [choices[int(i)] for i in logp.argmax(-1)]
            for reply, v in zip(replies, verdicts):
                labels.append(Label(ABSTAIN if v is None else verdict_to_preference(v), reply))
        return labels

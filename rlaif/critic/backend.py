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
from rlaif.data.labels import ABSTAIN, Label
from rlaif.data.outcome import verdict_to_preference
from rlaif.data.templates import ANSWER_PREFIX, INSTRUCTIONS, QUESTIONS, VIDEO_TOKEN, binary_prompt, parse_verdict
from rlaif.envs.tasks import get_task

__all__ = ["CriticGPTBackend", "critic_prompt", "likeliest_preference", "VERDICT_MODES"]

VERDICT_MODES = {"generate": None, "scored": (0, 1, 2), "binary": (1, 2), "direct": (1, 2)}
"""How the verdict is read: parsed from the reply, the choices scored after the reply's analysis, or (direct)
scored right after the binary judgement prompt, with nothing generated."""
_OUTCOMES = (0.0, 0.5, 1.0)  # preference values: segment 0 better, tie, segment 1 better


def likeliest_preference(row: torch.Tensor) -> float:
    """The likeliest preference of a (segment 0, tie, segment 1) distribution; both segments equally likely
    and ahead of a tie (a pure position bias, averaged over both orders) is a tie."""
    if abs(float(row[0] - row[2])) < 1e-6 and float(row[0]) >= float(row[1]):
        return 0.5
    return _OUTCOMES[int(row.argmax())]


def _combine(a: torch.Tensor, b: torch.Tensor, *, hard: bool) -> torch.Tensor:
    """Merge the verdict distributions of both presentation orders (``b`` already mirrored).

    Scored verdicts are averaged (order effects cancel). Parsed verdicts (``hard``) count when both orders
    agree; when they disagree the pair is a tie (a verdict that flips with the order is no verdict); when
    one order is unparsable the other decides; when both are, it is an abstention."""
    if not hard:
        return (a + b) / 2
    out = torch.where(torch.isnan(a), b, a).clone()
    both = ~torch.isnan(a).any(-1) & ~torch.isnan(b).any(-1)
    disagree = both & (a.argmax(-1) != b.argmax(-1))
    out[disagree] = torch.tensor([0.0, 1.0, 0.0])
    return out


def critic_prompt(task: str, *, binary: bool = False) -> str:
    """The human turn the critic was fine-tuned on (first phrasing of each part, video first); ``binary``: the
    binary judgement's (:func:`~rlaif.data.templates.binary_prompt`)."""
    question = QUESTIONS[0].format(goal=get_task(task).goal)
    return binary_prompt(question, True) if binary else f"{VIDEO_TOKEN}\n{question}\n{INSTRUCTIONS[0]}"


class CriticGPTBackend:
    """Label segment pairs with a fine-tuned :class:`CriticGPT` (greedy, batched, KV-cached).

    Each segment's frames are subsampled evenly to ``num_frames`` (the
    dataset's frames per segment, which the projector's frame positions were
    trained on) and resized to ``image_size`` when given. The verdict comes from
    the generated reply (``verdict="generate"``: an unparsable reply is an
    abstention, ``preference`` NaN, its text kept as provenance) or is scored
    after it (``"scored"``: the likeliest of ``Answer: 0 / 1 / 2`` following the
    reply's analysis, so ties stay possible and nothing abstains; ``"binary"``:
    ``1`` vs ``2`` only, Table 1's forced binary verdict; ``"direct"``: ``1`` vs
    ``2`` right after the binary judgement prompt, one forward pass and nothing
    generated, for a critic fine-tuned with ``--binary-share``).

    Args:
        critic: the critic (:func:`~rlaif.critic.checkpoint.load_run_critic`, or use :meth:`from_run`).

    Keyword Args:
        task: the Meta-World task of every pair, unless the batch has a ``task`` entry.
        num_frames: frames per segment shown to the critic.
        image_size: frame side the critic expects (``None``: as given).
        batch_size: pairs per generation batch.
        max_new_tokens: tokens per reply.
        verdict: ``"generate"``, ``"scored"``, ``"binary"`` or ``"direct"`` (above).
        swap: also show every pair the other way round (segment 1 as trajectory 1) and combine both
            verdicts (see :func:`_combine`): cancels a preference for one screen position, at twice the cost.

    Examples:
        >>> backend = CriticGPTBackend.from_run("runs/critic", task="reach")    # doctest: +SKIP
        >>> labeller = CriticLabeller(backend, cache="labels.jsonl")           # doctest: +SKIP
    """

    def __init__(self, critic: CriticGPT, *, task: str | None = None, num_frames: int = 8,
                 image_size: int | None = None, batch_size: int = 16, max_new_tokens: int = 160,
                 verdict: str = "generate", swap: bool = False) -> None:
        if num_frames < 1 or batch_size < 1:
            raise ValueError("num_frames and batch_size must be >= 1")
        if verdict not in VERDICT_MODES:
            raise ValueError(f"verdict must be one of {', '.join(VERDICT_MODES)}, got {verdict!r}")
        self.verdict, self.swap = verdict, swap
        self.critic = critic.eval()
        self.task, self.num_frames, self.image_size = task, num_frames, image_size
        self.batch_size, self.max_new_tokens = batch_size, max_new_tokens
        self.name = (f"{critic.name}(frames={num_frames},size={image_size}"
                     + (f",verdict={verdict}" if verdict != "generate" else "") + (",swap" if swap else "") + ")")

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
        replies, dist = self.distribution(pairs, segment_keys, pixels_key)
        return [Label(ABSTAIN if bool(torch.isnan(row).any()) else likeliest_preference(row), reply)
                for reply, row in zip(replies, dist)]

    def distribution(self, pairs: TensorDictBase, segment_keys: tuple = ("segment_0", "segment_1"),
                     pixels_key="pixels") -> tuple[list[str], torch.Tensor]:
        """The critic's replies and, per pair, its distribution over (segment 0 better, comparable, segment 1
        better), both orders combined with ``swap`` (a NaN row: no verdict). :meth:`label` takes the likeliest;
        the probabilities say how sure the critic is (``benchmarks/bench_segment_labels.py`` reads them)."""
        n = pairs.shape[0]
        if "task" in pairs.keys():
            tasks = pairs.get("task")
            tasks = tasks.tolist() if hasattr(tasks, "tolist") else [tasks] * n
        elif self.task is not None:
            tasks = [self.task] * n
        else:
            raise ValueError("CriticGPTBackend needs the task: pass task=... or put a 'task' entry in the pair batch")
        frames = torch.stack([self._frames(pairs.get((segment_keys[0], pixels_key))),
                              self._frames(pairs.get((segment_keys[1], pixels_key)))], 1)  # (N, 2, K, 3, H, W)
        all_replies, dists = [], []
        for s in range(0, n, self.batch_size):
            sl = slice(s, s + self.batch_size)
            prompts = [critic_prompt(t, binary=self.verdict == "direct") for t in tasks[sl]]
            # the frozen encoder reads each frame once: the features of the pair shown the other way round are
            # these with the trajectories swapped (the encoder sees one frame at a time)
            features = self.critic.encode_frames(frames[sl])
            replies, dist = self._judge(prompts, features)
            if self.swap:  # the same pair shown the other way round; its distribution mirrored back
                replies_swapped, dist_swapped = self._judge(prompts, features.flip(1))
                dist = _combine(dist, dist_swapped.flip(-1), hard=self.verdict == "generate")
                replies = [f"[trajectory 1 = segment 0]\n{a}\n[trajectory 1 = segment 1]\n{b}"
                           for a, b in zip(replies, replies_swapped)]
            all_replies += replies
            dists.append(dist)
        return all_replies, torch.cat(dists) if dists else torch.zeros(0, 3)

    def _judge(self, prompts: list[str], features: torch.Tensor) -> tuple[list[str], torch.Tensor]:
        """Replies and, per pair, a distribution over (segment 0 better, tie, segment 1 better) from the pairs'
        encoded frames (:meth:`CriticGPT.encode_frames`); a NaN row is an abstention (an unparsable reply in
        ``generate`` mode)."""
        if self.verdict == "direct":
            logp = self.critic.choice_logits(prompts, [ANSWER_PREFIX] * len(prompts), [" 1", " 2"],
                                             features=features).float().cpu()
            dist = torch.zeros(len(prompts), 3)
            dist[:, [0, 2]] = logp.softmax(-1)
            return [f"{ANSWER_PREFIX} {1 if float(lp[0]) >= float(lp[1]) else 2}" for lp in logp], dist
        replies = self.critic.generate(prompts, features=features, max_new_tokens=self.max_new_tokens)
        dist = torch.zeros(len(replies), 3)
        if self.verdict == "generate":
            for i, reply in enumerate(replies):
                v = parse_verdict(reply)
                if v is None:
                    dist[i] = float("nan")
                else:
                    dist[i, _OUTCOMES.index(verdict_to_preference(v))] = 1.0
        else:
            choices = VERDICT_MODES[self.verdict]
            logp = self.critic.choice_logits(prompts, [binary_prefix(r) for r in replies],
                                             [f" {c}" for c in choices], features=features).float().cpu()
            cols = [_OUTCOMES.index(verdict_to_preference(c)) for c in choices]
            dist[:, cols] = logp.softmax(-1)
        return replies, dist

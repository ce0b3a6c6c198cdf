"""Prompt tokenisation with a video placeholder, label masking, and the splice of video tokens.

One place for the sentinels (LLaVA's convention): the prompt's ``<video>`` becomes
:data:`VIDEO_TOKEN_INDEX` in ``input_ids`` and is replaced, row by row, by the
video embeddings; :data:`IGNORE_INDEX` marks labels that carry no loss (system
prompt, question, video tokens, padding), so only the assistant's answer trains.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from rlaif.data.templates import VIDEO_TOKEN

__all__ = [
    "IGNORE_INDEX",
    "VIDEO_TOKEN_INDEX",
    "ChatFormat",
    "tokenize_prompt",
    "tokenize_example",
    "pad_right",
    "splice_video",
    "to_left_padding",
]

IGNORE_INDEX = -100
"""Label value that ``torch.nn.functional.cross_entropy`` ignores."""
VIDEO_TOKEN_INDEX = -200
"""``input_ids`` value of the video placeholder (never a real token id)."""


@dataclass(frozen=True)
class ChatFormat:
    """The conversation template (LLaVA-1.5's ``vicuna_v1``): ``{system} USER: {human} ASSISTANT: {answer}</s>``."""

    system: str = ("A chat between a curious human and an artificial intelligence assistant. "
                   "The assistant gives helpful, detailed, and polite answers to the human's questions.")
    user: str = "USER:"
    assistant: str = "ASSISTANT:"

    def prompt(self, human: str) -> str:
        return f"{self.system} {self.user} {human} {self.assistant}"


def _encode(tokenizer, text: str) -> list[int]:
    return list(tokenizer(text, add_special_tokens=False)["input_ids"]) if text else []


def tokenize_prompt(tokenizer, human: str, fmt: ChatFormat = ChatFormat()) -> list[int]:
    """Token ids of the prompt, BOS first, with ``<video>`` as :data:`VIDEO_TOKEN_INDEX`."""
    if human.count(VIDEO_TOKEN) != 1:
        raise ValueError(f"the human turn must contain {VIDEO_TOKEN!r} exactly once, got {human.count(VIDEO_TOKEN)}")
    before, after = fmt.prompt(human).split(VIDEO_TOKEN)
    bos = [tokenizer.bos_token_id] if tokenizer.bos_token_id is not None else []
    return bos + _encode(tokenizer, before.rstrip(" ")) + [VIDEO_TOKEN_INDEX] + _encode(tokenizer, after)


def tokenize_example(tokenizer, human: str, answer: str, fmt: ChatFormat = ChatFormat(),
                     max_length: int | None = None) -> tuple[list[int], list[int]]:
    """``(input_ids, labels)`` of prompt + answer + EOS; labels are :data:`IGNORE_INDEX` except on the answer.

    ``max_length`` counts text tokens (the placeholder included); a longer
    example raises rather than being truncated, since the verdict line comes
    last and truncation would train the critic never to answer.
    """
    prompt = tokenize_prompt(tokenizer, human, fmt)
    reply = _encode(tokenizer, " " + answer.strip()) + [tokenizer.eos_token_id]
    ids = prompt + reply
    if max_length is not None and len(ids) > max_length:
        raise ValueError(f"example of {len(ids)} text tokens exceeds max_length={max_length}; raise max_length "
                         "(truncating would cut the verdict)")
    return ids, [IGNORE_INDEX] * len(prompt) + reply


def pad_right(rows: Sequence[Sequence[int]], value: int) -> torch.Tensor:
    """Right-pad lists of ints into a ``[B, T]`` int64 tensor (``torch.nn.utils.rnn.pad_sequence``)."""
    return torch.nn.utils.rnn.pad_sequence([torch.as_tensor(list(r), dtype=torch.long) for r in rows],
                                           batch_first=True, padding_value=value)


def splice_video(text_embeds: torch.Tensor, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                 video_embeds: torch.Tensor, labels: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Replace each row's one placeholder by that row's ``L`` video embeddings (right-padded in and out).

    Args:
        text_embeds: ``(B, T, D)`` embeddings of ``input_ids`` (the placeholder's row is ignored).
        input_ids: ``(B, T)`` with exactly one :data:`VIDEO_TOKEN_INDEX` per row, right-padded.
        attention_mask: ``(B, T)`` 1 on real tokens.
        video_embeds: ``(B, L, D)``.
        labels: optional ``(B, T)``; video positions get :data:`IGNORE_INDEX`.

    Returns:
        ``(embeds (B, T+L-1, D), attention_mask (B, T+L-1), labels or None)``.
    """
    b, t, d = text_embeds.shape
    n_video = video_embeds.shape[1]
    is_video = input_ids == VIDEO_TOKEN_INDEX
    if not bool((is_video.sum(1) == 1).all()):
        raise ValueError(f"every row needs exactly one video placeholder; counts per row: {is_video.sum(1).tolist()}")
    pos = is_video.long().argmax(1, keepdim=True)  # (B, 1)
    j = torch.arange(t + n_video - 1, device=input_ids.device).expand(b, -1)  # (B, T')
    in_video = (j >= pos) & (j < pos + n_video)
    after = j >= pos + n_video
    # Source index into cat([text, video], dim=1): text j before, video T+(j-pos) inside, text j-L+1 after.
    src = torch.where(in_video, t + j - pos, torch.where(after, j - n_video + 1, j))
    embeds = torch.cat([text_embeds, video_embeds.to(text_embeds.dtype)], 1).gather(1, src[..., None].expand(-1, -1, d))
    ones = torch.ones(b, n_video, dtype=attention_mask.dtype, device=attention_mask.device)
    mask = torch.cat([attention_mask, ones], 1).gather(1, src)
    if labels is not None:
        ignore = torch.full((b, n_video), IGNORE_INDEX, dtype=labels.dtype, device=labels.device)
        labels = torch.cat([labels, ignore], 1).gather(1, src)
    return embeds, mask, labels


def to_left_padding(embeds: torch.Tensor, attention_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move right padding to the left (batched generation appends after each row's last real token)."""
    b, t, d = embeds.shape
    shift = t - attention_mask.sum(1, keepdim=True)  # (B, 1)
    src = (torch.arange(t, device=embeds.device).expand(b, -1) - shift) % t
    return embeds.gather(1, src[..., None].expand(-1, -1, d)), attention_mask.gather(1, src)

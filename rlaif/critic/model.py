"""CriticGPT (seed §3.2): frames -> frozen vision encoder -> trained projector -> video tokens spliced into
the prompt of a frozen language model adapted with LoRA.

The pieces are plain modules so that both backbones go through this one path:

* a *vision tower*: ``pixels`` uint8 ``(N, 3, H, W)`` -> patch grid ``(N, h, w, C)``
  (:class:`CLIPVisionTower` around a transformers CLIP encoder, or the compact
  CNN of :mod:`rlaif.critic.compact`);
* :class:`VideoProjector`: pools each frame's grid to ``tokens_per_frame``
  tokens, projects them to the LM width (LLaVA's ``mlp2x_gelu``, or the
  checkpoint's own projector), adds a learned frame-position embedding and puts a
  learned marker before each trajectory:
  ``[T1] f1 f2 ... fK [T2] f1 ... fK`` -> ``2 * (1 + K * tokens_per_frame)`` tokens;
* a transformers causal LM that accepts ``inputs_embeds`` (LLaVA's
  ``LlavaForConditionalGeneration`` itself, or a compact ``LlamaForCausalLM``).

Frozen: the vision tower and the LM's base weights. Trained: the projector (with
markers and frame positions) and the LoRA adapters.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from rlaif.utils.image import CLIP_MEAN, CLIP_STD
from rlaif.critic.lora import LoRAConfig, apply_lora, lora_state_dict, parameter_report
from rlaif.critic.splice import ChatFormat, IGNORE_INDEX, pad_right, splice_video, to_left_padding, tokenize_example, tokenize_prompt

__all__ = ["CLIPVisionTower", "VideoProjector", "CriticGPT", "mlp2x_gelu"]



def mlp2x_gelu(in_dim: int, out_dim: int) -> nn.Module:
    """LLaVA-1.5's projector: Linear -> GELU -> Linear."""
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.GELU(), nn.Linear(out_dim, out_dim))


class CLIPVisionTower(nn.Module):
    """A transformers CLIP vision encoder as a frozen patch-grid extractor (LLaVA's tower).

    Resizes uint8 frames to the encoder's resolution, normalises with CLIP's
    statistics, takes ``hidden_states[feature_layer]`` (LLaVA-1.5: -2) and drops CLS.

    Args:
        model: a ``CLIPVisionModel`` (e.g. ``LlavaForConditionalGeneration.model.vision_tower``).

    Keyword Args:
        feature_layer: which hidden state to read.
    """

    def __init__(self, model: nn.Module, *, feature_layer: int = -2) -> None:
        super().__init__()
        self.model = model
        self.feature_layer = feature_layer
        cfg = model.config
        self.image_size = int(cfg.image_size)
        self.grid = self.image_size // int(cfg.patch_size)
        self.hidden_size = int(cfg.hidden_size)
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:  # (N, 3, H, W) uint8 -> (N, g, g, C)
        x = pixels.float() / 255.0
        if x.shape[-1] != self.image_size or x.shape[-2] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bicubic", align_corners=False)
        x = ((x - self.mean) / self.std).to(next(self.model.parameters()).dtype)  # the tower's own dtype
        hidden = self.model(pixel_values=x, output_hidden_states=True).hidden_states[self.feature_layer]
        n = hidden.shape[0]
        return hidden[:, 1:].reshape(n, self.grid, self.grid, self.hidden_size)


class VideoProjector(nn.Module):
    """Frame grids of a trajectory pair -> the LM's video tokens (see the module docstring).

    Args:
        projector: maps ``C`` (vision width) -> ``D`` (LM width), applied per token.
        lm_dim: ``D``.

    Keyword Args:
        tokens_per_frame: pooled tokens per frame (a square: 1, 4, 9, 16, ...).
        max_frames: frames per trajectory the position embedding covers.
        init_std: scale of the markers' and positions' initialisation (about the LM embeddings' scale).
    """

    def __init__(self, projector: nn.Module, lm_dim: int, *, tokens_per_frame: int = 4, max_frames: int = 16,
                 init_std: float = 0.02) -> None:
        super().__init__()
        side = math.isqrt(tokens_per_frame)
        if side * side != tokens_per_frame:
            raise ValueError(f"tokens_per_frame must be a square (1, 4, 9, 16, ...), got {tokens_per_frame}")
        self.projector = projector
        self.pool_side = side
        self.tokens_per_frame = tokens_per_frame
        self.max_frames = max_frames
        self.frame_pos = nn.Parameter(torch.randn(max_frames, lm_dim) * init_std)
        self.markers = nn.Parameter(torch.randn(2, lm_dim) * init_std)
        # Feature standardisation (identity unless set): saved with the projector.
        self.register_buffer("feature_mean", torch.zeros(()))
        self.register_buffer("feature_std", torch.ones(()))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("feature_mean", "feature_std"):  # their shape (C,) is known only once set
            if prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name], device=self.frame_pos.device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @torch.no_grad()
    def set_feature_stats(self, features: torch.Tensor) -> None:
        """Standardise pooled features ``(..., C)`` per channel with these statistics before projecting.

        Frames of one scene differ little (the arm and objects are a small part
        of the image), so raw features are nearly constant across samples and
        the LM's RMSNorm washes the difference out; centring on the training
        set's mean and scaling by its spread makes what varies dominate.
        """
        flat = features.reshape(-1, features.shape[-1]).float()
        self.feature_mean = flat.mean(0).to(self.frame_pos.device)
        self.feature_std = flat.std(0).clamp(min=1e-4).to(self.frame_pos.device)

    def num_tokens(self, frames_per_trajectory: int) -> int:
        return 2 * (1 + frames_per_trajectory * self.tokens_per_frame)

    def pool(self, grid: torch.Tensor) -> torch.Tensor:  # (..., h, w, C) -> (..., P, C)
        lead, (h, w, c) = grid.shape[:-3], grid.shape[-3:]
        x = grid.reshape(-1, h, w, c).permute(0, 3, 1, 2)
        x = F.adaptive_avg_pool2d(x.float(), self.pool_side).flatten(2).transpose(1, 2)
        return x.reshape(*lead, self.tokens_per_frame, c)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``features`` pooled ``(B, n, K, P, C)``, n = 2 (a pair) or 1 (one trajectory) -> ``(B, n * (1 + K * P), D)``."""
        b, n, k, p, _ = features.shape
        if not 1 <= n <= self.markers.shape[0]:
            raise ValueError(f"expected 1 or 2 trajectories per sample, got {n}")
        if k > self.max_frames:
            raise ValueError(f"{k} frames per trajectory but the projector covers max_frames={self.max_frames}")
        w = next(self.projector.parameters())
        features = (features.float() - self.feature_mean) / self.feature_std
        tokens = self.projector(features.to(w.dtype))  # (B, n, K, P, D)
        tokens = tokens + self.frame_pos[:k].to(tokens.dtype)[None, None, :, None, :]
        tokens = tokens.reshape(b, n, k * p, -1)
        markers = self.markers[:n].to(tokens.dtype)[None, :, None, :].expand(b, -1, -1, -1)  # (B, n, 1, D)
        return torch.cat([markers, tokens], 2).reshape(b, n * (1 + k * p), -1)


class CriticGPT(nn.Module):
    """The video critic: ``frames (B, 2, K, 3, H, W)`` + a prompt -> the assistant's analysis and verdict.

    Args:
        vision: the frozen vision tower (``(N, 3, H, W)`` uint8 -> ``(N, h, w, C)``).
        projector: a :class:`VideoProjector` (trained).
        lm: a transformers causal LM accepting ``inputs_embeds`` (its base weights frozen).
        tokenizer: the LM's tokenizer (``bos``/``eos``/``pad`` set).

    Keyword Args:
        lora_root: the module LoRA is applied to (default ``lm``; for a LLaVA
            checkpoint, its language model, so the vision tower gets no adapter).
        lora: adapter settings; ``None`` leaves the LM without adapters (zero-shot).
        chat: the conversation template.
        name: recorded as the labeller's provenance.

    Examples:
        >>> from rlaif.critic.checkpoint import load_run_critic
        >>> critic = load_run_critic("runs/critic")                    # doctest: +SKIP
        >>> critic.generate([prompt], frames=frames)[0]                # doctest: +SKIP
        'Trajectory 1 completes the task ... Answer: 1'
    """

    def __init__(self, vision: nn.Module, projector: VideoProjector, lm: nn.Module, tokenizer, *,
                 lora_root: nn.Module | None = None, lora: LoRAConfig | None = LoRAConfig(),
                 chat: ChatFormat = ChatFormat(), name: str = "criticgpt") -> None:
        super().__init__()
        self.vision = vision
        self.projector = projector
        self.lm = lm
        self.tokenizer = tokenizer
        self.chat = chat
        self.name = name
        for p in self.vision.parameters():
            p.requires_grad_(False)
        for p in self.lm.parameters():
            p.requires_grad_(False)
        for p in self.projector.parameters():  # trained, even when it lives inside the checkpoint's LM (LLaVA)
            p.requires_grad_(True)
        self.vision.eval()
        self.lora_names = apply_lora(lora_root if lora_root is not None else lm, lora) if lora is not None else []
        if tokenizer.pad_token_id is None:
            raise ValueError("the tokenizer needs a pad token (set tokenizer.pad_token)")

    # ------------------------------------------------------------ pieces
    def train(self, mode: bool = True) -> "CriticGPT":
        super().train(mode)
        self.vision.eval()  # frozen: no dropout / statistics updates
        return self

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """What fine-tuning changes: the projector (markers, positions) and the LoRA adapters."""
        state = {f"projector.{k}": v for k, v in self.projector.state_dict().items()}
        state.update({f"lm.{k}": v for k, v in lora_state_dict(self.lm).items()})
        return state

    def load_trainable_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        expected = set(self.trainable_state_dict())
        missing, unexpected = expected - set(state), set(state) - expected
        if missing or unexpected:
            raise KeyError(f"checkpoint does not fit this critic: missing {sorted(missing)[:4]}, unexpected "
                           f"{sorted(unexpected)[:4]}; was it trained with another backbone, LoRA or projector?")
        self.load_state_dict(state, strict=False)

    def parameter_report(self) -> dict[str, int | float]:
        return parameter_report(self)

    @torch.no_grad()
    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """``(B, 2, K, 3, H, W)`` uint8 -> pooled frozen features ``(B, 2, K, P, C)`` (cacheable: no grad)."""
        if frames.dtype != torch.uint8 or frames.dim() != 6 or frames.shape[3] != 3:
            raise ValueError(f"frames must be uint8 (B, 2, K, 3, H, W), got {frames.dtype} {tuple(frames.shape)}")
        b, two, k = frames.shape[:3]
        device = next(self.projector.parameters()).device
        grid = self.vision(frames.reshape(b * two * k, *frames.shape[3:]).to(device))
        return self.projector.pool(grid).reshape(b, two, k, self.projector.tokens_per_frame, -1)

    def _embed(self, input_ids: torch.Tensor, attention_mask: torch.Tensor, features: torch.Tensor,
               labels: torch.Tensor | None = None):
        video = self.projector(features)
        text = self.lm.get_input_embeddings()(input_ids.clamp(min=0))
        return splice_video(text, input_ids, attention_mask, video, labels)

    # --------------------------------------------------------- training
    def tokenize(self, prompts: Sequence[str], answers: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        """Right-padded ``input_ids``/``attention_mask`` (+ ``labels`` when answers are given)."""
        if answers is None:
            rows = [tokenize_prompt(self.tokenizer, p, self.chat) for p in prompts]
            labels = None
        else:
            pairs = [tokenize_example(self.tokenizer, p, a, self.chat) for p, a in zip(prompts, answers)]
            rows, labels = [r for r, _ in pairs], [lab for _, lab in pairs]
        ids = pad_right(rows, self.tokenizer.pad_token_id)
        mask = pad_right([[1] * len(r) for r in rows], 0)
        out = {"input_ids": ids, "attention_mask": mask}
        if labels is not None:
            out["labels"] = pad_right(labels, IGNORE_INDEX)
        return out

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor, labels: torch.Tensor,
                features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(sum of answer-token cross-entropies, number of answer tokens)``.

        Sums rather than a mean, so micro-batches and data-parallel ranks
        average exactly over the tokens of the whole batch. Labels are shifted
        inside, as transformers does.
        """
        embeds, mask, labels = self._embed(input_ids, attention_mask, features, labels)
        logits = self.lm(inputs_embeds=embeds, attention_mask=mask).logits  # (B, T', V)
        target = labels[:, 1:].flatten()
        total = F.cross_entropy(logits[:, :-1].flatten(0, 1).float(), target, ignore_index=IGNORE_INDEX,
                                reduction="sum")
        return total, (target != IGNORE_INDEX).sum()

    # -------------------------------------------------------- inference
    @torch.no_grad()
    def choice_logits(self, prompts: Sequence[str], continuations: Sequence[str], choices: Sequence[str], *,
                      frames: torch.Tensor | None = None, features: torch.Tensor | None = None) -> torch.Tensor:
        """Next-token log-probabilities ``(B, len(choices))`` of each choice after prompt + continuation.

        A choice is scored by its first token after the continuation (``" 1"``
        and ``" 2"`` are single tokens for the verdict); used to force a binary
        verdict, as Table 1's protocol prompts for one.
        """
        if features is None:
            features = self.encode_frames(frames)
        device = next(self.projector.parameters()).device
        rows, choice_ids = [], []
        for p, c in zip(prompts, continuations):
            prompt = tokenize_prompt(self.tokenizer, p, self.chat)
            cont = self.tokenizer(" " + c.strip(), add_special_tokens=False)["input_ids"]
            rows.append(prompt + cont)
            ids = []
            for choice in choices:
                full = self.tokenizer(" " + c.strip() + choice, add_special_tokens=False)["input_ids"]
                if full[:len(cont)] != cont or len(full) == len(cont):
                    raise ValueError(f"choice {choice!r} does not tokenize as a continuation of {c[-30:]!r}")
                ids.append(full[len(cont)])
            if len(set(ids)) != len(ids):
                raise ValueError(f"choices {list(choices)} share their first token after {c[-30:]!r} (ids {ids}): "
                                 "the tokenizer must encode each as its own token (a larger BPE vocabulary)")
            choice_ids.append(ids)
        ids = pad_right(rows, self.tokenizer.pad_token_id)
        mask = pad_right([[1] * len(r) for r in rows], 0)
        embeds, mask, _ = self._embed(ids.to(device), mask.to(device), features.to(device))
        logits = self.lm(inputs_embeds=embeds, attention_mask=mask).logits  # (B, T', V)
        last = logits[torch.arange(len(rows), device=device), mask.sum(1) - 1].float().log_softmax(-1)
        return last.gather(1, torch.tensor(choice_ids, device=device))


    @torch.no_grad()
    def generate(self, prompts: Sequence[str], *, frames: torch.Tensor | None = None,
                 features: torch.Tensor | None = None, max_new_tokens: int = 160, **generate_kwargs) -> list[str]:
        """Greedy replies for a batch (left-padded, KV-cached, through transformers' ``generate``).

        ``generate_kwargs`` go to ``generate`` (e.g. ``min_new_tokens`` for benchmarks).
        """
        if features is None:
            if frames is None:
                raise ValueError("give frames or features")
            features = self.encode_frames(frames)
        if len(prompts) != features.shape[0]:
            raise ValueError(f"{len(prompts)} prompts for {features.shape[0]} trajectory pairs")
        device = next(self.projector.parameters()).device
        enc = self.tokenize(prompts)
        embeds, mask, _ = self._embed(enc["input_ids"].to(device), enc["attention_mask"].to(device), features.to(device))
        embeds, mask = to_left_padding(embeds, mask)
        was_training = self.training
        self.eval()
        try:
            out = self.lm.generate(inputs_embeds=embeds, attention_mask=mask,
                                   max_new_tokens=max_new_tokens, do_sample=False,
                                   pad_token_id=self.tokenizer.pad_token_id, eos_token_id=self.tokenizer.eos_token_id,
                                   **generate_kwargs)
        finally:
            self.train(was_training)
        return self.tokenizer.batch_decode(out, skip_special_tokens=True)

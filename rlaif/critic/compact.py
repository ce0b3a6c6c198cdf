"""The compact backbones: what a 2-core CPU can train when no pretrained model can be downloaded.

LLaVA-1.5 starts from a CLIP encoder pretrained on image-text pairs and a
Vicuna LM pretrained on text; neither can be fetched here. The compact route
keeps the *structure* of that recipe and builds each frozen part from data we
have, with supervision that costs nothing:

1. **Vision encoder** (:class:`CompactVisionEncoder`, a small CNN giving a
   patch grid like CLIP's): pretrained to regress the simulator's god's-eye
   state from a single frame — success, dense reward, the six info signals,
   hand and object position (:func:`vision_targets`) — on the fine-tuning
   tasks' trajectories only. This is the "free supervision" analogue of CLIP's
   pretraining: it learns what in a frame matters for manipulation.
2. **Tokenizer** (:func:`train_tokenizer`): byte-level BPE fitted with the
   ``tokenizers`` library to the training split's text only (byte fallback
   covers any word of a new task's goal).
3. **Language model**: a small transformers ``LlamaForCausalLM`` (the same
   class family as Vicuna), pretrained as a plain LM on the training split's
   conversations with the video removed (:func:`pretrain_lm`), so it knows the
   language and the answer format but has never seen a video.

Both are then frozen and fine-tuned exactly as the paper's critic: LoRA on the
LM's projections plus the trained projector (:mod:`recipes.finetune`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm.auto import tqdm

from rlaif.critic.lora import LoRAConfig
from rlaif.critic.model import CriticGPT, VideoProjector, mlp2x_gelu
from rlaif.critic.splice import ChatFormat
from rlaif.data.templates import VIDEO_TOKEN

__all__ = [
    "CompactConfig",
    "CompactVisionEncoder",
    "train_tokenizer",
    "build_compact_lm",
    "vision_targets",
    "pretrain_vision",
    "pretrain_lm",
    "lm_pretraining_text",
    "caption_examples",
    "pretrain_multimodal",
    "save_compact_backbone",
    "load_compact_critic",
]

SPECIAL_TOKENS = ("<pad>", "<s>", "</s>", "<unk>")


@dataclass
class CompactConfig:
    """Sizes of the compact backbones."""

    vision_channels: int = 32
    """Channels of the CNN's first layers."""
    vision_dim: int = 128
    """Width C of the encoder's patch features."""
    lm_dim: int = 128
    """Hidden width of the LM."""
    lm_layers: int = 4
    lm_heads: int = 4
    lm_ffn: int = 384
    """MLP width of the LM."""
    vocab_size: int = 2048
    """BPE vocabulary (byte-level; the dataset's text needs about 1-2K)."""
    max_positions: int = 1024
    """LM context: prompt (~150 tokens) + video (2 * (1 + K * P)) + answer (~120)."""


class CompactVisionEncoder(nn.Module):
    """uint8 frames ``(N, 3, H, W)`` -> patch grid ``(N, H/8, W/8, C)`` (three stride-2 stages).

    Args:
        channels: width of the first stage (doubled at the second).
        dim: output width ``C``.
    """

    def __init__(self, channels: int = 32, dim: int = 128) -> None:
        super().__init__()
        c = channels

        def block(i: int, o: int, stride: int) -> list[nn.Module]:
            return [nn.Conv2d(i, o, 3, stride=stride, padding=1), nn.GroupNorm(8, o), nn.GELU()]

        self.net = nn.Sequential(*block(3, c, 2), *block(c, c, 1), *block(c, 2 * c, 2), *block(2 * c, 2 * c, 1),
                                 *block(2 * c, dim, 2), nn.Conv2d(dim, dim, 1))
        self.hidden_size = dim
        self.config = {"channels": channels, "dim": dim}

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = pixels.float() / 255.0 - 0.5
        return self.net(x).permute(0, 2, 3, 1)  # (N, h, w, C)


# ----------------------------------------------------------------- tokenizer
def train_tokenizer(texts: Iterable[str], vocab_size: int = 2048):
    """A byte-level BPE ``PreTrainedTokenizerFast`` fitted to ``texts`` (with ``<s> </s> <pad> <unk>``)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(texts, trainer=trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<s>", eos_token="</s>", pad_token="<pad>",
                                   unk_token="<unk>")


def build_compact_lm(tokenizer, config: CompactConfig = CompactConfig()):
    """A randomly initialised ``LlamaForCausalLM`` sized by ``config`` for ``tokenizer``."""
    from transformers import LlamaConfig, LlamaForCausalLM

    lm_config = LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=config.lm_dim, intermediate_size=config.lm_ffn,
        num_hidden_layers=config.lm_layers, num_attention_heads=config.lm_heads,
        num_key_value_heads=config.lm_heads, max_position_embeddings=config.max_positions,
        bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id, tie_word_embeddings=True,
    )
    return LlamaForCausalLM(lm_config)


# -------------------------------------------------------- vision pretraining
def vision_targets(episodes: Iterable) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames and their god's-eye targets from stored episodes (``TrajectoryStore.load`` TensorDicts).

    Targets per frame (14): success, dense reward / 10, the six info signals
    (``obj_to_target`` clipped at 1), hand xyz, gripper opening, object xyz.
    """
    from rlaif.envs.metaworld import INFO_KEYS
    from rlaif.reward.pairs import frames_with_info

    frames, targets = [], []
    for ep in episodes:
        fw = frames_with_info(ep)
        steps = ep["frames"]["step"]
        t = steps[steps > 0].long()
        obs = ep["steps"]["next", "observation"][t - 1][:, :7].float()
        nxt = fw["next"]
        info = [nxt["info", k].float() for k in INFO_KEYS]
        info = [x.clamp(max=1.0) if k == "obj_to_target" else x for k, x in zip(INFO_KEYS, info)]
        targets.append(torch.cat([nxt["success"].float(), nxt["env_reward"].float() / 10.0, *info, obs], -1))
        frames.append(fw["pixels"])
    if not frames:
        raise ValueError("no episodes to pretrain the vision encoder on")
    return torch.cat(frames), torch.cat(targets)


def pretrain_vision(encoder: CompactVisionEncoder, frames: torch.Tensor, targets: torch.Tensor, *,
                    steps: int = 1500, batch_size: int = 64, lr: float = 2e-3, seed: int = 0,
                    progress: bool = True) -> list[float]:
    """Fit ``encoder`` + a throw-away linear head to standardised ``targets`` (MSE); returns the loss curve.

    Light augmentation (random shifts of up to 4 pixels) keeps the features from
    memorising exact frames.
    """
    g = torch.Generator().manual_seed(seed)
    mean, std = targets.mean(0), targets.std(0).clamp(min=1e-3)
    z = (targets - mean) / std
    head = nn.Linear(encoder.hidden_size, targets.shape[1])
    opt = torch.optim.AdamW(list(encoder.parameters()) + list(head.parameters()), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    losses = []
    encoder.train()
    for _ in tqdm(range(steps), desc="pretrain vision", disable=not progress):
        idx = torch.randint(len(frames), (batch_size,), generator=g)
        x = frames[idx]
        pad = 4
        x = F.pad(x.float(), (pad,) * 4, mode="replicate")
        dx, dy = torch.randint(0, 2 * pad + 1, (2,), generator=g).tolist()
        x = x[..., dy: dy + frames.shape[-2], dx: dx + frames.shape[-1]].round().to(torch.uint8)
        pred = head(encoder(x).mean((1, 2)))
        loss = F.mse_loss(pred, z[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    encoder.eval()
    return losses


# ------------------------------------------------------------ LM pretraining
def lm_pretraining_text(entries: Iterable[dict], chat: ChatFormat = ChatFormat()) -> list[str]:
    """The conversations of dataset entries as plain text, video placeholder removed."""
    out = []
    for e in entries:
        human, gpt = e["conversations"][0]["value"], e["conversations"][1]["value"]
        human = " ".join(human.replace(VIDEO_TOKEN, " ").split())
        out.append(f"{chat.prompt(human)} {gpt.strip()}")
    return out


def pretrain_lm(lm, tokenizer, texts: Sequence[str], *, steps: int = 1500, batch_size: int = 16, lr: float = 1e-3,
                seed: int = 0, progress: bool = True) -> list[float]:
    """Next-token pretraining of ``lm`` on ``texts`` (each text one sequence, EOS appended)."""
    g = torch.Generator().manual_seed(seed)
    rows = [[tokenizer.bos_token_id] + tokenizer(t, add_special_tokens=False)["input_ids"] + [tokenizer.eos_token_id]
            for t in texts]
    limit = lm.config.max_position_embeddings
    if max(len(r) for r in rows) > limit:
        raise ValueError(f"a pretraining text has {max(len(r) for r in rows)} tokens > the LM's context {limit}")
    opt = torch.optim.AdamW([p for p in lm.parameters() if p.requires_grad], lr=lr, weight_decay=0.01)
    warmup = max(1, steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / steps))))
    losses = []
    lm.train()
    for _ in tqdm(range(steps), desc="pretrain LM", disable=not progress):
        idx = torch.randint(len(rows), (batch_size,), generator=g).tolist()
        batch = [rows[i] for i in idx]
        t = max(len(r) for r in batch)
        ids = torch.full((batch_size, t), tokenizer.pad_token_id)
        labels = torch.full((batch_size, t), -100)
        mask = torch.zeros(batch_size, t, dtype=torch.long)
        for i, r in enumerate(batch):
            ids[i, : len(r)] = torch.tensor(r)
            labels[i, : len(r)] = torch.tensor(r)
            mask[i, : len(r)] = 1
        loss = lm(input_ids=ids, attention_mask=mask, labels=labels).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(lm.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    lm.eval()
    return losses


# ------------------------------------------------- multimodal pretraining
CAPTION_PROMPT = ("{video}\nThis video shows one robot trajectory. Describe how well the robot performs. "
                  "Its goal is to {goal}.")


def caption_examples(entries: Sequence[dict], seed: int = 0) -> list[tuple[int, int, str, str]]:
    """Single-trajectory captions of dataset entries: ``(entry index, trajectory 0/1, prompt, caption)``.

    The caption is the dataset's own description of that trajectory (the
    sentence of its analysis, rendered from its god's-eye outcome), so stage 1
    teaches the LM to read video tokens on a *different* task than the critic's
    pairwise judgement, as LLaVA's captioning stage precedes its instruction tuning.
    """
    import random

    from rlaif.data.outcome import SegmentOutcome
    from rlaif.data.templates import _describe
    from rlaif.envs.tasks import get_task

    rng = random.Random(seed)
    out = []
    for i, e in enumerate(entries):
        task = get_task(e["task"])
        for k in (0, 1):
            caption = _describe(1, SegmentOutcome(**e["outcomes"][k]), task, rng, {})
            out.append((i, k, CAPTION_PROMPT.format(video=VIDEO_TOKEN, goal=task.goal), caption))
    return out


def pretrain_multimodal(critic: CriticGPT, features: torch.Tensor, entries: Sequence[dict], *, steps: int = 400,
                        batch_size: int = 32, lr: float = 1e-3, seed: int = 0, progress: bool = True) -> dict:
    """Stage 1, the compact analogue of LLaVA-1.5's pretraining: LM + projector trained on video captions.

    ``critic`` has no adapters; its LM is unfrozen here and frozen again at the
    end. ``features``: the frozen tower's pooled features of ``entries``
    ``(N, 2, K, P, C)``. Returns the loss curve and the check of whether the LM
    reads the video, on captions of episodes held out of this stage: caption
    loss with each caption's own video vs. another caption's video (a gap > 0
    means the video is used).
    """
    examples = caption_examples(entries, seed)
    g = torch.Generator().manual_seed(seed)
    # Hold out whole episodes (a tenth, at least one) for the video check, so it measures reading, not recall.
    episodes = sorted({e["episodes"][k] for e in entries for k in (0, 1)})
    held = {episodes[i] for i in torch.randperm(len(episodes), generator=g)[:max(1, len(episodes) // 10)].tolist()}
    on_held = [entries[i]["episodes"][k] in held for i, k, _, _ in examples]
    check = [x for x, h in zip(examples, on_held) if h][:64]
    train = [x for x, h in zip(examples, on_held) if not h]
    if not check or not train:
        raise ValueError(f"need captions on held-out and on training episodes; got {len(check)} and {len(train)} "
                         f"from {len(episodes)} episodes (build a larger dataset)")
    for p in critic.lm.parameters():
        p.requires_grad_(True)
    params = [p for p in critic.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    warmup = max(1, steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / steps))))

    def batch_loss(items, shuffle_video: bool = False) -> torch.Tensor:
        enc = critic.tokenize([x[2] for x in items], [x[3] for x in items])
        idx = torch.tensor([x[0] for x in items])
        traj = torch.tensor([x[1] for x in items])
        if shuffle_video:
            idx, traj = idx.roll(1), traj.roll(1)
        feats = features[idx, traj].unsqueeze(1)  # (B, 1, K, P, C)
        total, count = critic(enc["input_ids"], enc["attention_mask"], enc["labels"], feats)
        return total / count

    losses = []
    critic.train()
    for _ in tqdm(range(steps), desc="pretrain video-LM", disable=not progress):
        items = [train[i] for i in torch.randint(len(train), (batch_size,), generator=g).tolist()]
        loss = batch_loss(items)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    critic.eval()
    with torch.no_grad():
        own = float(batch_loss(check))
        other = float(batch_loss(check, shuffle_video=True))
    for p in critic.lm.parameters():
        p.requires_grad_(False)
    return {"losses": losses, "check_loss_own_video": own, "check_loss_other_video": other,
            "video_gap": other - own, "captions": len(train)}


# ---------------------------------------------------------------- save / load
def save_compact_backbone(path: str | Path, encoder: CompactVisionEncoder, lm, tokenizer,
                          extra: dict | None = None, projector: VideoProjector | None = None) -> Path:
    """``path/vision.safetensors`` + ``vision.json``, ``path/lm/`` and ``path/tokenizer/`` (save_pretrained),
    and the stage-1 projector ``path/projector.safetensors`` when given."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if projector is not None:
        save_file({k: v.detach().contiguous() for k, v in projector.state_dict().items()},
                  str(path / "projector.safetensors"))
    save_file({k: v.contiguous() for k, v in encoder.state_dict().items()}, str(path / "vision.safetensors"))
    (path / "vision.json").write_text(json.dumps({**encoder.config, **(extra or {})}, indent=2))
    lm.save_pretrained(path / "lm")
    tokenizer.save_pretrained(path / "tokenizer")
    return path


def load_compact_critic(path: str | Path, *, tokens_per_frame: int = 4, max_frames: int = 16,
                        lora: LoRAConfig | None = LoRAConfig(), seed: int = 0) -> CriticGPT:
    """A :class:`CriticGPT` on the compact backbones saved in ``path``.

    The projector starts from the backbone's stage-1 projector when there is
    one (as CriticGPT starts from LLaVA-1.5's), else fresh; adapters are fresh.
    """
    from transformers import LlamaForCausalLM, PreTrainedTokenizerFast

    path = Path(path)
    for name in ("vision.safetensors", "vision.json", "lm", "tokenizer"):
        if not (path / name).exists():
            raise FileNotFoundError(f"{path} is not a compact critic backbone: {name} is missing "
                                    "(make one with `rlaif finetune --backbone compact`)")
    meta = json.loads((path / "vision.json").read_text())
    encoder = CompactVisionEncoder(channels=meta["channels"], dim=meta["dim"])
    encoder.load_state_dict(load_file(str(path / "vision.safetensors")))
    lm = LlamaForCausalLM.from_pretrained(path / "lm")
    tokenizer = PreTrainedTokenizerFast.from_pretrained(path / "tokenizer")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)  # projector and adapter initialisation
        projector = VideoProjector(mlp2x_gelu(encoder.hidden_size, lm.config.hidden_size), lm.config.hidden_size,
                                   tokens_per_frame=tokens_per_frame, max_frames=max_frames,
                                   init_std=float(lm.get_input_embeddings().weight.detach().std()))
        if (path / "projector.safetensors").exists():
            projector.load_state_dict(load_file(str(path / "projector.safetensors")))
        return CriticGPT(encoder, projector, lm, tokenizer, lora=lora, name=f"criticgpt-compact:{path.name}")

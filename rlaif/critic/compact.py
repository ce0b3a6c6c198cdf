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
LM's projections plus the trained projector (:mod:`rlaif_recipes.finetune`).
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
from transformers import get_cosine_schedule_with_warmup

from rlaif.critic.lora import LoRAConfig
from rlaif.critic.model import CriticGPT, VideoProjector, mlp2x_gelu
from rlaif.critic.splice import IGNORE_INDEX, ChatFormat, pad_right
from rlaif.data.templates import VIDEO_TOKEN
from rlaif.utils.image import RandomShiftsAug, random_colour

__all__ = [
    "CompactConfig",
    "CompactVisionEncoder",
    "VisionEnsemble",
    "build_vision_encoder",
    "train_tokenizer",
    "build_compact_lm",
    "VISION_TARGETS",
    "VisionHead",
    "vision_target_weights",
    "VISION_WEIGHTINGS",
    "weights_for",
    "vision_targets",
    "evaluate_vision",
    "pretrain_vision",
    "pretrain_lm",
    "lm_pretraining_text",
    "FRAME_WORDS",
    "frame_transcript",
    "caption_examples",
    "pretrain_multimodal",
    "save_compact_backbone",
    "load_vision_head",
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


class VisionEnsemble(nn.Module):
    """Several :class:`CompactVisionEncoder` s, pretrained from different seeds, as one tower: their patch grids
    concatenated along the feature axis, ``(N, h, w, sum C)``.

    The compact vision stage's transfer to unseen tasks varies with its seed as much as the whole critic does;
    concatenating the features of seeds was meant to average that spread out for any linear reader after it
    (the projector's first layer, the probe), at the cost of one more encoder pass per member. Measured on held-out
    training tasks (2026-12-17, ``benchmarks/results/vision_transfer_ens_s*.json``): +0.007 on the linear probe over
    one centred encoder at two seeds, +0.03 on training pairs; an option, off in the presets.
    """

    def __init__(self, members: Sequence[CompactVisionEncoder]) -> None:
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 encoders, got {len(members)}")
        self.members = nn.ModuleList(members)
        self.hidden_size = sum(m.hidden_size for m in members)
        self.config = {**members[0].config, "members": len(members)}

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return torch.cat([m(pixels) for m in self.members], -1)


def build_vision_encoder(config: dict) -> CompactVisionEncoder | VisionEnsemble:
    """The (untrained) tower a backbone's ``vision.json`` describes: ``channels``, ``dim``, ``members`` (default 1)."""
    members = int(config.get("members", 1))
    if members < 1:
        raise ValueError(f"vision.json: members must be >= 1, got {members}")
    make = lambda: CompactVisionEncoder(channels=config["channels"], dim=config["dim"])  # noqa: E731
    return make() if members == 1 else VisionEnsemble([make() for _ in range(members)])


# ----------------------------------------------------------------- tokenizer
def train_tokenizer(texts: Iterable[str], vocab_size: int = 2048, extra_tokens: Sequence[str] = ()):
    """A byte-level BPE ``PreTrainedTokenizerFast`` fitted to ``texts`` (with ``<s> </s> <pad> <unk>`` and
    ``extra_tokens`` as unsplittable special tokens)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS) + list(extra_tokens),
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
VISION_TARGETS = ("success", "progress", "near_object", "grasp_success", "grasp_reward", "in_place_reward",
                  "obj_to_target", "unscaled_reward", "hand_x", "hand_y", "hand_z", "gripper", "obj_x", "obj_y",
                  "obj_z")
"""Per-frame targets of :func:`vision_targets`, in column order (then Meta-World's six info signals, hand xyz,
gripper opening, object xyz)."""


def vision_target_weights(success: float = 4.0, progress: float = 4.0, info: float = 0.5,
                          positions: float = 0.25) -> torch.Tensor:
    """Loss weights over :data:`VISION_TARGETS` (success, progress, the six info signals, seven positions)."""
    return torch.tensor([success, progress] + [info] * 6 + [positions] * 7)


VISION_WEIGHTINGS: dict[str, dict | None] = {
    "rule": {},
    "uniform": None,
    "positions": {"success": 1.0, "progress": 1.0, "positions": 4.0},
}
"""Named loss weightings of the vision pretraining (:func:`weights_for`): ``rule`` (success and progress 4x, the
info signals 0.5x, positions 0.25x: what the preference rule reads), ``uniform`` (every target alike) and
``positions`` (the hand, gripper and object positions 4x, success and progress 1x: the rule weighting turned
round; the robot and its geometry are the same in every task, the look of a task's success is not)."""


def weights_for(weighting: str, n_targets: int = len(VISION_TARGETS)) -> torch.Tensor:
    """The loss weights of a named :data:`VISION_WEIGHTINGS` entry."""
    if weighting not in VISION_WEIGHTINGS:
        raise ValueError(f"vision weighting must be one of {sorted(VISION_WEIGHTINGS)}, got {weighting!r}")
    spec = VISION_WEIGHTINGS[weighting]
    return torch.ones(n_targets) if spec is None else vision_target_weights(**spec)


def vision_targets(episodes: Iterable, with_episode: bool = False):
    """Frames and their god's-eye targets from stored episodes (``TrajectoryStore.load`` TensorDicts).

    Targets per frame (:data:`VISION_TARGETS`): success, dense reward / 10, the
    six info signals (``obj_to_target`` clipped at 1), hand xyz, gripper
    opening, object xyz. ``with_episode``: also the episode number of each frame.
    """
    from rlaif.envs.metaworld import INFO_KEYS
    from rlaif.reward.pairs import frames_with_info

    frames, targets, owner = [], [], []
    for n, ep in enumerate(episodes):
        fw = frames_with_info(ep)
        steps = ep["frames"]["step"]
        t = steps[steps > 0].long()
        obs = ep["steps"]["next", "observation"][t - 1][:, :7].float()
        nxt = fw["next"]
        info = [nxt["info", k].float() for k in INFO_KEYS]
        info = [x.clamp(max=1.0) if k == "obj_to_target" else x for k, x in zip(INFO_KEYS, info)]
        targets.append(torch.cat([nxt["success"].float(), nxt["env_reward"].float() / 10.0, *info, obs], -1))
        frames.append(fw["pixels"])
        owner.append(torch.full((len(t),), n))
    if not frames:
        raise ValueError("no episodes to pretrain the vision encoder on")
    if with_episode:
        return torch.cat(frames), torch.cat(targets), torch.cat(owner)
    return torch.cat(frames), torch.cat(targets)


class VisionHead(nn.Module):
    """The pretraining head: pooled encoder features -> the targets, in their own units (kept for diagnostics)."""

    def __init__(self, dim: int, n_targets: int = len(VISION_TARGETS)) -> None:
        super().__init__()
        self.linear = nn.Linear(dim, n_targets)
        self.register_buffer("mean", torch.zeros(n_targets))
        self.register_buffer("std", torch.ones(n_targets))

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:  # standardised prediction
        return self.linear(pooled)

    def predict(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.linear(pooled) * self.std + self.mean

    @classmethod
    def average(cls, heads: Sequence["VisionHead"]) -> "VisionHead":
        """One head on a :class:`VisionEnsemble`'s concatenated features that predicts the mean of the members'
        heads (each fitted on its own member's features, with the same target statistics)."""
        k = len(heads)
        out = cls(sum(h.linear.in_features for h in heads), heads[0].linear.out_features)
        with torch.no_grad():
            out.linear.weight.copy_(torch.cat([h.linear.weight for h in heads], 1) / k)
            out.linear.bias.copy_(torch.stack([h.linear.bias for h in heads]).mean(0))
            out.mean.copy_(heads[0].mean)
            out.std.copy_(heads[0].std)
        return out


@torch.no_grad()
def evaluate_vision(encoder: CompactVisionEncoder, head: VisionHead, frames: torch.Tensor, targets: torch.Tensor,
                    batch_size: int = 256) -> dict[str, float]:
    """Held-out quality per target: success accuracy and balanced accuracy (at 0.5), R^2 for the others."""
    encoder.eval()
    pred = torch.cat([head.predict(encoder(frames[i:i + batch_size]).mean((1, 2)))
                      for i in range(0, len(frames), batch_size)])
    out: dict[str, float] = {"frames": int(len(frames))}
    truth = targets[:, 0] > 0.5
    said = pred[:, 0] > 0.5
    out["success_accuracy"] = float((said == truth).float().mean())
    rates = [float((said[truth == v] == v).float().mean()) for v in (True, False) if bool((truth == v).any())]
    out["success_balanced_accuracy"] = sum(rates) / len(rates)
    out["success_rate"] = float(truth.float().mean())
    for j, name in enumerate(VISION_TARGETS[1:], start=1):
        var = float(targets[:, j].var())
        out[f"{name}_r2"] = 1.0 - float(((pred[:, j] - targets[:, j]) ** 2).mean()) / var if var > 1e-8 else float("nan")
    return out


class _GradReverse(torch.autograd.Function):
    """Identity forward, gradient times ``-scale`` backward (DANN's gradient reversal layer)."""

    @staticmethod
    def forward(ctx, x, scale: float):
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return -ctx.scale * grad, None


def pretrain_vision(encoder: CompactVisionEncoder, frames: torch.Tensor, targets: torch.Tensor, *,
                    steps: int = 1500, batch_size: int = 64, lr: float = 2e-3, seed: int = 0,
                    weights: torch.Tensor | None = None, colour: float = 0.0,
                    groups: torch.Tensor | None = None, centre_groups: bool = False, adversary: float = 0.0,
                    ema: float = 0.0, pairs: tuple[torch.Tensor, torch.Tensor] | None = None,
                    pair_weight: float = 1.0, pair_batch: int = 8,
                    progress: bool = True) -> tuple[list[float], VisionHead]:
    """Fit ``encoder`` + a linear head to standardised ``targets`` (weighted MSE); returns the loss curve and head.

    ``weights`` over the targets (default :func:`vision_target_weights`). Light
    augmentation (random shifts of up to 4 pixels) keeps the features from
    memorising exact frames; ``colour > 0`` adds :func:`~rlaif.utils.image.random_colour`
    of that strength (permuted channels, gains), so that a task's colours stop being a cue for its success.

    ``groups`` (one integer per frame, its task) enables two ways of keeping task identity out of the
    features, for transfer to unseen tasks (a pair verdict compares two trajectories of one task, so only
    differences within a task matter):

    * ``centre_groups``: the targets are centred per task, so the share of the loss that recognising the
      task would explain (its mean success and progress) is gone;
    * ``adversary > 0``: a task classifier on the pooled features, trained through a gradient reversal
      (DANN, Ganin et al. 2016) of that weight, ramped in as in DANN, pushes the encoder to features from
      which the task cannot be read.

    ``ema > 0``: the encoder and head returned are the exponential moving average of the iterates with that
    decay (``torch.optim.swa_utils.AveragedModel``), not the last iterate, whose noise a short one-cycle
    schedule leaves large.

    ``pairs = (frames, verdicts)``: training pairs, uint8 ``(P, 2, K, 3, H, W)`` and their ground-truth verdicts
    ``(P,)`` in {1, 2} (ties left out), add the critic's own question to the objective: each step also draws
    ``pair_batch`` pairs and fits a Bradley–Terry head ``P(2 better) = sigmoid(w . (f2 - f1))`` on the per-frame
    pooled features (the linear probe's form), weighted ``pair_weight`` against the target loss. Each pair's two
    trajectories are swapped at random, so that the order cannot be a cue.
    """
    g = torch.Generator().manual_seed(seed)
    weights = vision_target_weights() if weights is None else weights
    if weights.shape != (targets.shape[1],):
        raise ValueError(f"weights of shape {tuple(weights.shape)} for {targets.shape[1]} targets")
    weights = weights / weights.sum()
    head = VisionHead(encoder.hidden_size, targets.shape[1])
    head.mean.copy_(targets.mean(0))
    head.std.copy_(targets.std(0).clamp(min=1e-3))
    z = (targets - head.mean) / head.std
    params = list(encoder.parameters()) + list(head.parameters())
    if (centre_groups or adversary) and (groups is None or groups.shape != (len(frames),)):
        raise ValueError("centre_groups and adversary need groups: one task index per frame")
    if centre_groups:
        n = int(groups.max()) + 1
        sums = torch.zeros(n, z.shape[1]).index_add_(0, groups, z)
        z = z - (sums / torch.bincount(groups, minlength=n).clamp(min=1)[:, None])[groups]
    task_head = None
    if adversary:
        task_head = nn.Linear(encoder.hidden_size, int(groups.max()) + 1)
        params += list(task_head.parameters())
    pair_head = None
    if pairs is not None:
        pair_frames, verdicts = pairs
        if (pair_frames.dim() != 6 or pair_frames.shape[1] != 2 or verdicts.shape != (len(pair_frames),)
                or not bool(((verdicts == 1) | (verdicts == 2)).all()) or not len(verdicts)):
            raise ValueError("pairs must be uint8 frames (P, 2, K, 3, H, W) and verdicts (P,) in {1, 2} (no ties); "
                             f"got {tuple(pair_frames.shape)} and {tuple(verdicts.shape)}")
        pair_head = nn.Linear(pair_frames.shape[2] * encoder.hidden_size, 1, bias=False)
        params += list(pair_head.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    averaged = None
    if ema:
        if not 0.0 < ema < 1.0:
            raise ValueError(f"ema is a decay in (0, 1), got {ema}")
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        pair = nn.ModuleList([encoder, head])
        averaged = AveragedModel(pair, multi_avg_fn=get_ema_multi_avg_fn(ema))
    losses = []
    shifts = RandomShiftsAug(4)  # DrQ's augmentation (each frame its own shift), seeded through ``g``
    encoder.train()
    for step in tqdm(range(steps), desc="pretrain vision", disable=not progress):
        idx = torch.randint(len(frames), (batch_size,), generator=g)
        x = shifts(frames[idx], torch.randint(0, 9, (batch_size, 1, 1, 2), generator=g))
        x = random_colour(x, colour, g)
        pooled = encoder(x).mean((1, 2))
        loss = (((head(pooled) - z[idx]) ** 2).mean(0) * weights).sum()
        total = loss
        if task_head is not None:  # the classifier learns the task; the reversed gradient unlearns it
            ramp = 2.0 / (1.0 + math.exp(-10.0 * step / max(1, steps))) - 1.0
            total = loss + F.cross_entropy(task_head(_GradReverse.apply(pooled, adversary * ramp)), groups[idx])
        if pair_head is not None:
            pick = torch.randint(len(verdicts), (pair_batch,), generator=g)
            swap = torch.rand(pair_batch, generator=g) < 0.5
            shown = pair_frames[pick]
            shown = torch.where(swap[:, None, None, None, None, None], shown.flip(1), shown)
            flat = shown.flatten(0, 2)
            flat = shifts(flat, torch.randint(0, 9, (len(flat), 1, 1, 2), generator=g))
            f = encoder(random_colour(flat, colour, g)).mean((1, 2)).reshape(*shown.shape[:3], -1)
            second = (verdicts[pick] == 2) ^ swap
            total = total + pair_weight * F.binary_cross_entropy_with_logits(
                pair_head((f[:, 1] - f[:, 0]).flatten(1)).squeeze(1), second.float())
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        sched.step()
        if averaged is not None:
            averaged.update_parameters(pair)
        losses.append(float(loss.detach()))
    if averaged is not None:
        pair.load_state_dict(averaged.module.state_dict())
    encoder.eval()
    return losses, head


# ------------------------------------------------------------ LM pretraining
FRAME_WORDS = ("<traj1>", "<traj2>", "<done>", "<little>", "<some>", "<good>", "<high>")
"""The frame-transcript vocabulary: a trajectory marker each, then one word per shown frame (success, else its
progress level, :data:`~rlaif.data.templates.PROGRESS_LEVELS`). Special tokens of the compact tokenizer."""


def frame_transcript(entry: dict, tokens_per_frame: int = 1) -> str:
    """The shown frames of a dataset entry as text laid out like its video tokens.

    ``<traj1>`` then one word per frame (repeated ``tokens_per_frame`` times),
    then ``<traj2>`` and its frames: as many tokens as the projector's
    ``2 * (1 + K * P)``. The words are the god's-eye facts of the frames
    (``entry["shown"]``): ``<done>`` where the frame shows success, else the
    frame's progress level.
    """
    from rlaif.data.templates import progress_level

    if "shown" not in entry:
        raise ValueError(f"dataset entry {entry.get('id')!r} has no 'shown' frame facts (a schema-1 dataset); "
                         "rebuild it with `rlaif dataset`")
    parts = []
    for k, shown in enumerate(entry["shown"]):
        words = ["<done>" if ok else f"<{progress_level(p)}>" for ok, p in zip(shown["success"], shown["progress"])]
        parts.append(FRAME_WORDS[k] + "".join(w * tokens_per_frame for w in words))
    return "".join(parts)


def lm_pretraining_text(entries: Iterable[dict], chat: ChatFormat = ChatFormat(), *,
                        transcript_tokens_per_frame: int = 0) -> list[str]:
    """The conversations of dataset entries as plain text for the LM's pretraining.

    The video placeholder is removed (``transcript_tokens_per_frame=0``), or
    replaced by the entry's :func:`frame_transcript`, so the LM learns from
    text alone to read per-frame tokens of two trajectories, in the video's
    place, and to ground its analysis on them; stage 1 then teaches the
    projector to turn frames into such tokens. The words come from the
    training split's own god's-eye information, as everything else the LM reads.
    """
    out = []
    for e in entries:
        human, gpt = e["conversations"][0]["value"], e["conversations"][1]["value"]
        fill = frame_transcript(e, transcript_tokens_per_frame) if transcript_tokens_per_frame else " "
        human = " ".join(human.replace(VIDEO_TOKEN, f" {fill} ").split())
        # as the splice: nothing between the text before the video and its first token
        out.append(f"{chat.prompt(human)} {gpt.strip()}".replace(" " + FRAME_WORDS[0], FRAME_WORDS[0]))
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
    sched = get_cosine_schedule_with_warmup(opt, max(1, steps // 20), steps)
    losses = []
    lm.train()
    for _ in tqdm(range(steps), desc="pretrain LM", disable=not progress):
        idx = torch.randint(len(rows), (batch_size,), generator=g).tolist()
        batch = [rows[i] for i in idx]
        ids, labels, mask = (pad_right(batch, tokenizer.pad_token_id), pad_right(batch, IGNORE_INDEX),
                             pad_right([[1] * len(r) for r in batch], 0))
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
CAPTION_PROMPT = ("{video}\nThis video shows two robot trajectories, one after the other. Describe how well the "
                  "robot performs in each. Its goal is to {goal}.")


def caption_examples(entries: Sequence[dict]) -> list[tuple[int, str, str]]:
    """Pair-format captions of dataset entries: ``(entry index, prompt, caption)``.

    The caption is the entry's two per-trajectory sentences (``descriptions``,
    the first two parts of its analysis) without the comparison and verdict, so
    stage 1 teaches reading *both* trajectories' video tokens, with both
    markers, on a different task than the critic's pairwise judgement, as
    LLaVA's captioning stage precedes its instruction tuning.
    """
    from rlaif.envs.tasks import get_task

    out = []
    for i, e in enumerate(entries):
        if "descriptions" not in e:
            raise ValueError(f"dataset entry {e.get('id')!r} has no 'descriptions' (a schema-1 dataset); "
                             "rebuild it with `rlaif dataset`")
        out.append((i, CAPTION_PROMPT.format(video=VIDEO_TOKEN, goal=get_task(e["task"]).goal),
                    " ".join(e["descriptions"])))
    return out


def transcript_targets(critic: CriticGPT, entries: Sequence[dict]) -> torch.Tensor:
    """Token ids ``(N, 2 * (1 + K * P))`` of each entry's :func:`frame_transcript`, in the video tokens' order."""
    p = critic.projector.tokens_per_frame
    rows = []
    for e in entries:
        ids = critic.tokenizer(frame_transcript(e, p), add_special_tokens=False)["input_ids"]
        rows.append(ids)
    if len({len(r) for r in rows}) != 1:
        raise ValueError("frame transcripts of different lengths: is every frame word a single token? (the "
                         "tokenizer must be trained with extra_tokens=FRAME_WORDS)")
    return torch.tensor(rows)


def pretrain_multimodal(critic: CriticGPT, features: torch.Tensor, entries: Sequence[dict], *, steps: int = 400,
                        batch_size: int = 32, lr: float = 1e-3, seed: int = 0, train_lm: bool = False,
                        align_weight: float = 0.0, progress: bool = True) -> dict:
    """Stage 1, the compact analogue of LLaVA-1.5's pretraining: the projector learns to caption pair videos.

    As LLaVA's stage 1, only the projector (with its markers and frame
    positions) is trained and the LM stays frozen; ``train_lm=True`` also
    unfreezes the LM (the earlier compact recipe, kept for the ablation).
    ``critic`` has no adapters. ``features``: the frozen tower's pooled
    features of ``entries`` ``(N, 2, K, P, C)``. Returns the loss curve and the
    check of whether the LM reads the video, on captions of episodes held out
    of this stage: caption loss with each caption's own video, with its two
    trajectories swapped, and with another caption's video (gaps > 0 mean the
    video, and which trajectory is which, are used).

    ``align_weight > 0`` (an LM pretrained on frame transcripts, whose tokenizer
    has :data:`FRAME_WORDS`): the projector's video tokens are also pulled
    toward the frozen LM's input embeddings of the transcript they stand for
    (mean squared error scaled by the embeddings' variance), so the projector
    learns to write the "words" the LM already reads.
    """
    examples = caption_examples(entries)
    g = torch.Generator().manual_seed(seed)
    # Hold out whole episodes (a tenth, at least one) for the video check, so it measures reading, not recall.
    episodes = sorted({e["episodes"][k] for e in entries for k in (0, 1)})
    held = {episodes[i] for i in torch.randperm(len(episodes), generator=g)[:max(1, len(episodes) // 10)].tolist()}
    on_held = [all(ep in held for ep in entries[i]["episodes"]) for i, _, _ in examples]
    any_held = [any(ep in held for ep in entries[i]["episodes"]) for i, _, _ in examples]
    check = [x for x, h in zip(examples, on_held) if h][:64]
    if not check:  # too few pairs with both episodes held out: pairs with one of them
        check = [x for x, h in zip(examples, any_held) if h][:64]
    train = [x for x, h in zip(examples, any_held) if not h]
    if not check or not train:
        raise ValueError(f"need captions on held-out and on training episodes; got {len(check)} and {len(train)} "
                         f"from {len(episodes)} episodes (build a larger dataset)")
    for p in critic.lm.parameters():
        p.requires_grad_(train_lm)
    params = [p for p in critic.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    sched = get_cosine_schedule_with_warmup(opt, max(1, steps // 20), steps)

    targets = transcript_targets(critic, entries) if align_weight > 0 else None
    embedding = critic.lm.get_input_embeddings().weight.detach()
    scale = float(embedding.var())

    def align_loss(items) -> torch.Tensor:
        idx = torch.tensor([x[0] for x in items])
        tokens = critic.projector(features[idx])  # (B, 2 * (1 + K * P), D)
        return ((tokens.float() - embedding[targets[idx]].float()) ** 2).mean() / scale

    def batch_loss(items, video: str = "own") -> torch.Tensor:
        enc = critic.tokenize([x[1] for x in items], [x[2] for x in items])
        idx = torch.tensor([x[0] for x in items])
        feats = features[idx]
        if video == "swapped":
            feats = feats.flip(1)
        elif video == "other":
            feats = feats.roll(1, 0)
        total, count = critic(enc["input_ids"], enc["attention_mask"], enc["labels"], feats)
        return total / count

    losses = []
    critic.train()
    for _ in tqdm(range(steps), desc="pretrain video-LM", disable=not progress):
        items = [train[i] for i in torch.randint(len(train), (batch_size,), generator=g).tolist()]
        loss = batch_loss(items)
        if targets is not None:
            loss = loss + align_weight * align_loss(items)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    critic.eval()
    with torch.no_grad():
        own = float(batch_loss(check))
        swapped = float(batch_loss(check, "swapped"))
        other = float(batch_loss(check, "other"))
    for p in critic.lm.parameters():
        p.requires_grad_(False)
    align = float(align_loss(check)) if targets is not None else None
    return {"losses": losses, "check_align_loss": align, "check_loss_own_video": own, "check_loss_swapped_video": swapped,
            "check_loss_other_video": other, "video_gap": other - own, "swap_gap": swapped - own,
            "captions": len(train), "train_lm": train_lm}


# ---------------------------------------------------------------- save / load
def save_compact_backbone(path: str | Path, encoder: CompactVisionEncoder | VisionEnsemble, lm, tokenizer,
                          extra: dict | None = None, projector: VideoProjector | None = None,
                          head: VisionHead | None = None) -> Path:
    """``path/vision.safetensors`` + ``vision.json``, ``path/lm/`` and ``path/tokenizer/`` (save_pretrained),
    the stage-1 projector ``path/projector.safetensors`` and the vision pretraining head
    ``path/vision_head.safetensors`` (for the diagnostics) when given."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if head is not None:
        save_file({k: v.detach().contiguous() for k, v in head.state_dict().items()},
                  str(path / "vision_head.safetensors"))
    if projector is not None:
        save_file({k: v.detach().contiguous() for k, v in projector.state_dict().items()},
                  str(path / "projector.safetensors"))
    save_file({k: v.contiguous() for k, v in encoder.state_dict().items()}, str(path / "vision.safetensors"))
    (path / "vision.json").write_text(json.dumps({**encoder.config, **(extra or {})}, indent=2))
    lm.save_pretrained(path / "lm")
    tokenizer.save_pretrained(path / "tokenizer")
    return path


def load_vision_head(path: str | Path) -> tuple[CompactVisionEncoder | VisionEnsemble, VisionHead]:
    """The backbone's frozen vision encoder and its pretraining head (for the vision diagnostics)."""
    path = Path(path)
    if not (path / "vision_head.safetensors").exists():
        raise FileNotFoundError(f"{path} has no vision_head.safetensors (a backbone built before the head was "
                                "kept); rebuild it with `rlaif finetune --backbone compact`")
    encoder = build_vision_encoder(json.loads((path / "vision.json").read_text()))
    encoder.load_state_dict(load_file(str(path / "vision.safetensors")))
    state = load_file(str(path / "vision_head.safetensors"))
    head = VisionHead(encoder.hidden_size, state["mean"].shape[0])
    head.load_state_dict(state)
    return encoder.eval(), head.eval()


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
    encoder = build_vision_encoder(json.loads((path / "vision.json").read_text()))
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

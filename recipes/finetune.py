"""``rlaif finetune``: fine-tune CriticGPT on the instruction dataset (seed §3.2).

Backbone: ``--backbone compact`` (default; the CPU route of
:mod:`rlaif.critic.compact`: the vision encoder, tokenizer and LM are first
pretrained from the dataset's training split and trajectories and saved in
``OUT/backbone/``, or taken from ``--backbone-dir``) or ``--backbone llava
--llava-dir DIR`` (a local ``llava-hf`` LLaVA-1.5 checkpoint). Then the paper's
recipe: vision encoder and LM frozen, LoRA on the LM's projections, the
projector trained, loss on the assistant's answer only.

Writes ``OUT/checkpoints/frac_0.125|0.25|0.5|1/`` (adapters + projector,
safetensors; Table 1's rows), ``OUT/state/`` (resume: trainable weights,
optimizer, scheduler, step), ``OUT/metrics.json``, TorchRL CSV logs. A killed run
resumes from its last state. Data parallel: ``torchrun --nproc-per-node N -m
rlaif_recipes.cli finetune ...`` (gloo on CPU, nccl on GPUs); the global batch is split
over processes and the loss is averaged over the whole batch's answer tokens,
so N processes compute the same update as one.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar, Optional

import rlaif  # noqa: F401  (headless GL backend first)
import torch
import torch.distributed as dist

from rlaif_recipes._config import InputError, cfg, require_dir, start_run
from rlaif.critic import CompactConfig
from rlaif.critic.backbone import BackboneRecipe, build_compact_backbone, check_extra_vision_stores, vision_refused_tasks
from rlaif.critic.checkpoint import CriticSpec, build_critic
from rlaif.critic.compact import VISION_WEIGHTINGS
from rlaif.critic.training import FRACTIONS, FinetuneSchedule, finetune_critic
from rlaif.data.dataset import InstructionDataset


@dataclass
class FinetuneConfig:
    """Fine-tune the CriticGPT video critic (LoRA + projector) on an instruction dataset."""

    PRESET_STAGE: ClassVar[str] = "finetune"
    """``--preset P`` at the command line: the defaults are ``rlaif pipeline --preset P``'s finetune settings."""

    out: str = cfg("runs/critic", "output directory")
    dataset: str = cfg("runs/dataset", "dataset built by `rlaif dataset`")
    backbone: str = cfg("compact", "'compact' (pretrained here from the dataset) or 'llava' (--llava-dir)")
    llava_dir: Optional[str] = cfg(None, "local llava-hf LLaVA-1.5 checkpoint directory (backbone llava)")
    backbone_dir: Optional[str] = cfg(None, "compact backbone to reuse; default OUT/backbone, built if missing")
    seed: int = cfg(0, "seed of initialisation and batch order")
    batch_size: int = cfg(32, "global batch size (paper: 32; the bs=64 row of Table 1: 64)")
    micro_batch: int = cfg(8, "samples per forward pass per process (gradient accumulation up to batch_size)")
    epochs: float = cfg(8.0, "passes over the training split (fractional allowed)")
    lr: float = cfg(5e-4, "peak learning rate of the LoRA adapters (LLaVA-1.5 LoRA: 2e-4)")
    projector_lr: float = cfg(1e-3, "peak learning rate of the projector (LLaVA-1.5 LoRA: 2e-5 on a pretrained one)")
    warmup_ratio: float = cfg(0.03, "linear warm-up share of the steps, then cosine decay (as LLaVA)")
    weight_decay: float = cfg(0.0, "AdamW weight decay")
    lora_rank: int = cfg(16, "LoRA rank (LLaVA-1.5 LoRA: 128)")
    lora_alpha: float = cfg(32.0, "LoRA alpha (LLaVA-1.5 LoRA: 256)")
    lora_dropout: float = cfg(0.05, "LoRA dropout")
    tokens_per_frame: int = cfg(4, "pooled visual tokens per frame (a square)")
    standardize_features: Optional[bool] = cfg(None, "centre/scale vision features by the training split's "
                                                     "statistics (saved with the projector); default: on for "
                                                     "compact, off for LLaVA's pretrained projector")
    binary_share: float = cfg(0.0, "share of the non-tie training pairs also trained as a binary judgement "
                                   "(the verdict alone, as Table 1 prompts for it), beside the full critiques; "
                                   "0 = critiques only (the paper's data)")
    save_every: int = cfg(10, "optimizer steps between resume states")
    # compact backbone pretraining
    vision_steps: int = cfg(800, "compact: vision-encoder pretraining steps")
    lm_steps: int = cfg(400, "compact: LM pretraining steps (text of the training split)")
    mm_steps: int = cfg(500, "compact: stage-1 steps, the projector on pair-video captions (LLaVA's stage 1)")
    lm_transcript: bool = cfg(True, "compact: pretrain the LM with a text transcript of the shown frames (one "
                                    "word per frame: done, or its progress level) in the video's place, so it "
                                    "learns to read per-frame tokens; stage 1 maps frames onto such tokens")
    mm_align: float = cfg(1.0, "compact, with --lm-transcript: weight of stage 1's alignment of the video tokens "
                               "to the LM's embeddings of the frame transcript (0 = captions alone)")
    mm_train_lm: bool = cfg(False, "compact: also unfreeze the LM in stage 1 (the earlier recipe; LLaVA: off)")
    vision_weighting: str = cfg("rule", "compact: vision loss weights, 'rule' (success and progress dominate), "
                                        "'uniform' (every target alike, the earlier recipe) or 'positions' (hand, "
                                        "gripper and object positions dominate)")
    vision_holdout: float = cfg(0.1, "compact: share of the training episodes held out of vision pretraining "
                                     "for its held-out check")
    vision_colour: float = cfg(0.0, "compact: strength of the random colour augmentation of the vision "
                                    "pretraining (permuted channels, gains; 0 = shifts only)")
    vision_extra_stores: tuple[str, ...] = cfg((), "compact: more trajectory stores (`rlaif collect`, same "
                                                   "size/stride, any camera) whose frames join the vision "
                                                   "pretraining only: other tasks, or other views of the training "
                                                   "episodes (of the dataset's own tasks only the fitted training "
                                                   "episodes are taken); a store holding a test task is refused")
    vision_centre: bool = cfg(False, "compact: centre the vision targets per task (only within-task differences "
                                     "are fitted; a pair verdict compares two trajectories of one task)")
    vision_adversary: float = cfg(0.0, "compact: weight of a gradient-reversed task classifier on the vision "
                                       "features (DANN: features from which the task cannot be read)")
    vision_members: int = cfg(1, "compact: vision encoders pretrained from different seeds (seed + 1000 j) and "
                                 "concatenated into one frozen tower (a seed ensemble; 1 = a single encoder)")
    vision_pairs: float = cfg(0.0, "compact: weight of a Bradley–Terry objective on the training pairs' verdicts "
                                   "in the vision pretraining (pairs of fitted episodes only; 0 = off)")
    vocab_size: int = cfg(2048, "compact: BPE vocabulary size")
    lm_dim: int = cfg(128, "compact: LM width")
    lm_layers: int = cfg(4, "compact: LM layers")
    lm_heads: int = cfg(4, "compact: LM attention heads")
    lm_ffn: int = cfg(384, "compact: LM MLP width")
    vision_dim: int = cfg(128, "compact: vision feature width")
    vision_channels: int = cfg(32, "compact: vision CNN first-stage channels")
    dtype: str = cfg("float32", "weights dtype of the llava backbone: float32, bfloat16, float16")
    device: str = cfg("cpu", "cpu or cuda (with torchrun: one GPU per process)")
    threads: int = cfg(0, "torch threads per process; 0 = torch's default")
    progress: bool = cfg(True, "show progress bars")

    def __post_init__(self) -> None:
        if self.backbone not in ("compact", "llava"):
            raise ValueError(f"backbone must be 'compact' or 'llava', got {self.backbone!r}")
        if self.backbone == "llava" and not self.llava_dir:
            raise ValueError("backbone 'llava' needs --llava-dir DIR (a local llava-hf LLaVA-1.5 checkpoint)")
        if self.vision_weighting not in VISION_WEIGHTINGS:
            raise ValueError(f"vision_weighting must be one of {sorted(VISION_WEIGHTINGS)}, "
                             f"got {self.vision_weighting!r}")
        if self.vision_members < 1:
            raise ValueError(f"vision_members must be >= 1, got {self.vision_members}")
        for k in ("vision_colour", "vision_pairs"):
            if getattr(self, k) < 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)}")
        if not 0.0 <= self.vision_holdout < 1.0:
            raise ValueError(f"vision_holdout must be in [0, 1), got {self.vision_holdout}")
        if not 0.0 <= self.binary_share <= 1.0:
            raise ValueError(f"binary_share must be in [0, 1], got {self.binary_share}")
        if self.batch_size < 1 or self.micro_batch < 1 or self.epochs <= 0:
            raise ValueError("batch_size, micro_batch and epochs must be positive")


CONFIG = FinetuneConfig


# ------------------------------------------------------------------ helpers
def _dist(device: str) -> tuple[int, int]:
    """(rank, world size); under torchrun, joins the group: nccl for CUDA, gloo for CPU."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def build_backbone(config: FinetuneConfig, train: InstructionDataset, out: Path) -> Path:
    """The compact backbone from the training split alone (:func:`~rlaif.critic.backbone.build_compact_backbone`);
    skipped if present."""
    path = Path(config.backbone_dir) if config.backbone_dir else out / "backbone"
    if (path / "backbone.json").exists():
        return path
    if config.backbone_dir:
        raise FileNotFoundError(f"--backbone-dir {path} has no backbone.json; leave it unset to build one in OUT")
    sizes = CompactConfig(**{f.name: getattr(config, f.name) for f in dataclasses.fields(CompactConfig)
                             if hasattr(config, f.name)})
    recipe = BackboneRecipe(sizes=sizes, **{f.name: getattr(config, f.name) for f in dataclasses.fields(BackboneRecipe)
                                            if f.name != "sizes"})
    return build_compact_backbone(train, path, recipe, progress=config.progress)


def critic_spec(config: FinetuneConfig, out: Path, frames_shape=None, camera=None) -> CriticSpec:
    path = config.llava_dir if config.backbone == "llava" else str(config.backbone_dir or out / "backbone")
    return CriticSpec(backbone=config.backbone, path=str(Path(path).resolve()), tokens_per_frame=config.tokens_per_frame,
                      lora_rank=config.lora_rank, lora_alpha=config.lora_alpha, lora_dropout=config.lora_dropout,
                      dtype=config.dtype, seed=config.seed, frames_shape=frames_shape,
                      camera=camera)




def _check_extra_stores(config: FinetuneConfig) -> None:
    """``--vision-extra-stores`` must be recorded like the dataset's store and hold no test task (before any work)."""
    from rlaif.collect import TrajectoryStore

    train = InstructionDataset(config.dataset, "train", check_videos=False)
    settings = TrajectoryStore(train.manifest["store"]["root"]).settings
    try:
        check_extra_vision_stores(config.vision_extra_stores, settings, vision_refused_tasks(train))
    except ValueError as exc:
        raise InputError(f"--vision-extra-stores: {exc}") from exc


# ---------------------------------------------------------------------- run
def run(config: FinetuneConfig) -> dict:
    require_dir("--dataset", config.dataset, "dataset.json", "build it with `rlaif dataset` (or let an interrupted "
                                                             "build finish)")
    require_dir("--backbone-dir", config.backbone_dir, "backbone.json", "pass the RUN/backbone directory of an "
                                                                        "earlier compact `rlaif finetune`")
    if config.vision_extra_stores and config.backbone == "compact" and not config.backbone_dir:
        _check_extra_stores(config)
    rank, world = _dist(config.device)
    if world > 1 and config.device == "cuda":
        config.device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        torch.cuda.set_device(config.device)
    if config.threads:
        torch.set_num_threads(config.threads)
    out = Path(config.out)
    if rank == 0:  # resuming: the run must be the same run
        start_run(config, resumes="state/meta.json")
    train = InstructionDataset(config.dataset, "train")
    if config.backbone == "compact":
        if rank == 0:
            build_backbone(config, train, out)
        if world > 1:
            dist.barrier()
    spec = critic_spec(config, out, frames_shape=train.manifest["segment_frames_shape"],
                       camera=train.manifest["store"]["settings"]["camera"])
    if rank == 0:
        (out / "critic.json").write_text(json.dumps(asdict(spec), indent=2))
    critic = build_critic(spec, device=config.device)
    critic.train()
    if rank == 0:
        print(f"critic {critic.name}: {critic.parameter_report()}", file=sys.stderr)

    standardize = config.standardize_features if config.standardize_features is not None else (
        config.backbone == "compact")
    schedule = FinetuneSchedule(epochs=config.epochs, batch_size=config.batch_size, micro_batch=config.micro_batch,
                                lr=config.lr, projector_lr=config.projector_lr, warmup_ratio=config.warmup_ratio,
                                weight_decay=config.weight_decay, seed=config.seed, save_every=config.save_every,
                                binary_share=config.binary_share, standardize_features=standardize,
                                device=config.device, progress=config.progress)
    result = finetune_critic(critic, train, out, schedule, rank=rank, world=world, name=critic.name)
    result.update(parameters=critic.parameter_report(),
                  checkpoints={f"{f:g}": str(out / "checkpoints" / f"frac_{f:g}") for f in FRACTIONS})
    if rank == 0:
        (out / "metrics.json").write_text(json.dumps(result, indent=2))
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return result

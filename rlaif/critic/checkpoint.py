"""Critic checkpoints: how a critic is built (``critic.json``) and what fine-tuning changed (safetensors).

A fine-tuning run directory holds ``critic.json`` (a :class:`CriticSpec`: the
backbone and the adapter/projector shapes) and ``checkpoints/frac_F/`` with
``trainable.safetensors`` (projector + LoRA adapters only) and ``meta.json``.
:func:`load_run_critic` rebuilds the critic of any checkpoint from those alone.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import torch
from safetensors.torch import load_file, save_file

from rlaif.critic.lora import LoRAConfig
from rlaif.critic.model import CriticGPT
from rlaif.utils.io import atomic_dir

__all__ = ["CriticSpec", "build_critic", "check_critic_camera", "critic_camera", "save_trainable", "load_trainable", "load_run_critic"]

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


@dataclass
class CriticSpec:
    """Everything needed to rebuild a critic before its trained weights are loaded."""

    backbone: str
    """``"compact"`` or ``"llava"``."""
    path: str
    """The compact backbone directory, or the llava-hf checkpoint directory."""
    tokens_per_frame: int = 4
    lora_rank: int = 16
    lora_alpha: float = 32.0
    lora_dropout: float = 0.05
    dtype: str = "float32"
    seed: int = 0
    frames_shape: Optional[list] = None
    """``(K, 3, H, W)`` of the dataset it was fine-tuned on (the labeller shows pairs the same way)."""
    camera: Optional[str] = None
    """The Meta-World camera of the dataset it was fine-tuned on: the frames it is shown must come from it
    (:func:`check_critic_camera`); ``None`` for runs that predate the field (they were all ``corner2``)."""

    def __post_init__(self) -> None:
        if self.backbone not in ("compact", "llava"):
            raise ValueError(f"backbone must be 'compact' or 'llava', got {self.backbone!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")

    def lora(self) -> LoRAConfig:
        return LoRAConfig(rank=self.lora_rank, alpha=self.lora_alpha, dropout=self.lora_dropout)


def build_critic(spec: CriticSpec, *, lora: bool = True, device: str | torch.device = "cpu") -> CriticGPT:
    """The critic of ``spec`` with fresh projector markers and adapters (``lora=False``: zero-shot)."""
    from rlaif.critic.compact import load_compact_critic
    from rlaif.critic.llava import load_llava_critic

    adapters = spec.lora() if lora else None
    if spec.backbone == "llava":
        return load_llava_critic(spec.path, lora=adapters, tokens_per_frame=spec.tokens_per_frame,
                                 dtype=DTYPES[spec.dtype], device=device, seed=spec.seed)
    return load_compact_critic(spec.path, tokens_per_frame=spec.tokens_per_frame, lora=adapters,
                               seed=spec.seed).to(device)


def save_trainable(path: str | Path, critic: CriticGPT, meta: dict, extra: Callable[[Path], None] | None = None) -> None:
    """``path/trainable.safetensors`` + ``path/meta.json`` (+ whatever ``extra(tmp)`` writes), atomically."""

    def write(tmp: Path) -> None:
        save_file({k: v.detach().contiguous().cpu() for k, v in critic.trainable_state_dict().items()},
                  str(tmp / "trainable.safetensors"))
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
        if extra is not None:
            extra(tmp)

    atomic_dir(Path(path), write)


def load_trainable(critic: CriticGPT, path: str | Path) -> dict:
    """Load a checkpoint written by :func:`save_trainable` into ``critic``; returns its ``meta.json``."""
    path = Path(path)
    if not (path / "trainable.safetensors").exists():
        raise FileNotFoundError(f"{path} has no trainable.safetensors (not a critic checkpoint)")
    device = next(critic.projector.parameters()).device
    try:
        state = load_file(str(path / "trainable.safetensors"), device=str(device))
    except Exception as exc:  # safetensors' SafetensorError: truncated or not a safetensors file
        raise ValueError(f"{path / 'trainable.safetensors'} is not a readable safetensors file ({exc}); it may be "
                         "truncated by a killed job: rerun `rlaif finetune` on its run directory (it resumes) or "
                         "restore the file") from None
    critic.load_trainable_state_dict(state)
    return json.loads((path / "meta.json").read_text())


def load_run_critic(run_dir: str | Path, checkpoint: str = "frac_1", *,
                    device: str | torch.device = "cpu") -> CriticGPT:
    """The critic of a ``rlaif finetune`` run directory at ``checkpoints/<checkpoint>``."""
    run_dir = Path(run_dir)
    spec_path = run_dir / "critic.json"
    if not spec_path.exists():
        raise FileNotFoundError(f"{run_dir} has no critic.json: not a fine-tuning run (rlaif finetune --out DIR)")
    critic = build_critic(CriticSpec(**json.loads(spec_path.read_text())), device=device)
    meta = load_trainable(critic, run_dir / "checkpoints" / checkpoint)
    critic.name = f"{critic.name}@{checkpoint}(step {meta['step']})"
    return critic


def critic_camera(run_dir: str | Path) -> str:
    """The camera the critic of ``run_dir`` was fine-tuned on (``corner2`` for runs that predate the field)."""
    return json.loads((Path(run_dir) / "critic.json").read_text()).get("camera") or "corner2"


def check_critic_camera(run_dir: str | Path, camera: str, *, where: str) -> None:
    """Refuse (``ValueError``, before any work) to show the critic of ``run_dir`` frames from another camera than
    the one it was fine-tuned on: its verdicts on another view are not what Table 1 measured. ``where`` names the
    caller's camera setting, for the message."""
    saved = critic_camera(run_dir)
    if saved != camera:
        raise ValueError(f"the critic at {run_dir} was fine-tuned on {saved} frames but {where} is {camera!r}; "
                         f"show it {saved} frames (or fine-tune a critic on {camera} frames)")

"""LoRA in plain torch (no peft): low-rank adapters on chosen ``nn.Linear`` layers.

``y = x W^T + b + (alpha / r) * dropout(x) A^T B^T`` with the base ``W``, ``b``
frozen, ``A`` (``[r, in]``) initialised like a Linear layer and ``B``
(``[out, r]``) zeros, so a freshly wrapped model computes exactly what the base
model did (Hu et al. 2021; ``loralib/layers.py``). Layers are chosen by a
regular expression on their qualified names; :func:`merge_lora` folds the
adapters into ``W`` for inference and :func:`unmerge_lora` takes them out
again; :func:`lora_state_dict` holds the adapters alone.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Iterable

import torch
from torch import nn

__all__ = [
    "LoRAConfig",
    "LoRALinear",
    "apply_lora",
    "lora_layers",
    "merge_lora",
    "unmerge_lora",
    "lora_state_dict",
    "load_lora_state_dict",
    "parameter_report",
]

LLAMA_TARGETS = r"(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)$"
"""Attention and MLP projections of Llama-family language models (LLaVA-1.5's Vicuna)."""


@dataclass
class LoRAConfig:
    """Which layers get adapters, and their shape."""

    rank: int = 8
    """r: the adapters' inner dimension."""
    alpha: float = 16.0
    """Scaling numerator: the update is multiplied by ``alpha / rank``."""
    dropout: float = 0.05
    """Dropout on the adapter's input (training only)."""
    target: str = LLAMA_TARGETS
    """Regular expression searched in each ``nn.Linear``'s qualified name."""

    def __post_init__(self) -> None:
        if self.rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {self.rank}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"LoRA dropout must be in [0, 1), got {self.dropout}")
        re.compile(self.target)


class LoRALinear(nn.Module):
    """An ``nn.Linear`` with a frozen base and a trainable low-rank update.

    Args:
        base: the layer to adapt; its parameters are frozen (``requires_grad=False``).

    Keyword Args:
        rank, alpha, dropout: see :class:`LoRAConfig`.

    Examples:
        >>> layer = LoRALinear(nn.Linear(16, 8), rank=4)
        >>> x = torch.randn(2, 16)
        >>> torch.equal(layer(x), layer.base(x))   # B = 0 at initialisation
        True
    """

    def __init__(self, base: nn.Linear, *, rank: int = 8, alpha: float = 16.0, dropout: float = 0.0) -> None:
        super().__init__()
        if not isinstance(base, nn.Linear):
            raise TypeError(f"LoRALinear wraps nn.Linear, got {type(base).__name__}")
        self.base = base
        for p in base.parameters():
            p.requires_grad_(False)
        self.rank = rank
        self.scaling = alpha / rank
        w = base.weight  # adapters stay float32 even on a half-precision base: AdamW on fp16 weights underflows
        self.lora_A = nn.Parameter(torch.empty(rank, base.in_features, dtype=torch.float32, device=w.device))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, rank, dtype=torch.float32, device=w.device))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.merged = False

    @property
    def weight(self) -> torch.Tensor:  # code that reads ``layer.weight`` (dtype checks, tying) keeps working
        return self.base.weight

    @property
    def bias(self) -> torch.Tensor | None:
        return self.base.bias

    def delta_weight(self) -> torch.Tensor:
        return (self.lora_B @ self.lora_A) * self.scaling  # (out, in)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.base(x)
        if self.merged:
            return y
        a = self.lora_A.to(x.dtype)
        b = self.lora_B.to(x.dtype)
        return y + (self.dropout(x) @ a.T @ b.T) * self.scaling

    @torch.no_grad()
    def merge(self) -> None:
        if not self.merged:
            self.base.weight += self.delta_weight().to(self.base.weight.dtype)
            self.merged = True

    @torch.no_grad()
    def unmerge(self) -> None:
        if self.merged:
            self.base.weight -= self.delta_weight().to(self.base.weight.dtype)
            self.merged = False

    def extra_repr(self) -> str:
        return f"rank={self.rank}, scaling={self.scaling:g}, merged={self.merged}"


def apply_lora(model: nn.Module, config: LoRAConfig | None = None, *, freeze: bool = True) -> list[str]:
    """Wrap every ``nn.Linear`` of ``model`` whose qualified name matches ``config.target``.

    With ``freeze`` (default) every other parameter of ``model`` is frozen too,
    so only adapters train. Returns the wrapped layers' names; raises
    ``ValueError`` when the pattern matches nothing (a typo would otherwise
    train nothing).
    """
    config = config or LoRAConfig()
    if freeze:
        for p in model.parameters():
            p.requires_grad_(False)
    pattern = re.compile(config.target)
    names = [n for n, m in model.named_modules() if isinstance(m, nn.Linear) and pattern.search(n)]
    if not names:
        linear = [n for n, m in model.named_modules() if isinstance(m, nn.Linear)][:8]
        raise ValueError(f"LoRA target {config.target!r} matches no nn.Linear layer; some layer names: {linear}")
    for name in names:
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, LoRALinear(getattr(parent, child), rank=config.rank, alpha=config.alpha,
                                          dropout=config.dropout))
    return names


def lora_layers(model: nn.Module) -> Iterable[tuple[str, LoRALinear]]:
    return ((n, m) for n, m in model.named_modules() if isinstance(m, LoRALinear))


def merge_lora(model: nn.Module) -> None:
    """Fold every adapter into its base weight (inference without the extra matmuls)."""
    for _, m in lora_layers(model):
        m.merge()


def unmerge_lora(model: nn.Module) -> None:
    """Undo :func:`merge_lora` (to train again, or to save adapters)."""
    for _, m in lora_layers(model):
        m.unmerge()


def lora_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The adapters' tensors alone (``...lora_A`` / ``...lora_B``), keyed by their names in ``model``."""
    return {k: v for k, v in model.state_dict().items() if k.endswith((".lora_A", ".lora_B"))}


def load_lora_state_dict(model: nn.Module, state: dict[str, torch.Tensor]) -> None:
    """Load adapters saved by :func:`lora_state_dict`; every adapter of ``model`` must be present."""
    if any(m.merged for _, m in lora_layers(model)):
        raise RuntimeError("unmerge the adapters (unmerge_lora) before loading new ones")
    expected = set(lora_state_dict(model))
    missing, unexpected = expected - set(state), set(state) - expected
    if missing or unexpected:
        raise KeyError(f"adapter state does not fit this model: missing {sorted(missing)[:4]} "
                       f"({len(missing)}), unexpected {sorted(unexpected)[:4]} ({len(unexpected)}); "
                       "was it saved with another LoRA target, rank or backbone?")
    model.load_state_dict(state, strict=False)


def parameter_report(model: nn.Module) -> dict[str, int | float]:
    """Trainable vs total parameters (shared tensors counted once)."""
    seen: set[int] = set()
    total = trainable = 0
    for p in model.parameters():
        if id(p) in seen:
            continue
        seen.add(id(p))
        total += p.numel()
        trainable += p.numel() if p.requires_grad else 0
    return {"trainable": trainable, "total": total, "trainable_fraction": trainable / max(total, 1)}

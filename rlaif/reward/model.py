"""The pixel reward model r_psi(frame) -> scalar, as an ensemble (PEBBLE uses 3)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import EnsembleModule, TensorDictModule, TensorDictModuleBase
from torch import nn

__all__ = ["RewardModelConfig", "RewardNet", "RewardModel", "save_reward_model", "load_reward_model"]


@dataclass
class RewardModelConfig:
    """Architecture of :class:`RewardModel` (saved beside its weights)."""

    channels: int = 32
    """Width of the conv layers."""
    hidden: int = 128
    """Width of the MLP head."""
    ensemble_size: int = 3
    """Independently initialised members (PEBBLE: 3); the reward is their mean."""


class RewardNet(nn.Module):
    """uint8 frames ``[..., 3, H, W]`` -> reward ``[..., 1]`` in (-1, 1).

    Four 3x3 convolutions (the first three with stride 2) and an adaptive
    average pool to 4x4 make it work at 64x64, 84x84 and 224x224 alike; the
    tanh bound keeps segment sums comparable, as in PEBBLE.
    """

    def __init__(self, channels: int = 32, hidden: int = 128) -> None:
        super().__init__()
        c = channels
        self.convs = nn.Sequential(
            nn.Conv2d(3, c, 3, stride=2), nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=2), nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=2), nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(4),
        )
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(16 * c, hidden), nn.ReLU(), nn.Linear(hidden, 1), nn.Tanh())

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.dtype != torch.uint8:
            raise TypeError(f"RewardNet expects uint8 pixels, got {pixels.dtype}")
        lead = pixels.shape[:-3]
        x = pixels.reshape(-1, *pixels.shape[-3:]).float().div(255.0).sub(0.5)  # (N, 3, H, W)
        return self.head(self.convs(x)).reshape(*lead, 1)


class RewardModel(TensorDictModuleBase):
    """Ensemble reward model: reads ``pixels``, writes ``reward`` (the members' mean).

    Args:
        config: architecture (:class:`RewardModelConfig`).

    Keyword Args:
        in_key: the frame key. Defaults to ``"pixels"``.
        out_key: the reward key. Defaults to ``"reward"``.

    The members are one :class:`RewardNet` copied by tensordict's
    :class:`~tensordict.nn.EnsembleModule` (stacked parameters, one vmapped call).
    :meth:`members` returns every member's reward, ``[E, ..., 1]``, which the
    preference loss trains.

    Examples:
        >>> model = RewardModel(RewardModelConfig(ensemble_size=3))
        >>> td = TensorDict({"pixels": torch.zeros(5, 3, 64, 64, dtype=torch.uint8)}, [5])
        >>> model(td)["reward"].shape
        torch.Size([5, 1])
        >>> model.members(td["pixels"]).shape
        torch.Size([3, 5, 1])
    """

    def __init__(self, config: RewardModelConfig | None = None, *, in_key="pixels", out_key="reward") -> None:
        super().__init__()
        self.config = config or RewardModelConfig()
        self.in_key, self.out_key = in_key, out_key
        self.in_keys, self.out_keys = [in_key], [out_key]
        net = TensorDictModule(RewardNet(self.config.channels, self.config.hidden), in_keys=["pixels"], out_keys=["r"])
        self.ensemble = EnsembleModule(net, num_copies=self.config.ensemble_size)
        # The template module's own parameters are unused by the ensemble's call: drop them from training.
        for p in net.parameters():
            p.requires_grad_(False)

    def members(self, pixels: torch.Tensor) -> torch.Tensor:
        """Every member's reward for ``pixels`` ``[..., 3, H, W]``: ``[E, ..., 1]``."""
        lead = pixels.shape[:-3]
        flat = pixels.reshape(-1, *pixels.shape[-3:])
        out = self.ensemble(TensorDict({"pixels": flat}, batch_size=[flat.shape[0]]))["r"]  # (E, N, 1)
        return out.reshape(out.shape[0], *lead, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_key, self.members(tensordict.get(self.in_key)).mean(0))
        return tensordict

    def trainable_parameters(self):
        return [p for p in self.parameters() if p.requires_grad]


def save_reward_model(path: str | Path, model: RewardModel, extra: dict | None = None) -> Path:
    """Write ``model.safetensors`` and ``model.json`` (config + ``extra``) into the directory ``path``."""
    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    tmp = path / "model.safetensors.tmp"
    save_file(state, str(tmp))
    tmp.replace(path / "model.safetensors")
    (path / "model.json").write_text(json.dumps({"config": asdict(model.config), "in_key": model.in_key,
                                                 "out_key": model.out_key, **(extra or {})}, indent=2))
    return path


def load_reward_model(path: str | Path) -> RewardModel:
    """Load a model written by :func:`save_reward_model` (safetensors: no pickle)."""
    from safetensors.torch import load_file

    path = Path(path)
    meta_path, weights = path / "model.json", path / "model.safetensors"
    if not meta_path.exists() or not weights.exists():
        raise FileNotFoundError(f"{path} is not a reward model directory (needs model.json and model.safetensors)")
    meta = json.loads(meta_path.read_text())
    model = RewardModel(RewardModelConfig(**meta["config"]), in_key=meta["in_key"], out_key=meta["out_key"])
    missing, unexpected = model.load_state_dict(load_file(str(weights)), strict=False)
    if missing or unexpected:
        raise ValueError(f"{weights} does not match the architecture in {meta_path}: "
                         f"missing {missing[:5]}, unexpected {unexpected[:5]}")
    return model

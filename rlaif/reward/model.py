"""The reward model r_psi -> scalar per step, as an ensemble (PEBBLE uses 3), on a chosen input.

Its input (:data:`REWARD_INPUTS`, ``RewardModelConfig.input``) is saved in its ``model.json`` and checked
wherever a saved model is used (:func:`check_reward_input`):

* ``"pixels"``: the uint8 frame reached by the step (:class:`RewardNet`, a small CNN; RL-VLM-F's choice);
* ``"state"``: the state vector reached by the step (``observation``; an MLP, :class:`StateRewardNet`);
* ``"state_action"``: that state and the step's action (PEBBLE's ``r(s, a)``).

A replay row holds the state a transition reached and the action that reached it, so all three read one row.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import EnsembleModule, TensorDictModule, TensorDictModuleBase
from torch import nn

__all__ = [
    "REWARD_INPUTS", "check_frames", "check_reward_input", "RewardModelConfig", "RewardNet", "StateRewardNet",
    "RewardModel", "save_reward_model", "load_reward_model", "fit_reward_norm"]

REWARD_INPUTS = ("pixels", "state", "state_action")
"""What a :class:`RewardModel` reads: the frame, the state, or the state and the action."""


@dataclass
class RewardModelConfig:
    """Architecture of :class:`RewardModel` (saved beside its weights)."""

    channels: int = 32
    """Width of the conv layers."""
    hidden: int = 128
    """Width of the MLP head."""
    ensemble_size: int = 3
    """Independently initialised members (PEBBLE: 3); the reward is their mean."""
    input: str = "pixels"
    """``pixels`` | ``state`` | ``state_action`` (:data:`REWARD_INPUTS`)."""
    state_dim: int = 39
    """State inputs: the observation's size (Meta-World's 39)."""
    action_dim: int = 4
    """``state_action``: the action's size (Meta-World's 4)."""
    depth: int = 3
    """State inputs: hidden layers of the MLP (PEBBLE: 3 of 256)."""

    def __post_init__(self) -> None:
        if self.input not in REWARD_INPUTS:
            raise ValueError(f"the reward model's input must be one of {', '.join(REWARD_INPUTS)}, got {self.input!r}")
        for k in ("channels", "hidden", "ensemble_size", "state_dim", "action_dim", "depth"):
            if getattr(self, k) < 1:
                raise ValueError(f"RewardModelConfig.{k} must be >= 1, got {getattr(self, k)}")

    @property
    def features(self) -> int:
        """State inputs: the size of the vector the MLP reads."""
        return self.state_dim + (self.action_dim if self.input == "state_action" else 0)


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


class StateRewardNet(nn.Module):
    """float vectors ``[..., D]`` (the state, or the state and the action) -> reward ``[..., 1]`` in (-1, 1):
    PEBBLE's reward MLP (``depth`` hidden layers of ``hidden`` units, ReLU, a tanh output)."""

    def __init__(self, features: int, hidden: int = 256, depth: int = 3) -> None:
        super().__init__()
        layers, width = [], features
        for _ in range(depth):
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        self.net = nn.Sequential(*layers, nn.Linear(width, 1), nn.Tanh())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


# RewardNet's parameters, in layer order (the fused path relies on this layout).
_FUSED_KEYS = [(part, idx, kind) for part, idx in (("convs", "0"), ("convs", "2"), ("convs", "4"), ("convs", "6"),
                                                   ("head", "1"), ("head", "3")) for kind in ("weight", "bias")]


class RewardModel(TensorDictModuleBase):
    """Ensemble reward model: reads ``pixels``, writes ``reward`` (the members' mean).

    Args:
        config: architecture (:class:`RewardModelConfig`).

    Keyword Args:
        in_key: the frame key. Defaults to ``"pixels"``.
        out_key: the reward key. Defaults to ``"reward"``.

    The members are one :class:`RewardNet` copied by tensordict's
    :class:`~tensordict.nn.EnsembleModule` (stacked parameters; its vmapped
    call is :meth:`vmapped_members`, the reference). Both the training path
    (:meth:`members`, ``[E, ..., 1]``, what the preference loss trains) and
    inference (:meth:`predict`, :meth:`fast_members`, and ``forward`` when
    gradients are off, as inside :class:`~rlaif.reward.RewardModelTransform`)
    take a fused pass instead of the vmapped one: the members' weights are
    stacked into one convolution per layer (the first shared across members,
    the others grouped with ``groups=E``) and one batched matmul per head
    layer, in channels-last layout, with the ``/255 - 0.5`` input scaling
    folded into the first layer. For training the fused weights are a
    differentiable view of the parameters; for inference they are detached
    and cached, rebuilt whenever a parameter changes (optimizer step,
    ``load_state_dict``), and nothing about them is saved. Every path equals
    :meth:`vmapped_members` to float tolerance, gradients included.

    Examples:
        >>> model = RewardModel(RewardModelConfig(ensemble_size=3))
        >>> td = TensorDict({"pixels": torch.zeros(5, 3, 64, 64, dtype=torch.uint8)}, [5])
        >>> model(td)["reward"].shape
        torch.Size([5, 1])
        >>> model.members(td["pixels"]).shape
        torch.Size([3, 5, 1])
        >>> model.predict(td["pixels"]).shape  # no grad, fused members
        torch.Size([5, 1])
    """

    def __init__(self, config: RewardModelConfig | None = None, *, in_key="pixels", out_key="reward") -> None:
        super().__init__()
        self.config = config or RewardModelConfig()
        self.in_key, self.out_key = in_key, out_key
        self.input = self.config.input
        self.in_keys = ([in_key] if self.input == "pixels" else
                        ["observation"] + (["action"] if self.input == "state_action" else []))
        self.out_keys = [out_key]
        if self.input == "pixels":
            net = TensorDictModule(RewardNet(self.config.channels, self.config.hidden), in_keys=["pixels"],
                                   out_keys=["r"])
        else:
            net = TensorDictModule(StateRewardNet(self.config.features, self.config.hidden, self.config.depth),
                                   in_keys=["x"], out_keys=["r"])
        self.ensemble = EnsembleModule(net, num_copies=self.config.ensemble_size)
        # The template module's own parameters are unused by the ensemble's call: drop them from training.
        for p in net.parameters():
            p.requires_grad_(False)
        self._fused: tuple | None = None  # (parameters, their versions, fused weights)
        self.frames: dict | None = None
        """The frames contract of a saved pixel model (``image_size``, ``camera``, ``frame_stride``)."""

    @property
    def event_dims(self) -> int:
        """Trailing dimensions of one step's input: 3 for a frame ``[3, H, W]``, 1 for a state vector."""
        return 3 if self.input == "pixels" else 1

    def input_of(self, td: TensorDictBase) -> torch.Tensor:
        """This model's input, read from ``td``'s :attr:`in_keys`: the uint8 frames ``[..., 3, H, W]``, or the
        float state (and action) ``[..., D]``."""
        missing = [k for k in self.in_keys if k not in td.keys(True)]
        if missing:
            raise KeyError(f"the reward model reads {self.in_keys} (input {self.input!r}), but the TensorDict has "
                           f"no {missing}; it has {sorted(map(str, td.keys(True, True)))}")
        if self.input == "pixels":
            return td.get(self.in_key)
        obs = td.get("observation").float()
        return torch.cat([obs, td.get("action").float()], -1) if self.input == "state_action" else obs

    def members(self, x: torch.Tensor) -> torch.Tensor:
        """Every member's reward for inputs ``x`` (:meth:`input_of`): ``[E, ..., 1]``, with gradients.

        Pixels: one pass of grouped convolutions over the stacked parameters (about 1.8x faster to train than
        :meth:`vmapped_members` on one CPU core; the same function). State inputs: the vmapped ensemble."""
        if self.input != "pixels":
            return self.vmapped_members(x)
        return self._grouped(x, self._fuse())

    def vmapped_members(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`members` computed by tensordict's vmapped :class:`~tensordict.nn.EnsembleModule` call over
        the member net: the reference the grouped pixel passes are tested against."""
        lead = x.shape[:x.ndim - self.event_dims]
        flat = x.reshape(-1, *x.shape[x.ndim - self.event_dims:])
        if self.input == "pixels":
            td = TensorDict({"pixels": flat}, batch_size=[flat.shape[0]])
        else:
            if flat.shape[-1] != self.config.features:
                raise ValueError(f"the reward model reads {self.config.features} features per step (input "
                                 f"{self.input!r}), got {flat.shape[-1]}")
            td = TensorDict({"x": flat.float()}, batch_size=[flat.shape[0]])
        out = self.ensemble(td)["r"]  # (E, N, 1)
        return out.reshape(out.shape[0], *lead, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = self.input_of(tensordict)
        reward = self.members(x).mean(0) if torch.is_grad_enabled() else self.predict(x)
        tensordict.set(self.out_key, reward)
        return tensordict

    # ------------------------------------------------------------------ inference
    def _fuse(self) -> list[torch.Tensor]:
        """The members' stacked weights laid out for one grouped pass (differentiable: a view of the parameters).

        The input normalisation is folded into the first convolution: ``conv(x / 255 - 0.5) = conv'(x)`` with
        ``w' = w / 255`` and ``b' = b - 0.5 * sum(w)`` (exact: the convolutions have no padding).
        """
        p = self.ensemble.params_td
        w0, b0, w2, b2, w4, b4, w6, b6, h1w, h1b, h3w, h3b = (p.get(("module",) + k) for k in _FUSED_KEYS)
        e, c = w0.shape[:2]
        cl = torch.channels_last
        return [
            (w0 / 255.0).reshape(e * c, *w0.shape[2:]).contiguous(memory_format=cl),
            (b0 - 0.5 * w0.sum((2, 3, 4))).reshape(e * c),
            *(t for w, b in ((w2, b2), (w4, b4), (w6, b6))
              for t in (w.reshape(e * c, *w.shape[2:]).contiguous(memory_format=cl), b.reshape(e * c))),
            h1w.transpose(1, 2).contiguous(), h1b.unsqueeze(1).contiguous(),  # (E, K, H), (E, 1, H)
            h3w.transpose(1, 2).contiguous(), h3b.unsqueeze(1).contiguous(),  # (E, H, 1), (E, 1, 1)
        ]

    def _fused_weights(self) -> list[torch.Tensor]:
        """:meth:`_fuse` detached, cached until a parameter changes (the inference path)."""
        # Checking the parameters' identities and in-place versions is cheap (a TensorDict lookup per leaf is not).
        # The cache holds the parameters themselves, so an identity can't be reused by a replacement tensor.
        params = tuple(self.ensemble.params_td.parameters())
        versions = tuple((t._version, t.data_ptr()) for t in params)  # data_ptr: `.to()` swaps `.data` in place
        if (self._fused is not None and len(params) == len(_FUSED_KEYS) and self._fused[1] == versions
                and all(a is b for a, b in zip(self._fused[0], params))):
            return self._fused[2]
        with torch.no_grad():
            fused = self._fuse()
        self._fused = (params, versions, fused)
        return fused

    @staticmethod
    def _grouped(pixels: torch.Tensor, weights: list[torch.Tensor]) -> torch.Tensor:
        """Every member on ``pixels`` in one pass of grouped convolutions: ``[E, ..., 1]``."""
        if pixels.dtype != torch.uint8:
            raise TypeError(f"RewardModel expects the env's raw uint8 frames [..., 3, H, W], got {pixels.dtype} "
                            "pixels: give it the frames before any conversion (in a TransformedEnv, append "
                            "RewardModelTransform before ToTensorImage, or let ToTensorImage write another key)")
        w0, b0, w2, b2, w4, b4, w6, b6, h1w, h1b, h3w, h3b = weights
        e = h1w.shape[0]
        lead = pixels.shape[:-3]
        x = pixels.reshape(-1, *pixels.shape[-3:]).to(w0.dtype, memory_format=torch.channels_last)  # (N, 3, H, W)
        n = x.shape[0]
        x = F.conv2d(x, w0, b0, stride=2).relu_()  # (N, E*C, H', W'): every member reads the same frame
        x = F.conv2d(x, w2, b2, stride=2, groups=e).relu_()
        x = F.conv2d(x, w4, b4, stride=2, groups=e).relu_()
        x = F.conv2d(x, w6, b6, stride=1, groups=e).relu_()
        x = F.adaptive_avg_pool2d(x, 4).reshape(n, e, -1).transpose(0, 1)  # (E, N, C*16), RewardNet's flatten order
        x = torch.baddbmm(h1b, x, h1w).relu_()  # (E, N, hidden)
        out = torch.baddbmm(h3b, x, h3w).tanh_()  # (E, N, 1)
        return out.reshape(e, *lead, 1)

    @torch.no_grad()
    def fast_members(self, x: torch.Tensor) -> torch.Tensor:
        """Like :meth:`members` (``[E, ..., 1]``) without gradients (pixels: the fused inference path)."""
        if self.input != "pixels":
            return self.vmapped_members(x)
        return self._grouped(x, self._fused_weights())

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """The ensemble's mean reward ``[..., 1]`` for inputs ``x`` (uint8 frames ``[..., 3, H, W]`` or states
        ``[..., D]``, :meth:`input_of`), without gradients."""
        return self.fast_members(x).mean(0)

    def trainable_parameters(self):
        return [p for p in self.parameters() if p.requires_grad]


def fit_reward_norm(reward_fn: Callable[[torch.Tensor], torch.Tensor], frames: torch.Tensor, *,
                    max_frames: int = 4096, seed: int = 0, chunk: int = 512, event_dims: int = 3) -> dict[str, float]:
    """The standardisation of a reward: ``{"loc": mean, "scale": std}`` of ``reward_fn`` (inputs ``[n, ...]`` ->
    rewards ``[n]`` or ``[n, 1]``) over ``frames`` (``[..., 3, H, W]``; with ``event_dims=1`` state vectors
    ``[..., D]``), at most ``max_frames`` of them drawn without replacement by a generator seeded with ``seed``.

    Saved with a reward as ``reward_norm`` (:func:`save_reward_model`, :func:`~rlaif.reward.liv.save_liv`) and
    applied by ``rlaif train-policy --reward-normalise`` as ``(reward - loc) / scale`` (TorchRL's
    ``RewardScaling(loc, scale, standard_normal=True)``).
    """
    frames = frames.reshape(-1, *frames.shape[frames.ndim - event_dims:])
    if frames.shape[0] == 0:
        raise ValueError("fit_reward_norm got no frames: the reward's standardisation needs the frames it is fit on")
    gen = torch.Generator().manual_seed(seed)
    frames = frames[torch.randperm(frames.shape[0], generator=gen)[:max_frames]]
    with torch.no_grad():
        raw = torch.cat([reward_fn(frames[i:i + chunk]).reshape(-1) for i in range(0, frames.shape[0], chunk)])
    return {"loc": float(raw.mean()), "scale": max(float(raw.std()), 1e-6) if raw.numel() > 1 else 1.0}


def save_reward_model(path: str | Path, model: RewardModel, extra: dict | None = None,
                      frames: dict | None = None) -> Path:
    """Write ``model.safetensors`` and ``model.json`` (config + ``extra``) into the directory ``path``.

    ``frames``: a pixel model's input contract, the frames it was trained on (``image_size``, ``camera``,
    ``frame_stride``); :class:`~rlaif.reward.RewardModelTransform` and ``rlaif train-policy`` refuse frames of
    another size or camera (the stride is recorded for the segments a teacher is shown, not checked per frame).
    The input kind (``config.input``) is saved with the config and checked by :func:`check_reward_input`.
    """
    from rlaif.utils.io import atomic_save_tensors, atomic_write_text

    path = Path(path)
    atomic_save_tensors(path / "model.safetensors", model.state_dict())
    meta = {"config": asdict(model.config), "in_key": model.in_key, "out_key": model.out_key, **(extra or {})}
    if frames is not None:
        meta["frames"] = frames
    atomic_write_text(path / "model.json", json.dumps(meta, indent=2))
    return path


def check_frames(expected: dict | None, *, image_size: int | None = None, camera: str | None = None,
                 source: str = "the reward model") -> None:
    """Raise ``ValueError`` naming both values when frames differ from a model's input contract."""
    if not expected:
        return
    for name, got in (("image_size", image_size), ("camera", camera)):
        want = expected.get(name)
        if got is not None and want is not None and got != want:
            raise ValueError(f"{source} was trained on {name}={want!r} frames, but this env gives {name}={got!r}; "
                             f"use {name}={want!r} (e.g. --{name.replace('_', '-')} {want}) or retrain it on these "
                             "frames")


def check_reward_input(meta: dict | RewardModel, expected: str | None = None, *, state_dim: int | None = None,
                       action_dim: int | None = None, source: str = "the reward model") -> str:
    """The input kind of a saved model (its ``model.json`` dict, or a loaded model); raise ``ValueError`` naming
    both when it is not ``expected`` or its state / action sizes differ from the env's. Returns the kind."""
    config = meta.config if isinstance(meta, RewardModel) else RewardModelConfig(**meta.get("config", {}))
    kind = config.input
    if expected is not None and kind != expected:
        raise ValueError(f"{source} reads {kind!r} but {expected!r} was asked for; pass --reward-input {kind} "
                         f"(or train a reward model on {expected!r})")
    if kind != "pixels":
        for name, want, got in (("state", config.state_dim, state_dim),
                                ("action", config.action_dim if kind == "state_action" else None, action_dim)):
            if want is not None and got is not None and want != got:
                raise ValueError(f"{source} reads a {name} of size {want}, but this env gives size {got}; "
                                 "retrain it on this env")
    return kind


def load_reward_model(path: str | Path) -> RewardModel:
    """Load a model written by :func:`save_reward_model` (safetensors: no pickle)."""
    from safetensors.torch import load_file

    path = Path(path)
    meta_path, weights = path / "model.json", path / "model.safetensors"
    if not meta_path.exists() or not weights.exists():
        raise FileNotFoundError(f"{path} is not a reward model directory (needs model.json and model.safetensors)")
    try:
        meta = json.loads(meta_path.read_text())
        model = RewardModel(RewardModelConfig(**meta["config"]), in_key=meta["in_key"], out_key=meta["out_key"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{meta_path} is not a reward model's description ({type(exc).__name__}: {exc}); it "
                         "should be the model.json that save_reward_model (rlaif train-reward) wrote: retrain the "
                         "reward model or restore the file") from None
    try:
        state = load_file(str(weights))
    except Exception as exc:  # safetensors' SafetensorError: truncated or not a safetensors file
        raise ValueError(f"{weights} is not a readable safetensors file ({exc}); it may be truncated by a killed "
                         "job: retrain the reward model (rlaif train-reward) or restore the file") from None
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [f"{k} {tuple(state[k].shape)} (expected {tuple(v.shape)})" for k, v in expected.items()
              if k in state and state[k].shape != v.shape]
    if missing or unexpected or shapes:
        raise ValueError(f"{weights} does not match the architecture in {meta_path}: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}, other shapes {shapes[:3]}; the two files come from different "
                         "models: retrain the reward model or restore the pair")
    model.load_state_dict(state)
    model.frames = meta.get("frames")
    return model

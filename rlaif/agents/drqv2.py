"""DrQ-v2 (Yarats et al., 2022) as TorchRL components: networks, augmentation, schedule, loss.

The algorithm is that of ``facebookresearch/drqv2`` (``drqv2.py``), one update::

    obs, next_obs = aug(obs), aug(next_obs)
    h = encoder(obs);  with no_grad: h' = encoder(next_obs)
    critic:  y = r + discount * min(Q1', Q2')(h', a'),  a' ~ clip-noise(actor(h'), std, 0.3)
             L_Q = mse(Q1(h, a), y) + mse(Q2(h, a), y)    -> critic and encoder step
    actor:   L_pi = -min(Q1, Q2)(h.detach(), a~),  a~ ~ clip-noise(actor(h.detach()), std, 0.3)
    target critic <- soft update (tau = 0.01)

``discount`` is ``gamma ** n`` (times 0 after a termination) for the n-step
return ``r`` that :class:`~rlaif.agents.FrameReplay` computes at sample time.

Why not TorchRL's ``TD3Loss``: it takes ``a'`` from a (delayed) target actor
with fixed noise, scores the actor with Q1 alone, and has no shared encoder
whose gradient must come from the critic only. :class:`DrQV2Loss` is the
exact DrQ-v2 update written as a ``LossModule`` instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.objectives import LossModule

from rlaif.utils.image import RandomShiftsAug  # noqa: F401  (DrQ-v2's augmentation; re-exported here)

__all__ = [
    "LinearSchedule",
    "Encoder",
    "Actor",
    "Critic",
    "RandomShiftsAug",
    "DrQV2Policy",
    "DrQV2Loss",
    "clipped_noise_action",
    "orthogonal_init_",
]


@dataclass(frozen=True)
class LinearSchedule:
    """A value going linearly from ``init`` to ``final`` over ``duration`` steps, then constant.

    DrQ-v2's ``'linear(1.0,0.1,500000)'`` string, typed.

    Examples:
        >>> s = LinearSchedule(1.0, 0.1, 100)
        >>> s(0), s(50), s(100), s(1000)
        (1.0, 0.55, 0.1, 0.1)
    """

    init: float
    final: float
    duration: int

    def __post_init__(self) -> None:
        if self.duration <= 0:
            raise ValueError(f"LinearSchedule.duration must be positive, got {self.duration}")

    def __call__(self, step: int) -> float:
        mix = min(max(step / self.duration, 0.0), 1.0)
        return round((1.0 - mix) * self.init + mix * self.final, 12)


def orthogonal_init_(m: nn.Module) -> None:
    """DrQ-v2's ``utils.weight_init``: orthogonal weights (conv gain ``relu``), zero biases."""
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight.data)
        if m.bias is not None:
            m.bias.data.fill_(0.0)
    elif isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
        nn.init.orthogonal_(m.weight.data, nn.init.calculate_gain("relu"))
        if m.bias is not None:
            m.bias.data.fill_(0.0)


class Encoder(nn.Module):
    """uint8 stacked frames ``[B, 3k, H, W]`` -> flat features ``[B, 32 * h * w]`` (``h = (H-1)//2 - 5``).

    Four 3x3 convolutions of 32 channels, the first with stride 2, on ``x / 255 - 0.5``.
    Takes uint8 or float frames (0-255 scale).
    """

    def __init__(self, in_channels: int, *, channels: int = 32, channels_last: bool = False) -> None:
        super().__init__()
        c = channels
        # in-place ReLUs: a convolution's backward does not need its output, so this is safe and saves a copy
        self.convnet = nn.Sequential(
            nn.Conv2d(in_channels, c, 3, stride=2), nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 3, stride=1), nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 3, stride=1), nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 3, stride=1), nn.ReLU(inplace=True),
        )
        self.apply(orthogonal_init_)
        self.channels_last = bool(channels_last)
        if self.channels_last:  # NHWC convolutions (faster with oneDNN / cuDNN; see benchmarks/bench_drqv2.py)
            self.convnet.to(memory_format=torch.channels_last)

    @staticmethod
    def out_dim(image_size: int, channels: int = 32) -> int:
        side = (image_size - 3) // 2 + 1 - 6
        return channels * side * side

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        # conv(x / 255 - 0.5) computed as conv'(x) with W' = W / 255, b' = b - 0.5 sum(W): the same
        # function (and gradients) without normalising a full copy of the batch first
        first = self.convnet[0]
        w, b = first.weight, first.bias
        x = pixels.float()
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        x = F.conv2d(x, w / 255.0, b - 0.5 * w.sum(dim=(1, 2, 3)), stride=first.stride)
        return self.convnet[1:](x).flatten(1)  # (B, repr_dim)


def _trunk(repr_dim: int, feature_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())


class Actor(nn.Module):
    """Features ``[B, repr_dim]`` -> tanh mean action ``[B, A]`` (its own trunk, then a 2-layer MLP)."""

    def __init__(self, repr_dim: int, action_dim: int, *, feature_dim: int = 50, hidden_dim: int = 1024) -> None:
        super().__init__()
        self.trunk = _trunk(repr_dim, feature_dim)
        self.policy = nn.Sequential(
            nn.Linear(feature_dim, hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, action_dim),
        )
        self.apply(orthogonal_init_)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.policy(self.trunk(h)))


class Critic(nn.Module):
    """``(features, action)`` -> twin Q-values ``(q1, q2)``, each ``[B, 1]`` (one shared trunk)."""

    def __init__(self, repr_dim: int, action_dim: int, *, feature_dim: int = 50, hidden_dim: int = 1024) -> None:
        super().__init__()
        self.trunk = _trunk(repr_dim, feature_dim)

        def q() -> nn.Sequential:
            return nn.Sequential(
                nn.Linear(feature_dim + action_dim, hidden_dim), nn.ReLU(inplace=True),
                nn.Linear(hidden_dim, hidden_dim), nn.ReLU(inplace=True),
                nn.Linear(hidden_dim, 1),
            )

        self.Q1, self.Q2 = q(), q()
        self.apply(orthogonal_init_)

    def forward(self, h: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.trunk(h), action], dim=-1)
        return self.Q1(x), self.Q2(x)


def clipped_noise_action(mean: torch.Tensor, std: float, clip: float | None) -> torch.Tensor:
    """DrQ-v2's ``TruncatedNormal(mean, std).sample(clip)``.

    ``mean + clamp(std * eps, -clip, clip)``, clamped into ``(-1, 1)`` with a
    straight-through gradient (so the actor gets gradients at the bounds too).
    """
    eps = torch.randn_like(mean) * std
    if clip is not None:
        eps = eps.clamp(-clip, clip)
    x = mean + eps
    bound = 1.0 - 1e-6
    return x - x.detach() + x.detach().clamp(-bound, bound)


class DrQV2Policy(TensorDictModuleBase):
    """Acting policy: ``pixels`` (stacked uint8) -> ``action``.

    Under ``set_exploration_type(DETERMINISTIC)`` (evaluation) it returns the
    actor's mean; otherwise the mean plus unclipped Gaussian noise of std
    ``self.stddev`` (set from the schedule by the trainer), as DrQ-v2 acts.

    Args:
        encoder: an :class:`Encoder`.
        actor: an :class:`Actor`.

    Keyword Args:
        in_key: the stacked frames key. Defaults to ``"pixels"``.
        out_key: the action key. Defaults to ``"action"``.
        stddev: initial exploration std. Defaults to 1.0.

    Examples:
        >>> enc = Encoder(9); actor = Actor(Encoder.out_dim(32), 4, hidden_dim=32)
        >>> policy = DrQV2Policy(enc, actor)
        >>> td = TensorDict({"pixels": torch.zeros(2, 9, 32, 32, dtype=torch.uint8)}, [2])
        >>> policy(td)["action"].shape
        torch.Size([2, 4])
    """

    def __init__(self, encoder: nn.Module, actor: nn.Module, *, in_key: NestedKey = "pixels",
                 out_key: NestedKey = "action", stddev: float = 1.0) -> None:
        super().__init__()
        self.encoder, self.actor = encoder, actor
        self.in_keys, self.out_keys = [in_key], [out_key]
        # a buffer, so collectors' weight sync carries the scheduled std to worker processes
        self.register_buffer("_stddev", torch.tensor(float(stddev)))

    @property
    def stddev(self) -> float:
        return float(self._stddev)

    @stddev.setter
    def stddev(self, value: float) -> None:
        self._stddev.fill_(float(value))

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pixels = tensordict.get(self.in_keys[0])
        lead = pixels.shape[:-3]
        mean = self.actor(self.encoder(pixels.reshape(-1, *pixels.shape[-3:])))
        if exploration_type() in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
            action = mean
        else:
            action = clipped_noise_action(mean, self.stddev, None)
        tensordict.set(self.out_keys[0], action.reshape(*lead, -1))
        return tensordict


class DrQV2Loss(LossModule):
    """The DrQ-v2 update as a TorchRL ``LossModule``.

    ``forward`` returns ``loss_critic`` (to step the encoder and critic),
    ``loss_actor`` (to step the actor; computed on detached features, so it
    gives the encoder no gradient) and diagnostics, both from one augmented
    batch. :meth:`update` is the original's order: critic step first, then the
    actor loss with the updated critic (the critic's gradients from the actor
    loss are discarded by the next ``zero_grad``, as in DrQ-v2).

    The target critic is ``target_critic_params``, updated by TorchRL's
    ``SoftUpdate(loss, tau=0.01)``.

    Args:
        encoder: :class:`Encoder` (any ``pixels -> features`` module).
        actor: :class:`Actor` (``features -> mean action``).
        critic: :class:`Critic` (``(features, action) -> (q1, q2)``).

    Keyword Args:
        stddev: exploration std of ``a'`` and of the actor's action; set it from the
            schedule before each update. Defaults to 1.0.
        stddev_clip: noise clip. Defaults to 0.3.
        augmentation: applied to ``pixels`` and ``("next", "pixels")``; ``None`` for none.
            Defaults to ``RandomShiftsAug(4)``.

    Examples:
        >>> enc = Encoder(9); rd = Encoder.out_dim(32)
        >>> loss = DrQV2Loss(enc, Actor(rd, 4, hidden_dim=32), Critic(rd, 4, hidden_dim=32))
        >>> batch = TensorDict({"pixels": torch.zeros(8, 9, 32, 32, dtype=torch.uint8), "action": torch.zeros(8, 4),
        ...     "discount": torch.full((8, 1), 0.97), ("next", "pixels"): torch.zeros(8, 9, 32, 32, dtype=torch.uint8),
        ...     ("next", "reward"): torch.ones(8, 1)}, [8])
        >>> sorted(loss(batch).keys())
        ['critic_q1', 'critic_q2', 'critic_target_q', 'loss_actor', 'loss_critic']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``loss.set_keys(...)``).

        Attributes:
            pixels: the stacked frames (and ``("next", pixels)``). Defaults to ``"pixels"``.
            action: the action taken. Defaults to ``"action"``.
            reward: the (n-step) reward, read under ``"next"``. Defaults to ``"reward"``.
            discount: ``gamma ** n`` times ``1 - terminated``. Defaults to ``"discount"``.
        """

        pixels: NestedKey = "pixels"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        discount: NestedKey = "discount"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_critic", "loss_actor", "critic_q1", "critic_q2", "critic_target_q"]

    encoder: nn.Module
    actor: nn.Module
    critic: nn.Module
    critic_params: TensorDictParams
    target_critic_params: TensorDictParams

    def __init__(self, encoder: nn.Module, actor: nn.Module, critic: nn.Module, *, stddev: float = 1.0,
                 stddev_clip: float = 0.3, augmentation: nn.Module | None = RandomShiftsAug(4)) -> None:
        super().__init__()
        # Plain modules, kept as they are: the encoder and actor are shared with the acting policy.
        self.encoder, self.actor = encoder, actor
        self.convert_to_functional(critic, "critic", create_target_params=True)
        self.augmentation = augmentation
        self.stddev = float(stddev)
        self.stddev_clip = float(stddev_clip)

    def _critic(self, params, h: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with params.to_module(self.critic):
            return self.critic(h, a)

    def critic_loss(self, tensordict: TensorDictBase) -> tuple[TensorDict, torch.Tensor]:
        """``(losses, h)``: the critic loss (gradients to the critic and encoder) and the detached features."""
        keys = self.tensor_keys
        obs = tensordict.get(keys.pixels)
        next_obs = tensordict.get(("next", keys.pixels))
        action = tensordict.get(keys.action)
        reward = tensordict.get(("next", keys.reward))
        discount = tensordict.get(keys.discount)
        if self.augmentation is not None:
            obs, next_obs = self.augmentation(obs), self.augmentation(next_obs)
        h = self.encoder(obs)  # (B, repr_dim); the encoder learns through this loss only
        with torch.no_grad():
            h_next = self.encoder(next_obs)
            next_action = clipped_noise_action(self.actor(h_next), self.stddev, self.stddev_clip)
            tq1, tq2 = self._critic(self.target_critic_params, h_next, next_action)
            target_q = reward + discount * torch.min(tq1, tq2)  # (B, 1)
        q1, q2 = self._critic(self.critic_params, h, action)
        loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
        out = TensorDict(loss_critic=loss, critic_q1=q1.detach().mean(), critic_q2=q2.detach().mean(),
                         critic_target_q=target_q.mean())
        return out, h.detach()

    def actor_loss(self, h: torch.Tensor) -> torch.Tensor:
        """``-min(Q1, Q2)`` of a clipped-noise action on detached features ``h`` (no encoder gradient)."""
        pi = clipped_noise_action(self.actor(h.detach()), self.stddev, self.stddev_clip)
        q1, q2 = self._critic(self.critic_params, h.detach(), pi)
        return -torch.min(q1, q2).mean()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        out, h = self.critic_loss(tensordict)
        out["loss_actor"] = self.actor_loss(h)
        return out

    def update(self, tensordict: TensorDictBase, critic_optim: torch.optim.Optimizer,
               actor_optim: torch.optim.Optimizer) -> TensorDict:
        """One ``DrQV2Agent.update``: step the encoder + critic on the critic loss, then the actor
        on the actor loss computed with the *updated* critic (as the original orders it).

        ``critic_optim`` holds the encoder and ``critic_params``, ``actor_optim`` the actor's parameters.
        """
        out, h = self.critic_loss(tensordict)
        critic_optim.zero_grad(set_to_none=True)
        out["loss_critic"].backward()
        critic_optim.step()
        loss_actor = self.actor_loss(h)
        actor_optim.zero_grad(set_to_none=True)
        # only the actor's gradients are used: skip the critic's weight gradients (the original computes
        # and later discards them)
        loss_actor.backward(inputs=[p for g in actor_optim.param_groups for p in g["params"]])
        actor_optim.step()
        out["loss_actor"] = loss_actor
        return out.detach()

"""PEBBLE's Bradley-Terry preference loss (seed paper Eq. 1-2) as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from rlaif.reward.model import RewardModel

__all__ = ["PreferenceLoss"]


class PreferenceLoss(LossModule):
    """Bradley-Terry loss on pairs of segments, one term per ensemble member.

    For segments sigma^0, sigma^1 and label y = P[sigma^1 > sigma^0]
    (1.0, 0.0, or 0.5 for a tie), with R^i = sum_t r_psi(s^i_t)::

        P_psi[sigma^1 > sigma^0] = exp R^1 / (exp R^0 + exp R^1) = sigmoid(R^1 - R^0)
        loss = -E[ (1 - y) log P_psi[sigma^0 > sigma^1] + y log P_psi[sigma^1 > sigma^0] ]

    i.e. binary cross-entropy on the logit ``R^1 - R^0``; ties train towards
    ``P = 0.5``. Each member gets the loss on the same batch (PEBBLE trains its
    members on different bootstrap samples; the independent initialisations of
    the members are what keeps them apart here). Pairs whose preference is NaN
    (an abstained label) are ignored.

    Args:
        reward_model: the :class:`~rlaif.reward.RewardModel` to train.

    Input keys (``set_keys`` renames them): ``("segment_0", "pixels")`` and
    ``("segment_1", "pixels")`` uint8 ``[N, T, 3, H, W]``, ``"preference"``
    float ``[N]``. A state reward model (``RewardModelConfig(input="state")``
    or ``"state_action"``) reads ``("segment_i", "observation")`` ``[N, T, D]``
    (and ``("segment_i", "action")``) instead of the frames.

    Returns a TensorDict with ``loss_reward`` (to minimise), and the detached
    metrics ``accuracy`` (share of decided pairs whose sign the ensemble mean
    gets right) and ``logit_abs`` (mean ``|R^1 - R^0|``).

    Examples:
        >>> model = RewardModel()
        >>> loss = PreferenceLoss(model)
        >>> batch = TensorDict({
        ...     "segment_0": {"pixels": torch.zeros(4, 5, 3, 64, 64, dtype=torch.uint8)},
        ...     "segment_1": {"pixels": torch.ones(4, 5, 3, 64, 64, dtype=torch.uint8)},
        ...     "preference": torch.tensor([1.0, 0.0, 0.5, 1.0]),
        ... }, [4])
        >>> loss(batch)["loss_reward"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys.

        Attributes:
            segment_0 (NestedKey): sub-TensorDict of the first segment. Defaults to ``"segment_0"``.
            segment_1 (NestedKey): sub-TensorDict of the second segment. Defaults to ``"segment_1"``.
            pixels (NestedKey): frames inside each segment. Defaults to ``"pixels"``.
            preference (NestedKey): the label, 1.0 when segment_1 is better. Defaults to ``"preference"``.
        """

        segment_0: NestedKey = "segment_0"
        segment_1: NestedKey = "segment_1"
        pixels: NestedKey = "pixels"
        preference: NestedKey = "preference"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_reward", "accuracy", "logit_abs"]

    def __init__(self, reward_model: RewardModel) -> None:
        super().__init__()
        self.reward_model = reward_model
        self._set_in_keys()

    @property
    def _reads_pixels(self) -> bool:
        return getattr(self.reward_model, "input", "pixels") == "pixels"

    def _step_keys(self) -> list:
        return [self.tensor_keys.pixels] if self._reads_pixels else list(self.reward_model.in_keys)

    def _set_in_keys(self) -> None:
        k = self.tensor_keys
        self._in_keys = [(seg, key) for seg in (k.segment_0, k.segment_1) for key in self._step_keys()] + [k.preference]

    @property
    def in_keys(self):
        return self._in_keys

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    def segment_returns(self, x: torch.Tensor) -> torch.Tensor:
        """Per-member segment returns: inputs ``[N, T, ...]`` (frames ``[N, T, 3, H, W]`` or states
        ``[N, T, D]``) -> ``[E, N]``."""
        return self.reward_model.members(x).squeeze(-1).sum(-1)

    def _inputs(self, segment: TensorDictBase) -> torch.Tensor:
        if self._reads_pixels:
            return segment.get(self.tensor_keys.pixels)
        return self.reward_model.input_of(segment)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        y = tensordict.get(k.preference).float().reshape(-1)
        r0 = self.segment_returns(self._inputs(tensordict.get(k.segment_0)))  # (E, N)
        r1 = self.segment_returns(self._inputs(tensordict.get(k.segment_1)))  # (E, N)
        keep = ~torch.isnan(y)
        if not bool(keep.any()):
            raise ValueError("every pair in the batch is abstained (NaN preference): nothing to train on")
        logits = (r1 - r0)[:, keep]
        y = y[keep]
        loss = F.binary_cross_entropy_with_logits(logits, y.expand_as(logits))
        with torch.no_grad():
            mean_logit = logits.mean(0)
            decided = y != 0.5
            correct = ((mean_logit > 0) == (y > 0.5))[decided]  # a soft label's direction
            accuracy = correct.float().mean() if bool(decided.any()) else torch.tensor(float("nan"))
        return TensorDict({"loss_reward": loss, "accuracy": accuracy, "logit_abs": mean_logit.abs().mean()}, [])

"""``RewardModelTransform``: a learned reward (on frames, or on the state and action) appended to any TorchRL env."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["RewardModelTransform"]


def _reads_uint8_frames(model) -> bool:
    """Whether ``model`` is one of rlaif's frame rewards, which read uint8 frames: a pixel
    :class:`~rlaif.reward.RewardModel`, a saved reward with a frames contract, or a LIV reward."""
    from rlaif.reward.liv import LIVReward
    from rlaif.reward.liv_official import OfficialLIVReward
    from rlaif.reward.model import RewardModel

    if isinstance(model, RewardModel):
        return getattr(model, "input", "pixels") == "pixels"
    return bool(getattr(model, "frames", None)) or isinstance(model, (LIVReward, OfficialLIVReward))


def _device_of(model) -> torch.device | None:
    """The device of ``model``'s parameters (None when it has none)."""
    params = getattr(model, "parameters", None)
    first = next(iter(params()), None) if callable(params) else None
    return None if first is None else first.device


class RewardModelTransform(Transform):
    """Replace the env's reward by a reward model's prediction on the next frame (or state).

    At each step ``("next", out_key) = reward_model(("next", in_key))``,
    computed without gradients. A state reward model
    (``RewardModelConfig(input="state")`` or ``"state_action"``) reads
    ``("next", "observation")`` (``in_key`` defaults to it) and, for
    ``state_action``, the step's ``action``: the env then need not render. The model's inputs are moved to the
    device of its parameters and its reward back to the env's device, so a CUDA model scores a CPU simulator's
    frames. A saved model's frames contract (``model.frames``: ``image_size``, ``camera``) is checked against the
    env when the transform's specs are built (the camera of a Meta-World base env) and against each frame's size,
    before any reward is computed. The env's own reward is first copied to
    ``("next", original_reward_key)`` (unless that key is already emitted by the
    env, as ``env_reward`` is by :func:`rlaif.envs.make_metaworld_env`), so it
    stays available for analysis. The reward spec becomes unbounded float32
    of the reward's shape. Works on batched envs (``SerialEnv``/``ParallelEnv``:
    the model sees all workers' frames in one call) and, called directly on a
    TensorDict, relabels replay-buffer samples: pass it as a replay buffer's
    transform, or call ``transform(batch)`` after updating the model.

    Args:
        reward_model: a TensorDict module that reads ``in_key`` and writes
            ``out_key`` (e.g. :class:`~rlaif.reward.RewardModel`). If it also
            has a ``predict(pixels)`` method (frames ``[N, 3, H, W]`` ->
            rewards ``[N, 1]``), as :class:`~rlaif.reward.RewardModel` does,
            that is called instead, sparing a TensorDict per step.
        in_key: the env's key the model reads. Defaults to the model's own first input key (``in_keys[0]``:
            ``"pixels"`` for a frame reward, ``"observation"`` for a state one), else ``"pixels"``. rlaif's rewards
            read the env's uint8 frames ``[..., 3, H, W]``: put this transform before any that converts them
            (``ToTensorImage``), or point ``in_key`` at a key that keeps them.
        out_key: the reward key written. Defaults to ``"reward"``.

    Keyword Args:
        original_reward_key: where the env's reward is kept. Defaults to ``"env_reward"``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from rlaif.envs import make_metaworld_env
        >>> from rlaif.reward import RewardModel, RewardModelTransform
        >>> env = TransformedEnv(make_metaworld_env("reach", image_size=64, seed=0),
        ...                      RewardModelTransform(RewardModel()))
        >>> td = env.rollout(3)
        >>> td["next", "reward"].shape, td["next", "env_reward"].shape
        (torch.Size([3, 1]), torch.Size([3, 1]))
    """

    def __init__(self, reward_model: TensorDictModuleBase, in_key: NestedKey | None = None,
                 out_key: NestedKey = "reward", *, original_reward_key: NestedKey | None = "env_reward") -> None:
        self._input = getattr(reward_model, "input", "pixels")
        if in_key is None:
            in_key = (list(getattr(reward_model, "in_keys", None) or ["pixels"]))[0]
        if self._input != "pixels" and in_key == "pixels":
            in_key = "observation"  # a state reward model reads the state the step reached (and the step's action)
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.reward_model = reward_model
        self.original_reward_key = original_reward_key
        self._model_in = getattr(reward_model, "in_keys", [in_key])[0]
        self._model_out = getattr(reward_model, "out_keys", [out_key])[0]
        self._copy_original: bool | None = None

    @torch.no_grad()
    def _reward(self, pixels: torch.Tensor | None) -> torch.Tensor:
        if pixels is None:
            raise KeyError(f"RewardModelTransform reads {self.in_keys[0]!r}, which the env does not emit; "
                           "make the env with from_pixels=True (make_metaworld_env(..., from_pixels=True)) "
                           "or pass in_key=<your frame key>")
        contract = getattr(self.reward_model, "frames", None)
        if pixels.dtype != torch.uint8 and _reads_uint8_frames(self.reward_model):
            raise TypeError(
                f"RewardModelTransform read {self.in_keys[0]!r} as {pixels.dtype}, but "
                f"{type(self.reward_model).__name__} reads the env's raw uint8 frames [..., 3, H, W] (0-255); a "
                "transform before it converted them (e.g. ToTensorImage). Append RewardModelTransform before that "
                f"transform, or have it write another key (ToTensorImage(in_keys=[{self.in_keys[0]!r}], "
                "out_keys=['pixels_float'])) and keep in_key on the uint8 frames")
        if _reads_uint8_frames(self.reward_model) and (pixels.ndim < 3 or pixels.shape[-3] != 3):
            raise ValueError(f"RewardModelTransform read {self.in_keys[0]!r} of shape {tuple(pixels.shape)}, but "
                             f"{type(self.reward_model).__name__} reads channels-first frames [..., 3, H, W]; for "
                             "an env that gives [..., H, W, 3] (e.g. GymEnv(from_pixels=True)), append torchrl's "
                             f"PermuteTransform((-1, -3, -2), in_keys=[{self.in_keys[0]!r}]) before it")
        if contract and contract.get("image_size") and tuple(pixels.shape[-2:]) != (contract["image_size"],) * 2:
            raise ValueError(f"the reward model was trained on {contract['image_size']}x{contract['image_size']} "
                             f"frames, but the env gives {pixels.shape[-2]}x{pixels.shape[-1]}; render at "
                             f"image_size={contract['image_size']} or retrain the reward model on these frames")
        flat = pixels.reshape(-1, *pixels.shape[-3:])
        device = _device_of(self.reward_model)
        if device is not None:
            flat = flat.to(device)
        predict = getattr(self.reward_model, "predict", None)
        if callable(predict):  # the tensor fast path: no TensorDict built per step
            out = predict(flat)
        else:
            out = self.reward_model(TensorDict({self._model_in: flat}, batch_size=[flat.shape[0]])).get(self._model_out)
        return out.reshape(*pixels.shape[:-3], 1).to(pixels.device, torch.float32)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward_key = self.out_keys[0]
        if self._copy_original is None:  # decided once: does the env already emit the original-reward key?
            keys = next_tensordict.keys(True)
            self._copy_original = (self.original_reward_key is not None and self.original_reward_key not in keys
                                   and reward_key in keys)
        if self._copy_original:
            next_tensordict.set(self.original_reward_key, next_tensordict.get(reward_key).clone())
        if self._input == "pixels":
            reward = self._reward(next_tensordict.get(self.in_keys[0], None))
        else:
            reward = self._state_reward(tensordict, next_tensordict)
        next_tensordict.set(reward_key, reward)
        return next_tensordict

    @torch.no_grad()
    def _state_reward(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        """A state reward model's reward: the state the step reached (``("next", in_key)``) and, for
        ``state_action``, the step's ``action``."""
        obs = next_tensordict.get(self.in_keys[0], None)
        if obs is None:
            raise KeyError(f"RewardModelTransform reads the state {self.in_keys[0]!r} (the reward model's input is "
                           f"{self._input!r}), which the env does not emit; pass in_key=<your state key>")
        steps = TensorDict({"observation": obs}, batch_size=obs.shape[:-1])
        if self._input == "state_action":
            action = tensordict.get("action", None)
            if action is None:
                raise KeyError("RewardModelTransform: a state_action reward model needs the step's 'action'")
            steps.set("action", action)
        device = _device_of(self.reward_model)
        x = self.reward_model.input_of(steps)
        out = self.reward_model.predict(x if device is None else x.to(device))
        return out.to(obs.device, torch.float32)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # A key this transform adds to the observation spec must be emitted at reset too.
        keep, parent, out = self.original_reward_key, self.parent, self.out_keys[0]
        if (keep is not None and parent is not None and keep not in parent.full_observation_spec.keys(True)
                and keep not in tensordict_reset.keys(True) and out in parent.full_reward_spec.keys(True)):
            tensordict_reset.set(keep, parent.full_reward_spec[self.out_keys[0]].zero())
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabel a batch of transitions (e.g. a replay-buffer sample) in place."""
        nxt = tensordict.get("next", None)
        if nxt is None or self.in_keys[0] not in nxt.keys(True):
            raise KeyError(f"RewardModelTransform relabels transitions: it needs ('next', {self.in_keys[0]!r}) "
                           f"in the batch, which has keys {sorted(map(str, tensordict.keys()))}")
        self._step(tensordict, nxt)
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # writing to a replay buffer stores what the env produced

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        key = self.out_keys[0]
        shape = reward_spec[key].shape if key in reward_spec.keys(True) else reward_spec.shape + (1,)
        reward_spec[key] = Unbounded(shape, dtype=torch.float32, device=reward_spec.device)
        return reward_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        keep = self.original_reward_key
        parent = self.parent
        contract = getattr(self.reward_model, "frames", None)
        if contract and parent is not None:  # a saved frame reward: the env's camera must be the one it learnt on
            from rlaif.reward.model import check_frames

            check_frames(contract, camera=getattr(getattr(parent, "base_env", parent), "camera", None))
        if keep is not None and keep not in observation_spec.keys(True) and parent is not None:
            reward_spec = parent.output_spec["full_reward_spec"]
            key = self.out_keys[0]
            if key in reward_spec.keys(True):
                observation_spec[keep] = reward_spec[key].clone()
        return observation_spec

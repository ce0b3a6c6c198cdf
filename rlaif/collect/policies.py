"""Policies of graded quality for collecting critic data.

The seed paper uses SAC checkpoints from different stages of training to get
trajectories of varied quality. Meta-World's scripted experts stay successful
even under Gaussian action noise of sigma = 1, so noise alone does not grade
quality. :class:`GradedExpertPolicy` mixes the expert with *sticky* random
actions: every ``hold`` steps it draws, with probability ``quality``, "follow
the expert for the next ``hold`` steps", otherwise one uniform random action
held for those steps. Held random actions carry the arm away for long
stretches, so the knob moves success from ~always (``quality=1``) through
later successes and partial progress down to ~never (``quality=0``);
``benchmarks/bench_quality.py`` reports the measured curve per task.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from rlaif.envs.tasks import get_task

__all__ = ["GradedExpertPolicy", "expert_policy"]


def expert_policy(task: str):
    """Meta-World's scripted expert for ``task`` (an object with ``get_action(obs)``)."""
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[get_task(task).env_id]()


class GradedExpertPolicy(TensorDictModuleBase):
    """Scripted expert mixed with held random actions; ``quality`` in [0, 1] grades it.

    Args:
        task: the Meta-World task whose expert is used.

    Keyword Args:
        quality: probability that a ``hold``-step block follows the expert.
        hold: steps per block (the random action is held for a block).
        seed: seed of the policy's random generator; :meth:`reset` re-seeds.
        observation_key, action_key: TensorDict keys read and written.
        init_key: optional key (as written by TorchRL's ``InitTracker``) whose
            ``True`` entries restart that element's block schedule.

    Works on any batch shape (one expert call per element). Outputs are float32
    in [-1, 1].

    Examples:
        >>> from rlaif.envs import make_metaworld_env
        >>> env = make_metaworld_env("reach", from_pixels=False, seed=0)
        >>> policy = GradedExpertPolicy("reach", quality=1.0, seed=0)
        >>> td = env.rollout(200, policy)
        >>> bool(td["next", "success"].any())
        True
    """

    def __init__(
        self,
        task: str,
        *,
        quality: float = 1.0,
        hold: int = 10,
        seed: int = 0,
        observation_key="observation",
        action_key="action",
        init_key="is_init",
    ) -> None:
        super().__init__()
        if not 0.0 <= float(quality) <= 1.0:
            raise ValueError(f"quality must lie in [0, 1], got {quality!r}")
        if int(hold) < 1:
            raise ValueError(f"hold must be >= 1, got {hold!r}")
        self.task = get_task(task).name
        self.quality = float(quality)
        self.hold = int(hold)
        self.observation_key = observation_key
        self.action_key = action_key
        self.init_key = init_key
        self.in_keys = [observation_key]
        self.out_keys = [action_key]
        self._expert = expert_policy(self.task)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        """Restart the block schedule (and re-seed when ``seed`` is given)."""
        if seed is not None:
            self._rng = np.random.default_rng(int(seed))
        self._t = None  # per-element step counters, sized at first call
        self._use_expert = None
        self._random_action = None

    def _ensure_state(self, n: int) -> None:
        if self._t is None or self._t.shape[0] != n:
            self._t = np.zeros(n, dtype=np.int64)
            self._use_expert = np.ones(n, dtype=bool)
            self._random_action = np.zeros((n, 4), dtype=np.float32)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        batch_shape = obs.shape[:-1]
        flat = obs.reshape(-1, obs.shape[-1]).detach().cpu().numpy().astype(np.float64)
        n = flat.shape[0]
        self._ensure_state(n)
        init = tensordict.get(self.init_key, None)
        if init is not None:
            self._t[init.reshape(-1).cpu().numpy().astype(bool)] = 0
        actions = np.empty((n, 4), dtype=np.float32)
        with warnings.catch_warnings():
            # Meta-World's experts use gains above 1 on purpose and warn on every call.
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            self._act(flat, actions)
        action = torch.from_numpy(np.clip(actions, -1.0, 1.0)).reshape(*batch_shape, 4).to(obs.device)
        tensordict.set(self.action_key, action)
        return tensordict

    def _act(self, flat: np.ndarray, actions: np.ndarray) -> None:
        for i in range(flat.shape[0]):
            if self._t[i] % self.hold == 0:
                self._use_expert[i] = self._rng.random() < self.quality
                self._random_action[i] = self._rng.uniform(-1.0, 1.0, size=4)
            if self._use_expert[i]:
                actions[i] = self._expert.get_action(flat[i])
            else:
                actions[i] = self._random_action[i]
            self._t[i] += 1

    def extra_repr(self) -> str:
        return f"task={self.task!r}, quality={self.quality}, hold={self.hold}"

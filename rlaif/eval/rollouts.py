"""Evaluating a policy: deterministic episodes, their success, returns and frames."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["evaluate_policy", "record_episode"]


@torch.no_grad()
def evaluate_policy(policy, env, episodes: int, *, record: bool = False,
                    sample: bool = False) -> tuple[dict, np.ndarray | None]:
    """Success rate and returns of ``episodes`` deterministic episodes; the frames of the first if ``record``.
    ``sample`` draws the policy's actions instead of reading its mean (``ExplorationType.RANDOM``).

    ``return`` sums ``("next", "reward")`` (the training reward when ``env`` carries it), ``env_return``
    Meta-World's dense reward; success means ``success`` at any step of the episode. ``env`` is a
    ``TransformedEnv`` over :class:`~rlaif.envs.MetaWorldEnv` (its ``max_episode_steps`` bounds a rollout).
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    successes, returns, env_returns, video = [], [], [], None
    with set_exploration_type(ExplorationType.RANDOM if sample else ExplorationType.DETERMINISTIC):
        for ep in range(episodes):
            td = env.rollout(env.base_env.max_episode_steps, policy, break_when_any_done=True)
            successes.append(bool(td["next", "success"].any()))
            returns.append(float(td["next", "reward"].sum()))
            env_returns.append(float(td["next", "env_reward"].sum()))
            if record and ep == 0 and "pixels" in td.keys():
                video = torch.cat([td["pixels"][:1], td["next", "pixels"]]).numpy()  # (T+1, 3, H, W)
    metrics = {"success_rate": float(np.mean(successes)), "return": float(np.mean(returns)),
               "env_return": float(np.mean(env_returns))}
    return metrics, video


@torch.no_grad()
def record_episode(policy, env) -> np.ndarray:
    """Frames ``(T+1, 3, H, W)`` of one deterministic episode of ``env`` (which must render ``pixels``)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(env.base_env.max_episode_steps, policy, break_when_any_done=True)
    if "pixels" not in td.keys():
        raise ValueError("record_episode needs an env that renders pixels (make_policy_env(..., pixels=True))")
    return torch.cat([td["pixels"][:1], td["next", "pixels"]]).numpy()

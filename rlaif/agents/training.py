"""The pieces of a policy-learning loop, for recipes and for users composing their own.

* :class:`PolicyEnvConfig` + :func:`make_policy_env`: Meta-World with a step
  counter, the training reward (:func:`make_reward_transform`: the env's dense
  reward, TorchRL's ``SuccessReward``, a learned reward model or LIV through
  :class:`~rlaif.reward.RewardModelTransform`) and, for pixel agents, TorchRL's
  ``CatFrames`` frame stack; :class:`PolicyEnvFactory` is its picklable
  constructor for collector worker processes (``MultiSyncCollector``,
  ``RayCollector``).
* :func:`make_policy_collector`: TorchRL's ``Collector`` (one env) or
  ``MultiSyncCollector`` (several), with the uniform seed phase.
* :class:`DrQV2Agent` / :func:`make_agent`: DrQ-v2 on pixels or SAC on state
  behind one interface (``policy``, ``loss``, ``update(batch)``,
  ``set_step(env_steps)``, ``optimizers()``).
* :func:`make_policy_replay`: the frame-once replay of either agent.

Example (the loop ``rlaif train-policy`` runs, without its logging and checkpoints)::

    env_config = PolicyEnvConfig("reach", reward="sparse", pixels=False, frame_stack=None)
    agent = make_agent("sac", make_policy_env(env_config, seed=0).action_spec, torch.device("cpu"))
    replay = make_policy_replay("sac", capacity=100_000)
    for batch in make_policy_collector(PolicyEnvFactory(env_config, 0), agent.policy, frames_per_batch=50,
                                       total_frames=10_000, random_frames=1000):
        replay.extend_batch(batch)
        agent.update(replay.sample(256))
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch

__all__ = ["REWARDS", "AGENTS", "PolicyEnvConfig", "make_reward_transform", "saved_reward_norm", "make_policy_env",
           "PolicyEnvFactory", "make_policy_collector", "DrQV2Agent", "make_agent", "make_policy_replay"]

REWARDS = ("env", "sparse", "reward_model", "liv")
AGENTS = ("drqv2", "sac")


@dataclass(frozen=True)
class PolicyEnvConfig:
    """What the agent's env is: task, rendering, the training reward and the frame stack."""

    task: str
    reward: str = "env"
    """``env`` (dense), ``sparse`` (success), ``reward_model`` or ``liv`` (a directory in ``reward_path``)."""
    reward_path: Optional[str] = None
    pixels: bool = True
    """Render frames (needed by pixel agents and by pixel rewards)."""
    image_size: int = 84
    action_repeat: int = 2
    camera: str = "corner2"
    frame_stack: Optional[int] = 3
    """Frames stacked into ``pixels_stack`` for a pixel agent; ``None`` for a state agent."""
    reward_normalise: bool = False
    """``reward_model`` / ``liv``: standardise the reward with the ``reward_norm`` saved beside it (its mean and
    std over the frames it was trained on), TorchRL's ``RewardScaling`` after the reward transform."""
    reward_std: float = 1.0
    """With ``reward_normalise``: the standardised reward's standard deviation (its scale per step)."""
    sim_state: bool = False
    """The training env also returns each state's ``sim_state`` (:meth:`~rlaif.envs.MetaWorldEnv.sim_state`),
    which the replay keeps: its segments can be rendered later (:class:`~rlaif.envs.StateRenderer`) without
    rendering every step."""

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {self.reward!r}")
        if self.reward in ("reward_model", "liv") and not self.reward_path:
            raise ValueError(f"reward {self.reward!r} needs reward_path (its saved directory)")
        if self.reward_normalise and self.reward not in ("reward_model", "liv"):
            raise ValueError(f"reward_normalise standardises a learnt reward (reward_model or liv), not {self.reward!r}")


def make_reward_transform(reward: str, path: str | None = None, *, normalise: bool = False, reward_std: float = 1.0):
    """The transform that writes the training reward, or ``None`` for the env's own dense reward.

    ``normalise`` (``reward_model`` / ``liv``): follow it with ``RewardScaling(loc, scale, standard_normal=True)``
    from the ``reward_norm`` its ``model.json`` / ``liv.json`` holds (written by ``rlaif train-reward`` and
    :func:`~rlaif.reward.liv.train_task_liv`: the reward's mean and std over its training frames).
    """
    from torchrl.envs import Compose, RewardScaling, SuccessReward

    from rlaif.reward import RewardModelTransform, load_reward_model
    from rlaif.reward.liv import load_liv

    if reward == "env":
        return None
    if reward == "sparse":
        return SuccessReward()
    if reward not in ("reward_model", "liv"):
        raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {reward!r}")
    model = load_reward_model(path) if reward == "reward_model" else load_liv(path)
    transform = RewardModelTransform(model.eval())
    if not normalise:
        return transform
    norm = saved_reward_norm(reward, path)
    return Compose(transform, RewardScaling(norm["loc"], norm["scale"] / reward_std, standard_normal=True))


def saved_reward_norm(reward: str, path: str) -> dict:
    """The ``reward_norm`` saved beside a ``reward_model`` / ``liv`` reward (its mean and std over its training
    frames); ``ValueError`` naming the file and the fix when it has none."""
    meta = Path(path) / ("model.json" if reward == "reward_model" else "liv.json")
    norm = json.loads(meta.read_text()).get("reward_norm")
    if not norm:
        raise ValueError(f"{meta} has no reward_norm (the reward's mean and std over its training frames): it was "
                         "saved before rewards could be standardised. Retrain it (`rlaif train-reward`; "
                         "`rlaif compare-rewards` retrains a LIV whose directory is deleted) or pass "
                         "--no-reward-normalise")
    return norm


def make_policy_env(config: PolicyEnvConfig, *, seed: int, pixels: bool | None = None, reward: bool = True):
    """Meta-World + ``StepCounter`` + the reward transform [+ ``CatFrames``] as one ``TransformedEnv``.

    ``pixels`` / ``reward`` override the config for evaluation envs (a state agent is evaluated without
    rendering; a video is rendered without the reward model).
    """
    from torchrl.envs import CatFrames, Compose, StepCounter, TransformedEnv

    from rlaif.envs import make_metaworld_env

    training = pixels is None and reward  # the training env; evaluation and video envs keep no states
    pixels = config.pixels if pixels is None else pixels
    base = make_metaworld_env(config.task, from_pixels=pixels, image_size=config.image_size,
                              action_repeat=config.action_repeat, camera=config.camera, seed=seed,
                              sim_state=config.sim_state and training)
    transforms = [StepCounter()]
    rt = (make_reward_transform(config.reward, config.reward_path, normalise=config.reward_normalise,
                                reward_std=config.reward_std) if reward else None)
    if rt is not None:
        transforms.append(rt)
    if config.frame_stack:
        transforms.append(CatFrames(N=config.frame_stack, dim=-3, in_keys=["pixels"], out_keys=["pixels_stack"]))
    return TransformedEnv(base, Compose(*transforms))


class PolicyEnvFactory:
    """Picklable ``make_policy_env(config, seed=seed)`` for collector worker processes."""

    def __init__(self, config: PolicyEnvConfig, seed: int) -> None:
        self.config, self.seed = config, seed

    def __call__(self):
        return make_policy_env(self.config, seed=self.seed)


def make_policy_collector(env_factories, policy, *, frames_per_batch: int, total_frames: int, random_frames: int = 0,
                          policy_device: torch.device | str = "cpu"):
    """TorchRL's ``Collector`` for one env factory, ``MultiSyncCollector`` (stacked results) for several.

    ``frames_per_batch`` is per env; the first ``random_frames`` env steps take uniform random actions.
    """
    from torchrl.collectors import Collector, MultiSyncCollector

    factories = list(env_factories) if isinstance(env_factories, (list, tuple)) else [env_factories]
    per_batch = frames_per_batch * len(factories)
    kwargs = dict(frames_per_batch=per_batch, total_frames=max(per_batch, total_frames),
                  init_random_frames=random_frames if random_frames > 0 else None)
    if len(factories) == 1:
        return Collector(factories[0](), policy, env_device="cpu", storing_device="cpu", policy_device=policy_device,
                         auto_register_policy_transforms=False, **kwargs)
    return MultiSyncCollector(factories, policy, cat_results="stack", **kwargs)


class DrQV2Agent:
    """DrQ-v2 from TorchRL parts: encoder + actor + twin critic, :class:`~rlaif.agents.DrQV2Loss`, Adam, soft
    target update and the exploration-std schedule."""

    reads_frames = True
    """Its replay batches carry the stacked frames it learns from."""

    def __init__(self, action_spec, device: torch.device, *, frame_stack: int = 3, image_size: int = 84,
                 feature_dim: int = 50, hidden_dim: int = 1024, lr: float = 1e-4, tau: float = 0.01,
                 std_steps: int = 100_000, channels_last: bool = True, compile: bool = False) -> None:
        from torchrl.objectives import SoftUpdate

        from rlaif.agents.drqv2 import Actor, Critic, DrQV2Loss, DrQV2Policy, Encoder, LinearSchedule

        self.encoder = Encoder(3 * frame_stack, channels_last=channels_last).to(device)
        repr_dim = Encoder.out_dim(image_size)
        a = action_spec.shape[-1]
        self.actor = Actor(repr_dim, a, feature_dim=feature_dim, hidden_dim=hidden_dim).to(device)
        critic = Critic(repr_dim, a, feature_dim=feature_dim, hidden_dim=hidden_dim).to(device)
        if compile:  # in place: same parameters and state-dict keys, compiled forward
            self.encoder.compile()
        self.policy = DrQV2Policy(self.encoder, self.actor, in_key="pixels_stack")
        self.loss = DrQV2Loss(self.encoder, self.actor, critic)
        self.schedule = LinearSchedule(1.0, 0.1, std_steps)
        self.target_updater = SoftUpdate(self.loss, tau=tau)
        fused = {"fused": True} if device.type == "cuda" else {"foreach": True}
        self.critic_optim = torch.optim.Adam(list(self.encoder.parameters())
                                             + list(self.loss.critic_params.values(True, True)), lr=lr, **fused)
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=lr, **fused)

    def set_step(self, step: int) -> None:
        """Move the exploration std to its value at ``step`` env steps (policy and loss alike)."""
        std = self.schedule(step)
        self.policy.stddev = std
        self.loss.stddev = std

    def update(self, batch) -> dict[str, float]:
        out = self.loss.update(batch, self.critic_optim, self.actor_optim)
        self.target_updater.step()
        return {k: float(v) for k, v in out.items()}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"critic": self.critic_optim, "actor": self.actor_optim}


def make_agent(agent: str, action_spec, device: torch.device, *, obs_dim: int = 39, frame_stack: int = 3,
               image_size: int = 84, feature_dim: int = 50, hidden_dim: int = 1024, lr: float = 1e-4,
               tau: float | None = None, gamma: float = 0.99, std_steps: int = 100_000, channels_last: bool = True,
               compile: bool = False, alpha_lr: float = 1e-4, init_alpha: float = 0.1,
               alpha_end: float | None = None, alpha_steps: int | None = None):
    """``drqv2`` (:class:`DrQV2Agent`, tau 0.01 by default) or ``sac`` (:func:`~rlaif.agents.make_sac_agent`
    on the ``obs_dim`` state, tau 0.005; ``alpha_lr`` and ``init_alpha`` are its learned temperature's, or with
    ``alpha_end`` its temperature is scheduled linearly to ``alpha_end`` over ``alpha_steps`` env steps)."""
    if agent == "drqv2":
        return DrQV2Agent(action_spec, device, frame_stack=frame_stack, image_size=image_size,
                          feature_dim=feature_dim, hidden_dim=hidden_dim, lr=lr, tau=0.01 if tau is None else tau,
                          std_steps=std_steps, channels_last=channels_last, compile=compile)
    if agent == "sac":
        from rlaif.agents.sac import make_sac_agent

        return make_sac_agent(obs_dim, action_spec, hidden=hidden_dim, gamma=gamma, lr=lr, alpha_lr=alpha_lr,
                              init_alpha=init_alpha, tau=0.005 if tau is None else tau, alpha_end=alpha_end,
                              alpha_steps=alpha_steps)
    raise ValueError(f"agent must be one of {', '.join(AGENTS)}, got {agent!r}")


def make_policy_replay(agent: str, capacity: int, *, streams: int = 1, frame_stack: int = 3, n_step: int = 3,
                       gamma: float = 0.99, scratch: str | Path | None = None, frames: bool = False,
                       states: bool = False, sim_state: bool = False):
    """The :class:`~rlaif.agents.FrameReplay` of an agent: frames stacked and n-step returns at sample time
    (``drqv2``; with ``states`` it keeps the state vector too, for a state reward learnt during training), or
    the state with 1-step returns (``sac``; with ``frames`` it keeps the rendered frames too, for a pixel reward
    or a teacher that watches the video). ``sim_state``: each row's simulator state too
    (:attr:`PolicyEnvConfig.sim_state`). A stale ``scratch`` directory is cleared."""
    from rlaif.agents.replay import FrameReplay

    if scratch is not None:
        shutil.rmtree(scratch, ignore_errors=True)  # memmap scratch of a killed process; checkpoints hold the data
    keep = ("sim_state",) if sim_state else ()
    if agent == "drqv2":
        return FrameReplay(capacity, streams=streams, frame_key="pixels",
                           obs_keys=(*(("observation",) if states else ()), *keep), stack=frame_stack,
                           n_step=n_step, gamma=gamma, scratch_dir=scratch)
    return FrameReplay(capacity, streams=streams, frame_key="pixels" if frames else None,
                       obs_keys=("observation", *keep), stack=1, n_step=1, gamma=gamma, scratch_dir=scratch)

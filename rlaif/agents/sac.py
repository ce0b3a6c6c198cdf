"""State-based SAC from TorchRL's ``SACLoss``: the CPU variant of the policy stage (RL-VLM-F's protocol).

The agent sees Meta-World's 39-dim ``observation``; the reward still comes
from pixels (the env renders frames for the reward model transform), so the
reward comparison can run on a CPU. Defaults follow RL-VLM-F / BPref's
Meta-World SAC: 3 x 256 MLPs, initial temperature 0.1, target tau 0.005.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from rlaif.agents.drqv2 import LinearSchedule

__all__ = ["SACAgent", "make_sac_actor", "make_sac_agent"]

_MIN_ALPHA = 1e-8
"""The floor of a scheduled temperature (its log is stored; a schedule may end at 0)."""


@dataclass
class SACAgent:
    """What :func:`make_sac_agent` builds: the acting policy, the loss, its target updater and optimizers."""

    policy: ProbabilisticActor
    loss: SACLoss
    target_updater: SoftUpdate
    actor_optim: torch.optim.Optimizer
    critic_optim: torch.optim.Optimizer
    alpha_optim: torch.optim.Optimizer
    alpha_schedule: LinearSchedule | None = None
    """A fixed temperature schedule over env steps in place of the learned temperature (None: learned)."""
    reads_frames = False
    """Its batches need no frames (it acts on state; a pixel reward was written into the replay)."""

    def update(self, batch) -> dict[str, float]:
        """One SAC step on ``batch`` (critic, actor and, unless scheduled, temperature), then the soft target
        update."""
        out = self.loss(batch)
        optims = (self.actor_optim, self.critic_optim) + ((self.alpha_optim,) if self.alpha_schedule is None else ())
        for optim in optims:
            optim.zero_grad(set_to_none=True)
        loss = out["loss_actor"] + out["loss_qvalue"]
        (loss + out["loss_alpha"] if self.alpha_schedule is None else loss).backward()
        for optim in optims:
            optim.step()
        self.target_updater.step()
        return {k: float(v.detach()) for k, v in out.items() if v.numel() == 1}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_optim, "critic": self.critic_optim, "alpha": self.alpha_optim}

    @torch.no_grad()
    def reset_critic(self, generator: torch.Generator | None = None) -> None:
        """Re-initialise both Q-networks (``nn.Linear``'s default initialisation), copy them to the targets and
        clear the critic optimiser's moments: PEBBLE's reset when the reward changes (after the unsupervised phase)."""
        params = self.loss.qvalue_network_params
        for key, w in params.items(True, True):
            if key[-1] != "weight":
                continue
            for i in range(w.shape[0]):  # one slice per Q-network
                bound = 1.0 / math.sqrt(w.shape[-1])  # kaiming_uniform(a=sqrt(5)) == U(-1/sqrt(fan_in), ...)
                w[i].uniform_(-bound, bound, generator=generator)
                params.get((*key[:-1], "bias"))[i].uniform_(-bound, bound, generator=generator)
        self.loss.target_qvalue_network_params.update_(params.data)
        self.critic_optim.state.clear()

    def set_step(self, step: int) -> None:
        """With an ``alpha_schedule``, set the temperature to its value at ``step`` env steps (DrQ-v2's interface:
        its exploration std schedule); a learned temperature is left to its optimiser."""
        if self.alpha_schedule is not None:
            with torch.no_grad():
                self.loss.log_alpha.fill_(math.log(max(self.alpha_schedule(step), _MIN_ALPHA)))


def make_sac_actor(obs_dim: int, action_spec: Bounded, *, hidden: int = 256, depth: int = 3,
                   obs_key: str = "observation") -> ProbabilisticActor:
    """SAC's policy: an MLP writing ``loc`` and ``scale`` of a ``TanhNormal`` over ``action_spec``'s box (what
    :func:`make_sac_agent` trains and :func:`~rlaif.agents.snapshots.load_policy_snapshot` rebuilds)."""
    net = nn.Sequential(MLP(in_features=obs_dim, out_features=2 * action_spec.shape[-1], num_cells=[hidden] * depth,
                            activation_class=nn.ReLU), NormalParamExtractor())
    actor_module = TensorDictModule(net, in_keys=[obs_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(actor_module, in_keys=["loc", "scale"], spec=action_spec,
                              distribution_class=TanhNormal,
                              distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
                              return_log_prob=False)


def make_sac_agent(obs_dim: int, action_spec: Bounded, *, hidden: int = 256, depth: int = 3, gamma: float = 0.99,
                   lr: float = 3e-4, alpha_lr: float = 1e-4, init_alpha: float = 0.1, tau: float = 0.005,
                   alpha_end: float | None = None, alpha_steps: int | None = None,
                   obs_key: str = "observation") -> SACAgent:
    """Build a state-based SAC agent (TorchRL ``SACLoss``, two Q-nets, learned temperature).

    With ``alpha_end`` the temperature is not learned but scheduled: linear from ``init_alpha`` to ``alpha_end``
    over ``alpha_steps`` env steps (DrQ-v2's exploration schedule in SAC's terms; the loop calls ``set_step``).

    Examples:
        >>> from torchrl.data import Bounded
        >>> agent = make_sac_agent(39, Bounded(-1.0, 1.0, (4,)))
        >>> from tensordict import TensorDict
        >>> agent.policy(TensorDict({"observation": torch.zeros(2, 39)}, [2]))["action"].shape
        torch.Size([2, 4])
    """
    action_dim = action_spec.shape[-1]
    policy = make_sac_actor(obs_dim, action_spec, hidden=hidden, depth=depth, obs_key=obs_key)
    qnet = MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=[hidden] * depth, activation_class=nn.ReLU)
    qvalue = ValueOperator(qnet, in_keys=[obs_key, "action"])
    loss = SACLoss(policy, qvalue, num_qvalue_nets=2, loss_function="l2", alpha_init=init_alpha,
                   action_spec=action_spec)
    loss.make_value_estimator(gamma=gamma)
    updater = SoftUpdate(loss, tau=tau)
    actor_optim = torch.optim.Adam(list(loss.actor_network_params.values(True, True)), lr=lr)
    critic_optim = torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), lr=lr)
    alpha_optim = torch.optim.Adam([loss.log_alpha], lr=alpha_lr)
    schedule = None
    if alpha_end is not None:
        if alpha_end < 0 or not alpha_steps or alpha_steps < 1:
            raise ValueError(f"a temperature schedule needs alpha_end >= 0 and alpha_steps >= 1, got {alpha_end} "
                             f"and {alpha_steps}")
        schedule = LinearSchedule(init_alpha, alpha_end, alpha_steps)
    return SACAgent(policy, loss, updater, actor_optim, critic_optim, alpha_optim, schedule)

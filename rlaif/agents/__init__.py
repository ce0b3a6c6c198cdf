"""Agents from TorchRL components: DrQ-v2 on pixels, SAC on state, and a frame-once replay buffer."""

from rlaif.agents.drqv2 import (
    Actor,
    Critic,
    DrQV2Loss,
    DrQV2Policy,
    Encoder,
    LinearSchedule,
    RandomShiftsAug,
    clipped_noise_action,
    orthogonal_init_,
)
from rlaif.agents.replay import FrameReplay, transitions_to_rows
from rlaif.agents.sac import SACAgent, make_sac_agent
from rlaif.agents.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, save_checkpoint
from rlaif.agents.training import (
    AGENTS, REWARDS, DrQV2Agent, PolicyEnvConfig, PolicyEnvFactory, make_agent, make_policy_collector, make_policy_env,
    make_policy_replay, make_reward_transform, saved_reward_norm,
)
from rlaif.agents.loop import LoopConfig, train_policy_loop

__all__ = [
    "AGENTS",
    "REWARDS",
    "CheckpointError",
    "DrQV2Agent",
    "LoopConfig",
    "PolicyEnvConfig",
    "PolicyEnvFactory",
    "latest_checkpoint",
    "load_checkpoint",
    "make_agent",
    "make_policy_collector",
    "make_policy_env",
    "make_policy_replay",
    "make_reward_transform",
    "save_checkpoint",
    "saved_reward_norm",
    "train_policy_loop",
    "Actor",
    "Critic",
    "DrQV2Loss",
    "DrQV2Policy",
    "Encoder",
    "FrameReplay",
    "LinearSchedule",
    "RandomShiftsAug",
    "SACAgent",
    "clipped_noise_action",
    "make_sac_agent",
    "orthogonal_init_",
    "transitions_to_rows",
]

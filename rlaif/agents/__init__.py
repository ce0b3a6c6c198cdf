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

__all__ = [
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

"""Preference reward learning: the pixel reward model, PEBBLE's loss, the env transform, labellers."""

from rlaif.reward.loss import PreferenceLoss
from rlaif.reward.model import RewardModel, RewardModelConfig, RewardNet, load_reward_model, save_reward_model
from rlaif.reward.transform import RewardModelTransform

__all__ = [
    "PreferenceLoss",
    "RewardModel",
    "RewardModelConfig",
    "RewardModelTransform",
    "RewardNet",
    "load_reward_model",
    "save_reward_model",
]

"""Preference reward learning: the reward model (on pixels, state or state and action), PEBBLE's loss, the env transform, labellers, LIV."""

from rlaif.data.labels import ABSTAIN
from rlaif.reward.labeller import (ORACLE_RULES, TEACHERS, CriticLabeller, Label, LabelCache, OracleBackend,
                                   RemoteBackend, ReturnBackend, make_teacher)
from rlaif.reward.liv import LIVEncoder, LIVReward, TextEncoder, train_liv
from rlaif.reward.liv_official import LIVCLIP, LIVCLIPConfig, OfficialLIVReward, load_liv_official
from rlaif.reward.loss import PreferenceLoss
from rlaif.reward.online import ORACLE_KEYS, FeedbackConfig, OnlineFeedback
from rlaif.reward.model import (REWARD_INPUTS, RewardModel, RewardModelConfig, RewardNet, StateRewardNet,
                                check_reward_input, fit_reward_norm, load_reward_model, save_reward_model)
from rlaif.reward.transform import RewardModelTransform

__all__ = [
    "ABSTAIN",
    "ORACLE_KEYS",
    "ORACLE_RULES",
    "REWARD_INPUTS",
    "TEACHERS",
    "FeedbackConfig",
    "OnlineFeedback",
    "make_teacher",
    "CriticLabeller",
    "LIVCLIP",
    "LIVCLIPConfig",
    "LIVEncoder",
    "LIVReward",
    "Label",
    "LabelCache",
    "OfficialLIVReward",
    "OracleBackend",
    "PreferenceLoss",
    "RemoteBackend",
    "ReturnBackend",
    "RewardModel",
    "RewardModelConfig",
    "RewardModelTransform",
    "RewardNet",
    "StateRewardNet",
    "check_reward_input",
    "TextEncoder",
    "fit_reward_norm",
    "load_liv_official",
    "load_reward_model",
    "save_reward_model",
    "train_liv",
]

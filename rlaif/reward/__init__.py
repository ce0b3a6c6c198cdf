"""Preference reward learning: the pixel reward model, PEBBLE's loss, the env transform, labellers, LIV."""

from rlaif.reward.labeller import TEACHERS, CriticLabeller, Label, LabelCache, OracleBackend, RemoteBackend, make_teacher
from rlaif.reward.liv import LIVEncoder, LIVReward, TextEncoder, train_liv
from rlaif.reward.liv_official import LIVCLIP, LIVCLIPConfig, OfficialLIVReward, load_liv_official
from rlaif.reward.loss import PreferenceLoss
from rlaif.reward.online import ORACLE_KEYS, FeedbackConfig, OnlineFeedback
from rlaif.reward.model import (RewardModel, RewardModelConfig, RewardNet, fit_reward_norm, load_reward_model,
                                save_reward_model)
from rlaif.reward.transform import RewardModelTransform

__all__ = [
    "ORACLE_KEYS",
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
    "RewardModel",
    "RewardModelConfig",
    "RewardModelTransform",
    "RewardNet",
    "TextEncoder",
    "fit_reward_norm",
    "load_liv_official",
    "load_reward_model",
    "save_reward_model",
    "train_liv",
]

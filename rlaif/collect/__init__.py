"""Graded-quality policies, the trajectory store and resumable episode collection."""

from rlaif.collect.collector import (
    EpisodeSpec,
    RecordingSettings,
    collect_episodes,
    load_policy_factory,
    plan_episodes,
    record_episode,
)
from rlaif.collect.policies import GradedExpertPolicy, expert_policy
from rlaif.collect.store import STORE_SCHEMA_VERSION, EpisodeMeta, StoreMismatchError, TrajectoryStore, episode_source

__all__ = [
    "EpisodeMeta",
    "EpisodeSpec",
    "GradedExpertPolicy",
    "RecordingSettings",
    "STORE_SCHEMA_VERSION",
    "StoreMismatchError",
    "TrajectoryStore",
    "collect_episodes",
    "episode_source",
    "expert_policy",
    "load_policy_factory",
    "plan_episodes",
    "record_episode",
]

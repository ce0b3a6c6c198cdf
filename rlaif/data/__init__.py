"""The critic's instruction-following dataset: outcomes, the preference rule, templates, builder, loader."""

from rlaif.data.builder import DATASET_SCHEMA_VERSION, DatasetConfig, build_dataset, plan_dataset
from rlaif.data.outcome import (
    Comparison,
    PreferenceRule,
    SegmentOutcome,
    compare_outcomes,
    preference_to_verdict,
    segment_outcome,
    verdict_to_preference,
)
from rlaif.data.templates import ANSWER_PREFIX, VIDEO_TOKEN

__all__ = [
    "ANSWER_PREFIX",
    "Comparison",
    "DATASET_SCHEMA_VERSION",
    "DatasetConfig",
    "PreferenceRule",
    "SegmentOutcome",
    "VIDEO_TOKEN",
    "build_dataset",
    "compare_outcomes",
    "plan_dataset",
    "preference_to_verdict",
    "segment_outcome",
    "verdict_to_preference",
]

"""The resumable stage engine behind ``rlaif pipeline`` (see :mod:`rlaif.pipeline.engine`)."""

from rlaif.pipeline.engine import (
    UNHASHED_DIRS, Manifest, Stage, environment_record, first_difference, join_overrides, launch_torchrun,
    parse_overrides, run_stages, settings_defaults, settings_without, stage_state, tree_digest,
)

__all__ = ["UNHASHED_DIRS", "Manifest", "Stage", "environment_record", "first_difference", "join_overrides",
           "launch_torchrun", "parse_overrides", "run_stages", "settings_defaults", "settings_without", "stage_state", "tree_digest"]

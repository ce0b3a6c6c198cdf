"""Evaluation: deterministic policy rollouts, success-rate curves over seeds (Figure 3) and frame strips (Figure 4)."""

from rlaif.eval.curves import (
    aggregate_curves, mean_and_stderr, plot_feedback_rounds, plot_frames_strip, plot_success_curves,
)
from rlaif.eval.rollouts import evaluate_policy, record_episode

__all__ = ["aggregate_curves", "evaluate_policy", "mean_and_stderr", "plot_feedback_rounds", "plot_frames_strip",
           "plot_success_curves", "record_episode"]

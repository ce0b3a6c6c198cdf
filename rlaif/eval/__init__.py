"""Evaluation figures: success-rate curves over seeds (Figure 3) and episode frame strips (Figure 4)."""

from rlaif.eval.curves import aggregate_curves, mean_and_stderr, plot_frames_strip, plot_success_curves

__all__ = ["aggregate_curves", "mean_and_stderr", "plot_frames_strip", "plot_success_curves"]

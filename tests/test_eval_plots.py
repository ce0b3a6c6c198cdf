"""Success curves (mean ± s.e. over seeds, Figure 3) and frame strips (Figure 4)."""

import math

import numpy as np
import pytest
from conftest import assert_image

from rlaif.eval import aggregate_curves, mean_and_stderr, plot_frames_strip, plot_success_curves


def test_mean_and_stderr():
    m, se = mean_and_stderr([0.2, 0.4, 0.9])
    assert math.isclose(m, 0.5)
    assert math.isclose(se, np.std([0.2, 0.4, 0.9], ddof=1) / math.sqrt(3))
    assert mean_and_stderr([0.7]) == (0.7, 0.0)
    with pytest.raises(ValueError):
        mean_and_stderr([])


def test_aggregate_curves_aligns_on_common_frames():
    curves = [[(0, 0.0), (100, 0.5), (200, 1.0)], [(0, 0.0), (100, 0.1), (200, 0.6)], [(0, 0.2), (100, 0.3)]]
    agg = aggregate_curves(curves)
    assert agg["frame"].tolist() == [0.0, 100.0] and agg["n"] == 3
    assert np.allclose(agg["mean"], [0.2 / 3, 0.3])
    assert math.isclose(agg["stderr"][1], np.std([0.5, 0.1, 0.3], ddof=1) / math.sqrt(3))
    with pytest.raises(ValueError, match="share no evaluation frame"):
        aggregate_curves([[(0, 0.0)], [(5, 1.0)]])


def test_plot_success_curves_one_panel_per_task(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = {
        "reach": {"sparse": [[(0, 0.0), (1000, 0.1)], [(0, 0.0), (1000, 0.3)]],
                  "reward_model (oracle)": [[(0, 0.0), (1000, 0.8)], [(0, 0.1), (1000, 0.6)]]},
        "button-press-topdown": {"sparse": [[(0, 0.0), (1000, 0.0)]]},
    }
    made = []
    orig = plt.subplots

    def spy(*a, **k):
        fig, axes = orig(*a, **k)
        made.append(axes)
        return fig, axes

    plt.subplots = spy
    try:
        path = plot_success_curves(data, tmp_path / "curves.png", title="t")
    finally:
        plt.subplots = orig
    assert_image(path)
    axes = made[0][0]
    assert len(axes) == 2 and axes[0].get_title() == "reach"
    labels = [t.get_text() for t in axes[1].get_legend().get_texts()]
    assert labels == ["sparse (n=1)"]
    lines = axes[0].get_lines()
    assert [l.get_label() for l in lines] == ["sparse (n=2)", "reward_model (oracle) (n=2)"]
    assert np.allclose(lines[1].get_ydata(), [0.05, 0.7])
    assert len(axes[0].collections) == 2  # one ± s.e. band per reward type


def test_plot_frames_strip(tmp_path):
    strips = {"sparse": np.zeros((3, 3, 16, 16), np.uint8), "env": np.full((3, 16, 16, 3), 200, np.uint8)}
    path = plot_frames_strip(strips, tmp_path / "strip.png")
    assert_image(path, (30, 60))
    with pytest.raises(ValueError, match="frames must be"):
        plot_frames_strip({"x": np.zeros((16, 16, 3), np.uint8)}, tmp_path / "bad.png")

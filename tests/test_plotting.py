"""The run-length belief plot: what it draws is the belief and the boundaries it was given, and its PNG is
written whole or not at all."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest

from lerobot_maseil import plotting


def _belief(steps: int = 30, runs: int = 8) -> np.ndarray:
    g = np.random.default_rng(0)
    p = g.random((steps, runs)) + 1e-3
    return np.log(p / p.sum(1, keepdims=True))  # (T, R) log p(r_t | y_{1:t})


def test_the_plot_draws_the_belief_its_map_run_length_and_the_boundaries(tmp_path, monkeypatch):
    drawn = {}
    real_save = plotting.save_figure

    def capture(fig, path, dpi=120):
        drawn["fig"] = fig
        top, bottom = fig.axes
        drawn["image"] = top.images[0].get_array().copy()
        drawn["lines"] = [
            (line.get_xdata(), line.get_ydata(), line.get_color(), line.get_linestyle()) for line in top.lines
        ]
        drawn["bottom"] = [(line.get_xdata(), line.get_ydata()) for line in bottom.lines]
        drawn["title"] = top.get_title()
        real_save(fig, path, dpi)

    monkeypatch.setattr(plotting, "save_figure", capture)
    log_belief = _belief()
    cp_prob = np.linspace(0, 1, 30)
    path = plotting.plot_run_length_belief(
        tmp_path / "belief.png",
        log_belief,
        changepoint_prob=cp_prob,
        true_changepoints=[7, 19],
        detected_changepoints=[8],
        title="demo 0",
    )
    np.testing.assert_allclose(drawn["image"], np.exp(log_belief).T)  # run length on y, time on x
    (map_x, map_y, _, _), *vertical = drawn["lines"]
    np.testing.assert_array_equal(map_x, np.arange(30))
    np.testing.assert_array_equal(map_y, np.exp(log_belief).argmax(1))
    assert [(float(x[0]), colour, style) for x, _, colour, style in vertical] == [
        (7.0, "tab:green", "-"),
        (19.0, "tab:green", "-"),
        (8.0, "tab:red", "--"),
    ]
    (cp_x, cp_y), *_ = drawn["bottom"]
    np.testing.assert_array_equal(cp_y, cp_prob)
    assert drawn["title"] == "demo 0"
    image = matplotlib.image.imread(path)
    assert image.shape[:2] == (616, 1210)  # 11 x 5.6 inches at 110 dpi


def test_without_a_changepoint_probability_the_plot_has_one_panel(tmp_path, monkeypatch):
    panels = []
    monkeypatch.setattr(plotting, "save_figure", lambda fig, path, dpi=120: panels.append(len(fig.axes)))
    plotting.plot_run_length_belief(tmp_path / "b.png", _belief())
    assert panels == [1]


def test_a_figure_that_fails_to_save_leaves_no_file_and_is_closed(tmp_path):
    import matplotlib.pyplot as plt

    fig = plt.figure()
    fig.savefig = lambda *a, **k: (_ for _ in ()).throw(RuntimeError("disk full"))
    with pytest.raises(RuntimeError, match="disk full"):
        plotting.save_figure(fig, tmp_path / "out.png")
    assert list(tmp_path.iterdir()) == [] and not plt.fignum_exists(fig.number)

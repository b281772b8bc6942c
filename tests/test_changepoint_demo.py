"""`make demo-synthetic`: MOCA recovers the changepoints of switching streams, and its report says what it found."""

from __future__ import annotations

import json

import matplotlib.image
import pytest

from lerobot_maseil import synthetic
from lerobot_maseil.demos import changepoint


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    return out, changepoint.run(out, iterations=100, seed=0)


def test_the_true_prior_finds_the_linear_switches_and_meta_training_learns_the_sinusoids(demo):
    _, report = demo
    linear, sinusoid = report["linear_maps_true_features"], report["sinusoids_meta_trained"]
    # Exact inference with the true prior and features: the switches of 16 streams of 400 steps are found
    # (0.99 measured); 100 meta-training iterations take the sinusoids from chance to most boundaries (0.87).
    assert linear["f1"] >= 0.95 and linear["precision"] >= 0.95
    assert sinusoid["f1"] >= 0.8 and sinusoid["nll_last_10"] < sinusoid["nll_first_10"] / 2


def test_the_report_counts_the_streams_true_boundaries_and_its_f1_is_their_harmonic_mean(demo):
    out, report = demo
    assert json.loads((out / "report.json").read_text()) == report
    streams = {
        "linear_maps_true_features": synthetic.switching_linear_stream(16, 400, seed=1),
        "sinusoids_meta_trained": synthetic.switching_sinusoid_stream(32, 200, seed=10_000),
    }
    for name, stream in streams.items():
        entry = report[name]
        assert entry["true_boundaries"] == int(stream.changepoints.sum())
        assert (entry["sequences"], entry["steps_per_sequence"]) == tuple(stream.x.shape[:2])
        p, r = entry["precision"], entry["recall"]
        assert entry["f1"] == pytest.approx(2 * p * r / (p + r), abs=1e-3)
        assert matplotlib.image.imread(entry["plot"]).ndim == 3


def test_the_first_losses_are_averaged_over_the_iterations_that_ran(tmp_path):
    report = changepoint.run(tmp_path, iterations=2, seed=0)["sinusoids_meta_trained"]
    losses = synthetic.meta_train_sinusoid(2, seed=0).losses  # the same seeded run
    assert report["iterations"] == 2
    assert report["nll_first_10"] == report["nll_last_10"] == pytest.approx(sum(losses) / 2, abs=1e-3)


@pytest.mark.parametrize(("flag", "value"), [("--iterations", "0"), ("--threads", "0")])
def test_the_demo_refuses_a_non_positive_count(flag, value):
    with pytest.raises(SystemExit):
        changepoint.main([flag, value])

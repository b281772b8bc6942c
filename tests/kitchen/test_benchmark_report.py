"""The benchmark's report layer, fast: settings round-trip through the printed command, and every number of
the tables and the plot is derived from the cell results it was given."""

from __future__ import annotations

import json
import os
import shlex

import numpy as np
import pytest

from lerobot_maseil.experiments import kitchen_benchmark as benchmark
from lerobot_maseil.experiments.kitchen_benchmark import SYSTEMS, BenchmarkSettings
from lerobot_maseil.experiments.kitchen_protocol import score_summary
from lerobot_maseil.experiments.stages import RESULT


def test_the_printed_command_parses_back_to_the_same_settings(tmp_path):
    argv = [
        "--sources=human",
        "--targets=MKSH",
        "--systems=bc,maseil",
        "--seeds=0,3",
        f"--out={tmp_path / 'out'}",
        f"--results-dir={tmp_path / 'results'}",
        f"--demos={tmp_path / 'demos'}",
        "--adapt-demos=3",
        "--episode-length=40",
        "--jobs=1",
        "--steps=bc=20,5",
        "--steps=maseil=7,0",
    ]
    settings = benchmark.parse_settings(argv)
    command = benchmark.command_line(settings)
    place = [f"--out={tmp_path / 'out'}", f"--results-dir={tmp_path / 'results'}"]
    assert benchmark.parse_settings([*shlex.split(command)[3:], *place]) == settings
    quick = benchmark.parse_settings(["--quick", "--seeds=1"])
    assert benchmark.parse_settings(shlex.split(benchmark.command_line(quick))[3:]) == quick


def test_names_of_the_pretraining_sets_and_rows():
    assert benchmark.pretrain_set("scripted", "MBLS") == "play"  # one play set shared by every scripted target
    assert benchmark.pretrain_set("human", "MKSH") == "without_MKSH"
    assert benchmark.row_name(SYSTEMS["bc"], "policy") == "bc"
    assert benchmark.row_name(SYSTEMS["maseil"], "fixed") == "maseil (fixed)"


def _cell(scores_by_rule: dict, pretrain_s: float, adapt_s: float, oracle=None, measure=None, steps=None) -> dict:
    cell = {
        "pretrain": {"wall_s": pretrain_s, "steps": 250, "batch_size": 8},
        "adapt": {"adapt_s": adapt_s, "plan_skills": [0, 1, 2], **({"steps": steps} if steps else {})},
        "eval": {rule: score_summary(x) for rule, x in scores_by_rule.items()},
    }
    if oracle is not None:
        cell["oracle"] = {"adapt": {"plan_skills": [0, 1, 2, 3]}, "eval": score_summary(oracle)}
    if measure is not None:
        cell["measure"] = measure
    return cell


@pytest.fixture
def cells():
    maseil, bc = SYSTEMS["maseil"], SYSTEMS["bc"]
    latency = {"latency": {"median_ms": 1.0, "p99_ms": 3.0, "mean_ms": 1.5}, "parameters": 2_000_000}
    return {
        ("human", "MBLS", maseil, 0): _cell({"fixed": [4, 2]}, 120.0, 0.5, oracle=[4, 4], measure=latency),
        ("human", "MBLS", maseil, 1): _cell({"fixed": [0, 2]}, 240.0, 1.5, oracle=[2, 4]),
        ("human", "MBLS", bc, 0): _cell({"policy": [1, 1]}, 60.0, 30.0, steps=5, measure=latency),
    }


def test_aggregate_pools_episodes_over_seeds_and_keeps_the_seed_to_seed_spread(cells):
    table = benchmark.aggregate(cells, BenchmarkSettings())
    entry = table["human"]["maseil (fixed)"]["MBLS"]
    assert entry["scores"] == [4, 2, 0, 2] and entry["n"] == 4
    assert entry["mean"] == 2.0 and entry["std"] == pytest.approx(np.std([4, 2, 0, 2]))
    assert entry["seed_means"] == [3.0, 1.0] and entry["seed_std"] == 1.0
    assert entry["prefix_rates"] == [0.75, 0.75, 0.25, 0.25]  # mean over seeds of [1, 1, .5, .5] and [.5, .5, 0, 0]
    assert entry["pretrain_s"] == [120.0, 240.0] and entry["adapt_s"] == [0.5, 1.5]
    assert table["human"]["bc"]["MBLS"]["mean"] == 1.0


def test_the_markdown_tables_are_the_aggregated_numbers(cells):
    settings = BenchmarkSettings(sources=("human",), targets=("MBLS",), systems=("bc", "maseil"), seeds=(0, 1))
    report = {
        "scores": benchmark.aggregate(cells, settings),
        "cells": {f"{s}/{t}/{system.name}/seed{seed}": r for (s, t, system, seed), r in cells.items()},
        "segmentation": {},
        "stage_wall_s": 600.0,
        "stage_job_s": 1200.0,
        "wall_s": 300.0,
    }
    lines = benchmark.markdown(settings, report, plots=[]).splitlines()
    assert "| human | maseil (fixed) | 2.00 +- 1.41 (1.00) |" in lines
    assert "| human | bc | 1.00 +- 0.00 (0.00) |" in lines
    assert "| human | maseil (fixed) | 75% / 75% / 25% / 25% |" in lines
    # E-step cuts vs true cuts of the same cells: scores pooled over both seeds, plan length averaged.
    assert (
        "| human | MBLS | 2.00 +- 1.41 | 3.0 | 75% / 75% / 25% / 25% | 3.50 +- 0.87 | 4.0 | 100% / 100% / 75% / 75% |"
        in lines
    )
    assert (
        "| bc | 250 x 8 | 1.0 min | 5 fine-tuning steps | 30.00 s | n/a (gradient fine-tuning) | 1.00 / 3.00 / 1.50 ms | 2.00M |"
        in lines
    )
    assert "| maseil | 250 x 8 | 2.0 / 4.0 min | conjugate (no gradient) | 1.00 s |" in "\n".join(lines)
    assert "Wall time: 10 min with stages running" in lines[4]


def test_stage_times_sum_the_stages_and_count_overlaps_once(tmp_path):
    # Three stages that ended at 100, 150 and 400 s after running 100, 100 and 50 s: busy [0, 150] and [350, 400].
    for name, wall, end in (("a", 100.0, 100.0), ("b/c", 100.0, 150.0), ("d", 50.0, 400.0)):
        stage = tmp_path / name
        stage.mkdir(parents=True)
        (stage / RESULT).write_text(json.dumps({"wall_s": wall}))
        os.utime(stage / RESULT, (1_000_000 + end, 1_000_000 + end))
    times = benchmark.stage_times(tmp_path)
    assert times["stage_job_s"] == 250.0 and times["stage_wall_s"] == pytest.approx(200.0)


def test_the_score_plot_draws_each_rows_mean_with_its_seed_spread(cells, tmp_path, monkeypatch):
    settings = BenchmarkSettings(sources=("human",), targets=("MBLS", "MKSH"), systems=("bc", "maseil"))
    drawn = []
    monkeypatch.setattr(
        benchmark,
        "save_figure",
        lambda fig, path, dpi=120: drawn.append(
            [[p.get_height() for p in c.patches] for c in fig.axes[0].containers if hasattr(c, "patches")]
        ),
    )
    benchmark.plot_scores(tmp_path / "scores.png", settings, benchmark.aggregate(cells, settings))
    assert drawn == [[[2.0, 0.0], [1.0, 0.0]]]  # maseil (fixed), bc; MKSH has no cell: drawn as 0

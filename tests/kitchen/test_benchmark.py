"""The kitchen benchmark: calibration metrics, settings, and one tiny run of two systems through the real CLIs."""

from __future__ import annotations

import json
import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from lerobot_maseil.experiments import kitchen_benchmark as benchmark
from lerobot_maseil.experiments.kitchen_benchmark import BenchmarkSettings, calibration_metrics
from lerobot_maseil.experiments.kitchen_protocol import score_summary
from lerobot_maseil.experiments.stages import INPUTS, RUN_ID
from lerobot_maseil.kitchen.env import FrankaKitchenEnvConfig
from tests.recorded_eval import assert_scores_are_the_recorded_rollouts


def test_calibration_of_an_exact_predictive_is_near_perfect_and_overconfidence_shows():
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(20_000, 3, generator=g, dtype=torch.float64)
    var = torch.rand(20_000, 3, generator=g, dtype=torch.float64) + 0.1
    y = mean + var.sqrt() * torch.randn(20_000, 3, generator=g, dtype=torch.float64)
    exact = calibration_metrics(y, mean, var)
    assert exact["ece"] < 0.01 and abs(exact["coverage_90"] - 0.9) < 0.01
    expected_nll = 0.5 * (3 * math.log(2 * math.pi) + var.log().sum(-1) + ((y - mean) ** 2 / var).sum(-1)).mean()
    assert exact["nll_per_step"] == pytest.approx(float(expected_nll))
    overconfident = calibration_metrics(y, mean, var / 9)  # intervals a third as wide
    assert overconfident["coverage_90"] < 0.6 and overconfident["ece"] > 0.2
    assert overconfident["nll_per_step"] > exact["nll_per_step"]


@pytest.mark.parametrize("bad", ["shape", "variance"])
def test_calibration_rejects_bad_input(bad):
    y = torch.zeros(4, 2)
    with pytest.raises(ValueError, match="var" if bad == "variance" else "steps, d"):
        calibration_metrics(y, y, torch.zeros(4, 2) if bad == "variance" else torch.ones(4, 3))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("sources", ("video",)),
        ("systems", ("gpt",)),
        ("targets", ()),
        ("adapt_demos", 11),
        ("jobs", 0),
        ("target_episodes", 5),
        ("step_overrides", {"bc": (10, 0)}),
        ("step_overrides", {"act": (0, 5)}),
    ],
)
def test_invalid_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        BenchmarkSettings(**{field: value})


def test_quick_and_explicit_step_counts_replace_the_defaults():
    assert BenchmarkSettings().system("act").pretrain_steps == benchmark.SYSTEMS["act"].pretrain_steps
    assert BenchmarkSettings(quick=True).system("act").pretrain_steps == benchmark.QUICK_STEPS["act"][0]
    custom = BenchmarkSettings(step_overrides={"maseil": (7, 3)}).system("maseil")
    assert custom.pretrain_steps == 7 and custom.finetune_steps == 0  # MASEIL never takes gradient steps at test time


@pytest.mark.slow
def test_a_tiny_benchmark_of_bc_and_maseil_writes_a_consistent_report(tmp_path, monkeypatch, demos_path):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf_lerobot"))
    out, results = tmp_path / "bench", tmp_path / "results"
    args = [
        "--sources",
        "human",
        "--targets",
        "MBLS",
        "--systems",
        "bc,maseil",
        "--seeds",
        "0",
        "--out",
        str(out),
        "--results-dir",
        str(results),
        "--demos",
        str(demos_path),
        "--adapt-demos",
        "2",
        "--n-eval-episodes",
        "2",
        "--episode-length",
        "12",
        "--jobs",
        "2",
        "--steps",
        "bc=20,5",
        "--steps",
        "maseil=2,0",
    ]
    report = benchmark.main(args)
    scores = report["scores"]["human"]
    assert set(scores) == {"bc", "maseil (fixed)", "maseil (closed_loop)", "maseil (fixed, pieces 10)"}
    bc, maseil = report["cells"]["human/MBLS/bc/seed0"], report["cells"]["human/MBLS/maseil/seed0"]
    # Every evaluation's scores are its checkpoint's, derived from its recorded rollouts, and each row holds them.
    env = FrankaKitchenEnvConfig(task_order=["MBLS"], episode_length=12, init_state="d4rl")
    evaluations = {"bc": bc["eval"]["policy"], **{f"maseil ({k})": e for k, e in maseil["eval"].items()}}
    assert set(evaluations) == set(scores)
    for row, result in evaluations.items():
        assert_scores_are_the_recorded_rollouts(result, env)
        assert scores[row]["MBLS"]["scores"] == result["scores"] and scores[row]["MBLS"]["n"] == 2
        assert scores[row]["MBLS"]["prefix_rates"] == score_summary(result["scores"])["prefix_rates"]
    assert bc["adapt"]["kind"] == "finetune" and bc["adapt"]["steps"] == 5
    assert maseil["adapt"]["kind"] == "conjugate" and maseil["adapt"]["adapt_s"] > 0
    latency = bc["measure"]["latency"]
    assert "calibration" not in bc["measure"] and 0 < latency["median_ms"] <= latency["p99_ms"]
    # The calibration is that of the adapted checkpoint on the held-out demos, recomputed here.
    calibration = maseil["measure"]["calibration"]
    policy, preprocessor = benchmark.load_policy(out / maseil["adapt"]["checkpoint"])
    heldout = benchmark.normalised_demos(preprocessor, str(out / report["data"]["target/human/MBLS"]["heldout"]))
    again = json.loads(json.dumps(benchmark.action_calibration(policy, heldout)))
    assert again.pop("coverage") == pytest.approx(calibration["coverage"])
    assert again == pytest.approx({k: v for k, v in calibration.items() if k != "coverage"})
    assert calibration["demos"] == report["data"]["target/human/MBLS"]["n_target_demos"] - 2
    assert maseil["measure"]["long_demo_adaptation"]["steps"] == benchmark.ADAPT_STREAM_STEPS
    assert set(report["segmentation"]) == {f"MBLS/{rule}" for rule in benchmark.SEGMENTATION_RULES}
    # Diagnosis: the MASEIL cell adapted again at the ground-truth boundaries of the same demos, and scored.
    oracle = maseil["oracle"]
    assert len(oracle["eval"]["scores"]) == 2 and oracle["eval"]["switching"] == "fixed"
    assert "bc" not in {k.split("/")[2] for k, r in report["cells"].items() if "oracle" in r}
    adapted = json.loads((out / "human/MBLS/maseil/seed0/adapt_oracle/checkpoint/adaptation.json").read_text())
    assert (
        adapted["changepoints_column"] == "subtask_boundary" and adapted["plan_r_max"] == oracle["adapt"]["plan_r_max"]
    )

    # The adaptation variant: the same pre-trained checkpoint, adapted again with its extra argument.
    variant = json.loads((out / "human/MBLS/maseil/seed0/adapt_fixed_pieces_10/checkpoint/adaptation.json").read_text())
    assert variant["max_plan_step_length"] == 10 and variant["policy_path"].endswith(maseil["pretrain"]["checkpoint"])
    assert max(variant["plan_r_max"]) <= 10 and maseil["eval"]["fixed, pieces 10"]["switching"] == "fixed"

    saved = json.loads((results / "kitchen.json").read_text())
    assert saved["scores"] == json.loads(json.dumps(report["scores"]))
    table = (results / "kitchen.md").read_text()
    row = scores["maseil (fixed)"]["MBLS"]
    assert f"| human | maseil (fixed) | {row['mean']:.2f} +- {row['std']:.2f}" in table
    assert "--systems bc,maseil" in table and "--steps maseil=2,0" in table
    assert "| human | MBLS | " in table.split("Diagnosis:")[1]
    assert (results / "kitchen_scores.png").stat().st_size > 0 and (results / "kitchen_runlength_MBLS.png").is_file()
    # The adaptation split holds the first demos only, and no stage reads the held-out ones for training.
    split = report["data"]["target/human/MBLS"]
    assert split["adapt"].endswith("adapt") and split["heldout"].endswith("heldout")

    # Every stage records what it ran on, and the same command again finds every stage finished: no stage's
    # recorded inputs hold anything that changes from run to run.
    runs = {path.parent: path.read_text() for path in out.rglob(RUN_ID)}
    assert all((stage / INPUTS).is_file() for stage in runs), [str(p) for p in runs if not (p / INPUTS).is_file()]
    evaluation = json.loads((out / "human/MBLS/maseil/seed0/eval_fixed" / INPUTS).read_text())
    assert evaluation["episode_length"] == 12 and evaluation["checkpoint"].endswith("adapt/checkpoint")
    assert evaluation["upstream_runs"] == [runs[out / "human/MBLS/maseil/seed0/adapt"]]
    benchmark.main(args)
    assert {path.parent: path.read_text() for path in out.rglob(RUN_ID)} == runs


def test_readme_block_is_replaced_by_the_reports_command_and_table(tmp_path):
    readme = tmp_path / "README.md"
    start, end = benchmark.README_MARKERS
    readme.write_text(f"intro\n{start}\nold numbers\n{end}\noutro\n")
    report = "# title\n\n`python -m lerobot_maseil.experiments.kitchen_benchmark`\n\nprose\n\n| source | system | MBLS |\n|---|---|---|\n| human | bc | 1.00 |\n\nmore"
    benchmark.update_readme(readme, report)
    text = readme.read_text()
    assert "old numbers" not in text and text.startswith("intro\n") and text.endswith(f"{end}\noutro\n")
    assert (
        "`python -m lerobot_maseil.experiments.kitchen_benchmark`\n\n| source | system | MBLS |\n|---|---|---|\n| human | bc | 1.00 |\n"
        in text
    )
    assert "prose" not in text and "more" not in text


@given(st.lists(st.tuples(st.integers(0, 40), st.integers(0, 10)), max_size=12))
def test_busy_time_is_the_length_of_the_union_of_intervals(pairs):
    intervals = [(float(s), float(s + n)) for s, n in pairs]
    covered = {t for s, e in intervals for t in range(int(s), int(e))}  # unit cells [t, t + 1)
    assert benchmark.busy_time(intervals) == len(covered)

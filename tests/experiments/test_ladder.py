"""The issue-14 ladder: its settings, the harness check row, and the report it rebuilds from finished stages."""

from __future__ import annotations

import json
from pathlib import Path

import draccus
import numpy as np
import pytest

from lerobot_maseil.experiments.kitchen_protocol import score_summary
from lerobot_maseil.experiments.ladder import (
    ADAPTATIONS,
    READAPTED_ROWS,
    ROW_TITLES,
    ROWS,
    LadderSettings,
    collect,
    command_line,
    demo_pace,
    finished_cells,
    markdown,
    row_expert,
    rows_curve,
    write_report,
)
from lerobot_maseil.experiments.stages import finish_stage
from lerobot_maseil.kitchen.env import FrankaKitchenEnvConfig
from lerobot_maseil.policy.configuration_maseil import MaseilConfig
from lerobot_maseil.recording import write_episodes
from lerobot_maseil.tools.adapt import build_parser

# The rows the tiny ladder below runs through the real tools: one of each kind, i.e. each checkpoint (the
# expert, the oracle MLP, the labelled M-step, the method's), each switching rule (fixed r_max, closed loop, env
# completion, effect) and each way of cutting and naming the demos (true segments and ids, PCOC on true segments,
# aligned heads, the effect rule's segments). Every other row differs from one of these only in its flags, which
# test_every_readapted_row_asks_flags_that_the_adapt_command_the_policy_and_the_env_accept holds.
TOOL_ROWS = (
    "expert",
    "oracle_skill_bc",
    "labelled_env_progress",
    "labelled_pcoc_fixed",
    "maseil_aligned",
    "maseil_fixed",
    "maseil_closed_loop",
    "maseil_effect_segments",
)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"sources": ("human", "youtube")}, "sources"),
        ({"rows": ("oracle",)}, "rows"),
        ({"state_features": ()}, "state_features"),
        ({"oracle_steps": 0}, "oracle_steps"),
        ({"oracle_num_workers": -1}, "oracle_num_workers"),
        ({"action_noise": -0.1}, "action_noise"),
        ({"target_action_noise": -0.1}, "target_action_noise"),
        ({"targets": ("XYZW",)}, "XYZW"),
    ],
)
def test_settings_name_what_is_wrong(kwargs, field, tmp_path):
    with pytest.raises(ValueError, match=field):
        LadderSettings(out=tmp_path, **kwargs)


def test_the_held_out_orders_file_reaches_the_scripted_protocol_and_the_command(tmp_path):
    ladder = LadderSettings(out=tmp_path, held_out_orders_file=Path("configs/held_out_orders.json"))
    assert len(ladder.held_out_orders) == 10 and len(set(ladder.held_out_orders)) == 10
    assert ladder.protocol("scripted", 0, "kinematic").held_out_orders == ladder.held_out_orders
    assert ladder.protocol("human", 0, "kinematic").held_out_orders == ()
    assert "--held-out-orders configs/held_out_orders.json" in command_line(ladder)
    bad = tmp_path / "bad.json"
    for text, match in (("[]", "'orders'"), ('{"orders": [["kettle", "oven"]]}', "oven"), ("{", "JSON")):
        bad.write_text(text)
        with pytest.raises(ValueError, match=match):
            LadderSettings(out=tmp_path, held_out_orders_file=bad)
    with pytest.raises(FileNotFoundError, match="held_out_orders_file"):
        LadderSettings(out=tmp_path, held_out_orders_file=tmp_path / "missing.json")


def test_the_dart_noise_reaches_the_protocol_and_the_command_only_when_it_is_not_the_default(tmp_path):
    assert "--action-noise" not in command_line(LadderSettings(out=tmp_path))
    noisy = LadderSettings(out=tmp_path, action_noise=0.15)
    assert noisy.protocol("scripted", 0, "kinematic").action_noise == 0.15
    assert "--action-noise 0.15" in command_line(noisy)
    assert noisy.protocol("scripted", 0, "kinematic").demo_action_noise() == 0.15
    assert "--target-action-noise" not in command_line(noisy)
    plain_demos = LadderSettings(out=tmp_path, action_noise=0.15, target_action_noise=0.0)
    assert plain_demos.protocol("scripted", 0, "kinematic").demo_action_noise() == 0.0
    assert "--target-action-noise 0.0" in command_line(plain_demos)


@pytest.mark.parametrize(
    "rows, switching",
    [
        (("maseil_fixed", "maseil_effect"), ("fixed",)),
        (("maseil_closed_loop",), ("closed_loop",)),
        (("maseil_closed_loop", "maseil_fixed"), ("fixed", "closed_loop")),
        (("oracle_skill_bc", "maseil_modal_effect"), ("fixed",)),
    ],
)
def test_the_protocol_evaluates_only_the_switchings_a_requested_row_reads(rows, switching, tmp_path):
    """Each protocol lerobot-eval stage is 10 rollouts a cell: a ladder of re-adapted rows skips the closed loop."""
    assert LadderSettings(out=tmp_path, rows=rows).protocol("scripted", 0, "joints").switching == switching


def test_the_expert_row_scores_the_expert_full_marks(tmp_path):
    """The harness check: the noise-free scripted expert completes MBLS, and the row says so."""
    s = LadderSettings(out=tmp_path, n_eval_episodes=2).protocol("scripted", 0, "joints")
    result = row_expert(s, "MBLS", tmp_path / "cell")
    assert result["scores"] == [4.0, 4.0] and result["mean"] == 4.0
    # ... within the evaluation's horizon, which the row states beside the steps the expert needed.
    assert result["episode_length"] == s.episode_length and 0 < result["mean_steps"] <= s.episode_length
    assert json.loads((tmp_path / "cell" / "expert" / "result.json").read_text())["mean"] == 4.0


def test_the_report_pools_every_finished_seed_on_disk(tmp_path):
    ladder = LadderSettings(out=tmp_path / "runs", results=tmp_path / "ladder", targets=("MBLS", "MKSH"))
    scores = {  # (seed, features, target, stage) -> episode scores
        (0, "joints", "MBLS", "eval_fixed"): [1.0, 2.0],
        (1, "joints", "MBLS", "eval_fixed"): [2.0, 3.0],
        (0, "joints", "MKSH", "eval_fixed"): [0.0, 0.0],
        (0, "kinematic", "MBLS", "oracle_skill_bc/eval"): [4.0, 3.0],
        (0, "kinematic", "MBLS", "eval_maseil_true_segments"): [1.0, 1.0],
    }
    for (seed, features, target, stage), values in scores.items():
        root = ladder.out / "human" / f"seed{seed}" / f"maseil_{features}" / "human" / target
        finish_stage(root / stage, score_summary(values))
    (ladder.out / "human" / "seed0" / "maseil_joints" / "human" / "MKTL" / "eval_fixed").mkdir(parents=True)

    table = collect(ladder, finished_cells(ladder))
    mbls = table["human"]["maseil_fixed"]["joints"]["MBLS"]
    assert mbls["seeds"] == [0, 1] and mbls["per_seed"] == [1.5, 2.5]
    assert mbls["mean"] == 2.0 and mbls["std"] == pytest.approx(np.std([1.5, 2.5]))
    assert table["human"]["oracle_skill_bc"]["kinematic"]["MBLS"]["per_seed"] == [3.5]
    assert table["human"]["maseil_true_segments"]["kinematic"]["MBLS"]["mean"] == 1.0
    assert "MKTL" not in table["human"]["maseil_fixed"]["joints"]  # no result, no cell

    text = markdown(ladder, table)
    row = next(line for line in text.splitlines() if line.startswith(f"| {ROW_TITLES['maseil_fixed']} | joints"))
    assert row == f"| {ROW_TITLES['maseil_fixed']} | joints | 2.00 (0.50, 2) | 0.00 (0.00, 1) | 1.00 | [0, 1] |"
    oracle = next(line for line in text.splitlines() if line.startswith(f"| {ROW_TITLES['oracle_skill_bc']}"))
    assert oracle.endswith("| kinematic | 3.50 (0.00, 1) | - | - | [0] |")  # no mean over a missing target

    report = write_report(ladder)
    assert json.loads((tmp_path / "ladder.json").read_text()) == json.loads(json.dumps(report))
    assert (tmp_path / "ladder.md").read_text() == text


def test_the_held_out_table_means_each_order_and_counts_a_seed_once_it_has_every_order(tmp_path):
    held_out_file = tmp_path / "held_out.json"
    orders = [
        ["kettle", "microwave", "light switch", "top burner"],
        ["microwave", "kettle", "slide cabinet", "top burner"],
    ]
    held_out_file.write_text(json.dumps({"orders": orders}))
    ladder = LadderSettings(
        out=tmp_path / "runs", results=tmp_path / "ladder", sources=("scripted",), held_out_orders_file=held_out_file
    )
    scores = {(0, 0): [4.0, 2.0], (0, 1): [2.0, 2.0], (1, 0): [1.0, 1.0]}  # seed 1 lacks order 1
    for (seed, i), values in scores.items():
        root = ladder.out / "scripted" / f"seed{seed}" / "maseil_joints" / "scripted" / f"held_out_{i}"
        finish_stage(root / "eval_maseil_effect", score_summary(values))
    table = write_report(ladder)["held_out"]["maseil_effect"]
    assert table["orders"][0]["per_seed"] == {"0": 3.0, "1": 1.0} and table["orders"][1]["per_seed"] == {"0": 2.0}
    assert table["mean_per_seed"] == {"0": 2.5} and table["mean"] == 2.5
    text = (tmp_path / "ladder.md").read_text()
    assert "| kettle, microwave, light switch, top burner | 3.0 | 1.0 | 2.00 |" in text
    assert "| mean over the orders | **2.50** |  | **2.50** |" in text


def test_the_report_gives_row_6s_boundary_f1_and_skill_nmi_over_the_seeds(tmp_path):
    ladder = LadderSettings(out=tmp_path / "runs", results=tmp_path / "ladder", targets=("MBLS", "MKSH"))
    root = ladder.out / "scripted" / "seed{}" / "maseil_kinematic" / "scripted"
    finish_stage(Path(str(root).format(0)) / "MBLS" / "segment", {"f1": 0.2, "skill_subtask_nmi": 0.5})
    finish_stage(Path(str(root).format(1)) / "MBLS" / "segment", {"f1": 0.4, "skill_subtask_nmi": 0.7})
    finish_stage(Path(str(root).format(0)) / "MKSH" / "segment", {"f1": 0.9})  # measured before the NMI was
    finish_stage(Path(str(root).format(0)) / "MBLS" / "eval_fixed", score_summary([1.0, 1.0]))
    write_report(ladder)
    text = (tmp_path / "ladder.md").read_text()
    section = text[text.index("## Row 6's segments and skills against the labels (scripted demos") :]
    assert "| kinematic | MBLS | 0.30 | 0.60 | [0, 1] |" in section and "MKSH" not in section
    saved = json.loads((tmp_path / "ladder.json").read_text())["segments"]["scripted"]["kinematic"]
    assert saved == {"MBLS": {"seeds": [0, 1], "f1": [0.2, 0.4], "nmi": [0.5, 0.7]}}


def test_the_curve_rows_report_row_6_at_each_saved_step_beside_the_finished_training(tmp_path):
    ladder = LadderSettings(
        out=tmp_path / "runs", results=tmp_path / "ladder", targets=("MBLS",), train_steps=100, curve_steps=(50, 20)
    )
    root = ladder.out / "scripted" / "seed0" / "maseil_joints" / "scripted" / "MBLS"
    finish_stage(root / "ckpt000020" / "eval_fixed", score_summary([1.0, 1.0]))
    finish_stage(root / "ckpt000050" / "eval_fixed", score_summary([2.0, 3.0]))
    finish_stage(root / "eval_fixed", score_summary([4.0, 3.0]))
    write_report(ladder)
    text = (tmp_path / "ladder.md").read_text()
    curve = text[text.index("## Row 6 against training steps (scripted demos)") :].splitlines()
    assert [line for line in curve if line.startswith("| ") and "steps" not in line] == [
        "| 20 | joints | 1.00 (0.00, 1) | 1.00 | [0] |",
        "| 50 | joints | 2.50 (0.00, 1) | 2.50 | [0] |",
        "| 100 | joints | 3.50 (0.00, 1) | 3.50 | [0] |",
    ]
    with pytest.raises(ValueError, match="curve_steps"):
        LadderSettings(train_steps=100, curve_steps=(100,))
    # A step the training saved no checkpoint at is named, with the flag that saves one, before any stage runs.
    saved = tmp_path / "train" / "run" / "checkpoints"
    (saved / "000050" / "pretrained_model").mkdir(parents=True)
    method = {"train": {"checkpoint": str(saved / "last" / "pretrained_model")}}
    s = ladder.protocol("scripted", 0, "joints")
    with pytest.raises(FileNotFoundError, match="curve step 20: .*--save_freq=N for an N that divides 20"):
        rows_curve(s, "MBLS", tmp_path / "cell", method, [50, 20])
    assert not (tmp_path / "cell").exists()


def test_the_report_sets_the_adaptation_demos_pace_against_the_horizon(tmp_path):
    ladder = LadderSettings(out=tmp_path / "runs", results=tmp_path / "ladder", targets=("MBLS",), adapt_demos=3)
    features = {"observation.state": {"dtype": "float32", "shape": (2,), "names": None}}
    for seed, lengths in ((0, (200, 300, 280, 100)), (1, (290,))):  # the 4th demo of seed 0 adapts nothing
        root = ladder.out / "scripted" / f"seed{seed}" / "maseil_joints" / "scripted" / "MBLS"
        demos = [{"observation.state": np.zeros((n, 2), np.float32)} for n in lengths]
        written = write_episodes(root / "data" / "target", "target demos", features, demos, fps=10, task="MBLS")
        finish_stage(root / "data", {"target": str(written)})

    pace = demo_pace(ladder)["scripted"]["MBLS"]
    assert sorted(pace["lengths"]) == [200, 280, 290, 300] and pace["within_horizon"] == 0.5  # 280 steps: in time
    report = write_report(ladder)
    assert report["demo_pace"]["scripted"]["MBLS"] == pace
    assert "| scripted | MBLS | 4 | 285 | 300 | 50% |" in (tmp_path / "ladder.md").read_text()


def test_every_readapted_row_asks_flags_that_the_adapt_command_the_policy_and_the_env_accept(tmp_path):
    """Without a checkpoint: each row's adaptation flags parse as lerobot-maseil-adapt's, its `--policy.` values
    (adaptation's and the evaluation's switching) decode into a valid MaseilConfig, its `--env.` ones into the
    kitchen env's config, so that a row the tiny ladder does not run cannot fail at its first real run."""
    required = ["--policy.path=x", f"--dataset.root={tmp_path}", "--episodes=0", f"--output_dir={tmp_path / 'o'}"]
    for row, (name, switching, env_flags) in READAPTED_ROWS.items():
        flags = ADAPTATIONS[name][0]
        _, unknown = build_parser().parse_known_args([*required, *flags])
        assert not unknown, (row, unknown)
        policy = [f.replace("--policy.", "--", 1) for f in flags if f.startswith("--policy.")]
        config = draccus.parse(MaseilConfig, args=[*policy, f"--switching={switching}"])
        assert config.switching == switching, row
        draccus.parse(FrankaKitchenEnvConfig, args=[f.replace("--env.", "--", 1) for f in env_flags])
    with pytest.raises(draccus.utils.ParsingError):  # the check can fail: a misspelt value is refused
        draccus.parse(MaseilConfig, args=["--switching=efect"])


@pytest.mark.slow
def test_a_tiny_scripted_ladder_runs_each_kind_of_row_through_the_real_tools_and_resumes(tmp_path, monkeypatch):
    """TOOL_ROWS on tiny settings through lerobot-train / lerobot-maseil-adapt / lerobot-eval, then a second run
    that finds every stage finished."""
    from lerobot_maseil.experiments import ladder as ladder_module

    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf_lerobot"))
    args = [
        "--sources=scripted",
        "--targets=MBLS",
        "--seeds=0",
        "--state-features=kinematic",
        f"--out={tmp_path / 'runs'}",
        f"--results={tmp_path / 'ladder'}",
        "--play-orders=2",
        "--target-episodes=2",
        "--adapt-demos=2",
        "--train-steps=2",
        "--batch-size=2",
        "--oracle-steps=2",
        "--oracle-batch-size=4",
        "--n-eval-episodes=2",
        "--episode-length=12",
        "--policy-override=--policy.chunk_size=40",
        "--policy-override=--policy.max_run_length=20",
        f"--rows={','.join(TOOL_ROWS)}",
        "--jobs=2",  # the oracle's chain beside the method's, the re-adapted rows two at a time
    ]
    report = ladder_module.main(args)
    cells = report["table"]["scripted"]
    assert set(cells) == set(TOOL_ROWS)
    for row, by_features in cells.items():
        assert set(by_features) == {"kinematic"} and by_features["kinematic"]["MBLS"]["seeds"] == [0], row
    # The harness check holds the expert to the run's 12-step horizon, in which it cannot open the microwave
    # (~40 steps); test_the_expert_row_scores_the_expert_full_marks checks 4.0 at the protocol's 280.
    assert cells["expert"]["kinematic"]["MBLS"]["mean"] == 0.0
    root = tmp_path / "runs" / "scripted" / "seed0" / "maseil_kinematic" / "scripted" / "MBLS"
    for stage in (
        "oracle_skill_bc/eval",
        "eval_fixed",
        "eval_maseil_aligned",
        "eval_labelled_env_progress",
        "eval_maseil_effect_segments",
    ):
        result = json.loads((root / stage / "result.json").read_text())
        assert len(result["scores"]) == 2, stage
        assert "--env.state_features=kinematic" in result["args"], stage
    told = json.loads((root / "oracle_skill_bc" / "eval" / "result.json").read_text())["args"]
    assert "--env.goal=current_subtask" in told  # only the DIAGNOSTIC rows are told the subtask
    assert "--env.goal=current_subtask" not in json.loads((root / "eval_fixed" / "result.json").read_text())["args"]
    assert json.loads((root / "adapt_aligned" / "result.json").read_text())["head_conditioning"] == "aligned"
    effect = json.loads((root / "adapt_effect_segments" / "result.json").read_text())
    assert effect["segmentation"]["segmentation_rule"] == "effect" and effect["switching"] == "effect"
    labelled = json.loads((root / "adapt_labelled_true_skills" / "result.json").read_text())
    assert labelled["policy_path"] == str(
        root / "labelled" / "train" / "run" / "checkpoints" / "last" / "pretrained_model"
    )
    assert labelled["skills_column"] == "subtask_index" and labelled["changepoints_column"] == "subtask_boundary"
    pcoc = json.loads((root / "adapt_labelled_pcoc" / "result.json").read_text())
    assert pcoc["skills_column"] is None and pcoc["changepoints_column"] == "subtask_boundary"
    assert pcoc["head_conditioning"] == "segment"
    assert json.loads((root / "labelled" / "train" / "result.json").read_text())["last_log"]["step"] == 2
    markdown_text = (tmp_path / "ladder.md").read_text()
    for row in TOOL_ROWS:
        assert f"| {ladder_module.ROW_TITLES[row]} | kinematic |" in markdown_text
    assert "--play-orders 2" in markdown_text and "--policy-override=--policy.chunk_size=40" in markdown_text

    log = root / "oracle_skill_bc" / "train" / "train.log"
    before = log.stat().st_mtime_ns
    again = ladder_module.main(args)
    assert log.stat().st_mtime_ns == before and again["table"] == report["table"]

    # The demo-count rows re-adapt the same checkpoint on the first n target demos; more than exist are skipped.
    counts = ladder_module.main([*args, "--rows=maseil_fixed_demos1,maseil_fixed_demos3"])
    assert set(counts["table"]["scripted"]) == {"maseil_fixed_demos1"}
    assert json.loads((root / "adapt_demos1" / "result.json").read_text())["episodes"] == [0]
    assert not (root / "adapt_demos3").exists() and log.stat().st_mtime_ns == before

    # A held-out order that the play draw never picked: the same training, row 6e on the order's own demos.
    order = ("kettle", "microwave", "light switch", "top burner")
    played = json.loads((root / "data" / "result.json").read_text())["train_orders"]
    assert list(order) not in played
    held_out_file = tmp_path / "held_out.json"
    held_out_file.write_text(json.dumps({"orders": [list(order)]}))
    trained = root / "train" / "train.log"
    trained_before = trained.stat().st_mtime_ns
    held = ladder_module.main([*args, "--rows=maseil_fixed", f"--held-out-orders={held_out_file}"])
    assert trained.stat().st_mtime_ns == trained_before  # no training run again
    cell = root.parent / "held_out_0"
    assert (
        json.loads((cell / "eval_maseil_effect" / "result.json").read_text())["args"].count(
            "--env.task_order=" + ",".join(order)
        )
        == 1
    )
    assert held["held_out"]["maseil_effect"]["orders"][0]["order"] == list(order)
    # seed keys are strings in memory as in the JSON, so that a report read back compares equal to a fresh one
    assert set(held["held_out"]["maseil_effect"]["mean_per_seed"]) == {"0"}
    assert "## Held-out orders (6e" in (tmp_path / "ladder.md").read_text()


def test_the_expert_row_holds_the_expert_to_the_evaluation_horizon(tmp_path):
    """An expert that needs more steps than the episode has scores what it reached in them, not full marks."""
    s = LadderSettings(out=tmp_path, n_eval_episodes=1, episode_length=60).protocol("scripted", 0, "joints")
    result = row_expert(s, "MBLS", tmp_path / "cell")
    assert result["mean"] < 4.0 and result["mean_steps"] <= 60


def test_every_row_has_a_title_and_every_title_a_row():
    """The report lists rows in ROW_TITLES' order: a row without a title would never be printed."""
    assert set(ROW_TITLES) == set(ROWS)
    assert set(READAPTED_ROWS) <= set(ROWS)

"""The one stage runner of the experiments: resume, a failed stage, changed inputs, reports re-derived."""

from __future__ import annotations

import json
import sys

import pytest

from lerobot_maseil.experiments.stages import RESULT, relative_paths, run_cli, run_stage, stage_result


def test_a_finished_stage_is_not_run_again(tmp_path):
    calls = []

    def compute(stage):
        calls.append(stage)
        (stage / "out.txt").write_text("made")
        return {"value": 3}

    assert run_stage(tmp_path / "s", compute) == {"value": 3}
    assert run_stage(tmp_path / "s", compute) == {"value": 3}
    assert calls == [tmp_path / "s"] and stage_result(tmp_path / "s") == {"value": 3}


def test_a_failed_stage_leaves_no_result_and_runs_again(tmp_path):
    def broken(stage):
        (stage / "half.txt").write_text("partial")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        run_stage(tmp_path / "s", broken)
    assert not (tmp_path / "s" / RESULT).exists()
    assert run_stage(tmp_path / "s", lambda stage: {"value": 1}) == {"value": 1}


def test_changed_inputs_run_the_stage_again_from_an_empty_directory(tmp_path):
    seen = []

    def compute(stage):
        seen.append(sorted(p.name for p in stage.iterdir()))
        (stage / "checkpoint").write_text("weights")
        return {"n": len(seen)}

    assert run_stage(tmp_path / "s", compute, {"steps": 10, "data": tmp_path}) == {"n": 1}
    assert run_stage(tmp_path / "s", compute, {"steps": 10, "data": tmp_path}) == {"n": 1}  # same inputs: resumed
    assert run_stage(tmp_path / "s", compute, {"steps": 20, "data": tmp_path}) == {"n": 2}  # changed: run again
    assert seen == [["inputs.json"], ["inputs.json"]]  # the stale checkpoint was not there to be reused
    assert json.loads((tmp_path / "s" / "inputs.json").read_text()) == {"steps": 20, "data": str(tmp_path)}
    # a stage finished before it recorded inputs cannot say what it was computed from: run again
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / RESULT).write_text('{"n": 0}')
    assert run_stage(tmp_path / "old", compute, {"steps": 20}) == {"n": 3}


def test_report_paths_are_relative_to_the_run_and_the_rest_unchanged(tmp_path):
    report = {"a": str(tmp_path / "x" / "y.png"), "b": [str(tmp_path.resolve() / "z"), 3, "other/path"], "c": 1.5}
    assert relative_paths(report, tmp_path) == {"a": "x/y.png", "b": ["z", 3, "other/path"], "c": 1.5}


def test_a_failing_cli_raises_with_its_log(tmp_path):
    wall = run_cli([sys.executable, "-c", "print('hello')"], tmp_path / "ok.log", threads=1)
    assert wall > 0 and (tmp_path / "ok.log").read_text() == "hello\n"
    with pytest.raises(RuntimeError, match=r"(?s)failed \(exit 3\).*went wrong"):
        run_cli([sys.executable, "-c", "import sys; print('went wrong'); sys.exit(3)"], tmp_path / "bad.log", 1)


def test_the_kitchen_experiments_old_module_names_still_give_the_moved_modules():
    """kitchen/protocol.py and kitchen/benchmark.py moved under experiments/; the old names live one release."""
    import importlib

    from lerobot_maseil.experiments import kitchen_benchmark, kitchen_protocol

    assert importlib.import_module("lerobot_maseil.kitchen.protocol") is kitchen_protocol
    assert importlib.import_module("lerobot_maseil.kitchen.benchmark") is kitchen_benchmark


def test_an_eval_in_several_batches_is_refused_before_lerobot_eval_starts(tmp_path):
    from lerobot_maseil.experiments.stages import run_lerobot_eval

    with pytest.raises(ValueError, match="batch size must cover every episode"):
        run_lerobot_eval(tmp_path / "eval", "no/checkpoint", ["--env.type=pusht"], 20, 10, 0, 1)
    assert not (tmp_path / "eval").exists()

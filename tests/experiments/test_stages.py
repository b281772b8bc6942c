"""The one stage runner of the experiments: resume, a failed stage, changed inputs, reports re-derived."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from lerobot_maseil.experiments.stages import (
    RESULT,
    RUN_ID,
    relative_paths,
    run_cli,
    run_parallel,
    run_stage,
    stage_result,
)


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


def test_a_stage_reading_another_stages_output_runs_again_when_that_stage_does(tmp_path):
    made = []

    def data(stage):
        (stage / "rows.txt").write_text(f"rows {len(made)}")
        made.append("data")
        return {"path": str(stage / "rows.txt")}

    def train(stage, path):
        made.append("train")
        (stage / "checkpoint").write_text(Path(path).read_text())
        return {"checkpoint": str(stage / "checkpoint")}

    rows = run_stage(tmp_path / "data", data, {"n": 1})
    trained = run_stage(
        tmp_path / "train", lambda s: train(s, rows["path"]), {"args": [f"--dataset.root={rows['path']}"]}
    )
    again = run_stage(
        tmp_path / "train", lambda s: train(s, rows["path"]), {"args": [f"--dataset.root={rows['path']}"]}
    )
    assert made == ["data", "train"] and again == trained  # nothing changed: resumed
    # The data stage runs again at the same path: the training that read it is stale, though its inputs read the same.
    rows = run_stage(tmp_path / "data", data, {"n": 2})
    run_stage(tmp_path / "train", lambda s: train(s, rows["path"]), {"args": [f"--dataset.root={rows['path']}"]})
    assert made == ["data", "train", "data", "train"] and (tmp_path / "train" / "checkpoint").read_text() == "rows 2"
    recorded = json.loads((tmp_path / "train" / "inputs.json").read_text())
    assert recorded["upstream_runs"] == [(tmp_path / "data" / RUN_ID).read_text()]


def test_a_stage_naming_its_own_output_or_an_old_stage_is_tied_to_nothing(tmp_path):
    def compute(stage):
        (stage / "out.txt").write_text("x")
        return {"n": 1}

    own = {"out": str(tmp_path / "s" / "out.txt")}
    run_stage(tmp_path / "s", compute, own)
    assert run_stage(tmp_path / "s", lambda stage: {"n": 2}, own) == {"n": 1}  # not tied to itself: resumed
    (tmp_path / "old").mkdir()  # a stage finished before run ids were recorded
    (tmp_path / "old" / RESULT).write_text("{}")
    run_stage(tmp_path / "t", compute, {"data": str(tmp_path / "old" / "rows")})
    assert json.loads((tmp_path / "t" / "inputs.json").read_text()) == {"data": str(tmp_path / "old" / "rows")}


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


@pytest.mark.parametrize("jobs", [1, 2])
def test_parallel_stages_return_in_order_and_a_failure_is_raised_after_the_others_finish(jobs):
    import threading

    assert run_parallel(jobs, [lambda i=i: i * i for i in range(5)]) == [0, 1, 4, 9, 16]
    finished = threading.Event()

    def fail():
        raise RuntimeError("stage failed")

    def slow():
        finished.wait(0.2)
        finished.set()

    with pytest.raises(RuntimeError, match="stage failed"):
        run_parallel(jobs, [fail, slow])
    assert finished.is_set()  # the other stage ran to its end, its result on disk for the next run

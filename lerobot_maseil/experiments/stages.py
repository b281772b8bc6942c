"""One resumable stage runner for every experiment (the kitchen protocol, the kitchen benchmark, ...).

A stage is a directory. It is done when it holds `result.json`; `run_stage` then returns that result
without running anything, so an interrupted experiment resumes at the first unfinished stage. A stage that
fails leaves no result and runs again next time. A stage given `inputs` (what its result depends on: the
command it runs, the settings it reads) records them in `inputs.json`, and runs again, from an empty
directory, when they change, so that a resumed run never mixes results of two settings. A stage that reads
another stage's output (an input path inside a finished stage's directory: a checkpoint, a dataset) is tied
to that stage's run: when the other stage runs again (its inputs changed, same path, new content), this one
runs again too, rather than keep a result computed from what is no longer there.

The tools run as subprocesses (`run_cli`: hub offline, wandb off, a fixed thread count, output to a log),
exactly as a user runs them; `run_adapt` and `run_segment` are the two MASEIL tools as stages.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import asdict
from pathlib import Path
from typing import Any

from lerobot_maseil.io_utils import write_json_atomic, write_text_atomic

BIN = Path(sys.executable).parent  # console scripts of this environment (lerobot-train, lerobot-eval, ...)
RESULT = "result.json"  # what a finished stage leaves in its directory
INPUTS = "inputs.json"  # what it was computed from, when the stage says
RUN_ID = "run_id"  # one id per finished run of a stage, which the stages reading its output record


def run_cli(args: list[str], log: Path, threads: int) -> float:
    """Run a CLI with its output in `log`; returns its wall time; raises with the log's tail on failure."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    start = time.perf_counter()
    with log.open("w") as f:
        code = subprocess.run(args, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    wall = time.perf_counter() - start
    if code != 0:
        tail = log.read_text()[-3000:]
        raise RuntimeError(f"{Path(args[0]).name} failed (exit {code}); log {log}:\n{tail}")
    return wall


def run_parallel(jobs: int, tasks: Sequence[Callable[[], Any]]) -> list:
    """Run independent stage chains (each a function of no argument) `jobs` at a time in threads, since each
    stage's work is a subprocess; their results in order. The first failure is raised after the other chains
    finish, so that one failing chain does not leave the rest half done. The chains must not share a stage."""
    if jobs == 1:  # in this thread, with the same rule: the other chains still run
        results, failure = [], None
        for task in tasks:
            try:
                results.append(task())
            except Exception as e:  # noqa: BLE001  (re-raised below, after the rest)
                failure = failure or e
        if failure is not None:
            raise failure
        return results
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(task) for task in tasks]
        wait(futures)
        return [f.result() for f in futures]


def stage_result(stage_dir: Path) -> dict | None:
    """The result of a finished stage, None while it is not."""
    path = stage_dir / RESULT
    return json.loads(path.read_text()) if path.is_file() else None


def finish_stage(stage_dir: Path, result: dict) -> dict:
    write_text_atomic(stage_dir / RUN_ID, uuid.uuid4().hex)  # first: a result never lacks its run's id
    write_json_atomic(stage_dir / RESULT, result)
    return result


def _strings(value) -> Iterator[str]:
    if isinstance(value, str):
        yield value
    elif isinstance(value, Mapping):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from _strings(v)


def upstream_runs(inputs: Mapping[str, Any], stage_dir: Path) -> list[str]:
    """The run ids of the finished stages other than `stage_dir` whose directories hold a path of `inputs`
    (a value, or the value of a `--flag=path` argument), sorted. Stages finished before run ids were recorded
    give none."""
    own = stage_dir.resolve()
    ids = set()
    for text in _strings(inputs):
        text = text.split("=", 1)[1] if text.startswith("--") and "=" in text else text
        if not text.startswith(os.sep):
            continue
        for folder in (path := Path(text), *path.parents):
            if (folder / RESULT).is_file():
                folder = folder.resolve()
                if folder != own and own not in folder.parents and folder not in own.parents:
                    if (run := folder / RUN_ID).is_file():
                        ids.add(run.read_text().strip())
                break
    return sorted(ids)


def run_stage(stage_dir: Path, compute: Callable[[Path], dict], inputs: Mapping[str, Any] | None = None) -> dict:
    """The stage's result: the recorded one when the stage is finished (with the same `inputs`, when given,
    and the same runs of the stages whose outputs they name), else `compute(stage_dir)`, recorded. Changed
    inputs empty the directory before computing again."""
    if inputs is not None:
        inputs = json.loads(json.dumps(inputs, default=str))  # as it reads back from inputs.json
        if upstream := upstream_runs(inputs, stage_dir):
            inputs["upstream_runs"] = upstream
        recorded = stage_dir / INPUTS
        if stage_dir.exists() and (not recorded.is_file() or json.loads(recorded.read_text()) != inputs):
            shutil.rmtree(stage_dir)
    if (result := stage_result(stage_dir)) is not None:
        return result
    stage_dir.mkdir(parents=True, exist_ok=True)
    if inputs is not None:
        write_json_atomic(stage_dir / INPUTS, inputs)
    return finish_stage(stage_dir, compute(stage_dir))


def relative_paths(value, root: Path):
    """`value` (a report: dicts, lists, strings) with the paths under `root` written relative to it, so that it
    still reads after the run folder moves."""
    if isinstance(value, dict):
        return {k: relative_paths(v, root) for k, v in value.items()}
    if isinstance(value, list):
        return [relative_paths(v, root) for v in value]
    if isinstance(value, str):
        for base in {str(Path(root)) + os.sep, str(Path(root).resolve()) + os.sep}:  # as given, and resolved
            if value.startswith(base):
                return value[len(base) :]
    return value


def settings_record(settings) -> dict:
    """An experiment's settings dataclass as its report records it: every field, paths as strings."""
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(settings).items()}


def write_report_files(stem: Path, report: dict, text: str) -> None:
    """An experiment's report: `report` as stem.json and its markdown `text` as stem.md, each written atomically
    (the folder made if missing)."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(stem.with_suffix(".json"), report)
    write_text_atomic(stem.with_suffix(".md"), text)


def run_adapt(
    stage: Path, checkpoint: str, dataset: str, n_demos: int, threads: int, extra_args: Sequence[str] = ()
) -> dict:
    """`lerobot-maseil-adapt` on the first `n_demos` episodes of `dataset` into `stage/checkpoint`: its
    adaptation.json, the checkpoint and the command's wall time."""
    out = stage / "checkpoint"
    episodes = ",".join(str(i) for i in range(n_demos))
    wall = run_cli(
        [
            str(BIN / "lerobot-maseil-adapt"),
            f"--policy.path={checkpoint}",
            f"--dataset.root={dataset}",
            f"--episodes={episodes}",
            f"--output_dir={out}",
            "--overwrite",
            *extra_args,
        ],
        stage / "adapt.log",
        threads,
    )
    return {"checkpoint": str(out), "cli_wall_s": wall, **json.loads((out / "adaptation.json").read_text())}


def run_segment(stage: Path, checkpoint: str, dataset: str, threads: int, extra_args: Sequence[str] = ()) -> dict:
    """`lerobot-maseil-segment` of every episode of `dataset` into `stage/dataset`: its summary, the plots and
    the command's wall time."""
    out = stage / "dataset"
    wall = run_cli(
        [
            str(BIN / "lerobot-maseil-segment"),
            f"--policy.path={checkpoint}",
            f"--dataset.root={dataset}",
            f"--output_dir={out}",
            "--overwrite",
            *extra_args,
        ],
        stage / "segment.log",
        threads,
    )
    summary = json.loads((out / "segmentation" / "summary.json").read_text())
    plots = sorted(str(p) for p in (out / "segmentation" / "plots").glob("*.png"))
    return {"summary": summary, "plots": plots, "wall_s": wall}


def run_lerobot_eval(
    stage: Path,
    checkpoint: str,
    args: Sequence[str],
    n_episodes: int,
    batch_size: int,
    seed: int,
    threads: int,
) -> dict:
    """`lerobot-eval --policy.path=<checkpoint> <args>` (the policy's and the env's flags) into `stage/run`:
    its per-episode metrics (sum_rewards, max_rewards, successes of its one task), command and wall time.
    All episodes run as one batch of envs: LeRobot 0.6's rollout recording (the switch that turns videos off,
    below) creates its dataset folders again at each batch and fails on the second."""
    if batch_size < n_episodes:
        raise ValueError(
            f"lerobot-eval of {n_episodes} episodes in batches of {batch_size}: its recording (no videos) fails "
            "from the second batch in LeRobot 0.6, so the batch size must cover every episode"
        )
    run_dir = stage / "run"
    if run_dir.exists():  # an interrupted earlier run of this stage: start it again
        shutil.rmtree(run_dir)
    command = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        *args,
        f"--eval.n_episodes={n_episodes}",
        f"--eval.batch_size={n_episodes}",
        f"--seed={seed}",
        f"--output_dir={run_dir}",
        # One process: LeRobot's default async vector env starts a worker per episode, which on 2 cores took
        # 75 s for 10 x 280 kitchen steps of BC against 22 s in process (same scores: each env keeps its seed).
        "--eval.use_async_envs=false",
        # No videos: rendering (~0.05 s a kitchen frame on CPU) would take 7x the rollouts; recording the
        # rollouts as a dataset is LeRobot 0.6's only switch that turns lerobot-eval's 10 videos off.
        "--eval.recording=true",
    ]
    wall = run_cli(command, stage / "eval.log", threads)
    metrics = json.loads((run_dir / "eval_info.json").read_text())["per_task"][0]["metrics"]
    episodes = {k: metrics[k] for k in ("sum_rewards", "max_rewards", "successes") if k in metrics}
    return {"args": command[1:], "wall_s": wall, **episodes}


def lerobot_train_command(args: Sequence[str], run_dir: Path, steps: int, batch_size: int, seed: int) -> list[str]:
    """The lerobot-train command line. Its defaults (one save at the end, ten log lines, no loader worker)
    come before `args` so that an override such as --save_freq=500 wins (the last occurrence of a flag does);
    the flags the protocol owns come after."""
    # No loader worker: with the plugin's one-slice window reads (fast_windows) a batch loads in ~15 ms, and a
    # worker process only takes a core from the update (make bench-train: 0.17 s a step with none, 0.75 with 2).
    defaults = [f"--save_freq={steps}", f"--log_freq={max(1, steps // 10)}", "--num_workers=0"]
    owned = [f"--output_dir={run_dir}", f"--steps={steps}", f"--batch_size={batch_size}", f"--seed={seed}"]
    return [str(BIN / "lerobot-train"), *defaults, *args, *owned]


def run_lerobot_train(
    stage: Path, args: Sequence[str], steps: int, batch_size: int, seed: int, threads: int, log_name: str = "train.log"
) -> dict:
    """`lerobot-train <args>` into `stage/run` for `steps` steps, saving once at the end: its checkpoint, wall
    time and last logged loss parts. An interrupted earlier run of the stage is removed and started again."""
    run_dir = stage / "run"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    wall = run_cli(lerobot_train_command(args, run_dir, steps, batch_size, seed), stage / log_name, threads)
    return {
        "checkpoint": str(run_dir / "checkpoints" / "last" / "pretrained_model"),
        "steps": steps,
        "batch_size": batch_size,
        "wall_s": wall,
        "last_log": last_train_log(stage / log_name),
    }


def last_train_log(log: Path) -> dict[str, float]:
    """The loss parts of lerobot-train's last logged step (`key:value` pairs of its INFO line)."""
    lines = [line for line in log.read_text().splitlines() if " step:" in line and "loss:" in line]
    if not lines:
        return {}
    pairs = re.findall(r"([\w/]+):(-?[\d.]+(?:e[-+]?\d+)?)\b", "step:" + lines[-1].split(" step:", 1)[1])
    return {k: float(v) for k, v in pairs}

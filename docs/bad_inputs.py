"""Runs every bad input of the catalogue against the real command-line tools and writes docs/reliability.md.

    .venv/bin/python docs/bad_inputs.py            (make reliability; ~5 min on 2 cores, needs the shared demos)

Each case builds what it needs in a scratch folder, runs one command with the hub offline, and records its
exit status, the last line it printed on stderr, whether a Python traceback appeared, and whether the inputs
it was given are still there, byte for byte. Nothing is written by hand: the table is what the tools did.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from tests.cli import BIN, TINY_POLICY, run_cli  # noqa: E402  (how the tests run the real tools)

EVAL = [
    "--policy.device=cpu",
    "--env.type=franka_kitchen",
    "--env.episode_length=3",
    "--env.init_state=d4rl",
    "--eval.n_episodes=1",
    "--eval.batch_size=1",
    "--eval.recording=true",
]


@dataclass
class Case:
    tool: str
    what: str
    args: Callable[[Path], list[str]]  # the command, given the scratch folder
    guarded: Callable[[Path], list[Path]] = lambda w: []  # inputs that must survive unchanged
    check: Callable[[Path], str] | None = None  # what a successful run left, in words


@dataclass
class Outcome:
    case: Case
    returncode: int
    last_line: str
    traceback: bool
    inputs_intact: bool | None
    seconds: float
    notes: list[str] = field(default_factory=list)


def run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """As the tests run the tools (tests/cli.py): hub offline, one thread, LeRobot's cache under `cwd`."""
    os.environ.pop("LEROBOT_MASEIL_DEBUG", None)
    return run_cli(args, cwd, ok=False, timeout=600)


def tree_hash(path: Path) -> str:
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        h.update(str(f.relative_to(path.parent)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def build_fixtures(w: Path, demos: Path) -> None:
    """A 2-episode MBLS dataset, a trained and an adapted checkpoint, and the broken variants the cases use."""

    def ok(args):
        result = run(args, w)
        if result.returncode != 0:
            raise RuntimeError(f"fixture {args[0]} failed:\n{result.stderr[-3000:]}")

    ok(
        [
            str(BIN / "lerobot-maseil-kitchen-convert"),
            "--out",
            "ds",
            "--demos",
            str(demos),
            "--orders",
            "MBLS",
            "--max-episodes-per-order",
            "2",
        ]
    )
    ok(
        [
            str(BIN / "lerobot-train"),
            "--dataset.repo_id=local/ds",
            "--dataset.root=ds",
            *TINY_POLICY,
            "--steps=2",
            "--batch_size=2",
            "--save_freq=2",
            "--num_workers=0",
            "--wandb.enable=false",
            "--output_dir=train",
        ]
    )
    shutil.copytree(w / "train" / "checkpoints" / "000002" / "pretrained_model", w / "trained")
    ok(
        [
            str(BIN / "lerobot-maseil-adapt"),
            "--policy.path=trained",
            "--dataset.root=ds",
            "--episodes=0,1",
            "--output_dir=adapted",
        ]
    )
    for name in ("config.json", "model.safetensors"):
        broken = w / f"truncated_{name.split('.')[0]}"
        shutil.copytree(w / "adapted", broken)
        data = (broken / name).read_bytes()
        (broken / name).write_bytes(data[: len(data) // 2])
    shutil.copytree(w / "trained", w / "no_processors")
    for f in (w / "no_processors").glob("policy_*processor*"):
        f.unlink()
    (w / "act").mkdir()
    (w / "act" / "config.json").write_text('{"type": "act"}\n')
    (w / "foreign").mkdir()
    (w / "foreign" / "notes.txt").write_text("someone's file\n")
    (w / "demos").mkdir()
    for f in sorted(demos.glob("*.npz"))[:1]:
        (w / "demos" / f.name).write_bytes(f.read_bytes())
    data = next((w / "demos").glob("*.npz")).read_bytes()
    (w / "demos_truncated").mkdir()
    (w / "demos_truncated" / "part.npz").write_bytes(data[: len(data) // 3])
    (w / "demos_incomplete").mkdir()
    np.savez(w / "demos_incomplete" / "kitchen.npz", observations=np.zeros((4, 60)), actions=np.zeros((4, 9)))
    write_variants(w)


def write_variants(w: Path) -> None:
    """Datasets with one NaN frame, a 7-dim action, no environment state, and a 3-step episode."""
    script = r"""
import sys, numpy as np
from pathlib import Path
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot_maseil.kitchen.dataset import write_kitchen_dataset
from lerobot_maseil.kitchen.tasks import KitchenEpisode
w = Path(sys.argv[1]); rng = np.random.default_rng(0)
order = ("microwave", "kettle", "light switch", "slide cabinet")
eps = [KitchenEpisode(rng.normal(0, 0.1, (60, 30)).astype(np.float32), rng.uniform(-1, 1, (60, 9)).astype(np.float32), order, "scripted") for _ in range(3)]
eps[1].actions[17, 4] = np.nan
write_kitchen_dataset(eps, w / "ds_nan", "local/ds_nan", progress=False)
short = [KitchenEpisode(rng.normal(0, 0.1, (n, 30)).astype(np.float32), rng.uniform(-1, 1, (n, 9)).astype(np.float32), order, "scripted") for n in (60, 3)]
write_kitchen_dataset(short, w / "ds_short", "local/ds_short", progress=False)
for name, feats in (("ds_7dim", {"observation.state": 9, "observation.environment_state": 51, "action": 7}),
                    ("ds_no_env", {"observation.state": 9, "action": 9})):
    ds = LeRobotDataset.create(repo_id=f"local/{name}", fps=12.5, root=w / name, use_videos=False,
                               features={k: {"dtype": "float32", "shape": (d,), "names": None} for k, d in feats.items()})
    for _ in range(40):
        ds.add_frame({k: np.zeros(d, np.float32) for k, d in feats.items()} | {"task": "microwave, kettle, light switch, slide cabinet"})
    ds.save_episode(); ds.finalize()
"""
    result = run([sys.executable, "-c", script, str(w)], w)
    if result.returncode != 0:
        raise RuntimeError(f"variant datasets failed:\n{result.stderr[-3000:]}")


ADAPT, SEGMENT, CONVERT = "lerobot-maseil-adapt", "lerobot-maseil-segment", "lerobot-maseil-kitchen-convert"
TRAIN, EVALUATE = "lerobot-train", "lerobot-eval"


def adapt(*extra: str, policy: str = "trained", data: str = "ds", episodes: str = "0,1", out: str = "out"):
    return lambda w: [
        str(BIN / ADAPT),
        f"--policy.path={policy}",
        f"--dataset.root={data}",
        f"--episodes={episodes}",
        f"--output_dir={out}",
        *extra,
    ]


def segment(*extra: str, policy: str = "trained", data: str = "ds", out: str = "seg"):
    return lambda w: [
        str(BIN / SEGMENT),
        f"--policy.path={policy}",
        f"--dataset.root={data}",
        f"--output_dir={out}",
        "--dataset.repo_id=local/" + Path(data).name,
        *extra,
    ]


def convert(*extra: str, demos: str = "demos", out: str = "conv"):
    return lambda w: [str(BIN / CONVERT), "--out", out, "--demos", demos, *extra]


def train(data: str, *extra: str):
    return lambda w: [
        str(BIN / TRAIN),
        f"--dataset.repo_id=local/{data}",
        f"--dataset.root={data}",
        *TINY_POLICY,
        "--steps=1",
        "--batch_size=2",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir=train_{data}_{len(extra)}",
        *extra,
    ]


def evaluate(*extra: str, policy: str = "adapted", order: str = "MBLS"):
    return lambda w: [
        str(BIN / EVALUATE),
        f"--policy.path={policy}",
        *EVAL,
        f"--env.task_order={order}",
        f"--output_dir=eval_{abs(hash((policy, order, extra))) % 10**6}",
        *extra,
    ]


def paths(*names: str):
    return lambda w: [w / n for n in names]


CASES = [
    Case(CONVERT, "--out equal to --demos, --overwrite", convert("--overwrite", out="demos"), paths("demos")),
    Case(
        CONVERT,
        "--out a parent of --demos, --overwrite",
        convert("--overwrite", demos="demos", out="."),
        paths("demos"),
    ),
    Case(
        CONVERT,
        "--out an existing folder it did not write, --overwrite",
        convert("--overwrite", out="foreign"),
        paths("foreign"),
    ),
    Case(CONVERT, "--out an existing folder, no --overwrite", convert(out="ds"), paths("ds")),
    Case(CONVERT, "--demos a folder that does not exist", convert(demos="nowhere")),
    Case(CONVERT, "--demos holding a truncated .npz", convert(demos="demos_truncated")),
    Case(CONVERT, "--demos holding an .npz without episode_index / task_order", convert(demos="demos_incomplete")),
    Case(CONVERT, "--orders an unknown order name", convert("--orders", "XYZW")),
    Case(CONVERT, "--max-episodes-per-order 0", convert("--max-episodes-per-order", "0")),
    Case(
        ADAPT,
        "--policy.path a local path that does not exist (looked up as a hub id, offline)",
        adapt(policy="nowhere/ckpt"),
    ),
    Case(ADAPT, "--policy.path an ACT checkpoint", adapt(policy="act")),
    Case(ADAPT, "--policy.path with a truncated config.json", adapt(policy="truncated_config")),
    Case(ADAPT, "--policy.path with a truncated model.safetensors", adapt(policy="truncated_model")),
    Case(ADAPT, "--policy.path without its processor files", adapt(policy="no_processors")),
    Case(ADAPT, "--dataset.root not a LeRobotDataset", adapt(data="foreign"), paths("foreign")),
    Case(ADAPT, "--episodes out of range", adapt(episodes="0,5")),
    Case(ADAPT, "--episodes repeated", adapt(episodes="1,1")),
    Case(ADAPT, "--episodes 11 episodes", adapt(episodes=",".join(str(i) for i in range(11)))),
    Case(ADAPT, "--episodes not integers", adapt(episodes="a,b")),
    Case(ADAPT, "--output_dir equal to --dataset.root, --overwrite", adapt("--overwrite", out="ds"), paths("ds")),
    Case(
        ADAPT, "--output_dir equal to --policy.path, --overwrite", adapt("--overwrite", out="trained"), paths("trained")
    ),
    Case(
        ADAPT,
        "--output_dir a parent of --policy.path, --overwrite",
        adapt("--overwrite", out="."),
        paths("trained", "ds"),
    ),
    Case(
        ADAPT,
        "--output_dir an existing folder it did not write, --overwrite",
        adapt("--overwrite", out="foreign"),
        paths("foreign"),
    ),
    Case(ADAPT, "--output_dir an existing folder, no --overwrite", adapt(out="adapted"), paths("adapted")),
    Case(ADAPT, "a dataset with a NaN action frame", adapt(data="ds_nan", episodes="0,1")),
    Case(ADAPT, "a dataset with a 7-dim action (trained on 9)", adapt(data="ds_7dim", episodes="0")),
    Case(ADAPT, "a dataset without observation.environment_state", adapt(data="ds_no_env", episodes="0")),
    Case(ADAPT, "an episode shorter than min_segment_length", adapt(data="ds_short", episodes="0,1")),
    Case(ADAPT, "--policy.switching an unknown rule", adapt("--policy.switching=sometimes")),
    Case(SEGMENT, "--output_dir equal to --dataset.root, --overwrite", segment("--overwrite", out="ds"), paths("ds")),
    Case(
        SEGMENT,
        "--output_dir equal to --policy.path, --overwrite",
        segment("--overwrite", out="trained"),
        paths("trained"),
    ),
    Case(SEGMENT, "--output_dir inside --dataset.root", segment(out="ds/segmented"), paths("ds")),
    Case(
        SEGMENT,
        "--output_dir an existing folder it did not write, --overwrite",
        segment("--overwrite", out="foreign"),
        paths("foreign"),
    ),
    Case(SEGMENT, "--rule an unknown rule", segment("--rule", "magic")),
    Case(SEGMENT, "--episodes out of range", segment("--episodes", "9")),
    Case(SEGMENT, "--policy.path an ACT checkpoint", segment(policy="act")),
    Case(SEGMENT, "a dataset with a NaN action frame", segment(data="ds_nan")),
    Case(SEGMENT, "a dataset without observation.environment_state", segment(data="ds_no_env")),
    Case(TRAIN, "a dataset with a NaN action frame", train("ds_nan")),
    Case(TRAIN, "a dataset without observation.environment_state", train("ds_no_env")),
    Case(EVALUATE, "a trained checkpoint that was never adapted", evaluate(policy="trained")),
    Case(EVALUATE, "a plan adapted on MBLS, --env.task_order=MKSH", evaluate(order="MKSH")),
    Case(
        EVALUATE,
        "the same with --policy.allow_task_mismatch=true",
        evaluate("--policy.allow_task_mismatch=true", order="MKSH"),
    ),
    Case(EVALUATE, "--policy.path with a truncated model.safetensors", evaluate(policy="truncated_model")),
    Case(EVALUATE, "--env.task_order an unknown order", evaluate(order="XYZW")),
    Case(
        EVALUATE,
        "none: a successful run, with videos (the default)",
        lambda w: [
            str(BIN / EVALUATE),
            "--policy.path=adapted",
            *EVAL[:-1],
            "--env.task_order=MBLS",
            "--output_dir=eval_videos",
        ],
        check=lambda w: describe_videos(w / "eval_videos"),
    ),
]


def describe_videos(eval_dir: Path) -> str:
    import json

    import av

    listed = json.loads((eval_dir / "eval_info.json").read_text())["overall"]["video_paths"]
    frames = []
    for video in listed:
        with av.open(str(eval_dir.parent / video)) as container:
            frames.append(sum(1 for _ in container.decode(video=0)))
    return f"eval_info.json lists {len(listed)} videos; they decode to {frames} frames"


def kill_nine_case(w: Path) -> Outcome:
    """lerobot-maseil-adapt killed with SIGKILL while it works, then run again on the same --output_dir."""
    args = adapt(out="killed")(w)
    began = time.perf_counter()
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(args, cwd=w, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not list(w.glob(".killed.tmp-*")):  # until it is writing its scratch dir
        time.sleep(0.005)
    process.send_signal(signal.SIGKILL)
    process.wait()
    left = sorted(p.name for p in w.glob(".killed.*"))
    real = (w / "killed").exists()
    again = run(args, w)
    after = sorted(p.name for p in w.glob(".killed.*"))
    case = Case(ADAPT, "killed with SIGKILL while writing, then run again", lambda _: args)
    notes = [
        f"after the kill: output {'present' if real else 'absent'}, scratch {left or 'none'}; "
        f"after the second run: scratch {after or 'none'}, output {'present' if (w / 'killed').exists() else 'absent'}"
    ]
    last = [line for line in again.stderr.splitlines() if line.strip()]
    return Outcome(
        case,
        again.returncode,
        last[-1] if last else "",
        "Traceback" in again.stderr,
        None,
        time.perf_counter() - began,
        notes,
    )


EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception): ")


def what_it_says(result: subprocess.CompletedProcess) -> str:
    """The line a user reads: on success the last warning (or output) line; on a traceback its last exception
    line, and the first one of the chain where that one differs (the cause draccus or LeRobot wrapped)."""
    text = (result.stderr or "").replace("\r", "\n").replace("\x1b[A", "")
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if result.returncode == 0:
        warned = [line[line.index("UserWarning") :] for line in lines if "UserWarning" in line]
        out = [line for line in (result.stdout or "").splitlines() if line.strip()]
        return warned[-1] if warned else (out[-1] if out else "")
    raised = [line for line in lines if EXCEPTION_LINE.match(line)]
    if "Traceback (most recent call last)" in text and raised:
        return raised[-1] + (f" (caused by {raised[0]})" if raised[0] != raised[-1] else "")
    plain = [line for line in lines if not line.startswith(("WARNING", "INFO"))]
    return plain[-1] if plain else ""


def run_case(case: Case, w: Path) -> Outcome:
    guarded = case.guarded(w)
    before = {p: tree_hash(p) for p in guarded if p.exists()}
    began = time.perf_counter()
    result = run(case.args(w), w)
    seconds = time.perf_counter() - began
    intact = all(tree_hash(p) == h for p, h in before.items()) if before else None
    checked = case.check is not None and result.returncode == 0
    says = case.check(w) if checked else what_it_says(result)  # what a successful run left, where it is checked
    return Outcome(case, result.returncode, says, "Traceback (most recent call last)" in result.stderr, intact, seconds)


SCRATCH: list[str] = []  # the scratch folder, shown as "." in the report


def clip(text: str, n: int = 260) -> str:
    text = " ".join(text.split()).replace("|", "\\|")
    for root in SCRATCH:
        text = text.replace(root + "/", "").replace(root, ".")
    return text if len(text) <= n else text[: n - 3] + "..."


def write_report(outcomes: list[Outcome], out: Path, seconds: float) -> None:
    rows = []
    for o in outcomes:
        intact = "" if o.inputs_intact is None else ("yes" if o.inputs_intact else "**no**")
        rows.append(
            f"| {o.case.tool} | {o.case.what} | {o.returncode} | {'yes' if o.traceback else 'no'} | {intact} | "
            f"{clip(o.last_line)}{' ' + ' '.join(o.notes) if o.notes else ''} |"
        )
    ours = [o for o in outcomes if o.case.tool.startswith("lerobot-maseil")]
    text = (
        f"""# Reliability: bad inputs and what each gets

Made by `{Path(sys.argv[0]).name}` (`make reliability`) on {time.strftime("%Y-%m-%d")}, {len(outcomes)} cases in {seconds / 60:.1f} min:
every row is one real command run with the hub offline on a tiny kitchen dataset (2 human MBLS demos), a
2-step trained and an adapted checkpoint, and broken copies of them. "exit" is the command's status,
"traceback" whether Python printed one, "inputs intact" whether the folders the case could have hit are
byte for byte as before (blank where the case touches none), and the last column the last line the command
printed on stderr (on success: its last warning or output line).

Our tools (`lerobot-maseil-*`) end every error with one line, status 1 (2 for a malformed argument, argparse's
usage error) and no traceback: {sum(o.returncode in (1, 2) and not o.traceback for o in ours)} of the {sum(o.returncode != 0 for o in ours)} failing cases of ours here
(`--debug` or `LEROBOT_MASEIL_DEBUG=1` shows the traceback). `lerobot-train` and `lerobot-eval` are LeRobot's:
their errors keep LeRobot's traceback, with our message as its last line.

| tool | bad input | exit | traceback | inputs intact | what it says |
|---|---|---|---|---|---|
"""
        + "\n".join(rows)
        + """

What the rules are, in one place each:
- where an output may go: `lerobot_maseil/io_utils.py` (`claim_output_dir`: never equal to, inside or a parent
  of an input; `--overwrite` replaces only a folder with the same tool's marker `.lerobot_maseil_output.json`,
  or an empty one; scratch folders carry the writer's process id and the next run removes those of dead
  processes);
- what a dataset must hold: `lerobot_maseil/dataset_checks.py` (features and shapes; NaN / inf named by
  column, episode and frame, before training, adaptation or segmentation);
- how a checkpoint is read: `lerobot_maseil/policy/checkpoint.py` and `MaseilPolicy.from_pretrained`;
- how a command ends on an error: `lerobot_maseil/command_line.py`.

Not covered by the plugin: a truncated `config.json` given to `lerobot-eval --policy.path` or `lerobot-train
--config_path` fails in LeRobot's own config parser (a JSONDecodeError traceback) before any plugin code runs.
"""
    )
    out.write_text(text)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "reliability.md")
    parser.add_argument("--demos", type=Path, default=None, help="default: the shared kitchen demos")
    args = parser.parse_args(argv)
    from lerobot_maseil.kitchen.dataset import default_demos_path

    demos = args.demos or default_demos_path()
    began = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="maseil_bad_inputs_") as scratch:
        w = Path(scratch)
        SCRATCH.append(str(w))
        build_fixtures(w, demos)
        outcomes = []
        for case in CASES:
            outcomes.append(run_case(case, w))
            o = outcomes[-1]
            print(
                f"[{o.returncode}] {case.tool}: {case.what} ({o.seconds:.1f} s) -> {clip(o.last_line, 160)}", flush=True
            )
        outcomes.append(kill_nine_case(w))
        print(f"[{outcomes[-1].returncode}] kill -9: {outcomes[-1].notes[0]}", flush=True)
    write_report(outcomes, args.out, time.perf_counter() - began)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

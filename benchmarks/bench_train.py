"""Training speed of the kitchen config (issue 18): lerobot-train's wall per step against the model's own step.

    .venv/bin/python benchmarks/bench_train.py [--out benchmarks/results] [--steps 60] [--full]   (make bench-train)

On the human demos of three orders (MKSH, MKTL, KBLH), with `configs/train_maseil_kitchen.json`:
- data path: one LeRobotDataset sample (the policy's 250-step windows of three keys), LeRobot's own reads
  against the plugin's one-slice reads (lerobot_maseil.fast_windows), interleaved A B A B.
- model step: forward + backward + gradient clipping + AdamW on 8 different preprocessed batches of the
  config's size, in process, after warm-up (what the update costs with no data path at all); its mean is
  what lerobot-train's logged per-step means compare with.
- lerobot-train: the real command for `--steps` steps, per (reads, num_workers): its own logged per-step
  times (`updt_s` + `data_s`, averaged over the log windows after the first). The headline ratio alternates
  the model step and lerobot-train as a user runs it, `--pairs` times (A B A B), and takes the median pair.
- model step against the code issue 18 was measured at (`--then`, default its commit): the same saved batches
  timed by each tree in its own process, A B A B; `model_step_speedup` is the median pair's ratio (goal >= 2).
- `--full`: the config's 20,000 steps once, as a user runs it; its wall time is `full_training_minutes`.
  Without it that key is null and `projected_full_training_minutes` says what the measured per-step wall
  would give (a projection, named as one).

Every figure runs in one invocation, so the ratios compare like with like on this noisy machine. Writes
train.json (top level: `lerobot_train_over_model_step` for the config as a user runs it, with its
num_workers and the plugin's reads, `model_step_speedup` and `full_training_minutes`) and train.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lerobot_maseil.io_utils import write_json_atomic, write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "train_maseil_kitchen.json"
ORDERS = ("MKSH", "MKTL", "KBLH")
BASELINES = ("bc", "act", "diffusion")  # experiments/kitchen_benchmark.py's SYSTEMS
BIN = Path(sys.executable).parent
# The commit issue 18 was measured at (its "today": model step 0.15 s), the baseline of the model step speed-up.
FILED_AT = "a8d622c"
LSTM_PROBE_WIDTH = 64  # the config's hierarchy LSTM is 128 wide
# The preprocessed batches every model-step timing of one run shares (written by model_step_against).
SAVED_BATCHES = "model_step_batches.pt"


def training_data(work: Path) -> Path:
    from lerobot_maseil.kitchen.convert import convert_human_demos

    root = work / "data"
    if not (root / "meta" / "info.json").exists():
        convert_human_demos(root, orders=list(ORDERS), overwrite=True)
    return root


def config_value(key: str):
    return json.loads(CONFIG.read_text())[key]


def config_and_dataset(root: Path):
    """(the config's MaseilConfig, the dataset's metadata, the dataset with the policy's windows), as lerobot-train
    builds them."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from lerobot_maseil.policy import MaseilConfig

    policy = json.loads(CONFIG.read_text())["policy"]
    cfg = MaseilConfig(**{k: v for k, v in policy.items() if k != "type"})
    meta = LeRobotDatasetMetadata("local/bench_train", root=root)
    return (
        cfg,
        meta,
        LeRobotDataset("local/bench_train", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta)),
    )


def data_path_ms(root: Path, rounds: int = 3, samples: int = 30) -> dict:
    """Median ms per sample of LeRobotDataset.__getitem__, LeRobot's reads vs the plugin's, interleaved."""
    from lerobot_maseil import fast_windows

    _, _, dataset = config_and_dataset(root)
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {"lerobot": [], "fast_windows": []}
    for _ in range(rounds):
        for mode in times:
            (fast_windows.install if mode == "fast_windows" else fast_windows.uninstall)()
            for i in rng.integers(0, len(dataset), samples):
                start = time.perf_counter()
                dataset[int(i)]
                times[mode].append((time.perf_counter() - start) * 1e3)
    fast_windows.install()
    return {mode: float(np.median(t)) for mode, t in times.items()}


def model_step_s(
    root: Path, n_batches: int = 8, rounds: int = 2, batches: list | None = None, overrides: dict | None = None
) -> dict:
    """Seconds of forward + backward + clip + AdamW on preprocessed batches, in process: `n_batches` different
    batches (windows differ in how many segments they hold, and so in cost) `rounds` times, after one warm-up
    round. The mean is what compares with lerobot-train's logged per-step means. `batches` (preprocessed, as
    `preprocessed_batches` makes them) replaces the fresh ones, so that two code trees time the same windows;
    `overrides` changes config fields (a probe of what a component costs, not the config's step)."""
    import torch

    step, batches = _model_step(root, n_batches, batches, overrides)
    times = []
    for k in range(rounds + 1):
        for batch in batches:
            start = time.perf_counter()
            step(batch)
            if k > 0:
                times.append(time.perf_counter() - start)
    return {
        "mean_s": float(np.mean(times)),
        "median_s": float(np.median(times)),
        "min_s": float(np.min(times)),
        "batches": len(batches),
        "threads": torch.get_num_threads(),
    }


def _model_step(root: Path, n_batches: int, batches: list | None, overrides: dict | None):
    """(one training step on a batch, the batches): the config's policy (with `overrides`) and its optimizer."""
    import dataclasses

    import torch
    from lerobot.policies.factory import make_policy

    import lerobot_maseil.plugin  # noqa: F401  (registers maseil, as lerobot-train's plugin discovery does)

    cfg, meta, _ = config_and_dataset(root)
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    if batches is None:
        batches = preprocessed_batches(root, n_batches)
    optimizer = cfg.get_optimizer_preset().build(policy.parameters())

    def step(batch: dict) -> None:
        loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()

    return step, batches


# Where the model step goes, by the torch profiler's self CPU time of these ops (the compiled kernels' time is
# their autograd nodes' own); the rest is everything else (elementwise ops, indexing, Python).
STEP_PARTS = {
    "hierarchy LSTM (forward + backward)": ("aten::mkldnn_rnn_layer", "aten::mkldnn_rnn_layer_backward"),
    "MOCA lattice (compiled, forward + adjoint)": ("_Lattice", "_LatticeBackward"),
    "run-length filter (compiled, forward + adjoint)": ("_Filter", "_FilterBackward"),
    "dense products (backbones, head scores)": ("aten::mm", "aten::bmm", "aten::addmm"),
    "Choleskys of the head scores": (
        "aten::linalg_cholesky_ex",
        "aten::cholesky_inverse",
        "aten::linalg_solve_triangular",
    ),
}


def model_step_parts(root: Path, batches: list) -> dict:
    """Each STEP_PARTS share of the profiled model step (one warm-up round, one profiled round of `batches`)."""
    from torch.profiler import ProfilerActivity, profile

    step, batches = _model_step(root, len(batches), batches, None)
    for batch in batches:
        step(batch)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for batch in batches:
            step(batch)
    self_us = {event.key: event.self_cpu_time_total for event in prof.key_averages()}
    total = sum(self_us.values())
    parts = {name: sum(self_us.get(op, 0.0) for op in ops) / total for name, ops in STEP_PARTS.items()}
    parts["everything else"] = 1.0 - sum(parts.values())
    return parts


def preprocessed_batches(root: Path, n_batches: int) -> list:
    """`n_batches` shuffled batches of the config's size, through the policy's preprocessor (seeded)."""
    import torch
    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_maseil.plugin  # noqa: F401

    cfg, meta, dataset = config_and_dataset(root)
    torch.manual_seed(0)
    preprocessor, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    loader = iter(torch.utils.data.DataLoader(dataset, batch_size=config_value("batch_size"), shuffle=True))
    return [preprocessor(next(loader)) for _ in range(n_batches)]


def model_step_against(root: Path, work: Path, commit: str, pairs: int, n_batches: int = 8) -> dict:
    """The model step of this tree against the code at `commit` (the issue's "today"), on the same saved batches,
    each in its own process (the tree's lerobot_maseil and kitchen config first on the path), A B A B `pairs`
    times: per-pair ratios of the means and their median."""
    import torch

    trees = {"now": ROOT, "then": work / f"tree_{commit}"}
    if not (trees["then"] / "lerobot_maseil").is_dir():
        staging = Path(tempfile.mkdtemp(dir=work))
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", commit, "lerobot_maseil", "lerobot_policy_maseil", "configs"],
            capture_output=True,
            check=True,
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(staging)], input=archive, check=True)
        os.replace(staging, trees["then"])
    saved = work / SAVED_BATCHES
    torch.save(preprocessed_batches(root, n_batches), saved)
    runs = []
    for _ in range(pairs):
        pair = {}
        for name, tree in trees.items():
            env = {**os.environ, "PYTHONPATH": str(tree)}
            args = [sys.executable, __file__, "--model-step-worker", str(tree), str(root), str(saved)]
            done = subprocess.run(args, capture_output=True, text=True, env=env)
            if done.returncode != 0:
                raise RuntimeError(f"model step worker on {tree} failed:\n{done.stderr[-3000:]}")
            pair[name] = json.loads(done.stdout.strip().splitlines()[-1])
        pair["speedup"] = pair["then"]["mean_s"] / pair["now"]["mean_s"]
        runs.append(pair)
    return {"commit": commit, "pairs": runs, "speedup": float(np.median([p["speedup"] for p in runs]))}


def _model_step_worker(tree: str, root: str, saved: str) -> None:
    """One side of model_step_against: the model step of the lerobot_maseil found first on the path (the tree's,
    by PYTHONPATH) with that tree's kitchen config, on the saved batches; prints one JSON line."""
    import torch

    import lerobot_maseil

    global CONFIG
    CONFIG = Path(tree) / "configs" / "train_maseil_kitchen.json"
    if not Path(lerobot_maseil.__file__).is_relative_to(tree):
        raise RuntimeError(f"lerobot_maseil came from {lerobot_maseil.__file__}, not from the tree {tree}")
    result = model_step_s(Path(root), batches=torch.load(saved, weights_only=False))
    print(json.dumps({"tree": tree, **result}))


def lerobot_train(
    root: Path,
    work: Path,
    steps: int,
    num_workers: int,
    fast: bool,
    log_freq: int = 10,
    policy_args: tuple[str, ...] = (f"--config_path={CONFIG}",),
) -> dict:
    """The real lerobot-train for `steps` steps (the MASEIL config unless `policy_args` says otherwise): its
    logged per-step update and data times. Its output directory (checkpoints of every run) is removed after."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "LEROBOT_MASEIL_FAST_WINDOWS": str(int(fast))}
    with tempfile.TemporaryDirectory(dir=work) as scratch:
        out = Path(scratch) / "run"
        args = [
            str(BIN / "lerobot-train"),
            *policy_args,
            f"--dataset.root={root}",
            "--dataset.repo_id=local/bench_train",
            f"--output_dir={out}",
            f"--steps={steps}",
            f"--save_freq={steps}",
            f"--log_freq={log_freq}",
            f"--num_workers={num_workers}",
        ]
        start = time.perf_counter()
        done = subprocess.run(args, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"lerobot-train failed ({done.returncode}):\n{done.stderr[-3000:]}")
    log = done.stdout + done.stderr
    windows = [(float(u), float(d)) for u, d in re.findall(r"updt_s:([\d.]+) data_s:([\d.]+)", log)][1:]
    if not windows:
        raise RuntimeError(f"lerobot-train logged no step times after its first window:\n{log[-2000:]}")
    update, data = (float(np.mean(x)) for x in zip(*windows, strict=True))
    return {"update_s": update, "data_s": data, "step_s": update + data, "command_wall_s": wall}


def baselines(root: Path, work: Path, steps: int, num_workers: int) -> dict:
    """The kitchen benchmark's baselines (goal_bc, ACT, diffusion, at its settings and batch sizes) through the
    same lerobot-train on the same data: s/step and what the benchmark's pre-training steps cost in minutes."""
    from lerobot_maseil.experiments.kitchen_benchmark import SYSTEMS

    rows = {}
    for name in BASELINES:
        system = SYSTEMS[name]
        args = (
            *system.train_args,
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--wandb.enable=false",
            f"--batch_size={system.batch_size}",
        )
        run = lerobot_train(root, work, steps, num_workers, True, policy_args=args)
        run.update(
            batch_size=system.batch_size,
            benchmark_pretrain_steps=system.pretrain_steps,
            benchmark_pretrain_minutes=system.pretrain_steps * run["step_s"] / 60,
        )
        rows[name] = run
    return rows


def markdown(report: dict) -> str:
    lines = [
        "# Training speed of the kitchen config (issue 18)",
        "",
        f"`{report['command']}` on {report['machine']}; human demos of {', '.join(ORDERS)} "
        f"({report['frames']} frames), batch {report['batch_size']}, windows of {report['chunk_size']} steps.",
        "",
        "| what | LeRobot's reads | plugin's reads (fast_windows) |",
        "|---|---|---|",
        f"| one sample's data path (ms, median) | {report['data_path_ms']['lerobot']:.1f} | "
        f"{report['data_path_ms']['fast_windows']:.1f} |",
    ]
    for w in report["num_workers"]:
        a, b = report["lerobot_train"][f"lerobot_w{w}"], report["lerobot_train"][f"fast_windows_w{w}"]
        lines.append(
            f"| lerobot-train s/step, num_workers={w} (update + data) | {a['step_s']:.3f} ({a['update_s']:.3f} + "
            f"{a['data_s']:.3f}) | {b['step_s']:.3f} ({b['update_s']:.3f} + {b['data_s']:.3f}) |"
        )
    lines += [
        "",
        f"Baselines through the same lerobot-train (num_workers={report['config_num_workers']}), at the kitchen "
        "benchmark's settings, against MASEIL's config:",
        "",
        "| system | batch | s/step (update + data) | benchmark pre-training steps | their minutes |",
        "|---|---|---|---|---|",
    ]
    user = report["lerobot_train"][f"fast_windows_w{report['config_num_workers']}"]
    lines.append(
        f"| maseil (config) | {report['batch_size']} | {user['step_s']:.3f} ({user['update_s']:.3f} + "
        f"{user['data_s']:.3f}) | 20000 (the config) | {20_000 * user['step_s'] / 60:.0f} |"
    )
    for name, row in report.get("baselines", {}).items():
        lines.append(
            f"| {name} | {row['batch_size']} | {row['step_s']:.3f} ({row['update_s']:.3f} + {row['data_s']:.3f}) | "
            f"{row['benchmark_pretrain_steps']} | {row['benchmark_pretrain_minutes']:.1f} |"
        )
    m, a = report["model_step"], report["model_step_against"]
    full = report["full_training_minutes"]
    lines += [
        "",
        f"Model step alone (forward + backward + clip + AdamW, {m['threads']} threads, {m['batches']} different "
        f"batches): {m['mean_s']:.3f} s mean, {m['median_s']:.3f} s median.",
        f"**model_step_speedup** against {a['commit']} (where the issue measured 0.15 s), the same 8 batches, "
        f"each tree in its own process, median of {len(a['pairs'])} A B pairs "
        f"({', '.join(f'{p["then"]["mean_s"]:.3f} / {p["now"]["mean_s"]:.3f} s' for p in a['pairs'])}): "
        f"{report['model_step_speedup']:.2f}x (goal >= 2).",
        f"**lerobot_train_over_model_step** (config's num_workers={report['config_num_workers']}, plugin's reads; "
        f"median of {len(report['pairs'])} A B pairs: "
        f"{', '.join(f'{p["ratio"]:.2f}' for p in report['pairs'])}): "
        f"{report['lerobot_train_over_model_step']:.2f} (goal <= 1.3).",
        f"**full_training_minutes** (20,000 steps): {'not run (--full)' if full is None else f'{full:.1f}'}; "
        f"projected from the measured step: {report['projected_full_training_minutes']:.0f} min (goal <= 30).",
        "",
        "Where the model step goes (torch profiler, self CPU time, the 8 batches once):",
        "",
        "| part | share |",
        "|---|---|",
        *(f"| {name} | {share:.1%} |" for name, share in report["model_step_parts"].items()),
        "",
    ]
    probe = report["narrow_lstm_probe"]
    ratios = sorted(p["ratio"] for p in probe["pairs"])
    lines += [
        f"Probe, not the config: the same step with a {probe['lstm_hidden_dim']}-wide hierarchy LSTM (the config's "
        f"is 128) is {ratios[(len(ratios) - 1) // 2]:.2f}x faster (median of {len(ratios)} A B pairs: "
        f"{', '.join(f'{r:.2f}' for r in ratios)}).",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    if sys.argv[1:2] == ["--model-step-worker"]:
        return _model_step_worker(*sys.argv[2:5])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--work", type=Path, default=ROOT / "outputs" / "bench_train")
    parser.add_argument("--steps", type=int, default=60, help="lerobot-train steps per measured run")
    parser.add_argument("--full", action="store_true", help="also train the config's 20,000 steps once")
    parser.add_argument("--pairs", type=int, default=3, help="(model step, lerobot-train) pairs of the headline ratio")
    parser.add_argument("--then", default=FILED_AT, help="the commit whose model step the speed-up is measured against")
    args = parser.parse_args()
    if args.pairs < 1 or args.steps < 20:
        parser.error("--pairs needs >= 1, and --steps >= 20 (the first of lerobot-train's log windows is dropped)")
    args.work.mkdir(parents=True, exist_ok=True)
    root = training_data(args.work)
    config_workers = config_value("num_workers")
    workers = sorted({0, 2, config_workers})  # none, and the two workers LeRobot users often pick
    report: dict = {
        "command": "python benchmarks/bench_train.py"
        + (" --full" if args.full else "")
        + f" --steps {args.steps} --pairs {args.pairs}",
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "frames": json.loads((root / "meta" / "info.json").read_text())["total_frames"],
        "batch_size": config_value("batch_size"),
        "chunk_size": json.loads(CONFIG.read_text())["policy"]["chunk_size"],
        "config_num_workers": config_workers,
        "num_workers": workers,
    }
    report["data_path_ms"] = data_path_ms(root)
    report["model_step_against"] = model_step_against(root, args.work, args.then, args.pairs)
    report["model_step_speedup"] = report["model_step_against"]["speedup"]
    # The headline ratio, A B A B: the model step in process, then lerobot-train as a user runs it, `pairs`
    # times; each pair's ratio, and their median (one pair alone read 1.16 or 1.77 on this VM, minutes apart).
    pairs = []
    for _ in range(args.pairs):
        model = model_step_s(root)
        train = lerobot_train(root, args.work, args.steps, config_workers, True)
        pairs.append({"model_step": model, "lerobot_train": train, "ratio": train["step_s"] / model["mean_s"]})
    middle = sorted(pairs, key=lambda p: p["ratio"])[(len(pairs) - 1) // 2]
    report["pairs"] = pairs
    report["model_step"] = middle["model_step"]
    # What stands between the model step and the goal: its parts, and the step with a narrower LSTM (a probe of
    # the hierarchy encoder's cost, not the config), A B with the config's step on the same batches.
    import torch

    batches = torch.load(args.work / SAVED_BATCHES, weights_only=False)
    report["model_step_parts"] = model_step_parts(root, batches)
    probe = []
    for _ in range(args.pairs):
        config_step = model_step_s(root, batches=batches)["mean_s"]
        narrow = model_step_s(root, batches=batches, overrides={"lstm_hidden_dim": LSTM_PROBE_WIDTH})["mean_s"]
        probe.append({"config_s": config_step, "narrow_lstm_s": narrow, "ratio": config_step / narrow})
    report["narrow_lstm_probe"] = {"lstm_hidden_dim": LSTM_PROBE_WIDTH, "pairs": probe}
    runs = {}
    for w in workers:  # A B per num_workers, side by side
        for fast in (False, True):
            name = f"{'fast_windows' if fast else 'lerobot'}_w{w}"
            if fast and w == config_workers:
                runs[name] = middle["lerobot_train"]  # measured in the pairs
            else:
                runs[name] = lerobot_train(root, args.work, args.steps, w, fast)
    report["lerobot_train"] = runs
    report["baselines"] = baselines(root, args.work, args.steps, config_workers)
    user = runs[f"fast_windows_w{config_workers}"]
    report["lerobot_train_over_model_step"] = float(np.median([p["ratio"] for p in pairs]))
    report["projected_full_training_minutes"] = 20_000 * user["step_s"] / 60
    report["full_training_minutes"] = None
    if args.full:
        start = time.perf_counter()
        lerobot_train(root, args.work, 20_000, config_workers, True, log_freq=500)
        report["full_training_minutes"] = (time.perf_counter() - start) / 60
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "train.json", report)
    write_text_atomic(args.out / "train.md", markdown(report))
    print(markdown(report))


if __name__ == "__main__":
    main()

"""The few-shot kitchen protocol, end to end through the real CLIs, and its report.

    python -m lerobot_maseil.experiments.kitchen_protocol --source scripted --targets MBLS --out outputs/demo
    python -m lerobot_maseil.experiments.kitchen_protocol --source human --targets MBLS,MKSH,MKTL --train-steps 1200

For each target order (configs/eval_maseil_kitchen.md):

    data      human: the other orders' demos (training) and the target's demos (adaptation + held-out
              segmentation); scripted: the expert on `play_orders` random feasible orders other than the
              target (training) and `target_episodes` rollouts of the target.
    train     `lerobot-train --config_path=configs/train_maseil_kitchen.json` on the training data (wall time
              recorded).
    adapt     `lerobot-maseil-adapt` on the first `adapt_demos` target demos (no gradient step; timed).
    evaluate  `lerobot-eval --env.type=franka_kitchen` on the adapted checkpoint, once per switching rule.
    segment   `lerobot-maseil-segment` on every target demo (none of them trained on): boundary F1 within
              +-10 steps against the ground-truth subtask boundaries, and run-length plots.
    latency   `select_action` of the adapted policy on CPU, one environment (median and p99).

Each stage writes its result beside its output and is skipped when that result exists, so an interrupted
run resumes where it stopped. The report (`report.json`, `report.md`, `scores.png`) is rebuilt from those
results at the end; its numbers are never typed anywhere else.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_maseil.command_line import run_command
from lerobot_maseil.experiments.stages import (
    relative_paths,
    run_adapt,
    run_lerobot_eval,
    run_lerobot_train,
    run_segment,
    run_stage,
    settings_record,
    write_report_files,
)
from lerobot_maseil.kitchen.kinematics import STATE_FEATURES, check_state_features
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS, resolve_task_order
from lerobot_maseil.plotting import save_figure

SOURCES = ("human", "scripted")
SWITCHING = ("fixed", "closed_loop")
DEFAULT_TRAIN_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "train_maseil_kitchen.json"


# The integer settings that must be >= 1 (each also a command-line option, beside --seed).
POSITIVE_SETTINGS = (
    "play_orders",
    "target_episodes",
    "train_steps",
    "batch_size",
    "adapt_demos",
    "n_eval_episodes",
    "eval_batch_size",
    "episode_length",
    "threads",
)


def check_action_noises(settings) -> None:
    """The scripted expert's noises of a settings object (its `action_noise` and `target_action_noise`, None
    meaning "as action_noise"): each >= 0. The protocol's settings and the ladder's, which sets them for every
    protocol run it builds, check them alike."""
    for name in ("action_noise", "target_action_noise"):
        if (value := getattr(settings, name)) is not None and not value >= 0:
            raise ValueError(f"{name}: expected >= 0, got {value}")


@dataclass
class ProtocolSettings:
    """Everything that decides a protocol run; stored in the report so that it can be re-run."""

    source: str = "scripted"
    targets: tuple[str, ...] = ("MBLS",)
    out: Path = Path("outputs/kitchen_protocol")
    # Data.
    demos_path: Path | None = None  # human demos (default: ../shared/data/kitchen_demos or MASEIL_KITCHEN_DEMOS)
    play_orders: int = 40  # scripted: random feasible orders (target excluded), one rollout each
    # Scripted: orders kept out of the play orders besides the targets (e.g. a test set of new orders that no
    # seed's training may see, configs/held_out_orders.json).
    held_out_orders: tuple[tuple[str, ...], ...] = ()
    # One training run shared by every target, on data that excludes all of them (the "pre-train once";
    # a third of the training compute for three targets), instead of one run per target without that target.
    train_once: bool = False
    target_episodes: int = 10  # scripted: rollouts of the target (adaptation + segmentation F1)
    # Scripted expert: exploration noise on the applied action, and which action is recorded ("clean": the
    # expert's own, DART-style, so that the clone learns recoveries; "applied": the noisy one).
    action_noise: float = 0.1
    action_label: str = "clean"
    # The noise of the target's demos alone; None: action_noise. DART's noise is a training device: the demos a
    # user gives for a new order are plain ones, and at noise 0.15 the expert completes ~half its rollouts, too
    # few of the target's for the demos adaptation asks (0: every rollout completes).
    target_action_noise: float | None = None
    # observation.state of every dataset and of the eval env: "joints" or "kinematic" (kitchen/kinematics.py).
    state_features: str = "joints"
    # Training.
    train_config: Path = DEFAULT_TRAIN_CONFIG
    train_steps: int = 1200
    batch_size: int = 8
    policy_overrides: tuple[str, ...] = ()  # extra lerobot-train arguments, e.g. "--policy.n_skills=4"
    # Adaptation and evaluation.
    adapt_demos: int = 1
    n_eval_episodes: int = 10
    eval_batch_size: int = 10
    episode_length: int = 280
    switching: tuple[str, ...] = SWITCHING
    closed_loop_args: tuple[str, ...] = ("--policy.switch_features=robot", "--policy.switch_threshold=0.5")
    seed: int = 0
    threads: int = 1  # OMP / torch threads of every stage (1: measured 1.5 vs 1.3 training steps/s with 2)

    def __post_init__(self):
        from lerobot_maseil.kitchen.expert import ACTION_LABELS

        if self.action_label not in ACTION_LABELS:
            raise ValueError(f"action_label: expected one of {ACTION_LABELS}, got {self.action_label!r}")
        check_state_features(self.state_features)
        check_action_noises(self)
        if self.source not in SOURCES:
            raise ValueError(f"source: expected one of {SOURCES}, got {self.source!r}")
        self.targets = tuple(self.targets)
        for t in self.targets:
            if t not in NAMED_TASK_ORDERS:
                raise ValueError(f"targets: {t!r} is not a named order ({sorted(NAMED_TASK_ORDERS)})")
        self.held_out_orders = tuple(resolve_task_order(o) for o in self.held_out_orders)
        if self.held_out_orders and self.source != "scripted":
            raise ValueError(
                "held_out_orders: only the scripted source draws play orders (human trains on the named ones)"
            )
        self.switching = tuple(self.switching)
        bad = [s for s in self.switching if s not in SWITCHING]
        if bad or not self.switching:
            raise ValueError(f"switching: expected a non-empty subset of {SWITCHING}, got {self.switching}")
        self.policy_overrides = tuple(self.policy_overrides)
        for override in self.policy_overrides:
            if (flag := override.split("=", 1)[0]) in PROTOCOL_TRAIN_FLAGS:
                raise ValueError(
                    f"policy_overrides: {flag} is set by the protocol (see its options), not by an override"
                )
        for name in POSITIVE_SETTINGS:
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.eval_batch_size < self.n_eval_episodes:  # stages.run_lerobot_eval: one batch of envs
            raise ValueError(
                f"eval_batch_size ({self.eval_batch_size}) < n_eval_episodes ({self.n_eval_episodes}): lerobot-eval "
                "runs every episode in one batch here"
            )
        if not 1 <= self.adapt_demos <= 10:
            raise ValueError(f"adapt_demos: expected 1..10 (few-shot), got {self.adapt_demos}")
        if self.source == "scripted" and self.adapt_demos > self.target_episodes:
            raise ValueError(f"adapt_demos ({self.adapt_demos}) > target_episodes ({self.target_episodes})")
        self.out = Path(self.out).resolve()
        self.train_config = Path(self.train_config)
        if not self.train_config.is_file():
            raise FileNotFoundError(f"train_config: no such file {self.train_config}")

    def demo_action_noise(self) -> float:
        """The scripted expert's noise in the target's demos."""
        return self.action_noise if self.target_action_noise is None else self.target_action_noise

    def eval_init_state(self) -> str:
        """Human demos start from D4RL's pose, the scripted expert from v1's default reset."""
        return "d4rl" if self.source == "human" else "v1_default"


# --- stages -------------------------------------------------------------------------------------------------
def write_training_data(out: Path, source: str, excluded: Sequence[str], s: ProtocolSettings) -> dict:
    """Training demos without the `excluded` named orders, as one LeRobotDataset at `out`.

    human: every other named order's demos; scripted: the expert on `s.play_orders` random feasible orders,
    none of them an excluded one (DART labels per `s.action_noise` / `s.action_label`)."""
    if source == "human":
        from lerobot_maseil.kitchen.convert import convert_human_demos

        others = [o for o in NAMED_TASK_ORDERS if o not in excluded]
        convert_human_demos(out, s.demos_path, others, overwrite=True, state_features=s.state_features)
        return {"train": str(out), "train_orders": others}
    from lerobot_maseil.kitchen.record_expert import record

    play = draw_play_orders(s.play_orders, s.seed, {resolve_task_order(o) for o in excluded}, s.held_out_orders)
    summary = record(
        play,
        out,
        seed=s.seed,
        action_noise=s.action_noise,
        action_label=s.action_label,
        overwrite=True,
        state_features=s.state_features,
    )
    if not summary["written"]:
        raise RuntimeError(f"scripted expert wrote no training episodes: {summary}")
    return {
        "train": str(out),
        "train_orders": [list(o) for o in play],
        "train_expert_success": f"{summary['successful']}/{summary['rollouts']}",
    }


HELD_OUT_SPARE_SEED = 900_000  # + the seed: the stream that replaces held-out orders drawn into a play set


def draw_play_orders(
    n: int, seed: int, banned: set[tuple[str, ...]], held_out: Sequence[tuple[str, ...]] = ()
) -> list[tuple[str, ...]]:
    """`n` random feasible play orders of `seed`, none in `banned` (the targets) nor in `held_out`.

    A held-out order that the draw picks is swapped, in place, for the next unused order of a second stream,
    so that a run with held-out orders trains on the same play orders as one without them, less those (the
    seeds trained before the held-out set existed stay valid where it never touched them)."""
    from lerobot_maseil.kitchen.expert import feasible_orders, sample_feasible_orders

    # A few spare draws, so that the banned orders can be dropped and `n` remain.
    pool = sample_feasible_orders(n + len(banned), seed=seed)
    play = [o for o in pool if o not in banned][:n]
    held = set(held_out)
    if not held & set(play):
        return play
    taken = banned | held | set(play)
    spare = iter(
        o for o in sample_feasible_orders(len(feasible_orders()), seed + HELD_OUT_SPARE_SEED) if o not in taken
    )
    try:
        return [next(spare) if o in held else o for o in play]
    except StopIteration:
        raise ValueError(
            f"play_orders: {n} feasible orders that avoid {len(banned)} targets and {len(held)} held-out orders "
            f"do not exist ({len(feasible_orders())} feasible)"
        ) from None


def held_out_in_draw(s: ProtocolSettings, excluded: Sequence[str]) -> list[tuple[str, ...]]:
    """The held-out orders that the play draw of `s` without `excluded` picks (draw_play_orders swaps them)."""
    banned = {resolve_task_order(o) for o in excluded}
    picked = set(draw_play_orders(s.play_orders, s.seed, banned))
    return [o for o in s.held_out_orders if o in picked]


def write_target_demos(out: Path, source: str, target: str, s: ProtocolSettings, episodes: int) -> dict:
    """The target order's demos at `out`: all human demos of it, or `episodes` scripted rollouts."""
    if source == "human":
        from lerobot_maseil.kitchen.convert import convert_human_demos

        convert_human_demos(out, s.demos_path, [target], overwrite=True, state_features=s.state_features)
        return {"target": str(out)}
    from lerobot_maseil.kitchen.record_expert import record

    summary = record(
        [resolve_task_order(target)],
        out,
        episodes_per_order=episodes,
        seed=s.seed + 500_000,
        action_noise=s.demo_action_noise(),
        action_label=s.action_label,
        overwrite=True,
        state_features=s.state_features,
    )
    if summary["successful"] < s.adapt_demos:  # none (nothing written) included: adapt_demos >= 1
        # Here, not at the adapt stage: its error would name an episode index, not the noise that lost the demos.
        raise RuntimeError(
            f"scripted expert completed {summary['successful']} of {summary['rollouts']} {target} rollouts at action "
            f"noise {s.demo_action_noise()}, fewer than adapt_demos={s.adapt_demos}: lower --target-action-noise "
            "or raise --target-episodes"
        )
    return {"target": str(out), "target_expert_success": f"{summary['successful']}/{summary['rollouts']}"}


def training_root(s: ProtocolSettings, target: str) -> Path:
    """Where the stages that train for `target` live: beside its other stages, or with `train_once` in one
    folder shared by the targets, named after them (so that a run with other targets never reuses it)."""
    return s.out / s.source / ("without_" + "_".join(s.targets) if s.train_once else target)


def stage_data(s: ProtocolSettings, target: str, root: Path, demos_only: bool = False) -> dict:
    """Training data without the target order (without every target, with `train_once`), and the target's
    demos, as two LeRobotDatasets; with `demos_only`, the target's demos alone (an order scored with another
    target's training, as the ladder's held-out orders are)."""
    excluded = list(s.targets) if s.train_once else [target]

    def timed(*writers: Callable[[Path], dict]) -> Callable[[Path], dict]:
        def compute(stage: Path) -> dict:
            start = time.perf_counter()
            written = [write(stage) for write in writers]
            return {k: v for part in written for k, v in part.items()} | {"wall_s": time.perf_counter() - start}

        return compute

    def training(stage: Path) -> dict:
        return write_training_data(stage / "train", s.source, excluded, s)

    def demos(stage: Path) -> dict:
        return write_target_demos(stage / "target", s.source, target, s, s.target_episodes)

    inputs = {
        "source": s.source,
        "target": target,
        "seed": s.seed,
        "demos_path": s.demos_path,
        "state_features": s.state_features,
        **(
            {}
            if s.source == "human"
            else {
                "play_orders": s.play_orders,
                "target_episodes": s.target_episodes,
                "action_noise": s.action_noise,
                "action_label": s.action_label,
            }
        ),
    }
    # Only when set, so that the stages of runs from before the setting existed stay valid.
    target_noise = {} if s.target_action_noise is None else {"target_action_noise": s.target_action_noise}
    # The held-out set, when the draw picked one of its orders (and so swapped it): a set that the draw never
    # touches changes nothing, and the stages of runs without it stay valid.
    held_out = {}
    if s.source == "scripted" and held_out_in_draw(s, excluded):
        held_out = {"held_out_orders": [list(o) for o in s.held_out_orders]}
    if demos_only:
        return run_stage(root / "data", timed(demos), {**inputs, **target_noise, "demos_only": True})
    if not s.train_once:
        return run_stage(root / "data", timed(training, demos), {**inputs, **target_noise, **held_out})
    shared = {k: v for k, v in inputs.items() if k not in ("target", "target_episodes")}
    train = run_stage(training_root(s, target) / "data", timed(training), {**shared, "excluded": excluded, **held_out})
    return {**train, **run_stage(root / "data", timed(demos), {**inputs, **target_noise, "train_once": True})}


# lerobot-train flags the protocol decides itself (its own options set them): an override may not.
PROTOCOL_TRAIN_FLAGS = ("--output_dir", "--steps", "--batch_size", "--seed", "--dataset.root", "--config_path")


def stage_train(s: ProtocolSettings, root: Path, data: dict) -> dict:
    args = [f"--config_path={s.train_config}", f"--dataset.root={data['train']}", *s.policy_overrides]
    return run_stage(
        root / "train",
        lambda stage: run_lerobot_train(stage, args, s.train_steps, s.batch_size, s.seed, s.threads),
        {"args": args, "steps": s.train_steps, "batch_size": s.batch_size, "seed": s.seed},
    )


def stage_adapt(s: ProtocolSettings, root: Path, data: dict, train: dict) -> dict:
    return run_stage(
        root / "adapt",
        lambda stage: run_adapt(stage, train["checkpoint"], data["target"], s.adapt_demos, s.threads),
        {"checkpoint": train["checkpoint"], "demos": data["target"], "n_demos": s.adapt_demos},
    )


def run_kitchen_eval(
    stage: Path,
    checkpoint: str,
    policy_args: Sequence[str],
    target: str,
    init_state: str,
    episode_length: int,
    n_episodes: int,
    batch_size: int,
    seed: int,
    threads: int,
    env_args: Sequence[str] = (),
) -> dict:
    """`lerobot-eval --env.type=franka_kitchen` of a checkpoint in `stage/run`: its scores and wall time.
    `env_args`: more --env.* arguments (e.g. --env.state_features=kinematic)."""
    args = [
        *policy_args,
        "--env.type=franka_kitchen",
        f"--env.task_order={target}",
        f"--env.init_state={init_state}",
        f"--env.episode_length={episode_length}",
        *env_args,
    ]
    run = run_lerobot_eval(stage, checkpoint, args, n_episodes, batch_size, seed, threads)
    scores = [float(x) for x in run["sum_rewards"]]
    return {"args": run["args"], "wall_s": run["wall_s"], **score_summary(scores)}


def evaluate_on_target(
    s: ProtocolSettings,
    stage: Path,
    checkpoint: str,
    target: str,
    policy_args: Sequence[str] = (),
    env_args: Sequence[str] = (),
) -> dict:
    """`run_kitchen_eval` of `checkpoint` on `target` with the protocol's evaluation settings (the datasets'
    observation layout, start state, episode length and count, seed, threads), plus `env_args`."""
    return run_kitchen_eval(
        stage,
        checkpoint,
        policy_args,
        target,
        s.eval_init_state(),
        s.episode_length,
        s.n_eval_episodes,
        s.eval_batch_size,
        s.seed,
        s.threads,
        [f"--env.state_features={s.state_features}", *env_args],
    )


def switching_args(switching: str, closed_loop_args: Sequence[str]) -> list[str]:
    """lerobot-eval arguments of a MASEIL switching rule."""
    return [f"--policy.switching={switching}", *(closed_loop_args if switching == "closed_loop" else ())]


def stage_evaluate(s: ProtocolSettings, target: str, root: Path, adapted: dict, switching: str) -> dict:
    policy_args = switching_args(switching, s.closed_loop_args)

    def compute(stage: Path) -> dict:
        return {"switching": switching, **evaluate_on_target(s, stage, adapted["checkpoint"], target, policy_args)}

    inputs = {
        "checkpoint": adapted["checkpoint"],
        "policy_args": policy_args,
        "state_features": s.state_features,
        "episode_length": s.episode_length,
        "n_episodes": s.n_eval_episodes,
        "seed": s.seed,
    }
    return run_stage(root / f"eval_{switching}", compute, inputs)


def score_summary(scores: Sequence[float], n_subtasks: int = 4) -> dict:
    """Mean +- std of the ordered scores and, per position k of the order, the share of episodes that got
    its first k + 1 subtasks done (the ordered score credits a prefix, so these rates only fall)."""
    x = np.asarray(scores, dtype=np.float64)
    if x.size == 0:
        raise ValueError("scores: no episodes to summarise")
    if not np.all((x >= 0) & (x <= n_subtasks)):  # NaN fails both
        raise ValueError(f"scores: {x.tolist()} has values outside 0..{n_subtasks} (an ordered subtask count)")
    return {
        "scores": x.tolist(),
        "mean": float(x.mean()),
        "std": float(x.std()),
        "success_rate": float((x >= n_subtasks).mean()),
        "prefix_rates": [float((x >= k + 1).mean()) for k in range(n_subtasks)],
    }


def stage_segment(s: ProtocolSettings, root: Path, data: dict, train: dict) -> dict:
    def compute(stage: Path) -> dict:
        run = run_segment(stage, train["checkpoint"], data["target"], s.threads, ["--plots=2"])
        summary = run["summary"]
        if not summary["ground_truth"]:
            raise RuntimeError(f"{data['target']}: no subtask_boundary column, so no segmentation F1")
        return {
            **summary["boundary_score"],
            "rule": summary["segmentation"],
            "tolerance": summary["tolerance"],
            "episodes": summary["n_episodes"],
            "seconds_per_episode": summary["seconds_per_episode"],
            "skill_subtask_nmi": summary.get("skill_subtask_nmi"),  # DIAGNOSTIC: what the skills mean
            "plots": run["plots"],
        }

    return run_stage(root / "segment", compute, {"checkpoint": train["checkpoint"], "demos": data["target"]})


def stage_latency(s: ProtocolSettings, root: Path, data: dict, adapted: dict, n_calls: int = 300) -> dict:
    """select_action of the adapted policy, one environment, CPU, `threads` threads; first 20 calls are warm-up."""

    def compute(stage: Path) -> dict:
        import torch

        from lerobot_maseil.policy.adapt_checkpoint import read_episodes
        from lerobot_maseil.policy.checkpoint import load_checkpoint

        torch.set_num_threads(s.threads)
        policy, preprocessor, _ = load_checkpoint(adapted["checkpoint"], device="cpu")
        demo = preprocessor(dict(read_episodes(data["target"], [0])[0]))
        return {**select_action_latency(policy, demo, n_calls), "threads": s.threads}

    return run_stage(root / "latency", compute, {"checkpoint": adapted["checkpoint"], "n_calls": n_calls})


def select_action_latency(policy, demo: dict, n_calls: int = 300, warmup: int = 20) -> dict:
    """select_action on one environment's observations (a demo replayed), CPU: median and p99 in ms."""
    import torch
    from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

    keys = (OBS_STATE, OBS_ENV_STATE)
    policy.reset()
    times = []
    with torch.no_grad():
        for i in range(n_calls):
            t = i % len(demo["action"])
            batch = {k: demo[k][t : t + 1] for k in keys}
            start = time.perf_counter()
            policy.select_action(batch)
            times.append(time.perf_counter() - start)
    ms = np.asarray(times[warmup:]) * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "calls": len(ms),
    }


def run_target(s: ProtocolSettings, target: str) -> dict:
    root = s.out / s.source / target
    print(f"[{s.source} {target}] data", flush=True)
    data = stage_data(s, target, root)
    print(f"[{s.source} {target}] train ({s.train_steps} steps)", flush=True)
    train = stage_train(s, training_root(s, target), data)
    print(f"[{s.source} {target}] adapt on {s.adapt_demos} demo(s)", flush=True)
    adapted = stage_adapt(s, root, data, train)
    evals = {}
    for switching in s.switching:
        print(f"[{s.source} {target}] lerobot-eval, {switching} switching", flush=True)
        evals[switching] = stage_evaluate(s, target, root, adapted, switching)
    print(f"[{s.source} {target}] segmentation of the target demos", flush=True)
    segment = stage_segment(s, root, data, train)
    latency = stage_latency(s, root, data, adapted)
    return {"data": data, "train": train, "adapt": adapted, "eval": evals, "segment": segment, "latency": latency}


# --- report ---------------------------------------------------------------------------------------------------
def write_report(s: ProtocolSettings, results: dict[str, dict]) -> dict:
    report = relative_paths({"settings": settings_record(s), "targets": results}, s.out)
    write_report_files(s.out / "report", report, markdown_report(s, report["targets"]))
    plot_scores(s.out / "scores.png", s, results)
    return report


def command_line(s: ProtocolSettings) -> str:
    """The command that reproduces this run: every setting that differs from the defaults, except where the
    run folder is (`--out`)."""
    defaults = ProtocolSettings()
    args = [f"--source {s.source}", f"--targets {','.join(s.targets)}"]
    if s.demos_path is not None:
        args.append(f"--demos {s.demos_path}")
    if s.train_config != defaults.train_config:
        args.append(f"--train-config {s.train_config}")
    for name in (
        "play_orders",
        "target_episodes",
        "action_noise",
        "action_label",
        "state_features",
        "train_steps",
        "batch_size",
        "adapt_demos",
        "n_eval_episodes",
        "eval_batch_size",
        "episode_length",
        "seed",
        "threads",
    ):
        if getattr(s, name) != getattr(defaults, name):
            args.append(f"--{name.replace('_', '-')} {getattr(s, name)}")
    if s.target_action_noise is not None:
        args.append(f"--target-action-noise {s.target_action_noise}")
    if s.train_once:
        args.append("--train-once")
    if s.switching != defaults.switching:
        args.append(f"--switching {','.join(s.switching)}")
    args += [f"--policy-override={x}" for x in s.policy_overrides]
    return "lerobot-maseil-kitchen-protocol " + " ".join(args)


def markdown_report(s: ProtocolSettings, results: dict[str, dict]) -> str:
    lines = [
        f"# MASEIL few-shot kitchen protocol ({s.source} demos)",
        "",
        f"`{command_line(s)}`",
        "",
        f"Train {s.train_steps} steps (batch {s.batch_size}, seed {s.seed}) on orders other than the target; adapt "
        f"on {s.adapt_demos} target demo(s), no gradient step; {s.n_eval_episodes} episodes of {s.episode_length} "
        f"steps in `--env.type=franka_kitchen` (init state {s.eval_init_state()}). Score: ordered subtasks done (0-4).",
        "",
        "| target | switching | score mean +- std | all 4 done | subtask 1 / 2 / 3 / 4 done |",
        "|---|---|---|---|---|",
    ]
    for target, r in results.items():
        for switching, e in r["eval"].items():
            rates = " / ".join(f"{x:.0%}" for x in e["prefix_rates"])
            lines.append(
                f"| {target} | {switching} | {e['mean']:.2f} +- {e['std']:.2f} | {e['success_rate']:.0%} | {rates} |"
            )
    lines += [
        "",
        "| target | segmentation F1 (+-10) | precision | recall | skill-subtask NMI | train wall | adaptation | "
        "select_action median / p99 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for target, r in results.items():
        g, lat = r["segment"], r["latency"]
        nmi = g.get("skill_subtask_nmi")  # absent from segment stages finished before it was measured
        lines.append(
            f"| {target} | {g['f1']:.2f} ({g['episodes']} demos) | {g['precision']:.2f} | {g['recall']:.2f} | "
            f"{'-' if nmi is None else f'{nmi:.2f}'} | "
            f"{r['train']['wall_s'] / 60:.1f} min | {r['adapt']['adaptation_wall_time_s'] * 1e3:.0f} ms | "
            f"{lat['median_ms']:.2f} / {lat['p99_ms']:.2f} ms |"
        )
    lines += ["", "Plans (skill ids, r_max per skill):", ""]
    for target, r in results.items():
        lines.append(f"- {target}: skills {r['adapt']['plan_skills']}, r_max {r['adapt']['plan_r_max']}")
    lines += [
        "",
        "Run-length plots of the target demos: "
        + ", ".join(f"`{p}`" for r in results.values() for p in r["segment"]["plots"][:1]),
        "",
    ]
    return "\n".join(lines)


def plot_scores(path: Path, s: ProtocolSettings, results: dict[str, dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = list(results)
    width = 0.8 / len(s.switching)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(targets), 3.2))
    for i, switching in enumerate(s.switching):
        means = [results[t]["eval"][switching]["mean"] for t in targets]
        stds = [results[t]["eval"][switching]["std"] for t in targets]
        ax.bar(np.arange(len(targets)) + i * width, means, width, yerr=stds, capsize=3, label=switching)
    ax.set_xticks(np.arange(len(targets)) + width * (len(s.switching) - 1) / 2, targets)
    ax.set_ylim(0, 4)
    ax.set_ylabel("ordered score (of 4)")
    ax.set_title(f"MASEIL, {s.source} demos, {s.adapt_demos}-shot")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def run_protocol(s: ProtocolSettings) -> dict:
    began = time.perf_counter()
    results = {target: run_target(s, target) for target in s.targets}
    report = write_report(s, results)
    print(f"protocol done in {(time.perf_counter() - began) / 60:.1f} min: {s.out / 'report.md'}")
    return report


def parse_settings(argv: Sequence[str] | None = None) -> ProtocolSettings:
    """The settings of a command line (`command_line` prints one back)."""
    d = ProtocolSettings.__dataclass_fields__
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", choices=SOURCES, default=d["source"].default)
    p.add_argument("--targets", default="MBLS", help="comma-separated named orders, e.g. MBLS,MKSH,MKTL")
    p.add_argument("--out", type=Path, default=d["out"].default)
    p.add_argument("--demos", type=Path, default=None, help="human demos directory")
    ints = (*POSITIVE_SETTINGS, "seed")
    p.add_argument("--train-once", action="store_true", help="one training run for every target, none of them in it")
    for name in ints:
        p.add_argument(f"--{name.replace('_', '-')}", dest=name, type=int, default=d[name].default)
    p.add_argument("--action-noise", type=float, default=d["action_noise"].default)
    p.add_argument(
        "--target-action-noise", type=float, default=None, help="the target demos' (default: --action-noise)"
    )
    p.add_argument("--action-label", choices=("applied", "clean"), default=d["action_label"].default)
    p.add_argument("--state-features", choices=STATE_FEATURES, default=d["state_features"].default)
    p.add_argument("--train-config", type=Path, default=d["train_config"].default)
    p.add_argument("--switching", default=",".join(SWITCHING))
    p.add_argument("--policy-override", action="append", default=[], help="extra lerobot-train argument (repeatable)")
    a = p.parse_args(argv)
    return ProtocolSettings(
        source=a.source,
        targets=tuple(t.strip() for t in a.targets.split(",") if t.strip()),
        out=a.out,
        demos_path=a.demos,
        action_noise=a.action_noise,
        target_action_noise=a.target_action_noise,
        action_label=a.action_label,
        state_features=a.state_features,
        train_config=a.train_config,
        switching=tuple(x.strip() for x in a.switching.split(",") if x.strip()),
        policy_overrides=tuple(a.policy_override),
        train_once=a.train_once,
        **{k: getattr(a, k) for k in ints},
    )


def main(argv: Sequence[str] | None = None) -> dict:
    return run_protocol(parse_settings(argv))


def cli() -> None:
    """The console script: `main` with one-line errors (lerobot_maseil.command_line)."""
    run_command(main, "lerobot-maseil-kitchen-protocol")


if __name__ == "__main__":
    cli()

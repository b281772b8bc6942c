"""The kitchen benchmark: MASEIL against goal-conditioned BC, ACT and diffusion, same data, env and protocol.

    python -m lerobot_maseil.experiments.kitchen_benchmark                      # make bench-kitchen (the full run)
    python -m lerobot_maseil.experiments.kitchen_benchmark --quick --out outputs/bench_kitchen_quick

For every data source (human demos, scripted expert), target order (MBLS, MKSH, MKTL), system and seed:

    data       human: the other named orders' demos (pre-training), the target's demos (adaptation: the first
               `adapt_demos`; held out: the rest); scripted: ONE play set of `play_orders` random feasible
               orders that contains none of the targets (shared by all targets) and `target_episodes`
               expert rollouts of each target. The target demos are split with LeRobot's `split_dataset`.
    pretrain   `lerobot-train` of the system on the pre-training data (wall time recorded).
    adapt      baselines: `lerobot-train --policy.path=<pretrained>` on the adaptation split for
               `finetune_steps` (gradient fine-tuning, LeRobot's default: the new data's normalisation stats);
               MASEIL: `lerobot-maseil-adapt` (segmentation + classification + conjugate updates, no gradient).
    evaluate   `lerobot-eval --env.type=franka_kitchen` of the adapted policy, `n_eval_episodes` x
               `episode_length` steps; MASEIL once per switching rule, and once more per adaptation
               variant (the same checkpoint adapted with other test-time settings, e.g. pieces of 10 steps).
    diagnose   MASEIL only: the same checkpoint adapted to the same demos cut at their ground-truth subtask
               boundaries instead of by the E-step, and evaluated with fixed switching: what segmentation
               costs (a diagnostic that reads labels, never a row of the score table).
    measure    (one at a time, nothing else running) select_action latency on CPU; for the Bayesian
               systems, the action predictive's calibration on the held-out target demos (teacher-forced
               along each demo with the plan's fixed schedule) and the adaptation time of a 5,000-step demo.
    segment    human targets: `lerobot-maseil-segment` of the MASEIL seed-0 checkpoint on all target demos,
               once per segmentation rule: boundary F1 within +-10 steps.

Every stage runs on the stage runner (experiments/stages.py): it writes `result.json` and is skipped when it
exists, so an interrupted run resumes; it records its inputs (command, settings, the paths it reads) and runs
again when they change, and so does every stage that read its output. Independent stages run `jobs` at a time. The report (`kitchen.json`, `kitchen.md`, `kitchen_scores.png` and one run-length plot
per order) is built from the stage results only.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.command_line import run_command
from lerobot_maseil.experiments.kitchen_protocol import (
    DEFAULT_TRAIN_CONFIG,
    SOURCES,
    ProtocolSettings,
    run_kitchen_eval,
    select_action_latency,
    switching_args,
    write_target_demos,
    write_training_data,
)
from lerobot_maseil.experiments.peers import ACT_SMALL, DIFFUSION_SMALL
from lerobot_maseil.experiments.stages import (
    RESULT,
    relative_paths,
    run_adapt,
    run_lerobot_train,
    run_parallel,
    run_segment,
    run_stage,
    settings_record,
    write_report_files,
)
from lerobot_maseil.io_utils import replaced_file, write_text_atomic
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS
from lerobot_maseil.plotting import save_figure

PAPER_TARGETS = ("MBLS", "MKSH", "MKTL")
ORACLE_ADAPT_ARGS = ("--changepoints_column=subtask_boundary",)  # DIAGNOSTIC: the demos cut at their labels
SEGMENTATION_RULES = {  # rule -> lerobot-maseil-segment arguments (the checkpoint's threshold / minimum length)
    "filtered": ("--rule", "filtered"),
    "smoothed": ("--rule", "smoothed"),
    "k_segments": ("--rule", "k_segments", "--k", "4"),
    "map_drop": ("--rule", "map_drop", "--zeta", "5"),
}
ADAPT_STREAM_STEPS = 5000  # the adaptation-time measurement: one demo this long
REPO = Path(__file__).resolve().parents[2]
README_MARKERS = ("<!-- kitchen-benchmark:start -->", "<!-- kitchen-benchmark:end -->")


@dataclass(frozen=True)
class System:
    """One row of the benchmark: how it is trained, adapted and executed."""

    name: str
    train_args: tuple[str, ...]  # lerobot-train arguments that choose the policy and its settings
    pretrain_steps: int
    batch_size: int
    finetune_steps: int = 0  # gradient steps on the adaptation demos (baselines); MASEIL takes none
    switching: tuple[str, ...] = ()  # MASEIL: one evaluation per switching rule
    bayesian: bool = False  # has an action predictive to calibrate
    # MASEIL: more rows from the same pre-trained checkpoint, each adapted again with extra
    # lerobot-maseil-adapt arguments and evaluated with fixed switching: (row suffix, arguments).
    adapt_variants: tuple[tuple[str, tuple[str, ...]], ...] = ()

    @property
    def is_maseil(self) -> bool:
        """MASEIL systems adapt by conjugate updates and are evaluated once per switching rule."""
        return bool(self.switching)


# Step counts are what fits the 3-hour budget of the full run (2 sources x 3 orders x 3 seeds) on this 2-core
# CPU with 2 runs sharing it. Measured there, one thread each, 2 runs at once: MASEIL ~1.4 s per step at
# batch 8 (T = 250 windows; LeRobot's loading of the windows takes ~40% of the CPU), ACT-small ~0.45,
# diffusion-small ~0.3, BC ~0.08 at batch 64; a lerobot-eval of 10 episodes ~55 s, a lerobot-train start
# ~15 s. ACT and diffusion are LeRobot's, unchanged but smaller (experiments/peers.py).
SYSTEMS: dict[str, System] = {
    s.name: s
    for s in (
        System("bc", ("--policy.type=goal_bc",), pretrain_steps=1000, batch_size=64, finetune_steps=200),
        System(
            "act",
            ACT_SMALL,
            pretrain_steps=400,
            batch_size=8,
            finetune_steps=100,
        ),
        System(
            "diffusion",
            DIFFUSION_SMALL,
            pretrain_steps=500,
            batch_size=8,
            finetune_steps=150,
        ),
        System(
            "maseil",
            (f"--config_path={DEFAULT_TRAIN_CONFIG}",),
            pretrain_steps=250,
            batch_size=8,
            switching=("fixed", "closed_loop"),
            bayesian=True,
            adapt_variants=(("fixed, pieces 10", ("--policy.max_plan_step_length=10",)),),
        ),
        System(
            "maseil_n1",
            (f"--config_path={DEFAULT_TRAIN_CONFIG}", "--policy.n_skills=1"),
            pretrain_steps=200,
            batch_size=8,
            switching=("fixed",),
            bayesian=True,
        ),
    )
}
QUICK_SETTINGS = {
    "sources": ("human",),
    "targets": ("MBLS",),
    "seeds": (0,),
    "n_eval_episodes": 3,
    "out": Path("outputs/bench_kitchen_quick"),
    "results_dir": Path("outputs/bench_kitchen_quick/results"),
}
QUICK_STEPS = {"bc": (200, 50), "act": (40, 20), "diffusion": (60, 20), "maseil": (60, 0), "maseil_n1": (60, 0)}


@dataclass
class BenchmarkSettings:
    sources: tuple[str, ...] = SOURCES
    targets: tuple[str, ...] = PAPER_TARGETS
    systems: tuple[str, ...] = tuple(SYSTEMS)
    seeds: tuple[int, ...] = (0, 1, 2)
    out: Path = Path("outputs/bench_kitchen")
    results_dir: Path = REPO / "benchmarks" / "results"
    adapt_demos: int = 5
    n_eval_episodes: int = 10
    episode_length: int = 280
    play_orders: int = 40
    target_episodes: int = 15  # scripted: adapt_demos for adaptation, the rest held out
    action_noise: float = 0.1
    action_label: str = "clean"
    demos_path: Path | None = None
    jobs: int = 2  # stages run at once (each with one thread)
    quick: bool = False
    step_overrides: dict[str, tuple[int, int]] = field(default_factory=dict)  # system -> (pretrain, finetune)

    def __post_init__(self):
        self.sources, self.targets, self.systems = tuple(self.sources), tuple(self.targets), tuple(self.systems)
        self.seeds = tuple(int(x) for x in self.seeds)
        for name, allowed in (("sources", SOURCES), ("targets", tuple(NAMED_TASK_ORDERS)), ("systems", tuple(SYSTEMS))):
            values = getattr(self, name)
            bad = [v for v in values if v not in allowed]
            if bad or not values:
                raise ValueError(f"{name}: expected a non-empty subset of {allowed}, got {values}")
        if not self.seeds:
            raise ValueError("seeds: expected at least one seed")
        for name in ("adapt_demos", "n_eval_episodes", "episode_length", "play_orders", "target_episodes", "jobs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if not 1 <= self.adapt_demos <= 10:
            raise ValueError(f"adapt_demos: expected 1..10 (few-shot), got {self.adapt_demos}")
        if self.target_episodes <= self.adapt_demos:
            raise ValueError(
                f"target_episodes ({self.target_episodes}) must exceed adapt_demos ({self.adapt_demos}): "
                "the rest are the held-out demos"
            )
        for name, (pretrain, finetune) in self.step_overrides.items():
            if name not in SYSTEMS or pretrain < 1 or (finetune < 1 and not SYSTEMS[name].is_maseil):
                raise ValueError(
                    f"step_overrides: {name}={pretrain},{finetune}: expected a system of {tuple(SYSTEMS)}, "
                    ">= 1 pre-training steps and, for a baseline, >= 1 fine-tuning steps"
                )
        self.out = Path(self.out).resolve()
        self.results_dir = Path(self.results_dir).resolve()

    def system(self, name: str) -> System:
        steps = self.step_overrides.get(name) or (QUICK_STEPS[name] if self.quick else None)
        base = SYSTEMS[name]
        if steps is None:
            return base
        return replace(base, pretrain_steps=steps[0], finetune_steps=steps[1] if not base.is_maseil else 0)

    def data_settings(self) -> ProtocolSettings:
        """What the protocol's data writers read (one source at a time)."""
        return ProtocolSettings(
            demos_path=self.demos_path,
            play_orders=self.play_orders,
            seed=0,
            action_noise=self.action_noise,
            action_label=self.action_label,
        )

    @staticmethod
    def init_state(source: str) -> str:
        return "d4rl" if source == "human" else "v1_default"


# --- stages ----------------------------------------------------------------------------------------------
def pretrain_set(source: str, target: str) -> str:
    """Name of the pre-training data of `target`: scripted targets share one play set."""
    return "play" if source == "scripted" else f"without_{target}"


def data_inputs(b: BenchmarkSettings, source: str) -> dict:
    """What a data stage of `source` reads from the settings (the rest is in its own inputs)."""
    if source == "human":
        return {"source": source, "demos_path": b.demos_path}
    return {
        "source": source,
        "play_orders": b.play_orders,
        "action_noise": b.action_noise,
        "action_label": b.action_label,
    }


def stage_data(b: BenchmarkSettings, source: str, name: str, make: Callable[[Path], dict], inputs: dict) -> dict:
    """A dataset written by `make(<stage>/dataset)`; runs again when `inputs` (what `make` reads) change."""

    def compute(stage: Path) -> dict:
        start = time.perf_counter()
        return {**make(stage / "dataset"), "wall_s": time.perf_counter() - start}

    return run_stage(b.out / source / "data" / name, compute, {**data_inputs(b, source), **inputs})


def prepare_target(b: BenchmarkSettings, source: str, target: str) -> dict:
    """The target's demos, then the adaptation / held-out split (LeRobot's split_dataset, own stats each)."""
    s = b.data_settings()
    demos = stage_data(
        b,
        source,
        f"target_{target}",
        lambda out: write_target_demos(out, source, target, s, b.target_episodes),
        {"target": target, "target_episodes": b.target_episodes},
    )

    def split(stage: Path) -> dict:
        from lerobot.datasets import dataset_tools
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        dataset = LeRobotDataset(f"local/{target}", root=demos["target"])
        n = dataset.meta.total_episodes
        if n <= b.adapt_demos:
            raise RuntimeError(f"{source} {target}: {n} demos, need more than adapt_demos = {b.adapt_demos}")
        splits_dir = stage / "splits"
        if splits_dir.exists():
            shutil.rmtree(splits_dir)
        episodes = {"adapt": list(range(b.adapt_demos)), "heldout": list(range(b.adapt_demos, n))}
        dataset_tools.split_dataset(dataset, episodes, output_dir=splits_dir)
        return {"adapt": str(splits_dir / "adapt"), "heldout": str(splits_dir / "heldout"), "n_target_demos": n}

    inputs = {"demos": demos["target"], "adapt_demos": b.adapt_demos}
    return {**demos, **run_stage(b.out / source / "data" / f"split_{target}", split, inputs)}


def stage_pretrain(b: BenchmarkSettings, source: str, trainset: str, data: str, system: System, seed: int) -> dict:
    args = [
        *system.train_args,
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id=local/{source}_{trainset}",
        f"--dataset.root={data}",
        "--wandb.enable=false",
    ]
    return run_stage(
        b.out / source / "pretrain" / trainset / system.name / f"seed{seed}",
        lambda stage: run_lerobot_train(stage, args, system.pretrain_steps, system.batch_size, seed, threads=1),
        {"args": args, "steps": system.pretrain_steps, "batch_size": system.batch_size, "seed": seed},
    )


def cell_dir(b: BenchmarkSettings, source: str, target: str, system: System, seed: int) -> Path:
    return b.out / source / target / system.name / f"seed{seed}"


def stage_adapt(b: BenchmarkSettings, root: Path, target: dict, system: System, pretrained: dict, seed: int) -> dict:
    """Baselines: gradient fine-tuning on the adaptation demos. MASEIL: conjugate adaptation to them."""
    if system.is_maseil:
        return maseil_adapt(b, root / "adapt", target, pretrained)
    args = [
        f"--policy.path={pretrained['checkpoint']}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id=local/{Path(target['adapt']).name}",
        f"--dataset.root={target['adapt']}",
        "--wandb.enable=false",
    ]

    def finetune(stage: Path) -> dict:
        run = run_lerobot_train(
            stage, args, system.finetune_steps, system.batch_size, seed, threads=1, log_name="finetune.log"
        )
        return {
            "checkpoint": run["checkpoint"],
            "kind": "finetune",
            "steps": run["steps"],
            "adapt_s": run["wall_s"],
            "last_log": run["last_log"],
        }

    inputs = {"args": args, "steps": system.finetune_steps, "batch_size": system.batch_size, "seed": seed}
    return run_stage(root / "adapt", finetune, inputs)


def maseil_adapt(
    b: BenchmarkSettings, stage: Path, target: dict, pretrained: dict, extra_args: Sequence[str] = ()
) -> dict:
    """`lerobot-maseil-adapt` on the adaptation demos into `stage/checkpoint`."""

    def conjugate(stage: Path) -> dict:
        record = run_adapt(stage, pretrained["checkpoint"], target["adapt"], b.adapt_demos, 1, extra_args)
        return {
            "checkpoint": record["checkpoint"],
            "kind": "conjugate",
            "cli_wall_s": record["cli_wall_s"],
            "adapt_s": record["adaptation_wall_time_s"],
            "plan_skills": record["plan_skills"],
            "plan_r_max": record["plan_r_max"],
        }

    inputs = {
        "checkpoint": pretrained["checkpoint"],
        "demos": target["adapt"],
        "n_demos": b.adapt_demos,
        "args": list(extra_args),
    }
    return run_stage(stage, conjugate, inputs)


def stage_readapt(
    b: BenchmarkSettings,
    root: Path,
    source: str,
    target: str,
    demos: dict,
    pretrained: dict,
    seed: int,
    extra_args: Sequence[str],
    adapt_stage: str,
    eval_stage: str,
) -> dict:
    """A MASEIL cell's checkpoint adapted again with extra `lerobot-maseil-adapt` arguments into
    `root/adapt_stage`, then evaluated with fixed switching into `root/eval_stage`: {"adapt", "eval"}."""
    adapted = maseil_adapt(b, root / adapt_stage, demos, pretrained, extra_args)
    return {"adapt": adapted, "eval": stage_evaluate(b, root, source, target, adapted, seed, "fixed", eval_stage)}


def stage_evaluate(
    b: BenchmarkSettings,
    root: Path,
    source: str,
    target: str,
    adapted: dict,
    seed: int,
    switching: str | None,
    name: str | None = None,
) -> dict:
    policy_args = switching_args(switching, ProtocolSettings().closed_loop_args) if switching else []

    def evaluate(stage: Path) -> dict:
        result = run_kitchen_eval(
            stage,
            adapted["checkpoint"],
            policy_args,
            target,
            b.init_state(source),
            b.episode_length,
            b.n_eval_episodes,
            b.n_eval_episodes,  # one batch of envs (stages.run_lerobot_eval)
            seed,
            threads=1,
        )
        return {"switching": switching, **result}

    inputs = {
        "checkpoint": adapted["checkpoint"],
        "policy_args": policy_args,
        "target": target,
        "init_state": b.init_state(source),
        "episode_length": b.episode_length,
        "n_episodes": b.n_eval_episodes,
        "seed": seed,
    }
    return run_stage(root / (name or f"eval_{switching or 'policy'}"), evaluate, inputs)


def stage_segment(b: BenchmarkSettings, target: str, demos: dict, checkpoint: str, rule: str) -> dict:
    args = [*SEGMENTATION_RULES[rule], "--plots=1"]

    def segment(stage: Path) -> dict:
        run = run_segment(stage, checkpoint, demos["target"], 1, args)
        summary = run["summary"]
        return {
            **summary["boundary_score"],
            "rule": summary["segmentation"],
            "episodes": summary["n_episodes"],
            "plots": run["plots"],
            "wall_s": run["wall_s"],
        }

    inputs = {"checkpoint": checkpoint, "demos": demos["target"], "args": args}
    return run_stage(b.out / "human" / "segmentation" / target / rule, segment, inputs)


# --- measurements (in process, one at a time) ------------------------------------------------------------
def load_policy(checkpoint: str | Path):
    """(policy, preprocessor) on the CPU of any checkpoint the benchmark runs (MASEIL or a baseline)."""
    import lerobot_maseil.baselines  # noqa: F401  (registers goal_bc's config, which read_config must know)
    from lerobot_maseil.policy.checkpoint import load_checkpoint

    policy, preprocessor, _ = load_checkpoint(checkpoint, policy_type=None, device="cpu")
    return policy, preprocessor


def normalised_demos(preprocessor, dataset_root: str) -> list[dict]:
    """Episodes of a dataset as dicts of normalised (T, d) tensors (state, environment state, action)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_maseil.policy.adapt_checkpoint import read_episodes

    total = LeRobotDatasetMetadata(f"local/{Path(dataset_root).name}", root=dataset_root).total_episodes
    episodes = list(range(total))
    demos = []
    for start in range(0, len(episodes), 10):  # read_episodes reads at most 10 at once
        demos += [preprocessor(dict(ep)) for ep in read_episodes(dataset_root, episodes[start : start + 10])]
    return demos


CALIBRATION_LEVELS = tuple(round(0.1 * k, 1) for k in range(1, 10))


def calibration_metrics(y, mean, var) -> dict:
    """Calibration of diagonal Gaussian predictives N(mean, var) of targets y, each (steps, d).

    NLL per step (summed over dimensions); coverage of the central p-intervals, p = 0.1..0.9, pooled over
    steps and dimensions; expected calibration error = mean over p of |coverage - p|."""
    import torch

    from lerobot_maseil.bayes import alpaca

    y, mean, var = (torch.as_tensor(x, dtype=torch.float64) for x in (y, mean, var))
    if not (y.shape == mean.shape == var.shape) or y.ndim != 2:
        raise ValueError(f"y, mean, var: expected three (steps, d) tensors, got {y.shape}, {mean.shape}, {var.shape}")
    if not bool((var > 0).all()):
        raise ValueError("var: expected > 0 everywhere")
    z = ((y - mean) / var.sqrt()).abs()
    normal = torch.distributions.Normal(torch.tensor(0.0, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64))
    coverage = {
        p: float((z <= normal.icdf(torch.tensor((1 + p) / 2, dtype=torch.float64))).double().mean())
        for p in CALIBRATION_LEVELS
    }
    return {
        "nll_per_step": float(-alpaca.gaussian_log_prob(y, mean, var).mean()),
        "coverage": {str(p): c for p, c in coverage.items()},
        "coverage_90": coverage[0.9],
        "ece": float(np.mean([abs(c - p) for p, c in coverage.items()])),
        "steps": int(y.shape[0]),
    }


def action_calibration(policy, demos: Sequence[dict]) -> dict:
    """`calibration_metrics` of the adapted MASEIL action predictive on held-out demos (normalised actions).
    Teacher-forced: at every demo step the plan's active head (fixed r_max schedule) gives N(mean, var)."""
    import torch

    keys = (OBS_STATE, OBS_ENV_STATE)
    means, variances = [], []
    for demo in demos:
        policy.reset()
        for t in range(len(demo["action"])):
            batch = {k: demo[k][t : t + 1] for k in keys}
            mean, var = policy.action_predictive(batch)
            policy.select_action(batch)
            means.append(mean[0])
            variances.append(var[0])
    y = torch.cat([d["action"] for d in demos])
    return {**calibration_metrics(y, torch.stack(means), torch.stack(variances)), "demos": len(demos)}


def adaptation_time_long_demo(checkpoint: str, demos: Sequence[dict], steps: int = ADAPT_STREAM_STEPS) -> dict:
    """Wall time of MASEIL's whole adaptation (segment + classify + condition) on one `steps`-step demo made by
    concatenating target demos (same order, so the same goal) on the pre-trained checkpoint."""
    import torch

    from lerobot_maseil.policy import adapt

    policy, _ = load_policy(checkpoint)
    reps = math.ceil(steps / sum(len(d["action"]) for d in demos))
    stream = {k: torch.cat([d[k] for d in demos] * reps)[:steps] for k in (OBS_STATE, OBS_ENV_STATE, ACTION)}
    observations = {k: stream[k] for k in (OBS_STATE, OBS_ENV_STATE)}
    start = time.perf_counter()
    plan = adapt(policy, observations, stream["action"])
    return {"steps": steps, "adapt_s": time.perf_counter() - start, "plan_steps": int(plan.skills.shape[0])}


def stage_measure(
    b: BenchmarkSettings, root: Path, target: dict, system: System, pretrained: dict, adapted: dict
) -> dict:

    def measure(stage: Path) -> dict:
        start = time.perf_counter()
        policy, preprocessor = load_policy(adapted["checkpoint"])
        heldout = normalised_demos(preprocessor, target["heldout"])
        result = {
            "latency": select_action_latency(policy, heldout[0]),
            "parameters": int(sum(p.numel() for p in policy.parameters())),
        }
        if system.bayesian:
            result["calibration"] = action_calibration(policy, heldout)
            result["long_demo_adaptation"] = adaptation_time_long_demo(pretrained["checkpoint"], heldout)
        return {**result, "wall_s": time.perf_counter() - start}

    inputs = {
        "checkpoint": adapted["checkpoint"],
        "pretrained": pretrained["checkpoint"],
        "heldout": target["heldout"],
        "bayesian": system.bayesian,
    }
    return run_stage(root / "measure", measure, inputs)


# --- orchestration -------------------------------------------------------------------------------------------
def run_benchmark(b: BenchmarkSettings) -> dict:
    import torch

    torch.set_num_threads(1)
    began = time.perf_counter()
    s = b.data_settings()
    print(f"[bench] data: {b.sources} x {b.targets}", flush=True)
    data_tasks, keys = [], []
    for source in b.sources:
        sets = sorted({pretrain_set(source, t) for t in b.targets})
        for trainset in sets:
            excluded = list(b.targets) if trainset == "play" else [trainset.removeprefix("without_")]
            data_tasks.append(
                lambda source=source, trainset=trainset, excluded=excluded: stage_data(
                    b,
                    source,
                    f"train_{trainset}",
                    lambda out: write_training_data(out, source, excluded, s),
                    {"excluded": excluded},
                )
            )
            keys.append(("train", source, trainset))
        for target in b.targets:
            data_tasks.append(lambda source=source, target=target: prepare_target(b, source, target))
            keys.append(("target", source, target))
    # In process and one at a time: LeRobot's dataset writer is not safe in threads (a concurrent first import
    # of an optional decoder inside `datasets` failed and stopped a run).
    data = dict(zip(keys, [task() for task in data_tasks]))

    systems = [b.system(name) for name in b.systems]
    # Longest first, so that the pool's last minutes are not one long job alone.
    pre_keys = sorted(
        {
            (source, pretrain_set(source, t), system.name, seed)
            for source in b.sources
            for t in b.targets
            for system in systems
            for seed in b.seeds
        },
        key=lambda k: -b.system(k[2]).pretrain_steps * (8 if b.system(k[2]).is_maseil else 1),
    )
    print(f"[bench] pretrain: {len(pre_keys)} runs", flush=True)
    pre = dict(
        zip(
            pre_keys,
            run_parallel(
                b.jobs,
                [
                    lambda k=k: stage_pretrain(
                        b, k[0], k[1], data[("train", k[0], k[1])]["train"], b.system(k[2]), k[3]
                    )
                    for k in pre_keys
                ],
            ),
        )
    )

    cells = [
        (source, target, system, seed)
        for source in b.sources
        for target in b.targets
        for system in systems
        for seed in b.seeds
    ]

    def adapt_and_evaluate(source: str, target: str, system: System, seed: int) -> dict:
        root = cell_dir(b, source, target, system, seed)
        pretrained = pre[(source, pretrain_set(source, target), system.name, seed)]
        adapted = stage_adapt(b, root, data[("target", source, target)], system, pretrained, seed)
        evals = {
            rule or "policy": stage_evaluate(b, root, source, target, adapted, seed, rule)
            for rule in (system.switching or (None,))
        }
        return {"pretrain": pretrained, "adapt": adapted, "eval": evals}

    def readapt(cell: tuple, args: Sequence[str], adapt_stage: str, eval_stage: str) -> dict:
        source, target, system, seed = cell
        pretrained = pre[(source, pretrain_set(source, target), system.name, seed)]
        target_data = data[("target", source, target)]
        return stage_readapt(
            b, cell_dir(b, *cell), source, target, target_data, pretrained, seed, args, adapt_stage, eval_stage
        )

    # Every chain below needs only its pre-trained checkpoint, so all run in one pool: a cell's re-adaptations
    # and diagnosis beside its own evaluations, not after every cell's.
    chains: dict[tuple, Callable[[], dict]] = {("cell", c): lambda c=c: adapt_and_evaluate(*c) for c in cells}
    for c in cells:
        for variant, args in c[2].adapt_variants:
            slug = re.sub(r"\W+", "_", variant)
            chains[("variant", c, variant)] = lambda c=c, a=args, slug=slug: readapt(
                c, a, f"adapt_{slug}", f"eval_{slug}"
            )
    oracle_cells = [c for c in cells if c[2].name == "maseil"]
    # Diagnosis of what segmentation costs: each MASEIL checkpoint adapted to the same demos cut at their
    # ground-truth subtask boundaries instead of by the E-step, fixed switching. Not a row of the table: it
    # reads labels at test time.
    for c in oracle_cells:
        chains[("oracle", c)] = lambda c=c: readapt(c, ORACLE_ADAPT_ARGS, "adapt_oracle", "eval_oracle_fixed")
    seg_keys = (
        [(t, rule) for t in b.targets for rule in SEGMENTATION_RULES]
        if "human" in b.sources and "maseil" in b.systems
        else []
    )
    for t, rule in seg_keys:
        checkpoint = pre[("human", pretrain_set("human", t), "maseil", b.seeds[0])]["checkpoint"]
        chains[("segment", t, rule)] = lambda t=t, r=rule, ck=checkpoint: stage_segment(
            b, t, data[("target", "human", t)], ck, r
        )
    print(
        f"[bench] adapt + lerobot-eval: {len(cells)} cells, {len(chains) - len(cells) - len(seg_keys)} "
        f"re-adaptations (variants, ground-truth boundary diagnosis), {len(seg_keys)} segmentation runs",
        flush=True,
    )
    done = dict(zip(chains, run_parallel(b.jobs, list(chains.values()))))
    results = {c: done[("cell", c)] for c in cells}
    for c in cells:
        for variant, _ in c[2].adapt_variants:
            results[c]["eval"][variant] = done[("variant", c, variant)]["eval"]
    for c in oracle_cells:
        results[c]["oracle"] = done[("oracle", c)]
    segmentation = {f"{t}/{rule}": done[("segment", t, rule)] for t, rule in seg_keys}

    print("[bench] measurements (latency, calibration, 5,000-step adaptation), one at a time", flush=True)
    for cell, r in results.items():
        source, target, system, seed = cell
        if seed == b.seeds[0]:
            r["measure"] = stage_measure(
                b, cell_dir(b, *cell), data[("target", source, target)], system, r["pretrain"], r["adapt"]
            )
    report = write_report(b, data, results, segmentation, time.perf_counter() - began)
    print(f"[bench] done in {(time.perf_counter() - began) / 60:.1f} min: {b.results_dir / report_name(b)}.md")
    return report


# --- report ----------------------------------------------------------------------------------------------------
def report_name(b: BenchmarkSettings) -> str:
    return "kitchen_quick" if b.quick else "kitchen"


def row_name(system: System, switching: str) -> str:
    return system.name if switching == "policy" else f"{system.name} ({switching})"


def aggregate(results: dict, b: BenchmarkSettings) -> dict:
    """Per (source, system row, target): scores over seeds x episodes, seed means, prefix rates, timings."""
    table: dict = {}
    for (source, target, system, _seed), r in results.items():
        for switching, e in r["eval"].items():
            entry = (
                table.setdefault(source, {})
                .setdefault(row_name(system, switching), {})
                .setdefault(target, {"scores": [], "seed_means": [], "prefix": [], "pretrain_s": [], "adapt_s": []})
            )
            entry["scores"] += e["scores"]
            entry["seed_means"].append(e["mean"])
            entry["prefix"].append(e["prefix_rates"])
            entry["pretrain_s"].append(r["pretrain"]["wall_s"])
            entry["adapt_s"].append(r["adapt"]["adapt_s"])
    for rows in table.values():
        for targets in rows.values():
            for entry in targets.values():
                x = np.asarray(entry["scores"])
                entry.update(
                    mean=float(x.mean()),
                    std=float(x.std()),
                    seed_std=float(np.std(entry["seed_means"])),
                    prefix_rates=np.mean(entry["prefix"], 0).tolist(),
                    n=len(x),
                )
    return table


def write_report(b: BenchmarkSettings, data: dict, results: dict, segmentation: dict, wall_s: float) -> dict:
    table = aggregate(results, b)
    cells = {f"{source}/{target}/{system.name}/seed{seed}": r for (source, target, system, seed), r in results.items()}
    systems = {name: asdict(b.system(name)) for name in b.systems}
    report = {
        "settings": settings_record(b),
        "systems": systems,
        "scores": table,
        "segmentation": segmentation,
        "cells": cells,
        "data": {"/".join(k): v for k, v in data.items()},
        "wall_s": wall_s,
    }
    report |= stage_times(b.out)
    report = relative_paths(report, b.out)
    b.results_dir.mkdir(parents=True, exist_ok=True)
    name = report_name(b)
    plots = copy_run_length_plots(b, segmentation, name)
    plot_scores(b.results_dir / f"{name}_scores.png", b, table)
    text = markdown(b, report, plots)
    write_report_files(b.results_dir / name, report, text)
    if not b.quick and b.results_dir == BenchmarkSettings().results_dir:
        update_readme(REPO / "README.md", text)
    return report


def stage_times(out: Path) -> dict:
    """From the stage result files: their summed wall time, and the time during which at least one stage
    was running (the union of their intervals: the run's wall time without the gaps between invocations,
    so a run resumed hours later is not charged for the pause)."""
    walls, intervals = 0.0, []
    for path in out.rglob(RESULT):
        r = json.loads(path.read_text())
        wall = float(r.get("wall_s", r.get("cli_wall_s", r.get("adapt_s", 0.0))))
        walls += wall
        end = path.stat().st_mtime
        intervals.append((end - wall, end))
    return {"stage_job_s": walls, "stage_wall_s": busy_time(intervals)}


def busy_time(intervals: Sequence[tuple[float, float]]) -> float:
    """Length of the union of (start, end) intervals."""
    total, reach = 0.0, -math.inf
    for start, end in sorted(intervals):
        if end > reach:
            total += end - max(start, reach)
            reach = end
    return total


def update_readme(readme: Path, report_md: str) -> None:
    """The README's benchmark block is the report's command and score table, copied here, never typed."""
    start, end = README_MARKERS
    text = readme.read_text()
    if start not in text or end not in text:
        return
    lines = report_md.splitlines()
    table_start = next(i for i, line in enumerate(lines) if line.startswith("| source | system |"))
    table_end = next(i for i in range(table_start, len(lines)) if not lines[i].startswith("|"))
    block = "\n".join([lines[2], "", *lines[table_start:table_end]])
    head, rest = text.split(start, 1)
    write_text_atomic(readme, f"{head}{start}\n{block}\n{end}{rest.split(end, 1)[1]}")


def copy_run_length_plots(b: BenchmarkSettings, segmentation: dict, name: str) -> list[str]:
    """One run-length belief plot per target order (smoothed rule, first target demo) beside the report."""
    copied = []
    for target in b.targets:
        entry = segmentation.get(f"{target}/smoothed")
        if not entry or not entry["plots"]:
            continue
        dest = b.results_dir / f"{name}_runlength_{target}.png"
        source = Path(entry["plots"][0])
        source = source if source.is_absolute() else b.out / source
        with replaced_file(dest, suffix=".png") as tmp:
            shutil.copyfile(source, tmp)
        copied.append(dest.name)
    return copied


def command_line(b: BenchmarkSettings) -> str:
    defaults = BenchmarkSettings(**(QUICK_SETTINGS if b.quick else {}), quick=b.quick)
    args = ["--quick"] if b.quick else []
    for name in ("sources", "targets", "systems", "seeds"):
        if getattr(b, name) != getattr(defaults, name):
            args.append(f"--{name} {','.join(str(x) for x in getattr(b, name))}")
    for name in ("adapt_demos", "n_eval_episodes", "episode_length", "play_orders", "target_episodes", "jobs"):
        if getattr(b, name) != getattr(defaults, name):
            args.append(f"--{name.replace('_', '-')} {getattr(b, name)}")
    args += [f"--steps {k}={p},{f}" for k, (p, f) in b.step_overrides.items()]
    if b.demos_path is not None:
        args.append(f"--demos {b.demos_path}")
    return " ".join(["python -m lerobot_maseil.experiments.kitchen_benchmark", *args])


def diagnosis_lines(b: BenchmarkSettings, cells: dict) -> list[str]:
    """MASEIL (fixed) adapted at the E-step's cuts vs at the ground-truth subtask boundaries, same checkpoints
    and demos: the score gap is what segmentation costs; what is left below 4 is the rest of the pipeline."""
    rows = {}
    for key, r in cells.items():
        if "oracle" not in r:
            continue
        source, target = key.split("/")[:2]
        entry = rows.setdefault(
            (source, target),
            {"moca": [], "truth": [], "moca_k": [], "truth_k": [], "moca_prefix": [], "truth_prefix": []},
        )
        for name, adapted, evaluated in (
            ("moca", r["adapt"], r["eval"]["fixed"]),
            ("truth", r["oracle"]["adapt"], r["oracle"]["eval"]),
        ):
            entry[name] += evaluated["scores"]
            entry[f"{name}_k"].append(len(adapted["plan_skills"]))
            entry[f"{name}_prefix"].append(evaluated["prefix_rates"])
    if not rows:
        return []
    lines = [
        "",
        "Diagnosis: MASEIL (fixed switching) adapted to the same demos with the same checkpoints, cut by "
        "its E-step (the method) or at the ground-truth subtask boundaries (reads labels: a diagnostic, not a "
        "system). Score mean +- std over episodes and seeds; plan steps: mean over seeds; prefix rates as above:",
        "",
        "| source | target | E-step cuts | plan steps | prefix | true cuts | plan steps | prefix |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (source, target), e in rows.items():
        cols = []
        for name in ("moca", "truth"):
            x = np.asarray(e[name])
            prefix = " / ".join(f"{v:.0%}" for v in np.mean(e[f"{name}_prefix"], 0))
            cols += [f"{x.mean():.2f} +- {x.std():.2f}", f"{np.mean(e[f'{name}_k']):.1f}", prefix]
        lines.append(f"| {source} | {target} | " + " | ".join(cols) + " |")
    return lines


def markdown(b: BenchmarkSettings, report: dict, plots: list[str]) -> str:
    table, cells = report["scores"], report["cells"]
    lines = [
        "# Kitchen benchmark: MASEIL vs goal-conditioned BC, ACT and diffusion" + (" (quick mode)" if b.quick else ""),
        "",
        f"`{command_line(b)}`",
        "",
        f"Wall time: {report['stage_wall_s'] / 60:.0f} min with stages running ({b.jobs} at a time, 1 thread each, "
        "pauses between resumed invocations not counted) on this "
        f"machine (sum over stages: {report['stage_job_s'] / 60:.0f} min; the last invocation took "
        f"{report['wall_s'] / 60:.0f} min, resumed stages not counted).",
        "",
        f"Pre-train on demos without the target order; adapt on {b.adapt_demos} target demos (MASEIL: conjugate "
        f"updates, no gradient; baselines: gradient fine-tuning); {b.n_eval_episodes} lerobot-eval episodes of "
        f"{b.episode_length} steps per seed, seeds {list(b.seeds)}. Score: ordered subtasks done (0-4), "
        "mean +- std over all episodes of all seeds (seed-to-seed std of the means in brackets).",
        "",
        "| source | system | " + " | ".join(b.targets) + " |",
        "|---|---|" + "---|" * len(b.targets),
    ]
    for source, rows in table.items():
        for row, targets in rows.items():
            vals = [
                f"{targets[t]['mean']:.2f} +- {targets[t]['std']:.2f} ({targets[t]['seed_std']:.2f})"
                if t in targets
                else "-"
                for t in b.targets
            ]
            lines.append(f"| {source} | {row} | " + " | ".join(vals) + " |")
    lines += [
        "",
        "Subtasks done in order (share of episodes with the first 1 / 2 / 3 / 4 subtasks done):",
        "",
        "| source | system | " + " | ".join(b.targets) + " |",
        "|---|---|" + "---|" * len(b.targets),
    ]
    for source, rows in table.items():
        for row, targets in rows.items():
            vals = [
                " / ".join(f"{x:.0%}" for x in targets[t]["prefix_rates"]) if t in targets else "-" for t in b.targets
            ]
            lines.append(f"| {source} | {row} | " + " | ".join(vals) + " |")
    lines += diagnosis_lines(b, cells)
    lines += [
        "",
        "Cost per system (pre-training wall time: mean over runs of each seed, seeds in order; adaptation "
        "wall time: mean over runs; 1 thread each, "
        f"{b.jobs} runs sharing the CPU; adaptation: MASEIL's segmentation + classification + conditioning as "
        "timed inside lerobot-maseil-adapt, the baselines' whole lerobot-train fine-tuning run, start-up "
        f"included; latency (one environment, CPU) and parameters: seed {b.seeds[0]}, mean over targets):",
        "",
        "| system | pre-train steps x batch | pre-train wall per seed | adaptation | adaptation wall (5 demos) | "
        f"adaptation of a {ADAPT_STREAM_STEPS}-step demo | select_action median / p99 / mean | parameters |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in b.systems:
        system = b.system(name)
        mine = [r for k, r in cells.items() if k.split("/")[2] == name]
        measured = [r["measure"] for r in mine if "measure" in r]
        by_seed = {}
        for k, r in cells.items():
            if k.split("/")[2] == name:
                by_seed.setdefault(k.split("/")[3], []).append(r["pretrain"]["wall_s"] / 60)
        pre = " / ".join(f"{np.mean(v):.1f}" for _, v in sorted(by_seed.items(), key=lambda kv: int(kv[0][4:])))
        adapt_s = np.mean([r["adapt"]["adapt_s"] for r in mine])
        # Step counts as the stage results record them (what ran), not as the settings now say.
        steps = sorted({(r["pretrain"]["steps"], r["pretrain"]["batch_size"]) for r in mine})
        finetune = sorted({r["adapt"]["steps"] for r in mine if "steps" in r["adapt"]})
        how = "conjugate (no gradient)" if system.is_maseil else f"{'/'.join(map(str, finetune))} fine-tuning steps"
        long = [m["long_demo_adaptation"]["adapt_s"] for m in measured if "long_demo_adaptation" in m]
        long_text = f"{np.mean(long):.2f} s" if long else "n/a (gradient fine-tuning)"
        lat = " / ".join(
            f"{np.mean([m['latency'][k] for m in measured]):.2f}" for k in ("median_ms", "p99_ms", "mean_ms")
        )
        lat = f"{lat} ms" if measured else "-"
        params = f"{np.mean([m['parameters'] for m in measured]) / 1e6:.2f}M" if measured else "-"
        lines.append(
            f"| {name} | {', '.join(f'{n} x {bs}' for n, bs in steps)} | {pre} min | {how} | "
            f"{adapt_s:.2f} s | {long_text} | {lat} | {params} |"
        )
    calib = [(k, r["measure"]["calibration"]) for k, r in cells.items() if "calibration" in r.get("measure", {})]
    if calib:
        lines += [
            "",
            "Calibration of the action predictive on the held-out target demos (normalised actions, "
            "teacher-forced; ECE over central intervals 10-90%):",
            "",
            "| cell | NLL / step | 90% interval coverage | ECE | steps |",
            "|---|---|---|---|---|",
        ]
        for k, c in calib:
            lines.append(f"| {k} | {c['nll_per_step']:.2f} | {c['coverage_90']:.2f} | {c['ece']:.3f} | {c['steps']} |")
    seg = report["segmentation"]
    if seg:
        lines += [
            "",
            f"Segmentation of the human target demos (none trained on) by the MASEIL seed-{b.seeds[0]} "
            "checkpoint: boundary F1 within +-10 steps (precision / recall):",
            "",
            "| rule | " + " | ".join(b.targets) + " |",
            "|---|" + "---|" * len(b.targets),
        ]
        for rule in SEGMENTATION_RULES:
            vals = [
                f"{seg[f'{t}/{rule}']['f1']:.2f} ({seg[f'{t}/{rule}']['precision']:.2f} / "
                f"{seg[f'{t}/{rule}']['recall']:.2f})"
                for t in b.targets
            ]
            lines.append(f"| {' '.join([rule, *SEGMENTATION_RULES[rule][2:]])} | " + " | ".join(vals) + " |")
    lines += ["", "Systems (lerobot-train arguments):", ""]
    for name in b.systems:
        system = b.system(name)
        lines.append(
            f"- {name}: `{' '.join(a.split('/')[-1] if a.startswith('--config_path') else a for a in system.train_args)}`"
            + ("" if system.is_maseil else ", then fine-tuned (steps above)")
        )
    lines += [
        "",
        f"Scores: `{report_name(b)}_scores.png`."
        + (" Run-length beliefs: " + ", ".join(f"`{p}`" for p in plots) + "." if plots else ""),
        "",
    ]
    return "\n".join(lines)


def plot_scores(path: Path, b: BenchmarkSettings, table: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sources = list(table)
    fig, axes = plt.subplots(
        1, len(sources), figsize=(1.5 + 3.2 * len(b.targets) * len(sources) / 2, 3.4), squeeze=False
    )
    for ax, source in zip(axes[0], sources):
        rows = list(table[source])
        width = 0.8 / len(rows)
        for i, row in enumerate(rows):
            means = [table[source][row].get(t, {}).get("mean", 0.0) for t in b.targets]
            stds = [table[source][row].get(t, {}).get("seed_std", 0.0) for t in b.targets]
            ax.bar(np.arange(len(b.targets)) + i * width, means, width, yerr=stds, capsize=2, label=row)
        ax.set_xticks(np.arange(len(b.targets)) + width * (len(rows) - 1) / 2, b.targets)
        ax.set_ylim(0, 4)
        ax.set_title(f"{source} demos")
        ax.set_ylabel("ordered score (of 4)")
    axes[0][-1].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{b.adapt_demos}-shot kitchen benchmark (error bars: seed-to-seed std)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def _csv(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def parse_settings(argv: Sequence[str] | None = None) -> BenchmarkSettings:
    """The settings of a command line (`command_line` prints one back)."""
    d = BenchmarkSettings.__dataclass_fields__
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny step counts, human MBLS, seed 0, 3 episodes (<= 15 min)")
    p.add_argument("--sources", default=None)
    p.add_argument("--targets", default=None)
    p.add_argument("--systems", default=None)
    p.add_argument("--seeds", default=None)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--results-dir", type=Path, default=None, help="default: benchmarks/results")
    p.add_argument("--demos", type=Path, default=None, help="human demos directory")
    for name in ("adapt_demos", "n_eval_episodes", "episode_length", "play_orders", "target_episodes", "jobs"):
        p.add_argument(f"--{name.replace('_', '-')}", dest=name, type=int, default=None)
    p.add_argument(
        "--steps",
        action="append",
        default=[],
        metavar="SYSTEM=PRETRAIN,FINETUNE",
        help="step counts of one system (repeatable), e.g. act=400,100",
    )
    a = p.parse_args(argv)
    quick = QUICK_SETTINGS if a.quick else {}
    kwargs = {**quick, "quick": a.quick, "demos_path": a.demos}
    for name in ("sources", "targets", "systems"):
        if getattr(a, name) is not None:
            kwargs[name] = _csv(getattr(a, name))
    if a.seeds is not None:
        kwargs["seeds"] = tuple(int(x) for x in _csv(a.seeds))
    for name in (
        "out",
        "results_dir",
        "adapt_demos",
        "n_eval_episodes",
        "episode_length",
        "play_orders",
        "target_episodes",
        "jobs",
    ):
        if getattr(a, name) is not None:
            kwargs[name] = getattr(a, name)
    overrides = {}
    for text in a.steps:
        name, _, counts = text.partition("=")
        parts = counts.split(",")
        if name not in SYSTEMS or len(parts) != 2 or not all(x.strip().isdigit() for x in parts):
            raise SystemExit(
                f"--steps: expected SYSTEM=PRETRAIN,FINETUNE with SYSTEM in {tuple(SYSTEMS)}, got {text!r}"
            )
        overrides[name] = tuple(int(x) for x in parts)
    kwargs["step_overrides"] = overrides
    return BenchmarkSettings(**{k: v for k, v in kwargs.items() if k in d})


def main(argv: Sequence[str] | None = None) -> dict:
    return run_benchmark(parse_settings(argv))


def cli() -> None:
    """The console script: `main` with one-line errors (lerobot_maseil.command_line)."""
    run_command(main, "lerobot-maseil-kitchen-benchmark")


if __name__ == "__main__":
    cli()

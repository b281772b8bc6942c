"""PushT, the second environment (issue 20): MASEIL against LeRobot's ACT and diffusion on the same demos.

    python -m lerobot_maseil.experiments.pusht             # make bench-pusht
    python -m lerobot_maseil.experiments.pusht --quick     # tiny steps and episodes: what the test runs

Every system trains with `lerobot-train` on the same scripted demos for the same steps and batch, and is
evaluated with `lerobot-eval --env.type=pusht --env.obs_type=environment_state_agent_pos` on the same reset
seeds; the report states each system's training wall beside its score, so that equal steps can be read as
minutes. Stages (resumable, `experiments/stages.py`) under --out:

    data             the expert's demos (`lerobot_maseil/pusht/dataset.py`): `train_episodes` from reset seeds
                     `seed`, seed + 1, ... for training; `adapt_demos` from seeds ADAPT_SEED_OFFSET + seed ...
                     (never trained on) for MASEIL's adaptation and the segmentation check
    <seed>/train/<system>   lerobot-train
    <seed>/adapt     lerobot-maseil-adapt of MASEIL on the adaptation demos (conjugate updates, no gradient)
    <seed>/eval/<system>    lerobot-eval, `n_eval_episodes` from reset seed EVAL_SEED_OFFSET + seed
    <seed>/segment   lerobot-maseil-segment of the adaptation demos: boundary F1 against the expert's own
                     approach / push switches and skill-subtask NMI (DIAGNOSTIC: the expert's skill labels
                     measure, nothing trains on them)

PushT is one task, so MASEIL's "new task" here is new start states: its plan comes from demos the training
never saw. ACT and diffusion see the training demos only; the five adaptation demos would be 10% more data.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lerobot_maseil.command_line import run_command
from lerobot_maseil.experiments.peers import ACT_SMALL, DIFFUSION_SMALL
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
from lerobot_maseil.pusht.dataset import EPISODE_LENGTH, OBS_TYPE, make_pusht_env, record, rollout

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "train_maseil_pusht.json"
ADAPT_SEED_OFFSET = 100_000  # reset seeds of the adaptation demos: far from every training demo's
EVAL_SEED_OFFSET = 1_000  # lerobot-eval's reset seeds (seed, seed + 1, ... per episode): no demo starts there
# Boundary match window of the segmentation check: the expert's approach and push segments last ~5-15 steps.
TOLERANCE = 3
SUCCESS_COVERAGE = 0.95  # gym-pusht's success threshold on the block's overlap with its goal

# MASEIL and LeRobot's own policies at the kitchen benchmark's sizes; dataset and device flags are the experiment's.
SYSTEMS: dict[str, tuple[str, ...]] = {
    "maseil": (f"--config_path={CONFIG}",),
    "act": ACT_SMALL,
    "diffusion": DIFFUSION_SMALL,
}
# The integer settings of the command line (and of the command a report prints).
INT_FLAGS = (
    "train_episodes",
    "adapt_demos",
    "train_steps",
    "batch_size",
    "n_eval_episodes",
    "episode_length",
    "threads",
)
QUICK = {"train_episodes": 2, "adapt_demos": 2, "train_steps": 4, "n_eval_episodes": 2, "episode_length": 20}


@dataclass
class PushtSettings:
    """Everything that decides a run; stored in its report."""

    systems: tuple[str, ...] = tuple(SYSTEMS)
    seeds: tuple[int, ...] = (0,)
    train_episodes: int = 50
    adapt_demos: int = 5
    min_coverage: float = 0.8  # demos kept: the expert's rollouts that reach this coverage
    train_steps: int = 2000
    batch_size: int = 8
    n_eval_episodes: int = 20
    episode_length: int = EPISODE_LENGTH
    threads: int = 1
    out: Path = Path("outputs/pusht")
    results: Path = Path("benchmarks/results/pusht")  # <results>.json / <results>.md
    quick: bool = False

    def __post_init__(self):
        self.systems, self.seeds = tuple(self.systems), tuple(int(s) for s in self.seeds)
        unknown = [s for s in self.systems if s not in SYSTEMS]
        if unknown or not self.systems or not self.seeds:
            raise ValueError(f"systems, seeds: expected non-empty, systems among {tuple(SYSTEMS)}, got {unknown}")
        for name in ("train_episodes", "adapt_demos", "train_steps", "batch_size", "n_eval_episodes", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if not 2 <= self.episode_length <= EPISODE_LENGTH:
            raise ValueError(f"episode_length: expected 2..{EPISODE_LENGTH}, got {self.episode_length}")
        self.out, self.results = Path(self.out).resolve(), Path(self.results)


def stage_data(s: PushtSettings, seed: int) -> dict:
    def compute(stage: Path) -> dict:
        start = time.perf_counter()
        train = record(stage / "train", s.train_episodes, seed=seed, min_coverage=s.min_coverage)
        adapt = record(stage / "adapt", s.adapt_demos, seed=ADAPT_SEED_OFFSET + seed, min_coverage=s.min_coverage)
        return {"train": train, "adapt": adapt, "wall_s": time.perf_counter() - start}

    inputs = {"episodes": (s.train_episodes, s.adapt_demos), "seed": seed, "min_coverage": s.min_coverage}
    return run_stage(s.out / f"seed{seed}" / "data", compute, inputs)


def stage_expert(s: PushtSettings, seed: int) -> dict:
    """The scripted expert on lerobot-eval's reset seeds, scored as lerobot-eval scores (the harness check and
    the ceiling), and the reward at each episode's start (what a pusher that never touches the block keeps)."""

    def compute(stage: Path) -> dict:
        env, best, start, successes = make_pusht_env(), [], [], []
        began = time.perf_counter()
        for episode in range(s.n_eval_episodes):
            _, reported = rollout(env, EVAL_SEED_OFFSET + seed + episode, max_steps=s.episode_length)
            rewards = np.minimum(1.0, reported["coverage"] / SUCCESS_COVERAGE)  # gym-pusht's reward
            best.append(float(rewards.max()))
            start.append(float(rewards[0]))
            successes.append(bool(reported["is_success"].any()))
        env.close()
        return {
            "max_rewards": best,
            "start_rewards": start,
            "successes": successes,
            "wall_s": time.perf_counter() - began,
        }

    inputs = {"episodes": s.n_eval_episodes, "episode_length": s.episode_length, "seed": EVAL_SEED_OFFSET + seed}
    return run_stage(s.out / f"seed{seed}" / "expert", compute, inputs)


def stage_train(s: PushtSettings, seed: int, system: str, data: dict) -> dict:
    dataset = data["train"]["out"]
    args = [
        *SYSTEMS[system],
        "--dataset.repo_id=local/pusht_demos",
        f"--dataset.root={dataset}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
    ]

    def compute(stage: Path) -> dict:
        run = run_lerobot_train(stage, args, s.train_steps, s.batch_size, seed, s.threads)
        return {**run, "parameters": checkpoint_parameters(Path(run["checkpoint"]))}

    inputs = {"args": args, "steps": s.train_steps, "batch_size": s.batch_size, "seed": seed}
    return run_stage(s.out / f"seed{seed}" / "train" / system, compute, inputs)


def checkpoint_parameters(checkpoint: Path) -> int:
    from safetensors import safe_open

    with safe_open(str(checkpoint / "model.safetensors"), framework="numpy") as f:
        return int(sum(np.prod(f.get_slice(k).get_shape()) for k in f.keys()))


def stage_adapt(s: PushtSettings, seed: int, train: dict, data: dict) -> dict:
    checkpoint, demos = train["checkpoint"], data["adapt"]["out"]
    return run_stage(
        s.out / f"seed{seed}" / "adapt",
        lambda stage: run_adapt(stage, checkpoint, demos, s.adapt_demos, s.threads),
        {"checkpoint": checkpoint, "demos": demos, "n_demos": s.adapt_demos},
    )


def stage_evaluate(s: PushtSettings, seed: int, system: str, checkpoint: str) -> dict:
    env_args = ["--env.type=pusht", f"--env.obs_type={OBS_TYPE}", f"--env.episode_length={s.episode_length}"]
    eval_seed = EVAL_SEED_OFFSET + seed
    return run_stage(
        s.out / f"seed{seed}" / "eval" / system,
        lambda stage: run_lerobot_eval(
            stage, checkpoint, env_args, s.n_eval_episodes, s.n_eval_episodes, eval_seed, s.threads
        ),
        {"checkpoint": checkpoint, "env": env_args, "episodes": s.n_eval_episodes, "seed": eval_seed},
    )


def score(episodes: dict) -> dict:
    """A system's figures on one seed's episodes: the mean of each episode's best reward, the success rate."""
    best = np.asarray(episodes["max_rewards"], dtype=float)
    return {"mean_max_reward": float(best.mean()), "success_rate": float(np.mean(episodes["successes"]))}


def stage_segment(s: PushtSettings, seed: int, train: dict, data: dict) -> dict:
    checkpoint, demos = train["checkpoint"], data["adapt"]["out"]

    def compute(stage: Path) -> dict:
        run = run_segment(stage, checkpoint, demos, s.threads, ["--plots=2", f"--tolerance={TOLERANCE}"])
        summary = run["summary"]
        if not summary["ground_truth"]:
            raise RuntimeError(f"{demos}: no subtask_boundary column, so no boundary F1")
        true_segments = [len(e["true_boundaries"]) + 1 for e in summary["episodes"]]
        return {
            **summary["boundary_score"],
            "tolerance": summary["tolerance"],
            "skill_subtask_nmi": summary.get("skill_subtask_nmi"),  # DIAGNOSTIC: what the skills mean
            "segments_per_demo": float(np.mean([e["n_segments"] for e in summary["episodes"]])),
            "true_segments_per_demo": float(np.mean(true_segments)),
            "plots": run["plots"],
            "wall_s": run["wall_s"],
        }

    return run_stage(s.out / f"seed{seed}" / "segment", compute, {"checkpoint": checkpoint, "demos": demos})


def run_seed(s: PushtSettings, seed: int) -> dict:
    print(f"[pusht seed {seed}] data", flush=True)
    data = stage_data(s, seed)
    print(f"[pusht seed {seed}] the expert on the evaluation resets", flush=True)
    result: dict = {"data": data, "expert": stage_expert(s, seed), "train": {}, "eval": {}}
    for system in s.systems:
        print(f"[pusht seed {seed}] train {system} ({s.train_steps} steps)", flush=True)
        train = result["train"][system] = stage_train(s, seed, system, data)
        checkpoint = train["checkpoint"]
        if system == "maseil":
            print(f"[pusht seed {seed}] adapt + segment maseil", flush=True)
            result["adapt"] = stage_adapt(s, seed, train, data)
            result["segment"] = stage_segment(s, seed, train, data)
            checkpoint = result["adapt"]["checkpoint"]
        print(f"[pusht seed {seed}] evaluate {system}", flush=True)
        result["eval"][system] = stage_evaluate(s, seed, system, checkpoint)
    return result


def over_seeds(per_seed: dict[int, dict]) -> dict:
    """The mean over seeds of every per-seed figure, the seed-to-seed std of the score, and every seed's."""
    rows = list(per_seed.values())
    mean = {key: float(np.mean([row[key] for row in rows])) for key in rows[0]}
    return {**mean, "seed_std": float(np.std([row["mean_max_reward"] for row in rows])), "per_seed": per_seed}


def summarise(s: PushtSettings, runs: dict[int, dict]) -> dict:
    """Per row (the expert, a pusher that never moves the block, each system): its figures over the seeds."""
    table = {
        "expert": over_seeds(
            {seed: {**score(run["expert"]), "eval_wall_s": run["expert"]["wall_s"]} for seed, run in runs.items()}
        ),
        "start": over_seeds(
            {
                seed: score({"max_rewards": run["expert"]["start_rewards"], "successes": [False]})
                for seed, run in runs.items()
            }
        ),
    }
    for system in s.systems:
        table[system] = over_seeds(
            {
                seed: {
                    **score(run["eval"][system]),
                    "train_wall_s": run["train"][system]["wall_s"],
                    "s_per_step": run["train"][system]["wall_s"] / s.train_steps,
                    "eval_wall_s": run["eval"][system]["wall_s"],
                    "parameters": run["train"][system]["parameters"],
                }
                for seed, run in runs.items()
            }
        )
    if "maseil" in s.systems:
        keys = ("f1", "precision", "recall", "skill_subtask_nmi", "segments_per_demo", "true_segments_per_demo")
        segmentation = {k: float(np.mean([run["segment"][k] for run in runs.values()])) for k in keys}
        table["maseil"]["segmentation"] = {**segmentation, "tolerance": TOLERANCE}
        table["maseil"]["adapt_wall_s"] = float(np.mean([run["adapt"]["cli_wall_s"] for run in runs.values()]))
    return table


def command_line(s: PushtSettings) -> str:
    if s.quick:
        return "python -m lerobot_maseil.experiments.pusht --quick"
    d = PushtSettings()
    args = [
        f"--{k.replace('_', '-')} {getattr(s, k)}"
        for k in asdict(d)
        if k in INT_FLAGS and getattr(s, k) != getattr(d, k)
    ]
    if s.systems != d.systems:
        args.append(f"--systems {','.join(s.systems)}")
    if s.seeds != d.seeds:
        args.append(f"--seeds {','.join(map(str, s.seeds))}")
    return " ".join(["python -m lerobot_maseil.experiments.pusht", *args])


ROW_TITLES = {
    "expert": "the scripted expert (the demos' source; its own rollouts, not lerobot-eval)",
    "start": "the block where the reset leaves it (a pusher that never touches it)",
}


def markdown(s: PushtSettings, table: dict) -> str:
    seeds = ", ".join(map(str, s.seeds))
    lines = [
        "# PushT: MASEIL against LeRobot's ACT and diffusion" + (" (quick mode)" if s.quick else ""),
        "",
        f"`lerobot-eval --env.type=pusht --env.obs_type={OBS_TYPE}`, {s.n_eval_episodes} episodes of at most "
        f"{s.episode_length} steps per system and seed (reset seeds {EVAL_SEED_OFFSET} + seed ..., no demo "
        f"starts there), training seeds {seeds}. Every system: `lerobot-train` on the same {s.train_episodes} "
        f"scripted expert demos (`lerobot_maseil/pusht/expert.py`, rollouts reaching coverage {s.min_coverage}), "
        f"{s.train_steps} steps of batch {s.batch_size}, one thread. MASEIL then adapts by conjugate updates "
        f"(no gradient) on {s.adapt_demos} other demos (start states never trained on). Reward: gym-pusht's, "
        f"min(1, coverage / {SUCCESS_COVERAGE}) where coverage is the T's overlap with its goal; an episode's score "
        f"is its best reward (lerobot-eval's max_rewards); success: coverage > {SUCCESS_COVERAGE}.",
        "",
        f"Command: `{command_line(s)}`",
        "",
        "| system | mean max reward (seed std) | success | train wall (min, start-up included) | s / step "
        "| parameters | eval wall (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in table.items():
        trained = "train_wall_s" in row
        cells = [
            ROW_TITLES.get(name, name),
            f"{row['mean_max_reward']:.3f} ({row['seed_std']:.3f})",
            f"{100 * row['success_rate']:.0f}%",
            f"{row['train_wall_s'] / 60:.1f}" if trained else "-",
            f"{row['s_per_step']:.3f}" if trained else "-",
            f"{int(row['parameters']):,}" if trained else "-",
            f"{row['eval_wall_s']:.0f}" if "eval_wall_s" in row else "-",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if "maseil" in table:
        g = table["maseil"]["segmentation"]
        lines += [
            "",
            f"MASEIL's adaptation: {table['maseil']['adapt_wall_s']:.0f} s (the CLI, start-up included). Its "
            f"segmentation of the {s.adapt_demos} adaptation demos against the expert's approach / push switches "
            f"(DIAGNOSTIC: the expert's labels only measure): boundary F1 {g['f1']:.2f} (precision "
            f"{g['precision']:.2f}, recall {g['recall']:.2f}, +-{g['tolerance']} steps), "
            f"{g['segments_per_demo']:.1f} segments a demo against {g['true_segments_per_demo']:.1f} true, "
            f"skill-subtask NMI {g['skill_subtask_nmi']:.2f}.",
        ]
    return "\n".join(lines) + "\n"


def write_report(s: PushtSettings, runs: dict[int, dict]) -> dict:
    table = summarise(s, runs)
    report = {
        "settings": settings_record(s),
        "command": command_line(s),
        "table": table,
        "runs": relative_paths(runs, s.out),
    }
    write_report_files(s.results, report, markdown(s, table))
    return report


def run_pusht(s: PushtSettings) -> dict:
    return write_report(s, {seed: run_seed(s, seed) for seed in s.seeds})


def main(argv: Sequence[str] | None = None) -> dict:
    d = PushtSettings.__dataclass_fields__
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--systems", default=",".join(SYSTEMS))
    p.add_argument("--seeds", default="0")
    for name in INT_FLAGS:
        p.add_argument(f"--{name.replace('_', '-')}", dest=name, type=int, default=None)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--results", type=Path, default=None, help="report path without suffix")
    p.add_argument("--quick", action="store_true", help=f"tiny run: {QUICK}, out under outputs/pusht_quick")
    a = p.parse_args(argv)
    values = {name: field_.default for name, field_ in d.items() if name not in ("systems", "seeds")}
    if a.quick:
        values.update(QUICK, out=Path("outputs/pusht_quick"), results=Path("outputs/pusht_quick/report"))
    values.update({k: v for k, v in vars(a).items() if k in values and v is not None})
    s = PushtSettings(
        systems=tuple(x for x in a.systems.split(",") if x),
        seeds=tuple(int(x) for x in a.seeds.split(",") if x),
        **{**values, "quick": a.quick},
    )
    report = run_pusht(s)
    print(markdown(s, report["table"]))
    return report


def cli() -> None:
    run_command(main, "python -m lerobot_maseil.experiments.pusht")


if __name__ == "__main__":
    cli()

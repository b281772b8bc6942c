"""Adapt a trained MASEIL policy to a new task from 1-10 demos and write an adapted LeRobot checkpoint.

    lerobot-maseil-adapt --policy.path=<pretrained_model dir or hub id> --dataset.root=<LeRobotDataset> \
        --episodes=0,3,5 --output_dir=<dir> [--overwrite] [--policy.switching=closed_loop] [--policy.device=cpu]
        [--policy.segmentation_rule=k_segments --policy.k_segments=4] [--policy.head_conditioning=skill]

Loads the policy and its processors, reads the episodes through the preprocessor (so the demos are
normalised exactly as at training time), runs `adapt` (segmentation + classification + conditioning, timed)
and writes config.json, model.safetensors (weights and plan buffers), the processors and adaptation.json
into a temporary sibling directory, renamed into place at the end. The result is a normal LeRobot checkpoint:
`lerobot-eval --policy.path=<dir>` or `MaseilPolicy.from_pretrained(<dir>)` run the plan.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.command_line import run_command
from lerobot_maseil.dataset_checks import check_features, check_finite
from lerobot_maseil.ground_truth import true_boundaries
from lerobot_maseil.io_utils import claim_output_dir, replaced_directory
from lerobot_maseil.policy.adaptation import adapt
from lerobot_maseil.policy.checkpoint import load_checkpoint, read_config
from lerobot_maseil.policy.configuration_maseil import MAX_ADAPT_DEMOS
from lerobot_maseil.policy.plan import SkillPlan

ADAPTATION_FILE = "adaptation.json"
OUTPUT_KIND = "adapted MASEIL checkpoint"  # the marker lerobot-maseil-adapt leaves in (and asks of) --output_dir
# A normalised input this many training standard deviations out is one the backbones never saw: e.g. a new
# kitchen order's goal names an object that every training order (or none) has, so that goal entry was
# constant in training and normalises to 14-32 (measured on MBLS, MKSH, MKTL held out).
OUT_OF_RANGE_STD = 10.0
# What may change between training and test time: how the demos are cut (the number of subtasks of a new
# task is often known, so `--policy.segmentation_rule=k_segments --policy.k_segments=4`), how the heads are
# conditioned, how skills switch, and the device.
SEGMENTATION_OVERRIDES = (
    "segmentation_rule",
    "effect_step_change",
    "effect_noise_scale",
    "effect_min_motion",
    "effect_max_pause",
    "k_segments",
    "changepoint_threshold",
    "min_segment_length",
    "map_drop_zeta",
)
CONFIG_OVERRIDES = (
    "switching",
    "switch_threshold",
    "switch_timeout",
    "switch_min_fraction",
    "switch_features",
    "effect_tolerance",
    "effect_min_change",
    "head_conditioning",
    "max_plan_step_length",
    "device",
    *SEGMENTATION_OVERRIDES,
)


@dataclass(frozen=True)
class AdaptResult:
    output_dir: Path
    plan: SkillPlan
    wall_time_s: float  # segmentation + classification + conditioning, not loading or writing
    episode_lengths: list[int]


def require_dataset(dataset_root: str | Path) -> Path:
    root = Path(dataset_root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"--dataset.root={root}: not a LeRobotDataset (no meta/info.json)")
    return root


def read_episodes(
    dataset_root: str | Path, episodes: Sequence[int], repo_id: str | None = None, extra_columns: Sequence[str] = ()
) -> list[dict[str, torch.Tensor]]:
    """The raw (unnormalised) state, environment state (where the dataset has one) and action of each
    episode, in the given order, and any `extra_columns` (as stored)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = require_dataset(dataset_root)
    episodes = [int(e) for e in episodes]
    if not 1 <= len(episodes) <= MAX_ADAPT_DEMOS:
        raise ValueError(f"--episodes: expected 1 to {MAX_ADAPT_DEMOS} episodes, got {len(episodes)}")
    if len(set(episodes)) != len(episodes):
        raise ValueError(f"--episodes: repeated episodes in {episodes}")
    repo_id = repo_id or f"local/{root.name}"
    total = dataset_metadata(root, repo_id).total_episodes
    missing = [e for e in episodes if not 0 <= e < total]
    if missing:
        raise ValueError(f"--episodes: {missing} not in {root} (it has episodes 0..{total - 1})")
    data = LeRobotDataset(repo_id, root=root, episodes=sorted(episodes)).hf_dataset
    for key in (OBS_STATE, ACTION):
        if key not in data.column_names:
            raise ValueError(f"--dataset.root={root}: no {key!r} column (MASEIL needs state and action)")
    keys = [k for k in (OBS_STATE, OBS_ENV_STATE, ACTION) if k in data.column_names]
    for key in extra_columns:
        if key not in data.column_names:
            raise ValueError(f"--dataset.root={root}: no {key!r} column")
    columns = data.with_format("numpy")
    index = np.asarray(columns["episode_index"])
    arrays = {key: np.stack(columns[key]).astype(np.float32) for key in keys}
    check_finite(arrays, index, np.asarray(columns["frame_index"]), f"--dataset.root={root}")
    arrays |= {key: np.stack(columns[key]).reshape(len(index), -1)[:, 0] for key in extra_columns}
    return [{key: torch.from_numpy(arrays[key][index == e]) for key in arrays} for e in episodes]


def dataset_metadata(dataset_root: str | Path, repo_id: str | None = None):
    """The LeRobotDatasetMetadata of a local dataset (its features, episodes and their tasks)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    root = require_dataset(dataset_root)
    return LeRobotDatasetMetadata(repo_id or f"local/{root.name}", root=root)


def episode_tasks(meta, episodes: Sequence[int]) -> list[str]:
    """The distinct `task` strings of `episodes` of a dataset (its metadata), in first-seen order."""
    return list(dict.fromkeys(task for e in episodes for task in meta.episodes[int(e)]["tasks"]))


def feature_names(features: dict[str, dict]) -> dict[str, list[str]]:
    """Entry names of the observation features of a dataset (its `features` metadata; indices where it has none)."""
    names = {}
    for key in (k for k in (OBS_STATE, OBS_ENV_STATE) if k in features):
        given, size = features[key].get("names"), int(np.prod(features[key]["shape"]))
        names[key] = list(given) if isinstance(given, list) and len(given) == size else [str(i) for i in range(size)]
    return names


def inputs_out_of_range(
    demos: Sequence[dict[str, torch.Tensor]], names: dict[str, list[str]]
) -> dict[str, dict[str, float]]:
    """Entries of the normalised observations whose largest |value| over the demos exceeds OUT_OF_RANGE_STD."""
    found = {}
    for key, entry_names in names.items():
        peak = torch.cat([d[key].reshape(-1, len(entry_names)) for d in demos]).abs().amax(0).cpu()  # (D,)
        far = torch.nonzero(peak > OUT_OF_RANGE_STD)[:, 0].tolist()
        if far:
            found[key] = {entry_names[i]: round(float(peak[i]), 1) for i in far}
    return found


def adapt_checkpoint(
    policy_path: str | Path,
    dataset_root: str | Path,
    episodes: Sequence[int],
    output_dir: str | Path,
    *,
    overwrite: bool = False,
    repo_id: str | None = None,
    changepoints_column: str | None = None,
    skills_column: str | None = None,
    **overrides,
) -> AdaptResult:
    """Load, adapt on `episodes` of `dataset_root`, write the adapted checkpoint to `output_dir` (atomically).

    changepoints_column: cut the demos at this boolean column's true boundaries (`true_boundaries`, as the
    segmentation F1 scores them) instead of the segmenter: a diagnostic of what segmentation costs, e.g.
    the kitchen's ground-truth `subtask_boundary`; the few-shot method itself never reads labels.
    skills_column: take each segment's skill from this integer column (its value at the segment's first step,
    e.g. the kitchen's `subtask_index`) instead of PCOC: the same kind of diagnostic."""
    read_config(policy_path)  # what the inputs are, before where the output goes
    require_dataset(dataset_root)
    out = claim_output_dir(
        output_dir,
        OUTPUT_KIND,
        overwrite=overwrite,
        inputs={"--policy.path": policy_path, "--dataset.root": dataset_root},
    )
    unknown = set(overrides) - set(CONFIG_OVERRIDES)
    if unknown:
        raise ValueError(f"overrides: only {CONFIG_OVERRIDES} can be changed at adaptation, got {sorted(unknown)}")
    policy, preprocessor, postprocessor = load_checkpoint(policy_path, **overrides)
    meta = dataset_metadata(dataset_root, repo_id)  # read once: features, and the episodes' tasks
    check_features(meta.features, policy.config, f"--dataset.root={dataset_root}")
    extra = [c for c in (changepoints_column, skills_column) if c]
    raw = read_episodes(dataset_root, episodes, repo_id, extra)
    shortest = max(2, policy.config.min_segment_length)
    short = {e: len(d[ACTION]) for e, d in zip(episodes, raw) if len(d[ACTION]) < shortest}
    if short:
        raise ValueError(f"--episodes: episodes {short} (episode: length) are shorter than {shortest} steps")
    changepoints = None
    if changepoints_column:
        changepoints = []
        for d in raw:
            flags = torch.zeros(len(d[ACTION]), dtype=torch.bool)
            flags[true_boundaries(d.pop(changepoints_column))] = True
            changepoints.append(flags)
    skills = [torch.as_tensor(d.pop(skills_column)).long() for d in raw] if skills_column else None
    demos = [preprocessor(dict(d)) for d in raw]  # normalised as at training time, on the policy's device
    out_of_range = inputs_out_of_range(demos, feature_names(meta.features))
    if out_of_range:
        warnings.warn(
            f"adaptation demos: inputs more than {OUT_OF_RANGE_STD:g} training standard deviations from the "
            f"training mean, values that a backbone reading them (segmenter_features, primitive_features) never saw "
            f"(feature: {{entry: max |normalised value|}}): "
            f"{out_of_range}",
            stacklevel=2,
        )
    observations = [{k: d[k] for k in (OBS_STATE, OBS_ENV_STATE) if k in d} for d in demos]
    actions = [d[ACTION] for d in demos]

    policy.config.adaptation_tasks = episode_tasks(meta, episodes)  # saved in config.json
    start = time.perf_counter()
    plan = adapt(policy, observations, actions, changepoints, skills)
    if plan.skills.is_cuda:
        torch.cuda.synchronize()
    wall_time = time.perf_counter() - start

    lengths = [len(a) for a in actions]
    record = {
        "policy_path": str(policy_path),
        "dataset_root": str(dataset_root),
        "episodes": [int(e) for e in episodes],
        "episode_lengths": lengths,
        "adaptation_wall_time_s": wall_time,
        "device": str(policy.config.device),
        "head_conditioning": policy.config.head_conditioning,
        "max_plan_step_length": policy.config.max_plan_step_length,
        "switching": policy.config.switching,
        "tasks": policy.config.adaptation_tasks,
        "segmentation": {k: getattr(policy.config, k) for k in SEGMENTATION_OVERRIDES},
        "changepoints_column": changepoints_column,
        "skills_column": skills_column,
        "plan_skills": plan.skills.tolist(),
        "plan_r_max": plan.r_max.tolist(),
        "inputs_out_of_range": out_of_range,
    }
    with replaced_directory(out, OUTPUT_KIND) as tmp:
        policy.save_pretrained(tmp)
        preprocessor.save_pretrained(tmp)
        postprocessor.save_pretrained(tmp)
        (tmp / ADAPTATION_FILE).write_text(json.dumps(record, indent=2))
    return AdaptResult(out, plan, wall_time, lengths)


def parse_episodes(text: str) -> list[int]:
    try:
        episodes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated episode indices, got {text!r}") from e
    if not episodes:
        raise argparse.ArgumentTypeError("expected at least one episode index")
    return episodes


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy.path", dest="policy_path", required=True, help="trained checkpoint dir or hub id")
    parser.add_argument("--dataset.root", dest="dataset_root", required=True, type=Path)
    parser.add_argument("--dataset.repo_id", dest="repo_id", default=None)
    parser.add_argument("--episodes", required=True, type=parse_episodes, help=f"e.g. 0,3,5 (1 to {MAX_ADAPT_DEMOS})")
    parser.add_argument("--output_dir", required=True, type=Path)
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--policy.device", dest="device", default=None)
    parser.add_argument("--policy.switching", dest="switching", default=None)
    parser.add_argument("--policy.switch_threshold", dest="switch_threshold", type=float, default=None)
    parser.add_argument("--policy.switch_timeout", dest="switch_timeout", type=float, default=None)
    parser.add_argument("--policy.switch_min_fraction", dest="switch_min_fraction", type=float, default=None)
    parser.add_argument("--policy.switch_features", dest="switch_features", default=None)
    parser.add_argument("--policy.effect_tolerance", dest="effect_tolerance", type=float, default=None)
    parser.add_argument("--policy.effect_min_change", dest="effect_min_change", type=float, default=None)
    parser.add_argument("--policy.head_conditioning", dest="head_conditioning", default=None)
    parser.add_argument("--policy.max_plan_step_length", dest="max_plan_step_length", type=int, default=None)
    parser.add_argument("--policy.segmentation_rule", dest="segmentation_rule", default=None)
    parser.add_argument("--policy.effect_step_change", dest="effect_step_change", type=float, default=None)
    parser.add_argument("--policy.effect_noise_scale", dest="effect_noise_scale", type=float, default=None)
    parser.add_argument("--policy.effect_min_motion", dest="effect_min_motion", type=int, default=None)
    parser.add_argument("--policy.effect_max_pause", dest="effect_max_pause", type=int, default=None)
    parser.add_argument("--policy.k_segments", dest="k_segments", type=int, default=None)
    parser.add_argument("--policy.changepoint_threshold", dest="changepoint_threshold", type=float, default=None)
    parser.add_argument("--policy.min_segment_length", dest="min_segment_length", type=int, default=None)
    parser.add_argument("--policy.map_drop_zeta", dest="map_drop_zeta", type=int, default=None)
    parser.add_argument(
        "--changepoints_column",
        default=None,
        help="diagnostic: cut the demos at this boolean column (e.g. subtask_boundary) instead of "
        "the segmenter, to measure what segmentation costs",
    )
    parser.add_argument(
        "--skills_column",
        default=None,
        help="diagnostic: each segment's skill from this integer column (e.g. subtask_index) instead of PCOC",
    )
    args = parser.parse_args(argv)
    overrides = {k: getattr(args, k) for k in CONFIG_OVERRIDES}
    result = adapt_checkpoint(
        args.policy_path,
        args.dataset_root,
        args.episodes,
        args.output_dir,
        overwrite=args.overwrite,
        repo_id=args.repo_id,
        changepoints_column=args.changepoints_column,
        skills_column=args.skills_column,
        **overrides,
    )
    print(f"plan: skills {result.plan.skills.tolist()}, r_max {result.plan.r_max.tolist()}")
    print(
        f"adaptation wall time: {result.wall_time_s:.3f} s on {sum(result.episode_lengths)} steps "
        f"({len(result.episode_lengths)} demos)"
    )
    print(f"wrote {result.output_dir}")


def cli() -> None:
    """The console script: `main` with one-line errors (lerobot_maseil.command_line)."""
    run_command(main, "lerobot-maseil-adapt")


if __name__ == "__main__":
    cli()

"""Adapt a trained MASEIL checkpoint to a new task from 1-10 demos of a LeRobotDataset and write an adapted
LeRobot checkpoint (the library under `lerobot-maseil-adapt`, lerobot_maseil.tools.adapt).

Loads the policy and its processors, reads the episodes through the preprocessor (so the demos are
normalised exactly as at training time), runs `adapt` (segmentation + classification + conditioning, timed)
and writes config.json, model.safetensors (weights and plan buffers), the processors and adaptation.json
into a temporary sibling directory, renamed into place at the end. The result is a normal LeRobot checkpoint:
`lerobot-eval --policy.path=<dir>` or `MaseilPolicy.from_pretrained(<dir>)` run the plan.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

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
    "plan_demos",
    "skill_assignment",
    "adaptation_temperature",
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
        "plan_demos": policy.config.plan_demos,
        "skill_assignment": policy.config.skill_assignment,
        "adaptation_temperature": policy.config.adaptation_temperature,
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

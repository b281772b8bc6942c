"""Segmentation as a dataset preprocessing stage: a trained MASEIL E-step cuts every episode into skills (the
library under `lerobot-maseil-segment`, lerobot_maseil.tools.segment).

`segment_dataset` reads the LeRobotDataset at IN (never modified) and writes a NEW LeRobotDataset at OUT with all of IN's
columns plus, per frame:

    segment_index     int64    index of the frame's segment within its episode (0 at the first frame)
    segment_boundary  bool     True where a segment starts (the first frame and every changepoint)
    skill_index       int64    PCOC MAP skill of the frame's segment: argmax_z log q(z | h_segment)
    changepoint_prob  float32  smoothed p(changepoint at t | whole episode) (1 at t = 0)

Whole episodes are segmented (not training windows), a batch of episodes at a time, padded with a mask:
inputs normalised by the checkpoint's own preprocessor -> `policy.estep.e_step` (run-length predictive ->
filter -> smoother -> the configured rule or the one given here; the E-step training and adaptation run) -> `model.gather` +
`model.skill_log_posterior`. The columns are added with LeRobot's `dataset_tools.add_features` (one pass
over the parquet files; the other files and metadata are copied as they are); with `--episodes` the other
episodes are first dropped with `dataset_tools.delete_episodes` (episodes are re-indexed from 0; the summary
keeps the source index). Everything is built in a temporary sibling of OUT and renamed into place.

Also under OUT/segmentation/: `summary.json` (rule, per episode the changepoints, number of segments and
skills, where the dataset has `subtask_boundary` the boundary precision / recall / F1 within
+-tolerance steps, with totals, and where it has `subtask_index` the normalised mutual information of the
frames' skill ids with their subtasks, `skill_subtask_nmi`) and `plots/episode_XXXXXX.png` for the first `--plots` episodes (the
run-length belief with detected boundaries in red and true ones in green, `plotting.plot_run_length_belief`).

True boundaries (`lerobot_maseil.ground_truth`): the frames where `subtask_boundary` is True, except frame 0
and the last completion when fewer than `end_margin` steps follow it (default 40); `--end-margin 0` keeps
every completion.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from tqdm import tqdm

from lerobot_maseil.bayes import segmentation
from lerobot_maseil.dataset_checks import check_features, check_finite, policy_columns
from lerobot_maseil.ground_truth import (
    DEFAULT_END_MARGIN,
    SUBTASK_BOUNDARY,
    SUBTASK_INDEX,
    normalized_mutual_information,
    true_boundaries,
)
from lerobot_maseil.io_utils import claim_output_dir, replaced_directory, scratch_sibling, write_json_atomic
from lerobot_maseil.plotting import plot_run_length_belief
from lerobot_maseil.policy import estep
from lerobot_maseil.policy.checkpoint import load_checkpoint
from lerobot_maseil.policy.observations import environment_state

SEGMENT_INDEX = "segment_index"
SEGMENT_BOUNDARY = "segment_boundary"
SKILL_INDEX = "skill_index"
CHANGEPOINT_PROB = "changepoint_prob"
NEW_FEATURES: dict[str, dict] = {
    SEGMENT_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
    SEGMENT_BOUNDARY: {"dtype": "bool", "shape": (1,), "names": None},
    SKILL_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
    CHANGEPOINT_PROB: {"dtype": "float32", "shape": (1,), "names": None},
}
SUMMARY_DIR = "segmentation"
OUTPUT_KIND = "segmented dataset"  # the marker lerobot-maseil-segment leaves in (and asks of) --output_dir
DEFAULT_TOLERANCE = 10


@dataclass(frozen=True)
class EpisodeSegmentation:
    """The E-step's reading of one episode of T frames."""

    log_posterior: np.ndarray  # filtered log p(r_t = r | frames up to t), (T, R)
    changepoint_prob: np.ndarray  # smoothed p(changepoint at t | whole episode), (T,) float32
    segment_boundary: np.ndarray  # a segment starts at t (always at t = 0), (T,) bool
    segment_index: np.ndarray  # segment of frame t within the episode, (T,) int64
    skill_index: np.ndarray  # PCOC MAP skill of frame t's segment, (T,) int64
    segment_skills: list[int]  # MAP skill of each segment, in order

    @property
    def changepoints(self) -> list[int]:
        """Steps t >= 1 where a new segment starts."""
        return (np.flatnonzero(self.segment_boundary[1:]) + 1).tolist()


@dataclass
class SegmentDatasetResult:
    output_dir: Path
    repo_id: str
    summary: dict
    plots: list[Path] = field(default_factory=list)


# --- loading ---------------------------------------------------------------------------------------------
def configure_rule(
    config,
    rule: str | None = None,
    *,
    threshold: float | None = None,
    min_segment_length: int | None = None,
    zeta: int | None = None,
    k_segments: int | None = None,
) -> dict:
    """Override the segmentation rule of a loaded policy's config (in memory only) and validate it the way
    MaseilConfig does. Returns the rule and its parameters as a dict (for the summary)."""
    overrides = {
        "segmentation_rule": rule,
        "changepoint_threshold": threshold,
        "min_segment_length": min_segment_length,
        "map_drop_zeta": zeta,
        "k_segments": k_segments,
    }
    for name, value in overrides.items():
        if value is not None:
            setattr(config, name, value)
    config.__post_init__()  # MaseilConfig's checks, with field names in the messages
    params = {"rule": config.segmentation_rule}
    if config.segmentation_rule in ("smoothed", "filtered"):
        params |= {"threshold": config.changepoint_threshold, "min_segment_length": config.min_segment_length}
    elif config.segmentation_rule == "map_drop":
        params |= {"zeta": config.map_drop_zeta}
    elif config.segmentation_rule == "effect":
        params |= {
            "step_change": config.effect_step_change,
            "noise_scale": config.effect_noise_scale,
            "min_motion": config.effect_min_motion,
            "max_pause": config.effect_max_pause,
            "min_segment_length": config.min_segment_length,
        }
    else:
        params |= {"k_segments": config.k_segments, "min_segment_length": config.min_segment_length}
    return params


def _open_dataset(root: Path, repo_id: str):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"dataset.root: no LeRobotDataset at {root} (expected {root / 'meta' / 'info.json'})")
    return LeRobotDataset(repo_id, root=root)


def _check_features(dataset, config) -> None:
    check_features(dataset.meta.features, config, f"dataset.root={dataset.root}")
    clash = [k for k in NEW_FEATURES if k in dataset.meta.features]
    if clash:
        raise ValueError(f"dataset: {dataset.root} already has columns {clash}; segment the original dataset instead")


def _read_frames(root: Path) -> pd.DataFrame:
    """All rows of the dataset's parquet files in file order (the order `dataset_tools.add_features` uses)."""
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"dataset.root: no parquet files under {root / 'data'}")
    return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)


def _column(frames: pd.DataFrame, key: str) -> np.ndarray:
    values = frames[key].to_numpy()
    return np.stack(values).astype(np.float32) if values.dtype == object else values.astype(np.float32)[:, None]


# --- the E-step over whole episodes ------------------------------------------------------------------------
@torch.no_grad()
def segment_episodes(
    policy, preprocessor, episodes: Sequence[dict[str, np.ndarray]], batch_size: int = 8, progress: bool = True
) -> list[EpisodeSegmentation]:
    """Segment whole episodes, `batch_size` at a time padded to the longest with a mask.

    episodes: per episode {observation.state (T, ds), observation.environment_state (T, de; where the policy
    reads one), action (T, da)} in raw units; they are normalised by `preprocessor` (the checkpoint's), as the policy saw them in training.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
    model, config = policy.model, policy.config
    device = torch.device(config.device)
    lengths = [len(ep[ACTION]) for ep in episodes]
    short = [i for i, n in enumerate(lengths) if n < 2]
    if short:
        raise ValueError(f"episodes: {short[:10]} have fewer than 2 steps; a segmentation needs at least 2")
    if config.segmentation_rule == "k_segments":
        too_long = [i for i, n in enumerate(lengths) if n > config.k_segments * config.max_run_length]
        if too_long:
            raise ValueError(
                f"episodes {too_long[:10]} are longer than k_segments x max_run_length = "
                f"{config.k_segments} x {config.max_run_length} steps; use more segments or another rule"
            )
    results: list[EpisodeSegmentation] = []
    starts = range(0, len(episodes), batch_size)
    for start in tqdm(starts, desc="segmenting episodes", unit="batch", disable=not progress):
        chunk = episodes[start : start + batch_size]
        n = [len(ep[ACTION]) for ep in chunk]
        steps = max(n)
        mask = torch.arange(steps)[None, :] < torch.tensor(n)[:, None]  # (B, T): real frames
        batch = {}
        for key in policy_columns(config):
            padded = np.zeros((len(chunk), steps, chunk[0][key].shape[-1]), np.float32)
            for i, ep in enumerate(chunk):
                padded[i, : n[i]] = ep[key]
            batch[key] = torch.from_numpy(padded)
        batch = preprocessor(batch)  # normalised, on the policy's device
        mask = mask.to(device)
        batch = {k: torch.where(mask[..., None], batch[k], 0.0) for k in policy_columns(config)}
        state, env_state, action = batch[OBS_STATE], environment_state(batch), batch[ACTION]

        cuts = estep.e_step(model, state, env_state, action, mask, smooth=True)  # the configured rule's cuts
        filtered, smoothed, changepoints = cuts.filtered, cuts.smoothed, cuts.changepoints
        _, _, _, hier = model.gather(state, env_state, action, changepoints, mask)
        segment_skill = model.skill_log_posterior(hier).argmax(-1)  # MAP skill of each segment, (S,)

        t = torch.arange(steps, device=device)
        boundary = (changepoints | (t == 0)[None]) & mask  # (B, T): a segment starts here
        local = boundary.long().cumsum(-1) - 1  # segment index within the episode, (B, T)
        per_episode = boundary.sum(-1)
        offset = per_episode.cumsum(0) - per_episode  # gather's global id of each episode's first segment
        frame_skill = segment_skill[(offset[:, None] + local).clamp(max=len(segment_skill) - 1)]
        for i, length in enumerate(n):
            first, count = int(offset[i]), int(per_episode[i])
            results.append(
                EpisodeSegmentation(
                    log_posterior=filtered.log_posterior[i, :length].float().cpu().numpy(),
                    changepoint_prob=smoothed.changepoint_prob[i, :length].clamp(0, 1).float().cpu().numpy(),
                    segment_boundary=boundary[i, :length].cpu().numpy(),
                    segment_index=local[i, :length].cpu().numpy().astype(np.int64),
                    skill_index=frame_skill[i, :length].cpu().numpy().astype(np.int64),
                    segment_skills=segment_skill[first : first + count].tolist(),
                )
            )
    return results


def _score_dict(score: segmentation.BoundaryScore) -> dict:
    return {
        "precision": score.precision,
        "recall": score.recall,
        "f1": score.f1,
        "true_positives": score.true_positives,
        "false_positives": score.false_positives,
        "false_negatives": score.false_negatives,
    }


# --- the stage ------------------------------------------------------------------------------------------
def segment_dataset(
    policy_path: str | Path,
    dataset_root: str | Path,
    output_dir: str | Path,
    *,
    repo_id: str | None = None,
    output_repo_id: str | None = None,
    rule: str | None = None,
    threshold: float | None = None,
    min_segment_length: int | None = None,
    zeta: int | None = None,
    k_segments: int | None = None,
    episodes: Sequence[int] | None = None,
    plots: int = 0,
    batch_size: int = 8,
    tolerance: int = DEFAULT_TOLERANCE,
    end_margin: int = DEFAULT_END_MARGIN,
    overwrite: bool = False,
    device: str | None = None,
    progress: bool = True,
) -> SegmentDatasetResult:
    """Segment every episode (or `episodes`) of the dataset at `dataset_root` and write a new dataset with
    the segmentation columns at `output_dir`. See the module docstring; returns the output and its summary."""
    from lerobot.datasets import dataset_tools

    root = Path(dataset_root).resolve()
    if plots < 0:
        raise ValueError(f"plots: expected >= 0, got {plots}")
    if tolerance < 0:
        raise ValueError(f"tolerance: expected >= 0, got {tolerance}")
    out = claim_output_dir(
        output_dir, OUTPUT_KIND, overwrite=overwrite, inputs={"--dataset.root": root, "--policy.path": policy_path}
    )
    repo_id = repo_id or f"local/{root.name}"
    output_repo_id = output_repo_id or f"{repo_id}_segmented"
    began = time.perf_counter()

    policy, preprocessor, _ = load_checkpoint(policy_path, device=device)
    rule_params = configure_rule(
        policy.config,
        rule,
        threshold=threshold,
        min_segment_length=min_segment_length,
        zeta=zeta,
        k_segments=k_segments,
    )
    source = _open_dataset(root, repo_id)
    _check_features(source, policy.config)
    n_total = source.meta.total_episodes
    selected = list(range(n_total)) if episodes is None else sorted(set(int(e) for e in episodes))
    bad = [e for e in selected if not 0 <= e < n_total]
    if bad or not selected:
        raise ValueError(f"episodes: expected indices in 0..{n_total - 1}, got {list(episodes or [])}")

    frames = _read_frames(root)
    episode_of_row = frames["episode_index"].to_numpy()
    rows = {e: np.flatnonzero(episode_of_row == e) for e in selected}
    for e in selected:  # rows of an episode in frame order
        rows[e] = rows[e][np.argsort(frames["frame_index"].to_numpy()[rows[e]], kind="stable")]
    columns = {key: _column(frames, key) for key in policy_columns(policy.config)}
    read = np.isin(episode_of_row, selected)  # the frames the E-step will see
    check_finite(
        {k: v[read] for k, v in columns.items()},
        episode_of_row[read],
        frames["frame_index"].to_numpy()[read],
        f"dataset.root={root}",
    )
    data = [{key: columns[key][rows[e]] for key in columns} for e in selected]
    has_truth = SUBTASK_BOUNDARY in frames.columns

    seg_began = time.perf_counter()
    segs = segment_episodes(policy, preprocessor, data, batch_size=batch_size, progress=progress)
    seg_seconds = time.perf_counter() - seg_began

    # Per-episode summary and scores against the ground truth.
    per_episode, total = [], segmentation.BoundaryScore(0, 0, 0)
    truths: list[list[int]] = []
    for new_index, (e, seg) in enumerate(zip(selected, segs, strict=True)):
        item = {
            "episode_index": new_index,
            "source_episode_index": e,
            "length": len(seg.segment_index),
            "n_segments": int(seg.segment_boundary.sum()),
            "changepoints": seg.changepoints,
            "segment_skills": seg.segment_skills,
        }
        truth: list[int] = []
        if has_truth:
            truth = true_boundaries(frames[SUBTASK_BOUNDARY].to_numpy()[rows[e]], end_margin)
            score = segmentation.boundary_score(seg.changepoints, truth, tolerance)
            total = total + score
            item |= {"true_boundaries": truth, **_score_dict(score)}
        truths.append(truth)
        per_episode.append(item)
    summary = {
        "policy_path": str(Path(policy_path).resolve()),
        "dataset_root": str(root),
        "repo_id": output_repo_id,
        "segmentation": rule_params,
        "n_episodes": len(selected),
        "n_frames": int(sum(len(s.segment_index) for s in segs)),
        "seconds_segmenting": seg_seconds,
        "seconds_per_episode": seg_seconds / len(selected),
        "ground_truth": has_truth,
    }
    if has_truth:
        f1s = [item["f1"] for item in per_episode]
        summary |= {
            "tolerance": tolerance,
            "end_margin": end_margin,
            "true_boundaries_rule": (
                "frames with subtask_boundary True, excluding frame 0 and the last one when fewer than "
                "end_margin frames follow it"
            ),
            "boundary_score": _score_dict(total),  # pooled over episodes (micro)
            "mean_episode_f1": float(np.mean(f1s)),
        }
    if SUBTASK_INDEX in frames.columns:  # what the skills mean (labels used only to measure)
        subtask_column = _column(frames, SUBTASK_INDEX).reshape(-1)
        subtasks = np.concatenate([subtask_column[rows[e]] for e in selected])
        skills = np.concatenate([seg.skill_index for seg in segs])
        summary["skill_subtask_nmi"] = normalized_mutual_information(skills, subtasks)
    summary["episodes"] = per_episode

    # The new dataset: built in a temporary sibling, renamed into place at the end.
    subset_tmp = scratch_sibling(out, "subset")
    plot_paths: list[Path] = []
    try:
        with replaced_directory(out, OUTPUT_KIND) as tmp:
            base = source
            if len(selected) < n_total:
                drop = [e for e in range(n_total) if e not in set(selected)]
                base = dataset_tools.delete_episodes(source, drop, output_dir=subset_tmp, repo_id=output_repo_id)
            # add_features takes values in the concatenated parquet-row order of `base`.
            base_frames = _read_frames(Path(base.root))
            base_episode = base_frames["episode_index"].to_numpy()
            base_frame = base_frames["frame_index"].to_numpy()
            new_columns = {key: np.empty(len(base_frames), dtype=NEW_FEATURES[key]["dtype"]) for key in NEW_FEATURES}
            for new_index, seg in enumerate(segs):  # base holds the selected episodes, re-indexed 0.. in order
                where = np.flatnonzero(base_episode == new_index)
                t = base_frame[where]
                new_columns[SEGMENT_INDEX][where] = seg.segment_index[t]
                new_columns[SEGMENT_BOUNDARY][where] = seg.segment_boundary[t]
                new_columns[SKILL_INDEX][where] = seg.skill_index[t]
                new_columns[CHANGEPOINT_PROB][where] = seg.changepoint_prob[t]
            dataset_tools.add_features(
                base,
                {key: (new_columns[key], dict(info)) for key, info in NEW_FEATURES.items()},
                output_dir=tmp,
                repo_id=output_repo_id,
            )
            for i in range(min(plots, len(selected))):
                seg, item = segs[i], per_episode[i]
                plot_paths.append(
                    plot_run_length_belief(
                        tmp / SUMMARY_DIR / "plots" / f"episode_{i:06d}.png",
                        seg.log_posterior,
                        changepoint_prob=seg.changepoint_prob,
                        true_changepoints=truths[i],
                        detected_changepoints=item["changepoints"],
                        title=(
                            f"episode {i} (source {item['source_episode_index']}): {item['n_segments']} segments, "
                            f"rule {rule_params['rule']}" + (f", F1 {item['f1']:.2f}" if has_truth else "")
                        ),
                    )
                )
            summary["seconds_total"] = time.perf_counter() - began
            write_json_atomic(tmp / SUMMARY_DIR / "summary.json", summary)
    finally:
        shutil.rmtree(subset_tmp, ignore_errors=True)
    plot_paths = [out / p.relative_to(tmp) for p in plot_paths]
    return SegmentDatasetResult(out, output_repo_id, summary, plot_paths)

"""`lerobot-maseil-adapt`: adapt a trained MASEIL policy to a new task from 1-10 demos, writing an adapted
LeRobot checkpoint (lerobot_maseil.policy.adapt_checkpoint does the work).

    lerobot-maseil-adapt --policy.path=<pretrained_model dir or hub id> --dataset.root=<LeRobotDataset> \
        --episodes=0,3,5 --output_dir=<dir> [--overwrite] [--policy.switching=closed_loop] [--policy.device=cpu]
        [--policy.segmentation_rule=k_segments --policy.k_segments=4] [--policy.head_conditioning=skill]

`lerobot-eval --policy.path=<dir>` or `MaseilPolicy.from_pretrained(<dir>)` then run the plan.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from lerobot_maseil.command_line import run_command
from lerobot_maseil.policy.adapt_checkpoint import CONFIG_OVERRIDES, adapt_checkpoint
from lerobot_maseil.policy.configuration_maseil import MAX_ADAPT_DEMOS


def parse_episodes(text: str) -> list[int]:
    try:
        episodes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated episode indices, got {text!r}") from e
    if not episodes:
        raise argparse.ArgumentTypeError("expected at least one episode index")
    return episodes


def build_parser() -> argparse.ArgumentParser:
    """The command's flags: the run's own, the `CONFIG_OVERRIDES` of the checkpoint's config, the diagnostics."""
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
    parser.add_argument("--policy.plan_demos", dest="plan_demos", default=None)
    parser.add_argument("--policy.skill_assignment", dest="skill_assignment", default=None)
    parser.add_argument("--policy.adaptation_temperature", dest="adaptation_temperature", type=float, default=None)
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
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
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

"""`lerobot-maseil-segment`: a trained MASEIL E-step cuts every episode of a LeRobotDataset into skills and
writes a new dataset with the segment columns (lerobot_maseil.segment_dataset does the work; its docstring
lists the columns and the summary).

    lerobot-maseil-segment --policy.path=CKPT/pretrained_model --dataset.root=IN --output_dir=OUT
        [--dataset.repo_id=ID] [--rule smoothed|filtered|map_drop|k_segments|effect] [--threshold P]
        [--min-segment-length L] [--zeta Z] [--k K] [--episodes 0 3 7] [--plots N] [--batch-size B] [--overwrite]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from lerobot_maseil.command_line import run_command
from lerobot_maseil.ground_truth import DEFAULT_END_MARGIN
from lerobot_maseil.policy.configuration_maseil import SEGMENTATION_RULES
from lerobot_maseil.segment_dataset import DEFAULT_TOLERANCE, segment_dataset


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="lerobot-maseil-segment", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy.path", dest="policy_path", required=True, type=Path, help="pretrained_model dir")
    parser.add_argument("--dataset.root", dest="dataset_root", required=True, type=Path)
    parser.add_argument("--dataset.repo_id", dest="repo_id", default=None, help="default: local/<root name>")
    parser.add_argument("--output_dir", "--output-dir", dest="output_dir", required=True, type=Path)
    parser.add_argument("--output_repo_id", dest="output_repo_id", default=None, help="default: <repo_id>_segmented")
    parser.add_argument(
        "--rule", choices=SEGMENTATION_RULES, default=None, help="default: the checkpoint's segmentation_rule"
    )
    parser.add_argument("--threshold", type=float, default=None, help="smoothed / filtered rule: changepoint_threshold")
    parser.add_argument("--min-segment-length", type=int, default=None)
    parser.add_argument("--zeta", type=int, default=None, help="map_drop rule: map_drop_zeta")
    parser.add_argument("--k", dest="k_segments", type=int, default=None, help="k_segments rule: segments per episode")
    parser.add_argument("--episodes", type=int, nargs="+", default=None, help="source episode indices (default: all)")
    parser.add_argument("--plots", type=int, default=0, help="plot the first N episodes")
    parser.add_argument("--batch-size", type=int, default=8, help="episodes per E-step batch")
    parser.add_argument("--tolerance", type=int, default=DEFAULT_TOLERANCE, help="boundary match window, steps")
    parser.add_argument(
        "--end-margin",
        type=int,
        default=DEFAULT_END_MARGIN,
        help="drop the last true boundary when fewer frames follow it",
    )
    parser.add_argument("--device", default=None, help="default: the checkpoint's device")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    result = segment_dataset(
        args.policy_path,
        args.dataset_root,
        args.output_dir,
        repo_id=args.repo_id,
        output_repo_id=args.output_repo_id,
        rule=args.rule,
        threshold=args.threshold,
        min_segment_length=args.min_segment_length,
        zeta=args.zeta,
        k_segments=args.k_segments,
        episodes=args.episodes,
        plots=args.plots,
        batch_size=args.batch_size,
        tolerance=args.tolerance,
        end_margin=args.end_margin,
        overwrite=args.overwrite,
        device=args.device,
    )
    summary = result.summary
    line = f"wrote {result.output_dir} ({summary['n_episodes']} episodes, rule {summary['segmentation']['rule']}"
    if summary["ground_truth"]:
        s = summary["boundary_score"]
        line += f", boundary P/R/F1 (+-{summary['tolerance']}) {s['precision']:.3f}/{s['recall']:.3f}/{s['f1']:.3f}"
    if "skill_subtask_nmi" in summary:
        line += f", skill-subtask NMI {summary['skill_subtask_nmi']:.3f}"
    print(line + f", {summary['seconds_per_episode']:.3f} s per episode)")


def cli() -> None:
    """The console script: `main` with one-line errors (lerobot_maseil.command_line)."""
    run_command(main, "lerobot-maseil-segment")


if __name__ == "__main__":
    cli()

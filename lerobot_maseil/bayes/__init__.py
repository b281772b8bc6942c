"""The Bayesian core of MASEIL, pure torch: ALPaCA, multi-head ALPaCA, PCOC, MOCA and segmentation rules.

Nothing here imports lerobot; see ../shared/design/maths.md for the equations each function implements.
"""

from .alpaca import AlpacaPrior, Prior, SegmentStats, Stats, log_evidence, score_heads, segment_log_evidence
from .moca import FilterOutput, Moca, SmootherOutput, run_length_filter, run_length_smoother
from .pcoc import PcocPrior, PcocStats
from .run_length_predictive import run_length_log_predictive
from .segmentation import (
    BoundaryScore,
    boundary_score,
    changepoint_steps,
    k_segment_changepoints,
    map_drop_changepoints,
    smoothed_changepoints,
    split_long_segments,
)

__all__ = [
    "AlpacaPrior",
    "BoundaryScore",
    "FilterOutput",
    "Moca",
    "PcocPrior",
    "PcocStats",
    "Prior",
    "SegmentStats",
    "SmootherOutput",
    "Stats",
    "boundary_score",
    "changepoint_steps",
    "k_segment_changepoints",
    "log_evidence",
    "map_drop_changepoints",
    "run_length_filter",
    "run_length_log_predictive",
    "run_length_smoother",
    "score_heads",
    "segment_log_evidence",
    "smoothed_changepoints",
    "split_long_segments",
]

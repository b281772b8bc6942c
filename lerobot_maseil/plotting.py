"""Plots a person looks at: the run-length belief over time (the paper's Figure 2) with changepoints."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lerobot_maseil.io_utils import replaced_file


def plot_run_length_belief(
    path: str | Path,
    log_posterior: np.ndarray,
    *,
    changepoint_prob: np.ndarray | None = None,
    true_changepoints: Sequence[int] = (),
    detected_changepoints: Sequence[int] = (),
    title: str = "",
) -> Path:
    """Save a PNG: p(r_t | y_{1:t}) as a grey image (time on x, run length on y), true boundaries in green,
    detected in red dashes, and below it p(changepoint at t | all) when given. Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    belief = np.exp(np.asarray(log_posterior, dtype=np.float64))  # (T, R)
    steps, runs = belief.shape
    rows = 2 if changepoint_prob is not None else 1
    fig, axes = plt.subplots(
        rows,
        1,
        figsize=(11, 4.2 if rows == 1 else 5.6),
        sharex=True,
        squeeze=False,
        gridspec_kw={"height_ratios": [3, 1][:rows]},
    )
    ax = axes[0, 0]
    ax.imshow(
        belief.T,
        origin="lower",
        aspect="auto",
        cmap="Greys",
        vmin=0,
        vmax=1,
        extent=(-0.5, steps - 0.5, -0.5, runs - 0.5),
    )
    ax.plot(np.arange(steps), belief.argmax(1), color="tab:blue", lw=0.8, alpha=0.7, label="MAP run length")
    for i, t in enumerate(true_changepoints):
        ax.axvline(t, color="tab:green", lw=1.5, alpha=0.8, label="true boundary" if i == 0 else None)
    for i, t in enumerate(detected_changepoints):
        ax.axvline(t, color="tab:red", lw=1.2, ls="--", label="detected" if i == 0 else None)
    ax.set_ylabel("run length r")
    ax.set_title(title or "run-length belief p(r_t | data up to t)")
    ax.legend(loc="upper left", fontsize=8)
    if changepoint_prob is not None:
        ax2 = axes[1, 0]
        ax2.plot(np.arange(steps), changepoint_prob, color="black", lw=1)
        for t in true_changepoints:
            ax2.axvline(t, color="tab:green", lw=1.5, alpha=0.8)
        ax2.set_ylim(0, 1.05)
        ax2.set_ylabel("p(cp | all)")
    axes[-1, 0].set_xlabel("step t")
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=110)
    return path


def save_figure(fig, path: str | Path, dpi: int = 120) -> None:
    """Write a matplotlib figure as a PNG via a temp file and rename (never half-written), then close it."""
    import matplotlib.pyplot as plt

    try:
        with replaced_file(Path(path), suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        plt.close(fig)

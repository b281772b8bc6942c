"""`make demo-synthetic`: MOCA changepoint recovery on synthetic switching streams.

1. Switching random linear maps seen through their true features: the ALPaCA prior is the true prior.
2. Switching sinusoids: an MLP backbone and the ALPaCA prior meta-trained by minimising the MOCA NLL
   (as in the MOCA paper), then scored on fresh streams.

Writes `report.json` (boundary precision/recall/F1 within +-3 steps, smoothed rule) and, per experiment, a
plot of the run-length belief over time with true and detected changepoints (the paper's Figure 2).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from .. import synthetic
from ..bayes import alpaca, moca, segmentation
from ..io_utils import write_json_atomic
from ..plotting import plot_run_length_belief

TOLERANCE = 3


def _score_and_plot(model: moca.Moca, stream: synthetic.Stream, plot_path: Path, title: str) -> dict:
    filtered, smoothed = model.changepoint_posterior(stream.x, stream.y)
    found = segmentation.smoothed_changepoints(smoothed.changepoint_prob, 0.5, min_segment_length=5)
    true_steps = segmentation.changepoint_steps(stream.changepoints)
    found_steps = segmentation.changepoint_steps(found)
    score = segmentation.BoundaryScore(0, 0, 0)
    for predicted, true in zip(found_steps, true_steps):
        score = score + segmentation.boundary_score(predicted, true, TOLERANCE)
    plot_run_length_belief(
        plot_path,
        filtered.log_posterior[0].numpy(),
        changepoint_prob=smoothed.changepoint_prob[0].numpy(),
        true_changepoints=true_steps[0],
        detected_changepoints=found_steps[0],
        title=title,
    )
    return {
        "sequences": int(stream.x.shape[0]),
        "steps_per_sequence": int(stream.x.shape[1]),
        "true_boundaries": score.true_positives + score.false_negatives,
        "precision": round(score.precision, 4),
        "recall": round(score.recall, 4),
        "f1": round(score.f1, 4),
        "plot": str(plot_path),
    }


def _mean(values) -> float:
    """Mean of the iterations that ran (a run of fewer than 10 has fewer than 10 to average)."""
    return sum(values) / len(values)


def run(out: Path, iterations: int = 300, seed: int = 0) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"tolerance_steps": TOLERANCE, "rule": "smoothed p(changepoint) > 0.5, min segment 5"}

    stream = synthetic.switching_linear_stream(16, 400, seed=seed + 1)
    prior = alpaca.AlpacaPrior(4, 2, prior_var=1.0, noise_var=0.05**2 + 1e-4)
    model = moca.Moca(torch.nn.Identity(), prior, max_run_length=100, hazard=1 / 50)
    report["linear_maps_true_features"] = _score_and_plot(
        model, stream, out / "run_length_linear.png", "switching linear maps, true features: run-length belief"
    )
    print(f"linear maps, true features: F1 {report['linear_maps_true_features']['f1']:.3f}")

    start = time.perf_counter()
    trained = synthetic.meta_train_sinusoid(iterations, seed=seed, progress=True)
    seconds = time.perf_counter() - start
    fresh = synthetic.switching_sinusoid_stream(32, 200, seed=seed + 10_000)
    report["sinusoids_meta_trained"] = _score_and_plot(
        trained.model, fresh, out / "run_length_sinusoid.png", "switching sinusoids, meta-trained MLP + ALPaCA"
    )
    report["sinusoids_meta_trained"].update(
        iterations=iterations,
        train_seconds=round(seconds, 1),
        nll_first_10=round(_mean(trained.losses[:10]), 3),
        nll_last_10=round(_mean(trained.losses[-10:]), 3),
    )
    print(
        f"sinusoids, meta-trained ({iterations} iterations, {seconds:.0f} s): F1 {report['sinusoids_meta_trained']['f1']:.3f}"
    )
    write_json_atomic(out / "report.json", report)
    print(f"wrote {out / 'report.json'} and plots in {out}")
    return report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"))
    parser.add_argument("--iterations", type=int, default=300, help="meta-training iterations on sinusoids")
    parser.add_argument("--seed", type=int, default=0)
    # The per-step tensors here are tiny: with several threads OpenMP spin-waits, and on a loaded 2-core
    # machine one meta-training iteration took 2.4-8.5 s against 0.7-0.9 s with one thread (measured).
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: fastest here)")
    args = parser.parse_args(argv)
    if args.iterations < 1:
        parser.error("--iterations must be >= 1")
    if args.threads < 1:
        parser.error("--threads must be >= 1")
    torch.set_num_threads(args.threads)
    run(args.out, args.iterations, args.seed)


if __name__ == "__main__":
    main()

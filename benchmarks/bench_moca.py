"""MOCA filter throughput and memory on CPU: every form of the run-length predictive, side by side, one run.

Shape of the issue: B=32 sequences, T=250 steps, R=100 run lengths, n_phi=32 features, n_y=9 actions.
Modes: forward (run-length predictive + filter, no autograd), forward+backward (autograd through both,
gradient w.r.t. features and prior), smoother (forward + backward smoothing pass, no autograd). Without
autograd the default path runs MOCA's compiled C kernels; the "torch" rows run the same maths in torch alone.
Steps/s = B*T / median wall time of the repeats after one untimed warm-up call. Each case runs in its own
subprocess so that its peak RSS is its own.

    python benchmarks/bench_moca.py --out benchmarks/results            # full
    python benchmarks/bench_moca.py --out /tmp/bench --quick             # small shapes, seconds
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

# Measured on this 2-core machine for the issue (not re-run here): the StanfordASL MOCA reference.
REFERENCE = {"forward": 1034.0, "forward+backward": 418.0, "peak_gib": 15.7}
TARGETS = {"forward": 50_000.0, "forward+backward": 10_000.0, "peak_gib": 4.0}
# (form, block size, kernels): "compiled" is the default path (the C inference kernels of
# lerobot_maseil/bayes/_moca_native.c wherever no gradient is asked for); "torch" runs everything in torch.
CASES = [
    ("lattice", 0, "compiled"),
    ("lattice", 0, "torch"),
    ("blocked", 8, "torch"),
    ("blocked", 16, "torch"),
    ("blocked", 32, "torch"),
    ("banded", 0, "torch"),
    ("recursive", 0, "torch"),
]
MODES = ("forward", "forward+backward", "smoother")


def _run_case(method: str, block: int, mode: str, kernels: str, shape: dict, repeats: int) -> dict:
    import contextlib

    import torch

    from lerobot_maseil.bayes import _native, alpaca, moca

    if kernels == "compiled" and not _native.available():
        raise SystemExit("the compiled MOCA kernels are unavailable here (no working C compiler?)")
    path = _native.torch_only if kernels == "torch" else contextlib.nullcontext

    torch.manual_seed(0)
    b, t, r, n_phi, n_y = shape["B"], shape["T"], shape["R"], shape["n_phi"], shape["n_y"]
    prior_module = alpaca.AlpacaPrior(n_phi, n_y)
    phi = torch.randn(b, t, n_phi) / math.sqrt(n_phi)
    y = torch.randn(b, t, n_y)
    kwargs = dict(method=method, block_size=block or moca.DEFAULT_BLOCK_SIZE)

    def once():
        with path():
            _once()

    def _once():
        if mode == "forward+backward":
            features = phi.clone().requires_grad_(True)
            ll = moca.run_length_log_predictive(prior_module(), features, y, r, **kwargs)
            moca.run_length_filter(ll, -3.0).nll.sum().backward()
            return
        with torch.no_grad():
            ll = moca.run_length_log_predictive(prior_module(), phi, y, r, **kwargs)
            filtered = moca.run_length_filter(ll, -3.0)
            if mode == "smoother":
                moca.run_length_smoother(ll, filtered, -3.0)

    baseline_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if repeats > 1:
        once()  # warm-up, not timed: the first call pays for allocator growth and page faults
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        once()
        times.append(time.perf_counter() - start)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    seconds = statistics.median(times)
    return {
        "method": method,
        "block_size": block or None,
        "kernels": kernels,
        "mode": mode,
        "seconds": seconds,
        "steps_per_s": b * t / seconds,
        "peak_rss_gib": peak_kib / 2**20,
        "peak_above_setup_gib": max(peak_kib - baseline_kib, 0) / 2**20,
        "threads": torch.get_num_threads(),
        "repeats": repeats,
    }


def _machine_probe() -> dict:
    """How fast this machine is right now: shared 2-core VMs drift by ~2x between runs (and within one), so
    the table records a fixed compute-bound and a fixed memory-bound workload beside its timings."""
    import torch

    a = torch.randn(1024, 1024)
    x, y = torch.randn(8 * 2**20), torch.randn(8 * 2**20)

    def best(fn, n):
        fn()
        times = []
        for _ in range(n):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times)

    return {
        "sgemm_gflops": 2 * 1024**3 / best(lambda: a @ a, 10) / 1e9,
        "add_gbytes_per_s": 3 * 4 * x.numel() / best(lambda: x + y, 10) / 1e9,
    }


def _markdown(results: list[dict], shape: dict, probes: list[dict]) -> str:
    lines = [
        f"# MOCA filter on CPU: B={shape['B']}, T={shape['T']}, R={shape['R']}, n_phi={shape['n_phi']}, n_y={shape['n_y']}",
        "",
        "Steps/s = B*T per second (median of the repeats after one untimed warm-up); peak = peak RSS of the case's own process.",
        f"Reference (StanfordASL MOCA, measured for the issue on this machine type): {REFERENCE['forward']:,.0f} steps/s "
        f"forward, {REFERENCE['forward+backward']:,.0f} forward+backward, {REFERENCE['peak_gib']} GiB peak.",
        f"Targets: >= {TARGETS['forward']:,.0f} forward, >= {TARGETS['forward+backward']:,.0f} forward+backward, "
        f"<= {TARGETS['peak_gib']} GiB.",
        "Machine probe (before / after the cases): sgemm 1024^2 "
        + " / ".join(f"{p['sgemm_gflops']:.0f}" for p in probes)
        + " GFLOP/s, elementwise add of 8M floats into a fresh tensor "
        + " / ".join(f"{p['add_gbytes_per_s']:.1f}" for p in probes)
        + " GB/s. 'x blocked 16' compares forms within this run, which holds across machine drift.",
        "",
        "| form | block | kernels | mode | seconds | steps/s | x reference | x blocked 16 | peak RSS GiB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    same_run = {r["mode"]: r["steps_per_s"] for r in results if r["method"] == "blocked" and r["block_size"] == 16}
    for res in results:
        ref = REFERENCE.get(res["mode"])
        ratio = f"{res['steps_per_s'] / ref:.1f}" if ref else "-"
        versus = f"{res['steps_per_s'] / same_run[res['mode']]:.2f}" if res["mode"] in same_run else "-"
        lines.append(
            f"| {res['method']} | {res['block_size'] or '-'} | {res['kernels']} | {res['mode']} | {res['seconds']:.3f} | "
            f"{res['steps_per_s']:,.0f} | {ratio} | {versus} | {res['peak_rss_gib']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--quick", action="store_true", help="small shapes, to check the script runs")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--case", help=argparse.SUPPRESS)  # internal: run one case in this process
    args = parser.parse_args(argv)
    shape = {"B": 32, "T": 250, "R": 100, "n_phi": 32, "n_y": 9}
    if args.quick:
        shape = {"B": 4, "T": 40, "R": 16, "n_phi": 8, "n_y": 3}
    if args.case:
        method, block, mode, kernels = args.case.split(":")
        repeats = 1 if method == "recursive" and not args.quick else args.repeats
        print(json.dumps(_run_case(method, int(block), mode, kernels, shape, repeats)))
        return

    probes = [_machine_probe()]
    results = []
    for method, block, kernels in CASES:
        for mode in MODES:
            case = f"{method}:{block}:{mode}:{kernels}"
            cmd = [sys.executable, __file__, "--case", case, "--repeats", str(args.repeats)]
            if args.quick:
                cmd.append("--quick")
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                raise SystemExit(f"case {case} failed:\n{proc.stderr[-2000:]}")
            res = json.loads(proc.stdout.strip().splitlines()[-1])
            results.append(res)
            print(
                f"{method:9s} block={block or '-':>2} {kernels:8s} {mode:17s} {res['steps_per_s']:>10,.0f} steps/s  "
                f"peak {res['peak_rss_gib']:.2f} GiB",
                flush=True,
            )

    probes.append(_machine_probe())
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from lerobot_maseil.io_utils import write_json_atomic, write_text_atomic

    name = "moca_quick" if args.quick else "moca"
    payload = {
        "shape": shape,
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count()},
        "reference": REFERENCE,
        "targets": TARGETS,
        "machine_probe": {"before": probes[0], "after": probes[1]},
        "results": results,
    }
    write_json_atomic(args.out / f"{name}.json", payload)
    write_text_atomic(args.out / f"{name}.md", _markdown(results, shape, probes))
    print(f"wrote {args.out / (name + '.json')} and {args.out / (name + '.md')}")


if __name__ == "__main__":
    main()

"""Benchmark the scripted Franka Kitchen expert: success and episode length per subtask and per task order.

Run: .venv/bin/python benchmarks/bench_kitchen_expert.py [--seeds 10] [--random-orders 100] [--action-noise 0.05]
Writes benchmarks/results/kitchen_expert.json and .md. Per subtask: `--seeds` rollouts of the subtask alone;
per order: the 4 named orders x `--seeds` and `--random-orders` random feasible 4-subtask orders (1 rollout
each, order sample seeded by --order-seed). `--all-orders` also runs every one of the 840 4-subtask orders
once, which is how the feasibility rule in expert.py was measured.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from lerobot_maseil.kitchen.expert import (
    all_orders,
    infeasible_reason,
    make_env,
    rollout_expert,
    sample_feasible_orders,
)
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS, SUBTASKS

RESULTS = Path(__file__).parent / "results"
MAX_STEPS_SINGLE = 200
MAX_STEPS_ORDER = 600


def _run(order, seed, noise, max_steps, env_cache):
    """One rollout on a cached env (env creation costs ~0.3 s); returns the info dict plus wall time."""
    key = tuple(sorted(order))
    if key not in env_cache:
        env_cache[key] = make_env(order, MAX_STEPS_ORDER + 1)
    t0 = time.perf_counter()
    _, info = rollout_expert(order, seed=seed, action_noise=noise, max_steps=max_steps, env=env_cache[key])
    info["wall_s"] = time.perf_counter() - t0
    return info


_WORKER_ENVS: dict = {}


def _worker(job):
    """Pool worker: (order, seed, noise) -> info, with a per-process env cache."""
    warnings.filterwarnings("ignore")
    order, seed, noise = job
    return _run(order, seed, noise, MAX_STEPS_ORDER, _WORKER_ENVS) | {"order": list(order)}


def _summary(infos):
    lengths = [i["length"] for i in infos if i["success"]]
    return {
        "n": len(infos),
        "success_rate": float(np.mean([i["success"] for i in infos])) if infos else 0.0,
        "mean_score": float(np.mean([i["score"] for i in infos])) if infos else 0.0,
        "median_length_success": float(np.median(lengths)) if lengths else None,
        "p90_length_success": float(np.percentile(lengths, 90)) if lengths else None,
        "max_length_success": int(max(lengths)) if lengths else None,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--random-orders", type=int, default=100)
    parser.add_argument("--order-seed", type=int, default=0)
    parser.add_argument("--action-noise", type=float, default=0.05)
    parser.add_argument("--all-orders", action="store_true")
    parser.add_argument("--workers", type=int, default=1, help="processes for the random / all-order rollouts")
    parser.add_argument("--out", type=Path, default=RESULTS / "kitchen_expert")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    env_cache: dict = {}
    steps = 0
    wall = 0.0
    results = {"action_noise": args.action_noise, "seeds": args.seeds, "subtasks": {}, "named_orders": {}}

    def run(order, seed, max_steps):
        nonlocal steps, wall
        info = _run(order, seed, args.action_noise, max_steps, env_cache)
        steps += info["length"]
        wall += info["wall_s"]
        return info

    for name in SUBTASKS:
        infos = [run((name,), s, MAX_STEPS_SINGLE) for s in range(args.seeds)]
        results["subtasks"][name] = _summary(infos) | {"lengths": [i["length"] for i in infos]}
        print(name, results["subtasks"][name], flush=True)
    for key, order in NAMED_TASK_ORDERS.items():
        infos = [run(order, s, MAX_STEPS_ORDER) for s in range(args.seeds)]
        results["named_orders"][key] = _summary(infos) | {
            "order": list(order),
            "feasible": infeasible_reason(order) is None,
            "scores": [i["score"] for i in infos],
            "lengths": [i["length"] for i in infos],
        }
        print(key, results["named_orders"][key], flush=True)

    def run_many(jobs):
        nonlocal steps, wall
        if args.workers > 1:
            with multiprocessing.get_context("fork").Pool(args.workers) as pool:
                infos = pool.map(_worker, jobs, chunksize=4)
        else:
            infos = [_worker(j) for j in jobs]
        steps += sum(i["length"] for i in infos)
        wall += sum(i["wall_s"] for i in infos)
        return infos

    orders = sample_feasible_orders(args.random_orders, args.order_seed)
    rnd = run_many([(o, 1000 + k, args.action_noise) for k, o in enumerate(orders)])
    results["random_feasible_orders"] = _summary(rnd) | {
        "order_seed": args.order_seed,
        "failures": [{"order": i["order"], "score": i["score"], "phase": i["phase"]} for i in rnd if not i["success"]],
    }
    print("random", {k: v for k, v in results["random_feasible_orders"].items() if k != "failures"}, flush=True)
    if args.all_orders:
        allr = run_many([(o, 2000 + k, args.action_noise) for k, o in enumerate(all_orders(4))])
        by_pos = defaultdict(list)
        for i in allr:
            by_pos["infeasible (rule)" if infeasible_reason(i["order"]) else "feasible (rule)"].append(i)
        results["all_orders"] = {k: _summary(v) for k, v in by_pos.items()} | {
            "failures": [
                {"order": i["order"], "score": i["score"], "phase": i["phase"], "rule": infeasible_reason(i["order"])}
                for i in allr
                if not i["success"]
            ]
        }
    results["env_steps_per_s"] = steps / wall
    results["demos_per_minute_4_subtasks"] = (
        60.0 / (results["random_feasible_orders"]["median_length_success"] / results["env_steps_per_s"])
        if results["random_feasible_orders"]["median_length_success"]
        else 0.0
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(results, indent=1))
    args.out.with_suffix(".md").write_text(_markdown(results))
    print(f"env steps/s {results['env_steps_per_s']:.0f}, demos/min {results['demos_per_minute_4_subtasks']:.1f}")
    return results


def _markdown(r) -> str:
    lines = [
        f"# Scripted kitchen expert (action noise {r['action_noise']})",
        "",
        "| subtask | success | median len | max len |",
        "|---|---|---|---|",
    ]
    for k, v in r["subtasks"].items():
        lines.append(
            f"| {k} | {v['success_rate']:.0%} ({v['n']}) | {v['median_length_success']} | {v['max_length_success']} |"
        )
    lines += ["", "| order | feasible | success | mean score | median len |", "|---|---|---|---|---|"]
    for k, v in r["named_orders"].items():
        lines.append(
            f"| {k} | {v['feasible']} | {v['success_rate']:.0%} ({v['n']}) | {v['mean_score']:.2f} | {v['median_length_success']} |"
        )
    rf = r["random_feasible_orders"]
    lines += [
        "",
        f"Random feasible 4-subtask orders (N={rf['n']}, order seed {rf['order_seed']}): success "
        f"{rf['success_rate']:.0%}, mean score {rf['mean_score']:.2f}, median length {rf['median_length_success']}, "
        f"p90 {rf['p90_length_success']}.",
        "",
        "Failures:",
    ]
    lines += [f"- {f['order']}: score {f['score']}, ended in {f['phase']}" for f in rf["failures"]] or ["- none"]
    if "all_orders" in r:
        lines += ["", "All 840 4-subtask orders, 1 rollout each:"]
        lines += [
            f"- {k}: {v['success_rate']:.0%} of {v['n']}, median len {v['median_length_success']}"
            for k, v in r["all_orders"].items()
            if k != "failures"
        ]
    lines += [
        "",
        f"Env steps/s per process (expert + sim, one core each): {r['env_steps_per_s']:.0f}; "
        f"4-subtask demos/minute: {r['demos_per_minute_4_subtasks']:.1f}",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()

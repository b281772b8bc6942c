"""Open-loop replay of the human kitchen demos in FrankaKitchen-v1: how far does v1 drift from D4RL?

Each demo's actions are replayed from its own first state (qpos set, qvel zero) in `FrankaKitchenOrderedEnv`,
and the ordered score (0..4) is recorded. The demos were recorded in the original D4RL sim, so a perfect
replay would score 4/4; the gap is the sim mismatch (the demos' README quotes about 2-3 of 4). Also times
raw env steps/s. Writes benchmarks/results/kitchen_replay.json and .md.

    .venv/bin/python benchmarks/bench_kitchen_replay.py [--demos PATH] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from lerobot_maseil.kitchen.dataset import default_demos_path, load_human_demos
from lerobot_maseil.kitchen.env import FrankaKitchenOrderedEnv
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS


def replay_score(episode, robot_noise_ratio: float, object_noise_ratio: float, seed: int) -> int:
    """Ordered score of one demo's actions replayed open-loop from its first state."""
    env = FrankaKitchenOrderedEnv(
        episode.task_order,
        episode_length=len(episode.actions),
        robot_noise_ratio=robot_noise_ratio,
        object_noise_ratio=object_noise_ratio,
    )
    env.reset(seed=seed, options={"state": episode.states[0]})
    info = {}
    for action in episode.actions:
        _, _, _, _, info = env.step(action)
    env.close()
    return int(info["score"])


def steps_per_second(n_steps: int = 500) -> float:
    env = FrankaKitchenOrderedEnv("MKSH", episode_length=n_steps)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (n_steps, 9))
    start = time.perf_counter()
    for action in actions:
        env.step(action)
    return n_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    episodes = load_human_demos(args.demos)
    name_of = {order: name for name, order in NAMED_TASK_ORDERS.items()}
    settings = {"v1_noise": (0.01, 0.0005), "no_noise": (0.0, 0.0)}
    results: dict = {"orders": {}, "settings": {k: list(v) for k, v in settings.items()}}
    start = time.perf_counter()
    for setting, (robot_noise, object_noise) in settings.items():
        for i, episode in enumerate(episodes):
            score = replay_score(episode, robot_noise, object_noise, seed=i)
            entry = results["orders"].setdefault(name_of[episode.task_order], {"task_order": list(episode.task_order)})
            entry.setdefault(setting, []).append(score)
    replay_s = time.perf_counter() - start
    n_steps = 2 * sum(len(ep.actions) for ep in episodes)
    for entry in results["orders"].values():
        for setting in settings:
            entry[f"{setting}_mean"] = float(np.mean(entry[setting]))
    results["overall"] = {s: float(np.mean([x for e in results["orders"].values() for x in e[s]])) for s in settings}
    results["env_steps_per_s_random_actions"] = steps_per_second()
    results["env_steps_per_s_replay"] = n_steps / replay_s
    results["n_episodes"] = len(episodes)
    results["machine"] = f"{platform.processor() or platform.machine()}, 1 process"
    results["demos"] = str(args.demos or default_demos_path())

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "kitchen_replay.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = [
        "# Kitchen human-demo open-loop replay in FrankaKitchen-v1",
        "",
        "Ordered score (max 4) of each demo's actions replayed from its own first state.",
        "",
        "| order | episodes | mean score, v1 obs noise | mean score, no noise |",
        "|---|---|---|---|",
    ]
    for name, entry in sorted(results["orders"].items()):
        lines.append(
            f"| {name} | {len(entry['v1_noise'])} | {entry['v1_noise_mean']:.2f} | {entry['no_noise_mean']:.2f} |"
        )
    lines += [
        f"| all | {len(episodes)} | {results['overall']['v1_noise']:.2f} | {results['overall']['no_noise']:.2f} |",
        "",
        f"Env steps/s (one process, random actions): {results['env_steps_per_s_random_actions']:.0f}; "
        f"during replay incl. env construction: {results['env_steps_per_s_replay']:.0f}.",
        "",
        "Regenerate: `.venv/bin/python benchmarks/bench_kitchen_replay.py`.",
    ]
    (args.out / "kitchen_replay.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Why kitchen boundary F1 stays near 0.5: the MASEIL E-step alone on the human demos, held out by order.

For each target order (MBLS, MKSH, MKTL) the E-step (MOCA on the segmenter backbone, built by `Maseil` from
`configs/train_maseil_kitchen.json`'s policy fields) is trained alone on windows of the other orders'
demos, then segments every demo of the target (none trained on) with `segment_dataset.segment_episodes`,
and is scored against the ground-truth subtask boundaries (`true_boundaries`, as `lerobot-maseil-segment`).
Training the E-step alone gives the E-step of a full MASEIL training: the loss is E-NLL + NELBO, the two
parts have separate parameters and the hard segmentation passes no gradient back, so only gradient
clipping (over all parameters at once) couples them.

Besides F1 within +-10 steps it records what explains the gap: how many cuts per demo the rule makes (the
truth has 3, or 2 when the last completion is within 40 steps of the end), F1 within +-20, the signed
offset of the nearest cut to each completion by its position in the order, and the number of segments of
the MAP segmentation under the filter's own prior (the best exact K-segmentation's log evidence plus
(K - 1) log lambda + (T - K) log(1 - lambda), maximised over K): how finely the evidence itself cuts,
with no threshold or minimum length. Variants: the default config, the same config untrained (the
backbone and prior at their initial values), the segmenter on the robot state only, hazard 1/200, and 4x
the training steps. Writes benchmarks/results/segmentation.{json,md}.

Each (variant, target, seed) run is a stage of the experiments' stage runner under --run-dir: an interrupted
run resumes at the first unfinished one, and a run with other seeds or variants reuses the finished ones.

    .venv/bin/python benchmarks/bench_segmentation.py [--steps 250] [--seeds 0,1] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import re
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.bayes import segmentation
from lerobot_maseil.experiments.kitchen_protocol import DEFAULT_TRAIN_CONFIG
from lerobot_maseil.experiments.stages import run_stage, write_report_files
from lerobot_maseil.ground_truth import SUBTASK_BOUNDARY, true_boundaries
from lerobot_maseil.kitchen.dataset import KITCHEN_FEATURES, episode_frames, load_human_demos, select_orders
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS
from lerobot_maseil.policy import MaseilConfig, MaseilPolicy, estep
from lerobot_maseil.policy.processor_maseil import make_maseil_pre_post_processors
from lerobot_maseil.segment_dataset import segment_episodes

TARGETS = ("MBLS", "MKSH", "MKTL")
KEYS = (OBS_STATE, OBS_ENV_STATE, ACTION)
VARIANTS = {  # name -> (config overrides, training-steps multiplier)
    "default": ({}, 1),
    "untrained": ({}, 0),
    "segmenter_features=robot": ({"segmenter_features": "robot"}, 1),
    "hazard=1/200": ({"hazard": 1 / 200}, 1),
    "4x steps": ({}, 4),
}
TOLERANCE = 10
MAX_MAP_SEGMENTS = 60


def kitchen_config(**overrides) -> MaseilConfig:
    policy = json.loads(DEFAULT_TRAIN_CONFIG.read_text())["policy"]
    fields = {k: v for k, v in policy.items() if k not in ("type", "push_to_hub")} | overrides
    shape = {k: tuple(KITCHEN_FEATURES[k]["shape"]) for k in KEYS}
    return MaseilConfig(
        input_features={
            OBS_STATE: PolicyFeature(FeatureType.STATE, shape[OBS_STATE]),
            OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, shape[OBS_ENV_STATE]),
        },
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, shape[ACTION])},
        **fields,
    )


def dataset_stats(episodes: list[dict]) -> dict:
    """Mean / std of every feature over all frames (what lerobot-train hands the processor factory)."""
    stats = {}
    for key in KEYS:
        values = np.concatenate([ep[key] for ep in episodes])
        stats[key] = {"mean": torch.from_numpy(values.mean(0)), "std": torch.from_numpy(values.std(0))}
    return stats


def sample_windows(episodes: list[dict], batch: int, steps: int, rng: np.random.Generator) -> tuple[dict, torch.Tensor]:
    """LeRobot's sampling with delta indices 0..steps-1: a uniform anchor frame, the next `steps` frames of
    its episode, padded (and masked) past the episode's end."""
    sizes = np.array([len(ep[ACTION]) for ep in episodes])
    flat = rng.integers(0, sizes.sum(), batch)
    which = np.searchsorted(np.cumsum(sizes), flat, side="right")
    starts = flat - (np.cumsum(sizes) - sizes)[which]
    out = {key: np.zeros((batch, steps, episodes[0][key].shape[-1]), np.float32) for key in KEYS}
    mask = np.zeros((batch, steps), bool)
    for i, (e, s) in enumerate(zip(which, starts)):
        n = min(steps, sizes[e] - s)
        for key in KEYS:
            out[key][i, :n] = episodes[e][key][s : s + n]
        mask[i, :n] = True
    return {k: torch.from_numpy(v) for k, v in out.items()}, torch.from_numpy(mask)


def train_e_step(config: MaseilConfig, episodes: list[dict], steps: int, seed: int):
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    policy = MaseilPolicy(config)
    preprocessor, _ = make_maseil_pre_post_processors(config, dataset_stats(episodes))
    model = policy.model
    params = list(model.segmenter.parameters())
    optimizer = torch.optim.AdamW(params, lr=config.optimizer_lr, weight_decay=config.optimizer_weight_decay)
    last = None  # training loss of the last step; None when no step runs (the untrained variant)
    for _ in range(steps):
        raw, mask = sample_windows(episodes, 8, config.chunk_size, rng)
        batch = preprocessor(raw)
        state, env_state, action = (torch.where(mask[..., None], batch[k], 0.0) for k in KEYS)
        nll = model.segmenter(model.segmenter_inputs(state, env_state), action, mask).nll
        loss = nll.sum() / mask.sum()
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, config.optimizer_grad_clip_norm)
        optimizer.step()
        last = loss.item()
    policy.eval()
    return policy, preprocessor, last


@torch.no_grad()
def held_out_evidence(policy, preprocessor, episodes: list[dict], with_map: bool) -> dict:
    """E-NLL per step of the held-out episodes, and (with_map) the number of segments of each one's MAP
    segmentation under the filter's prior (see the module docstring)."""
    model, config = policy.model, policy.config
    hazard_logit = model.segmenter.hazard_logit
    log_hazard, log_stay = (torch.nn.functional.logsigmoid(x).item() for x in (hazard_logit, -hazard_logit))
    nll, steps, counts = 0.0, 0, []
    for ep in episodes:
        n = len(ep[ACTION])
        batch = preprocessor({k: torch.from_numpy(ep[k])[None] for k in KEYS})
        mask = torch.ones(1, n, dtype=torch.bool)
        cuts = estep.e_step(model, batch[OBS_STATE], batch[OBS_ENV_STATE], batch[ACTION], mask)
        ll = cuts.ll.double()  # (1, n, R)
        nll += float(cuts.filtered.nll.double().sum())
        steps += n
        if with_map:
            ks = range(math.ceil(n / config.max_run_length), min(MAX_MAP_SEGMENTS, n) + 1)
            scores = [
                float(segmentation.k_segment_changepoints(ll, k).log_evidence[0])
                + (k - 1) * log_hazard
                + (n - k) * log_stay
                for k in ks
            ]
            counts.append(list(ks)[int(np.argmax(scores))])
    out = {"held_out_e_nll": nll / steps}
    if with_map:
        out["map_segments_per_demo"] = float(np.mean(counts))
    return out


def score_target(policy, preprocessor, episodes: list[dict], truths: list[list[int]], with_map: bool) -> dict:
    segs = segment_episodes(policy, preprocessor, episodes, progress=False)
    cuts = [s.changepoints for s in segs]
    total = {tol: segmentation.BoundaryScore(0, 0, 0) for tol in (TOLERANCE, 2 * TOLERANCE)}
    offsets: dict[int, list[int]] = {}
    for found, truth in zip(cuts, truths, strict=True):
        for tol in total:
            total[tol] = total[tol] + segmentation.boundary_score(found, truth, tol)
        for k, t in enumerate(truth):
            if found:
                offsets.setdefault(k, []).append(min(found, key=lambda c: abs(c - t)) - t)
    s10, s20 = total[TOLERANCE], total[2 * TOLERANCE]
    result = {
        "f1": s10.f1,
        "precision": s10.precision,
        "recall": s10.recall,
        "f1_tol20": s20.f1,
        "cuts_per_demo": float(np.mean([len(c) for c in cuts])),
        "true_per_demo": float(np.mean([len(t) for t in truths])),
        "nearest_cut_offset_median": {str(k + 1): float(np.median(v)) for k, v in sorted(offsets.items())},
    }
    return result | held_out_evidence(policy, preprocessor, episodes, with_map)


def train_and_score(overrides: dict, steps: int, seed: int, with_map: bool, episodes: tuple) -> dict:
    """One run: the E-step trained alone on the training episodes, then scored on the held-out ones."""
    began = time.perf_counter()
    train, held_out, truths = episodes
    policy, preprocessor, e_nll = train_e_step(kitchen_config(**overrides), train, steps, seed)
    run = score_target(policy, preprocessor, held_out, truths, with_map)
    return run | {"seed": seed, "e_nll": e_nll, "wall_s": time.perf_counter() - began}


def markdown(results: dict) -> str:
    a = results["args"]
    lines = [
        "# Kitchen segmentation: the E-step alone, human demos, held out by order",
        "",
        f"`python benchmarks/bench_segmentation.py --steps {a['steps']} --seeds {','.join(map(str, a['seeds']))}`",
        "",
        f"{a['steps']} training steps of batch 8 (x4 for '4x steps', none for 'untrained') on the other orders' demos; every demo of "
        f"the target segmented by the configured rule (smoothed, threshold 0.97, min length 15); boundary F1 "
        f"within +-{TOLERANCE} steps against the subtask completions; mean over seeds {a['seeds']}. "
        f"Compute {results['wall_s'] / 60:.1f} min, the runs' wall times summed ({results['machine']}).",
        "",
        "| variant | target | F1 +-10 (P / R) | F1 +-20 | cuts per demo (true) | MAP segments per demo | nearest cut - completion 1 / 2 / 3 (median steps) | held-out E-NLL per step |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for variant, by_target in results["variants"].items():
        for target, runs in by_target.items():

            def mean(key):
                return float(np.mean([r[key] for r in runs]))  # noqa: B023  (called in this iteration)

            offsets = " / ".join(
                f"{np.mean([r['nearest_cut_offset_median'][k] for r in runs]):+.1f}"
                for k in sorted(runs[0]["nearest_cut_offset_median"])
            )
            map_cell = f"{mean('map_segments_per_demo'):.1f}" if "map_segments_per_demo" in runs[0] else "-"
            lines.append(
                f"| {variant} | {target} | {mean('f1'):.2f} ({mean('precision'):.2f} / {mean('recall'):.2f}) | "
                f"{mean('f1_tol20'):.2f} | {mean('cuts_per_demo'):.1f} ({mean('true_per_demo'):.1f}) | {map_cell} | "
                f"{offsets} | {mean('held_out_e_nll'):.2f} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--run-dir", type=Path, default=Path("outputs/bench_segmentation"), help="the runs' stages")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or args.steps < 1:
        parser.error(
            f"--variants: unknown {unknown} (known: {list(VARIANTS)})" if unknown else "--steps: expected >= 1"
        )
    demos = load_human_demos(args.demos)
    results = {
        "args": {"steps": args.steps, "seeds": seeds},
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads",
        "variants": {},
    }
    for variant in variants:
        overrides, multiplier = VARIANTS[variant]
        for target in TARGETS:
            train = [episode_frames(ep) for ep in demos if ep.task_order != NAMED_TASK_ORDERS[target]]
            held_out = [episode_frames(ep) for ep in select_orders(demos, [target])]
            truths = [true_boundaries(ep[SUBTASK_BOUNDARY]) for ep in held_out]
            for seed in seeds:
                with_map, steps = variant in ("default", "untrained"), args.steps * multiplier
                work = (overrides, steps, seed, with_map, (train, held_out, truths))
                inputs = {"overrides": overrides, "steps": steps, "seed": seed, "with_map": with_map}
                stage = args.run_dir / re.sub(r"[^A-Za-z0-9]+", "_", variant) / target / f"seed{seed}"
                run = run_stage(stage, lambda _, w=work: train_and_score(*w), {**inputs, "demos": str(args.demos)})
                results["variants"].setdefault(variant, {}).setdefault(target, []).append(run)
                print(
                    f"{variant} {target} seed {seed}: F1 {run['f1']:.3f} cuts/demo {run['cuts_per_demo']:.1f}",
                    flush=True,
                )
    results["wall_s"] = sum(
        r["wall_s"] for by_target in results["variants"].values() for runs in by_target.values() for r in runs
    )
    write_report_files(args.out / "segmentation", results, markdown(results))
    print(markdown(results))


if __name__ == "__main__":
    main()

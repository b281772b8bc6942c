"""How well the hierarchy encoder does its job: PCOC's MAP skill against the heads' exact MAP skill.

Under `skill_posterior="exact"` (issue 14's ladder setting) PCOC on the segment's LSTM embedding is trained to
imitate the heads' exact posterior p(z | segment) and receives no gradient from, nor gives any to, the heads or
the segmenter; at adaptation it names each demo segment's skill (`skill_assignment="pcoc"`). So the encoder's
capacity shows in how often its MAP skill is the exact posterior's on the adaptation demos' segments. For each
ladder run folder, seed and cell this reads the checkpoint and demos that the cell's adaptation stage used
(`<cell>/<stage>/inputs.json`), cuts the demos as adaptation does, and counts agreeing segments. Labels are not
read. Writes JSON (per run and cell) and prints one line per run:

    .venv/bin/python benchmarks/skill_assignment_agreement.py --runs RUN_A RUN_B [--seeds 0,1,2] [--out F.json]
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.io_utils import write_json_atomic
from lerobot_maseil.policy import estep
from lerobot_maseil.policy.adapt_checkpoint import read_episodes
from lerobot_maseil.policy.adaptation import demo_batch
from lerobot_maseil.policy.checkpoint import load_checkpoint


@functools.lru_cache(maxsize=1)
def _policy(checkpoint: str):
    """The checkpoint's policy (eval mode) and preprocessor, loaded once for the cells of a seed that share it."""
    policy, preprocessor, _ = load_checkpoint(checkpoint)
    return policy.eval(), preprocessor


@torch.no_grad()
def cell_agreement(checkpoint: str, demos: str, n_demos: int) -> tuple[int, int]:
    """(segments whose PCOC MAP skill is the exact posterior's, segments) over the demos' segments."""
    policy, preprocessor = _policy(checkpoint)
    model = policy.model
    normalised = [preprocessor(dict(d)) for d in read_episodes(demos, range(n_demos))]
    observations = [{k: d[k] for k in (OBS_STATE, OBS_ENV_STATE) if k in d} for d in normalised]
    state, env_state, action, mask = demo_batch(observations, [d[ACTION] for d in normalised])
    changepoints = estep.e_step(model, state, env_state, action, mask).changepoints
    gathered = model.gather(state, env_state, action, changepoints, mask)
    pcoc, exact = (model.map_skills(rule, *gathered) for rule in ("pcoc", "exact"))
    return int((pcoc == exact).sum()), len(exact)


def run_agreement(run: Path, seeds: list[int], variant: str, stage: str) -> dict:
    cells = {}
    for seed in seeds:
        source = run / "scripted" / f"seed{seed}" / variant / "scripted"
        for inputs in sorted(source.glob(f"*/{stage}/inputs.json")):
            spec = json.loads(inputs.read_text())
            agree, total = cell_agreement(spec["checkpoint"], spec["demos"], spec["n_demos"])
            cells[f"seed{seed}/{inputs.parents[1].name}"] = {"agree": agree, "segments": total}
    if not cells:
        raise FileNotFoundError(f"{run}: no {stage}/inputs.json under scripted/seed<seed>/{variant}/scripted/*")
    agree = sum(c["agree"] for c in cells.values())
    total = sum(c["segments"] for c in cells.values())
    return {"agree": agree, "segments": total, "rate": agree / total, "cells": cells}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", type=Path, required=True, help="ladder --out folders")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--variant", default="maseil_kinematic")
    p.add_argument("--stage", default="adapt_effect", help="the adaptation stage whose inputs to read")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    report = {str(run): run_agreement(run, seeds, args.variant, args.stage) for run in args.runs}
    for run, r in report.items():
        print(f"{run}: PCOC = exact MAP on {r['agree']} of {r['segments']} segments ({r['rate']:.1%})")
    if args.out:
        write_json_atomic(args.out, report)


if __name__ == "__main__":
    main()

"""Which modules the clipped gradient norm comes from: a trained MASEIL checkpoint's training loss on batches of a
dataset, each module's share of the squared global gradient norm (the norm lerobot-train clips at the config's
`optimizer_grad_clip_norm`). A module with a share near zero cannot move the others' steps through the clip.

    .venv/bin/python benchmarks/gradient_norm_shares.py --checkpoint CKPT --dataset-root ROOT [--batches 6]
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

from lerobot_maseil.policy.checkpoint import load_checkpoint


def gradient_norm_shares(checkpoint: Path, root: Path, n_batches: int, batch_size: int = 8) -> dict:
    policy, preprocessor, _ = load_checkpoint(checkpoint)
    policy.train()
    meta = LeRobotDatasetMetadata("local/train", root=root)
    dataset = LeRobotDataset("local/train", root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta))
    torch.manual_seed(0)
    loader = iter(torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True))
    squares, norms = collections.defaultdict(float), []
    for _ in range(n_batches):
        policy.zero_grad()
        loss, _ = policy.forward(preprocessor(next(loader)))
        loss.backward()
        batch = collections.defaultdict(float)
        for name, p in policy.model.named_parameters():
            if p.grad is not None:
                batch[name.split(".")[0]] += float(p.grad.pow(2).sum())
        norms.append(sum(batch.values()) ** 0.5)
        for module, value in batch.items():
            squares[module] += value
    total = sum(squares.values())
    return {"global_norms": norms, "shares": {m: v / total for m, v in sorted(squares.items(), key=lambda x: -x[1])}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model folder")
    p.add_argument("--dataset-root", type=Path, required=True, help="its training LeRobotDataset")
    p.add_argument("--batches", type=int, default=6)
    args = p.parse_args()
    report = gradient_norm_shares(args.checkpoint, args.dataset_root, args.batches)
    print("global gradient norms:", ", ".join(f"{n:.1f}" for n in report["global_norms"]))
    for module, share in report["shares"].items():
        print(f"{module:24s} {share:.3%} of the squared norm")


if __name__ == "__main__":
    main()

"""DIAGNOSTIC (issue 14, ladder rows 3-5): MASEIL's M-step trained on the labelled subtask segments.

    python -m lerobot_maseil.experiments.labelled_training <lerobot-train arguments> [--labels_column=subtask_index]

What a skill library of MASEIL's own kind (multi-head ALPaCA primitive, LSTM + PCOC hierarchy) reaches when
segmentation and skill identity are given: every training window is cut where its labelled subtask changes,
each segment's skill is its subtask id, and the loss is the supervised form of the M-step,

    - log pi_a(segment_j | z_j) / n_steps     (ALPaCA evidence of the segment under its own skill's head)
    - log q(z_j | h_j) / n_segments           (PCOC on the LSTM embedding, trained as a classifier)

so the ladder can tell what the heads and the classifier can do from what the E-step and the unsupervised
skill assignment cost. Labels are read here and nowhere in the method: this is never the default path.

It takes lerobot-train's own arguments (config file, dataset, steps, batch size, seed, output folder) and
builds the dataset, the policy, its processors, the optimizer and the checkpoint with LeRobot's own
functions, so its checkpoint adapts and evaluates like any lerobot-train checkpoint. The E-step (the MOCA
segmenter) is not trained: these rows adapt on true segments. The labels come from the dataset's per-frame
column (the kitchen datasets' `subtask_index`), looked up for each window from the sample's global frame
index, clamped at its episode's end as LeRobot clamps the window itself (those steps are padding).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

import lerobot_maseil.plugin  # noqa: F401  (registers maseil with LeRobot, and its one-slice window reads)
from lerobot_maseil.ground_truth import SUBTASK_INDEX
from lerobot_maseil.policy.modeling_maseil import ACTION_IS_PAD, Maseil, zero_padding
from lerobot_maseil.policy.observations import environment_state


class LabelWindows:
    """Per-frame integer labels of a LeRobotDataset, read as the windows its samples hold."""

    def __init__(self, dataset, column: str):
        data = dataset.hf_dataset
        if column not in data.column_names:
            raise ValueError(f"--labels_column={column}: the dataset {dataset.root} has no such column")
        columns = data.with_format("numpy")
        index = np.asarray(columns["index"], dtype=np.int64)
        values = np.asarray(columns[column]).reshape(len(index), -1)[:, 0].astype(np.int64)
        ends = np.zeros(int(index.max()) + 1, dtype=np.int64)
        labels = np.zeros_like(ends)
        episodes = dataset.meta.episodes
        for start, stop in zip(episodes["dataset_from_index"], episodes["dataset_to_index"], strict=True):
            ends[int(start) : int(stop)] = int(stop) - 1  # last frame of the episode of each frame
        labels[index] = values
        self.labels = torch.from_numpy(labels)  # (n_frames,)
        self.last = torch.from_numpy(ends)  # (n_frames,)

    def window(self, anchor: Tensor, length: int) -> Tensor:
        """Labels (B, T) of the windows that start at global frames anchor (B,)."""
        frames = anchor.long()[:, None] + torch.arange(length)[None, :]  # (B, T)
        return self.labels[torch.minimum(frames, self.last[anchor.long()][:, None])]


def labelled_loss(model: Maseil, state: Tensor, env_state: Tensor, action: Tensor, mask: Tensor, label: Tensor):
    """The supervised M-step of windows state (B, T, ds), env_state (B, T, de), action (B, T, da), mask (B, T),
    label (B, T) long in [0, n_skills): segments where the label changes, each of its first step's skill."""
    n_skills = model.config.n_skills
    if int(label.max()) >= n_skills or int(label.min()) < 0:
        raise ValueError(
            f"labels: expected ids in [0, n_skills={n_skills}), got {int(label.min())}..{int(label.max())}"
        )
    state, env_state, action = zero_padding(mask, state, env_state, action)
    changepoints = torch.zeros_like(mask)
    changepoints[:, 1:] = (label[:, 1:] != label[:, :-1]) & mask[:, 1:]
    scores = model.score_segments(state, env_state, action, changepoints, mask)
    log_lik, log_q, prior_fit = scores.log_lik, scores.log_q, scores.prior_fit  # (S, N)
    skill = label[scores.segments.window, scores.segments.start]  # (S,)
    n_steps = mask.sum().clamp(min=1).to(action.dtype)
    reconstruction = -log_lik.gather(1, skill[:, None]).sum() / n_steps
    classification = -log_q.gather(1, skill[:, None]).mean()
    accuracy = (log_q.argmax(-1) == skill).float().mean()
    loss = reconstruction + classification
    info = {
        "reconstruction": reconstruction.item(),
        "classification": classification.item(),
        "skill_accuracy": accuracy.item(),
        "segments_per_window": skill.shape[0] / mask.shape[0],
    }
    if prior_fit is not None:  # skill_prior_weight: each labelled segment's own skill prior, acting alone
        prior_nll = -prior_fit.gather(1, skill[:, None]).sum() / n_steps
        loss = loss + model.config.skill_prior_weight * prior_nll
        info["prior_nll"] = prior_nll.item()
    return loss, info


def train(cfg, labels_column: str = SUBTASK_INDEX) -> None:
    """lerobot-train's setup and checkpoint around `labelled_loss` (no eval, no hub, no resume)."""
    from lerobot.common.train_utils import get_step_checkpoint_dir, save_checkpoint, update_last_checkpoint
    from lerobot.datasets.factory import make_train_eval_datasets
    from lerobot.optim.factory import make_optimizer_and_scheduler
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.utils.random_utils import set_seed
    from lerobot.utils.utils import cycle

    cfg.validate()
    if cfg.policy.type != "maseil":
        raise ValueError(f"--policy.type: the labelled M-step trains MASEIL, got {cfg.policy.type!r}")
    set_seed(cfg.seed)
    dataset, _ = make_train_eval_datasets(cfg)
    labels = LabelWindows(dataset, labels_column)
    policy = make_policy(cfg=cfg.policy, ds_meta=dataset.meta)
    preprocessor, postprocessor = make_pre_post_processors(cfg.policy, dataset_stats=dataset.meta.stats)
    optimizer, scheduler = make_optimizer_and_scheduler(cfg, policy)
    generator = torch.Generator().manual_seed(cfg.seed or 0)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        shuffle=True,
        drop_last=True,
        num_workers=cfg.num_workers,
        generator=generator,
    )
    clip = cfg.policy.optimizer_grad_clip_norm
    policy.train()
    step, start, batches = 0, time.perf_counter(), cycle(loader)  # a new shuffled pass at each epoch
    log_every = max(1, cfg.log_freq)
    while step < cfg.steps:
        raw = next(batches)
        label = labels.window(raw["index"], raw[ACTION].shape[1])
        batch = preprocessor(raw)
        mask = ~batch[ACTION_IS_PAD].bool()
        loss, info = labelled_loss(policy.model, batch[OBS_STATE], environment_state(batch), batch[ACTION], mask, label)
        if not math.isfinite(loss.item()):
            raise RuntimeError(f"labelled M-step: loss {loss.item()} at step {step}")
        optimizer.zero_grad()
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        step += 1
        if step % log_every == 0 or step == cfg.steps:
            parts = " ".join(f"{k}:{v:.3f}" for k, v in info.items())
            wall = time.perf_counter() - start
            print(
                f"labelled M-step step:{step} loss:{loss.item():.3f} grdn:{grad_norm.item():.3f} {parts} wall_s:{wall:.1f}",
                flush=True,
            )
    checkpoint_dir = get_step_checkpoint_dir(cfg.output_dir, cfg.steps, step)
    save_checkpoint(checkpoint_dir, step, cfg, policy, optimizer, scheduler, preprocessor, postprocessor)
    update_last_checkpoint(checkpoint_dir)
    print(f"saved {checkpoint_dir}", flush=True)


def main() -> None:
    """The command line: lerobot-train's arguments (parsed by LeRobot's own parser) and --labels_column."""
    from lerobot.configs import parser
    from lerobot.configs.train import TrainPipelineConfig

    column = SUBTASK_INDEX
    rest = []
    for arg in sys.argv[1:]:
        if arg.startswith("--labels_column="):
            column = arg.split("=", 1)[1]
        else:
            rest.append(arg)
    sys.argv = [sys.argv[0], *rest]

    def run(cfg) -> None:
        train(cfg, column)

    run.__annotations__ = {"cfg": TrainPipelineConfig, "return": None}  # LeRobot's parser reads the type here
    parser.wrap()(run)()


if __name__ == "__main__":
    main()

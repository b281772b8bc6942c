"""The ladder of issue 14: the few-shot kitchen protocol with parts of the method replaced by ground truth.

    python -m lerobot_maseil.experiments.ladder --sources human,scripted --seeds 0,1,2   (make bench-ladder)

Each row runs the same protocol (experiments/kitchen_protocol.py: the target order never trained on, its demos for
adaptation, lerobot-eval on the target, 10 episodes), so that a row's drop from the row above says what
costs the score. Rows marked DIAGNOSTIC use ground-truth labels; nothing of theirs reaches the method.

    expert               DIAGNOSTIC (scripted source): the scripted expert on the target, noise-free: the
                         check that the harness scores right (4.0 by construction). Its own rollouts in the
                         env, not lerobot-eval.
    oracle_skill_bc      DIAGNOSTIC: a skill-conditioned state-feedback policy (goal_bc, a 3 x 256 MLP) given
                         the true current subtask (the goal of the subtask being worked on, from the labels in
                         training and from the env's ordered progress at test time: switched the moment the
                         env credits it), trained on the same training data as MASEIL and nothing of the
                         target: what a skill library trained on this data can do at all.
    maseil_true_segments_env_progress
                         DIAGNOSTIC: the method's checkpoint, adapted on the target demos cut at their true
                         subtask boundaries (`lerobot-maseil-adapt --changepoints_column=subtask_boundary`; PCOC
                         still names each segment's skill), switched the moment the env credits a subtask
                         (`--policy.switching=env_progress` with `--env.goal=current_subtask`).
    maseil_true_segments DIAGNOSTIC: the same plan with the method's fixed r_max switching.
    labelled_env_progress
                         DIAGNOSTIC (the issue's row 3): MASEIL's primitive heads and PCOC trained on the
                         true subtask segments with their true ids (experiments/labelled_training.py, the
                         protocol's training data and step count), adapted on the target demos' true segments
                         with their true ids (`--skills_column=subtask_index`), switched on env completion.
    labelled_prior_env_progress
                         DIAGNOSTIC (row 3p): row 3 with each step's head left at its skill's prior
                         (`--policy.head_conditioning=prior`): what the labelled skill library does without
                         the demo steps' conditioning. Not run unless asked (--rows), nor its method twin
                         maseil_prior (row 6p, no labels), nor row 3 tempered (labelled_tempered{2,4,8}_
                         env_progress: each demo step weighs 1/T) or adapted on 10 demos
                         (labelled_demos10_env_progress).
    labelled_fixed       DIAGNOSTIC (row 4): the same plan with the method's fixed r_max switching.
    labelled_pcoc_fixed  DIAGNOSTIC (row 5): the same checkpoint and true segments, each segment's skill from
                         PCOC, fixed r_max.
    maseil_aligned       the method's checkpoint adapted with head_conditioning="aligned": every target demo
                         is time-warped onto the first and conditions the plan step it aligns with (the
                         default conditions each step on the first demo alone when the demos' segment counts
                         differ), fixed r_max. No labels.
    maseil_fixed         the method: E-step segments, PCOC skills, adapted on the target demos, fixed r_max.
    maseil_closed_loop   the same checkpoint with the closed-loop switching rule.
    maseil_effect        the same checkpoint adapted again with the "effect" switching rule (each plan step ends
                         once the object dimension its demo segment moved last reaches its demo end value;
                         time-out 2 x r_max). No labels. The labelled_effect and maseil_true_segments_effect
                         rows (DIAGNOSTIC) do the same on true segments.
    maseil_effect_exact  row 6x: as maseil_effect, each demo segment's skill the MAP of the exact posterior
                         p(z | segment) that the heads give in closed form (--policy.skill_assignment=exact)
                         instead of PCOC's amortised guess at it. No labels. Not run unless asked (--rows).
    maseil_modal, maseil_modal_effect
                         the same checkpoint adapted with plan_demos="modal": when the target demos' segment
                         counts differ, the demos of the most common count make the plan (majority skills,
                         mean r_max, their segments condition the heads) instead of the first demo alone;
                         fixed and effect switching. No labels. Not run unless asked (--rows).
    maseil_tempered{2,4,8}
                         the same checkpoint adapted with adaptation_temperature = T: each target demo step
                         weighs 1/T of an observation in the heads' conjugate update, keeping each
                         conditioned head nearer its prior; fixed r_max. No labels. Not run unless asked.
    maseil_tempered{2,4,8}_effect, maseil_prior_effect
                         the tempered rows and row 6p (each step's head its skill's prior) with effect
                         switching, as row 6e: with skills that are one kind of object change each
                         (skill_effects=clustered) the priors carry the skill. Scored on the held-out orders
                         too. No labels. Not run unless asked.
    maseil_fixed_demos{1,3,10}, maseil_aligned_demos{1,3,10}
                         the same checkpoint adapted on the first 1, 3 or 10 target demos (default and aligned
                         head conditioning), fixed r_max: the score against the number of demos (with 5, the
                         rows above). Not run unless asked (--rows); skipped where fewer demos exist.

Held-out orders (`--held-out-orders configs/held_out_orders.json`, scripted): new orders that no seed's play
orders hold (kitchen_protocol.draw_play_orders), each recorded as a target's demos are and scored with row 6e
on the checkpoint of the first target (with --train-once, the one every target shares): the issue's "orders
that no training run saw". Their table follows the targets'. `--action-noise` sets the scripted expert's DART
noise in the play and target demos (the label stays its clean action; 0.1 by default; the expert completes
fewer orders at more noise, so raise --play-orders to keep the number of training episodes);
`--target-action-noise` the target and held-out demos' alone (e.g. 0: plain demos beside DART play data).

Every row runs once per `state_features` ("joints": robot joint positions; "kinematic": plus the end
effector's pose and its vectors to the objects' handle sites, kitchen/kinematics.py), since that is the
lead the issue names. The primed rows 4' and 5' keep the method's checkpoint and change only the adaptation
and the switching; rows 3-5 train the heads on the labelled segments too.

The MASEIL rows are experiments/kitchen_protocol.py's own stages at out/<source>/seed<k>/maseil_<features> (a protocol
run with the same settings there is picked up, not repeated); the oracle rows reuse its data stage. Runs
resume by stage; the report (report.json / report.md, beside `--results`) is rebuilt from every finished
stage at the end, so two ladder processes with different --seeds may share one --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lerobot_maseil.command_line import run_command
from lerobot_maseil.experiments.kitchen_protocol import (
    SOURCES,
    SWITCHING,
    ProtocolSettings,
    check_action_noises,
    evaluate_on_target,
    run_target,
    score_summary,
    stage_adapt,
    stage_data,
    stage_evaluate,
    stage_train,
    training_root,
)
from lerobot_maseil.experiments.stages import (
    last_train_log,
    lerobot_train_command,
    relative_paths,
    run_adapt,
    run_cli,
    run_lerobot_train,
    run_parallel,
    run_stage,
    settings_record,
    stage_result,
    write_report_files,
)
from lerobot_maseil.kitchen.kinematics import STATE_FEATURES
from lerobot_maseil.kitchen.tasks import resolve_task_order

DEMO_COUNTS = (1, 3, 10)  # the demo-count rows: the same checkpoint adapted on this many target demos
TRUE_SEGMENTS = "--changepoints_column=subtask_boundary"  # DIAGNOSTIC: cut the demos at the labels' boundaries
TRUE_SKILLS = "--skills_column=subtask_index"  # DIAGNOSTIC: each segment's skill is its labelled subtask
# Rows that adapt a trained checkpoint again: row -> (adaptation, switching rule, extra env arguments). An
# adaptation is a set of lerobot-maseil-adapt arguments, how many target demos it reads (None: the protocol's
# adapt_demos) and which checkpoint it adapts ("method": the protocol's; "labelled": the heads trained on the
# labelled segments), run once per cell and shared by its rows.
ADAPTATIONS = {
    "true_segments": ((TRUE_SEGMENTS,), None, "method"),
    "aligned": (("--policy.head_conditioning=aligned",), None, "method"),
    **{f"demos{n}": ((), n, "method") for n in DEMO_COUNTS},
    **{f"aligned_demos{n}": (("--policy.head_conditioning=aligned",), n, "method") for n in DEMO_COUNTS},
    "labelled_true_skills": ((TRUE_SEGMENTS, TRUE_SKILLS), None, "labelled"),
    "labelled_pcoc": ((TRUE_SEGMENTS,), None, "labelled"),
}
PRIOR_HEADS = "--policy.head_conditioning=prior"  # each plan step's head is its skill's prior, unconditioned
# The "effect" switching rule reads what adaptation records (each step's object dimension), so its rows adapt
# again with it; a step whose object is slow gets up to twice its demo length.
EFFECT = ("--policy.switching=effect", "--policy.switch_timeout=2.0")
EFFECT_SEGMENTS = "--policy.segmentation_rule=effect"  # cut where the moving object dimension stops
# The tempered rows' T: each demo step weighs 1/T in the heads' conjugate update.
TEMPERATURES = (2, 4, 8)
ADAPTATIONS |= {
    "labelled_true_skills_effect": ((TRUE_SEGMENTS, TRUE_SKILLS, *EFFECT), None, "labelled"),
    "true_segments_effect": ((TRUE_SEGMENTS, *EFFECT), None, "method"),
    "effect": (EFFECT, None, "method"),
    "effect_exact": ((*EFFECT, "--policy.skill_assignment=exact"), None, "method"),
    "labelled_effect_segments": ((EFFECT_SEGMENTS, *EFFECT), None, "labelled"),
    "effect_segments": ((EFFECT_SEGMENTS, *EFFECT), None, "method"),
    "modal": (("--policy.plan_demos=modal",), None, "method"),
    "modal_effect": (("--policy.plan_demos=modal", *EFFECT), None, "method"),
    **{f"tempered{x}": ((f"--policy.adaptation_temperature={x}",), None, "method") for x in TEMPERATURES},
    "labelled_prior": ((TRUE_SEGMENTS, TRUE_SKILLS, PRIOR_HEADS), None, "labelled"),
    **{
        f"labelled_tempered{x}": (
            (TRUE_SEGMENTS, TRUE_SKILLS, f"--policy.adaptation_temperature={x}"),
            None,
            "labelled",
        )
        for x in TEMPERATURES
    },
    "labelled_demos10": ((TRUE_SEGMENTS, TRUE_SKILLS), 10, "labelled"),
    "prior": ((PRIOR_HEADS,), None, "method"),
    "prior_effect": ((PRIOR_HEADS, *EFFECT), None, "method"),
    **{
        f"tempered{x}_effect": ((f"--policy.adaptation_temperature={x}", *EFFECT), None, "method") for x in TEMPERATURES
    },
}
ENV_COMPLETION = ("--env.goal=current_subtask",)  # what the env_progress switching reads
READAPTED_ROWS = {
    "labelled_env_progress": ("labelled_true_skills", "env_progress", ENV_COMPLETION),
    "labelled_effect": ("labelled_true_skills_effect", "effect", ()),
    "labelled_effect_segments": ("labelled_effect_segments", "effect", ()),
    "labelled_fixed": ("labelled_true_skills", "fixed", ()),
    "labelled_prior_env_progress": ("labelled_prior", "env_progress", ENV_COMPLETION),
    **{
        f"labelled_tempered{x}_env_progress": (f"labelled_tempered{x}", "env_progress", ENV_COMPLETION)
        for x in TEMPERATURES
    },
    "labelled_demos10_env_progress": ("labelled_demos10", "env_progress", ENV_COMPLETION),
    "labelled_pcoc_fixed": ("labelled_pcoc", "fixed", ()),
    "maseil_true_segments_env_progress": ("true_segments", "env_progress", ENV_COMPLETION),
    "maseil_true_segments_effect": ("true_segments_effect", "effect", ()),
    "maseil_true_segments": ("true_segments", "fixed", ()),
    "maseil_effect": ("effect", "effect", ()),
    "maseil_effect_exact": ("effect_exact", "effect", ()),
    "maseil_effect_segments": ("effect_segments", "effect", ()),
    "maseil_aligned": ("aligned", "fixed", ()),
    "maseil_modal": ("modal", "fixed", ()),
    "maseil_modal_effect": ("modal_effect", "effect", ()),
    "maseil_prior": ("prior", "fixed", ()),
    "maseil_prior_effect": ("prior_effect", "effect", ()),
    **{f"maseil_tempered{x}": (f"tempered{x}", "fixed", ()) for x in TEMPERATURES},
    **{f"maseil_tempered{x}_effect": (f"tempered{x}_effect", "effect", ()) for x in TEMPERATURES},
    **{f"maseil_fixed_demos{n}": (f"demos{n}", "fixed", ()) for n in DEMO_COUNTS},
    **{f"maseil_aligned_demos{n}": (f"aligned_demos{n}", "fixed", ()) for n in DEMO_COUNTS},
}
DEFAULT_ROWS = (
    "expert",
    "oracle_skill_bc",
    "labelled_env_progress",
    "labelled_effect",
    "labelled_effect_segments",
    "labelled_fixed",
    "labelled_pcoc_fixed",
    "maseil_true_segments_env_progress",
    "maseil_true_segments_effect",
    "maseil_true_segments",
    "maseil_aligned",
    "maseil_fixed",
    "maseil_closed_loop",
    "maseil_effect",
    "maseil_effect_segments",
)
DEMO_COUNT_ROWS = tuple(r for n in DEMO_COUNTS for r in (f"maseil_fixed_demos{n}", f"maseil_aligned_demos{n}"))
# Every row there is; a run asks for DEFAULT_ROWS unless told (the others re-adapt the method's checkpoint).
TEMPERED_ROWS = tuple(f"maseil_tempered{x}{rule}" for rule in ("", "_effect") for x in TEMPERATURES)
# Row 3 with its heads conditioned less (tempered, down to not at all) or on more demos: what the labelled skill
# library's priors and its demo conditioning each carry.
PRIOR_ROWS = (
    "labelled_prior_env_progress",
    *(f"labelled_tempered{x}_env_progress" for x in TEMPERATURES),
    "labelled_demos10_env_progress",
    "maseil_prior",
    "maseil_prior_effect",
)
ROWS = (
    DEFAULT_ROWS
    + DEMO_COUNT_ROWS
    + ("maseil_modal", "maseil_modal_effect", "maseil_effect_exact")
    + TEMPERED_ROWS
    + PRIOR_ROWS
)
ROW_TITLES = {
    "expert": "1. scripted expert (DIAGNOSTIC: harness check)",
    "oracle_skill_bc": "2. skill-conditioned MLP told the true subtask, switched on env completion (DIAGNOSTIC)",
    "labelled_env_progress": "3. MASEIL's heads trained on true segments and ids, plan of the demos' true "
    "segments and ids, switched on env completion (DIAGNOSTIC)",
    "labelled_effect": "3e. the same, switched by the effect rule (no labels in the switching; DIAGNOSTIC)",
    "labelled_effect_segments": "3s. the same heads (DIAGNOSTIC), adapted on the effect rule's segments with "
    "PCOC's ids, effect switching: no label at test time",
    **{
        f"labelled_tempered{x}_env_progress": f"3t (T = {x}). row 3 with each demo step weighing 1/{x} in the "
        "heads' conditioning (adaptation_temperature) (DIAGNOSTIC)"
        for x in TEMPERATURES
    },
    "labelled_prior_env_progress": "3p. the same plan, each step's head its skill's prior with no demo "
    "conditioning (head_conditioning=prior), switched on env completion (DIAGNOSTIC)",
    "labelled_demos10_env_progress": "3 (10 demos). row 3 adapted on 10 target demos (DIAGNOSTIC)",
    "labelled_fixed": "4. the same, fixed r_max (DIAGNOSTIC)",
    "labelled_pcoc_fixed": "5. the same, skill ids from PCOC on the true segments, fixed r_max (DIAGNOSTIC)",
    "maseil_true_segments_env_progress": "4'. MASEIL adapted on the demos' true segments, switched on env "
    "completion (DIAGNOSTIC)",
    "maseil_true_segments_effect": "4e'. MASEIL adapted on the demos' true segments, effect switching (DIAGNOSTIC)",
    "maseil_true_segments": "5'. MASEIL adapted on the demos' true segments, fixed r_max (DIAGNOSTIC)",
    "maseil_aligned": "6+. MASEIL, every demo conditions the plan (head_conditioning=aligned), fixed r_max",
    "maseil_fixed": "6. MASEIL: E-step segments, PCOC skills, fixed r_max",
    "maseil_closed_loop": "6'. MASEIL: the same, closed-loop switching",
    "maseil_effect": "6e. MASEIL: the same, effect switching (a skill ends when its object reaches its demo end value)",
    "maseil_effect_exact": "6x. MASEIL as 6e, each demo segment's skill the MAP of the heads' exact posterior "
    "(skill_assignment=exact) instead of PCOC's",
    "maseil_modal": "6m. MASEIL planned from the demos of the most common segment count (plan_demos=modal), "
    "fixed r_max",
    "maseil_modal_effect": "6me. MASEIL planned from the demos of the most common segment count (plan_demos=modal), "
    "effect switching",
    "maseil_prior": "6p. MASEIL with each plan step's head its skill's prior, no demo conditioning "
    "(head_conditioning=prior), fixed r_max",
    "maseil_prior_effect": "6pe. MASEIL with each plan step's head its skill's prior (head_conditioning=prior), "
    "effect switching",
    **{
        f"maseil_tempered{x}": f"6t (T = {x}). MASEIL adapted with each demo step weighing 1/{x} "
        "(adaptation_temperature), fixed r_max"
        for x in TEMPERATURES
    },
    **{
        f"maseil_tempered{x}_effect": f"6te (T = {x}). MASEIL adapted with each demo step weighing 1/{x} "
        "(adaptation_temperature), effect switching"
        for x in TEMPERATURES
    },
    "maseil_effect_segments": "6s. MASEIL adapted on the effect rule's segments (cut where the moving object "
    "stops), effect switching",
    **{
        f"maseil_fixed_demos{n}": f"6 ({n} demos). MASEIL adapted on {n} target demos, fixed r_max" for n in DEMO_COUNTS
    },
    **{
        f"maseil_aligned_demos{n}": f"6+ ({n} demos). the same, head_conditioning=aligned, fixed r_max"
        for n in DEMO_COUNTS
    },
}
# Rows that need the protocol's own MASEIL run (its checkpoint, or its evaluations).
METHOD_ROWS = ("maseil_fixed", "maseil_closed_loop") + tuple(
    row for row, (name, _, _) in READAPTED_ROWS.items() if ADAPTATIONS[name][2] == "method"
)


@dataclass
class LadderSettings:
    """Everything that decides a ladder run; stored in its report."""

    sources: tuple[str, ...] = SOURCES
    targets: tuple[str, ...] = ("MBLS", "MKSH", "MKTL")
    seeds: tuple[int, ...] = (0, 1, 2)
    state_features: tuple[str, ...] = STATE_FEATURES
    rows: tuple[str, ...] = DEFAULT_ROWS
    out: Path = Path("outputs/ladder")
    results: Path = Path("benchmarks/results/ladder")  # report.json / report.md go to <results>.{json,md}
    # The protocol (MASEIL rows): what the baseline table used.
    train_steps: int = 250
    batch_size: int = 8
    adapt_demos: int = 5
    n_eval_episodes: int = 10
    episode_length: int = 280
    play_orders: int = 40
    # Scripted: a JSON file of new orders (configs/held_out_orders.json) that no seed's play orders may hold, so
    # that a test on them is on orders no training run saw; its orders are read into held_out_orders.
    held_out_orders_file: Path | None = None
    held_out_orders: tuple[tuple[str, ...], ...] = field(init=False, default=())
    train_once: bool = False  # one training run per seed for every target (kitchen_protocol.ProtocolSettings)
    # Row 6 again at these earlier steps of the same training (its checkpoints: train with
    # --policy-override=--save_freq=N for a divisor N of each): how the score moves as the method trains.
    curve_steps: tuple[int, ...] = ()
    target_episodes: int = 10  # scripted: rollouts of the target (the first adapt_demos adapt)
    primitive_features: str = "robot"  # the measured best of the protocol table (0.67 / 1.70 / 1.33)
    # Scripted: the expert's exploration noise on the applied action in the play and target demos, the recorded
    # label its clean action (DART; kitchen_protocol.ProtocolSettings.action_noise).
    action_noise: float = ProtocolSettings.action_noise
    target_action_noise: float | None = None  # the target and held-out demos' alone (None: action_noise)
    # The oracle skill-conditioned MLP.
    oracle_steps: int = 5000
    oracle_batch_size: int = 64
    # Loader workers of the oracle's lerobot-train: its MLP update (~14 ms at batch 64) is a quarter of
    # LeRobot's 64 single-frame reads, so on 229 orders two workers about halve its wall (0: none).
    oracle_num_workers: int = 0
    threads: int = 1
    # Stage chains of one cell run at once (the oracle's beside the method's, the re-adapted rows' side by side),
    # each its own subprocess with `threads` threads: 2 on two cores about halves a cell's wall.
    jobs: int = 1
    extra_policy_overrides: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self):
        for name, allowed in (("sources", SOURCES), ("state_features", STATE_FEATURES), ("rows", ROWS)):
            values = tuple(getattr(self, name))
            bad = [v for v in values if v not in allowed]
            if bad or not values:
                raise ValueError(f"{name}: expected a non-empty subset of {allowed}, got {values}")
            setattr(self, name, values)
        self.targets = tuple(self.targets)
        for t in self.targets:
            resolve_task_order(t)
        self.seeds = tuple(int(s) for s in self.seeds)
        self.curve_steps = tuple(sorted(int(s) for s in self.curve_steps))
        if any(not 1 <= s < self.train_steps for s in self.curve_steps):
            raise ValueError(
                f"curve_steps: expected steps in [1, train_steps = {self.train_steps}), got {self.curve_steps}"
            )
        self.extra_policy_overrides = tuple(self.extra_policy_overrides)
        positive = (
            "train_steps",
            "batch_size",
            "n_eval_episodes",
            "episode_length",
            "oracle_steps",
            "oracle_batch_size",
        )
        for name in (*positive, "threads", "jobs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        check_action_noises(self)
        if self.oracle_num_workers < 0:
            raise ValueError(f"oracle_num_workers: expected >= 0, got {self.oracle_num_workers}")
        self.out = Path(self.out).resolve()
        self.results = Path(self.results)
        if self.held_out_orders_file is not None:
            self.held_out_orders_file = Path(self.held_out_orders_file)
            self.held_out_orders = read_held_out_orders(self.held_out_orders_file)

    def protocol(self, source: str, seed: int, state_features: str) -> ProtocolSettings:
        """The protocol run whose stages the MASEIL rows are (and whose data the oracle rows train on)."""
        return ProtocolSettings(
            source=source,
            targets=self.targets,
            out=self.out / source / f"seed{seed}" / f"maseil_{state_features}",
            play_orders=self.play_orders,
            held_out_orders=self.held_out_orders if source == "scripted" else (),
            action_noise=self.action_noise,
            target_action_noise=self.target_action_noise,
            train_once=self.train_once,
            target_episodes=self.target_episodes,
            episode_length=self.episode_length,
            state_features=state_features,
            train_steps=self.train_steps,
            batch_size=self.batch_size,
            policy_overrides=(f"--policy.primitive_features={self.primitive_features}", *self.extra_policy_overrides),
            adapt_demos=self.adapt_demos,
            n_eval_episodes=self.n_eval_episodes,
            seed=seed,
            threads=self.threads,
            switching=self.protocol_switching(),
        )

    def protocol_switching(self) -> tuple[str, ...]:
        """The protocol's lerobot-eval stages that a requested row reads (each is 10 rollouts, ~1 min a cell):
        fixed r_max for row 6 (and when no method row asks, the protocol's own first one), closed loop for 6'."""
        asked = tuple(switching for switching in SWITCHING if f"maseil_{switching}" in self.rows)
        return asked or SWITCHING[:1]


def read_held_out_orders(path: Path) -> tuple[tuple[str, ...], ...]:
    """The orders of a held-out file: {"orders": [[subtask, ...], ...]} (other keys say where they came from)."""
    if not path.is_file():
        raise FileNotFoundError(f"held_out_orders_file: no such file {path}")
    try:
        orders = json.loads(path.read_text())["orders"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(
            f"held_out_orders_file {path}: expected a JSON object with a list of orders at 'orders' ({e})"
        ) from e
    resolved = tuple(resolve_task_order(o) for o in orders)
    if not resolved or len(set(resolved)) != len(resolved):
        raise ValueError(
            f"held_out_orders_file {path}: expected distinct orders, got {len(resolved)} ({len(set(resolved))} distinct)"
        )
    return resolved


# The integer settings of the command line (and of the command a report prints).
INT_SETTINGS = (
    "train_steps",
    "batch_size",
    "adapt_demos",
    "n_eval_episodes",
    "episode_length",
    "play_orders",
    "target_episodes",
    "oracle_steps",
    "oracle_batch_size",
    "oracle_num_workers",
)


# --- rows ---------------------------------------------------------------------------------------------------
def row_expert(s: ProtocolSettings, target: str, root: Path) -> dict:
    """The scripted expert, noise-free, `n_eval_episodes` rollouts of the target from v1's default start,
    within the evaluation's own `episode_length` (so the check holds the horizon every other row gets)."""
    from lerobot_maseil.kitchen.record_expert import record

    def compute(stage: Path) -> dict:
        start = time.perf_counter()
        summary = record(
            [resolve_task_order(target)],
            stage,
            episodes_per_order=s.n_eval_episodes,
            action_noise=0.0,
            seed=s.seed + 700_000,
            max_steps=s.episode_length,
            write=False,
        )
        n = len(resolve_task_order(target))
        scores = [float(n)] * summary["successful"] + [float(f["score"]) for f in summary["failed"]]
        # How much of the horizon the expert itself needs: a policy slower than it by the rest fails the last
        # subtask although it does every skill right.
        steps = {"mean_steps": float(np.mean(summary["lengths"])), "episode_length": s.episode_length}
        return {**score_summary(scores, n), **steps, "wall_s": time.perf_counter() - start}

    inputs = {"target": target, "n": s.n_eval_episodes, "seed": s.seed, "episode_length": s.episode_length}
    return run_stage(root / "expert", compute, inputs)


def row_oracle_skill_bc(s: ProtocolSettings, target: str, root: Path, ladder: LadderSettings) -> dict:
    """DIAGNOSTIC: goal_bc on the protocol's training data with each frame's goal replaced by its true current
    subtask's goal, evaluated with the env giving the same (goal=current_subtask)."""
    from lerobot_maseil.kitchen.dataset import read_kitchen_episodes, write_kitchen_dataset

    data = stage_data(s, target, root)
    oracle = training_root(s, target) / "oracle_skill_bc"  # its data and training; the evaluation is the target's
    labelled = run_stage(
        oracle / "data",
        lambda stage: {
            "train": str(
                write_kitchen_dataset(
                    read_kitchen_episodes(data["train"]),
                    stage / "train",
                    "local/kitchen_oracle",
                    state_features=s.state_features,
                    goal="current_subtask",
                    progress=False,
                )
            )
        },
        {"train": data["train"], "state_features": s.state_features, "goal": "current_subtask"},
    )
    args = [
        "--policy.type=goal_bc",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--dataset.repo_id=local/kitchen_oracle",
        f"--dataset.root={labelled['train']}",
        "--wandb.enable=false",
    ]
    if ladder.oracle_num_workers:  # only then: the stages of runs without workers keep their inputs
        args.append(f"--num_workers={ladder.oracle_num_workers}")
    steps, batch = ladder.oracle_steps, ladder.oracle_batch_size
    train = run_stage(
        oracle / "train",
        lambda stage: run_lerobot_train(stage, args, steps, batch, s.seed, s.threads),
        {"args": args, "steps": steps, "batch_size": batch, "seed": s.seed},
    )
    told = ["--env.goal=current_subtask"]
    evaluation = run_stage(
        root / "oracle_skill_bc" / "eval",
        lambda stage: evaluate_on_target(s, stage, train["checkpoint"], target, env_args=told),
        {
            "checkpoint": train["checkpoint"],
            "env_args": [f"--env.state_features={s.state_features}", *told],
            "n": s.n_eval_episodes,
            "seed": s.seed,
        },
    )
    return {**evaluation, "train_wall_s": train["wall_s"]}


def run_cell(ladder: LadderSettings, source: str, seed: int, state_features: str, target: str) -> dict[str, dict]:
    """Every requested row of one (source, seed, state_features, target): {row: result}."""
    s = ladder.protocol(source, seed, state_features)
    root = s.out / s.source / target
    rows: dict[str, dict] = {}
    tag = f"[ladder {source} seed {seed} {state_features} {target}]"
    if "expert" in ladder.rows and source == "scripted" and state_features == ladder.state_features[0]:
        print(f"{tag} expert", flush=True)
        rows["expert"] = row_expert(s, target, root)
    chains = {}
    if "oracle_skill_bc" in ladder.rows:
        print(f"{tag} oracle skill-conditioned MLP", flush=True)
        chains["oracle"] = lambda: row_oracle_skill_bc(s, target, root, ladder)
    if set(METHOD_ROWS) & set(ladder.rows) or ladder.curve_steps:
        print(f"{tag} MASEIL (the protocol's stages)", flush=True)
        chains["method"] = lambda: run_target(s, target)
    if "labelled" in readapted_checkpoints(ladder.rows):
        # a chain of its own, so that with --jobs >= 2 it trains beside the method's instead of after it
        chains["labelled"] = lambda: stage_labelled_train(s, target, root)
    if chains or set(READAPTED_ROWS) & set(ladder.rows):
        stage_data(s, target, root)  # first: the chains all read it, and no two may run one stage
    done = dict(zip(chains, run_parallel(ladder.jobs, list(chains.values()))))
    if "oracle" in done:
        rows["oracle_skill_bc"] = done["oracle"]
    method = done.get("method")
    if set(METHOD_ROWS) & set(ladder.rows):
        for switching, result in method["eval"].items():
            rows[f"maseil_{switching}"] = {
                **result,
                "train_wall_s": method["train"]["wall_s"],
                "boundary_f1": method["segment"]["f1"],
            }
    if ladder.curve_steps:
        rows.update(rows_curve(s, target, root, method, ladder.curve_steps))
    if set(READAPTED_ROWS) & set(ladder.rows):
        print(f"{tag} adapted again ({', '.join(r for r in READAPTED_ROWS if r in ladder.rows)})", flush=True)
        rows.update(rows_readapted(s, target, root, method, ladder))
    return rows


# What the held-out orders are scored with: the method's rows without labels that the run asks for (the first,
# when it asks for none of them).
HELD_OUT_ROWS = (
    "maseil_effect",
    "maseil_effect_exact",
    "maseil_prior_effect",
    *(f"maseil_tempered{x}_effect" for x in TEMPERATURES),
)


def held_out_name(i: int) -> str:
    """The folder (beside the targets') of the i-th held-out order."""
    return f"held_out_{i}"


def run_held_out(ladder: LadderSettings, seed: int, state_features: str) -> dict[str, dict]:
    """HELD_OUT_ROWS on each held-out order (scripted): its demos recorded as a target's are, the first target's
    trained checkpoint (none of its play orders is held out; with --train-once, every target's) adapted on them
    and evaluated: {name: {row: result}}."""
    s = ladder.protocol("scripted", seed, state_features)
    first = ladder.targets[0]  # its stages are found finished where its cell ran
    train = stage_train(s, training_root(s, first), stage_data(s, first, s.out / s.source / first))
    only = replace(ladder, rows=tuple(r for r in HELD_OUT_ROWS if r in ladder.rows) or HELD_OUT_ROWS[:1])
    results = {}
    for i, order in enumerate(ladder.held_out_orders):
        target = ",".join(order)
        print(f"[ladder scripted seed {seed} {state_features} held-out order {i}: {target}]", flush=True)
        root = s.out / s.source / held_out_name(i)
        demos = stage_data(s, target, root, demos_only=True)["target"]
        results[held_out_name(i)] = rows_readapted(s, target, root, {"train": train}, only, demos)
    return results


CURVE_ROW = "maseil_fixed_at_"  # + the step count: row 6 at an earlier checkpoint of its training


def curve_dir(root: Path, step: int) -> Path:
    return root / f"ckpt{step:06d}"  # LeRobot's name for the checkpoint it adapts


def rows_curve(s: ProtocolSettings, target: str, root: Path, method: dict, steps: Sequence[int]) -> dict:
    """Row 6 (the protocol's adaptation and fixed-r_max evaluation) of the checkpoints the method's training
    saved at `steps`, each in its own folder beside the target's stages."""
    saved = Path(method["train"]["checkpoint"]).parents[1]  # run/checkpoints
    checkpoints = {step: saved / f"{step:06d}" / "pretrained_model" for step in steps}
    for step, checkpoint in checkpoints.items():  # every one checked before any stage runs
        if not checkpoint.is_dir():
            raise FileNotFoundError(
                f"curve step {step}: the training saved no checkpoint there ({checkpoint}); train with "
                f"--policy-override=--save_freq=N for an N that divides {step}"
            )
    rows = {}
    for step, checkpoint in checkpoints.items():
        adapted = stage_adapt(s, curve_dir(root, step), method["data"], {"checkpoint": str(checkpoint)})
        rows[f"{CURVE_ROW}{step}"] = stage_evaluate(s, target, curve_dir(root, step), adapted, "fixed")
    return rows


def stage_labelled_train(s: ProtocolSettings, target: str, root: Path) -> dict:
    """DIAGNOSTIC: MASEIL's M-step trained on the labelled segments of the protocol's training data, with the
    protocol's lerobot-train arguments and step count (experiments/labelled_training.py)."""
    data = stage_data(s, target, root)
    args = [f"--config_path={s.train_config}", f"--dataset.root={data['train']}", *s.policy_overrides]

    def compute(stage: Path) -> dict:
        run_dir = stage / "run"
        command = lerobot_train_command(args, run_dir, s.train_steps, s.batch_size, s.seed)
        module = [sys.executable, "-m", "lerobot_maseil.experiments.labelled_training"]
        wall = run_cli([*module, *command[1:]], stage / "train.log", s.threads)
        return {
            "checkpoint": str(run_dir / "checkpoints" / "last" / "pretrained_model"),
            "steps": s.train_steps,
            "wall_s": wall,
            "last_log": last_train_log(stage / "train.log"),
        }

    inputs = {"args": args, "steps": s.train_steps, "batch_size": s.batch_size, "seed": s.seed}
    return run_stage(training_root(s, target) / "labelled" / "train", compute, inputs)


def readapted_checkpoints(rows: Sequence[str]) -> tuple[str, ...]:
    """The trained checkpoints ("method", "labelled") that the READAPTED_ROWS among `rows` adapt again."""
    return tuple(dict.fromkeys(ADAPTATIONS[READAPTED_ROWS[row][0]][2] for row in READAPTED_ROWS if row in rows))


def rows_readapted(
    s: ProtocolSettings,
    target: str,
    root: Path,
    method: dict | None,
    ladder: LadderSettings,
    demos: str | None = None,
) -> dict:
    """The READAPTED_ROWS asked for: a trained checkpoint (the protocol's, or the labelled M-step's) adapted
    again on the same target demos (`demos`, default the cell's) with each needed ADAPTATIONS entry, then
    evaluated with the row's switching rule."""
    demos = demos or stage_data(s, target, root)["target"]
    checkpoints = {}

    def checkpoint_of(kind: str) -> str:
        if kind not in checkpoints:
            trained = method["train"] if kind == "method" else stage_labelled_train(s, target, root)
            checkpoints[kind] = trained["checkpoint"]
        return checkpoints[kind]

    for kind in readapted_checkpoints(ladder.rows):
        checkpoint_of(kind)  # trained before the chains below, which share it
    available = json.loads((Path(demos) / "meta" / "info.json").read_text())["total_episodes"]
    n_demos = {name: count or s.adapt_demos for name, (_, count, _) in ADAPTATIONS.items()}  # None: the protocol's
    wanted = []
    for row in (row for row in READAPTED_ROWS if row in ladder.rows):
        n = n_demos[READAPTED_ROWS[row][0]]
        if n > available:
            print(f"[{s.source} {target}] {row}: skipped, {n} demos asked and {available} exist", flush=True)
        else:
            wanted.append(row)

    def adapt_then_evaluate(name: str) -> dict:
        """One adaptation and the evaluations of every wanted row that reads it: {row: result}."""
        extra, n = ADAPTATIONS[name][0], n_demos[name]
        checkpoint = checkpoint_of(ADAPTATIONS[name][2])
        adapted = run_stage(
            root / f"adapt_{name}",
            lambda stage: run_adapt(stage, checkpoint, demos, n, s.threads, extra),
            {"checkpoint": checkpoint, "demos": demos, "n_demos": n, "args": list(extra)},
        )
        rows = {}
        for row in (row for row in wanted if READAPTED_ROWS[row][0] == name):
            _, switching, env_extra = READAPTED_ROWS[row]
            policy_args = [f"--policy.switching={switching}"]
            rows[row] = run_stage(
                root / f"eval_{row}",
                lambda stage, p=policy_args, e=env_extra: evaluate_on_target(
                    s, stage, adapted["checkpoint"], target, p, e
                ),
                {
                    "checkpoint": adapted["checkpoint"],
                    "policy_args": policy_args,
                    "env_args": [f"--env.state_features={s.state_features}", *env_extra],
                    "seed": s.seed,
                },
            )
        return rows

    names = list(dict.fromkeys(READAPTED_ROWS[row][0] for row in wanted))
    chains = run_parallel(ladder.jobs, [lambda name=name: adapt_then_evaluate(name) for name in names])
    by_row = {row: result for chain in chains for row, result in chain.items()}
    return {row: by_row[row] for row in wanted}  # the rows' own order


# --- report -------------------------------------------------------------------------------------------------
def collect(ladder: LadderSettings, results: dict) -> dict:
    """{source: {row: {features: {target: {"per_seed": [...], "mean": m, "std": sd}}}}} over the seeds present."""
    table: dict = {}
    for (source, seed, features, target), rows in sorted(results.items()):
        for row, result in rows.items():
            cell = table.setdefault(source, {}).setdefault(row, {}).setdefault(features, {}).setdefault(target, {})
            cell.setdefault("seeds", []).append(seed)
            cell.setdefault("per_seed", []).append(result["mean"])
    for rows in table.values():
        for by_features in rows.values():
            for by_target in by_features.values():
                for cell in by_target.values():
                    cell["mean"] = float(np.mean(cell["per_seed"]))
                    cell["std"] = float(np.std(cell["per_seed"]))
    return table


def markdown(ladder: LadderSettings, table: dict) -> str:
    lines = [
        "# The ladder (issue 14): where the kitchen score is lost",
        "",
        "Held-out target order, its demos only for adaptation, lerobot-eval, "
        f"{ladder.n_eval_episodes} episodes per cell and seed; each cell: mean score of 4 (seed-to-seed std, number of "
        "training seeds), the seeds column: every seed found. The table is rebuilt from every finished stage under "
        "the run folder, so runs of some rows or seeds into it fill it. "
        "Rows marked DIAGNOSTIC use ground-truth labels (never the method). `joints`: observation.state is the "
        "robot's joint positions; `kinematic`: plus the end effector's pose and its vectors to the handle sites "
        "(MuJoCo forward kinematics of the observed joints, no labels).",
        "",
        f"Command: `{command_line(ladder)}`",
        "",
    ]
    for source, rows in table.items():
        lines += [f"## {source} demos", "", "| row | features | " + " | ".join(ladder.targets) + " | mean | seeds |"]
        lines.append("|---|---|" + "---|" * (len(ladder.targets) + 2))
        for row in ROW_TITLES:  # the ladder's order, each variant beside the row it varies
            for features in STATE_FEATURES:
                cells = rows.get(row, {}).get(features)
                if not cells:
                    continue
                lines.append(f"| {ROW_TITLES[row]} | {features} | " + " | ".join(_cells(ladder, cells)))
        lines.append("")
    return "\n".join(lines)


def command_line(ladder: LadderSettings) -> str:
    defaults = LadderSettings()
    args = []
    for name in ("sources", "targets", "seeds", "state_features", "rows"):
        if getattr(ladder, name) != getattr(defaults, name):
            args.append(f"--{name.replace('_', '-')} {','.join(str(v) for v in getattr(ladder, name))}")
    for name in (*INT_SETTINGS, "primitive_features", "action_noise"):
        if getattr(ladder, name) != getattr(defaults, name):
            args.append(f"--{name.replace('_', '-')} {getattr(ladder, name)}")
    if ladder.target_action_noise is not None:
        args.append(f"--target-action-noise {ladder.target_action_noise}")
    if ladder.held_out_orders_file is not None:
        args.append(f"--held-out-orders {ladder.held_out_orders_file}")
    if ladder.train_once:
        args.append("--train-once")
    if ladder.curve_steps:
        args.append(f"--curve-steps {','.join(map(str, ladder.curve_steps))}")
    args += [f"--policy-override={x}" for x in ladder.extra_policy_overrides]
    return "python -m lerobot_maseil.experiments.ladder " + " ".join(args)


def finished_cells(ladder: LadderSettings) -> dict:
    """Every finished row on disk under `ladder.out` for the requested sources / targets / features, over all
    seeds found there (so that runs of other --seeds into the same --out join the report)."""

    results = {}
    for source in ladder.sources:
        for seed_dir in sorted((ladder.out / source).glob("seed*")):
            seed = int(seed_dir.name.removeprefix("seed"))
            for features in ladder.state_features:
                for target in ladder.targets:
                    root = seed_dir / f"maseil_{features}" / source / target
                    rows = {}
                    if (r := stage_result(root / "expert")) is not None:
                        rows["expert"] = r
                    if (r := stage_result(root / "oracle_skill_bc" / "eval")) is not None:
                        rows["oracle_skill_bc"] = r
                    for switching in ("fixed", "closed_loop"):
                        if (r := stage_result(root / f"eval_{switching}")) is not None:
                            rows[f"maseil_{switching}"] = r
                    for row in READAPTED_ROWS:
                        if (r := stage_result(root / f"eval_{row}")) is not None:
                            rows[row] = r
                    for step in ladder.curve_steps:
                        if (r := stage_result(curve_dir(root, step) / "eval_fixed")) is not None:
                            rows[f"{CURVE_ROW}{step}"] = r
                    rows = {k: v for k, v in rows.items() if k in ladder.rows or k.startswith(CURVE_ROW)}
                    if rows:
                        results[(source, seed, features, target)] = rows
    return results


def section_head(title: str, text: str, columns: Sequence[str]) -> list[str]:
    """The first lines of a report section: its title, a paragraph, and the header of its table."""
    return [f"## {title}", "", text, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def curve_markdown(ladder: LadderSettings, table: dict) -> str:
    """Row 6 against the training steps: the curve steps' rows, then the finished training's own row."""
    lines = []
    for source, rows in table.items():
        steps = [s for s in ladder.curve_steps if f"{CURVE_ROW}{s}" in rows]
        if not steps:
            continue
        lines += section_head(
            f"Row 6 against training steps ({source} demos)",
            "The same training's saved checkpoints, each adapted and evaluated as row 6 (fixed r_max).",
            ["steps", "features", *ladder.targets, "mean", "seeds"],
        )
        keyed = [(str(s), f"{CURVE_ROW}{s}") for s in steps] + [(str(ladder.train_steps), "maseil_fixed")]
        for label, row in keyed:
            for features, cells in rows.get(row, {}).items():
                lines.append(f"| {label} | {features} | " + " | ".join(_cells(ladder, cells)))
        lines.append("")
    return "\n".join(lines) + ("\n" if lines else "")


def _cells(ladder: LadderSettings, cells: dict) -> list[str]:
    """A table row's cells after its label: each target's mean (std, seeds), the mean over targets, the seeds."""
    means = [cells[t]["mean"] for t in ladder.targets if t in cells]
    text = [
        f"{cells[t]['mean']:.2f} ({cells[t]['std']:.2f}, {len(cells[t]['seeds'])})" if t in cells else "-"
        for t in ladder.targets
    ]
    seeds = sorted({seed for t in cells for seed in cells[t]["seeds"]})
    mean = f"{np.mean(means):.2f}" if len(means) == len(ladder.targets) else "-"
    return [*text, mean, f"{seeds} |"]


def demo_pace(ladder: LadderSettings) -> dict:
    """{source: {target: {"lengths": [...], "within_horizon": share}}}: the lengths of the adaptation demos
    (the first `adapt_demos` target demos of every cell's data stage on disk), against the evaluation's
    horizon. A plan that keeps its demo's pace (fixed r_max) cannot finish the order in time when its demo
    did not, so this bounds the demo-paced rows whatever the skills."""
    from lerobot_maseil.policy.adapt_checkpoint import dataset_metadata  # here: it imports torch and lerobot (~9 s)

    pace: dict = {}
    for source in ladder.sources:
        for features in ladder.state_features:
            for target in ladder.targets:
                for data in (ladder.out / source).glob(f"seed*/maseil_{features}/{source}/{target}/data"):
                    if (result := stage_result(data)) is None:
                        continue
                    episodes = dataset_metadata(result["target"]).episodes
                    lengths = [int(episodes[i]["length"]) for i in range(min(ladder.adapt_demos, len(episodes)))]
                    pace.setdefault(source, {}).setdefault(target, {"lengths": []})["lengths"] += lengths
    for by_target in pace.values():
        for cell in by_target.values():
            cell["within_horizon"] = float(np.mean([n <= ladder.episode_length for n in cell["lengths"]]))
    return pace


def pace_markdown(ladder: LadderSettings, pace: dict) -> str:
    if not pace:
        return ""
    lines = section_head(
        f"The adaptation demos' pace against the {ladder.episode_length}-step horizon",
        "The first adapt_demos target demos of every cell above (all seeds and features pooled): a plan that keeps "
        "its demo's pace (fixed r_max) cannot finish the order within the horizon when its demo did not.",
        ["source", "target", "demos", "median length", "longest", "within the horizon"],
    )
    for source, by_target in pace.items():
        for target, cell in by_target.items():
            n = cell["lengths"]
            lines.append(
                f"| {source} | {target} | {len(n)} | {np.median(n):.0f} | {max(n)} | {cell['within_horizon']:.0%} |"
            )
    return "\n".join(lines) + "\n"


def segment_scores(ladder: LadderSettings) -> dict:
    """{source: {features: {target: {"f1": [...], "nmi": [...], "seeds": [...]}}}}: the protocol's segment stage
    of every cell on disk (the method's checkpoint segmenting all target demos, scored against the labels):
    boundary F1 within +-10 steps and the normalised mutual information of the frames' skill ids with their
    subtasks (DIAGNOSTIC: what row 6's segments and skills mean)."""
    scores: dict = {}
    for source in ladder.sources:
        for features in ladder.state_features:
            for target in ladder.targets:
                for seed_dir in sorted((ladder.out / source).glob("seed*")):
                    result = stage_result(seed_dir / f"maseil_{features}" / source / target / "segment")
                    if result is None or result.get("skill_subtask_nmi") is None:
                        continue
                    cell = scores.setdefault(source, {}).setdefault(features, {}).setdefault(target, {})
                    cell.setdefault("seeds", []).append(int(seed_dir.name.removeprefix("seed")))
                    cell.setdefault("f1", []).append(result["f1"])
                    cell.setdefault("nmi", []).append(result["skill_subtask_nmi"])
    return scores


def segments_markdown(ladder: LadderSettings, scores: dict) -> str:
    lines = []
    for source, by_features in scores.items():
        lines += section_head(
            f"Row 6's segments and skills against the labels ({source} demos, DIAGNOSTIC)",
            "The method's checkpoint segments every target demo (E-step and its rule) and PCOC names each segment's "
            "skill: boundary F1 within +-10 steps, and the normalised mutual information between the frames' skill "
            "ids and their true subtasks (1: the skills are the subtasks; the issue asks >= 0.8). Mean over seeds.",
            ["features", "target", "boundary F1", "skill-subtask NMI", "seeds"],
        )
        for features, by_target in by_features.items():
            for target, cell in by_target.items():
                lines.append(
                    f"| {features} | {target} | {np.mean(cell['f1']):.2f} | {np.mean(cell['nmi']):.2f} | "
                    f"{sorted(cell['seeds'])} |"
                )
        lines.append("")
    return "\n".join(lines)


def held_out_scores(ladder: LadderSettings) -> dict:
    """Each held-out order's finished HELD_OUT_ROWS over the seeds on disk, and the mean over the orders per seed
    (a seed counts only once it has every order): {row: {"orders": [...], "mean_per_seed": {seed: m}, "mean": m}}."""
    if not ladder.held_out_orders or "scripted" not in ladder.sources:
        return {}
    scores: dict = {}
    for seed_dir in sorted((ladder.out / "scripted").glob("seed*")):
        seed = int(seed_dir.name.removeprefix("seed"))
        for i in range(len(ladder.held_out_orders)):
            root = seed_dir / f"maseil_{ladder.state_features[0]}" / "scripted" / held_out_name(i)
            for row in HELD_OUT_ROWS:
                if (r := stage_result(root / f"eval_{row}")) is not None:
                    scores.setdefault(row, {}).setdefault(str(seed), {})[i] = r["mean"]  # str: as JSON reads back
    table = {}
    for row, by_seed in scores.items():
        complete = {
            seed: by_order for seed, by_order in by_seed.items() if len(by_order) == len(ladder.held_out_orders)
        }
        per_seed = {seed: float(np.mean(list(by_order.values()))) for seed, by_order in complete.items()}
        table[row] = {
            "orders": [
                {
                    "order": list(order),
                    "per_seed": {seed: by_seed[seed][i] for seed in by_seed if i in by_seed[seed]},
                }
                for i, order in enumerate(ladder.held_out_orders)
            ],
            "mean_per_seed": per_seed,
            "mean": float(np.mean(list(per_seed.values()))) if per_seed else None,
        }
    return table


def held_out_markdown(ladder: LadderSettings, table: dict) -> str:
    if not table:
        return ""
    lines = []
    for row, cells in table.items():
        seeds = sorted({seed for order in cells["orders"] for seed in order["per_seed"]}, key=int)
        lines += section_head(
            f"Held-out orders ({ROW_TITLES[row].split('.')[0]}, scripted, {ladder.state_features[0]})",
            f"{len(ladder.held_out_orders)} orders that no seed's play orders hold ({ladder.held_out_orders_file}), "
            f"each adapted on {ladder.adapt_demos} of its own scripted demos; {ladder.n_eval_episodes} episodes per "
            "cell and seed; the mean row counts a seed once it has every order.",
            ["order", *(f"seed {seed}" for seed in seeds), "mean"],
        )
        for order in cells["orders"]:
            values = [order["per_seed"].get(seed) for seed in seeds]
            found = [v for v in values if v is not None]
            mean = f"{np.mean(found):.2f}" if found else ""
            shown = " | ".join("" if v is None else f"{v:.1f}" for v in values)
            lines.append(f"| {', '.join(order['order'])} | {shown} | {mean} |")
        per_seed = " | ".join(
            f"**{cells['mean_per_seed'][seed]:.2f}**" if seed in cells["mean_per_seed"] else "" for seed in seeds
        )
        mean = f"**{cells['mean']:.2f}**" if cells["mean"] is not None else ""
        lines += [f"| mean over the orders | {per_seed} | {mean} |", ""]
    return "\n".join(lines)


def write_report(ladder: LadderSettings) -> dict:
    table = collect(ladder, finished_cells(ladder))
    pace = demo_pace(ladder)
    segments = segment_scores(ladder)
    held_out = held_out_scores(ladder)
    record = {
        "settings": settings_record(ladder),
        "command": command_line(ladder),
        "table": table,
        "held_out": held_out,
        "segments": segments,
        "demo_pace": pace,
    }
    report = relative_paths(record, ladder.out)
    sections = (
        markdown(ladder, table),
        held_out_markdown(ladder, held_out),
        curve_markdown(ladder, table),
        segments_markdown(ladder, segments),
        pace_markdown(ladder, pace),
    )
    text = "\n".join(section for section in sections if section)  # a blank line between two
    write_report_files(ladder.results, report, text)
    return report


def run_ladder(ladder: LadderSettings) -> dict:
    for source in ladder.sources:
        for seed in ladder.seeds:
            for features in ladder.state_features:
                for target in ladder.targets:
                    run_cell(ladder, source, seed, features, target)
                    write_report(ladder)  # after every cell, so that a long run shows its table as it goes
                if source == "scripted" and ladder.held_out_orders and features == ladder.state_features[0]:
                    run_held_out(ladder, seed, features)
                    write_report(ladder)
    return write_report(ladder)


def _csv(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def main(argv: Sequence[str] | None = None) -> dict:
    d = LadderSettings.__dataclass_fields__
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sources", default=",".join(SOURCES))
    p.add_argument("--targets", default="MBLS,MKSH,MKTL")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--state-features", default=",".join(STATE_FEATURES))
    p.add_argument("--rows", default=",".join(DEFAULT_ROWS), help=f"a subset of {','.join(ROWS)}")
    p.add_argument("--out", type=Path, default=d["out"].default)
    p.add_argument("--results", type=Path, default=d["results"].default, help="report path without suffix")
    for name in (*INT_SETTINGS, "threads", "jobs"):
        p.add_argument(f"--{name.replace('_', '-')}", dest=name, type=int, default=d[name].default)
    p.add_argument("--primitive-features", default=d["primitive_features"].default)
    p.add_argument("--action-noise", type=float, default=d["action_noise"].default, help="scripted DART noise")
    p.add_argument(
        "--target-action-noise", type=float, default=None, help="the target demos' (default: --action-noise)"
    )
    p.add_argument("--train-once", action="store_true", help="one training run per seed, shared by the targets")
    p.add_argument("--held-out-orders", type=Path, default=None, help="JSON file of orders no play set may hold")
    p.add_argument("--curve-steps", default="", help="row 6 at these saved steps of the training, e.g. 2000,4000")
    p.add_argument("--policy-override", action="append", default=[], help="extra lerobot-train argument of MASEIL")
    p.add_argument("--report-only", action="store_true", help="rebuild the report from the finished stages")
    a = p.parse_args(argv)
    ladder = LadderSettings(
        sources=_csv(a.sources),
        targets=_csv(a.targets),
        seeds=tuple(int(x) for x in _csv(a.seeds)),
        state_features=_csv(a.state_features),
        rows=_csv(a.rows),
        out=a.out,
        results=a.results,
        primitive_features=a.primitive_features,
        action_noise=a.action_noise,
        target_action_noise=a.target_action_noise,
        train_once=a.train_once,
        held_out_orders_file=a.held_out_orders,
        curve_steps=tuple(int(x) for x in _csv(a.curve_steps)),
        extra_policy_overrides=tuple(a.policy_override),
        **{k: getattr(a, k) for k in (*INT_SETTINGS, "threads", "jobs")},
    )
    report = write_report(ladder) if a.report_only else run_ladder(ladder)
    print(markdown(ladder, report["table"]))
    return report


def cli() -> None:
    run_command(main, "python -m lerobot_maseil.experiments.ladder")


if __name__ == "__main__":
    cli()

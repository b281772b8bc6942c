"""Configuration of the MASEIL policy (`--policy.type=maseil`)."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

SEGMENTER_FEATURES = ("robot", "robot+objects", "all")
SEGMENTATION_RULES = ("smoothed", "filtered", "map_drop", "k_segments", "effect")
SWITCHING_RULES = ("fixed", "closed_loop", "effect", "env_progress")
HEAD_CONDITIONING_RULES = ("segment", "skill", "aligned", "prior")
PLAN_DEMOS_RULES = ("first", "modal")
SKILL_ASSIGNMENTS = ("pcoc", "exact")
SKILL_POSTERIORS = ("pcoc", "exact")
SKILL_EFFECTS = ("learnt", "clustered")
SWITCH_FEATURES = ("robot+objects", "robot")
MAX_ADAPT_DEMOS = 10
GOAL_PREFIX = "goal."  # environment_state entries so named are the goal, not object state (the kitchen's)


@PreTrainedConfig.register_subclass("maseil")
@dataclass
class MaseilConfig(PreTrainedConfig):
    """MASEIL: hierarchical imitation learning by MOCA segmentation (E-step) and skills (M-step).

    One training sample is a window of `chunk_size` consecutive steps of one episode (padded at the episode
    end; padded steps, `action_is_pad`, are masked out everywhere). Per window (maths.md, Algorithm 1):
    the E-step loss is the MOCA negative log-likelihood of the actions; the window is segmented without
    gradients; each segment j is scored under every skill head of the primitive, classified by the
    LSTM + PCOC hierarchy into q(z | h_j), and the M-step loss is the negative ELBO by exact enumeration
    over the skills. Loss = E-step NLL per step + NELBO per step. Skill labels are never used.

    The paper's delta-weighted NELBO feedback into the E-step is left out: with separate backbones and a
    hard (no-gradient) segmentation its gradient with respect to the E-step parameters is exactly zero, so a
    `delta` field would do nothing.

    Inputs: `observation.state` (robot state) and, when the dataset has it, `observation.environment_state`
    (object state in its first `n_object_dims` entries, then the goal); output: `action`. Every size comes
    from the dataset's features; a state-only dataset (no environment state) trains, adapts and segments on
    the robot state alone.

    Args:
        n_skills: Number of skills N (heads of the primitive, classes of PCOC).
        chunk_size: Window length T in steps; every sample holds T steps of observations and actions.
        segmenter_features: What the E-step backbone sees: "robot" (observation.state), "robot+objects"
            (plus the object part of observation.environment_state), "all" (plus the goal). A backbone that
            sees state and goal can predict a whole demo without any changepoint (maths.md), hence the
            default "robot+objects".
        primitive_features: What the primitive backbone sees, from the same choices. "all" (state, objects and
            goal) lets one head imitate every subtask, since the goal names the task; "robot+objects" leaves
            the subtask to the skill z.
        primitive_phase: Give the primitive backbone one more input, the phase of each step in its skill
            (offset in its segment / segment length in training, steps run / r_max at test time), so that one
            conditioned linear head can act differently at the start and the end of a long skill (reach, grasp,
            pull) instead of needing a segment per phase.
        n_object_dims: Number of leading entries of observation.environment_state that are object state
            (the rest is the goal). None (default): read off the training dataset's feature names, the
            entries before the first one named "goal.*" (the kitchen datasets: 21 objects, then the goal); all
            of them when the names do not say; 0 without an environment state.
        segmenter_hidden_dims: Hidden sizes of the E-step MLP backbone.
        primitive_hidden_dims: Hidden sizes of the primitive MLP backbone (input: `primitive_features`).
        n_phi: Feature size of the primitive's ALPaCA backbone (and of the E-step's unless `segmenter_n_phi`).
        segmenter_n_phi: Feature size of the E-step's ALPaCA backbone; None (default): `n_phi`. The E-step's
            lattice costs O(T R n_phi^2) per window, the primitive's heads O(T n_phi^2): a wide primitive
            (what the kitchen's held-out orders need, issue 14's ladder row 3) with a narrow segmenter keeps
            training at the narrow E-step's speed.
        alpaca_prior_var: Initial prior variance scale of the ALPaCA last layers (P0 ~ prior_var I).
        alpaca_noise_var: Initial observation noise variance of the ALPaCA models (normalised actions).
        shared_head_covariance: The skill heads share one prior covariance P0 (they still differ in their prior
            mean K0 and noise): scoring every segment under every head then costs one n_phi x n_phi Cholesky per
            segment instead of one per segment and head (N times less; what makes a wide primitive affordable:
            n_phi=128 trains at ~1 s/step on this machine with per-head P0).
        head_init_std: Standard deviation of the random initial K0 of each skill head (> 0 breaks the
            symmetry between skills).
        lstm_hidden_dim: Hidden size of the hierarchy LSTM over a segment's (robot state, object state,
            action) sequence (not the goal: it is constant over a demo and would name the task, not the skill).
        lstm_n_layers: Number of LSTM layers.
        embedding_dim: Size of the PCOC embedding the LSTM state is projected to.
        pcoc_init_std: Standard deviation of the initial PCOC class prototypes.
        skill_posterior: Which q(z | segment) the M-step's NELBO takes: "exact" (default: the skills' exact
            posterior p(z | segment) proportional to p(z) pi_a(segment | z), which the closed-form head scores
            give by enumeration; the NELBO at its minimum over q is then -log sum_z p(z) pi_a(segment | z), and
            PCOC is trained to match that posterior, KL(p(z | segment) || q(z | h)), and still classifies the
            demo segments at adaptation) or "pcoc" (the paper's and maths.md's: q from PCOC on the LSTM
            embedding). With "pcoc" the heads are weighted by a classifier that starts uniform, so they move
            together and one takes every segment (the toy dataset: skill-law NMI 0.00; "exact": 0.79, the two
            laws). The kitchen config keeps "pcoc": on 229 scripted orders (seed 0, 5,000 steps) it scored
            2.5 / 1.3 on MBLS / MKSH against "exact"'s 2.0 / 1.0, although "exact" uses more skills.
        skill_information_weight: Weight w of an extra loss term w (log N - I(z; segment)), I = H(mean_j q_j) -
            mean_j H(q_j) over the segments of a batch (0: the paper's NELBO alone). The NELBO's KL(q || Uniform)
            pulls every q_j to uniform while the reconstruction rewards the best head for every segment: heads
            collapse to one (measured: usage entropy 0-0.64 nats of log 7 on human demos).
        skill_effect_weight: Weight w_e of the segment's effect in its skill likelihood (0: the actions alone).
            With w_e > 0 a skill also generates what its segment does to the objects, e_j = o_end - o_start
            (the object part of the environment state, normalised), from a diagonal Gaussian of its own
            (a PCOC class-conditional: mean and variance learnt per skill): log p(segment_j | z) =
            log pi_a(actions_j | states_j, z) + w_e log N(e_j; mu_z, Sigma_z). The actions alone do not tell
            skills apart in the kitchen (one head takes every segment), while the object a segment moves does.
        skill_effects: How the skills' effect models (with skill_effect_weight) get their means and variances:
            "learnt" (by gradient with the rest, from random means) or "clustered" (fitted once before training,
            and then held: k-means of what the training episodes' segments, cut by the effect rule, do to the
            objects, n_skills clusters of which the first is held at zero for the segments that move nothing;
            each cluster's variance its spread, at least skill_effect_min_std^2). Learnt, the Gaussians widen
            into each other and skills cover several objects (issue 14); clustered, a skill is one kind of object
            change, and the heads learn how to make it. Needs the training dataset: lerobot-train passes it.
        skill_effect_min_std: Floor of a clustered effect model's standard deviation per object dimension
            (normalised units; a subtask moves its object by 0.5-1.5, an object at rest drifts by up to ~0.3).
        skill_prior_weight: Weight w_p of the skills' priors acting alone in the M-step loss (0: the evidence
            alone): - w_p sum_j sum_z q(z | j) sum_t log N(a_t; K0_z^T phi_t, (1 + phi_t^T P0_z phi_t) sigma_z^2)
            per step, with q the M-step's skill weights (the exact posterior, PCOC's, or the label). The
            evidence lets a broad P0 leave the acting to the demo's conditioning: heads trained on the kitchen's
            labelled subtasks scored 4.0 on MBLS conditioned and 0.0 at their priors.
        hazard: Prior changepoint probability per step lambda of MOCA.
        learn_hazard: Learn the hazard (its logit is a parameter) instead of keeping it fixed.
        max_run_length: Number R of run-length hypotheses of MOCA (the last one absorbs longer runs).
        segmentation_rule: How a window is cut into segments: "smoothed" (peaks of the smoothed changepoint
            posterior above `changepoint_threshold`, `min_segment_length` apart), "filtered" (the same peak
            rule on the online filtered p(changepoint at t | steps up to t): what a segmenter that cannot look
            ahead gets), "map_drop" (the paper's
            rule: the MAP run length falls below `map_drop_zeta`), "k_segments" (exact MAP split into
            `k_segments` segments; windows too short for that get fewer), "effect" (not the run-length model:
            a cut where the thing that moves stops, its object dimensions taken together, see
            `effect_step_change`; segments are then "reach and move one thing").
        effect_step_change: The "effect" rule: a step moves an object dimension when it changes by at least this
            much (normalised) to the next step.
        effect_noise_scale: The "effect" rule: a dimension's step change must also reach this multiple of its
            median |step change| over the sequence (its noise level), so that a jittering dimension (the kettle
            of the human demos: ~0.2 normalised per step) does not outvote the object that moves.
        effect_min_motion: The "effect" rule: a motion (a run of steps each moving a dimension the run has moved, so
            one thing's several coordinates together) cuts only when it has at least this many moving steps; cuts
            are at least `min_segment_length` apart.
        effect_max_pause: The "effect" rule: pauses of up to this many steps inside a motion do not end it (a step
            that moves another thing ends it at once, so a long pause only joins motions of the same thing).
        changepoint_threshold: Threshold of the "smoothed" and "filtered" rules (0.97: measured, see the field's comment).
        min_segment_length: Minimum segment length of the "smoothed", "filtered" and "k_segments" rules (15: measured).
        map_drop_zeta: zeta of the "map_drop" rule.
        k_segments: Number of segments per window of the "k_segments" rule.
        head_conditioning: Which demo segments condition the head of plan step k at adaptation: "segment"
            (the segments at position k of the demos when all demos have the same number of segments, else
            the first demo's k-th segment; one demo: exactly its k-th segment) or "skill" (every segment of
            every demo classified as step k's skill: one conjugate update over their union, so repeated skills
            share one conditioned head) or "aligned" (the first demo's segments make the plan; every demo is
            time-warped onto it by DTW and its steps condition the plan step they are aligned with, so that
            all demos count even when their segment counts differ) or "prior" (no conditioning: each step's
            head is its skill's prior; the demos set only the plan's skills, lengths and end states, which tells
            what the skill library knows on its own from what the few demo steps add).
        plan_demos: Which demos make the plan when their segment counts differ (with "segment" or "skill"
            conditioning; "aligned" always plans from the first): "first" (the first demo alone: its segments
            are the steps and, under "segment", condition their heads) or "modal" (the demos with the most
            common count, ties going to the earliest of them: step k's skill is their majority, r_max_k their
            mean, and their k-th segments condition step k, as when every demo agrees).
        skill_assignment: How adaptation names each demo segment's skill: "pcoc" (the paper's: PCOC's MAP class
            on the segment's LSTM embedding) or "exact" (the MAP of the exact posterior p(z | segment)
            proportional to pi_a(segment | z), times the effect model's likelihood with skill_effect_weight,
            which the heads' closed-form scores give by enumeration: the quantity PCOC is trained to imitate
            under skill_posterior="exact", without its amortisation error; no gradient step either way).
            On the kitchen effect-skills setting (ladder row 6x, three seeds) it changed 11 of 39 plans and the
            scores little (targets 2.93 / 1.93 / 3.60 against PCOC's 2.93 / 1.97 / 3.60, held-out orders 2.86
            against 2.76); on two earlier checkpoints (since lost) PCOC had named a bottom burner segment with a
            skill whose heads explained it 90-350 nats worse.
        adaptation_temperature: Each demo step weighs 1/T of an observation in the conjugate update of its
            plan step's head (a tempered posterior): 1 is the exact posterior; T > 1 keeps the conditioned
            head nearer its skill's prior, where the few demo steps would otherwise pull it onto a fit that
            only holds along the demo.
        max_plan_step_length: At adaptation, split every demo segment longer than this many steps into the
            fewest near-equal pieces of at most that length (0: no split). Each piece becomes a plan step of the
            whole segment's skill (PCOC classifies the segment, not the piece), with that skill's prior
            conditioned on the piece's steps only, so one linear head has to cover a short stretch of the demo
            instead of a whole subtask.
        switching: How `select_action` moves from one skill of the adapted plan to the next: "fixed" (the
            paper: skill k runs for exactly r_max_k steps, its demo segment's length) or "closed_loop" (switch
            as soon as the current normalised robot + object state is within `switch_threshold` of the end
            state of the skill's demo segment, with `switch_timeout` x r_max_k steps as a time-out) or, a
            DIAGNOSTIC that uses ground truth, "env_progress" (switch when the goal part of
            observation.environment_state changes: with the kitchen env's `--env.goal=current_subtask` that is
            the moment the env credits a subtask; the issue-14 ladder's "true switching" rows, never the method)
            or "effect" (a skill is done when what it was changing does what it did in the demo: at adaptation
            each plan step records the object dimension that moved most from its demo segment's start to its
            end, with the direction it moved in and its value at the segment's end; at test time the step
            ends once that dimension has reached its end value (within `effect_tolerance`, in the direction of
            motion, so an overshoot counts), after `switch_min_fraction` x r_max steps, with `switch_timeout`
            x r_max steps as a time-out; a step whose objects were still at its end (a reach) runs its fixed
            r_max).
        switch_threshold: Root-mean-square distance per dimension, in normalised robot + object state, below
            which the closed-loop rule considers the skill done.
        switch_timeout: Time-out of the closed-loop rule as a multiple of r_max (> 0).
        switch_min_fraction: The closed-loop rule never switches before this multiple of r_max (0: as soon as
            the end state is reached; 1: not before the fixed rule would, so that closed loop only holds on to
            a skill whose demo end state is not reached yet, up to the time-out). In [0, switch_timeout].
        switch_features: What the closed-loop rule compares: "robot+objects" (normalised robot + object state)
            or "robot" (normalised robot state only: on the kitchen human demos, object joints with a standard
            deviation of 3e-4 or 0 turn sensor noise into normalised distances of ~0.7 per step, which swamp the
            robot + object distance; the robot state alone goes from ~1.4 at a segment's start to ~0.3 one step
            before its end, medians over 80 labelled subtask segments).
        effect_tolerance: How far short of its demo end value (normalised units, along the direction of motion)
            the "effect" rule's object dimension may be when it calls the skill done.
        effect_min_change: Smallest normalised change of an object dimension from a demo segment's start to its
            end that makes it the segment's effect (below it the segment moved no object).
        adaptation_tasks: The dataset `task` strings of the demos the plan was adapted on (written by
            `lerobot-maseil-adapt`; empty for a trained checkpoint or a plan set in Python). An environment whose
            task is another one is refused at its first action: the plan would run another task's skills and
            score 0 without a word.
        allow_task_mismatch: Run the plan in such an environment anyway, with a warning
            (`lerobot-eval --policy.allow_task_mismatch=true`: transfer experiments, or tasks that name the same
            order in other words).
        optimizer_lr: AdamW learning rate.
        optimizer_weight_decay: AdamW weight decay.
        optimizer_grad_clip_norm: Gradient clipping norm.
        normalization_eps: Added to the observations' standard deviations by the normaliser (see the field's comment).
    """

    # Input / output structure.
    n_obs_steps: int = 1
    chunk_size: int = 100
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.MEAN_STD,
            "ENV": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    # Added to the standard deviation of every observation feature by the MEAN_STD normaliser (LeRobot's
    # default is 1e-8; the action keeps it, see processor_maseil). Kitchen
    # training sets hold dimensions that barely move (the goal of an object every training order includes,
    # objects no training order touches): with 1e-8 a new order's goal normalised to 7.5e7 and broke the
    # adaptation's Cholesky. 0.05 is small against a subtask's joint travel (0.3-1.6) and large against
    # the sensor noise (3e-4).
    normalization_eps: float = 0.05
    n_skills: int = 7
    segmenter_features: str = "robot+objects"
    primitive_features: str = "all"
    primitive_phase: bool = False
    n_object_dims: int | None = None

    # Architecture: backbones (MLP -> n_phi features for ALPaCA last layers).
    segmenter_hidden_dims: list[int] = field(default_factory=lambda: [128, 128, 64])
    primitive_hidden_dims: list[int] = field(default_factory=lambda: [128, 128, 64])
    n_phi: int = 32
    segmenter_n_phi: int | None = None
    alpaca_prior_var: float = 1.0
    alpaca_noise_var: float = 0.1
    head_init_std: float = 0.5
    shared_head_covariance: bool = False

    # Architecture: hierarchy (LSTM over a segment -> PCOC embedding).
    lstm_hidden_dim: int = 128
    lstm_n_layers: int = 2
    embedding_dim: int = 16
    pcoc_init_std: float = 1.0
    skill_posterior: str = "exact"
    skill_information_weight: float = 0.0
    skill_effect_weight: float = 0.0
    skill_effects: str = "learnt"
    skill_effect_min_std: float = 0.1
    skill_prior_weight: float = 0.0

    # E-step: MOCA run-length filter.
    hazard: float = 1.0 / 60.0
    learn_hazard: bool = False
    max_run_length: int = 100

    # Segmentation of each window (no gradients).
    segmentation_rule: str = "smoothed"
    # Measured on 12 held-out human kitchen demos (36 boundaries, +-10 steps; values chosen on the training
    # episodes): F1 0.52 / 0.53 / 0.56 after 150 / 300 / 600 training steps, against 0.30 / 0.36 / 0.38 with
    # threshold 0.5 and minimum length 5, which cut each subtask at its reach/grasp/pull phases.
    changepoint_threshold: float = 0.97
    min_segment_length: int = 15
    map_drop_zeta: int = 5
    k_segments: int = 4
    # The effect rule, in normalised object units: a subtask moves its object by 0.5-1.5, sensor noise of the
    # human demos is ~0.006 per step.
    effect_step_change: float = 0.02
    effect_noise_scale: float = 5.0
    effect_min_motion: int = 8
    # 15, not 5: the scripted expert turns a burner knob in two pushes up to 15 steps apart (5: 68 of 219
    # scripted 229-order demos (seed 2) cut into 5-6 segments, 15: 22); on the 72 human demos of MKTL's
    # protocol 5, 10 and 15 cut the same.
    effect_max_pause: int = 15

    # Test time: switching between the skills of the adapted plan.
    head_conditioning: str = "segment"
    plan_demos: str = "first"
    skill_assignment: str = "pcoc"
    adaptation_temperature: float = 1.0
    max_plan_step_length: int = 0
    switching: str = "fixed"
    switch_threshold: float = 0.3
    switch_timeout: float = 1.0
    switch_min_fraction: float = 0.0
    switch_features: str = "robot+objects"
    # Normalised object units (std + normalization_eps): over its segment a kitchen subtask moves its object
    # by 1.0-2.3 (human MKTL demos: microwave 1.0-1.6, kettle y 1.5-1.8, light switch 2.25), while an object
    # at rest drifts by up to ~0.3 there (the kettle's orientation in the human demos).
    effect_tolerance: float = 0.1
    effect_min_change: float = 0.05
    adaptation_tasks: list[str] = field(default_factory=list)
    allow_task_mismatch: bool = False

    # Training preset.
    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0

    def __post_init__(self):
        super().__post_init__()
        positive_ints = {
            "chunk_size": self.chunk_size,
            "n_skills": self.n_skills,
            "n_phi": self.n_phi,
            "lstm_hidden_dim": self.lstm_hidden_dim,
            "lstm_n_layers": self.lstm_n_layers,
            "embedding_dim": self.embedding_dim,
            "min_segment_length": self.min_segment_length,
            "k_segments": self.k_segments,
        }
        if self.segmenter_n_phi is not None:
            positive_ints["segmenter_n_phi"] = self.segmenter_n_phi
        for name, value in positive_ints.items():
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
        if not self.normalization_eps > 0:
            raise ValueError(f"normalization_eps: expected > 0, got {self.normalization_eps}")
        if self.n_obs_steps != 1:
            raise ValueError(
                f"n_obs_steps: MASEIL reads windows of chunk_size steps, expected 1, got {self.n_obs_steps}"
            )
        for name in ("segmenter_features", "primitive_features"):
            if getattr(self, name) not in SEGMENTER_FEATURES:
                raise ValueError(f"{name}: expected one of {SEGMENTER_FEATURES}, got {getattr(self, name)!r}")
        if self.segmentation_rule not in SEGMENTATION_RULES:
            raise ValueError(f"segmentation_rule: expected one of {SEGMENTATION_RULES}, got {self.segmentation_rule!r}")
        if self.n_object_dims is not None and self.n_object_dims < 0:
            raise ValueError(f"n_object_dims: expected >= 0 or None (from the dataset), got {self.n_object_dims}")
        for name in ("segmenter_hidden_dims", "primitive_hidden_dims"):
            dims = getattr(self, name)
            if any(not isinstance(d, int) or d < 1 for d in dims):
                raise ValueError(f"{name}: expected a list of integers >= 1, got {dims!r}")
        if not 0.0 < self.hazard < 1.0:
            raise ValueError(f"hazard: expected a probability in (0, 1), got {self.hazard}")
        if self.max_run_length < 2:
            raise ValueError(f"max_run_length: expected >= 2, got {self.max_run_length}")
        if not 0.0 <= self.changepoint_threshold < 1.0:
            raise ValueError(
                f"changepoint_threshold: expected a probability in [0, 1), got {self.changepoint_threshold}"
            )
        if not 1 <= self.map_drop_zeta < self.max_run_length:
            raise ValueError(
                f"map_drop_zeta: expected 1 <= map_drop_zeta < max_run_length = {self.max_run_length}, got {self.map_drop_zeta}"
            )
        if self.segmentation_rule == "k_segments":
            if self.min_segment_length > self.max_run_length:
                raise ValueError(
                    f"min_segment_length: the k_segments rule needs <= max_run_length = {self.max_run_length}, "
                    f"got {self.min_segment_length}"
                )
            if self.k_segments * self.max_run_length < self.chunk_size:
                raise ValueError(
                    f"k_segments: {self.k_segments} segments of at most max_run_length = {self.max_run_length} "
                    f"steps cannot cover chunk_size = {self.chunk_size}"
                )
        if not isinstance(self.max_plan_step_length, int) or self.max_plan_step_length < 0:
            raise ValueError(
                f"max_plan_step_length: expected an integer >= 0 (0: no split), got {self.max_plan_step_length!r}"
            )
        if self.head_conditioning not in HEAD_CONDITIONING_RULES:
            raise ValueError(
                f"head_conditioning: expected one of {HEAD_CONDITIONING_RULES}, got {self.head_conditioning!r}"
            )
        if not self.adaptation_temperature > 0:
            raise ValueError(f"adaptation_temperature: expected > 0, got {self.adaptation_temperature}")
        if self.skill_assignment not in SKILL_ASSIGNMENTS:
            raise ValueError(f"skill_assignment: expected one of {SKILL_ASSIGNMENTS}, got {self.skill_assignment!r}")
        if self.plan_demos not in PLAN_DEMOS_RULES:
            raise ValueError(f"plan_demos: expected one of {PLAN_DEMOS_RULES}, got {self.plan_demos!r}")
        if self.plan_demos != "first" and self.head_conditioning == "aligned":
            raise ValueError(
                f"plan_demos={self.plan_demos!r} with head_conditioning='aligned': the aligned plan is always the "
                "first demo's (every other demo is warped onto it)"
            )
        if self.switching not in SWITCHING_RULES:
            raise ValueError(f"switching: expected one of {SWITCHING_RULES}, got {self.switching!r}")
        if self.switch_features not in SWITCH_FEATURES:
            raise ValueError(f"switch_features: expected one of {SWITCH_FEATURES}, got {self.switch_features!r}")
        for name in ("switch_threshold", "switch_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if not self.effect_step_change > 0:
            raise ValueError(f"effect_step_change: expected > 0, got {self.effect_step_change}")
        if not self.effect_noise_scale >= 0:
            raise ValueError(f"effect_noise_scale: expected >= 0, got {self.effect_noise_scale}")
        if not isinstance(self.effect_min_motion, int) or self.effect_min_motion < 1:
            raise ValueError(f"effect_min_motion: expected an integer >= 1, got {self.effect_min_motion!r}")
        if not isinstance(self.effect_max_pause, int) or self.effect_max_pause < 0:
            raise ValueError(f"effect_max_pause: expected an integer >= 0, got {self.effect_max_pause!r}")
        self._check_object_state_users()
        if not self.effect_tolerance >= 0:
            raise ValueError(f"effect_tolerance: expected >= 0, got {self.effect_tolerance}")
        if not self.effect_min_change > 0:
            raise ValueError(f"effect_min_change: expected > 0, got {self.effect_min_change}")
        if not 0.0 <= self.switch_min_fraction <= self.switch_timeout:
            raise ValueError(
                f"switch_min_fraction: expected 0 <= switch_min_fraction <= switch_timeout = {self.switch_timeout}, "
                f"got {self.switch_min_fraction}"
            )
        for name in ("alpaca_prior_var", "alpaca_noise_var", "optimizer_lr"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if self.alpaca_noise_var <= 1e-4:
            raise ValueError(f"alpaca_noise_var: expected > 1e-4 (the noise floor), got {self.alpaca_noise_var}")
        for name in ("head_init_std", "pcoc_init_std"):
            if getattr(self, name) <= 0:
                raise ValueError(
                    f"{name}: expected > 0 (it breaks the symmetry between skills), got {getattr(self, name)}"
                )
        if self.skill_posterior not in SKILL_POSTERIORS:
            raise ValueError(f"skill_posterior: expected one of {SKILL_POSTERIORS}, got {self.skill_posterior!r}")
        if not self.skill_information_weight >= 0:
            raise ValueError(f"skill_information_weight: expected >= 0, got {self.skill_information_weight}")
        if not self.skill_effect_weight >= 0:
            raise ValueError(f"skill_effect_weight: expected >= 0, got {self.skill_effect_weight}")
        if self.skill_effects not in SKILL_EFFECTS:
            raise ValueError(f"skill_effects: expected one of {SKILL_EFFECTS}, got {self.skill_effects!r}")
        if self.skill_effects == "clustered" and not self.skill_effect_weight:
            raise ValueError("skill_effects='clustered' needs skill_effect_weight > 0 (else no effect model is read)")
        if self.skill_effects == "clustered" and self.n_skills < 2:
            raise ValueError(
                f"skill_effects='clustered': expected n_skills >= 2 (one moves nothing), got {self.n_skills}"
            )
        if not self.skill_effect_min_std > 0:
            raise ValueError(f"skill_effect_min_std: expected > 0, got {self.skill_effect_min_std}")
        if not self.skill_prior_weight >= 0:
            raise ValueError(f"skill_prior_weight: expected >= 0, got {self.skill_prior_weight}")
        if self.optimizer_weight_decay < 0 or self.optimizer_grad_clip_norm < 0:
            raise ValueError("optimizer_weight_decay, optimizer_grad_clip_norm: expected >= 0")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        return None

    def set_dataset_feature_metadata(self, features: Mapping[str, dict]) -> None:
        """Called by LeRobot's make_policy with the training dataset's features: what `n_object_dims` left to
        the dataset (None) is read off the environment state's entry names, and image features, which MASEIL
        does not read, are dropped from the inputs with a note instead of failing the run."""
        if self.n_object_dims is None and OBS_ENV_STATE in features:
            names = features[OBS_ENV_STATE].get("names")
            if isinstance(names, dict):  # LeRobot's {"axes": [...]} form
                names = next(iter(names.values()), None)
            if isinstance(names, list) and all(isinstance(n, str) for n in names):
                goal = [i for i, n in enumerate(names) if n.startswith(GOAL_PREFIX)]
                self.n_object_dims = goal[0] if goal else len(names)
        images = list(self.image_features)
        if images:
            warnings.warn(
                f"input_features: MASEIL reads state only; the image features {images} are not read",
                stacklevel=2,
            )
            self.input_features = {k: v for k, v in self.input_features.items() if k not in images}

    def validate_features(self) -> None:
        if self.robot_state_feature is None:
            raise ValueError(f"input_features: MASEIL needs {OBS_STATE!r}")
        if self.action_feature is None:
            raise ValueError(f"output_features: MASEIL needs {ACTION!r}")
        if self.image_features:
            raise ValueError(
                f"input_features: MASEIL uses state only, got images {list(self.image_features)} (lerobot-train "
                "drops them from a dataset's features with a note)"
            )
        if self.n_object_dims is None:  # not set and not read off names: all of the environment state
            self.n_object_dims = self.env_state_dim
        if self.n_object_dims > self.env_state_dim:
            raise ValueError(
                f"n_object_dims: {self.n_object_dims} exceeds the size of {OBS_ENV_STATE} ({self.env_state_dim}"
                f"{'' if self.env_state_feature else ': the dataset has none'})"
            )
        if self.switching == "env_progress" and self.n_object_dims == self.env_state_dim:
            raise ValueError(
                f"switching='env_progress' reads the goal part of {OBS_ENV_STATE}, and there is none "
                f"(n_object_dims = {self.n_object_dims} of {self.env_state_dim} entries)"
            )
        self._check_object_state_users()

    def _check_object_state_users(self) -> None:
        """The options that read object state, once n_object_dims is known (given, or read off the dataset)."""
        if self.n_object_dims != 0:
            return
        if self.segmentation_rule == "effect":
            raise ValueError("segmentation_rule='effect' needs object state: n_object_dims > 0")
        if self.skill_effect_weight:
            raise ValueError("skill_effect_weight > 0 needs object state: n_object_dims > 0")

    @property
    def env_state_dim(self) -> int:
        """Size of observation.environment_state; 0 for a dataset without one."""
        return 0 if self.env_state_feature is None else self.env_state_feature.shape[0]

    @property
    def action_dim(self) -> int:
        return self.action_feature.shape[0]

    def features_dim(self, rule: str) -> int:
        """Size of the per-step input a feature rule ("robot", "robot+objects", "all") selects."""
        robot = self.robot_state_feature.shape[0]
        if rule == "robot":
            return robot
        if rule == "robot+objects":
            return robot + self.n_object_dims
        return robot + self.env_state_dim

    @property
    def segmenter_input_dim(self) -> int:
        return self.features_dim(self.segmenter_features)

    @property
    def switch_state_dim(self) -> int:
        """Size of the state the closed-loop switching rule compares: robot state + object state."""
        return self.robot_state_feature.shape[0] + self.n_object_dims

    @property
    def primitive_input_dim(self) -> int:
        return self.features_dim(self.primitive_features) + int(self.primitive_phase)

    @property
    def hierarchy_input_dim(self) -> int:
        return self.robot_state_feature.shape[0] + self.n_object_dims + self.action_dim

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None


__all__ = [
    "HEAD_CONDITIONING_RULES",
    "SWITCH_FEATURES",
    "MAX_ADAPT_DEMOS",
    "MaseilConfig",
    "SEGMENTATION_RULES",
    "SEGMENTER_FEATURES",
    "SWITCHING_RULES",
]

"""MASEIL as a LeRobot policy: a thin face over the pure-torch core in `lerobot_maseil.bayes`.

Training (`forward`) is Algorithm 1 of maths.md on one window per sample:

    E-step   MOCA on (segmenter features, action): loss = -log p(a_t | a_{<t}) per step (masked mean);
             the window is then segmented without gradients (smoother + the configured rule).
    M-step   segments gathered into a padded (S, L, ...) batch; every segment scored under every skill
             head in one `score_heads` call: log pi_a(segment_j | z), (S, N); q(z | h_j) from PCOC on the
             LSTM embedding of the segment (or, with skill_posterior="exact", the exact posterior over skills,
             with PCOC trained to match it); NELBO_j = -sum_z q log pi_a + KL(q || Uniform(N)); optionally
             minus skill_information_weight x I(z; segment) of the batch, against skill collapse.

Test time: `adapt` (policy/adaptation.py) turns 1-10 demos into a `SkillPlan` (policy/plan.py: segments ->
skill ids -> heads conditioned on their segments by conjugate update, r_max = segment length, end state of
each segment), stored as buffers of the policy (saved with the weights, moved by .to()), and `select_action` executes the plan's skills in order,
each for its fixed r_max steps (the paper's open-loop switching) or until the state reaches the end of the
skill's demo segment (closed loop, r_max as time-out), acting with the predictive mean.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from torch import Tensor, nn

from lerobot_maseil.bayes import alpaca, moca, pcoc, segmentation
from lerobot_maseil.dataset_checks import check_dataset_finite
from lerobot_maseil.networks import last_outputs, mlp
from lerobot_maseil.policy import estep, skill_effects
from lerobot_maseil.policy.configuration_maseil import MaseilConfig
from lerobot_maseil.policy.observations import environment_state
from lerobot_maseil.policy.plan import PLAN_FIELDS, PlanBuffers, SkillPlan

ACTION_IS_PAD = f"{ACTION}_is_pad"


@dataclass(frozen=True)
class Segments:
    """Segments of a batch of windows, gathered into a padded batch (S segments, L = longest)."""

    values: Tensor  # the per-step inputs of each segment, zero past its end, (S, L, D)
    mask: Tensor  # True at the real steps of each segment, (S, L)
    lengths: Tensor  # number of steps of each segment, (S,) long
    window: Tensor  # which window each segment comes from, (S,) long
    start: Tensor  # step of the window where each segment starts, (S,) long

    @property
    def last_step(self) -> Tensor:
        """Offset of each segment's last real step, (S,) long (0 for an empty one)."""
        return (self.lengths - 1).clamp(min=0)

    def values_at(self, offset: Tensor) -> Tensor:
        """Each segment's values at its own offset (S,) long, (S, D)."""
        return self.values[torch.arange(self.values.shape[0], device=self.values.device), offset]

    def change(self) -> Tensor:
        """Each segment's values at its last real step minus at its first, (S, D): what the segment did."""
        return self.values_at(self.last_step) - self.values[:, 0]


@dataclass(frozen=True)
class SegmentScores:
    """What the M-step knows of each segment under each skill (Maseil.score_segments)."""

    segments: Segments
    log_lik: Tensor  # log pi_a(segment_j | z) (+ skill_effect_weight x its effect's log-likelihood), (S, N)
    log_q: Tensor  # log q(z | h_j) from PCOC on the segment's LSTM embedding, (S, N)
    prior_fit: Tensor | None  # with skill_prior_weight: log-likelihood under each head's prior alone, (S, N)


def gather_segments(values: Tensor, changepoints: Tensor, mask: Tensor) -> Segments:
    """Cut windows values (B, T, D) at changepoints (B, T) bool into a padded (S, L, D) batch, vectorised.

    A segment starts at step 0 and at every changepoint; only steps with mask (B, T) True (a prefix of each
    window) belong to segments. Segment ids come from a cumulative sum of the starts; each step is scattered
    to (segment id, offset in segment), so gradients flow back to `values`.
    """
    batch, steps = mask.shape
    device = values.device
    t = torch.arange(steps, device=device).expand(batch, steps)
    starts = (changepoints | (t == 0)) & mask  # (B, T): a segment starts here
    local_id = starts.long().cumsum(-1) - 1  # segment index within its window, (B, T)
    n_per_window = starts.sum(-1)  # (B,)
    offset = n_per_window.cumsum(0) - n_per_window  # first global segment id of each window, (B,)
    global_id = offset[:, None] + local_id  # (B, T)
    position, _ = segmentation.segment_positions(changepoints, mask)  # offset of each step in its segment, (B, T)
    n_segments = int(n_per_window.sum())
    longest = int(position[mask].max()) + 1 if n_segments else 0
    seg_ids, positions = global_id[mask], position[mask]
    out = values.new_zeros(n_segments, longest, values.shape[-1])
    out = out.index_put((seg_ids, positions), values[mask])
    seg_mask = torch.zeros(n_segments, longest, dtype=torch.bool, device=device)
    seg_mask[seg_ids, positions] = True
    window = torch.arange(batch, device=device).repeat_interleave(n_per_window)
    return Segments(out, seg_mask, seg_mask.sum(-1), window, t[starts])


def zero_padding(mask: Tensor, *values: Tensor) -> tuple[Tensor, ...]:
    """Each of values (B, T, D) with its padded steps (mask (B, T) False) set to 0 at once, so that nothing they
    hold (not even NaN) reaches a real step."""
    keep = mask[..., None]
    return tuple(torch.where(keep, x, torch.zeros((), dtype=x.dtype, device=x.device)) for x in values)


class Maseil(nn.Module):
    """The networks of MASEIL: E-step MOCA, multi-head ALPaCA primitive, LSTM + PCOC hierarchy."""

    def __init__(self, config: MaseilConfig):
        super().__init__()
        self.config = config
        n_y = config.action_dim
        # E-step: MOCA with an MLP backbone on the segmenter features and an ALPaCA prior on actions.
        n_phi_segmenter = config.n_phi if config.segmenter_n_phi is None else config.segmenter_n_phi
        self.segmenter = moca.Moca(
            mlp(config.segmenter_input_dim, config.segmenter_hidden_dims, n_phi_segmenter),
            alpaca.AlpacaPrior(
                n_phi_segmenter, n_y, prior_var=config.alpaca_prior_var, noise_var=config.alpaca_noise_var
            ),
            config.max_run_length,
            hazard=config.hazard,
            learn_hazard=config.learn_hazard,
        )
        # M-step primitive: one ALPaCA head per skill on a shared backbone of state + environment state.
        self.primitive_backbone = mlp(config.primitive_input_dim, config.primitive_hidden_dims, config.n_phi)
        self.primitive_prior = alpaca.AlpacaPrior(
            config.n_phi,
            n_y,
            n_heads=config.n_skills,
            prior_var=config.alpaca_prior_var,
            noise_var=config.alpaca_noise_var,
            mean_init_std=config.head_init_std,
            shared_cov=config.shared_head_covariance,
        )
        # Hierarchy: LSTM over a segment's (robot state, object state, action) -> PCOC embedding. Its weights come
        # from a random stream of its own (seeded by one draw of the global one), so that its size leaves every
        # later draw as it was (the effect model, the clustering, lerobot-train's batch order): two trainings that
        # differ only in the encoder start from the same heads on the same batches, and under
        # skill_posterior="exact" (no gradient from PCOC to the heads) train the same heads as long as nothing
        # couples them. Under lerobot-train they still drift apart (measured: heads 70-110 % apart after 4,000
        # kitchen steps, 128- against 64-wide LSTM): the clip of the global gradient norm takes the encoder's
        # early gradients in, and the training amplifies any difference (not yet told apart from nondeterminism).
        encoder_seed = int(torch.randint(0, 2**62, ()))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(encoder_seed)
            self.lstm = nn.LSTM(
                config.hierarchy_input_dim, config.lstm_hidden_dim, config.lstm_n_layers, batch_first=True
            )
            self.projection = nn.Linear(config.lstm_hidden_dim, config.embedding_dim)
            self.pcoc = pcoc.PcocPrior(config.n_skills, config.embedding_dim, mean_init_std=config.pcoc_init_std)
        # What each skill does to the objects: one diagonal Gaussian per skill over a segment's object change,
        # only with skill_effect_weight (older checkpoints hold no such weights).
        if config.skill_effect_weight:
            self.effect_model = pcoc.PcocPrior(
                config.n_skills, config.n_object_dims, mean_init_std=config.pcoc_init_std
            )
            # Only the class-conditional densities are read: the skills' prior p(z) is the NELBO's uniform.
            self.effect_model.log_concentration.requires_grad_(False)
            if config.skill_effects == "clustered":  # fitted to the data once (fit_skill_effects), then held
                self.effect_model.requires_grad_(False)
                self.register_buffer("skill_effects_fitted", torch.zeros((), dtype=torch.bool))

    # --- inputs -------------------------------------------------------------------------------------
    def select_features(self, rule: str, state: Tensor, env_state: Tensor) -> Tensor:
        """The per-step input of a feature rule: "robot", "robot+objects" or "all" (objects and goal)."""
        if rule == "robot":
            return state
        if rule == "robot+objects":
            return torch.cat([state, env_state[..., : self.config.n_object_dims]], -1)
        return torch.cat([state, env_state], -1)

    def segmenter_inputs(self, state: Tensor, env_state: Tensor) -> Tensor:
        return self.select_features(self.config.segmenter_features, state, env_state)

    def primitive_features(self, state: Tensor, env_state: Tensor, phase: Tensor | None = None) -> Tensor:
        """phi of the primitive's backbone, (..., n_phi); phase (...) in [0, 1]: how far into its skill each
        step is, read only with `primitive_phase`."""
        x = self.select_features(self.config.primitive_features, state, env_state)
        if self.config.primitive_phase:
            if phase is None or phase.shape != x.shape[:-1]:
                got = None if phase is None else tuple(phase.shape)
                raise ValueError(
                    f"phase: primitive_phase needs one phase per step, shape {tuple(x.shape[:-1])}, got {got}"
                )
            x = torch.cat([x, phase[..., None].to(x.dtype)], -1)
        return self.primitive_backbone(x)

    def hierarchy_inputs(self, state: Tensor, env_state: Tensor, action: Tensor) -> Tensor:
        """What the LSTM reads per step: robot state, object state and action; not the goal, which is constant
        over a demo and would let q(z | h) classify the task instead of what happens in the segment."""
        return torch.cat([state, env_state[..., : self.config.n_object_dims], action], -1)

    # --- E-step (policy/estep.py) -------------------------------------------------------------------
    def segment(self, ll: Tensor, filtered: moca.FilterOutput, mask: Tensor) -> Tensor:
        """Changepoints (B, T) bool of the configured rule from a run-length predictive ll (B, T, R) and its filter."""
        return estep.cut(self.config, ll, filtered, mask, hazard_logit=self.segmenter.hazard_logit)

    # --- M-step -------------------------------------------------------------------------------------
    def gather(
        self, state: Tensor, env_state: Tensor, action: Tensor, changepoints: Tensor, mask: Tensor
    ) -> tuple[Segments, Tensor, Tensor, Segments]:
        """Cut the windows into segments: (segments, primitive features phi (S, L, n_phi), actions (S, L, da),
        the hierarchy's input segments). One gather of the concatenated per-step tensors."""
        phase = None
        if self.config.primitive_phase:  # only then: gather_segments finds the positions again for its own use
            position, length = segmentation.segment_positions(changepoints, mask)  # (B, T) each
            phase = position / length.clamp(min=1)
        phi = self.primitive_features(state, env_state, phase)  # (B, T, n_phi)
        hier_in = self.hierarchy_inputs(state, env_state, action)
        n_phi, n_y = phi.shape[-1], action.shape[-1]
        segments = gather_segments(torch.cat([phi, action, hier_in], -1), changepoints, mask)
        seg_phi = segments.values[..., :n_phi]
        seg_action = segments.values[..., n_phi : n_phi + n_y]
        hier = Segments(
            segments.values[..., n_phi + n_y :], segments.mask, segments.lengths, segments.window, segments.start
        )
        return segments, seg_phi, seg_action, hier

    def embed(self, segments: Segments) -> Tensor:
        """h_j: the last LSTM state of each segment, projected to the PCOC embedding, (S, embedding_dim)."""
        # Padded groups of similar length, not packed: on CPU the packed LSTM's backward zero-fills a full
        # (sum(lengths), 4H) gradient per step (measured, batch 8 x 250 steps, one thread: 0.91 -> 0.70-0.80 s
        # per training step on kitchen windows), and one padded batch runs every segment to the longest.
        return self.projection(last_outputs(self.lstm, segments.values, segments.lengths))

    def map_skills(self, rule: str, segments: Segments, seg_phi: Tensor, seg_action: Tensor, hier: Segments) -> Tensor:
        """Each gathered segment's MAP skill (S,) by the skill_assignment `rule`: "pcoc" (PCOC's class on the
        LSTM embedding) or "exact" (argmax_z p(z | segment) under a uniform p(z), every head in closed form)."""
        if rule == "exact":
            return self.segment_log_likelihood(segments, seg_phi, seg_action, hier).argmax(-1)
        return self.skill_log_posterior(hier).argmax(-1)

    def skill_log_posterior(self, segments: Segments) -> Tensor:
        """log q(z | h_j) for every segment and skill, (S, N), from PCOC's prior statistics."""
        stats = self.pcoc()
        return pcoc.class_log_posterior(stats, self.pcoc.noise_var, self.embed(segments))

    def effect_log_likelihood(self, hier: Segments) -> Tensor:
        """log N(e_j; mu_z, Sigma_z) of each segment's object change e_j = o_end - o_start under every skill's
        effect model, (S, N), from the hierarchy's input segments (robot state, object state, action)."""
        n_robot = self.config.robot_state_feature.shape[0]
        objects = slice(n_robot, n_robot + self.config.n_object_dims)
        change = hier.change()[:, objects]  # (S, n_obj)
        return pcoc.log_likelihood(self.effect_model(), self.effect_model.noise_var, change)

    @torch.no_grad()
    def fit_skill_effects(self, effects: Tensor) -> None:
        """skill_effects="clustered": set each skill's effect model to a k-means cluster of the training segments'
        object changes effects (S, n_object_dims) (skill_effects.dataset_effects), skill 0 the one at zero."""
        means, variances = skill_effects.fit_effect_clusters(
            effects.to(self.effect_model.prior_mean.dtype), self.config.n_skills, self.config.skill_effect_min_std
        )
        model = self.effect_model
        # The prototypes are known: their own variance is its floor, and the noise takes the rest of the spread,
        # so that the predictive variance 1/Lambda + Sigma is the cluster's spread.
        tiny = 1e-12
        model.prior_mean.copy_(means)
        model.log_prior_var.fill_(math.log(tiny))
        model.log_noise_var.copy_((variances - 2 * model.var_floor - tiny).clamp(min=tiny).log())
        self.skill_effects_fitted.fill_(True)

    def score_segments(
        self, state: Tensor, env_state: Tensor, action: Tensor, changepoints: Tensor, mask: Tensor
    ) -> SegmentScores:
        """The M-step's view of windows cut at changepoints (B, T): every segment scored under every head in one
        call, plus skill_effect_weight x the log-likelihood of its object change under each skill's effect model;
        PCOC's q; and with skill_prior_weight each segment under each head's prior alone."""
        segments, seg_phi, seg_action, hier = self.gather(state, env_state, action, changepoints, mask)
        prior = self.primitive_prior()
        log_lik = self.segment_log_likelihood(segments, seg_phi, seg_action, hier, prior)  # (S, N)
        prior_fit = None
        if self.config.skill_prior_weight:
            prior_fit = alpaca.score_heads_prior_predictive(prior, seg_phi, seg_action, segments.mask)
        return SegmentScores(segments, log_lik, self.skill_log_posterior(hier), prior_fit)

    def segment_log_likelihood(
        self, segments: Segments, seg_phi: Tensor, seg_action: Tensor, hier: Segments, prior: alpaca.Prior | None = None
    ) -> Tensor:
        """log pi_a(segment_j | z) of gathered segments (self.gather's output) under every head in closed form,
        plus skill_effect_weight x the log-likelihood of their object change under each skill's effect model,
        (S, N). `prior`: the primitive's, when the caller has it already."""
        seg_stats = alpaca.segment_statistics(seg_phi, seg_action, segments.mask)
        log_lik = alpaca.score_heads(self.primitive_prior() if prior is None else prior, seg_stats)  # (S, N)
        if self.config.skill_effect_weight:
            log_lik = log_lik + self.config.skill_effect_weight * self.effect_log_likelihood(hier)
        return log_lik

    def forward(self, state: Tensor, env_state: Tensor, action: Tensor, mask: Tensor) -> tuple[Tensor, dict]:
        """Loss of a batch of windows: state (B, T, ds), env_state (B, T, de), action (B, T, da), mask (B, T)."""
        if self.config.skill_effects == "clustered" and not bool(self.skill_effects_fitted):
            raise ValueError(
                "skill_effects='clustered': the effect models were never fitted to the training data; build the "
                "policy with the dataset's metadata (MaseilPolicy(config, dataset_meta=...), as lerobot-train does) "
                "or call policy.model.fit_skill_effects(skill_effects.dataset_effects(config, read_columns(root, "
                "[OBS_ENV_STATE]), stats))"
            )
        state, env_state, action = zero_padding(mask, state, env_state, action)
        n_steps = mask.sum().clamp(min=1).to(action.dtype)

        # E-step: MOCA negative log-likelihood, then a hard segmentation without gradients.
        cuts = estep.e_step(self, state, env_state, action, mask)
        e_nll = cuts.filtered.nll.sum() / n_steps
        changepoints = cuts.changepoints

        # M-step: segments gathered once, every segment scored under every head in one call.
        scores = self.score_segments(state, env_state, action, changepoints, mask)
        log_lik, log_q, prior_fit = scores.log_lik, scores.log_q, scores.prior_fit  # (S, N)
        q = log_q.exp()
        n_skills = log_q.shape[-1]
        skill_weights = q  # how much each segment counts for each skill's prior term
        if self.config.skill_posterior == "exact":
            # q* = p(z | segment_j), (S, N), minimises the NELBO over q: the NELBO is then
            # -log sum_z p(z) pi_a(segment_j | z), whose gradient weights each head by its responsibility q*.
            nelbo = -(torch.logsumexp(log_lik, -1) - math.log(n_skills)).sum()
            log_target = torch.log_softmax(log_lik.detach(), -1)
            target = log_target.exp()
            with torch.no_grad():
                reconstruction = -(target * log_lik).sum()
            kl = nelbo.detach() - reconstruction
            # PCOC learns to predict q* from the LSTM embedding (amortised inference; no gradient to the heads).
            classifier_kl = (target * (log_target - log_q)).sum()
            loss = e_nll + (nelbo + classifier_kl) / n_steps
            skill_weights = target
        else:
            reconstruction = -(q * log_lik).sum()
            kl = (q * (log_q + math.log(n_skills))).sum()
            classifier_kl = kl.new_zeros(())
            loss = e_nll + (reconstruction + kl) / n_steps
        # I(z; segment) = H(mean_j q_j) - mean_j H(q_j) over the batch's segments, in [0, log N]: high when the
        # segments use many skills (no collapse) and each segment is sure of its own.
        usage = q.mean(0)  # (N,)
        usage_entropy = -(usage * usage.clamp_min(1e-12).log()).sum()
        information = usage_entropy + (q * log_q).sum(-1).mean()
        if self.config.skill_information_weight:
            loss = loss + self.config.skill_information_weight * (math.log(n_skills) - information)

        prior_nll = None
        if prior_fit is not None:
            prior_nll = -(skill_weights * prior_fit).sum() / n_steps
            loss = loss + self.config.skill_prior_weight * prior_nll

        info = {
            "e_nll": e_nll.item(),
            "reconstruction": (reconstruction / n_steps).item(),
            "kl": (kl / n_steps).item(),
            "classifier_kl": (classifier_kl / n_steps).item(),
            "segments_per_window": log_q.shape[0] / mask.shape[0],
            "skill_usage_entropy": usage_entropy.item(),
            "skill_information": information.item(),
        }
        if prior_nll is not None:
            info["prior_nll"] = prior_nll.item()
        return loss, info


NO_PLAN_MESSAGE = (
    "MaseilPolicy has no skill plan: this checkpoint is trained but not adapted to a task. Adapt it on "
    "1-10 demos of the task first: `lerobot-maseil-adapt --policy.path=<checkpoint> --dataset.root=<demos> "
    "--episodes=0 --output_dir=<adapted>` and evaluate <adapted>, or in Python "
    "lerobot_maseil.policy.adapt(policy, observations, actions)"
)


class MaseilPolicy(PreTrainedPolicy):
    """LeRobot face of MASEIL; `forward` trains on windows, `select_action` runs the adapted `SkillPlan`."""

    config_class = MaseilConfig
    name = "maseil"

    def __init__(self, config: MaseilConfig, dataset_meta=None, **kwargs):
        """`dataset_meta`: the training dataset's LeRobotDatasetMetadata, which lerobot-train's make_policy
        passes: its state, environment state and action columns are checked for NaN / inf once here, before
        training, since a batch would only meet a bad frame when it samples it (hours into a run)."""
        if not isinstance(config, MaseilConfig):
            kind = getattr(config, "type", type(config).__name__)
            raise ValueError(f"config: this is a checkpoint of policy type {kind!r}, not 'maseil' (MaseilPolicy)")
        super().__init__(config)
        config.validate_features()
        columns = None
        if dataset_meta is not None and getattr(dataset_meta, "root", None) is not None:
            keys = [k for k in (OBS_STATE, OBS_ENV_STATE, ACTION) if k in dataset_meta.features]
            columns = check_dataset_finite(dataset_meta.root, keys, "training dataset")
        self.config = config
        self.model = Maseil(config)
        if config.skill_effects == "clustered" and columns is not None:  # the frames the finite check read
            self.model.fit_skill_effects(skill_effects.dataset_effects(config, columns, dataset_meta.stats))
        self.plan_buffers = PlanBuffers(config.n_phi, config.action_dim, config.switch_state_dim)
        self._plan_view: SkillPlan | None = None
        self._skill: Tensor | None = None  # active plan step of each environment, (B,) long
        self._steps: Tensor | None = None  # steps the active skill has run in each environment, (B,) long

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: MaseilConfig | None = None, **kwargs):
        """`PreTrainedPolicy.from_pretrained` (local directory or hub id, cache and HF_HUB_OFFLINE respected),
        with errors that say which file of which checkpoint is missing."""
        from huggingface_hub import try_to_load_from_cache
        from huggingface_hub.errors import EntryNotFoundError, HfHubHTTPError, HFValidationError, OfflineModeIsEnabled

        def cached(repo_id: str, filename: str) -> bool:
            try:
                return isinstance(try_to_load_from_cache(repo_id, filename, cache_dir=kwargs.get("cache_dir")), str)
            except HFValidationError:  # not a valid hub id either
                return False

        from safetensors import SafetensorError

        try:
            return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)
        except SafetensorError as e:
            raise ValueError(
                f"cannot load a MASEIL checkpoint from {str(pretrained_name_or_path)!r}: model.safetensors is "
                f"truncated or corrupt ({e}); copy or download the checkpoint again"
            ) from e
        except json.JSONDecodeError as e:
            raise ValueError(
                f"cannot load a MASEIL checkpoint from {str(pretrained_name_or_path)!r}: config.json is not "
                f"valid JSON ({e}); copy or download the checkpoint again"
            ) from e
        except (FileNotFoundError, EntryNotFoundError, HfHubHTTPError, HFValidationError, OfflineModeIsEnabled) as e:
            where = str(pretrained_name_or_path)
            files = ("config.json", "model.safetensors")
            if Path(where).is_dir():
                missing, hint = [f for f in files if not (Path(where) / f).is_file()], ""
            else:
                missing = [f for f in files if not cached(where, f)]
                hint = " (a hub id, looked up in the Hugging Face cache and, unless HF_HUB_OFFLINE=1, on the hub)"
            reason = f"missing {', '.join(missing)}" if missing else str(e).strip().splitlines()[0]
            raise FileNotFoundError(f"cannot load a MASEIL checkpoint from {where!r}{hint}: {reason}") from e

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self):
        """Restart the plan from its first skill in every environment (called at every environment reset)."""
        self._skill = None
        self._steps = None
        self._last_goal = None  # the "env_progress" rule's goal at the previous step, (B, d_goal)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training loss of a batch of windows; reads only state, environment state, action and action_is_pad."""
        action = batch[ACTION]
        if action.ndim != 3:
            raise ValueError(f"{ACTION}: expected windows (B, T, action_dim), got {tuple(action.shape)}")
        pad = batch.get(ACTION_IS_PAD)
        mask = torch.ones(action.shape[:2], dtype=torch.bool, device=action.device) if pad is None else ~pad.bool()
        return self.model(batch[OBS_STATE], environment_state(batch), action, mask)

    # --- test time ----------------------------------------------------------------------------------
    def set_plan(self, plan: SkillPlan | None) -> None:
        """Store `plan` in the buffers (None: back to the empty plan) and restart execution."""
        if plan is None:
            empty = PlanBuffers(self.config.n_phi, self.config.action_dim, self.config.switch_state_dim)
            plan = SkillPlan(*(getattr(empty, f).to(self.plan_buffers.skills.device) for f in PLAN_FIELDS))
            self._plan_view = None
        else:
            n = len(plan.skills)
            bad = [f for f in PLAN_FIELDS if getattr(plan, f).shape[:1] != (n,)]
            if n == 0 or bad:
                raise ValueError(f"plan: expected K >= 1 steps in every field, got K = {n}, mismatched {bad}")
            self._plan_view = plan
        for name in PLAN_FIELDS:
            self.plan_buffers._buffers[name] = getattr(plan, name)
        self.reset()

    @property
    def plan(self) -> SkillPlan | None:
        """The stored plan (None when not adapted); the same object `set_plan` got, until the buffers move."""
        buffers = self.plan_buffers
        if len(buffers.skills) == 0:
            return None
        view = self._plan_view
        if view is None or any(getattr(view, f) is not getattr(buffers, f) for f in PLAN_FIELDS):
            view = self._plan_view = SkillPlan(*(getattr(buffers, f) for f in PLAN_FIELDS))
        return view

    def _active_skill(self) -> int:
        """Active plan step of the first environment (0 before the first action)."""
        return 0 if self._skill is None else int(self._skill[0])

    def _switch(self, plan: SkillPlan, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(active step (B,), steps run in it (B,)) once the switching rule has looked at the current
        observation; each environment moves on at most one skill per step, the last skill runs on."""
        n_envs = batch[OBS_STATE].shape[0]
        device = plan.skills.device
        if self._skill is None:
            zeros = torch.zeros(n_envs, dtype=torch.long, device=device)
            return zeros, zeros.clone()
        if self._skill.shape[0] != n_envs:
            raise ValueError(f"batch size changed from {self._skill.shape[0]} to {n_envs} without policy.reset()")
        skill, steps = self._skill, self._steps
        r_max = plan.r_max[skill]  # (B,)
        if self.config.switching == "fixed":
            done = steps >= r_max
        elif self.config.switching == "env_progress":  # DIAGNOSTIC: the env's goal names the current subtask
            goal = environment_state(batch)[..., self.config.n_object_dims :]
            done = (goal != self._last_goal).any(-1)
        else:  # closed_loop or effect: the state ends the skill, inside [earliest, timeout) steps
            cfg = self.config
            x = torch.cat([batch[OBS_STATE], environment_state(batch)[..., : cfg.n_object_dims]], -1)
            end = plan.end_state[skill]  # (B, ds + n_obj)
            earliest = torch.ceil(cfg.switch_min_fraction * r_max.to(x.dtype))
            timeout = torch.ceil(cfg.switch_timeout * r_max.to(x.dtype))
            if cfg.switching == "effect":
                effect = plan.effect[skill]  # +1 / -1 at the step's object dimension, (B, ds + n_obj)
                past_end = (effect * (x - end)).sum(-1)  # how far past its end value it is, (B,)
                at_end = past_end >= -cfg.effect_tolerance
            else:
                if cfg.switch_features == "robot":
                    x, end = x[..., : batch[OBS_STATE].shape[-1]], end[..., : batch[OBS_STATE].shape[-1]]
                at_end = (x - end).square().mean(-1).sqrt() < cfg.switch_threshold  # RMS per dimension, (B,)
            done = (at_end & (steps >= earliest)) | (steps >= timeout)
            if cfg.switching == "effect":
                done = torch.where(effect.abs().sum(-1) > 0, done, steps >= r_max)  # no effect: fixed r_max
        done = done & (skill < len(plan.skills) - 1)
        return skill + done.long(), torch.where(done, torch.zeros_like(steps), steps)

    def _predictive(
        self, plan: SkillPlan, batch: dict[str, Tensor], skill: Tensor, steps: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Predictive mean and variance of each environment's active conditioned head, each (B, da), `steps`
        (B,) into it: its phase is steps / r_max as in training (position / segment length), held at 1 past
        r_max (the last skill runs on, closed loop may time out later)."""
        phase = (steps / plan.r_max[skill].clamp(min=1)).clamp(max=1.0)  # (B,)
        phi = self.model.primitive_features(batch[OBS_STATE], environment_state(batch), phase)  # (B, n_phi)
        stats = alpaca.Stats(plan.cov[skill], plan.natural_mean[skill])  # (B, n_phi, ...)
        return alpaca.predictive(stats, plan.noise_var[skill], phi)

    def _require_plan(self) -> SkillPlan:
        plan = self.plan
        if plan is None and self.config.adaptation_tasks:
            raise RuntimeError(
                f"MaseilPolicy has no skill plan, but its config comes from a checkpoint adapted to "
                f"{self.config.adaptation_tasks}: the policy was built without loading that checkpoint's weights. "
                "Load it with MaseilPolicy.from_pretrained(<checkpoint>), or set config.pretrained_path = <checkpoint> "
                "before make_policy (PreTrainedConfig.from_pretrained leaves it None, LeRobot #4647)"
            )
        if plan is None:
            raise RuntimeError(NO_PLAN_MESSAGE)
        return plan

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The active skill's predictive-mean action for the current observation, as a chunk of one: (B, 1, da).
        Does not advance the plan (select_action does)."""
        self.eval()
        plan = self._require_plan()
        skill, steps = self._switch(plan, batch)
        return self._predictive(plan, batch, skill, steps)[0][:, None]

    @torch.no_grad()
    def action_predictive(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The active skill's posterior predictive of the normalised action: mean and variance, each (B, da).
        Does not advance the plan (select_action does); for calibration of the Bayesian heads."""
        self.eval()
        plan = self._require_plan()
        skill, steps = self._switch(plan, batch)
        return self._predictive(plan, batch, skill, steps)

    def _check_task(self, batch: dict) -> None:
        """Refuse (or, with allow_task_mismatch, warn about) an environment whose task, as LeRobot passes it in
        `batch["task"]`, is not one the plan was adapted to."""
        expected, given = self.config.adaptation_tasks, batch.get("task")
        if not expected or given is None:
            return
        other = sorted({t for t in ([given] if isinstance(given, str) else list(given)) if t and t not in expected})
        if not other:
            return
        message = (
            f"the environment's task {other} is not the task this plan was adapted to {expected} (the demos' "
            "dataset task, recorded by lerobot-maseil-adapt): the plan would run another task's skills. Adapt on "
            "demos of this task (--env.task_order must match them), or pass --policy.allow_task_mismatch=true "
            "to run it anyway"
        )
        if not self.config.allow_task_mismatch:
            raise ValueError(message)
        warnings.warn(message, stacklevel=3)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action (B, da) from each environment's active skill, then one step on its clock. Skills switch
        after r_max steps ("fixed") or when the state reaches the skill's demo end state, not before
        switch_min_fraction x r_max steps and at the latest after switch_timeout x r_max ("closed_loop")."""
        self.eval()
        plan = self._require_plan()
        if self._skill is None:  # an episode's first action
            self._check_task(batch)
        skill, steps = self._switch(plan, batch)
        action, _ = self._predictive(plan, batch, skill, steps)
        self._skill, self._steps = skill, steps + 1
        self._last_goal = environment_state(batch)[..., self.config.n_object_dims :].clone()
        return action

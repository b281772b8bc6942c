"""MASEIL as a LeRobot policy: a thin face over the pure-torch core in `lerobot_maseil.bayes`.

Training (`forward`) is Algorithm 1 of maths.md on one window per sample:

    E-step   MOCA on (segmenter features, action): loss = -log p(a_t | a_{<t}) per step (masked mean);
             the window is then segmented without gradients (smoother + the configured rule).
    M-step   segments gathered into a padded (S, L, ...) batch; every segment scored under every skill
             head in one `score_heads` call: log pi_a(segment_j | z), (S, N); q(z | h_j) from PCOC on the
             LSTM embedding of the segment; NELBO_j = -sum_z q log pi_a + KL(q || Uniform(N)).

Test time: `adapt` turns one demo into a `SkillPlan` (segments -> skill ids -> heads conditioned on their
segment by conjugate update, r_max = segment length), and `select_action` executes the plan's skills in
order, each for its fixed r_max steps (the paper's open-loop switching), acting with the predictive mean.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn.utils.rnn import pack_padded_sequence

from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.bayes import alpaca, moca, pcoc, segmentation
from lerobot_maseil.networks import mlp
from lerobot_maseil.policy.configuration_maseil import MaseilConfig

ACTION_IS_PAD = f"{ACTION}_is_pad"


@dataclass(frozen=True)
class Segments:
    """Segments of a batch of windows, gathered into a padded batch (S segments, L = longest)."""

    values: Tensor  # the per-step inputs of each segment, zero past its end, (S, L, D)
    mask: Tensor  # True at the real steps of each segment, (S, L)
    lengths: Tensor  # number of steps of each segment, (S,) long
    window: Tensor  # which window each segment comes from, (S,) long
    start: Tensor  # step of the window where each segment starts, (S,) long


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
    start_step = torch.cummax(torch.where(starts, t, torch.zeros_like(t)), -1).values  # (B, T)
    position = t - start_step  # offset of each step within its segment, (B, T)
    n_segments = int(n_per_window.sum())
    longest = int(position[mask].max()) + 1 if n_segments else 0
    seg_ids, positions = global_id[mask], position[mask]
    out = values.new_zeros(n_segments, longest, values.shape[-1])
    out = out.index_put((seg_ids, positions), values[mask])
    seg_mask = torch.zeros(n_segments, longest, dtype=torch.bool, device=device)
    seg_mask[seg_ids, positions] = True
    window = torch.arange(batch, device=device).repeat_interleave(n_per_window)
    return Segments(out, seg_mask, seg_mask.sum(-1), window, t[starts])


class Maseil(nn.Module):
    """The networks of MASEIL: E-step MOCA, multi-head ALPaCA primitive, LSTM + PCOC hierarchy."""

    def __init__(self, config: MaseilConfig):
        super().__init__()
        self.config = config
        n_y = config.action_dim
        # E-step: MOCA with an MLP backbone on the segmenter features and an ALPaCA prior on actions.
        self.segmenter = moca.Moca(
            mlp(config.segmenter_input_dim, config.segmenter_hidden_dims, config.n_phi),
            alpaca.AlpacaPrior(config.n_phi, n_y, prior_var=config.alpaca_prior_var, noise_var=config.alpaca_noise_var),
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
        )
        # Hierarchy: LSTM over a segment's (robot state, object state, action) -> PCOC embedding.
        self.lstm = nn.LSTM(config.hierarchy_input_dim, config.lstm_hidden_dim, config.lstm_n_layers, batch_first=True)
        self.projection = nn.Linear(config.lstm_hidden_dim, config.embedding_dim)
        self.pcoc = pcoc.PcocPrior(config.n_skills, config.embedding_dim, mean_init_std=config.pcoc_init_std)

    # --- inputs -------------------------------------------------------------------------------------
    def segmenter_inputs(self, state: Tensor, env_state: Tensor) -> Tensor:
        rule = self.config.segmenter_features
        if rule == "robot":
            return state
        if rule == "robot+objects":
            return torch.cat([state, env_state[..., : self.config.n_object_dims]], -1)
        return torch.cat([state, env_state], -1)

    def hierarchy_inputs(self, state: Tensor, env_state: Tensor, action: Tensor) -> Tensor:
        """What the LSTM reads per step: robot state, object state and action; not the goal, which is constant
        over a demo and would let q(z | h) classify the task instead of what happens in the segment."""
        return torch.cat([state, env_state[..., : self.config.n_object_dims], action], -1)

    # --- E-step -------------------------------------------------------------------------------------
    @torch.no_grad()
    def segment(self, ll: Tensor, filtered: moca.FilterOutput, mask: Tensor) -> Tensor:
        """Changepoints (B, T) bool of each window from its run-length predictive ll (B, T, R), no gradients."""
        cfg = self.config
        ll = ll.detach()
        if cfg.segmentation_rule == "map_drop":
            return segmentation.map_drop_changepoints(filtered.log_posterior.detach(), cfg.map_drop_zeta, mask)
        if cfg.segmentation_rule == "k_segments":
            return self._k_segments(ll, mask)
        filtered = moca.FilterOutput(*(x.detach() for x in (filtered.nll, filtered.log_belief, filtered.log_posterior)))
        hazard_logit = self.segmenter.hazard_logit.detach()
        smoothed = moca.run_length_smoother(ll, filtered, hazard_logit, mask)
        return segmentation.smoothed_changepoints(
            smoothed.changepoint_prob, cfg.changepoint_threshold, cfg.min_segment_length, mask
        )

    def _k_segments(self, ll: Tensor, mask: Tensor) -> Tensor:
        """k_segments rule; a window too short for K segments of min_segment_length gets as many as fit."""
        cfg = self.config
        lengths = mask.sum(-1)
        k = torch.clamp(lengths // cfg.min_segment_length, min=1, max=cfg.k_segments)
        changepoints = torch.zeros_like(mask)
        for value in torch.unique(k).tolist():  # at most k_segments groups, not a loop over samples
            rows = torch.nonzero(k == value)[:, 0]
            result = segmentation.k_segment_changepoints(ll[rows], int(value), mask[rows], cfg.min_segment_length)
            changepoints[rows] = result.changepoints
        return changepoints

    # --- M-step -------------------------------------------------------------------------------------
    def gather(
        self, state: Tensor, env_state: Tensor, action: Tensor, changepoints: Tensor, mask: Tensor
    ) -> tuple[Segments, Tensor, Tensor, Segments]:
        """Cut the windows into segments: (segments, primitive features phi (S, L, n_phi), actions (S, L, da),
        the hierarchy's input segments). One gather of the concatenated per-step tensors."""
        phi = self.primitive_backbone(torch.cat([state, env_state], -1))  # (B, T, n_phi)
        hier_in = self.hierarchy_inputs(state, env_state, action)
        n_phi, n_y = phi.shape[-1], action.shape[-1]
        segments = gather_segments(torch.cat([phi, action, hier_in], -1), changepoints, mask)
        seg_phi = segments.values[..., :n_phi]
        seg_action = segments.values[..., n_phi : n_phi + n_y]
        hier = Segments(segments.values[..., n_phi + n_y :], segments.mask, segments.lengths, segments.window, segments.start)
        return segments, seg_phi, seg_action, hier

    def embed(self, segments: Segments) -> Tensor:
        """h_j: the last LSTM state of each segment, projected to the PCOC embedding, (S, embedding_dim)."""
        packed = pack_padded_sequence(segments.values, segments.lengths.cpu(), batch_first=True, enforce_sorted=False)
        _, (hidden, _) = self.lstm(packed)
        return self.projection(hidden[-1])

    def skill_log_posterior(self, segments: Segments) -> Tensor:
        """log q(z | h_j) for every segment and skill, (S, N), from PCOC's prior statistics."""
        stats = self.pcoc()
        return pcoc.class_log_posterior(stats, self.pcoc.noise_var, self.embed(segments))

    def forward(self, state: Tensor, env_state: Tensor, action: Tensor, mask: Tensor) -> tuple[Tensor, dict]:
        """Loss of a batch of windows: state (B, T, ds), env_state (B, T, de), action (B, T, da), mask (B, T)."""
        zero = torch.zeros((), dtype=action.dtype, device=action.device)
        keep = mask[..., None]
        # Padded steps are zeroed at once, so nothing they hold (not even NaN) reaches a real step.
        state, env_state, action = (torch.where(keep, x, zero) for x in (state, env_state, action))
        n_steps = mask.sum().clamp(min=1).to(action.dtype)

        # E-step: MOCA negative log-likelihood, then a hard segmentation without gradients.
        ll = self.segmenter.log_predictive(self.segmenter_inputs(state, env_state), action, mask)
        filtered = moca.run_length_filter(ll, self.segmenter.hazard_logit, mask)
        e_nll = filtered.nll.sum() / n_steps
        changepoints = self.segment(ll, filtered, mask)

        # M-step: segments gathered once, every segment scored under every head in one call.
        segments, seg_phi, seg_action, hier = self.gather(state, env_state, action, changepoints, mask)
        seg_stats = alpaca.segment_statistics(seg_phi, seg_action, segments.mask)
        log_lik = alpaca.score_heads(self.primitive_prior(), seg_stats)  # log pi_a(segment_j | z), (S, N)
        log_q = self.skill_log_posterior(hier)  # log q(z | h_j), (S, N)
        q = log_q.exp()
        n_skills = log_q.shape[-1]
        reconstruction = -(q * log_lik).sum()
        kl = (q * (log_q + math.log(n_skills))).sum()
        loss = e_nll + (reconstruction + kl) / n_steps

        usage = q.mean(0).detach()
        info = {
            "e_nll": e_nll.item(),
            "reconstruction": (reconstruction / n_steps).item(),
            "kl": (kl / n_steps).item(),
            "segments_per_window": log_q.shape[0] / mask.shape[0],
            "skill_usage_entropy": float(-(usage * usage.clamp_min(1e-12).log()).sum()),
        }
        return loss, info


@dataclass(frozen=True)
class SkillPlan:
    """What `adapt` extracts from one demo: the skills to run in order and their conditioned heads."""

    skills: Tensor  # skill id of each demo segment, in order, (K,) long
    cov: Tensor  # P of each conditioned head, (K, n_phi, n_phi)
    natural_mean: Tensor  # Q of each conditioned head, (K, n_phi, n_y)
    noise_var: Tensor  # Sigma_eps of each head's skill, (K, n_y)
    r_max: Tensor  # steps each skill runs for (its demo segment's length), (K,) long


class MaseilPolicy(PreTrainedPolicy):
    """LeRobot face of MASEIL; `forward` trains on windows, `select_action` runs an adapted `SkillPlan`."""

    config_class = MaseilConfig
    name = "maseil"

    def __init__(self, config: MaseilConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = Maseil(config)
        self._plan: SkillPlan | None = None
        self._step = 0

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self):
        """Restart the plan from its first skill (called at every environment reset)."""
        self._step = 0

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training loss of a batch of windows; reads only state, environment state, action and action_is_pad."""
        action = batch[ACTION]
        if action.ndim != 3:
            raise ValueError(f"{ACTION}: expected windows (B, T, action_dim), got {tuple(action.shape)}")
        pad = batch.get(ACTION_IS_PAD)
        mask = torch.ones(action.shape[:2], dtype=torch.bool, device=action.device) if pad is None else ~pad.bool()
        return self.model(batch[OBS_STATE], batch[OBS_ENV_STATE], action, mask)

    # --- test time ----------------------------------------------------------------------------------
    def set_plan(self, plan: SkillPlan | None) -> None:
        self._plan = plan
        self._step = 0

    @property
    def plan(self) -> SkillPlan | None:
        return self._plan

    def _active_skill(self) -> int:
        plan = self._plan
        ends = plan.r_max.cumsum(0)
        return min(int((ends <= self._step).sum()), len(plan.skills) - 1)  # the last skill runs on

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The active skill's predictive-mean action for the current observation, as a chunk of one: (B, 1, da)."""
        self.eval()
        if self._plan is None:
            raise RuntimeError(
                "MaseilPolicy has no skill plan: call lerobot_maseil.policy.adapt(policy, observations, actions) "
                "on a demonstration of the task first, then policy.set_plan(plan)"
            )
        k = self._active_skill()
        plan = self._plan
        x = torch.cat([batch[OBS_STATE], batch[OBS_ENV_STATE]], -1)
        phi = self.model.primitive_backbone(x)
        stats = alpaca.Stats(plan.cov[k], plan.natural_mean[k])
        mean, _ = alpaca.predictive(stats, plan.noise_var[k], phi)
        return mean[:, None]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action (B, da) from the active skill; skills switch after their fixed r_max steps."""
        action = self.predict_action_chunk(batch)[:, 0]
        self._step += 1
        return action


@torch.no_grad()
def adapt(policy: MaseilPolicy, observations: dict[str, Tensor], actions: Tensor) -> SkillPlan:
    """Few-shot adaptation to one demo, in the policy's normalised space (the preprocessor's output).

    observations: {observation.state: (T, ds), observation.environment_state: (T, de)}; actions (T, da).
    Segments the demo with the E-step and the configured rule, classifies each segment by PCOC (MAP skill),
    conditions that skill's head on the segment by the conjugate update Lambda = Lambda0 + Phi^T Phi,
    Q = Q0 + Phi^T A, and sets r_max of each step of the plan to the segment's length.
    """
    model = policy.model
    policy.eval()
    state, env_state = observations[OBS_STATE][None], observations[OBS_ENV_STATE][None]
    action = actions[None]
    mask = torch.ones(action.shape[:2], dtype=torch.bool, device=action.device)
    ll = model.segmenter.log_predictive(model.segmenter_inputs(state, env_state), action, mask)
    filtered = moca.run_length_filter(ll, model.segmenter.hazard_logit, mask)
    changepoints = model.segment(ll, filtered, mask)
    segments, seg_phi, seg_action, hier = model.gather(state, env_state, action, changepoints, mask)
    skills = model.skill_log_posterior(hier).argmax(-1)  # MAP skill of each demo segment, (K,)
    heads = model.primitive_prior().head(skills)  # one prior per segment, (K, ...)
    stats = alpaca.batch_posterior(heads, seg_phi, seg_action, segments.mask)
    plan = SkillPlan(skills, stats.cov, stats.natural_mean, heads.noise_var, segments.lengths)
    policy.set_plan(plan)
    return plan

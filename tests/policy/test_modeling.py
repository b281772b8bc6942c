"""MaseilPolicy: the training loss (Algorithm 1) on synthetic windows, segment gathering, adapt/select_action."""

from __future__ import annotations

import math

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.bayes import alpaca, moca, pcoc
from lerobot_maseil.policy import MaseilConfig, MaseilPolicy, adapt, gather_segments

B, T, DS, DE, DA = 3, 24, 9, 51, 9
LOG_KEYS = {
    "e_nll",
    "reconstruction",
    "kl",
    "classifier_kl",
    "segments_per_window",
    "skill_usage_entropy",
    "skill_information",
}


def make_config(**overrides) -> MaseilConfig:
    kwargs = dict(
        input_features={
            OBS_STATE: PolicyFeature(FeatureType.STATE, (DS,)),
            OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (DE,)),
        },
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (DA,))},
        device="cpu",
        chunk_size=T,
        max_run_length=12,
        n_skills=3,
        n_phi=6,
        segmenter_hidden_dims=[16],
        primitive_hidden_dims=[16],
        lstm_hidden_dim=8,
        lstm_n_layers=2,
        embedding_dim=4,
        min_segment_length=3,
        changepoint_threshold=0.3,
        n_object_dims=21,  # the kitchen's layout: 21 object entries, then the goal
    )
    kwargs.update(overrides)
    return MaseilConfig(**kwargs)


def make_policy(seed: int = 0, **overrides) -> MaseilPolicy:
    torch.manual_seed(seed)
    return MaseilPolicy(make_config(**overrides))


def make_batch(seed: int = 1, pad_from: dict[int, int] | None = None) -> dict[str, torch.Tensor]:
    """Windows whose action law switches at step 8 and 16 (so there is something to segment)."""
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(B, T, DS, generator=g)
    env = torch.randn(B, T, DE, generator=g)
    weights = torch.randn(3, DS, DA, generator=g)
    regime = torch.arange(T) // 8
    action = torch.einsum("btd,tda->bta", state, weights[regime]) + 0.05 * torch.randn(B, T, DA, generator=g)
    is_pad = torch.zeros(B, T, dtype=torch.bool)
    for row, start in (pad_from or {}).items():
        is_pad[row, start:] = True
    return {OBS_STATE: state, OBS_ENV_STATE: env, ACTION: action, "action_is_pad": is_pad}


def test_forward_is_finite_logs_its_parts_and_reaches_every_parameter():
    policy = make_policy(learn_hazard=True)
    loss, info = policy.forward(make_batch(pad_from={1: 15}))
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert set(info) == LOG_KEYS and all(isinstance(v, float) and math.isfinite(v) for v in info.values())
    assert info["segments_per_window"] >= 1 and 0 <= info["skill_usage_entropy"] <= math.log(3) + 1e-6
    loss.backward()
    no_grad = [n for n, p in policy.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not no_grad, f"no gradient reaches {no_grad}"
    for module in (
        "segmenter.backbone",
        "segmenter.prior",
        "segmenter.hazard_logit",
        "primitive_backbone",
        "primitive_prior",
        "lstm",
        "projection",
        "pcoc",
    ):
        assert any(n.startswith(f"model.{module}") for n, _ in policy.named_parameters()), module


def e_step_as_trained(policy: MaseilPolicy, batch: dict) -> tuple[moca.FilterOutput, torch.Tensor]:
    """The E-step of `forward` on a batch: the run-length filter's output and the changepoints (B, T)."""
    model, mask = policy.model, ~batch["action_is_pad"]
    ll = model.segmenter.log_predictive(
        model.segmenter_inputs(batch[OBS_STATE], batch[OBS_ENV_STATE]), batch[ACTION], mask
    )
    filtered = moca.run_length_filter(ll, model.segmenter.hazard_logit, mask)
    return filtered, model.segment(ll, filtered, mask)


def segment_by_segment(policy: MaseilPolicy, batch: dict) -> tuple[torch.Tensor, int, list[tuple[torch.Tensor, ...]]]:
    """The M-step's inputs recomputed with a Python loop over windows and segments: (the E-step NLL per step,
    the number of real steps, (log pi_a(segment | z) (N,), log q(z | h) (N,)) of every segment)."""
    model = policy.model
    mask = ~batch["action_is_pad"]
    filtered, changepoints = e_step_as_trained(policy, batch)
    n_steps = int(mask.sum())
    prior, pcoc_stats = model.primitive_prior(), model.pcoc()
    n_skills = policy.config.n_skills
    scores = []
    for b in range(B):
        length = int(mask[b].sum())
        cuts = [0] + [t for t in range(1, length) if changepoints[b, t]] + [length]
        for s, e in zip(cuts[:-1], cuts[1:]):
            x = torch.cat([batch[OBS_STATE][b, s:e], batch[OBS_ENV_STATE][b, s:e]], -1)
            a = batch[ACTION][b, s:e]
            phi = model.primitive_backbone(x)
            log_lik = torch.stack([alpaca.segment_log_evidence(prior.head(z), phi, a) for z in range(n_skills)])
            if policy.config.skill_effect_weight:  # the object change's density under each skill, as a Normal
                change = batch[OBS_ENV_STATE][b, e - 1, :21] - batch[OBS_ENV_STATE][b, s, :21]
                effect = model.effect_model()
                std = (1.0 / effect.precision + model.effect_model.noise_var).sqrt()
                density = torch.distributions.Normal(effect.mean, std).log_prob(change).sum(-1)  # (N,)
                log_lik = log_lik + policy.config.skill_effect_weight * density
            _, (h, _) = model.lstm(
                torch.cat([batch[OBS_STATE][b, s:e], batch[OBS_ENV_STATE][b, s:e, :21], a], -1)[None]
            )
            log_q = pcoc.class_log_posterior(pcoc_stats, model.pcoc.noise_var, model.projection(h[-1, 0]))
            scores.append((log_lik, log_q))
    return filtered.nll.sum() / n_steps, n_steps, scores


def paper_nelbo(q: torch.Tensor, log_lik: torch.Tensor) -> torch.Tensor:
    """NELBO of one segment for a q on the simplex (N,): -sum_z q log pi_a(segment | z) + KL(q || Uniform(N))."""
    return -(q * log_lik).sum() + (torch.special.xlogy(q, q) + q * math.log(q.shape[-1])).sum()


@pytest.mark.parametrize(
    "information_weight, rule",
    [(0.0, "smoothed"), (0.7, "smoothed"), (0.0, "filtered"), (0.0, "map_drop"), (0.0, "k_segments")],
)
def test_loss_is_e_nll_plus_nelbo_by_exact_enumeration(information_weight, rule):
    """The paper's M-step (skill_posterior="pcoc") recomputed from its definition with a Python loop over
    segments and skills, and the optional w (log N - I(z; segment)) term from the segments' q; under every
    segmentation rule."""
    policy = make_policy(
        skill_posterior="pcoc",
        skill_information_weight=information_weight,
        segmentation_rule=rule,
        k_segments=3,
        map_drop_zeta=3,
    )
    batch = make_batch(pad_from={0: 20})
    loss, info = policy.forward(batch)
    e_nll, n_steps, scores = segment_by_segment(policy, batch)
    nelbo, qs = 0.0, []
    for log_lik, log_q in scores:
        q = log_q.exp()
        nelbo = nelbo + paper_nelbo(q, log_lik)
        qs.append(q)
    n_segments = len(scores)
    usage = torch.stack(qs).detach().mean(0)
    entropy_of_usage = -sum(float(u) * math.log(float(u)) for u in usage)
    mean_entropy = -sum(float((q * q.log()).sum().detach()) for q in qs) / len(qs)
    information = entropy_of_usage - mean_entropy
    assert info["skill_usage_entropy"] == pytest.approx(entropy_of_usage, rel=1e-5)
    assert info["skill_information"] == pytest.approx(information, rel=1e-4, abs=1e-6)
    expected = e_nll + nelbo / n_steps + information_weight * (math.log(3) - information)
    torch.testing.assert_close(loss, expected, rtol=1e-4, atol=1e-4)
    assert info["segments_per_window"] == pytest.approx(n_segments / B)
    assert n_segments > B  # some window was actually cut, so the gathering is exercised
    assert info["e_nll"] == pytest.approx(float(e_nll.detach()), rel=1e-5)


@pytest.mark.parametrize("effect_weight", [0.0, 0.5])
def test_the_exact_skill_posterior_is_the_nelbo_at_its_minimum_and_pcoc_learns_it(effect_weight):
    """skill_posterior="exact": per segment, -log mean_z pi_a(segment | z) (the NELBO at q = p(z | segment)) plus
    KL(p(z | segment) || q(z | h)) for PCOC, against a loop over segments; no q on the simplex gives a lower
    NELBO than the posterior; the heads' gradient does not depend on PCOC, and PCOC's comes from the KL alone.
    With skill_effect_weight, pi_a(segment | z) also holds w_e log N(object change; skill z's effect model)."""
    policy = make_policy(skill_effect_weight=effect_weight)  # the default, with or without the effect term
    assert policy.config.skill_posterior == "exact"
    batch = make_batch(pad_from={0: 20})
    loss, info = policy.forward(batch)
    e_nll, n_steps, scores = segment_by_segment(policy, batch)
    assert len(scores) > B
    expected, classifier_kl = e_nll, 0.0
    dirichlet = torch.distributions.Dirichlet(torch.ones(3))
    for log_lik, log_q in scores:
        posterior = torch.softmax(log_lik, -1)
        nelbo = -torch.logsumexp(log_lik - math.log(3), -1)
        torch.testing.assert_close(paper_nelbo(posterior, log_lik), nelbo, rtol=1e-5, atol=1e-4)
        for q in dirichlet.sample((50,)).to(log_lik.dtype):
            assert float(paper_nelbo(q, log_lik).detach()) >= float(nelbo.detach()) - 1e-4
        kl = (posterior * (torch.log_softmax(log_lik, -1) - log_q)).sum()
        expected = expected + (nelbo + kl) / n_steps
        classifier_kl = classifier_kl + kl / n_steps
    torch.testing.assert_close(loss, expected, rtol=1e-4, atol=1e-4)
    assert info["classifier_kl"] == pytest.approx(float(classifier_kl.detach()), rel=1e-4, abs=1e-6)
    m_step = float((expected - e_nll - classifier_kl).detach())
    assert info["reconstruction"] + info["kl"] == pytest.approx(m_step, rel=1e-4)

    def head_grads(pcoc_shift: float) -> tuple[list[torch.Tensor], torch.Tensor]:
        policy.zero_grad()
        with torch.no_grad():
            policy.model.pcoc.prior_mean += pcoc_shift
        loss, _ = policy.forward(batch)
        loss.backward()
        grads = [p.grad.clone() for p in policy.model.primitive_prior.parameters()]
        return grads, policy.model.pcoc.prior_mean.grad.clone()

    before, pcoc_grad = head_grads(0.0)
    after, _ = head_grads(0.5)
    for g0, g1 in zip(before, after):
        torch.testing.assert_close(g0, g1)
    assert bool(pcoc_grad.abs().sum() > 0)


@pytest.mark.parametrize("posterior", ["exact", "pcoc"])
def test_the_hierarchy_encoders_size_changes_the_heads_training_only_through_pcoc(posterior):
    """The LSTM, projection and PCOC draw their initial weights from a stream of their own: two policies that differ
    only in the encoder start with the same segmenter and heads and leave the global random stream in the same
    state. Under skill_posterior="exact" (no gradient from PCOC to the heads) they then train the same segmenter
    and heads step for step, bit for bit; under "pcoc", where q(z | h) weights the heads, they do not."""
    batches = [make_batch(seed) for seed in (1, 2, 3)]

    def train(**encoder) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        policy = make_policy(skill_posterior=posterior, **encoder)
        after_init = torch.rand(4)  # the global stream right after the policy is built
        optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-2)
        for batch in batches:
            loss, _ = policy.forward(batch)
            loss.backward()
            optimizer.step()
            optimizer.zero_grad()
        rest = {n: p.detach().clone() for n, p in policy.model.named_parameters() if n.split(".")[0] in REST}
        return rest, after_init

    REST = ("segmenter", "primitive_backbone", "primitive_prior")
    narrow, stream_narrow = train(lstm_hidden_dim=8, lstm_n_layers=2)
    wide, stream_wide = train(lstm_hidden_dim=16, lstm_n_layers=1, embedding_dim=5)
    assert torch.equal(stream_narrow, stream_wide)
    assert narrow.keys() == wide.keys() and len(narrow) > 0
    same = {n: torch.equal(narrow[n], wide[n]) for n in narrow}
    if posterior == "exact":
        assert all(same.values()), [n for n, ok in same.items() if not ok]
    else:
        assert not all(same.values())


def test_the_segmenter_has_its_own_feature_size():
    """segmenter_n_phi sizes the E-step's backbone and prior only; None keeps n_phi for both."""
    policy = make_policy(n_phi=6, segmenter_n_phi=4)
    assert policy.model.segmenter.prior.mean.shape == (4, DA)
    assert policy.model.primitive_prior.mean.shape == (3, 6, DA)
    loss, _ = policy.forward(make_batch())
    assert torch.isfinite(loss)
    assert make_policy(n_phi=6).model.segmenter.prior.mean.shape == (6, DA)
    with pytest.raises(ValueError, match="segmenter_n_phi"):
        make_config(segmenter_n_phi=0)


def test_padded_steps_are_masked():
    policy = make_policy()
    batch = make_batch(pad_from={0: 10, 2: 17})
    loss, info = policy.forward(batch)
    garbage = {k: v.clone() for k, v in batch.items()}
    pad = batch["action_is_pad"]
    for key in (OBS_STATE, OBS_ENV_STATE, ACTION):
        noise = 1e3 * torch.randn_like(garbage[key])
        noise[pad.nonzero(as_tuple=True)[0][:1], pad.nonzero(as_tuple=True)[1][:1]] = float("nan")
        garbage[key] = torch.where(pad[..., None], noise, garbage[key])
    loss_g, info_g = policy.forward(garbage)
    torch.testing.assert_close(loss_g, loss)
    assert info_g == pytest.approx(info)
    # a padded window gets exactly the loss it gets alone, cut to its length
    padded_loss, padded_info = policy.forward({k: v[:1] for k, v in garbage.items()})
    alone_loss, alone_info = policy.forward({k: v[:1, :10] for k, v in batch.items()})
    torch.testing.assert_close(padded_loss, alone_loss)
    assert padded_info == pytest.approx(alone_info)


def test_ground_truth_columns_are_never_read():
    policy = make_policy()
    batch = make_batch(pad_from={1: 12})
    g = torch.Generator().manual_seed(5)
    labelled = {
        **batch,
        "subtask_index": torch.randint(0, 7, (B, T), generator=g),
        "subtask_boundary": torch.rand(B, T, generator=g) < 0.1,
    }
    relabelled = {**labelled, "subtask_index": torch.randint(0, 7, (B, T), generator=g)}
    losses = [policy.forward(b)[0] for b in (batch, labelled, relabelled)]
    torch.testing.assert_close(losses[1], losses[0], rtol=0, atol=0)
    torch.testing.assert_close(losses[2], losses[0], rtol=0, atol=0)


def reference_gather(values, changepoints, mask):
    segments = []
    for b in range(values.shape[0]):
        length = int(mask[b].sum())
        cuts = [0] + [t for t in range(1, length) if changepoints[b, t]] + [length]
        segments += [(b, s, values[b, s:e]) for s, e in zip(cuts[:-1], cuts[1:])]
    return segments


@pytest.mark.parametrize("seed", range(5))
def test_gather_segments_matches_a_simple_reference(seed):
    g = torch.Generator().manual_seed(seed)
    batch, steps = 4, 13
    values = torch.randn(batch, steps, 3, generator=g, requires_grad=True)
    lengths = torch.randint(1, steps + 1, (batch,), generator=g)
    mask = torch.arange(steps)[None] < lengths[:, None]
    changepoints = (torch.rand(batch, steps, generator=g) < 0.3) & mask
    out = gather_segments(values, changepoints, mask)
    ref = reference_gather(values, changepoints, mask)
    assert out.values.shape[0] == len(ref) and out.values.shape[1] == max(len(v) for *_, v in ref)
    for j, (b, start, seg) in enumerate(ref):
        n = len(seg)
        assert int(out.lengths[j]) == n and int(out.window[j]) == b and int(out.start[j]) == start
        torch.testing.assert_close(out.values[j, :n], seg)
        assert bool(out.mask[j, :n].all()) and not bool(out.mask[j, n:].any())
        assert bool((out.values[j, n:] == 0).all())
    out.values.sum().backward()  # every real step is in exactly one segment
    torch.testing.assert_close(values.grad, mask[..., None].float().expand_as(values))


@pytest.mark.parametrize("seed", range(3))
def test_segment_embedding_is_the_last_state_of_each_segment_alone(seed):
    """embed runs the LSTM on the padded batch: each segment's embedding must be what the LSTM gives that
    segment run on its own (so padding never leaks in), values and gradients."""
    from lerobot_maseil.policy.modeling_maseil import Segments

    model = make_policy(seed).model
    g = torch.Generator().manual_seed(seed)
    lengths = torch.tensor([7, 1, 12, 3])
    longest = int(lengths.max())
    mask = torch.arange(longest)[None] < lengths[:, None]
    values = (torch.randn(4, longest, model.config.hierarchy_input_dim, generator=g) * mask[..., None]).requires_grad_()
    segments = Segments(values, mask, lengths, torch.zeros(4, dtype=torch.long), torch.zeros(4, dtype=torch.long))
    batched = model.embed(segments)
    alone = torch.cat(
        [model.projection(model.lstm(values[j : j + 1, :n])[1][0][-1]) for j, n in enumerate(lengths.tolist())]
    )
    torch.testing.assert_close(batched, alone)
    grad_batched = torch.autograd.grad(batched.square().sum(), values)[0]
    grad_alone = torch.autograd.grad(alone.square().sum(), values)[0]
    torch.testing.assert_close(grad_batched, grad_alone)


@pytest.mark.parametrize("rule", ["filtered", "map_drop", "k_segments"])
def test_other_segmentation_rules_train(rule):
    policy = make_policy(segmentation_rule=rule, k_segments=3, map_drop_zeta=3)
    loss, info = policy.forward(make_batch(pad_from={0: 5, 1: 14}))  # window 0 too short for 3 segments of 3
    assert torch.isfinite(loss)
    if rule == "k_segments":
        assert info["segments_per_window"] == pytest.approx((1 + 3 + 3) / 3)
    loss.backward()


def _window_changepoints(policy: MaseilPolicy, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    model = policy.model
    mask = torch.ones(B, T, dtype=torch.bool)
    ll = model.segmenter.log_predictive(
        model.segmenter_inputs(batch[OBS_STATE], batch[OBS_ENV_STATE]), batch[ACTION], mask
    )
    return model.segment(ll, moca.run_length_filter(ll, model.segmenter.hazard_logit, mask), mask)


def test_filtered_rule_decides_online():
    """Its changepoints up to t depend on steps up to t + min_segment_length - 1 only (the peak test's lag)."""
    policy = make_policy(segmentation_rule="filtered", changepoint_threshold=0.0)  # every local peak counts
    batch = make_batch()
    future = {**batch, ACTION: batch[ACTION].clone()}
    cut, lag = 14, policy.config.min_segment_length - 1
    future[ACTION][:, cut:] = torch.randn(B, T - cut, DA, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        a, b = _window_changepoints(policy, batch), _window_changepoints(policy, future)
    assert torch.equal(a[:, : cut - lag], b[:, : cut - lag])
    assert bool(a[:, : cut - lag].any())  # not vacuous


def test_select_action_needs_a_plan():
    policy = make_policy()
    obs = {OBS_STATE: torch.randn(2, DS), OBS_ENV_STATE: torch.randn(2, DE)}
    with pytest.raises(RuntimeError, match="adapt"):
        policy.select_action(obs)


@pytest.mark.parametrize("phase, shared_cov", [(False, False), (True, False), (False, True)])
def test_adapt_then_select_action_runs_each_conditioned_skill_for_r_max_steps(phase, shared_cov):
    """With primitive_phase the backbone also reads how far into its skill a step is: offset / segment
    length on the demo, steps run / r_max when acting (held at 1 once the last skill runs past its r_max).
    With shared_head_covariance the heads' one P0 conditions every plan step."""
    policy = make_policy(
        segmentation_rule="k_segments", k_segments=3, primitive_phase=phase, shared_head_covariance=shared_cov
    )
    assert policy.model.primitive_prior.cov_factor.ndim == (2 if shared_cov else 3)
    assert policy.model.primitive_backbone[0].in_features == DS + DE + int(phase)
    demo = make_batch(seed=3)
    observations = {OBS_STATE: demo[OBS_STATE][0], OBS_ENV_STATE: demo[OBS_ENV_STATE][0]}
    plan = adapt(policy, observations, demo[ACTION][0])
    assert len(plan.skills) == 3 and int(plan.r_max.sum()) == T
    assert policy.plan is plan and not policy.training
    ends = plan.r_max.cumsum(0).tolist()
    starts = [0] + ends[:-1]

    def features(x: torch.Tensor, phase_of_step: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return policy.model.primitive_backbone(torch.cat([x, phase_of_step[:, None]], -1) if phase else x)

    # the conditioned heads are the conjugate posteriors of the chosen heads on their demo segments
    x = torch.cat([observations[OBS_STATE], observations[OBS_ENV_STATE]], -1)
    demo_phase = torch.cat([torch.arange(e - s) / (e - s) for s, e in zip(starts, ends)])
    phi = features(x, demo_phase)
    prior = policy.model.primitive_prior()
    for k, (s, e) in enumerate(zip(starts, ends)):
        head = prior.head(int(plan.skills[k]))
        stats = alpaca.batch_posterior(head, phi[s:e], demo[ACTION][0, s:e])
        torch.testing.assert_close(plan.natural_mean[k], stats.natural_mean, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(plan.cov[k], stats.cov, rtol=1e-4, atol=1e-4)
    # executing: step i uses the skill whose r_max window contains i, the last one runs on past the end
    g = torch.Generator().manual_seed(9)
    policy.reset()
    for step in range(T + 3):
        obs = {OBS_STATE: torch.randn(2, DS, generator=g), OBS_ENV_STATE: torch.randn(2, DE, generator=g)}
        k = min(sum(step >= e for e in ends), 2)
        step_phase = torch.full((2,), min((step - starts[k]) / (ends[k] - starts[k]), 1.0))
        phi_obs = features(torch.cat([obs[OBS_STATE], obs[OBS_ENV_STATE]], -1), step_phase)
        expected, expected_var = alpaca.predictive(
            alpaca.Stats(plan.cov[k], plan.natural_mean[k]), plan.noise_var[k], phi_obs
        )
        assert policy.predict_action_chunk(obs).shape == (2, 1, DA)
        mean, var = policy.action_predictive(obs)  # the active head's predictive, without a step on the clock
        torch.testing.assert_close(mean, expected)
        torch.testing.assert_close(var, expected_var)
        torch.testing.assert_close(policy.select_action(obs), expected)
    policy.reset()
    assert policy._active_skill() == 0
    if phase:
        with pytest.raises(ValueError, match="phase: primitive_phase needs one phase per step"):
            policy.model.primitive_features(obs[OBS_STATE], obs[OBS_ENV_STATE])


def test_the_effect_model_learns_and_tells_skills_apart_where_the_heads_cannot():
    """skill_effect_weight: the effect model gets a gradient, and two segments with the same actions but
    different object changes get different skill posteriors only through it."""
    policy = make_policy(skill_effect_weight=1.0)
    loss, _ = policy.forward(make_batch(pad_from={0: 20}))
    loss.backward()
    trained = [p for p in policy.model.effect_model.parameters() if p.requires_grad]
    assert len(trained) == 3 and all(bool(p.grad.abs().sum() > 0) for p in trained)
    with torch.no_grad():
        policy.model.effect_model.prior_mean.zero_()
        policy.model.effect_model.prior_mean[1, 4] = 3.0  # skill 1 moves object dimension 4 by +3
    batch = make_batch()
    state, env, action = batch[OBS_STATE][:1], batch[OBS_ENV_STATE][:1].clone(), batch[ACTION][:1]
    cut = torch.zeros(1, T, dtype=torch.bool)
    cut[0, 12] = True
    env[0, :, :21] = 0.0
    env[0, 12:, 4] = torch.linspace(0.0, 3.0, T - 12)  # the second segment moves dimension 4 by +3
    mask = torch.ones(1, T, dtype=torch.bool)
    with torch.no_grad():
        log_lik = policy.model.score_segments(state, env, action, cut, mask).log_lik
        heads_only = make_policy(skill_effect_weight=0.0).model.score_segments(state, env, action, cut, mask).log_lik
    change = log_lik - heads_only  # w_e log N(e_j; mu_z, Sigma_z), (2, N)
    assert int(change[1].argmax()) == 1 and int(change[0].argmax()) != 1


@pytest.mark.parametrize("posterior", ["exact", "pcoc"])
def test_the_prior_term_adds_each_segments_prior_predictive_weighted_by_its_skills(posterior):
    """skill_prior_weight w_p: the loss gains -w_p sum_j sum_z q_jz sum_t log N(a_t; K0_z^T phi_t, ...) / n_steps,
    q the exact posterior (from the heads' evidence) or PCOC's, recomputed with a loop over segments."""
    weight = 0.3
    batch = make_batch(pad_from={0: 20})
    plain, _ = make_policy(skill_posterior=posterior).forward(batch)
    policy = make_policy(skill_posterior=posterior, skill_prior_weight=weight)
    loss, info = policy.forward(batch)
    e_nll, n_steps, scores = segment_by_segment(policy, batch)
    model, mask = policy.model, ~batch["action_is_pad"]
    changepoints = e_step_as_trained(policy, batch)[1]
    prior, expected, k = model.primitive_prior(), 0.0, 0
    for b in range(B):
        length = int(mask[b].sum())
        cuts = [0] + [t for t in range(1, length) if changepoints[b, t]] + [length]
        for s, e in zip(cuts[:-1], cuts[1:]):
            phi = model.primitive_backbone(torch.cat([batch[OBS_STATE][b, s:e], batch[OBS_ENV_STATE][b, s:e]], -1))
            fit = torch.stack(
                [
                    alpaca.gaussian_log_prob(
                        batch[ACTION][b, s:e],
                        phi @ prior.mean[z],
                        (1 + ((phi @ prior.cov[z]) * phi).sum(-1, keepdim=True)) * prior.noise_var[z],
                    ).sum()
                    for z in range(3)
                ]
            )
            log_lik, log_q = scores[k]
            q = torch.softmax(log_lik, -1) if posterior == "exact" else log_q.exp()
            expected = expected - (q * fit).sum() / n_steps
            k += 1
    assert k == len(scores) > B
    assert info["prior_nll"] == pytest.approx(float(expected.detach()), rel=1e-4)
    torch.testing.assert_close(loss - plain, weight * expected, rtol=1e-3, atol=1e-4)


def test_save_and_reload_gives_the_same_loss(tmp_path):
    policy = make_policy()
    batch = make_batch()
    policy.save_pretrained(tmp_path)
    reloaded = MaseilPolicy.from_pretrained(tmp_path)
    assert reloaded.config.n_skills == 3 and reloaded.config.type == "maseil"
    policy.eval(), reloaded.eval()
    torch.testing.assert_close(reloaded.forward(batch)[0], policy.forward(batch)[0])


@pytest.mark.parametrize("features", ["robot", "robot+objects", "all"])
def test_segmenter_feature_choices_change_what_the_e_step_sees(features):
    policy = make_policy(segmenter_features=features)
    batch = make_batch()
    expected = {"robot": DS, "robot+objects": DS + 21, "all": DS + DE}[features]
    assert policy.model.segmenter.backbone[0].in_features == expected
    loss, _ = policy.forward(batch)
    goal_changed = {**batch, OBS_ENV_STATE: batch[OBS_ENV_STATE].clone()}
    goal_changed[OBS_ENV_STATE][..., 21:] += 1.0  # only the goal part
    e_nll = policy.forward(goal_changed)[1]["e_nll"]
    if features != "all":  # the E-step never sees the goal unless asked to
        assert e_nll == pytest.approx(policy.forward(batch)[1]["e_nll"], rel=1e-6)
    else:
        assert e_nll != pytest.approx(policy.forward(batch)[1]["e_nll"], rel=1e-6)


@pytest.mark.parametrize("features", ["robot+objects", "all"])
def test_primitive_feature_choices_change_what_the_skills_see(features):
    """A goal-blind primitive gives the same loss and the same actions for any goal; one that sees it does not."""
    policy = make_policy(primitive_features=features, segmentation_rule="k_segments", k_segments=2)
    assert policy.model.primitive_backbone[0].in_features == {"robot+objects": DS + 21, "all": DS + DE}[features]
    batch = make_batch()
    goal_changed = {**batch, OBS_ENV_STATE: batch[OBS_ENV_STATE].clone()}
    goal_changed[OBS_ENV_STATE][..., 21:] += 1.0  # only the goal part
    obs = {k: batch[k][0] for k in (OBS_STATE, OBS_ENV_STATE)}
    adapt(policy, obs, batch[ACTION][0])
    step = {k: v[:, 0] for k, v in batch.items() if k.startswith("observation.")}
    step_changed = {k: v[:, 0] for k, v in goal_changed.items() if k.startswith("observation.")}
    actions = [policy.predict_action_chunk(x) for x in (step, step_changed)]
    reconstructions = [policy.forward(x)[1]["reconstruction"] for x in (batch, goal_changed)]
    same = features != "all"
    assert torch.allclose(*actions) == same
    assert (reconstructions[0] == pytest.approx(reconstructions[1], rel=1e-6)) == same


@pytest.mark.parametrize("rule", ["smoothed", "filtered", "map_drop", "k_segments"])
def test_the_one_e_step_is_the_composition_it_replaces(rule, monkeypatch):
    """e_step = segmenter inputs -> run-length predictive -> filter -> rule, written out by hand here, with the
    smoother run once even when both the smoothed rule and the caller want it."""
    from lerobot_maseil.policy import estep

    policy = make_policy(segmentation_rule=rule, k_segments=3)
    model, batch = policy.model, make_batch(pad_from={2: 17})
    mask = ~batch["action_is_pad"]
    ll = model.segmenter.log_predictive(
        model.segmenter_inputs(batch[OBS_STATE], batch[OBS_ENV_STATE]), batch[ACTION], mask
    )
    filtered = moca.run_length_filter(ll, model.segmenter.hazard_logit, mask)
    with torch.no_grad():  # as the E-step runs it (the compiled kernel where available)
        smoothed = moca.run_length_smoother(ll, filtered, model.segmenter.hazard_logit, mask)
    calls = []
    smoother = moca.run_length_smoother
    monkeypatch.setattr(moca, "run_length_smoother", lambda *a, **k: calls.append(1) or smoother(*a, **k))
    result = estep.e_step(model, batch[OBS_STATE], batch[OBS_ENV_STATE], batch[ACTION], mask, smooth=True)
    assert len(calls) == 1
    torch.testing.assert_close(result.ll, ll)
    torch.testing.assert_close(result.filtered.nll, filtered.nll)
    torch.testing.assert_close(result.smoothed.changepoint_prob, smoothed.changepoint_prob)
    assert torch.equal(result.changepoints, model.segment(ll, filtered, mask))
    assert result.ll.requires_grad and not result.changepoints.requires_grad
    plain = estep.e_step(model, batch[OBS_STATE], batch[OBS_ENV_STATE], batch[ACTION], mask)
    assert (plain.smoothed is None) == (rule != "smoothed")  # the smoothed rule computes it anyway
    assert torch.equal(plain.changepoints, result.changepoints)


def test_save_and_reload_keeps_the_effect_model(tmp_path):
    policy = make_policy(skill_effect_weight=0.5)
    batch = make_batch()
    policy.save_pretrained(tmp_path)
    reloaded = MaseilPolicy.from_pretrained(tmp_path)
    assert reloaded.config.skill_effect_weight == 0.5
    policy.eval(), reloaded.eval()
    torch.testing.assert_close(reloaded.model.effect_model.prior_mean, policy.model.effect_model.prior_mean)
    torch.testing.assert_close(reloaded.forward(batch)[0], policy.forward(batch)[0])


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"skill_effect_weight": -1.0}, "skill_effect_weight"),
        ({"skill_effect_weight": 1.0, "n_object_dims": 0}, "skill_effect_weight"),
        ({"skill_prior_weight": -0.5}, "skill_prior_weight"),
        ({"skill_effects": "kmeans"}, "skill_effects: expected one of"),
        ({"skill_effects": "clustered"}, "skill_effects='clustered' needs skill_effect_weight > 0"),
        ({"skill_effects": "clustered", "skill_effect_weight": 1.0, "n_skills": 1}, "n_skills >= 2"),
        ({"skill_effect_min_std": 0.0}, "skill_effect_min_std"),
    ],
)
def test_the_skill_term_weights_are_checked(overrides, field):
    with pytest.raises(ValueError, match=field):
        make_config(**overrides)


def test_clustered_effect_models_are_fitted_once_and_then_held(tmp_path):
    """skill_effects="clustered": training refuses to start unfitted; fit_skill_effects sets skill 0 to "moves
    nothing" and the others to the k-means clusters of the given effects, with their spread (floored) as
    variance; a training step leaves them as they are; a reload keeps them and the fitted flag."""
    policy = make_policy(skill_effect_weight=1.0, skill_effects="clustered", skill_effect_min_std=0.1)
    batch = make_batch()
    with pytest.raises(ValueError, match="never fitted"):
        policy.forward(batch)
    g = torch.Generator().manual_seed(0)
    kinds = torch.zeros(3, 21)
    kinds[1, 4], kinds[2, 7:9] = 2.0, torch.tensor([-1.5, 0.5])  # nothing, object 4 +2, object 7-8
    kind = torch.arange(3).repeat_interleave(10)
    effects = kinds[kind] + 0.3 * torch.randn(30, 21, generator=g) * (kinds[kind] != 0)
    policy.model.fit_skill_effects(effects)
    model = policy.model.effect_model
    predictive_var = 1 / model().precision + model.noise_var  # (N, 21)
    assert torch.equal(model.prior_mean[0], torch.zeros(21))
    for j in (1, 2):
        mine = (model.prior_mean - kinds[j]).norm(dim=-1).argmin()
        members = effects[kind == j]
        torch.testing.assert_close(model.prior_mean[mine], members.mean(0).float())
        spread = members.var(0, unbiased=False).clamp(min=0.01)
        torch.testing.assert_close(predictive_var[mine], spread, atol=1e-6, rtol=1e-4)
    before = [p.clone() for p in model.parameters()]
    loss, _ = policy.forward(batch)
    loss.backward()
    torch.optim.AdamW(p for p in policy.parameters() if p.requires_grad).step()
    assert all(p.grad is None for p in model.parameters())
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))
    policy.save_pretrained(tmp_path)
    reloaded = MaseilPolicy.from_pretrained(tmp_path)
    assert bool(reloaded.model.skill_effects_fitted)
    torch.testing.assert_close(reloaded.model.effect_model.prior_mean, model.prior_mean)
    reloaded.forward(batch)

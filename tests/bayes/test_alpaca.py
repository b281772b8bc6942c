import math

import pytest
import torch

from lerobot_maseil.bayes import alpaca

from .conftest import random_prior


def _data(n_points, n_phi, n_y, seed=1, batch=()):
    g = torch.Generator().manual_seed(seed)
    phi = torch.randn(*batch, n_points, n_phi, generator=g, dtype=torch.float64)
    y = torch.randn(*batch, n_points, n_y, generator=g, dtype=torch.float64)
    return phi, y


def _evidence_as_written_in_maths_md(prior, phi, y):
    """The closed form exactly as maths.md writes it, in raw (unwhitened) natural statistics."""
    n, n_y = y.shape
    precision0 = torch.linalg.inv(prior.cov)
    q0 = precision0 @ prior.mean
    precision_n = precision0 + phi.T @ phi
    q_n = q0 + phi.T @ y
    quad = (
        (y.T @ y).diagonal()
        + (q0.T @ prior.cov @ q0).diagonal()
        - (q_n.T @ torch.linalg.inv(precision_n) @ q_n).diagonal()
    )
    return (
        -n * n_y / 2 * math.log(2 * math.pi)
        - n / 2 * prior.noise_var.log().sum()
        - n_y / 2 * (torch.logdet(precision_n) - torch.logdet(precision0))
        - 0.5 * (quad / prior.noise_var).sum()
    )


def test_sequential_predictive_log_probs_sum_to_closed_form_evidence(prior64):
    phi, y = _data(12, 3, 2)
    stats = alpaca.prior_stats(prior64)
    total = torch.zeros((), dtype=torch.float64)
    for t in range(12):
        total = total + alpaca.log_predictive_prob(stats, prior64.noise_var, phi[t], y[t])
        stats = alpaca.recursive_update(stats, phi[t], y[t])
    evidence = alpaca.segment_log_evidence(prior64, phi, y)
    assert torch.allclose(total, evidence, atol=1e-10, rtol=0)
    assert torch.allclose(evidence, _evidence_as_written_in_maths_md(prior64, phi, y), atol=1e-9, rtol=0)


def test_recursive_updates_equal_batch_posterior(prior64):
    phi, y = _data(9, 3, 2)
    stats = alpaca.prior_stats(prior64)
    for t in range(9):
        stats = alpaca.recursive_update(stats, phi[t], y[t])
    batch = alpaca.batch_posterior(prior64, phi, y)
    assert torch.allclose(stats.cov, batch.cov, atol=1e-12)
    assert torch.allclose(stats.natural_mean, batch.natural_mean, atol=1e-12)
    # K_n = Lambda_n^{-1} Q_n is the regularised least-squares solution pulled towards K0.
    precision0 = torch.linalg.inv(prior64.cov)
    direct = torch.linalg.solve(precision0 + phi.T @ phi, precision0 @ prior64.mean + phi.T @ y)
    assert torch.allclose(batch.mean, direct, atol=1e-10)


def test_batch_posterior_stays_positive_definite_in_float32_on_long_collinear_demos():
    """A 200-step demo of large, nearly collinear features (what a barely trained ReLU backbone gives) made
    the direct form Lambda0^{-1}-then-add-Gram fail its Cholesky in float32; the whitened form must not."""
    prior64 = random_prior(32, 9, seed=3)
    g = torch.Generator().manual_seed(0)
    base = torch.randn(200, 1, generator=g, dtype=torch.float64) * 300.0
    phi64 = base * torch.ones(1, 32, dtype=torch.float64) + 1e-3 * torch.randn(
        200, 32, generator=g, dtype=torch.float64
    )
    y64 = torch.randn(200, 9, generator=g, dtype=torch.float64)
    prior32 = alpaca.Prior(prior64.mean.float(), prior64.cov.float(), prior64.noise_var.float())
    stats32 = alpaca.batch_posterior(prior32, phi64.float(), y64.float())
    # The reference sees the same float32-rounded inputs, so only the computation's precision differs.
    stats64 = alpaca.batch_posterior(
        alpaca.Prior(*(t.double() for t in (prior32.mean, prior32.cov, prior32.noise_var))),
        phi64.float().double(),
        y64.float().double(),
    )
    assert bool(torch.isfinite(stats32.cov).all())
    assert bool((torch.linalg.eigvalsh(stats32.cov.double()) > -1e-6).all())
    torch.testing.assert_close(stats32.cov.double(), stats64.cov, rtol=0, atol=1e-6)


def test_prior_natural_mean_is_precision_times_mean(prior64):
    """Q0 = Lambda0 K0 (maths.md), not the paper's Lambda0^{-1} K0."""
    eta0 = alpaca.prior_stats(prior64)
    assert torch.allclose(eta0.natural_mean, torch.linalg.solve(prior64.cov, prior64.mean), atol=1e-12)
    assert torch.allclose(eta0.mean, prior64.mean, atol=1e-12)


def test_predictive_variance_matches_monte_carlo_sampling(prior64):
    phi, y = _data(5, 3, 2)
    stats = alpaca.batch_posterior(prior64, phi, y)
    query = torch.tensor([0.3, -1.2, 0.8], dtype=torch.float64)
    mean, var = alpaca.predictive(stats, prior64.noise_var, query)
    g = torch.Generator().manual_seed(7)
    n_samples = 200_000
    # K ~ MN(K_n, P_n, Sigma_eps): column k ~ N(K_n[:, k], sigma_k^2 P_n); then y = K^T x + eps.
    chol = torch.linalg.cholesky(stats.cov)
    white = torch.randn(n_samples, 3, 2, generator=g, dtype=torch.float64)
    weights = stats.mean + (chol @ white) * prior64.noise_var.sqrt()
    samples = (query[None, :, None] * weights).sum(1) + prior64.noise_var.sqrt() * torch.randn(
        n_samples, 2, generator=g, dtype=torch.float64
    )
    assert torch.allclose(samples.mean(0), mean, atol=4 * float((var / n_samples).sqrt().max()))
    assert torch.allclose(samples.var(0), var, rtol=0.02)


def test_multi_head_scores_every_segment_under_every_head_in_one_call():
    prior = random_prior(3, 2, heads=4, seed=3)
    phi, y = _data(7, 3, 2, batch=(5,))
    mask = torch.ones(5, 7, dtype=torch.bool)
    mask[1, 4:] = False
    scores = alpaca.score_heads(prior, alpaca.segment_statistics(phi, y, mask))
    assert scores.shape == (5, 4)
    for s in range(5):
        n = int(mask[s].sum())
        for z in range(4):
            expected = alpaca.segment_log_evidence(prior.head(z), phi[s, :n], y[s, :n])
            assert torch.allclose(scores[s, z], expected, atol=1e-10)


@pytest.mark.parametrize("shared", [False, True])
def test_prior_predictive_scores_each_step_under_each_heads_prior_alone(shared):
    """score_heads_prior_predictive against a loop over segments, heads and steps, each step a torch Normal
    N(K0^T phi, (1 + phi^T P0 phi) sigma^2) that sees no other step; padded steps count for nothing."""
    prior = random_prior(3, 2, heads=4, seed=5)
    if shared:
        prior = alpaca.Prior(prior.mean, prior.cov[0], prior.noise_var)
    phi, y = _data(7, 3, 2, batch=(5,))
    mask = torch.ones(5, 7, dtype=torch.bool)
    mask[1, 4:] = False
    scores = alpaca.score_heads_prior_predictive(prior, phi, y, mask)
    assert scores.shape == (5, 4)
    for s in range(5):
        for z in range(4):
            head = prior.head(z)
            expected = 0.0
            for t in range(int(mask[s].sum())):
                var = (1 + phi[s, t] @ head.cov @ phi[s, t]) * head.noise_var
                normal = torch.distributions.Normal(phi[s, t] @ head.mean, var.sqrt())
                expected = expected + normal.log_prob(y[s, t]).sum()
            assert torch.allclose(scores[s, z], expected, atol=1e-10)


def test_heads_sharing_one_covariance_score_as_heads_given_copies_of_it():
    """shared_cov: one P0 (n_phi, n_phi) beside N means; score_heads (one A = I + C^T Phi^T Phi C per segment,
    broadcast against the heads) equals the per-head form on the covariance copied to every head, values and gradients; head(k)
    broadcasts the shared covariance to the heads selected."""
    torch.manual_seed(3)
    module = alpaca.AlpacaPrior(5, 3, 4, mean_init_std=0.5, shared_cov=True).double()
    with torch.no_grad():
        module.cov_factor.add_(0.3 * torch.randn(5, 5, dtype=torch.float64))
    assert module.cov_factor.shape == (5, 5) and module.mean.shape == (4, 5, 3)
    phi, y = torch.randn(6, 20, 5, dtype=torch.float64), torch.randn(6, 20, 3, dtype=torch.float64)
    mask = torch.arange(20) < torch.tensor([3, 20, 7, 12, 1, 16])[:, None]
    seg = alpaca.segment_statistics(phi, y, mask)
    prior = module()
    scores = alpaca.score_heads(prior, seg)
    copies = alpaca.Prior(prior.mean, prior.cov.expand(4, 5, 5), prior.noise_var)
    torch.testing.assert_close(scores, alpaca.score_heads(copies, seg), rtol=0, atol=1e-10)
    shared_grad = torch.autograd.grad(scores.sum(), module.cov_factor, retain_graph=True)[0]
    copied_grad = torch.autograd.grad(alpaca.score_heads(copies, seg).sum(), module.cov_factor)[0]
    torch.testing.assert_close(shared_grad, copied_grad, rtol=1e-9, atol=1e-9)
    assert prior.head(torch.tensor([0, 2, 2])).cov.shape == (3, 5, 5) and prior.head(1).cov.shape == (5, 5)
    torch.testing.assert_close(prior.head(torch.tensor([2])).cov[0], prior.cov)


def test_prior_covariance_is_positive_definite_and_noise_respects_floor():
    module = alpaca.AlpacaPrior(6, 3, 2, noise_var_floor=1e-3).double()
    with torch.no_grad():
        module.cov_factor.zero_()
        module.log_cov_diag.fill_(-40.0)  # diagonal underflows towards 0
        module.log_noise_var.fill_(-80.0)
    prior = module()
    assert bool((torch.linalg.eigvalsh(prior.cov) > 0).all())
    assert bool((prior.noise_var >= 1e-3).all())


def test_gradcheck_through_evidence():
    module = alpaca.AlpacaPrior(2, 2, mean_init_std=0.5).double()
    phi, y = _data(4, 2, 2)
    phi.requires_grad_(True)
    params = (module.mean, module.cov_factor, module.log_cov_diag, module.log_noise_var)

    def evidence(phi_in, *_params):
        return alpaca.segment_log_evidence(module(), phi_in, y)

    assert torch.autograd.gradcheck(evidence, (phi, *params))


@pytest.mark.parametrize("shared", [False, True])
def test_score_heads_gradients_are_autograd_of_the_maths_md_form(shared):
    """score_heads differentiates log|A| and B^T A^{-1} B in closed form (one Cholesky inverse per pair): its
    gradients with respect to the features and every prior parameter equal torch autograd through the raw
    maths.md evidence of each (segment, head) pair, and gradcheck holds on a small case."""
    torch.manual_seed(4)
    module = alpaca.AlpacaPrior(4, 2, 3, mean_init_std=0.5, shared_cov=shared).double()
    with torch.no_grad():
        module.cov_factor.add_(0.3 * torch.randn_like(module.cov_factor))
    phi = torch.randn(5, 9, 4, dtype=torch.float64, requires_grad=True)
    y = torch.randn(5, 9, 2, dtype=torch.float64)
    lengths = [9, 2, 5, 7, 1]
    mask = torch.arange(9) < torch.tensor(lengths)[:, None]
    inputs = (phi, *module.parameters())

    scores = alpaca.score_heads(module(), alpaca.segment_statistics(phi, y, mask))
    weights = torch.randn(scores.shape, dtype=torch.float64)
    got = torch.autograd.grad((weights * scores).sum(), inputs)
    prior = module()
    reference = sum(
        weights[s, z] * _evidence_as_written_in_maths_md(prior.head(z), phi[s, :n], y[s, :n])
        for s, n in enumerate(lengths)
        for z in range(3)
    )
    want = torch.autograd.grad(reference, inputs)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-8, atol=1e-10)

    small_phi = phi[:2, :3].detach().clone().requires_grad_(True)
    small_mask = mask[:2, :3]

    def small(phi_in, *_params):
        return alpaca.score_heads(module(), alpaca.segment_statistics(phi_in, y[:2, :3], small_mask))

    assert torch.autograd.gradcheck(small, (small_phi, *module.parameters()))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda p, phi, y: alpaca.segment_log_evidence(p, phi[..., :2], y), "phi"),
        (lambda p, phi, y: alpaca.segment_log_evidence(p, phi, y[..., :1]), "y"),
        (lambda p, phi, y: alpaca.segment_log_evidence(p, phi, y.float()), "dtype"),
        (lambda p, phi, y: alpaca.segment_log_evidence(p, phi.masked_fill(phi > 1, float("nan")), y), "NaN"),
        (lambda p, phi, y: alpaca.segment_log_evidence(p, phi, y, mask=torch.ones(3)), "mask"),
        (lambda p, phi, y: alpaca.recursive_update(alpaca.prior_stats(p), phi[0, :2], y[0]), "phi"),
    ],
)
def test_bad_inputs_raise_value_errors_that_name_the_argument(prior64, call, message):
    phi, y = _data(6, 3, 2)
    with pytest.raises(ValueError, match=message):
        call(prior64, phi, y)


def test_segment_evidence_of_float32_segments_too_ill_conditioned_for_float32_is_recomputed_in_float64():
    """Large, nearly collinear features under a broad prior: float32 A = I + C^T G C is not positive definite
    after rounding (a resumed kitchen training run stopped there); the evidence must still come out, equal
    to the float64 value of the same inputs, with gradients."""
    prior64 = random_prior(32, 9, seed=3)
    g = torch.Generator().manual_seed(0)
    base = torch.randn(200, 1, generator=g, dtype=torch.float64) * 300.0
    phi = (
        base * torch.ones(1, 32, dtype=torch.float64) + 1e-3 * torch.randn(200, 32, generator=g, dtype=torch.float64)
    ).float()
    y = torch.randn(200, 9, generator=g, dtype=torch.float64).float()
    prior32 = alpaca.Prior(prior64.mean.float().requires_grad_(), prior64.cov.float(), prior64.noise_var.float())
    value = alpaca.segment_log_evidence(prior32, phi, y)
    assert value.dtype == torch.float32 and bool(torch.isfinite(value))
    reference = alpaca.segment_log_evidence(
        alpaca.Prior(prior32.mean.detach().double(), prior32.cov.double(), prior32.noise_var.double()),
        phi.double(),
        y.double(),
    )
    assert torch.allclose(value.double(), reference, rtol=1e-5)
    value.backward()
    assert bool(torch.isfinite(prior32.mean.grad).all())

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_maseil.bayes import pcoc


def _prior(n_classes=3, dim=4, seed=0):
    module = pcoc.PcocPrior(n_classes, dim, generator=torch.Generator().manual_seed(seed)).double()
    with torch.no_grad():
        g = torch.Generator().manual_seed(seed + 1)
        module.log_prior_var.add_(0.5 * torch.randn(module.log_prior_var.shape, generator=g, dtype=torch.float64))
        module.log_noise_var.add_(0.5 * torch.randn(module.log_noise_var.shape, generator=g, dtype=torch.float64))
        module.log_concentration.add_(torch.randn(module.log_concentration.shape, generator=g, dtype=torch.float64))
        return module(), module.noise_var


def _samples(n, dim=4, n_classes=3, seed=2):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, dim, generator=g, dtype=torch.float64), torch.randint(0, n_classes, (n,), generator=g)


def test_natural_parameter_updates_equal_the_direct_conjugate_posterior():
    stats0, noise_var = _prior()
    phi, labels = _samples(20)
    post = pcoc.update(stats0, noise_var, phi, labels)
    prior_var = 1.0 / stats0.precision
    prior_mean = stats0.mean
    for j in range(3):
        x = phi[labels == j]
        n = x.shape[0]
        # Gaussian mean with known diagonal noise, in covariance form.
        var = 1.0 / (1.0 / prior_var[j] + n / noise_var[j])
        mean = var * (prior_mean[j] / prior_var[j] + x.sum(0) / noise_var[j])
        assert torch.allclose(1.0 / post.precision[j], var, atol=1e-12)
        assert torch.allclose(post.mean[j], mean, atol=1e-12)
        assert torch.allclose(post.concentration[j], stats0.concentration[j] + n)


def test_sequential_updates_equal_one_batch_update():
    stats0, noise_var = _prior()
    phi, labels = _samples(12)
    stats = stats0
    for i in range(12):
        stats = pcoc.update(stats, noise_var, phi[i : i + 1], labels[i : i + 1])
    batch = pcoc.update(stats0, noise_var, phi, labels)
    for a, b in zip(
        (stats.precision, stats.natural_mean, stats.concentration),
        (batch.precision, batch.natural_mean, batch.concentration),
    ):
        assert torch.allclose(a, b, atol=1e-12)


def test_soft_updates_with_one_hot_weights_equal_hard_updates():
    stats0, noise_var = _prior()
    phi, labels = _samples(15)
    hard = pcoc.update(stats0, noise_var, phi, labels)
    soft = pcoc.soft_update(stats0, noise_var, phi, torch.nn.functional.one_hot(labels, 3).double())
    for a, b in zip(
        (hard.precision, hard.natural_mean, hard.concentration), (soft.precision, soft.natural_mean, soft.concentration)
    ):
        assert torch.allclose(a, b, atol=1e-12)


def test_log_joint_is_dirichlet_predictive_times_gaussian_predictive():
    stats0, noise_var = _prior()
    stats = pcoc.update(stats0, noise_var, *_samples(10))
    query = torch.tensor([0.5, -0.2, 1.0, 0.0], dtype=torch.float64)
    got = pcoc.log_joint(stats, noise_var, query)
    likelihood = pcoc.log_likelihood(stats, noise_var, query)
    for j in range(3):
        var = 1.0 / stats.precision[j] + noise_var[j]  # Lambda^{-1} + Sigma (not + Sigma^{-1})
        density = torch.distributions.Normal(stats.mean[j], var.sqrt()).log_prob(query).sum()
        prior = math.log(float(stats.concentration[j] / stats.concentration.sum()))
        assert torch.allclose(got[j], density + prior, atol=1e-12)
        assert torch.allclose(likelihood[j], density, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(0, 30), log10_scale=st.floats(-3, 3), seed=st.integers(0, 1000))
def test_class_posterior_is_normalised_and_finite(n, log10_scale, seed):
    stats0, noise_var = _prior(seed=seed)
    phi, labels = _samples(n, seed=seed)
    stats = pcoc.update(stats0, noise_var, phi * 10**log10_scale, labels)
    query = 10**log10_scale * torch.randn(5, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    log_post = pcoc.class_log_posterior(stats, noise_var, query)
    assert log_post.shape == (5, 3)
    assert bool(torch.isfinite(log_post).all())
    assert torch.allclose(log_post.exp().sum(-1), torch.ones(5, dtype=torch.float64), atol=1e-10)


def test_bad_inputs_are_rejected_with_named_errors():
    stats0, noise_var = _prior()
    phi, labels = _samples(4)
    with pytest.raises(ValueError, match="labels"):
        pcoc.update(stats0, noise_var, phi, labels + 3)
    with pytest.raises(ValueError, match="phi"):
        pcoc.update(stats0, noise_var, phi[:, :2], labels)
    with pytest.raises(ValueError, match="weights"):
        pcoc.soft_update(stats0, noise_var, phi, -torch.ones(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="weights"):
        pcoc.soft_update(stats0, noise_var, phi, torch.ones(4, 2, dtype=torch.float64))

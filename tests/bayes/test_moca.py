import math

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from lerobot_maseil.bayes import moca, run_length_predictive

from .brute_force import log_evidence_and_marginals
from .conftest import kernels_context, random_prior

METHODS = ("lattice", "blocked", "banded", "recursive")


def _sequences(batch, steps, n_phi=3, n_y=2, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    phi = scale * torch.randn(batch, steps, n_phi, generator=g, dtype=torch.float64)
    y = torch.randn(batch, steps, n_y, generator=g, dtype=torch.float64)
    return phi, y


def _logit(p):
    return math.log(p / (1 - p))


@pytest.mark.parametrize("max_run_length", [2, 3, 7, 12])
@pytest.mark.parametrize("block_size", [1, 4, 16])
def test_all_three_forms_of_the_run_length_predictive_agree(max_run_length, block_size, kernels):
    prior = random_prior(3, 2, seed=2)
    phi, y = _sequences(2, 11)
    reference = moca.run_length_log_predictive(prior, phi, y, max_run_length, method="recursive")
    for method in ("lattice", "blocked", "banded"):
        got = moca.run_length_log_predictive(prior, phi, y, max_run_length, method=method, block_size=block_size)
        assert torch.allclose(got, reference, atol=1e-10), method


@pytest.mark.parametrize("hazard", [0.05, 0.3, 0.7])
@pytest.mark.parametrize("steps", [1, 4, 8])
def test_filter_nll_is_exact_log_evidence_by_enumeration(hazard, steps, kernels):
    prior = random_prior(3, 2, seed=steps)
    phi, y = _sequences(2, steps, seed=steps)
    ll = moca.run_length_log_predictive(prior, phi, y, max(steps, 2))
    out = moca.run_length_filter(ll, _logit(hazard))
    for b in range(2):
        total, _ = log_evidence_and_marginals(prior, phi[b], y[b], hazard)
        assert torch.allclose(-out.nll[b].sum(), total, atol=1e-9)


def test_truncated_run_lengths_differ_and_enough_run_lengths_are_exact(kernels):
    steps, hazard = 9, 0.1
    prior = random_prior(3, 2, seed=5)
    phi, y = _sequences(1, steps, seed=5)
    total, _ = log_evidence_and_marginals(prior, phi[0], y[0], hazard)
    for runs in (steps, steps + 3):
        out = moca.run_length_filter(moca.run_length_log_predictive(prior, phi, y, runs), _logit(hazard))
        assert torch.allclose(-out.nll.sum(), total, atol=1e-9)
    truncated = moca.run_length_filter(moca.run_length_log_predictive(prior, phi, y, 3), _logit(hazard))
    assert abs(float(-truncated.nll.sum() - total)) > 1e-3


@pytest.mark.parametrize("hazard", [0.1, 0.5])
def test_smoother_gives_exact_changepoint_marginals(hazard, kernels):
    steps = 9
    prior = random_prior(3, 2, seed=11)
    phi, y = _sequences(2, steps, seed=11)
    ll = moca.run_length_log_predictive(prior, phi, y, steps)
    filtered = moca.run_length_filter(ll, _logit(hazard))
    smoothed = moca.run_length_smoother(ll, filtered, _logit(hazard))
    for b in range(2):
        _, marginals = log_evidence_and_marginals(prior, phi[b], y[b], hazard)
        assert torch.allclose(smoothed.changepoint_prob[b], marginals, atol=1e-10)
    # At the last step the smoothed and filtered beliefs coincide.
    assert torch.allclose(smoothed.log_marginal[:, -1].exp(), filtered.log_posterior[:, -1].exp(), atol=1e-12)


@pytest.mark.parametrize("method", METHODS)
def test_padded_batch_gives_each_sequence_its_own_result(method, kernels):
    prior = random_prior(3, 2, seed=4)
    phi, y = _sequences(3, 10, seed=4)
    lengths = [10, 6, 3]
    mask = torch.arange(10)[None, :] < torch.tensor(lengths)[:, None]
    phi_padded = torch.where(mask[..., None], phi, torch.full_like(phi, 1e6))  # garbage in the padding
    ll = moca.run_length_log_predictive(prior, phi_padded, y, 5, method=method, mask=mask)
    out = moca.run_length_filter(ll, -1.0, mask)
    smoothed = moca.run_length_smoother(ll, out, -1.0, mask)
    for b, n in enumerate(lengths):
        ll_b = moca.run_length_log_predictive(prior, phi[b : b + 1, :n], y[b : b + 1, :n], 5, method=method)
        out_b = moca.run_length_filter(ll_b, -1.0)
        sm_b = moca.run_length_smoother(ll_b, out_b, -1.0)
        assert torch.allclose(out.nll[b, :n], out_b.nll[0], atol=1e-10)
        assert bool((out.nll[b, n:] == 0).all())
        assert torch.allclose(smoothed.changepoint_prob[b, :n], sm_b.changepoint_prob[0], atol=1e-10)
        assert bool((smoothed.changepoint_prob[b, n:] == 0).all())


def test_gradcheck_through_predictive_and_filter(kernels):
    from lerobot_maseil.bayes import alpaca

    module = alpaca.AlpacaPrior(2, 1, mean_init_std=0.5).double()
    phi, y = _sequences(2, 5, n_phi=2, n_y=1, seed=8)
    phi.requires_grad_(True)
    logit = torch.tensor(-1.0, dtype=torch.float64, requires_grad=True)
    params = (module.mean, module.cov_factor, module.log_cov_diag, module.log_noise_var)
    for method in METHODS:

        def total_nll(phi_in, hazard_logit, *_params):
            ll = moca.run_length_log_predictive(module(), phi_in, y, 3, method=method, block_size=2)  # noqa: B023
            return moca.run_length_filter(ll, hazard_logit).nll.sum()

        assert torch.autograd.gradcheck(total_nll, (phi, logit, *params)), method


@pytest.mark.parametrize("max_run_length", [2, 4, 9])
def test_lattice_hand_written_backward_matches_finite_differences(max_run_length):
    """The lattice's adjoint recursion against numerical Jacobians of every ll[b, t, r], padding included."""
    from lerobot_maseil.bayes import alpaca

    module = alpaca.AlpacaPrior(3, 2, mean_init_std=0.5).double()
    phi, y = _sequences(2, 7, seed=12)
    phi.requires_grad_(True)
    y.requires_grad_(True)
    mask = torch.tensor([[True] * 7, [True] * 5 + [False] * 2])
    params = (module.mean, module.cov_factor, module.log_cov_diag, module.log_noise_var)

    def ll(phi_in, y_in, *_params):
        return moca.run_length_log_predictive(module(), phi_in, y_in, max_run_length, method="lattice", mask=mask)

    assert torch.autograd.gradcheck(ll, (phi, y, *params))


def test_learnable_hazard_gets_a_gradient_and_fixed_one_does_not():
    from lerobot_maseil.bayes import alpaca

    phi, y = _sequences(2, 6, seed=9)
    learnable = moca.Moca(torch.nn.Identity(), alpaca.AlpacaPrior(3, 2).double(), 4, learn_hazard=True)
    learnable(phi, y).nll.sum().backward()
    assert learnable.hazard_logit.grad is not None and float(learnable.hazard_logit.grad.abs()) > 0
    fixed = moca.Moca(torch.nn.Identity(), alpaca.AlpacaPrior(3, 2).double(), 4)
    assert "hazard_logit" not in dict(fixed.named_parameters())


@settings(max_examples=40, deadline=None)
@given(
    steps=st.integers(1, 12),
    runs=st.integers(2, 8),
    log10_scale=st.floats(-4, 2.5),
    hazard_logit=st.floats(-25, 25),
    log10_prior_var=st.floats(-8, 2),
    method=st.sampled_from(METHODS),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    kernels=st.sampled_from(["compiled", "torch"]),
)
# Found by CI: huge features under a broad prior make float32 covariance downdates indefinite.
@example(
    steps=4,
    runs=2,
    log10_scale=2.5,
    hazard_logit=0.0,
    log10_prior_var=2.0,
    method="blocked",
    dtype=torch.float32,
    kernels="torch",
)
@example(
    steps=12,
    runs=8,
    log10_scale=2.5,
    hazard_logit=0.0,
    log10_prior_var=2.0,
    method="recursive",
    dtype=torch.float32,
    kernels="torch",
)
def test_beliefs_are_normalised_and_finite_for_extreme_but_valid_inputs(
    steps, runs, log10_scale, hazard_logit, log10_prior_var, method, dtype, kernels
):
    from lerobot_maseil.bayes import alpaca

    module = alpaca.AlpacaPrior(3, 2, prior_var=10**log10_prior_var).to(dtype)
    phi, y = _sequences(2, steps, scale=10**log10_scale, seed=steps)
    phi, y = phi.to(dtype), y.to(dtype)
    with torch.no_grad(), kernels_context(kernels):
        ll = moca.run_length_log_predictive(module(), phi, y, runs, method=method)
        out = moca.run_length_filter(ll, hazard_logit)
        smoothed = moca.run_length_smoother(ll, out, hazard_logit)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    for name, tensor in (
        ("nll", out.nll),
        ("belief", out.log_belief),
        ("posterior", out.log_posterior),
        ("smoothed", smoothed.log_marginal),
    ):
        assert bool(torch.isfinite(tensor).all()), name
    for log_p in (out.log_belief, out.log_posterior, smoothed.log_marginal):
        assert torch.allclose(torch.logsumexp(log_p, -1), torch.zeros((), dtype=dtype), atol=tol)
    assert bool(((smoothed.changepoint_prob >= 0) & (smoothed.changepoint_prob <= 1 + tol)).all())


@pytest.mark.parametrize("method", METHODS)
def test_float32_inputs_too_ill_conditioned_for_float32_get_the_float64_answer(method, kernels):
    from lerobot_maseil.bayes import alpaca

    prior = alpaca.AlpacaPrior(3, 2, prior_var=100.0)()
    g = torch.Generator().manual_seed(0)
    phi, y = 10**2.5 * torch.randn(2, 12, 3, generator=g), torch.randn(2, 12, 2, generator=g)
    with torch.no_grad():
        got = moca.run_length_log_predictive(prior, phi, y, 8, method=method)
        prior64 = alpaca.Prior(prior.mean.double(), prior.cov.double(), prior.noise_var.double())
        want = moca.run_length_log_predictive(prior64, phi.double(), y.double(), 8, method=method)
    assert got.dtype == torch.float32
    assert torch.allclose(got.double(), want, rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("scale", [1.0, 3.0, 6.0, 9.0])
def test_float32_lattice_error_stays_within_its_stated_precision(scale, kernels):
    """The lattice, torch form and compiled float32 kernel alike, downdates from F0 = 1 + |psi|^2: float32 error
    ~ eps F0 nats, float64 past its limit."""
    from lerobot_maseil.bayes import alpaca

    prior = alpaca.AlpacaPrior(3, 2)()
    g = torch.Generator().manual_seed(1)
    phi, y = scale * torch.randn(4, 60, 3, generator=g), torch.randn(4, 60, 2, generator=g)
    with torch.no_grad():
        got = moca.run_length_log_predictive(prior, phi, y, 30, method="lattice")
        want = moca.run_length_log_predictive(prior.double(), phi.double(), y.double(), 30, method="recursive")
        prior_var = float((1 + (phi @ prior.cov_cholesky).square().sum(-1)).max())
    error = float((got.double() - want).abs().max())
    if prior_var > run_length_predictive._LATTICE_FLOAT32_MAX_PRIOR_VAR:  # scale 9: past the limit, computed in float64
        assert error < 1e-4
    else:
        assert error < 5e-5 * prior_var


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(phi=torch.zeros(2, 5, 4)), "phi"),
        (dict(y=torch.zeros(2, 4, 2)), "phi, y"),
        (dict(max_run_length=1), "max_run_length"),
        (dict(method="magic"), "method"),
        (dict(mask=torch.tensor([[True, False, True, True, True]] * 2)), "padding must be at the end"),
        (dict(mask=torch.ones(2, 5)), "bool"),
        (dict(y=torch.full((2, 5, 2), float("inf"))), "NaN or inf"),
        (dict(phi=torch.zeros(0, 5, 3), y=torch.zeros(0, 5, 2)), "empty batch"),
    ],
)
def test_bad_inputs_raise_value_errors(kwargs, message):
    args = dict(
        prior=random_prior(3, 2, dtype=torch.float32),
        phi=torch.zeros(2, 5, 3),
        y=torch.zeros(2, 5, 2),
        max_run_length=4,
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        moca.run_length_log_predictive(**args)


def test_filter_rejects_bad_hazard_and_shapes():
    ll = torch.zeros(2, 5, 4)
    with pytest.raises(ValueError, match="hazard_logit"):
        moca.run_length_filter(ll, torch.zeros(3))
    with pytest.raises(ValueError, match="hazard_logit"):
        moca.run_length_filter(ll, float("nan"))
    with pytest.raises(ValueError, match="log_predictive"):
        moca.run_length_filter(torch.zeros(2, 5, 1), 0.0)

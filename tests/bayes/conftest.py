import contextlib

import pytest
import torch

from lerobot_maseil.bayes import _native, alpaca


def kernels_context(kernels: str):
    """MOCA inference through the compiled kernels ("compiled", the default path) or torch alone ("torch")."""
    if kernels == "torch":
        return _native.torch_only()
    if not _native.available():
        pytest.skip("no working C compiler: the compiled MOCA kernels cannot be built here")
    return contextlib.nullcontext()


@pytest.fixture(params=["compiled", "torch"])
def kernels(request):
    """Runs the test once through each inference path (they must give the same numbers)."""
    with kernels_context(request.param):
        yield request.param


def random_prior(n_phi: int, n_y: int, *, heads=None, seed: int = 0, dtype=torch.float64) -> alpaca.Prior:
    """A prior with non-trivial mean, correlated covariance and unequal noise variances."""
    g = torch.Generator().manual_seed(seed)
    module = alpaca.AlpacaPrior(n_phi, n_y, heads, mean_init_std=0.7, generator=g).to(dtype)
    with torch.no_grad():
        module.cov_factor.add_(0.4 * torch.randn(module.cov_factor.shape, generator=g, dtype=dtype))
        module.log_noise_var.add_(0.5 * torch.randn(module.log_noise_var.shape, generator=g, dtype=dtype))
    with torch.no_grad():
        prior = module()
    return alpaca.Prior(prior.mean.detach(), prior.cov.detach(), prior.noise_var.detach())


@pytest.fixture
def prior64():
    return random_prior(3, 2)

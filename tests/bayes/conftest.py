import contextlib

import pytest
import torch

from lerobot_maseil.bayes import _native, alpaca


def require_compiled_kernels() -> None:
    """Skip only where the compiled kernels cannot exist (no compiler, or switched off on purpose); a compiler
    that fails to build them is a broken kernel, and fails the test with the compiler's message."""
    reason = _native.unavailable_reason()
    if reason is None:
        return
    kind, detail = reason
    if kind == "build failed":
        pytest.fail(f"the compiled MOCA kernels do not build with the compiler found here: {detail}")
    pytest.skip(f"compiled MOCA kernels {kind} ({detail}): the torch forms serve")


def kernels_context(kernels: str):
    """MOCA inference through the compiled kernels ("compiled", the default path) or torch alone ("torch")."""
    if kernels == "torch":
        return _native.torch_only()
    require_compiled_kernels()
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

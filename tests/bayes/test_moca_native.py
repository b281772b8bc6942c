"""The compiled MOCA inference kernels against the torch forms they implement (moca.py is the specification)."""

import contextlib
import logging
import os
import sys

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_maseil.bayes import _native, alpaca, moca

from .conftest import random_prior, require_compiled_kernels


@pytest.fixture(autouse=True)
def _compiled_kernels():
    """Every test here compares the compiled kernels with torch: skipped only without a compiler, failed when
    one is found and the kernels do not build (was: any build failure read as "no compiler" and skipped)."""
    require_compiled_kernels()


def test_a_kernel_that_does_not_build_is_reported_as_a_build_failure(tmp_path, monkeypatch):
    broken = tmp_path / "broken.c"
    broken.write_text("int maseil_lattice_log_predictive(void) { return syntax error; }\n")
    monkeypatch.setattr(_native, "_SOURCE", broken)
    monkeypatch.setenv("LEROBOT_MASEIL_CACHE", str(tmp_path / "cache"))
    _native._library.cache_clear()
    try:
        assert not _native.available()
        kind, detail = _native.unavailable_reason()
        assert kind == "build failed" and "broken.c" in detail and "error" in detail
        with pytest.raises(pytest.fail.Exception, match="do not build with the compiler found here"):
            require_compiled_kernels()
        monkeypatch.setenv("LEROBOT_MASEIL_NATIVE", "0")
        _native._library.cache_clear()
        assert _native.unavailable_reason()[0] == "switched off"
        monkeypatch.delenv("LEROBOT_MASEIL_NATIVE")
        monkeypatch.delenv("CC", raising=False)
        monkeypatch.setattr(_native.shutil, "which", lambda name: None)  # a machine without any compiler
        _native._library.cache_clear()
        assert _native.unavailable_reason()[0] == "no compiler"  # the one case that skips
    finally:
        monkeypatch.undo()
        _native._library.cache_clear()
    assert _native.available()  # the real source builds (or loads from the cache) again


def _inference(prior, phi, y, runs, hazard_logit, mask):
    with torch.no_grad():
        ll = moca.run_length_log_predictive(prior, phi, y, runs, mask=mask)
        filtered = moca.run_length_filter(ll, hazard_logit, mask)
        smoothed = moca.run_length_smoother(ll, filtered, hazard_logit, mask)
    return ll, filtered, smoothed


def _outputs(ll, filtered, smoothed):
    return {
        "ll": ll,
        "nll": filtered.nll,
        "log_belief": filtered.log_belief,
        "log_posterior": filtered.log_posterior,
        "log_marginal": smoothed.log_marginal,
        "changepoint_prob": smoothed.changepoint_prob,
    }


@settings(max_examples=40, deadline=None)
@given(
    batch=st.integers(1, 5),
    steps=st.integers(1, 30),
    runs=st.integers(2, 40),
    n_phi=st.integers(1, 6),
    n_y=st.integers(1, 3),
    padded=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_compiled_kernels_give_the_torch_forms_numbers(batch, steps, runs, n_phi, n_y, padded, seed):
    g = torch.Generator().manual_seed(seed)
    prior = random_prior(n_phi, n_y, seed=seed)
    phi = torch.randn(batch, steps, n_phi, generator=g, dtype=torch.float64)
    y = torch.randn(batch, steps, n_y, generator=g, dtype=torch.float64)
    hazard_logit = torch.randn(batch, generator=g, dtype=torch.float64) - 2  # one hazard per sequence
    mask = None
    if padded:
        lengths = torch.randint(1, steps + 1, (batch,), generator=g)
        mask = torch.arange(steps)[None, :] < lengths[:, None]
    compiled = _outputs(*_inference(prior, phi, y, runs, hazard_logit, mask))
    with _native.torch_only():
        reference = _outputs(*_inference(prior, phi, y, runs, hazard_logit, mask))
    for name, want in reference.items():
        assert compiled[name].dtype == want.dtype, name
        assert torch.allclose(compiled[name], want, rtol=1e-10, atol=1e-10), name


def test_float32_kernels_are_as_accurate_as_the_torch_float32_forms():
    """float32 in, float32 out, computed in float32 (the float32 kernels): against float64, no worse than the
    torch forms in float32 (moca.py's specification in that precision) and within the lattice's float32 rule
    (~2e-5 F0 nats per entry); the gradients too."""
    prior = alpaca.AlpacaPrior(4, 2)()
    g = torch.Generator().manual_seed(3)
    phi, y = 3 * torch.randn(3, 80, 4, generator=g), torch.randn(3, 80, 2, generator=g)
    prior_var_max = float((1 + (phi @ prior.cov_cholesky.detach()).square().sum(-1)).max())  # F0, ~150 here

    def outputs_and_gradient(prior, phi, y):
        phi = phi.clone().requires_grad_()
        ll = moca.run_length_log_predictive(prior, phi, y, 40)
        filtered = moca.run_length_filter(ll, -3.0)
        (gradient,) = torch.autograd.grad(filtered.nll.sum(), phi)
        return _outputs(*_inference(prior, phi.detach(), y, 40, -3.0, None)), gradient

    compiled, compiled_grad = outputs_and_gradient(prior, phi, y)
    with _native.torch_only():
        torch32, torch32_grad = outputs_and_gradient(prior, phi, y)
        want, want_grad = outputs_and_gradient(prior.double(), phi.double(), y.double())
    for name in ("ll", "nll", "changepoint_prob"):
        assert compiled[name].dtype == torch.float32, name
        error = (compiled[name].double() - want[name]).abs().max()
        assert error <= 2 * (torch32[name].double() - want[name]).abs().max() + 1e-6, name
    assert (compiled["ll"].double() - want["ll"]).abs().max() <= 2e-5 * prior_var_max
    gradient_error = (compiled_grad.double() - want_grad).norm() / want_grad.norm()
    assert compiled_grad.dtype == torch.float32
    assert gradient_error <= 2 * (torch32_grad.double() - want_grad).norm() / want_grad.norm() + 1e-6


@contextlib.contextmanager
def _torch_threads(n: int):
    threads = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _sequences(batch: int, steps: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """phi (batch, steps, 3) and y (batch, steps, 2), float64, for random_prior(3, 2)."""
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(batch, steps, n, generator=g, dtype=torch.float64) for n in (3, 2))


def test_splitting_the_batch_over_threads_changes_no_bit():
    prior = random_prior(3, 2, seed=9)
    phi, y = _sequences(7, 25, seed=9)
    results = []
    for n in (1, 3):
        with _torch_threads(n):
            results.append(_outputs(*_inference(prior, phi, y, 10, -2.0, None)))
    for name in results[0]:
        assert torch.equal(results[0][name], results[1][name]), name


@settings(max_examples=25, deadline=None)
@given(
    batch=st.integers(1, 4),
    steps=st.integers(1, 15),
    runs=st.integers(2, 8),
    padded=st.booleans(),
    used=st.sets(st.sampled_from(["nll", "log_belief", "log_posterior"]), min_size=1),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**16),
)
def test_compiled_filter_adjoint_gives_torch_autograds_gradients(batch, steps, runs, padded, used, dtype, seed):
    """Any mix of the three outputs in the loss, with weights: d/d ll and d/d the per-sequence hazard logits."""
    g = torch.Generator().manual_seed(seed)
    ll0 = 3 * torch.randn(batch, steps, runs, generator=g, dtype=torch.float64)
    logit0 = torch.randn(batch, generator=g, dtype=torch.float64) - 1
    mask = None
    if padded:
        mask = torch.arange(steps)[None, :] < torch.randint(1, steps + 1, (batch,), generator=g)[:, None]
    weights = {
        "nll": torch.randn(batch, steps, generator=g, dtype=torch.float64),
        "log_belief": torch.randn(batch, steps, runs, generator=g, dtype=torch.float64),
        "log_posterior": torch.randn(batch, steps, runs, generator=g, dtype=torch.float64),
    }

    def gradients():
        ll, logit = ll0.to(dtype).requires_grad_(True), logit0.to(dtype).requires_grad_(True)
        out = moca.run_length_filter(ll, logit, mask)
        loss = sum((getattr(out, name).double() * weights[name]).sum() for name in used)
        if not loss.requires_grad:  # one step: torch's log_belief is the constant b_1
            return [torch.zeros_like(ll), torch.zeros_like(logit)]
        grads = torch.autograd.grad(loss, (ll, logit), allow_unused=True)  # one step: the hazard is unused
        return [torch.zeros_like(x) if g is None else g for g, x in zip(grads, (ll, logit))]

    compiled = gradients()
    with _native.torch_only():
        reference = gradients()
    tol = 1e-10 if dtype == torch.float64 else 1e-3
    for got, want in zip(compiled, reference):
        assert got.dtype == dtype
        assert torch.allclose(got.double(), want.double(), rtol=tol, atol=tol)


@settings(max_examples=30, deadline=None)
@given(
    batch=st.integers(1, 4),
    steps=st.integers(1, 25),
    runs=st.integers(2, 30),
    n_phi=st.integers(1, 5),
    n_y=st.integers(1, 3),
    padded=st.booleans(),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**16),
)
def test_compiled_lattice_adjoint_gives_the_torch_lattices_gradients(
    batch, steps, runs, n_phi, n_y, padded, dtype, seed
):
    """A weighted sum of every ll[b, t, r]: d/d phi, d/d y and d/d every prior parameter (K0, P0's factors,
    the noise variances), compiled adjoint against the torch lattice's hand-written backward."""
    g = torch.Generator().manual_seed(seed)
    module = alpaca.AlpacaPrior(n_phi, n_y, mean_init_std=0.5, generator=g).to(dtype)
    phi = torch.randn(batch, steps, n_phi, generator=g, dtype=torch.float64).to(dtype).requires_grad_(True)
    y = torch.randn(batch, steps, n_y, generator=g, dtype=torch.float64).to(dtype).requires_grad_(True)
    weights = torch.randn(batch, steps, runs, generator=g, dtype=torch.float64)
    mask = None
    if padded:
        mask = torch.arange(steps)[None, :] < torch.randint(1, steps + 1, (batch,), generator=g)[:, None]
    inputs = (phi, y, *module.parameters())

    def gradients():
        ll = moca.run_length_log_predictive(module(), phi, y, runs, method="lattice", mask=mask)
        return torch.autograd.grad((ll.double() * weights).sum(), inputs)

    compiled = gradients()
    with _native.torch_only():
        reference = gradients()
    for got, want in zip(compiled, reference, strict=True):
        assert got.dtype == dtype
        if dtype == torch.float64:
            assert torch.allclose(got, want, rtol=1e-10, atol=1e-10)
        else:  # float32 torch lattice against float64 inside the kernel: float32's own error, relative to scale
            assert torch.allclose(got.double(), want.double(), rtol=1e-3, atol=1e-3 * float(want.abs().max() + 1))


def test_training_gradients_combine_the_compiled_lattice_and_filter():
    module = alpaca.AlpacaPrior(3, 2).double()
    phi = torch.randn(2, 12, 3, dtype=torch.float64, requires_grad=True)
    y = torch.randn(2, 12, 2, dtype=torch.float64)

    def grad_of_total_nll():
        ll = moca.run_length_log_predictive(module(), phi, y, 6)
        return torch.autograd.grad(moca.run_length_filter(ll, -2.0).nll.sum(), phi)[0]

    compiled = grad_of_total_nll()
    with _native.torch_only():
        reference = grad_of_total_nll()
    assert bool(compiled.abs().sum() > 0)
    assert torch.allclose(compiled, reference, atol=1e-10)


def test_loading_the_kernels_leaves_subnormal_floats_alone():
    # A library linked with -ffast-math would turn on flush-to-zero for the whole process when loaded.
    assert _native.available()
    assert sys.float_info.min / 4 != 0.0
    tiny = torch.tensor(sys.float_info.min, dtype=torch.float64) / 4
    assert float(tiny) != 0.0


@pytest.fixture
def fresh_build(tmp_path, monkeypatch):
    """An empty kernel cache, and a library handle that is rebuilt on first use (restored afterwards)."""
    monkeypatch.setenv("LEROBOT_MASEIL_CACHE", str(tmp_path / "cache"))
    _native._library.cache_clear()
    yield tmp_path / "cache"
    _native._library.cache_clear()


def test_without_a_compiler_inference_runs_in_torch_with_a_warning(fresh_build, monkeypatch, caplog):
    monkeypatch.setenv("CC", str(fresh_build / "no-such-compiler"))
    prior = random_prior(3, 2, seed=1)
    phi, y = torch.randn(2, 15, 3, dtype=torch.float64), torch.randn(2, 15, 2, dtype=torch.float64)
    with caplog.at_level(logging.WARNING, logger=_native.__name__):
        assert not _native.available()
        got = _outputs(*_inference(prior, phi, y, 8, -2.0, None))
    assert "inference runs in torch" in caplog.text
    with _native.torch_only():
        want = _outputs(*_inference(prior, phi, y, 8, -2.0, None))
    for name in want:
        assert torch.equal(got[name], want[name]), name


def test_a_toolchain_without_openmp_builds_serial_kernels_split_over_python_threads(fresh_build, monkeypatch):
    prior = random_prior(3, 2, seed=4)
    phi, y = _sequences(5, 20, seed=4)
    with _torch_threads(2):
        assert _native._loaded().maseil_openmp() == 1  # gcc here: the kernels split the batch themselves
        want = _outputs(*_inference(prior, phi, y, 8, -2.0, None))
        monkeypatch.setattr(_native, "_OPENMP_FLAGS", ("-fno-such-openmp-flag",))  # the OpenMP build fails
        _native._library.cache_clear()
        assert _native._loaded().maseil_openmp() == 0
        got = _outputs(*_inference(prior, phi, y, 8, -2.0, None))
    for name in want:
        assert torch.equal(got[name], want[name]), name


def test_switched_off_by_environment(fresh_build, monkeypatch):
    monkeypatch.setenv("LEROBOT_MASEIL_NATIVE", "0")
    assert not _native.available()


def test_build_leaves_only_the_library_and_a_corrupt_one_is_rebuilt(fresh_build):
    path = _native._build(_native._compiler())
    assert sorted(fresh_build.iterdir()) == [path]  # no temporary or object file left behind
    # A broken file under the library's name (a new file: the loaded one must not be truncated under a mapping).
    broken = fresh_build / "broken"
    broken.write_bytes(b"truncated")
    os.replace(broken, path)
    assert _native.available()
    assert path.stat().st_size > 1000


def _kernels_only(queue):
    # The kernels alone: torch's own LAPACK calls (the prior's Cholesky) can hang in a forked child by themselves.
    psi, residual = torch.ones(4, 10, 3, dtype=torch.float64), torch.ones(4, 10, 2, dtype=torch.float64)
    ll = _native.lattice_log_predictive(psi, residual, 5, 5)
    hazard = torch.full((4, 1), -2.0, dtype=torch.float64)
    nll, _, _ = _native.run_length_filter(ll, hazard, hazard, None, -1e30, 80.0)
    queue.put(float(nll.sum()))


@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded")
def test_a_forked_child_runs_the_kernels_after_the_parent_did():
    import multiprocessing

    context = multiprocessing.get_context("fork")
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # two chunks per call: the thread pool is used
    try:
        _kernels_only(parent := context.Queue())  # the parent's pool exists now, with its threads
        child_queue = context.Queue()
        child = context.Process(target=_kernels_only, args=(child_queue,), daemon=True)
        child.start()
        child.join(timeout=60)
        hung = child.is_alive()
        if hung:
            child.kill()
        assert not hung, "the forked child hung in the kernels' thread pool"
        assert child.exitcode == 0
        assert child_queue.get(timeout=5) == parent.get(timeout=5)
    finally:
        torch.set_num_threads(threads)

"""MOCA's compiled kernels (`_moca_native.c`): built on first use with the system C compiler, loaded by ctypes.

The lattice run-length predictive and the run-length filter always run compiled on CPU, each with a
compiled adjoint for training; the smoother (no gradient) too. Where no compiler works, or LEROBOT_MASEIL_NATIVE=0, `available()` is False
and the torch forms run instead, with the same result (tests hold the two to 1e-10 in float64).
The lattice and the filter run in their input's precision (float32 or float64; other dtypes in float64), as
the torch forms do; the smoother in float64.

The shared object goes to a per-user cache (LEROBOT_MASEIL_CACHE, else $XDG_CACHE_HOME/lerobot_maseil, else
~/.cache/lerobot_maseil), named by a hash of the source, the flags and the machine, written to a temporary
name and renamed, so concurrent first uses (pytest workers, accelerate processes) never load half a file.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch
from torch import Tensor

_SOURCE = Path(__file__).with_name("_moca_native.c")
# -march=native: the per-interval loops are short (n_phi + n_y numbers); wide vector units matter. The
# cache key carries the CPU's model and flags, so a cache shared between machines never serves another's.
# -ffast-math lets exp and log vectorise. It is given to the compile step only: linking with it adds
# crtfastmath.o, whose constructor turns on flush-to-zero for the whole process (torch included).
_COMPILE_FLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-ffast-math", "-fPIC", "-c")
_LINK_FLAGS = ("-shared", "-lm")
# -fopenmp: each kernel splits its batch over the caller's OpenMP team, which in a torch process is torch's
# own (libgomp.so.1, already loaded, is the runtime the library binds to). Python threads would compete with
# that team: after each torch op its idle workers spin for milliseconds (GOMP_SPINCOUNT; pause is slow on
# AMD), holding the cores the kernels' threads need (measured, 2 cores: the lattice over 8 sequences took
# 12.4 ms on 2 Python threads, as on 1; 7.7 ms with the spin off). Without OpenMP support the library is
# built without it, and _over_batch splits the batch over Python threads instead.
_OPENMP_FLAGS = ("-fopenmp",)
# The same source again, as the float32 kernels (names suffixed _f32), linked into the same library.
_FLOAT32_FLAGS = ("-DMASEIL_FLOAT32", "-fsingle-precision-constant")
# The precisions the lattice and the filter are built in, and their kernels' name suffixes.
_SUFFIX = {torch.float64: "", torch.float32: "_f32"}
_DISABLE_ENV = "LEROBOT_MASEIL_NATIVE"
logger = logging.getLogger(__name__)


def _cache_dir() -> Path:
    if explicit := os.environ.get("LEROBOT_MASEIL_CACHE"):
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lerobot_maseil"


def _cpu_signature() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    return "\n".join(sorted({line for line in lines if line.startswith(("model name", "flags", "Features"))}))


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def _build(compiler: str, openmp: bool = True) -> Path:
    source = _SOURCE.read_bytes()
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=True).stdout
    extra = _OPENMP_FLAGS if openmp else ()
    compile_flags, link_flags = _COMPILE_FLAGS + extra, _LINK_FLAGS + extra
    parts = [
        source.decode(),
        " ".join(compile_flags + _FLOAT32_FLAGS + link_flags),
        version,
        platform.machine(),
        _cpu_signature(),
    ]
    key = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]
    target = _cache_dir() / f"moca-native-{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, partial = tempfile.mkstemp(prefix=target.name + ".", suffix=".tmp", dir=target.parent)
    os.close(fd)
    obj64, obj32 = (partial[: -len(".tmp")] + suffix for suffix in (".o", ".f32.o"))
    try:
        for command in (
            [compiler, *compile_flags, str(_SOURCE), "-o", obj64],
            [compiler, *compile_flags, *_FLOAT32_FLAGS, str(_SOURCE), "-o", obj32],
            [compiler, obj64, obj32, *link_flags, "-o", partial],
        ):
            proc = subprocess.run(command, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"{' '.join(command)} failed:\n{proc.stderr[-2000:]}")
        os.replace(partial, target)
    finally:
        for leftover in (obj64, obj32, partial):
            if os.path.exists(leftover):
                os.unlink(leftover)
    return target


_loaded_by = 0  # the process that loaded the library: the one whose OpenMP team the kernels may use
_unavailable: dict[str, tuple[str, str]] = {}  # why the last _library() call returned None (see unavailable_reason)


def _load(compiler: str, openmp: bool) -> ctypes.CDLL:
    path = _build(compiler, openmp)
    try:
        return ctypes.CDLL(str(path))
    except OSError:  # a cached file that does not load (truncated by a crash, say): build it again
        path.unlink(missing_ok=True)
        return ctypes.CDLL(str(_build(compiler, openmp)))


@functools.cache
def _library() -> ctypes.CDLL | None:
    _unavailable.clear()
    if os.environ.get(_DISABLE_ENV, "1") == "0":
        _unavailable["reason"] = ("switched off", f"{_DISABLE_ENV}=0")
        return None
    compiler = _compiler()
    if compiler is None:
        logger.warning("no C compiler found: MOCA inference runs in torch (slower, same result)")
        _unavailable["reason"] = ("no compiler", "none of $CC, cc, gcc found")
        return None
    try:
        try:
            lib = _load(compiler, openmp=True)
        except (OSError, RuntimeError) as err:  # no OpenMP in this toolchain (Apple clang, say): build without
            logger.info("compiled MOCA kernels built without OpenMP: %s", err)
            lib = _load(compiler, openmp=False)
    except (OSError, RuntimeError, subprocess.SubprocessError) as err:
        logger.warning("compiled MOCA kernels unavailable, inference runs in torch: %s", err)
        _unavailable["reason"] = ("build failed", f"{type(err).__name__}: {err}")
        return None
    for suffix in _SUFFIX.values():
        lattice = getattr(lib, "maseil_lattice_log_predictive" + suffix)
        lattice.restype = ctypes.c_int
        lattice.argtypes = (
            [ctypes.c_void_p] * 3
            + [ctypes.c_int64] * 6
            + [ctypes.c_double, ctypes.POINTER(ctypes.c_double), ctypes.c_int]
        )
        lattice_adjoint = getattr(lib, "maseil_lattice_backward" + suffix)
        lattice_adjoint.restype = ctypes.c_int
        lattice_adjoint.argtypes = [ctypes.c_void_p] * 5 + [ctypes.c_int64] * 6 + [ctypes.c_int]
        filter_ = getattr(lib, "maseil_run_length_filter" + suffix)
        filter_.restype = None
        filter_.argtypes = [ctypes.c_void_p] * 7 + [ctypes.c_int64] * 3 + [ctypes.c_double] * 2 + [ctypes.c_int]
        adjoint = getattr(lib, "maseil_run_length_filter_backward" + suffix)
        adjoint.restype = None
        adjoint.argtypes = [ctypes.c_void_p] * 9 + [ctypes.c_int64] * 3 + [ctypes.c_int]
    smoother = lib.maseil_run_length_smoother
    smoother.restype = None
    smoother.argtypes = [ctypes.c_void_p] * 8 + [ctypes.c_int64] * 3 + [ctypes.c_double] + [ctypes.c_int]
    lib.maseil_openmp.restype = ctypes.c_int
    lib.maseil_openmp.argtypes = []
    global _loaded_by
    _loaded_by = os.getpid()
    return lib


def available() -> bool:
    """Whether the compiled kernels are built and loaded (builds them on the first call)."""
    return _library() is not None


def unavailable_reason() -> tuple[str, str] | None:
    """None when the kernels are available; else (kind, detail), as `_library` found it: kind one of "switched
    off" (LEROBOT_MASEIL_NATIVE=0), "no compiler" (none found: the torch forms serve, by design) and "build
    failed" (a compiler was found and the source did not build or load: a bug, not an environment)."""
    return None if available() else _unavailable["reason"]


_switched_off = False


@contextlib.contextmanager
def torch_only():
    """Run MOCA inference in torch inside this block (to compare the two forms side by side)."""
    global _switched_off
    before, _switched_off = _switched_off, True
    try:
        yield
    finally:
        _switched_off = before


def serves(*tensors: Tensor, differentiable: bool = False) -> bool:
    """Whether a call on these tensors can take the compiled path: CPU, kernels built, and no gradient asked
    for unless the kernel has its adjoint (differentiable=True)."""
    if _switched_off or any(t.device.type != "cpu" for t in tensors):
        return False
    if not differentiable and torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return False
    return available()


@functools.cache
def _pool(workers: int, pid: int) -> ThreadPoolExecutor:
    # Keyed by process: a forked child (a DataLoader worker, say) inherits the pool without its threads.
    return ThreadPoolExecutor(workers, thread_name_prefix="maseil-moca")


def _over_batch(batch: int, run) -> list:
    """run(lo, hi, threads) over the batch: in one call on torch's thread count where the kernels split the batch
    over OpenMP themselves, else on chunks, one per torch intra-op thread, each call serial (ctypes releases the
    GIL during the call, so the chunks run in parallel). A forked child (a DataLoader worker, say) takes the
    chunks: GNU OpenMP's team does not survive a fork, and a parallel region in the child would wait on it."""
    if batch == 0:
        return []
    threads = min(torch.get_num_threads(), batch)
    if _loaded().maseil_openmp() and os.getpid() == _loaded_by:
        return [run(0, batch, threads)]
    bounds = torch.linspace(0, batch, threads + 1).round().long().tolist()
    chunks = [(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]
    if len(chunks) == 1:
        return [run(*chunks[0], 1)]
    return list(_pool(len(chunks), os.getpid()).map(lambda chunk: run(*chunk, 1), chunks))


def _kernel_dtype(dtype: torch.dtype) -> torch.dtype:
    """The precision a kernel runs in for inputs of `dtype`: theirs where built in it, else float64."""
    return dtype if dtype in _SUFFIX else torch.float64


def _kernel(name: str, dtype: torch.dtype):
    return getattr(_loaded(), name + _SUFFIX[dtype])


def _as(x: Tensor, dtype: torch.dtype) -> Tensor:
    return x.detach().to(dtype).contiguous()


def _float64(x: Tensor) -> Tensor:
    return _as(x, torch.float64)


def _mask_bytes(mask: Tensor | None) -> Tensor | None:
    return None if mask is None else mask.to(torch.uint8).contiguous()


def _address(x: Tensor | None, offset: int = 0) -> int | None:
    """Address of element `offset` of a contiguous tensor, None (NULL) for no tensor."""
    return None if x is None else x.data_ptr() + offset * x.element_size()


def _loaded() -> ctypes.CDLL:
    lib = _library()
    if lib is None:
        raise RuntimeError("the compiled MOCA kernels are unavailable; check available() first")
    return lib


def lattice_log_predictive(psi: Tensor, residual: Tensor, levels: int, runs: int) -> Tensor | None:
    """ll[b, t, r] less its constant log_norm, for r < levels (0 where r > t or r >= levels), (B, T, runs) in
    psi's dtype, differentiable with respect to psi and residual (the compiled adjoint); None if a variance < 0.5.
    Runs in float32 for float32 psi: the caller keeps the torch lattice's float32 rule (F0 <= its bound).

    psi: (B, T, n_phi), residual: (B, T, n_y), CPU. The caller adds log_norm (a function of the noise
    variance, which it differentiates) where ll is defined.
    """
    ll, min_var = _Lattice.apply(psi, residual, levels, runs)
    return None if float(min_var) < 0.5 else ll


class _Lattice(torch.autograd.Function):
    @staticmethod
    def forward(ctx, psi, residual, levels, runs):
        dtype = _kernel_dtype(psi.dtype)
        lattice = _kernel("maseil_lattice_log_predictive", dtype)
        psi_k, residual_k = _as(psi, dtype), _as(residual, dtype)
        batch, steps, n_phi = psi_k.shape
        n_y = residual_k.shape[-1]
        ll = psi_k.new_zeros(batch, steps, runs)

        def run(lo: int, hi: int, threads: int) -> float:
            min_var = ctypes.c_double()
            status = lattice(
                _address(psi_k, lo * steps * n_phi),
                _address(residual_k, lo * steps * n_y),
                _address(ll, lo * steps * runs),
                hi - lo,
                steps,
                n_phi,
                n_y,
                levels,
                runs,
                0.0,
                ctypes.byref(min_var),
                threads,
            )
            if status != 0:
                raise MemoryError("compiled lattice: no memory for one sequence's (T, n_phi + n_y) state")
            return min_var.value

        min_var = torch.tensor(min(_over_batch(batch, run), default=1.0), dtype=torch.float64)
        ctx.mark_non_differentiable(min_var)
        ctx.save_for_backward(psi_k, residual_k)
        ctx.levels, ctx.dtypes = levels, (psi.dtype, residual.dtype)
        return ll.to(psi.dtype), min_var

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_ll, _grad_min_var):
        psi, residual = ctx.saved_tensors
        adjoint = _kernel("maseil_lattice_backward", psi.dtype)
        batch, steps, n_phi = psi.shape
        n_y, runs = residual.shape[-1], grad_ll.shape[-1]
        grad_ll = _as(grad_ll, psi.dtype)
        grad_psi, grad_residual = torch.zeros_like(psi), torch.empty_like(residual)

        def run(lo: int, hi: int, threads: int) -> None:
            status = adjoint(
                _address(psi, lo * steps * n_phi),
                _address(residual, lo * steps * n_y),
                _address(grad_ll, lo * steps * runs),
                _address(grad_psi, lo * steps * n_phi),
                _address(grad_residual, lo * steps * n_y),
                hi - lo,
                steps,
                n_phi,
                n_y,
                ctx.levels,
                runs,
                threads,
            )
            if status != 0:
                raise MemoryError("compiled lattice adjoint: no memory for one sequence's levels")

        _over_batch(batch, run)
        return grad_psi.to(ctx.dtypes[0]), grad_residual.to(ctx.dtypes[1]), None, None


def run_length_filter(
    log_predictive: Tensor, log_hazard: Tensor, log_stay: Tensor, mask: Tensor | None, log_zero: float, exp_floor: float
) -> tuple[Tensor, Tensor, Tensor]:
    """(nll (B, T), log_belief (B, T, R), log_posterior (B, T, R)) as moca.run_length_filter, in (and computed in)
    the input's dtype, differentiable with respect to log_predictive, log_hazard and log_stay (the compiled adjoint).

    log_predictive: (B, T, R); log_hazard, log_stay: (B, 1); mask: (B, T) bool or None.
    """
    return _Filter.apply(log_predictive, log_hazard, log_stay, mask, log_zero, exp_floor)


class _Filter(torch.autograd.Function):
    @staticmethod
    def forward(ctx, log_predictive, log_hazard, log_stay, mask, log_zero, exp_floor):
        dtype = _kernel_dtype(log_predictive.dtype)
        filter_ = _kernel("maseil_run_length_filter", dtype)
        ll = _as(log_predictive, dtype)
        batch, steps, runs = ll.shape
        log_hazard_k, log_stay_k = _as(log_hazard.reshape(batch), dtype), _as(log_stay.reshape(batch), dtype)
        mask_bytes = _mask_bytes(mask)
        nll, log_belief, log_posterior = ll.new_empty(batch, steps), torch.empty_like(ll), torch.empty_like(ll)

        def run(lo: int, hi: int, threads: int) -> None:
            row, cell = lo * steps * runs, lo * steps
            filter_(
                _address(ll, row),
                _address(log_hazard_k, lo),
                _address(log_stay_k, lo),
                _address(mask_bytes, cell),
                _address(nll, cell),
                _address(log_belief, row),
                _address(log_posterior, row),
                hi - lo,
                steps,
                runs,
                log_zero,
                exp_floor,
                threads,
            )

        _over_batch(batch, run)
        ctx.save_for_backward(log_posterior)
        ctx.mask_bytes, ctx.dtype, ctx.hazard_shape = mask_bytes, log_predictive.dtype, log_hazard.shape
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None and is skipped (NULL)
        return tuple(x.to(log_predictive.dtype) for x in (nll, log_belief, log_posterior))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_nll, grad_belief, grad_posterior):
        (log_posterior,) = ctx.saved_tensors
        adjoint = _kernel("maseil_run_length_filter_backward", log_posterior.dtype)
        batch, steps, runs = log_posterior.shape
        grads = [None if g is None else _as(g, log_posterior.dtype) for g in (grad_nll, grad_belief, grad_posterior)]
        grad_ll = torch.empty_like(log_posterior)
        grad_hazard, grad_stay = log_posterior.new_empty(batch), log_posterior.new_empty(batch)
        scratch = log_posterior.new_empty(batch, 2 * runs)

        def run(lo: int, hi: int, threads: int) -> None:
            row, cell = lo * steps * runs, lo * steps
            adjoint(
                _address(log_posterior, row),
                _address(ctx.mask_bytes, cell),
                _address(grads[0], cell),
                _address(grads[1], row),
                _address(grads[2], row),
                _address(grad_ll, row),
                _address(grad_hazard, lo),
                _address(grad_stay, lo),
                _address(scratch, lo * 2 * runs),
                hi - lo,
                steps,
                runs,
                threads,
            )

        _over_batch(batch, run)
        grad_hazard, grad_stay = (g.reshape(ctx.hazard_shape).to(ctx.dtype) for g in (grad_hazard, grad_stay))
        return grad_ll.to(ctx.dtype), grad_hazard, grad_stay, None, None, None


def run_length_smoother(
    log_predictive: Tensor,
    log_posterior: Tensor,
    log_hazard: Tensor,
    log_stay: Tensor,
    mask: Tensor | None,
    exp_floor: float,
) -> tuple[Tensor, Tensor]:
    """(log_marginal (B, T, R), changepoint_prob (B, T)) in float64, as moca.run_length_smoother (no autograd)."""
    lib = _loaded()
    ll, log_posterior = _float64(log_predictive), _float64(log_posterior)
    batch, steps, runs = ll.shape
    log_hazard, log_stay = _float64(log_hazard.reshape(batch)), _float64(log_stay.reshape(batch))
    mask_bytes = _mask_bytes(mask)
    log_marginal, changepoint_prob, beta = (
        torch.empty_like(ll),
        ll.new_empty(batch, steps),
        ll.new_empty(batch, 2 * runs),
    )

    def run(lo: int, hi: int, threads: int) -> None:
        row, cell = lo * steps * runs, lo * steps
        lib.maseil_run_length_smoother(
            _address(ll, row),
            _address(log_posterior, row),
            _address(log_hazard, lo),
            _address(log_stay, lo),
            _address(mask_bytes, cell),
            _address(log_marginal, row),
            _address(changepoint_prob, cell),
            _address(beta, lo * 2 * runs),
            hi - lo,
            steps,
            runs,
            exp_floor,
            threads,
        )

    _over_batch(batch, run)
    return log_marginal, changepoint_prob

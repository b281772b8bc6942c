"""Input checks shared by the public functions of the Bayesian core.

Every public function checks what it is given and raises a ValueError that names the argument and what
was expected, so that a wrong shape fails at the call, not three einsums later.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

# log(0) stand-in: finite, so that logaddexp / logsumexp over unreachable run lengths keep finite gradients.
LOG_ZERO = -1e30


def check_tensor(
    name: str,
    x: object,
    *,
    shape: Sequence[int | None] | None = None,
    min_ndim: int | None = None,
    floating: bool = True,
    finite: bool = True,
) -> Tensor:
    """Check `x` and return it.

    `shape` is matched against the trailing dimensions of `x` (None matches any size); with `min_ndim`
    the tensor must have at least that many dimensions.
    """
    if not isinstance(x, Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if floating and x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{name}: expected dtype float32 or float64, got {x.dtype}")
    if shape is not None:
        if x.ndim < len(shape) or any(
            want is not None and got != want for want, got in zip(reversed(shape), reversed(x.shape))
        ):
            pretty = "(..., " + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{name}: expected shape {pretty}, got {tuple(x.shape)}")
    if min_ndim is not None and x.ndim < min_ndim:
        raise ValueError(f"{name}: expected at least {min_ndim} dimensions, got shape {tuple(x.shape)}")
    if finite and x.is_floating_point() and not all_finite(x):
        raise ValueError(f"{name}: contains NaN or inf")
    return x


def all_finite(x: Tensor) -> bool:
    """Whether every entry of a floating tensor is finite, in one reduction where it is: a NaN or inf entry makes
    the sum NaN or inf, so a finite sum proves them all finite; only a non-finite sum (an inf or NaN entry, or
    finite entries whose sum overflows) pays the elementwise test. The checks run on every training step, where
    isfinite(x).all() took four passes over each tensor (~2 ms a step of the kitchen config's E-step)."""
    with torch.no_grad():
        return bool(torch.isfinite(x.sum())) or bool(torch.isfinite(x).all())


def check_same_dtype(**tensors: Tensor) -> None:
    dtypes = {name: t.dtype for name, t in tensors.items()}
    if len(set(dtypes.values())) > 1:
        raise ValueError(f"dtype mismatch: {dtypes}; pass all inputs in one dtype")


def check_mask(name: str, mask: Tensor | None, batch_shape: Sequence[int]) -> Tensor | None:
    """A boolean validity mask of `batch_shape` (True = real step), or None for 'all valid'."""
    if mask is None:
        return None
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        got = mask.dtype if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"{name}: expected a bool tensor, got {got}")
    if tuple(mask.shape) != tuple(batch_shape):
        raise ValueError(f"{name}: expected shape {tuple(batch_shape)}, got {tuple(mask.shape)}")
    return mask


def check_prefix_mask(name: str, mask: Tensor | None, batch_shape: Sequence[int]) -> Tensor | None:
    """Like check_mask, and the valid steps of each sequence must come first (padding only at the end)."""
    mask = check_mask(name, mask, batch_shape)
    if mask is not None and mask.shape[-1] > 1 and bool((mask[..., 1:] & ~mask[..., :-1]).any()):
        raise ValueError(f"{name}: padding must be at the end of each sequence (a valid step follows a padded one)")
    return mask

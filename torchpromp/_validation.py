"""Checks of a ProMP's parameters and of its inputs' shapes, kept apart from the
distribution itself."""

from __future__ import annotations

import warnings

import torch
from torch import Tensor, nn

from ._linalg import as_tensor_like, check_finite, check_lower_cholesky, check_psd

__all__ = ["ViaPointShapeWarning"]


class ViaPointShapeWarning(UserWarning):
    """``condition`` got a 1-D ``t`` with a 2-D ``y``: one query of K via-points (the
    documented reading) or K queries of one point each (a common mistake)."""


def _warn_ambiguous(k: int, m: int) -> None:
    warnings.warn(
        f"condition(y ({k}, {m}), t=({k},)) is read as ONE query with K = {k} via-points "
        f"(t (*Q, K), y (*Q, K, m)). For {k} queries of one via-point each pass t ({k}, 1) "
        f"and y ({k}, 1, {m}); for one query without this warning pass t (1, {k}) and "
        f"y (1, {k}, {m}) (or filter torchpromp.ViaPointShapeWarning).",
        ViaPointShapeWarning, stacklevel=4)  # user -> ProMP.condition -> condition_promp


def _validate_params(mean, cov, basis, duration, noise_cov, cov_factor, scale_tril=None
                     ) -> tuple[Tensor | None, Tensor | None]:
    """Check a ProMP's parameters; ``cov`` or ``scale_tril`` is given (the other None).

    Returns the Cholesky factors of ``cov`` and ``noise_cov`` where their PSD checks
    produced them (every element positive definite), so that the ProMP keeps them;
    else None.
    """
    if mean.ndim < 1:
        raise ValueError("mean must have shape (*B, n)")
    n = mean.shape[-1]
    if n % basis.n_basis != 0:
        raise ValueError(f"mean has {n} weights, not a multiple of n_basis={basis.n_basis}")
    name, s = ("cov", cov) if scale_tril is None else ("scale_tril", scale_tril)
    if s.ndim < 2 or s.shape[-2:] != (n, n):
        raise ValueError(f"{name} must have shape (*B, {n}, {n}) (with optional leading batch "
                         f"dimensions), got {tuple(s.shape)}")
    for xname, x in ((name, s), ("noise_cov", noise_cov), ("cov_factor", cov_factor)):
        if x is None:
            continue
        if x.dtype != mean.dtype:
            raise TypeError(f"{xname} has dtype {x.dtype} but mean has {mean.dtype}")
        if x.device != mean.device:
            raise ValueError(f"{xname} is on {x.device} but mean is on {mean.device}")
    try:
        torch.broadcast_shapes(mean.shape[:-1], s.shape[:-2])
    except RuntimeError:
        raise ValueError(f"mean {tuple(mean.shape)} and {name} {tuple(s.shape)} batch shapes "
                         "do not broadcast") from None
    check_finite(mean, "mean")
    chol = None
    if scale_tril is not None:
        check_lower_cholesky(scale_tril, "scale_tril")
    elif cov_factor is None:
        chol = check_psd(cov, "cov")
    else:
        check_finite(cov, "cov")
        check_finite(cov_factor, "cov_factor")
        if cov_factor.ndim < 2 or cov_factor.shape[-2] != n:
            raise ValueError(f"cov_factor must have shape (*B, {n}, r)")
    if not bool(duration > 0) or not torch.isfinite(duration):
        raise ValueError(f"duration must be positive and finite, got {duration.item()}")
    if noise_cov is not None:
        d = n // basis.n_basis
        if noise_cov.shape != (d, d):
            raise ValueError(f"noise_cov must have shape ({d}, {d}), got {tuple(noise_cov.shape)}")
        return chol, check_psd(noise_cov, "noise_cov")
    return chol, None


def _param_like(x, mean: Tensor, name: str) -> Tensor:
    """A constructor input in ``mean``'s dtype/device; an ``nn.Parameter`` of that dtype
    stays the same object (so it is registered as a parameter)."""
    if isinstance(x, nn.Parameter) and x.dtype == mean.dtype and x.device == mean.device:
        return x
    return as_tensor_like(x, mean, name, validate=False)

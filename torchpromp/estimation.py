"""Estimating a ProMP's weight distribution from demonstrations (paper Section II-A).

Pure tensor maths, used by :meth:`torchpromp.ProMP.fit`; it does not know the ProMP
class (no import cycle).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ._linalg import as_tensor_like, check_finite, symmetrize
from .basis import GaussianBasis

__all__ = ["fit_weights"]


def fit_weights(t, demos: Tensor | Sequence[Tensor], basis: GaussianBasis,
                duration: float | None, ridge: float, cov_reg: float, noise: bool
                ) -> tuple[Tensor, Tensor, Tensor | None, float]:
    """Weight mean ``(n,)``, covariance ``(n, n)``, noise covariance ``(d, d)`` (or None)
    and duration from demonstrations; see :meth:`torchpromp.ProMP.fit` for the inputs
    and the estimators."""
    if not ridge >= 0:
        raise ValueError(f"ridge must be non-negative, got {ridge}")
    if not cov_reg >= 0:
        raise ValueError(f"cov_reg must be non-negative, got {cov_reg}")
    if isinstance(demos, Sequence) and not isinstance(demos, Tensor):
        phase, demos, mask, dur = _ragged_demos(t, demos, duration)
    else:
        phase, demos, dur = _stacked_demos(t, demos, duration)
        mask = None
    phi = basis(phase).to(demos.dtype)  # (N | 1, T, Nf)
    if mask is not None:
        phi = phi * mask.unsqueeze(-1)  # padded steps: zero rows, no weight
    n_demo, n_t, d = demos.shape
    nf = phi.shape[-1]
    eye_f = torch.eye(nf, dtype=phi.dtype, device=phi.device)
    gram = phi.mT @ phi  # (N | 1, Nf, Nf)
    chol = torch.linalg.cholesky(gram + ridge * eye_f)
    rhs = phi.mT @ demos  # (N, Nf, d)
    w = torch.cholesky_solve(rhs, chol)  # (N, Nf, d)
    w_flat = w.mT.reshape(n_demo, d * nf)  # DoF-major
    mean = w_flat.mean(0)
    centred = w_flat - mean
    cov = centred.mT @ centred / max(n_demo - 1, 1)
    cov = symmetrize(cov) + cov_reg * torch.eye(d * nf, dtype=w.dtype, device=w.device)
    noise_cov = None
    if noise:
        resid = (demos - phi @ w).reshape(-1, d)  # padded rows are exactly zero
        # Unbiased: each demonstration's residuals keep T_k - tr(hat_k) degrees of
        # freedom per DoF (tr(hat_k) = tr(gram_k^-1 Phi_k^T Phi_k) ~ Nf effective
        # weights); dividing by sum T_k instead underestimates Sigma_y by a factor
        # (T - Nf) / T.
        hat = torch.cholesky_solve(gram, chol).diagonal(dim1=-2, dim2=-1).sum(-1)
        lengths = (torch.full((n_demo,), n_t, dtype=w.dtype, device=w.device)
                   if mask is None else mask.sum(-1))
        dof = (lengths - hat).sum().clamp_min(1.0)
        noise_cov = symmetrize(resid.mT @ resid / dof)
        noise_cov = noise_cov + 1e-10 * torch.eye(d, dtype=w.dtype, device=w.device)
    return mean, cov, noise_cov, dur


def _stacked_demos(t, demos, duration) -> tuple[Tensor, Tensor, float]:
    """Phase ``(1, T)``, demos ``(N, T, d)`` and the duration for one shared time grid."""
    if not isinstance(demos, Tensor) or demos.ndim != 3:
        raise ValueError(f"demos must be a tensor (N, T, d) or a list of (T_i, d) tensors, got "
                         f"{tuple(demos.shape) if isinstance(demos, Tensor) else type(demos)}")
    if not demos.is_floating_point():
        raise TypeError(f"demos must be a floating-point tensor, got {demos.dtype}")
    check_finite(demos, "demos")
    t = as_tensor_like(t, demos, "t", validate=True)
    n_t = demos.shape[1]
    if t.shape != (n_t,):
        raise ValueError(f"t must have shape ({n_t},) to match demos, got {tuple(t.shape)}")
    dur = float(t[-1]) if duration is None else float(duration)
    if dur <= 0 or t.min() < 0 or t.max() > dur * (1 + 1e-9):
        raise ValueError(f"t must lie in [0, duration={dur:g}]")
    return (t / dur).unsqueeze(0), demos, dur


def _ragged_demos(t, demos, duration) -> tuple[Tensor, Tensor, Tensor, float]:
    """Demonstrations of different lengths -> phases ``(N, T)``, demos ``(N, T, d)`` and a
    mask ``(N, T)`` (all padded to the longest ``T``), and the duration."""
    n = len(demos)
    if n == 0:
        raise ValueError("demos must hold at least one demonstration")
    if isinstance(t, Tensor) or not isinstance(t, Sequence) or len(t) != n:
        raise ValueError(f"with a list of {n} demonstrations, t must be a list of {n} time "
                         f"vectors t_i (T_i,), got {type(t).__name__}")
    if not all(isinstance(y, Tensor) for y in demos):
        raise TypeError("demos must be a list of tensors (T_i, d)")
    dtype = demos[0].dtype
    for y in demos:
        dtype = torch.promote_types(dtype, y.dtype)
    if not dtype.is_floating_point:
        raise TypeError(f"demos must be floating-point tensors, got {dtype}")
    ref = demos[0].to(dtype)
    ys = [as_tensor_like(y, ref, f"demos[{i}]", validate=True) for i, y in enumerate(demos)]
    ts = [as_tensor_like(ti, ref, f"t[{i}]", validate=True) for i, ti in enumerate(t)]
    d = ys[0].shape[-1] if ys[0].ndim == 2 else None
    ends = []
    for i, (ti, yi) in enumerate(zip(ts, ys, strict=True)):
        if yi.ndim != 2 or yi.shape[-1] != d or ti.shape != (yi.shape[0],) or yi.shape[0] < 2:
            raise ValueError(f"demos[{i}] must have shape (T_{i}, d={d}) with T_{i} >= 2 and "
                             f"t[{i}] shape (T_{i},), got {tuple(yi.shape)} and "
                             f"{tuple(ti.shape)}")
        if not (ti[-1] > 0 and ti.min() >= 0 and ti.max() <= ti[-1]):
            raise ValueError(f"t[{i}] must lie in [0, t[{i}][-1]] with t[{i}][-1] > 0")
        ends.append(ti[-1])
    lengths = torch.tensor([yi.shape[0] for yi in ys], device=ref.device)
    t_max = int(lengths.max())
    # (N, T): pad the phases with 1 (any valid phase: masked out) and the demos with 0
    phase = torch.stack([torch.nn.functional.pad(ti / ti[-1], (0, t_max - ti.numel()),
                                                 value=1.0) for ti in ts])
    y_pad = torch.stack([torch.nn.functional.pad(yi, (0, 0, 0, t_max - yi.shape[0]))
                         for yi in ys])
    mask = (torch.arange(t_max, device=ref.device) < lengths[:, None]).to(dtype)
    dur = float(torch.stack(ends).mean()) if duration is None else float(duration)
    if not (dur > 0 and math.isfinite(dur)):
        raise ValueError(f"duration must be positive and finite, got {dur}")
    return phase, y_pad, mask, dur

"""Demonstration-free initialisation (paper Section III, Algorithm 2)."""

from __future__ import annotations

import torch
from torch import Tensor

from ._linalg import as_tensor_like, noise_matrix
from .basis import GaussianBasis
from .promp import ProMP

__all__ = ["from_endpoints", "min_jerk"]


def min_jerk(y0, yT, t, duration: float | None = None) -> Tensor:
    """Minimum-jerk path ``y0 + (yT - y0)(10 tau^3 - 15 tau^4 + 6 tau^5)``.

    y0, yT ``(d,)``; t ``(T,)`` in ``[0, duration]`` with ``tau = t / duration``
    (``duration`` defaults to ``t.max()``) -> ``(T, d)``. dtype/device follow ``t``
    when it is a tensor. (Paper Section III-A, Algorithm 2 step 1.)
    """
    t = torch.as_tensor(t)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    # dtype/device follow t; lower-precision y0/yT promote, lossy ones are refused
    y0 = as_tensor_like(y0, t, "y0", validate=False).reshape(-1)
    yT = as_tensor_like(yT, t, "yT", validate=False).reshape(-1)
    if y0.shape != yT.shape:
        raise ValueError(f"y0 and yT must have the same shape, got {tuple(y0.shape)} "
                         f"and {tuple(yT.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError("t must be finite (it contains NaN or inf)")
    if not (torch.isfinite(y0).all() and torch.isfinite(yT).all()):
        raise ValueError("y0 and yT must be finite")
    dur = float(t.max()) if duration is None else float(duration)
    if not dur > 0 or dur == float("inf"):
        raise ValueError(f"duration must be positive and finite, got {dur}")
    tol = 1e-9 * dur
    if t.numel() and (t.min() < -tol or t.max() > dur + tol):
        raise ValueError(f"t must lie in [0, duration={dur:g}], got values in "
                         f"[{t.min().item():g}, {t.max().item():g}]")
    # clamping only removes the round-off admitted by the tolerance above
    tau = (t / dur).clamp(0.0, 1.0).unsqueeze(-1)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    return y0 + (yT - y0) * s


def from_endpoints(
    y0,
    yT,
    basis: GaussianBasis,
    prior_var: float,
    fixed_t=None,
    fixed_y=None,
    lam: float = 1e-2,
    duration: float = 1.0,
    n_fit: int = 200,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    noise_cov=None,
) -> ProMP:
    """Algorithm 2: a ProMP from a start, a goal and fixed interest points.

    1. ``mu^0`` fits the minimum-jerk path from ``y0`` to ``yT`` (``n_fit`` samples).
    2. ``Sigma^0 = prior_var * I``.
    3. Each fixed point ``(fixed_t[p], fixed_y[p])`` (``fixed_y`` defaults to the
       min-jerk path there) conditions the initial ProMP with
       ``S*_p = lam^2 Phi^T Sigma^0 Phi``; the conditioned ProMPs are blended with
       Eqs. 7-8 in a chain that starts from the initial ProMP itself, as printed.
       That product is computed exactly as
       ``condition(..., method="product", include_prior=True)``.

    ``noise_cov``: the observation noise ``Sigma_y`` of the result, a ``(d, d)``
    covariance or a number (``noise_cov * I``); needed by ``log_prob``. It plays no
    part in Algorithm 2.

    Returns a ProMP with a dense covariance, ready to be a prior.
    """
    if not prior_var > 0:
        raise ValueError(f"prior_var must be positive, got {prior_var}")
    if lam < 0:
        raise ValueError(f"lam must be non-negative, got {lam}")
    basis = basis.to(device=device)
    t_fit = torch.linspace(0.0, duration, n_fit, dtype=dtype, device=device)
    y0 = torch.as_tensor(y0, dtype=dtype, device=device)
    yT = torch.as_tensor(yT, dtype=dtype, device=device)
    path = min_jerk(y0, yT, t_fit, duration)
    # One "demonstration": its weights are the mean, and its sample covariance is
    # zero, so the regulariser is exactly Sigma^0 = prior_var * I.
    prior = ProMP.fit(t_fit, path.unsqueeze(0), basis, duration=duration, ridge=1e-10,
                      cov_reg=prior_var, noise=False)
    noise = _noise(noise_cov, prior.n_dof, t_fit)
    if fixed_t is None:
        return ProMP(prior.mean, prior.cov, basis, duration, noise)
    # dtype is an explicit request: inputs are converted to it
    fixed_t = torch.as_tensor(fixed_t, dtype=dtype, device=device).reshape(-1)
    if fixed_y is None:
        fixed_y = min_jerk(y0, yT, fixed_t, duration)
    fixed_y = torch.as_tensor(fixed_y, dtype=dtype, device=device)
    k, d = fixed_t.numel(), prior.n_dof
    if fixed_y.shape == (d,) and k == 1:
        fixed_y = fixed_y.unsqueeze(0)
    if fixed_y.shape != (k, d):
        raise ValueError(f"fixed_y must have shape ({k}, {d}) for {k} fixed times and "
                         f"{d} DoF, got {tuple(fixed_y.shape)}")
    cov = None
    if lam > 0:
        cov = lam**2 * prior.marginals(fixed_t, noise=False)[1]
    # one query of k points, spelled (1, k) / (1, k, d): unambiguous
    post = prior.condition(fixed_y[None], t=fixed_t[None], cov=None if cov is None else cov[None],
                           method="product", include_prior=True)
    return ProMP(post.mean[0], post.cov[0], basis, duration, noise, validate=False)


def _noise(noise_cov, d: int, ref: Tensor) -> Tensor | None:
    """``noise_cov`` as a ``(d, d)`` tensor (a number ``s`` -> ``s I``), or None."""
    if noise_cov is None:
        return None
    return noise_matrix(noise_cov, d, ref, "noise_cov")

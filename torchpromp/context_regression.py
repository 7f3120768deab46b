"""A ProMP whose weight mean is a polynomial map of an arbitrary context vector, fitted
from demonstrations (context, trajectory).

This is not :class:`~torchpromp.contextual.ContextualProMP`: there the context is the
via-point targets ``y (P, d)`` at exploration times, measured from the prior's mean
(``s = y - Phi^T mu^0``), and the covariance depends on the precision ratios ``xi``;
here the context is any vector ``c`` (obstacle positions, a goal in another frame,
whatever a dataset stores), the covariance is shared, and the fit is closed form.

Fit (the Gaussian conditional of the weights given the context features): with the
weights ``w_k`` of :meth:`ProMP.fit` (the library's one ridge fit and unbiased noise
estimate) and features ``f_k = s_hat(c~_k)`` (``contextual.polynomial_features`` of the
standardised context, one "point"),

    B     = (S_ff + coef_ridge I)^-1 S_fw,          mu(c) = mu_w + (f(c) - f_bar) B
    Sigma = (E - 1) / (E - p) * (S_ww - S_wf B - B^T S_fw + B^T S_ff B) + cov_reg I

``S`` the sample (cross-)covariances; for ``coef_ridge = 0`` ``Sigma`` is the residual
covariance of ordinary least squares of ``W`` on ``[1, F]`` (``p`` columns). ``S_fw``
needs no per-demonstration weights: the ridge fit is linear, so it is the fit of the
cross-covariance trajectories ``sum_k (f_kj - f_bar_j) Y_k / (E - 1)``, done by
:meth:`ProMP.fit` as the DoFs of one pseudo-demonstration.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ._linalg import check_finite, symmetrize
from .basis import GaussianBasis
from .contextual import polynomial_features
from .promp import ProMP

__all__ = ["LinearContextProMP"]


class LinearContextProMP(nn.Module):
    r"""``c -> N(mu(c), Sigma)``: a ProMP whose weight mean is a polynomial map of a
    context, ``mu(c) = B^T f(c)`` with ``f(c) = [1, c~, c~^2, ..., c~^degree]``
    (elementwise powers, ``c~`` the context standardised with the training mean and
    scale) and one covariance ``Sigma`` for every context. Calling it with contexts
    ``(*Q, c)`` gives a ProMP of batch shape ``(*Q,)``.

    Buffers: ``coef (p, n)``, ``cov (n, n)``, ``ctx_mean (c,)``, ``ctx_scale (c,)``,
    ``duration``, optional ``noise_cov (d, d)``. Build it with :meth:`fit`.
    """

    coef: Tensor
    cov: Tensor
    ctx_mean: Tensor
    ctx_scale: Tensor
    duration: Tensor
    noise_cov: Tensor | None

    def __init__(self, coef: Tensor, cov: Tensor, ctx_mean: Tensor, ctx_scale: Tensor,
                 basis: GaussianBasis, duration: float | Tensor, degree: int,
                 noise_cov: Tensor | None = None) -> None:
        super().__init__()
        self.basis = basis
        self.degree = int(degree)
        self.register_buffer("coef", coef)
        self.register_buffer("cov", cov)
        self.register_buffer("ctx_mean", ctx_mean)
        self.register_buffer("ctx_scale", ctx_scale)
        self.register_buffer("duration", torch.as_tensor(duration, dtype=coef.dtype,
                                                         device=coef.device))
        self.register_buffer("noise_cov", noise_cov)

    @property
    def context_dim(self) -> int:
        return self.ctx_mean.numel()

    def features(self, context: Tensor) -> Tensor:
        """``f(c)``: context ``(*Q, c)`` -> ``(*Q, 1 + degree * c)``."""
        context = torch.as_tensor(context, dtype=self.coef.dtype, device=self.coef.device)
        if context.ndim < 1 or context.shape[-1] != self.context_dim:
            raise ValueError(f"context must have shape (*Q, {self.context_dim}), "
                             f"got {tuple(context.shape)}")
        return _features((context - self.ctx_mean) / self.ctx_scale, self.degree)

    def forward(self, context: Tensor) -> ProMP:
        """context ``(*Q, c)`` -> ProMP with mean ``(*Q, n)`` and the shared ``cov``."""
        mean = self.features(context) @ self.coef
        return ProMP(mean, self.cov, self.basis, self.duration, self.noise_cov, validate=False)

    @classmethod
    def fit(cls, t, demos: Tensor, context: Tensor, basis: GaussianBasis, degree: int = 1, *,
            duration: float | None = None, ridge: float = 1e-6, coef_ridge: float = 1e-9,
            cov_reg: float = 1e-6, noise: bool = True) -> LinearContextProMP:
        """Fit to demonstrations ``demos (E, T, d)`` at times ``t (T,)`` with contexts
        ``context (E, c)`` (see the module docstring); ``ridge``, ``duration`` and
        ``noise`` go to :meth:`ProMP.fit`, ``coef_ridge`` regularises the map. Needs
        more demonstrations than features ``p = 1 + degree c`` for a meaningful
        ``Sigma``."""
        if isinstance(degree, bool) or not isinstance(degree, int) or degree < 1:
            raise ValueError(f"degree must be an int >= 1, got {degree!r}")
        if not isinstance(demos, Tensor) or demos.ndim != 3 or not demos.is_floating_point():
            raise ValueError("demos must be a floating-point tensor (E, T, d)")
        ctx = torch.as_tensor(context, dtype=demos.dtype, device=demos.device)
        if ctx.ndim != 2 or ctx.shape[0] != demos.shape[0]:
            raise ValueError(f"context must have shape (E={demos.shape[0]}, c), got "
                             f"{tuple(ctx.shape)}")
        check_finite(ctx, "context")
        if not coef_ridge >= 0:
            raise ValueError(f"coef_ridge must be non-negative, got {coef_ridge}")
        n_ep, n_t, d = demos.shape
        fit = ProMP.fit(t, demos, basis, duration=duration, ridge=ridge, cov_reg=cov_reg,
                        noise=noise)
        n = fit.n_weights
        eye = torch.eye(n, dtype=demos.dtype, device=demos.device)
        s_ww = fit.cov - cov_reg * eye  # the sample covariance of the weights
        c_mean = ctx.mean(0)
        c_scale = ctx.std(0, correction=0) if n_ep > 1 else torch.ones_like(c_mean)
        c_scale = torch.where(c_scale > 0, c_scale, torch.ones_like(c_scale))
        f = polynomial_features(((ctx - c_mean) / c_scale)[:, None, :], degree)  # (E, p')
        f_bar = f.mean(0)
        f_c = f - f_bar
        denom = max(n_ep - 1, 1)
        # S_fw: the ridge fit of the cross-covariance trajectories, as p' * d DoFs of one
        # pseudo-demonstration (DoF-major weights: rows j of (p', d Nf) are S_fw[j])
        x = torch.einsum("ej,etk->tjk", f_c, demos) / denom  # (T, p', d)
        p1 = f.shape[-1]
        s_fw = ProMP.fit(t, x.reshape(1, n_t, p1 * d), basis, duration=float(fit.duration),
                         ridge=ridge, noise=False).mean.reshape(p1, n)
        s_ff = f_c.mT @ f_c / denom
        gram = s_ff + coef_ridge * torch.eye(p1, dtype=f.dtype, device=f.device)
        b = torch.cholesky_solve(s_fw, torch.linalg.cholesky(gram))  # (p', n)
        coef = torch.cat([(fit.mean - f_bar @ b)[None], b])  # (1 + p', n)
        cross = s_fw.mT @ b
        resid = s_ww - cross - cross.mT + b.mT @ s_ff @ b  # residual covariance / (E - 1)
        cov = symmetrize(resid * (denom / max(n_ep - 1 - p1, 1))) + cov_reg * eye
        return cls(coef, cov, c_mean, c_scale, basis, fit.duration, degree, fit.noise_cov)


def _features(c: Tensor, degree: int) -> Tensor:
    """``[1, s_hat(c)]``: ``(*Q, c)`` -> ``(*Q, 1 + degree c)``."""
    s_hat = polynomial_features(c[..., None, :], degree)
    return torch.cat([torch.ones_like(s_hat[..., :1]), s_hat], dim=-1)

"""Synthetic data for the demonstration-free contextual fit (paper Algorithm 3, Eq. 9).

Every synthetic sample conditions the same prior at the same exploration times, so a
sample is stored by what differs: the offsets ``s`` and precision ratios ``xi``, with
the shared ``U = c Sigma^0 H^T`` and ``H Sigma^0 H^T`` (see
:mod:`torchpromp.contextual` for how the fit streams over them).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

from ._linalg import robust_cholesky, symmetrize
from .conditioning import project_cov
from .promp import ProMP

__all__ = ["SyntheticData", "synthesize"]


@dataclass
class SyntheticData:
    """Algorithm 3's synthetic conditioned ProMPs, kept in factored form.

    Attributes
    ----------
    s:      contexts ``(N, P, d)``: via-point offsets from the prior mean.
    xi:     precision ratios ``(N, P)``, ``xi = 1 / (1 + lambda^2)``.
    u:      ``U = c Sigma^0 H^T`` ``(n, P d)``.
    m:      ``c H Sigma^0 H^T`` ``(P d, P d)``.
    m0:     ``H_p Sigma^0 H_p^T`` per point ``(P, d, d)`` (the unscaled blocks).
    scale:  ``c`` (1 for ``combine="exact"``, ``1/P`` for ``"product"``).
    """

    prior: ProMP
    explore_t: Tensor
    s: Tensor
    xi: Tensor
    u: Tensor
    m: Tensor
    m0: Tensor
    scale: float
    combine: str

    @property
    def n_samples(self) -> int:
        return self.s.shape[0]

    def system(self, rows: slice) -> tuple[Tensor, Tensor]:
        """``A_k`` ``(N', Pd, Pd)`` and ``A_k^-1 s^k`` ``(N', Pd)`` for samples ``rows``."""
        lam2 = 1.0 / self.xi[rows] - 1.0  # (N', P)
        n_p, d = self.m0.shape[:2]
        eye = torch.eye(n_p, dtype=lam2.dtype, device=lam2.device)
        # blockdiag_p(lam2_p * m0_p): (N', P), (P, d, d) -> (N', P, d, P, d)
        s_star = torch.einsum("kp,pab,pq->kpaqb", lam2, self.m0, eye).reshape(-1, n_p * d,
                                                                             n_p * d)
        a = self.m + s_star
        chol = robust_cholesky(a, "the synthetic via-point covariance")
        coef = torch.cholesky_solve(self.s[rows].flatten(-2).unsqueeze(-1), chol).squeeze(-1)
        return chol, coef

    def chunks(self, chunk_size: int) -> Iterator[tuple[slice, Tensor, Tensor]]:
        """Iterate ``(rows, chol(A_k), A_k^-1 s^k)`` over chunks of samples."""
        for start in range(0, self.n_samples, chunk_size):
            rows = slice(start, min(start + chunk_size, self.n_samples))
            chol, coef = self.system(rows)
            yield rows, chol, coef

    def materialise(self, rows: slice = slice(None)) -> tuple[Tensor, Tensor]:
        """Dense ``mu^k (N', n)`` and ``Sigma^k (N', n, n)`` (for oracles and small N)."""
        chol, coef = self.system(rows)
        mean = self.prior.mean + coef @ self.u.mT
        w_t = torch.linalg.solve_triangular(chol, self.u.mT.expand(chol.shape[0], -1, -1),
                                            upper=False)
        cov = self.scale * self.prior.cov - w_t.mT @ w_t
        return mean, symmetrize(cov)


def synthesize(
    prior: ProMP,
    explore_t,
    n_samples: int,
    sigma_lambda: float,
    generator: torch.Generator | None = None,
    combine: str = "product",
) -> SyntheticData:
    """Algorithm 3, lines 1-5: sample contexts and precisions for the exploration points.

    ``s_p ~ N(0, H_p Sigma^0 H_p^T)`` (the paper's ``y*_p ~ N(H_p mu^0, ...)``
    written as an offset), ``lambda_p ~ U[0, sigma_lambda]``,
    ``xi_p = 1 / (1 + lambda_p^2)``. The conditioned ProMPs are kept in factored
    form (see :class:`SyntheticData`), all samples at once, with no Python loop
    over samples.
    """
    if combine not in ("product", "exact"):
        raise ValueError(f"combine must be 'product' or 'exact', got {combine!r}")
    if not isinstance(n_samples, int) or n_samples < 2:
        raise ValueError(f"n_samples must be an int >= 2, got {n_samples!r}")
    if not (sigma_lambda >= 0 and math.isfinite(sigma_lambda)):
        raise ValueError(f"sigma_lambda must be finite and >= 0, got {sigma_lambda!r}")
    if prior.batch_shape != torch.Size([]):
        raise ValueError("prior must be a single ProMP, got batch_shape "
                         f"{tuple(prior.batch_shape)}")
    t = _explore_times(prior, explore_t)
    n_p, d = t.numel(), prior.n_dof
    scale = 1.0 if combine == "exact" else 1.0 / n_p
    rows = prior._rows(t, "position")  # (P, 1, Nf)
    u, huh = project_cov(prior.cov, None, rows, d, None)  # (n, Pd), (Pd, Pd)
    m0 = torch.stack([huh[p * d:(p + 1) * d, p * d:(p + 1) * d] for p in range(n_p)])
    chol0 = robust_cholesky(m0, "the prior marginal covariance at explore_t")
    eps = torch.randn(n_samples, n_p, d, 1, dtype=prior.dtype, device=prior.device,
                      generator=generator)
    s = (chol0 @ eps).squeeze(-1)
    lam = sigma_lambda * torch.rand(n_samples, n_p, dtype=prior.dtype, device=prior.device,
                                    generator=generator)
    xi = 1.0 / (1.0 + lam.square())
    return SyntheticData(prior, t, s, xi, scale * u, scale * huh, m0, scale, combine)


def _explore_times(prior: ProMP, explore_t) -> Tensor:
    """Validated exploration times ``(P,)``: within the duration, distinct, at least one."""
    t = prior._times(explore_t, "explore_t").reshape(-1)
    if t.numel() == 0:
        raise ValueError("explore_t must name at least one exploration time")
    if torch.unique(t).numel() != t.numel():
        raise ValueError(f"explore_t must be distinct times, got {t.tolist()}")
    return t

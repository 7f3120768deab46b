"""KL divergence between ProMPs, in trajectory space (stable for conditioned ProMPs).

A ProMP observed at times ``t (T,)`` with per-step noise ``R (d, d)`` is the
trajectory distribution ``N(H mu, H Sigma H^T + I_T kron R)``. For two ProMPs on
the same basis, split trajectory space into the range of ``H`` and its
``(I kron R)^-1``-orthogonal complement: the complement is the same pure noise
under both and adds nothing, so with ``A`` any square root of the information
``H^T (I kron R^-1) H = A^T A`` (full rank when ``T >= Nf``)

    KL_traj(p || q) = KL(N(A mu_p, A Sigma_p A^T + I) || N(A mu_q, A Sigma_q A^T + I)).

With DoF-major weights ``H^T (I kron R^-1) H = R^-1 kron Phi^T Phi``, so ``A =
L_R^-1 kron L_Phi^T`` for the Cholesky factors ``R = L_R L_R^T`` and ``Phi^T Phi =
L_Phi L_Phi^T``: applied to the weights ``W (d, Nf)`` it is ``L_R^-1 W L_Phi``. The
``+ I`` keeps both covariances well conditioned even where hard via-points make
``Sigma`` singular (the weight-space KL of such posteriors is dominated by the
jitter that makes them factorisable), and nothing is inverted.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.distributions.kl import register_kl

from ._linalg import _resolve, gaussian_kl, noise_matrix, robust_cholesky
from .blending import _check_same_space
from .conditioning import whiten_weights
from .distributions import TrajectoryDistribution
from .promp import ProMP

__all__ = ["kl_divergence"]


def kl_divergence(p: ProMP, q: ProMP, t=None, noise=None, space: str = "trajectory") -> Tensor:
    """``KL(p || q)`` ``(*broadcast(B_p, B_q),)`` between two ProMPs on the same basis.

    space="trajectory" (default): between the trajectory distributions observed at
    times ``t (T,)`` (default: ``max(100, 2 Nf)`` equally spaced steps over the
    duration; ``T >= Nf`` is needed) with per-step observation noise ``noise``: a
    ``(d, d)`` covariance or a number ``s`` (``s I``); default the ProMPs'
    ``noise_cov`` (they must agree), else none. The noise is floored at
    ``sqrt(eps)`` times the mean marginal variance of ``p`` and ``q`` (its
    eigenvalues are raised to that floor), so the KL exists for noise-free
    ProMPs and hard-conditioned posteriors. It is exactly 0 for ``p`` against
    itself, near 0 both ways for nearly equal ProMPs, batched and differentiable.

    space="weights": the KL of the weight distributions ``N(mu, Sigma)``, for
    full-rank covariances only (a ValueError otherwise, when validating).
    """
    _check_same_space(p, q, ("p", "q"))
    if space == "weights":
        return gaussian_kl(p.mean, _full_rank_tril(p, "p"), q.mean, _full_rank_tril(q, "q"))
    if space != "trajectory":
        raise ValueError(f"space must be 'trajectory' or 'weights', got {space!r}")
    chol_r, chol_phi = trajectory_whitener(p, q, t, noise)
    mean_p, cov_p = _whitened(p, chol_r, chol_phi)
    mean_q, cov_q = _whitened(q, chol_r, chol_phi)
    checks = _resolve(p.validate_args)
    lp = robust_cholesky(cov_p, "the whitened covariance of p", validate=checks)
    lq = robust_cholesky(cov_q, "the whitened covariance of q", validate=checks)
    shape = torch.broadcast_shapes(lp.shape[:-2], lq.shape[:-2])
    n = lp.shape[-1]
    kl = gaussian_kl(mean_p.expand(*shape, n), lp.expand(*shape, n, n),
                     mean_q.expand(*shape, n), lq.expand(*shape, n, n))
    return kl.clamp_min(0.0)  # round-off below the exact bound 0


def trajectory_whitener(p: ProMP, q: ProMP | None = None, t=None, noise=None
                        ) -> tuple[Tensor, Tensor]:
    """Cholesky factors ``L_R (d, d)`` (of the floored noise) and ``L_Phi (Nf, Nf)`` (of
    ``Phi^T Phi`` on ``t``) defining the whitening ``A`` of :func:`kl_divergence`."""
    checks = _resolve(p.validate_args)
    if t is None:
        steps = max(100, 2 * p.n_basis)
        t = torch.linspace(0, 1, steps, dtype=p.dtype, device=p.device) * p.duration
    t = p._times(t, "t")
    if t.ndim != 1:
        raise ValueError(f"t must have shape (T,), got {tuple(t.shape)}")
    if t.shape[0] < p.n_basis:
        raise ValueError(f"t must have at least as many steps as basis functions "
                         f"({p.n_basis}), got {t.shape[0]}")
    phi = p.basis(t / p.duration)  # (T, Nf)
    chol_phi, info = torch.linalg.cholesky_ex(phi.mT @ phi)
    if checks and bool(info.any()):
        raise ValueError("the basis is rank-deficient on t (too few distinct times)")
    d = p.n_dof
    r = _noise(p, q, noise, d)
    # floor: sqrt(eps) x the mean marginal variance (a numerical floor: no gradient)
    with torch.no_grad():
        var = p.variance_trajectory(t, noise=False).mean()
        if q is not None:
            var = 0.5 * (var + q.variance_trajectory(t, noise=False).mean())
        floor = torch.finfo(p.dtype).eps ** 0.5 * var.clamp_min(torch.finfo(p.dtype).tiny)
        lift = (floor - torch.linalg.eigvalsh(r).amin()).clamp_min(0.0)
    eye = torch.eye(d, dtype=p.dtype, device=p.device)
    return robust_cholesky(r + lift * eye, "noise", validate=checks), chol_phi


def whiten_gaussian(mean: Tensor, cov: Tensor, chol_r: Tensor, chol_phi: Tensor
                    ) -> tuple[Tensor, Tensor]:
    """``A mu`` ``(*, n)`` and ``A Sigma A^T + I`` ``(*, n, n)`` for DoF-major weights
    (``A`` from :func:`trajectory_whitener`)."""
    n = mean.shape[-1]
    cols = whiten_weights(cov, chol_r, chol_phi)  # A Sigma
    out = whiten_weights(cols.mT, chol_r, chol_phi)  # A Sigma A^T
    eye = torch.eye(n, dtype=mean.dtype, device=mean.device)
    mean_w = whiten_weights(mean.unsqueeze(-1), chol_r, chol_phi).squeeze(-1)
    return mean_w, 0.5 * (out + out.mT) + eye


def _whitened(p: ProMP, chol_r: Tensor, chol_phi: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`whiten_gaussian` of ``p``, from its factors: ``A C A^T - (A V)(A V)^T``."""
    mean, base = p.mean, p.cov_base
    m, c = whiten_gaussian(mean, base, chol_r, chol_phi)
    if p.cov_factor is not None:
        av = whiten_weights(p.cov_factor, chol_r, chol_phi)  # (*, n, r)
        c = c - av @ av.mT
    return m, c


def _noise(p: ProMP, q: ProMP | None, noise, d: int) -> Tensor:
    if noise is None:
        ns = [x for x in (p.noise_cov, None if q is None else q.noise_cov) if x is not None]
        if len(ns) == 2 and not torch.equal(ns[0], ns[1]):
            raise ValueError("p and q have different noise_cov: pass noise explicitly")
        noise = ns[0] if ns else torch.zeros(d, d, dtype=p.dtype, device=p.device)
    return noise_matrix(noise, d, p.mean, "noise", validate=_resolve(p.validate_args))


def _full_rank_tril(p: ProMP, name: str) -> Tensor:
    chol, info = torch.linalg.cholesky_ex(p.cov)
    if _resolve(p.validate_args) and bool((info > 0).any()):
        raise ValueError(f"{name}'s weight covariance is not full rank: its weight-space KL "
                         "does not exist; use space='trajectory'")
    return chol


@register_kl(TrajectoryDistribution, TrajectoryDistribution)
def _kl_trajectory(p: TrajectoryDistribution, q: TrajectoryDistribution) -> Tensor:
    """``KL(p || q)`` ``(*broadcast(B_p, B_q),)`` of two ProMPs' trajectories at the same
    times, with the same observation noise, on the same basis and duration
    (:func:`torchpromp.kl_divergence` in trajectory space: ``T >= Nf`` is needed)."""
    if p.t.shape != q.t.shape or not torch.equal(p.t, q.t):
        raise ValueError("kl_divergence of trajectory distributions needs the same times t")
    noise_p, noise_q = p._noise("kl_divergence"), q._noise("kl_divergence")
    if not torch.equal(noise_p, noise_q):
        raise ValueError("kl_divergence of trajectory distributions needs the same "
                         "observation noise (noise_cov) for p and q")
    return kl_divergence(p.promp, q.promp, t=p.t, noise=noise_p)

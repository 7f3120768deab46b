"""A ProMP's trajectory as a ``torch.distributions.Distribution`` (paper Eq. 3).

``ProMP.at(t)`` is the joint Gaussian of the whole trajectory observed at times
``t (T,)`` with the ProMP's per-step observation noise ``Sigma_y``:

    y ~ N(H mu, H Sigma H^T + I_T kron Sigma_y)    over (T, d)

(correlated across time; its per-time marginals are ``ProMP.marginals(t)``). It goes
where a torch ``Distribution`` goes: a policy head's output, ``Independent``,
``MixtureSameFamily``, ``torch.distributions.kl_divergence``.

Singular weight covariances (posteriors on hard via-points): the trajectory
covariance stays positive definite as long as ``Sigma_y`` is, and the density,
entropy and KL are evaluated in weight space (matrix determinant lemma, Woodbury)
on the ProMP's kept factor ``L`` (jittered at ``~1e3 eps`` of the covariance's scale
where ``Sigma`` is only semi-definite, far below any ``Sigma_y`` of interest). A
ProMP without ``noise_cov`` has samples, mean and variance, but no density over
``T d > n`` values: ``log_prob``, ``entropy`` and the KL raise a ValueError that says
so.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import Tensor
from torch.distributions import Distribution, constraints

from ._linalg import robust_cholesky
from .conditioning import OBSERVE, apply_observation, whiten_weights

if TYPE_CHECKING:
    from .promp import ProMP

__all__ = ["TrajectoryDistribution", "trajectory_log_prob"]


class TrajectoryDistribution(Distribution):
    """``N(H mu, H Sigma H^T + I_T kron Sigma_y)`` over trajectories ``(T, d)`` of a
    :class:`~torchpromp.ProMP` at times ``t (T,)``.

    Batch shape: the ProMP's ``B``; event shape ``(T, d)``. ``validate_args``
    follows ``torch.distributions``: None uses torch's global default
    (``Distribution.set_default_validate_args``); when on, ``log_prob`` checks its
    argument's support and shape. The ProMP's own value checks (times within the
    duration, ...) follow the ProMP's ``validate_args``.
    """

    arg_constraints: ClassVar[dict] = {}
    support = constraints.independent(constraints.real, 2)
    has_rsample = True

    def __init__(self, promp: ProMP, t, validate_args: bool | None = None) -> None:
        if not hasattr(promp, "mean_trajectory"):  # a ProMP (duck-typed: promp imports us)
            raise TypeError(f"promp must be a ProMP, got {type(promp).__name__}")
        t = promp._times(t)
        if t.ndim != 1 or t.numel() == 0:
            raise ValueError(f"t must have shape (T,) with T >= 1, got {tuple(t.shape)}")
        self.promp = promp
        self.t = t
        super().__init__(promp.batch_shape, torch.Size((t.shape[0], promp.n_dof)),
                         validate_args=validate_args)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(batch_shape={tuple(self.batch_shape)}, "
                f"event_shape={tuple(self.event_shape)})")

    # ------------------------------------------------------------- moments
    @property
    def mean(self) -> Tensor:
        """``(*B, T, d)``"""
        return self.promp.mean_trajectory(self.t).expand(self.batch_shape + self.event_shape)

    @property
    def mode(self) -> Tensor:
        return self.mean

    @property
    def variance(self) -> Tensor:
        """Per-step, per-DoF variances ``(*B, T, d)``, the noise included."""
        return self.promp.variance_trajectory(self.t, noise=True)

    # ------------------------------------------------------------ sampling
    def rsample(self, sample_shape: torch.Size | tuple = ()) -> Tensor:
        """Reparametrised samples ``(*S, *B, T, d)`` (differentiable in the ProMP's
        mean and covariance factor)."""
        return self.promp.rsample(sample_shape, t=self.t)

    # -------------------------------------------------------------- scores
    def _noise(self, caller: str) -> Tensor:
        return noise_matrix_of(self.promp, "position", None, caller)

    def log_prob(self, value: Tensor) -> Tensor:
        """Log-density of trajectories ``value (*S, *B, T, d)`` -> ``(*S, *B)``."""
        if self._validate_args:
            self._validate_sample(value)
        self._noise("log_prob")
        return self.promp.log_prob(value, t=self.t)

    def entropy(self) -> Tensor:
        """``(*B,)``: ``(T d (1 + log 2 pi) + log det C) / 2``, the log-determinant from the
        weight-space factors."""
        p = self.promp
        noise = self._noise("entropy")
        chol_y, chol_m, _ = woodbury_factors(p, p._rows(self.t, "position"), noise)
        k = self.t.shape[0] * p.n_dof
        h = 0.5 * (k * (1.0 + math.log(2 * math.pi)) + _logdet(self.t.shape[0], chol_y, chol_m))
        return h.expand(self.batch_shape)


def trajectory_log_prob(p, y, t, observe: str = "position", noise=None) -> Tensor:
    """:meth:`ProMP.log_prob` (its docstring says what): ``y (*B, T, m)`` -> ``(*B,)``."""
    noise = noise_matrix_of(p, observe, noise, "log_prob")
    m = noise.shape[-1]
    t = p._times(t)
    y = p._tensor(y, "y")
    T, d, r = t.shape[-1], p.n_dof, len(OBSERVE[observe])
    if t.ndim != 1:
        raise ValueError(f"t must have shape (T,), got {tuple(t.shape)}")
    if y.ndim < 2 or y.shape[-2:] != (T, m):
        raise ValueError(f"y must have shape (*B, {T}, {m}) for t ({T},) and "
                         f"observe={observe!r}, got {tuple(y.shape)}")
    rows = p._rows(t, observe)  # (T, R, Nf)
    resid = y - apply_observation(p.mean.unsqueeze(-2), rows.unsqueeze(-3), d)
    chol_y, chol_m, lw = woodbury_factors(p, rows, noise)
    # R^-1 r per time step
    rinv_r = torch.cholesky_solve(resid.mT, chol_y).mT  # (*, T, m)
    # H^T R^-1 r: (*, T, R, d), (T, R, Nf) -> (*, d, Nf) -> (*, n)
    ht_r = torch.einsum("...trj,trf->...jf", rinv_r.unflatten(-1, (r, d)), rows).flatten(-2)
    c = torch.linalg.solve_triangular(chol_m, lw.mT @ ht_r.unsqueeze(-1),
                                      upper=False).squeeze(-1)
    quad = (resid * rinv_r).sum((-2, -1)) - c.square().sum(-1)
    return -0.5 * (T * m * math.log(2 * math.pi) + _logdet(T, chol_y, chol_m) + quad)


def noise_matrix_of(p, observe: str, noise, caller: str) -> Tensor:
    """The per-step observation noise ``R (m, m)`` of a trajectory density."""
    if observe not in OBSERVE:
        raise ValueError(f"observe must be one of {sorted(OBSERVE)}, got {observe!r}")
    m = p.n_dof * len(OBSERVE[observe])
    if noise is None:
        if observe != "position":
            raise ValueError(f"{caller}(observe={observe!r}) needs noise: the ({m}, {m}) "
                             "covariance of the observation noise per step")
        if p.noise_cov is None:
            raise ValueError(f"{caller} needs an observation noise: without it a trajectory "
                             "of T d > n values has no density; set noise_cov (e.g. "
                             "from_endpoints(..., noise_cov=...)) or pass noise")
        return p.noise_cov
    noise = p._tensor(noise, "noise")
    if noise.shape != (m, m):
        raise ValueError(f"noise must have shape ({m}, {m}), got {tuple(noise.shape)}")
    return noise


def woodbury_factors(p, rows: Tensor, noise: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Factors of the trajectory covariance ``H Sigma H^T + I_T kron R`` in weight
    space: ``L_R (m, m)``, ``L_M (*B, n, n)`` of ``M = I + L^T H^T (I kron R^-1) H L``
    and the weight factor ``L (*B, n, n)`` (matrix determinant lemma and Woodbury).

    rows ``(T, R, Nf)``. For one row kind (positions or velocities) with ``T >= Nf``,
    ``H^T (I kron R^-1) H = R^-1 kron Phi^T Phi = A^T A`` with ``A W = L_R^-1 W
    L_Phi`` on ``W (d, Nf)`` (DoF blocks: ``O(n^2 (d + Nf))`` instead of ``n^3``);
    otherwise the ``(n, n)`` information matrix is formed by its DoF blocks.
    """
    d, n = p.n_dof, p.n_weights
    t_len, r, nf = rows.shape
    chol_y = (p._noise_tril if noise is p.noise_cov
              else robust_cholesky(noise, "noise", validate=p._checks))
    lw = p.scale_tril  # (*B, n, n)
    eye = torch.eye(n, dtype=p.dtype, device=p.device)
    chol_phi = None
    if r == 1 and t_len >= nf:
        phi = rows[:, 0]
        chol_phi, info = torch.linalg.cholesky_ex(phi.mT @ phi)
        if p._checks and bool(info.any()):  # repeated times: the general form
            chol_phi = None
    if chol_phi is not None:
        am = whiten_weights(lw, chol_y, chol_phi)  # A L (*B, n, n)
        inner = am.mT @ am
    else:
        r_inv = torch.cholesky_solve(torch.eye(r * d, dtype=p.dtype, device=p.device),
                                     chol_y)
        # H^T (I_T kron R^-1) H in DoF-major order, with R^-1 indexed (row kind, DoF):
        # (R, d, R, d), (T, R, Nf), (T, R, Nf) -> (d, Nf, d, Nf) -> (n, n)
        g = torch.einsum("rjsk,trf,tsg->jfkg", r_inv.reshape(r, d, r, d), rows, rows)
        inner = lw.mT @ g.reshape(n, n) @ lw
    chol_m = robust_cholesky(eye + inner, "I + L^T H^T R^-1 H L", validate=p._checks)
    return chol_y, chol_m, lw


def _logdet(t_len: int, chol_y: Tensor, chol_m: Tensor) -> Tensor:
    """``log det(H Sigma H^T + I_T kron R) = T log det R + log det M`` from the factors
    of :func:`woodbury_factors` -> ``(*B,)``."""
    return (t_len * 2.0 * chol_y.diagonal().log().sum()
            + 2.0 * chol_m.diagonal(dim1=-2, dim2=-1).log().sum(-1))

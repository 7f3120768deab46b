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
from typing import ClassVar

import torch
from torch import Tensor
from torch.distributions import Distribution, constraints
from torch.distributions.kl import register_kl

from .promp import ProMP, _logdet

__all__ = ["TrajectoryDistribution"]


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
        if not isinstance(promp, ProMP):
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
        return self.promp._noise_matrix("position", None, caller)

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
        chol_y, chol_m, _ = p._woodbury(p._rows(self.t, "position"), noise)
        k = self.t.shape[0] * p.n_dof
        h = 0.5 * (k * (1.0 + math.log(2 * math.pi)) + _logdet(self.t.shape[0], chol_y, chol_m))
        return h.expand(self.batch_shape)


@register_kl(TrajectoryDistribution, TrajectoryDistribution)
def _kl_trajectory(p: TrajectoryDistribution, q: TrajectoryDistribution) -> Tensor:
    """``KL(p || q)`` ``(*broadcast(B_p, B_q),)`` of two ProMPs' trajectories at the same
    times, with the same observation noise, on the same basis and duration
    (:func:`torchpromp.kl_divergence` in trajectory space: ``T >= Nf`` is needed)."""
    from .divergence import kl_divergence  # divergence imports promp: import late

    if p.t.shape != q.t.shape or not torch.equal(p.t, q.t):
        raise ValueError("kl_divergence of trajectory distributions needs the same times t")
    noise_p, noise_q = p._noise("kl_divergence"), q._noise("kl_divergence")
    if not torch.equal(noise_p, noise_q):
        raise ValueError("kl_divergence of trajectory distributions needs the same "
                         "observation noise (noise_cov) for p and q")
    return kl_divergence(p.promp, q.promp, t=p.t, noise=noise_p)

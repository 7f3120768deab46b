"""Contextual episodic policy search over a :class:`ContextualProMP`.

A contextual ProMP is an upper-level policy: for a context ``y`` (the targets at its
exploration points) and precisions ``xi`` it gives ``w ~ N(mu(y), Sigma(xi))`` with
``mu(y) = mu^0 + K_w s_hat(y)`` linear in the polynomial context features (Eq. 11).
Contextual REPS (Kupcsik, Deisenroth, Peters & Neumann, "Data-efficient generalization
of robot skills with contextual policy search", AAAI 2013, Section 3) improves it from
episodes ``(y_i, w_i, R_i)``:

1. Weights ``p_i ~ exp((R_i - V(s_i)) / eta)`` from the dual of
   ``max E[R]`` s.t. ``KL(p || q) <= epsilon`` with the context marginal kept
   (``E_p[phi(s)] = E_q[phi(s)]``, baseline ``V(s) = theta^T phi(s)``):
   ``g(eta, theta) = eta epsilon + theta^T mean(phi) +
   eta log mean_i exp((R_i - theta^T phi_i) / eta)``, convex, minimised by L-BFGS.
2. The weighted maximum-likelihood fit of the linear-Gaussian policy:
   ``[mu^0, K_w] = argmin sum_i p_i ||w_i - mu^0 - K_w s_hat_i||^2`` (weighted least
   squares) and ``Sigma = sum_i p_i r_i r_i^T / Z`` with ``Z = 1 - sum_i p_i^2``
   (Kupcsik's bias-corrected normaliser; ``Z = 1`` is the plain ML estimate).

The update is written back into the model without changing its layout: ``mu^0``
into ``prior.mean``, ``K_w`` as is, and the covariance at the policy's ``xi`` by
shifting the xi terms (``Lambda_0`` when the model has an intercept, otherwise every
``Lambda_p`` by ``Delta / sum_p xi_p``) so that Eq. 13 at that ``xi`` equals the new
``Sigma``, which is PSD. Note that the context is measured from the prior mean at the
exploration times, so the update moves that origin by ``Phi_tp^T (mu^0' - mu^0)``
(:attr:`REPSStep.origin_shift`). For a policy that pins its via-points (``xi = 1``)
every sample passes through its context up to the policy's own spread there, and so
does the fitted mean: the shift stays within that spread (the planar recipe's model
has a via-point standard deviation of ~4e-4 against a prior one of ~0.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ._linalg import symmetrize
from .contextual import ContextualProMP, _lstsq, polynomial_features

__all__ = ["ContextualREPS", "REPSStep", "reps_weights", "set_covariance", "weighted_update"]


@dataclass
class REPSStep:
    """What one policy update did.

    weights: the normalised sample weights ``p (N,)``; eta, theta: the dual solution;
    kl: ``KL(p || uniform)`` (``<= epsilon``); ess: the effective sample size
    ``1 / sum p^2``; origin_shift: the move of the context origin ``(P, d)``;
    reward: the mean reward of the episodes.
    """

    weights: Tensor
    eta: float
    theta: Tensor
    kl: float
    ess: float
    origin_shift: Tensor
    reward: float


def reps_weights(reward: Tensor, features: Tensor | None = None, epsilon: float = 0.5,
                 max_iter: int = 200) -> tuple[Tensor, float, Tensor]:
    """Contextual REPS sample weights (Kupcsik et al. 2013, Eqs. 4-6).

    reward ``(N,)``, features ``phi(s_i) (N, F)`` of the baseline (None: a constant
    baseline, i.e. episodic REPS), ``epsilon > 0`` the KL bound. Returns the
    normalised weights ``(N,)``, ``eta`` and ``theta (F,)``. The rewards are centred and
    scaled internally (the solution is invariant to that); the dual is minimised over
    ``(log eta, theta)`` by L-BFGS.
    """
    if not isinstance(reward, Tensor) or reward.ndim != 1 or reward.numel() < 2:
        raise ValueError(f"reward must be a tensor (N,) with N >= 2, got "
                         f"{tuple(reward.shape) if isinstance(reward, Tensor) else reward!r}")
    if not reward.is_floating_point() or not torch.isfinite(reward).all():
        raise ValueError("reward must be finite floating-point values")
    if not (epsilon > 0 and math.isfinite(epsilon)):
        raise ValueError(f"epsilon must be positive and finite, got {epsilon!r}")
    n = reward.numel()
    dtype, device = reward.dtype, reward.device
    if features is None:
        features = torch.zeros(n, 0, dtype=dtype, device=device)
    if features.ndim != 2 or features.shape[0] != n:
        raise ValueError(f"features must have shape ({n}, F), got {tuple(features.shape)}")
    reward = reward.detach()
    scale = reward.std().clamp_min(torch.finfo(dtype).tiny)
    r = (reward - reward.mean()) / scale
    # centred features: theta's constant part cancels in the softmax
    phi = features.detach() - features.detach().mean(0)
    log_eta = torch.zeros((), dtype=dtype, device=device, requires_grad=True)
    theta = torch.zeros(phi.shape[1], dtype=dtype, device=device, requires_grad=True)
    opt = torch.optim.LBFGS([log_eta, theta], max_iter=max_iter, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-14)
    log_n = math.log(n)

    def dual() -> Tensor:
        eta = log_eta.exp()
        # mean(phi) = 0 after centring
        return eta * epsilon + eta * (torch.logsumexp((r - phi @ theta) / eta, 0) - log_n)

    def closure() -> Tensor:
        opt.zero_grad()
        loss = dual()
        loss.backward()
        return loss

    for _ in range(5):  # L-BFGS restarts until the dual no longer moves
        with torch.no_grad():
            before = float(dual())
        opt.step(closure)
        with torch.no_grad():
            after = float(dual())
        if abs(before - after) <= 1e-12 * max(1.0, abs(before)):
            break
    with torch.no_grad():
        eta = log_eta.exp()
        weights = torch.softmax((r - phi @ theta) / eta, 0)
    return weights, float(eta * scale), theta.detach() * scale


def weighted_update(model: ContextualProMP, y: Tensor, w: Tensor, weights: Tensor,
                    xi: Tensor | None = None, unbiased: bool = True,
                    cov_reg: float = 0.0) -> Tensor:
    """Weighted maximum-likelihood update of a contextual ProMP, in place.

    y ``(N, P, d)`` contexts (targets at the exploration points), w ``(N, n)`` the
    episodes' weights, weights ``(N,)`` non-negative sample weights (normalised here),
    xi ``(P,)`` the policy's precision ratios (default ones). Fits
    ``w ~ N(mu^0 + K_w s_hat(y), Sigma)`` by weighted least squares and the weighted
    residual covariance (``unbiased``: Kupcsik's normaliser ``1 - sum p^2``), plus
    ``cov_reg I``, and writes it into the model (see the module docstring). Returns the
    move of the context origin ``(P, d)``.
    """
    if not isinstance(model, ContextualProMP):
        raise TypeError(f"model must be a ContextualProMP, got {type(model).__name__}")
    prior = model.prior
    y, xi, _ = model._inputs(y, xi)
    if xi.shape != (model.n_points,):
        raise ValueError(f"xi must be one precision per exploration point "
                         f"({model.n_points},), got {tuple(xi.shape)}")
    w = prior._tensor(w, "w")
    weights = prior._tensor(weights, "weights")
    n = y.shape[0] if y.ndim == 3 else -1
    if y.ndim != 3 or w.shape != (n, prior.n_weights) or weights.shape != (n,):
        raise ValueError(f"y (N, P, d), w (N, {prior.n_weights}) and weights (N,) must agree, "
                         f"got {tuple(y.shape)}, {tuple(w.shape)} and {tuple(weights.shape)}")
    if (weights < 0).any() or not weights.sum() > 0:
        raise ValueError("weights must be non-negative and not all zero")
    if not (cov_reg >= 0 and math.isfinite(cov_reg)):
        raise ValueError(f"cov_reg must be finite and >= 0, got {cov_reg!r}")
    p = weights / weights.sum()
    feats = polynomial_features(model.context(y), model.degree)  # (N, F)
    design = torch.cat([torch.ones_like(feats[:, :1]), feats], 1)  # (N, 1 + F)
    sq = p.sqrt().unsqueeze(-1)
    coef = _lstsq(sq * design, sq * w)  # (1 + F, n)
    resid = w - design @ coef
    z = 1.0 - p.square().sum() if unbiased else torch.ones_like(p[0])
    if unbiased and not z > 0:
        raise ValueError("the unbiased covariance needs at least two samples of non-zero "
                         "weight")
    cov = symmetrize((resid * p.unsqueeze(-1)).mT @ resid / z)
    if cov_reg:
        cov = cov + cov_reg * torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    with torch.no_grad():
        old_origin = prior.mean_trajectory(model.explore_t)
        prior.mean.copy_(coef[0])
        model.K_w.copy_(coef[1:].mT)
        set_covariance(model, cov, xi)  # Eq. 13 at xi with the new K_w
        return prior.mean_trajectory(model.explore_t) - old_origin


@torch.no_grad()
def set_covariance(model: ContextualProMP, cov: Tensor, xi: Tensor | None = None) -> None:
    """Make Eq. 13 at ``xi (P,)`` (default ones) equal ``cov (n, n)``, in place, by
    shifting the xi terms (``Lambda_0`` with an intercept, else every ``Lambda_p`` by
    ``Delta / sum_p xi_p``); e.g. ``set_covariance(m, 0.05 * m.cov_of(xi), xi)`` sets
    the exploration magnitude of policy search."""
    prior = model.prior
    if xi is None:
        xi = torch.ones(model.n_points, dtype=prior.dtype, device=prior.device)
    xi = prior._tensor(xi, "xi")
    cov = prior._tensor(cov, "cov")
    if cov.shape != (prior.n_weights,) * 2 or xi.shape != (model.n_points,):
        raise ValueError(f"cov must be ({prior.n_weights}, {prior.n_weights}) and xi "
                         f"({model.n_points},), got {tuple(cov.shape)} and {tuple(xi.shape)}")
    delta = symmetrize(cov) - model.cov_of(xi)
    terms = model._cov_terms().clone()
    if model.intercept:
        terms[0] += delta
    else:
        terms += delta / xi.sum()
    model._set_cov_terms(terms)


class ContextualREPS:
    """Contextual REPS over a :class:`ContextualProMP` (Kupcsik et al. 2013).

    Parameters
    ----------
    model:
        The contextual ProMP, updated in place by :meth:`update`.
    epsilon:
        KL bound between successive sample weightings.
    xi:
        The policy's precision ratios ``(P,)`` (default ones: hard via-points).
    baseline_degree:
        Degree of the polynomial context features of the baseline ``V(s)``.
    unbiased, cov_reg:
        See :func:`weighted_update`.

    Use: ``w = reps.sample(y, gen)``, run the episodes, ``reps.update(y, w, reward)``.
    """

    def __init__(self, model: ContextualProMP, epsilon: float = 0.5, xi: Tensor | None = None,
                 baseline_degree: int = 2, unbiased: bool = True, cov_reg: float = 0.0) -> None:
        if not isinstance(model, ContextualProMP):
            raise TypeError(f"model must be a ContextualProMP, got {type(model).__name__}")
        if not (epsilon > 0 and math.isfinite(epsilon)):
            raise ValueError(f"epsilon must be positive and finite, got {epsilon!r}")
        self.model, self.epsilon = model, float(epsilon)
        prior = model.prior
        self.xi = (torch.ones(model.n_points, dtype=prior.dtype, device=prior.device)
                   if xi is None else prior._tensor(xi, "xi"))
        self.baseline_degree = baseline_degree
        self.unbiased, self.cov_reg = unbiased, cov_reg

    def policy(self, y: Tensor):
        """The policy's ProMPs for contexts ``y (N, P, d)``: batch shape ``(N,)``."""
        with torch.no_grad():
            return self.model(y, self.xi)

    def sample(self, y: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """One weight sample per context: ``y (N, P, d)`` -> ``w (N, n)``."""
        return self.policy(y).rsample_weights(generator=generator)

    def update(self, y: Tensor, w: Tensor, reward: Tensor) -> REPSStep:
        """One contextual REPS step from episodes ``y (N, P, d)``, ``w (N, n)``,
        ``reward (N,)``; updates the model in place."""
        feats = polynomial_features(self.model.context(y), self.baseline_degree)
        reward = self.model.prior._tensor(reward, "reward")
        weights, eta, theta = reps_weights(reward, feats, self.epsilon)
        shift = weighted_update(self.model, y, w, weights, self.xi, self.unbiased, self.cov_reg)
        kl = float(torch.xlogy(weights, weights * weights.numel()).sum())
        return REPSStep(weights, eta, theta, kl, float(1.0 / weights.square().sum()), shift,
                        float(reward.mean()))

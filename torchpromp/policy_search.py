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

The context is measured from the prior mean at the exploration times,
``s = y - Phi_tp^T mu^0``, so ``mu^0`` is both the intercept of the mean map and its
context origin. An unconstrained fit of the intercept would move the origin under the
fitted ``K_w``, and the model's mean map would then differ from the fit (for ``xi < 1``
by far more than the policy's spread, and the error compounds over iterations). The
fit is therefore constrained to keep the origin, ``Phi_tp^T mu^0' = Phi_tp^T mu^0``:
the weighted maximum-likelihood estimate among the maps the model can hold with its
origin where it is (a closed form, :func:`_origin_keeping_fit`). Afterwards ``model.mean_of(y)`` is
exactly the fitted map, for every ``xi``. For a policy that pins its via-points
(``xi = 1``) the unconstrained fit keeps the origin anyway, up to the policy's spread
there, so the constraint costs nothing; with ``xi < 1`` what the policy does at the
exploration times for the origin context stays fixed, and everything else (the
weights outside ``range(Phi_tp)``, ``K_w``, the covariance) is learnt.

The update is written back without changing the model's layout: ``mu^0`` into
``prior.mean``, ``K_w`` as is, and the covariance at the policy's ``xi`` by shifting
the xi terms (``Lambda_0`` when the model has an intercept, otherwise every
``Lambda_p`` by ``Delta / sum_p xi_p``) so that Eq. 13 at that ``xi`` equals the new
``Sigma``, which is PSD.

Degenerate samples are refused rather than fitted: ``epsilon >= log N`` (the KL bound
then admits all the weight on one sample), fewer samples than baseline features plus
two (the baseline interpolates the rewards and ``eta -> 0``), fewer samples than
regression columns plus one (the fit interpolates the samples, zero covariance),
non-finite inputs, a non-PSD covariance. An effective sample size below the number of
regression columns gives a warning. Against the gradual collapse of exploration
(the ML covariance shrinks as the rewards sharpen), ``ContextualREPS(cov_floor=c)``
keeps the covariance above ``c`` times the one it started from
(:func:`covariance_floor`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from ._linalg import check_finite, check_psd, psd_repair, robust_cholesky, symmetrize
from .contextual import ContextualProMP, _lstsq, polynomial_features

__all__ = ["ContextualREPS", "REPSStep", "covariance_floor", "reps_weights", "set_covariance",
           "weighted_update"]


@dataclass
class REPSStep:
    """What one policy update did.

    weights: the normalised sample weights ``p (N,)``; eta, theta: the dual solution;
    kl: ``KL(p || uniform)`` (``<= epsilon``); ess: the effective sample size
    ``1 / sum p^2``; origin_shift: the move of the context origin ``(P, d)`` (zero up
    to round-off: the update keeps it); reward: the mean reward of the episodes (the
    sampled policy's, exploration included: see :meth:`ContextualREPS.mean` for the
    mean policy).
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
    baseline, i.e. episodic REPS), ``0 < epsilon < log N`` the KL bound (at ``log N``
    every weighting, one sample alone included, meets it). Needs ``N >= F + 3`` samples:
    with fewer the baseline (``F`` features and a constant) can fit every reward, and
    the dual drives ``eta`` to 0. Returns the normalised weights ``(N,)``, ``eta`` and
    ``theta (F,)``. The rewards are centred and scaled internally (the solution is
    invariant to that; they may span any finite range). Rewards that the baseline
    explains exactly (constant ones, say) give uniform weights, ``eta = inf``. The dual
    is minimised over ``(log eta, theta)`` by L-BFGS.
    """
    if not isinstance(reward, Tensor) or reward.ndim != 1 or reward.numel() < 2:
        raise ValueError(f"reward must be a tensor (N,) with N >= 2, got "
                         f"{tuple(reward.shape) if isinstance(reward, Tensor) else reward!r}")
    if not reward.is_floating_point() or not torch.isfinite(reward).all():
        raise ValueError("reward must be finite floating-point values")
    n = reward.numel()
    if not (epsilon > 0 and math.isfinite(epsilon)):
        raise ValueError(f"epsilon must be positive and finite, got {epsilon!r}")
    if epsilon >= math.log(n):
        raise ValueError(f"epsilon must be below log N = {math.log(n):.3g} for N = {n} "
                         f"samples, got {epsilon!r}: at log N the bound admits putting all "
                         "the weight on one sample")
    dtype, device = reward.dtype, reward.device
    if features is None:
        features = torch.zeros(n, 0, dtype=dtype, device=device)
    if not isinstance(features, Tensor) or features.ndim != 2 or features.shape[0] != n:
        raise ValueError(f"features must have shape ({n}, F), got "
                         f"{tuple(getattr(features, 'shape', ())) or features!r}")
    check_finite(features, "features")
    if n < features.shape[1] + 3:
        raise ValueError(f"reward: N = {n} samples for a baseline of {features.shape[1]} "
                         f"features and a constant: needs N >= F + 3 = "
                         f"{features.shape[1] + 3} (with fewer the baseline fits every "
                         "reward and eta goes to 0)")
    reward = reward.detach()
    # centre and scale in two steps: reward.std() of values ~1e300 overflows
    top = reward.abs().amax().clamp_min(torch.finfo(dtype).tiny)
    r = reward / top
    r = r - r.mean()
    unit = r.std()
    r = r / unit.clamp_min(torch.finfo(dtype).tiny)
    scale = unit * top  # the rewards' std (inf past the float range)
    # centred features: theta's constant part cancels in the softmax
    phi = features.detach() - features.detach().mean(0)
    fit = _lstsq(phi, r[:, None])[:, 0] if phi.shape[1] else phi.new_zeros(0)
    if not float((r - phi @ fit).abs().amax()) > 1e-9:
        # the baseline explains every reward (constant rewards, say): nothing to prefer
        return torch.full_like(r, 1.0 / n), math.inf, fit * scale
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
                    cov_reg: float = 0.0, min_cov: Tensor | None = None) -> Tensor:
    """Weighted maximum-likelihood update of a contextual ProMP, in place.

    y ``(N, P, d)`` contexts (targets at the exploration points), w ``(N, n)`` the
    episodes' weights, weights ``(N,)`` non-negative sample weights (normalised here),
    xi ``(P,)`` the policy's precision ratios (default ones). Fits
    ``w ~ N(mu^0 + K_w s_hat(y), Sigma)`` by weighted least squares with the context
    origin kept (``Phi_tp^T mu^0`` unchanged, see the module docstring) and the weighted
    residual covariance (``unbiased``: Kupcsik's normaliser ``1 - sum p^2``), plus
    ``cov_reg I``, kept above ``min_cov (n, n)`` in the Loewner order when given
    (:func:`covariance_floor`), and writes it into the model: afterwards
    ``model.mean_of(y)`` is the fitted mean map and ``model.cov_of(xi)`` the fitted
    covariance. Needs more samples than regression columns (``N > 1 + F``; with fewer
    the fit interpolates the samples and the covariance is zero). Returns the move of
    the context origin ``(P, d)`` (zero up to round-off).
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
    if n <= design.shape[1]:
        raise ValueError(f"the update needs more samples than regression columns: N = {n} "
                         f"<= 1 + F = {design.shape[1]} (the fit would interpolate the "
                         "samples and leave a zero covariance); use more episodes or a "
                         "lower degree")
    ess = float(1.0 / p.square().sum())
    if ess <= design.shape[1]:
        warnings.warn(f"the sample weights have an effective sample size of {ess:.1f} for "
                      f"{design.shape[1]} regression columns: the covariance collapses onto "
                      "a few samples (lower epsilon, use more episodes, or set a covariance "
                      "floor)", RuntimeWarning, stacklevel=2)
    origin = prior.mean_trajectory(model.explore_t)  # (P, d)
    coef = _origin_keeping_fit(design, w, p, prior._rows(model.explore_t, "position")[:, 0],
                               origin, prior.mean.detach())
    resid = w - design @ coef
    z = 1.0 - p.square().sum() if unbiased else torch.ones_like(p[0])
    if unbiased and not z > 0:
        raise ValueError("the unbiased covariance needs at least two samples of non-zero "
                         "weight")
    cov = symmetrize((resid * p.unsqueeze(-1)).mT @ resid / z)
    if cov_reg:
        cov = cov + cov_reg * torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    if min_cov is not None:
        cov = covariance_floor(cov, prior._tensor(min_cov, "min_cov"))
    with torch.no_grad():
        prior.mean.copy_(coef[0])
        model.K_w.copy_(coef[1:].mT)
        set_covariance(model, cov, xi)  # Eq. 13 at xi with the new K_w
        return prior.mean_trajectory(model.explore_t) - origin


def _origin_keeping_fit(design: Tensor, w: Tensor, p: Tensor, phi: Tensor, origin: Tensor,
                        mean: Tensor) -> Tensor:
    """Weighted maximum likelihood of ``w_i ~ N(beta^T x_i, Sigma)`` over
    ``beta (1 + F, n)`` and ``Sigma`` subject to ``H beta_0 = origin``; returns ``beta``.

    design ``x (N, 1 + F)`` (first column ones), w ``(N, n)``, p ``(N,)`` normalised,
    phi the basis rows ``(P, Nf)`` of ``H`` (DoF-major: ``H w = (w.view(d, Nf) @
    phi^T)^T``), origin ``(P, d)``, mean ``mu^0 (n,)`` (a point with ``H mu^0 = origin``,
    for accuracy).

    Closed form: from the unconstrained weighted least squares ``beta_u`` with residual
    covariance ``S = sum_i p_i r_i r_i^T``, every feasible ``beta = beta_u - v delta^T``
    with ``v = G^-1 e_0 / (e_0^T G^-1 e_0)`` (``G = X^T P X``; ``v = [1; u]``, ``u`` the
    weighted regression of ``-1`` on the features) and ``H delta = H beta_u,0 - origin``
    is optimal for some ``delta``, its residual covariance is ``S + delta delta^T /
    (v^T G v)`` (the cross term vanishes, the residuals are P-orthogonal to the design),
    and maximising the likelihood means minimising ``delta^T S^-1 delta``:
    ``delta = S H^T (H S H^T)^-1 (H beta_u,0 - origin)``, the intercept moved back to the
    origin along the directions in which the samples spread.
    """
    sq = p.sqrt().unsqueeze(-1)
    n_pts, d = origin.shape
    # fit the offsets from mu^0 (the same solution; the intercept is then O(spread))
    coef = _lstsq(sq * design, sq * (w - mean))  # (1 + F, n)
    resid = sq * (w - mean - design @ coef)
    s = resid.mT @ resid  # (n, n)
    u = _lstsq(sq * design[:, 1:], -sq)[:, 0]  # (F,)
    v = torch.cat([torch.ones_like(u[:1]), u])  # (1 + F,)
    # H beta_0 - origin = H (beta_0 - mu^0): (P, d)
    miss = (coef[0].view(d, -1) @ phi.mT).mT
    # S H^T: (n, d, Nf), (P, Nf) -> (n, P, d); H S H^T (P d, P d)
    sh = torch.einsum("ajf,pf->apj", s.view(-1, d, phi.shape[-1]), phi)
    hsh = torch.einsum("kfpj,qf->qkpj", sh.view(d, -1, n_pts, d), phi)
    hsh = hsh.reshape(n_pts * d, n_pts * d)
    x = torch.cholesky_solve(miss.reshape(-1, 1), robust_cholesky(hsh, "H S H^T"))
    delta = sh.reshape(s.shape[0], -1) @ x[:, 0]  # (n,)
    coef = coef - v[:, None] * delta
    coef[0] += mean
    return coef


@torch.no_grad()
def set_covariance(model: ContextualProMP, cov: Tensor, xi: Tensor | None = None) -> None:
    """Make Eq. 13 at ``xi (P,)`` (default ones) equal ``cov (n, n)``, in place, by
    shifting the xi terms (``Lambda_0`` with an intercept, else every ``Lambda_p`` by
    ``Delta / sum_p xi_p``); e.g. ``set_covariance(m, 0.05 * m(y, xi).cov[0], xi)`` sets
    the exploration magnitude of policy search. ``cov`` must be PSD (``m.cov_of(xi)``
    need not be: ``m(y, xi).cov`` is its PSD repair)."""
    prior = model.prior
    if xi is None:
        xi = torch.ones(model.n_points, dtype=prior.dtype, device=prior.device)
    xi = prior._tensor(xi, "xi")
    cov = prior._tensor(cov, "cov")
    if cov.shape != (prior.n_weights,) * 2 or xi.shape != (model.n_points,):
        raise ValueError(f"cov must be ({prior.n_weights}, {prior.n_weights}) and xi "
                         f"({model.n_points},), got {tuple(cov.shape)} and {tuple(xi.shape)}")
    if prior._checks:
        check_psd(cov, "cov")
    delta = symmetrize(cov) - model.cov_of(xi)
    terms = model._cov_terms().clone()
    if model.intercept:
        terms[0] += delta
    else:
        terms += delta / xi.sum()
    model._set_cov_terms(terms)


def covariance_floor(cov: Tensor, floor: Tensor) -> Tensor:
    """The covariance ``cov (n, n)`` raised to ``floor (n, n)`` in the Loewner order:
    with ``floor = L L^T``, the eigenvalues of ``L^-1 cov L^-T`` below 1 are raised to
    1, so the result is ``>= floor`` and ``>= cov`` and equals ``cov`` where it already
    exceeds the floor. Directions in which ``floor`` is (nearly) zero are left alone."""
    chol = robust_cholesky(floor, "min_cov")
    m = torch.linalg.solve_triangular(chol, torch.linalg.solve_triangular(
        chol, cov, upper=False).mT, upper=False)  # L^-1 cov L^-T
    evals, evecs = torch.linalg.eigh(symmetrize(m))
    lv = chol @ evecs
    return symmetrize((lv * evals.clamp_min(1.0)) @ lv.mT)


class ContextualREPS:
    """Contextual REPS over a :class:`ContextualProMP` (Kupcsik et al. 2013).

    Parameters
    ----------
    model:
        The contextual ProMP, updated in place by :meth:`update`.
    epsilon:
        KL bound between successive sample weightings, ``0 < epsilon < log N``.
    xi:
        The policy's precision ratios ``(P,)`` (default ones: hard via-points).
    baseline_degree:
        Degree of the polynomial context features of the baseline ``V(s)``.
    unbiased, cov_reg:
        See :func:`weighted_update`.
    cov_floor:
        Keep exploring: every update's covariance stays above ``cov_floor`` times the
        policy covariance at construction (``model.cov_of(xi)``), in the Loewner order
        (:func:`covariance_floor`); 0 (default) is plain REPS, whose ML covariance
        shrinks as the weights sharpen. Directions the initial policy pins stay pinned.

    Use: ``w = reps.sample(y, gen)``, run the episodes, ``reps.update(y, w, reward)``.
    """

    def __init__(self, model: ContextualProMP, epsilon: float = 0.5, xi: Tensor | None = None,
                 baseline_degree: int = 2, unbiased: bool = True, cov_reg: float = 0.0,
                 cov_floor: float = 0.0) -> None:
        if not isinstance(model, ContextualProMP):
            raise TypeError(f"model must be a ContextualProMP, got {type(model).__name__}")
        if not (epsilon > 0 and math.isfinite(epsilon)):
            raise ValueError(f"epsilon must be positive and finite, got {epsilon!r}")
        if not (cov_floor >= 0 and math.isfinite(cov_floor)):
            raise ValueError(f"cov_floor must be finite and >= 0, got {cov_floor!r}")
        self.model, self.epsilon = model, float(epsilon)
        prior = model.prior
        self.xi = (torch.ones(model.n_points, dtype=prior.dtype, device=prior.device)
                   if xi is None else prior._tensor(xi, "xi"))
        if self.xi.shape != (model.n_points,):
            raise ValueError(f"xi must be one precision per exploration point "
                             f"({model.n_points},), got {tuple(self.xi.shape)}")
        self.baseline_degree = baseline_degree
        self.unbiased, self.cov_reg = unbiased, cov_reg
        self.min_cov = None
        if cov_floor > 0:
            with torch.no_grad():
                self.min_cov = cov_floor * psd_repair(model.cov_of(self.xi))[0]

    def policy(self, y: Tensor):
        """The policy's ProMPs for contexts ``y (N, P, d)``: batch shape ``(N,)``."""
        with torch.no_grad():
            return self.model(y, self.xi)

    def sample(self, y: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """One weight sample per context: ``y (N, P, d)`` -> ``w (N, n)``."""
        return self.policy(y).rsample_weights(generator=generator)

    def mean(self, y: Tensor) -> Tensor:
        """The policy's mean weights ``mu(y) (N, n)`` for contexts ``y (N, P, d)``: what
        the learnt policy does without exploration."""
        with torch.no_grad():
            return self.model.mean_of(y)

    def update(self, y: Tensor, w: Tensor, reward: Tensor) -> REPSStep:
        """One contextual REPS step from episodes ``y (N, P, d)``, ``w (N, n)``,
        ``reward (N,)``; updates the model in place."""
        feats = polynomial_features(self.model.context(y), self.baseline_degree)
        reward = self.model.prior._tensor(reward, "reward")
        weights, eta, theta = reps_weights(reward, feats, self.epsilon)
        shift = weighted_update(self.model, y, w, weights, self.xi, self.unbiased, self.cov_reg,
                                self.min_cov)
        kl = float(torch.xlogy(weights, weights * weights.numel()).sum())
        return REPSStep(weights, eta, theta, kl, float(1.0 / weights.square().sum()), shift,
                        float(reward.mean()))

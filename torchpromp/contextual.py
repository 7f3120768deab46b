"""Demonstration-free contextual ProMPs (paper Sections III-B, III-C, Algorithm 3).

The model maps the context ``s`` (offsets of the exploration via-points from the
prior mean) and the precision ratios ``xi`` to a ProMP:

    mu(s)       = mu^0 + K_w s_hat                                   (Eq. 11)
    Sigma(s,xi) = Sigma^0 + K_w Sigma_s K_w^T + sum_p xi_p Lambda_p  (Eq. 13)

``s_hat`` stacks ``s_p, s_p^2, ..., s_p^alpha`` for every exploration point p.
``K_w`` (Eq. 12) and ``Lambda_p`` (Eqs. 14-15, with the printed
``Sigma^k - Sigma^1`` read as ``Sigma^k - Sigma^0``) are fitted by least squares
to synthetic conditioned ProMPs.

How the fit stays cheap: every synthetic ProMP conditions the same prior at the
same times, so with ``U = c Sigma^0 H^T`` (``c = 1`` for exact joint
conditioning, ``1/P`` for the paper's product of the P independently
conditioned ProMPs, see :meth:`ProMP.condition`) each sample is

    mu^k    = mu^0 + U A_k^-1 s^k,    Sigma^k = c Sigma^0 - U A_k^-1 U^T,
    A_k     = c H Sigma^0 H^T + blockdiag_p(lambda_kp^2 H_p Sigma^0 H_p^T),

and only the ``(P d) x (P d)`` matrices ``A_k`` differ between samples. For P = 1
this is the simplified Eq. 9, ``mu^k = mu^0 + xi G s``. The least-squares right-
hand sides of Eq. 14 then reduce to running sums of ``xi_kp A_k^-1``: the fit
streams over samples in chunks in ``O(P n^2)`` memory and never forms an
``N x n^2`` matrix.
"""

from __future__ import annotations

import copy
import math
import warnings

import torch
from torch import Tensor, nn

from ._linalg import check_finite, gaussian_kl, psd_repair, robust_cholesky, symmetrize
from .divergence import kl_divergence, trajectory_whitener, whiten_gaussian
from .promp import ProMP
from .synthetic import SyntheticData, _explore_times, synthesize

__all__ = ["ContextualProMP", "SyntheticData", "polynomial_features", "synthesize"]


def _check_degree(degree) -> None:
    if isinstance(degree, bool) or not isinstance(degree, int) or degree < 1:
        raise ValueError(f"degree must be an int >= 1, got {degree!r}")


def polynomial_features(s: Tensor, degree: int) -> Tensor:
    """``s_hat``: ``s (*Q, P, d)`` -> ``(*Q, P * degree * d)``, ordered
    ``[s_1, s_1^2, ..., s_1^alpha, s_2, ...]`` (Algorithm 3, lines 4-5)."""
    _check_degree(degree)
    powers = torch.stack([s**k for k in range(1, degree + 1)], dim=-2)  # (*Q, P, alpha, d)
    return powers.flatten(-3)


# ------------------------------------------------------------------------ model
class ContextualProMP(nn.Module):
    r"""Contextual ProMP ``(s, xi) -> N(mu(s), Sigma(s, xi))`` (Eqs. 11 and 13).

    Build it with :meth:`fit_synthetic` (closed form, Algorithm 3), refine or fit
    it by gradient (:meth:`fit_autograd`, :meth:`fit_demonstrations`), and call it
    with via-point targets at the exploration times: ``ctx(y (*Q, P, d),
    xi (*Q, P) | None) -> ProMP`` with batch shape ``Q``.

    What trains: the fitted ``K_w (n, F)`` and ``Lambda (P, n, n)`` (and
    ``Lambda_0``) are buffers by default, so ``parameters()`` of a fitted model (and of
    a policy that holds one) is empty and an optimiser of the surrounding network
    leaves the fit alone. ``trainable=True`` (constructor, :meth:`fit_synthetic`) or
    :meth:`set_trainable` makes them ``nn.Parameter``\ s; :meth:`fit_autograd` and
    :meth:`fit_demonstrations` leave them trainable (a model fitted by gradient is
    meant to be trained on). Either way the model is differentiable in its inputs
    (a network that produces the context), and ``state_dict`` holds the same keys.
    The prior, the exploration times and ``Sigma_s`` are buffers / submodules.

    ``intercept=True`` (not in the paper) adds a constant term ``Lambda_0 (n, n)``
    to Eq. 13, ``Sigma^0 + K_w Sigma_s K_w^T + Lambda_0 + sum_p xi_p Lambda_p``, and
    fits it with the others. The conditioned covariance is affine in xi (exactly so
    for one exploration point), so the paper's intercept-free model cannot represent
    it once xi varies; with the intercept it can (see ``scripts/context_accuracy.py``).
    Without it, ``Lambda_0`` is ``None`` (like ``nn.Linear(bias=False)``).

    Every covariance handed out is PSD: where the linear-in-xi model leaves the
    PSD cone it is projected back (negative eigenvalues clipped), and
    :attr:`psd_repairs` / :attr:`evaluations` count how often that happened.
    """

    explore_t: Tensor
    feature_cov: Tensor

    def __init__(self, prior: ProMP, explore_t, degree: int = 3, combine: str = "product",
                 sigma_lambda: float = 0.0, intercept: bool = False,
                 trainable: bool = False) -> None:
        super().__init__()
        _check_degree(degree)
        if combine not in ("product", "exact"):
            raise ValueError(f"combine must be 'product' or 'exact', got {combine!r}")
        if prior.batch_shape != torch.Size([]):
            raise ValueError("prior must be a single ProMP, got batch_shape "
                             f"{tuple(prior.batch_shape)}")
        t = _explore_times(prior, explore_t)
        # the model owns a copy: loading a state_dict must not write into the caller's prior
        noise = None if prior.noise_cov is None else prior.noise_cov.detach().clone()
        self.prior = ProMP(prior.mean.detach().clone(), prior.cov.detach().clone(),
                           copy.deepcopy(prior.basis), prior.duration, noise, validate=False)
        self.degree = degree
        self.combine = combine
        self.sigma_lambda = float(sigma_lambda)
        n, n_p, d = prior.n_weights, t.numel(), prior.n_dof
        f = n_p * degree * d
        self.register_buffer("explore_t", t)
        self.register_buffer("feature_cov", torch.zeros(f, f, dtype=prior.dtype,
                                                        device=prior.device))
        self.intercept = bool(intercept)
        like = dict(dtype=prior.dtype, device=prior.device)
        self.register_buffer("K_w", torch.zeros(n, f, **like))
        self.register_buffer("Lambda", torch.zeros(n_p, n, n, **like))
        self.register_buffer("Lambda_0", torch.zeros(n, n, **like) if self.intercept else None)
        self.set_trainable(trainable)
        self.psd_repairs = 0
        self.evaluations = 0

    def set_trainable(self, trainable: bool = True) -> ContextualProMP:
        """Hold ``K_w``, ``Lambda`` (and ``Lambda_0``) as ``nn.Parameter`` objects (``True``:
        ``parameters()`` yields them) or as buffers (``False``); values and
        ``state_dict`` keys are unchanged. Returns ``self``."""
        if not isinstance(trainable, bool):
            raise TypeError(f"trainable must be a bool, got {trainable!r}")
        for name in ("K_w", "Lambda", "Lambda_0"):
            x = getattr(self, name)
            delattr(self, name)
            if x is None:
                self.register_buffer(name, None)
            elif trainable:
                self.register_parameter(name, nn.Parameter(x.detach()))
            else:
                self.register_buffer(name, x.detach())
        return self

    @property
    def trainable(self) -> bool:
        """Whether the fitted terms are parameters (see :meth:`set_trainable`)."""
        return isinstance(self.K_w, nn.Parameter)

    @property
    def n_points(self) -> int:
        return self.explore_t.numel()

    @property
    def n_dof(self) -> int:
        return self.prior.n_dof

    # ------------------------------------------------------------- evaluation
    def context(self, y: Tensor) -> Tensor:
        """Context ``s = y - Phi_tp^T mu^0``: targets ``(*Q, P, d)`` -> ``(*Q, P, d)``."""
        y = self.prior._tensor(y, "y")
        shape = (self.n_points, self.n_dof)
        if y.ndim < 2 or tuple(y.shape[-2:]) != shape:
            raise ValueError(f"y must have shape (*Q, {shape[0]}, {shape[1]}) (one target per "
                             f"exploration point), got {tuple(y.shape)}")
        return y - self.prior.mean_trajectory(self.explore_t)

    def _inputs(self, y, xi) -> tuple[Tensor, Tensor, torch.Size]:
        """Validated targets ``(*Qy, P, d)``, precision ratios ``(*Qx, P)`` (``(P,)`` ones
        for None) and their broadcast batch shape ``Q``."""
        y = self.prior._tensor(y, "y")
        self.context(y)  # shape check
        if xi is None:
            xi = torch.ones(self.n_points, dtype=self.prior.dtype, device=self.prior.device)
        xi = self.prior._tensor(xi, "xi")
        if xi.ndim == 0 or xi.shape[-1] != self.n_points:
            raise ValueError(f"xi must have shape (*Q, {self.n_points}), got {tuple(xi.shape)}")
        if self.prior._checks and ((xi < torch.finfo(xi.dtype).tiny) | (xi > 1)).any():
            raise ValueError("xi must lie in (0, 1] (xi = 1 / (1 + lambda^2))")
        try:
            batch = torch.broadcast_shapes(y.shape[:-2], xi.shape[:-1])
        except RuntimeError:
            raise ValueError(f"xi has batch shape {tuple(xi.shape[:-1])}, which does not "
                             f"broadcast with y's {tuple(y.shape[:-2])}") from None
        return y, xi, batch

    def mean_of(self, y: Tensor) -> Tensor:
        """``mu(s) = mu^0 + K_w s_hat`` ``(*Q, n)`` (Eq. 11)."""
        s_hat = polynomial_features(self.context(y), self.degree)
        return self.prior.mean + s_hat @ self.K_w.mT

    def cov_of(self, xi: Tensor) -> Tensor:
        """``Sigma^0 + K_w Sigma_s K_w^T (+ Lambda_0) + sum_p xi_p Lambda_p`` ``(*Q, n, n)``
        (Eq. 13), before any PSD repair."""
        base = self.prior.cov + self.K_w @ self.feature_cov @ self.K_w.mT
        terms = torch.einsum("...p,pab->...ab", self._cov_design(xi), self._cov_terms())
        return symmetrize(base + terms)

    def _cov_design(self, xi: Tensor) -> Tensor:
        """The regressors of the covariance terms: ``xi (*Q, P)``, with a leading column
        of ones when the model has an intercept -> ``(*Q, P')``."""
        if not self.intercept:
            return xi
        return torch.cat([torch.ones_like(xi[..., :1]), xi], dim=-1)

    def _cov_terms(self) -> Tensor:
        """``[Lambda_0;] Lambda_1 .. Lambda_P`` stacked ``(P', n, n)``."""
        if self.Lambda_0 is None:
            return self.Lambda
        return torch.cat([self.Lambda_0[None], self.Lambda])

    def _set_cov_terms(self, terms: Tensor) -> None:
        terms = symmetrize(terms)
        if self.Lambda_0 is not None:
            self.Lambda_0.copy_(terms[0])
            terms = terms[1:]
        self.Lambda.copy_(terms)

    def forward(self, y: Tensor, xi: Tensor | None = None) -> ProMP:
        """The contextual ProMP for targets ``y (*Qy, P, d)`` at the exploration times and
        precision ratios ``xi (*Qx, P)`` (default 1: hard via-points); its batch shape is
        ``broadcast(Qy, Qx)``. The covariance depends on ``xi`` only, so it is evaluated
        (and counted in :attr:`evaluations`) once per ``xi``, not once per context."""
        y, xi, batch = self._inputs(y, xi)
        mean = self.mean_of(y)
        cov, repaired = psd_repair(self.cov_of(xi))
        self.psd_repairs += int(repaired.sum())
        self.evaluations += int(repaired.numel())
        n = mean.shape[-1]
        return ProMP(mean.expand(*batch, n), cov.expand(*batch, n, n), self.prior.basis,
                     self.prior.duration, self.prior.noise_cov, validate=False)

    def exact(self, y: Tensor, xi: Tensor | None = None) -> ProMP:
        """The conditioned ProMP the model approximates: the prior conditioned on ``y``
        at the exploration times with ``S*_p = lambda_p^2 Phi^T Sigma^0 Phi``, combined
        like the training data (``combine``)."""
        y, xi, batch = self._inputs(y, xi)
        y, xi = y.expand(*batch, *y.shape[-2:]), xi.expand(*batch, xi.shape[-1])
        _, m0 = self.prior.marginals(self.explore_t, noise=False)  # (P, d, d)
        lam2 = (1.0 / xi - 1.0)[..., None, None]
        cov = None if bool((lam2 == 0).all()) else lam2 * m0
        if not batch:  # one query of P points, spelled (1, P) / (1, P, d): unambiguous
            cov = None if cov is None else cov[None]
            return self.prior.condition(y[None], t=self.explore_t[None], cov=cov,
                                        method=self.combine)[0]
        return self.prior.condition(y, t=self.explore_t, cov=cov, method=self.combine)

    # -------------------------------------------------------------- fitting
    @classmethod
    def fit_synthetic(
        cls,
        prior: ProMP,
        explore_t,
        degree: int = 3,
        n_samples: int = 500,
        sigma_lambda: float = 0.2,
        generator: torch.Generator | None = None,
        combine: str = "product",
        chunk_size: int = 8192,
        intercept: bool = False,
        trainable: bool = False,
    ) -> ContextualProMP:
        """Algorithm 3: synthetic data, then ``K_w`` (Eq. 12) and ``Lambda`` (Eqs. 14-15)
        in closed form, streaming over ``chunk_size`` samples at a time.

        ``combine``: how the exploration points' conditionings are combined, the
        paper's ``"product"`` of independently conditioned ProMPs or ``"exact"``
        joint conditioning. ``intercept``, ``trainable``: see the class docstring (by
        default the fitted terms are buffers: ``parameters()`` is empty)."""
        model = cls(prior, explore_t, degree, combine, sigma_lambda, intercept, trainable)
        data = synthesize(model.prior, model.explore_t, n_samples, sigma_lambda, generator,
                          combine)
        model.fit_closed_form(data, chunk_size)
        return model

    @torch.no_grad()
    def fit_closed_form(self, data: SyntheticData, chunk_size: int = 8192) -> ContextualProMP:
        """Least squares of Eqs. 12 and 14-15 on ``data``; returns ``self``."""
        if not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}")
        self._check_data(data)
        n_features = self.K_w.shape[1]
        if data.n_samples < n_features:
            warnings.warn(f"{data.n_samples} synthetic samples for {n_features} polynomial "
                          "features: K_w is underdetermined (the minimum-norm solution is "
                          "used); use more samples or a lower degree", stacklevel=2)
        # One pass over the samples: the mean coefficients A_k^-1 s^k (Eq. 12) and
        # the running sums of x_kp A_k^-1 (Eq. 14, see below), x_k = xi^k (or [1, xi^k]).
        design = self._cov_design(data.xi)  # (N, P')
        pd = data.u.shape[1]
        coefs = []
        z = torch.zeros(design.shape[1], pd, pd, dtype=data.u.dtype, device=data.u.device)
        for rows, chol, coef in data.chunks(chunk_size):
            coefs.append(coef)
            # A_k^-1 is the small (Pd x Pd) matrix that Sigma^k needs; it is formed
            # from the Cholesky factor, once per sample.
            z += torch.einsum("kp,kab->pab", design[rows], torch.cholesky_inverse(chol))
        coef = torch.cat(coefs)  # (N, Pd)
        s_hat = polynomial_features(data.s, self.degree)  # (N, F)
        # Eq. 12: rows (mu^k - mu^0)^T = coef_k^T U^T, so K_w^T = pinv(S_hat) coef U^T.
        x = _lstsq(s_hat, coef)  # (F, Pd)
        k_w = data.u @ x.mT  # (n, F)
        feature_cov = torch.cov(s_hat.mT).reshape(s_hat.shape[1], s_hat.shape[1])
        # Eq. 14: rows vec(Sigma^k - C)^T regressed on x_k = xi^k (the paper: no
        # intercept) or [1, xi^k], with Sigma^k = c Sigma^0 - U A_k^-1 U^T. Its normal
        # equations need only sum_k x_k x_k^T and sum_k x_kp A_k^-1.
        xtx = design.mT @ design  # (P', P')
        c = self.prior.cov + k_w @ feature_cov @ k_w.mT  # Sigma^0 + K_w Sigma_s K_w^T
        sum_x = design.sum(0)  # (P',)
        xtr = (sum_x[:, None, None] * (data.scale * self.prior.cov - c)
               - data.u @ z @ data.u.mT)  # (P', n, n)
        lam = _lstsq(xtx, xtr.flatten(1)).reshape_as(xtr)
        self.K_w.copy_(k_w)
        self.feature_cov.copy_(feature_cov)
        self._set_cov_terms(lam)
        return self

    def _check_data(self, data: SyntheticData) -> None:
        """Refuse synthetic data made for another prior, other times or another combine."""
        if data.s.shape[1:] != (self.n_points, self.n_dof):
            raise ValueError(f"data has contexts of shape (N, {data.s.shape[1]}, "
                             f"{data.s.shape[2]}), the model expects (N, {self.n_points}, "
                             f"{self.n_dof})")
        if data.combine != self.combine:
            raise ValueError(f"data was combined with {data.combine!r}, the model uses "
                             f"{self.combine!r}")
        if data.s.dtype != self.K_w.dtype or data.s.device != self.K_w.device:
            raise ValueError(f"data is {data.s.dtype} on {data.s.device}, the model "
                             f"{self.K_w.dtype} on {self.K_w.device}")
        if not torch.allclose(data.explore_t, self.explore_t):
            raise ValueError("data was synthesised at other exploration times than the model's")
        prior = data.prior
        if not (torch.allclose(prior.mean, self.prior.mean, rtol=1e-10, atol=0)
                and torch.allclose(prior.cov, self.prior.cov, rtol=1e-10,
                                   atol=1e-12 * self.prior.cov.abs().max().item())
                and torch.allclose(prior.basis.centers, self.prior.basis.centers)):
            raise ValueError("data was synthesised from another prior than the model's")

    def fit_autograd(
        self,
        data: SyntheticData,
        steps: int = 20,
        batch_size: int | None = None,
        objective: str = "lsq",
        t=None,
        noise_std: float = 1e-2,
    ) -> list[float]:
        """Fit ``K_w`` and ``Lambda`` (and ``Lambda_0``) by gradient (L-BFGS) to the
        synthetic conditioned ProMPs ``data``; starts from the current parameters.

        ``objective="lsq"``: the closed form's least-squares objectives, the mean
        squared error of the means plus the mean squared Frobenius error of
        ``Sigma^k - Sigma^0 - K_w Sigma_s K_w^T`` against the xi terms (``K_w``
        detached there, so the optimum is the sequential least-squares solution of
        Eqs. 12-15, :meth:`fit_closed_form`).

        ``objective="kl"``: the mean KL divergence from each synthetic ProMP to the
        model's, between their joint trajectory distributions on the time grid ``t``
        (default: 100 steps over the duration) with i.i.d. observation noise
        ``noise_std`` per DoF (the exact posterior of a hard via-point is singular
        without it). It is computed in weight space: with ``H`` the stacked basis,
        that KL equals the weight-space KL with ``E = noise_std^2 (H^T H)^-1`` added
        to both covariances. The model covariance goes through the PSD repair, whose
        gradient is defined everywhere. It fits mean and covariance jointly and
        penalises a covariance that has to be clipped where the exact one is not
        singular; where the model is exact it has the closed form's optimum. Use it
        to refine the closed form (start from it): the smaller ``noise_std``, the more
        the directions pinned by hard via-points weigh and the stiffer the problem,
        and directions that the repair clips have no gradient.

        The polynomial features and the nearly collinear ``xi`` make either problem
        badly conditioned for first-order methods, so the optimiser works in whitened
        coordinates: ``K_w = K~ L_s^-1`` with ``L_s L_s^T`` the features' Gram
        matrix, and likewise for the xi terms. Uses the first ``batch_size`` samples
        (all by default). Returns the loss before each L-BFGS step and the final loss
        (for ``"lsq"``: the mean stage's, then the covariance stage's). Leaves the
        fitted terms trainable (:meth:`set_trainable`).
        """
        if objective not in ("lsq", "kl"):
            raise ValueError(f"objective must be 'lsq' or 'kl', got {objective!r}")
        if not (noise_std > 0 and math.isfinite(noise_std)):
            raise ValueError(f"noise_std must be finite and > 0, got {noise_std!r}")
        self._check_data(data)
        rows = slice(None) if batch_size is None else slice(0, batch_size)
        mean_k, cov_k = data.materialise(rows)
        s_hat = polynomial_features(data.s[rows], self.degree)
        with torch.no_grad():
            self.feature_cov.copy_(torch.cov(polynomial_features(data.s, self.degree).mT))
        s_white, s_chol = _whiten(s_hat)
        x_white, x_chol = _whiten(self._cov_design(data.xi[rows]))
        k_white, lam_white = self._whitened(s_chol, x_chol)  # from the current parameters
        prior_cov, feature_cov = self.prior.cov, self.feature_cov

        if objective == "lsq":
            # sequential, like Eqs. 12 then 14: the covariance target needs the fitted K_w
            dmu = mean_k - self.prior.mean
            mu_scale = dmu.square().mean().clamp_min(1e-300)
            losses = _minimise([k_white], lambda: (s_white @ k_white.mT - dmu).square().mean()
                               / mu_scale, steps)
            k_w = _unwhiten(k_white.detach(), s_chol)
            target = cov_k - prior_cov - k_w @ feature_cov @ k_w.mT
            cov_scale = target.square().mean().clamp_min(1e-300)
            losses += _minimise([lam_white], lambda: (torch.einsum(
                "kp,pab->kab", x_white, lam_white) - target).square().mean() / cov_scale, steps)
        else:
            # the trajectory-space KL of kl_divergence, with the synthetic side whitened
            # and factorised once
            chol_r, chol_phi = self._whitener(t, noise_std)
            wmean_k, wcov_k = whiten_gaussian(mean_k, cov_k, chol_r, chol_phi)
            chol_k = robust_cholesky(wcov_k, "the synthetic covariances")

            def kl() -> Tensor:
                mean = self.prior.mean + s_white @ k_white.mT
                k_w = _unwhiten(k_white, s_chol)
                cov = (prior_cov + k_w @ feature_cov @ k_w.mT
                       + torch.einsum("kp,pab->kab", x_white, lam_white))
                wmean, wcov = whiten_gaussian(mean, psd_repair(cov)[0], chol_r, chol_phi)
                return gaussian_kl(wmean_k, chol_k, wmean, torch.linalg.cholesky(wcov)).mean()

            losses = _minimise([k_white, lam_white], kl, steps)
        self._set_whitened(k_white, s_chol, lam_white, x_chol)
        self.set_trainable(True)
        return losses

    def trajectory_kl(self, data: SyntheticData, t=None, noise_std: float = 1e-2,
                      batch_size: int | None = None) -> Tensor:
        """KL from each synthetic ProMP to the model's ``(N',)``: the objective of
        ``fit_autograd(objective="kl")``, :func:`torchpromp.kl_divergence` between
        joint trajectory distributions on the grid ``t`` (default: 100 steps over the
        duration) with observation noise ``noise_std`` per DoF, for the first
        ``batch_size`` samples (all by default). Counts no PSD repairs."""
        self._check_data(data)
        if not (noise_std > 0 and math.isfinite(noise_std)):
            raise ValueError(f"noise_std must be finite and > 0, got {noise_std!r}")
        rows = slice(None) if batch_size is None else slice(0, batch_size)
        mean_k, cov_k = data.materialise(rows)
        y = self.prior.mean_trajectory(self.explore_t) + data.s[rows]
        prior = self.prior
        synthetic = ProMP(mean_k, cov_k, prior.basis, prior.duration, validate=False)
        model = ProMP(self.mean_of(y), psd_repair(self.cov_of(data.xi[rows]))[0], prior.basis,
                      prior.duration, validate=False)
        return kl_divergence(synthetic, model, self._grid(t), noise=noise_std**2)

    def _grid(self, t) -> Tensor:
        """The KL's time grid: ``t``, or 100 steps over the duration."""
        if t is None:
            t = torch.linspace(0, 1, 100, dtype=self.prior.dtype, device=self.prior.device)
            t = t * self.prior.duration
        return t

    def _whitener(self, t, noise_std: float) -> tuple[Tensor, Tensor]:
        """The trajectory-space whitening of :func:`torchpromp.kl_divergence` for noise
        ``noise_std^2 I`` on the grid ``t``."""
        return trajectory_whitener(self.prior, None, self._grid(t), noise_std**2)

    def fit_demonstrations(
        self,
        y: Tensor,
        demos: Tensor,
        t,
        steps: int = 20,
        xi: Tensor | None = None,
    ) -> list[float]:
        """Fit ``K_w`` and ``Lambda`` (and ``Lambda_0``) to demonstrated pairs by maximum
        likelihood; starts from the current parameters.

        ``y (N, P, d)`` are the via-point targets (context) of each demonstration,
        ``demos (N, T, d)`` the trajectories at times ``t (T,)``, ``xi (N, P)`` their
        precision ratios (default 1). Minimises the mean negative log-likelihood
        ``-log N(demo | ctx(y, xi))`` (needs the prior's ``noise_cov``) by L-BFGS in the
        whitened coordinates of :meth:`fit_autograd`; ``Sigma_s`` becomes the
        covariance of the demonstrations' features. Returns the loss before each step
        and the final loss. Leaves the fitted terms trainable (:meth:`set_trainable`).
        """
        if self.prior.noise_cov is None:
            raise ValueError("fit_demonstrations needs a prior with noise_cov set")
        demos = self.prior._tensor(demos, "demos")
        y, xi, _ = self._inputs(y, xi)
        if y.ndim != 3 or demos.ndim != 3 or demos.shape[0] != y.shape[0]:
            raise ValueError(f"y (N, P, d) and demos (N, T, d) must have the same N, got "
                             f"{tuple(y.shape)} and {tuple(demos.shape)}")
        n = y.shape[0]
        s_hat = polynomial_features(self.context(y), self.degree)
        with torch.no_grad():
            self.feature_cov.copy_(torch.cov(s_hat.mT).reshape(self.feature_cov.shape))
        s_white, s_chol = _whiten(s_hat)
        x_white, x_chol = _whiten(self._cov_design(xi.expand(n, self.n_points)))
        k_white, lam_white = self._whitened(s_chol, x_chol)
        prior = self.prior

        def nll() -> Tensor:
            k_w = _unwhiten(k_white, s_chol)
            cov = (prior.cov + k_w @ self.feature_cov @ k_w.mT
                   + torch.einsum("kp,pab->kab", x_white, lam_white))
            model = ProMP(prior.mean + s_white @ k_white.mT, psd_repair(cov)[0], prior.basis,
                          prior.duration, prior.noise_cov, validate=False)
            return -model.log_prob(demos, t=t).mean()

        losses = _minimise([k_white, lam_white], nll, steps)
        self._set_whitened(k_white, s_chol, lam_white, x_chol)
        self.set_trainable(True)
        return losses

    def _whitened(self, s_chol: Tensor, x_chol: Tensor) -> tuple[nn.Parameter, nn.Parameter]:
        """The current parameters in whitened coordinates: ``K~ = K_w L_s`` and
        ``Lambda~_p = sum_q (L_x)_qp Lambda_q``."""
        k_white = nn.Parameter((self.K_w.detach() @ s_chol).clone())
        lam_white = nn.Parameter(torch.einsum("qp,qab->pab", x_chol,
                                              self._cov_terms().detach()).clone())
        return k_white, lam_white

    @torch.no_grad()
    def _set_whitened(self, k_white: Tensor, s_chol: Tensor, lam_white: Tensor,
                      x_chol: Tensor) -> None:
        self.K_w.copy_(_unwhiten(k_white, s_chol))
        # Lambda = L_x^-T Lambda~
        lam = torch.linalg.solve_triangular(x_chol.mT, lam_white.flatten(1), upper=True)
        self._set_cov_terms(lam.reshape_as(lam_white))

    def extra_repr(self) -> str:
        return (f"n_points={self.n_points}, degree={self.degree}, combine={self.combine!r}, "
                f"sigma_lambda={self.sigma_lambda:g}, intercept={self.intercept}")


def _minimise(params: list[nn.Parameter], loss_fn, steps: int) -> list[float]:
    """L-BFGS (strong Wolfe) on ``loss_fn()``, at most ``steps`` outer steps of up to 50
    iterations each; stops when a step no longer lowers the loss. Returns the loss
    before each step and, last, the final loss."""
    opt = torch.optim.LBFGS(params, max_iter=50, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        return loss

    losses: list[float] = []  # opt.step returns the loss before the step
    for _ in range(steps):
        losses.append(float(opt.step(closure).detach()))
        if len(losses) > 1 and losses[-2] - losses[-1] <= 1e-12 * abs(losses[-2]):
            break
    with torch.no_grad():
        losses.append(float(loss_fn()))
    return losses


def _whiten(x: Tensor) -> tuple[Tensor, Tensor]:
    """Features ``x (N, F)`` -> ``x L^-T`` (identity Gram / N) and ``L``, the Cholesky
    factor of ``x^T x / N``."""
    chol = robust_cholesky(x.mT @ x / x.shape[0], "the feature Gram matrix")
    return torch.linalg.solve_triangular(chol, x.mT, upper=False).mT, chol


def _unwhiten(k_white: Tensor, chol: Tensor) -> Tensor:
    """``K = K~ L^-1`` for whitened coefficients ``K~ (n, F)``."""
    return torch.linalg.solve_triangular(chol.mT, k_white.mT, upper=True).mT


def _lstsq(a: Tensor, b: Tensor) -> Tensor:
    """Minimum-norm least squares ``argmin ||a x - b||`` with column equilibration
    (the polynomial features span orders of magnitude)."""
    check_finite(a, "least-squares matrix")
    if a.device.type != "cpu":
        # CUDA's only driver (gels) assumes full rank; the xi design is rank-deficient
        # whenever sigma_lambda = 0. The systems are small: solve them on the CPU.
        return _lstsq(a.cpu(), b.cpu()).to(a.device)
    norm = a.norm(dim=0).clamp_min(torch.finfo(a.dtype).tiny)
    a_eq = a / norm
    sol = torch.linalg.lstsq(a_eq, b, rcond=None, driver="gelsd").solution
    return sol / norm[:, None]

"""The ProMP distribution over trajectories (paper Section II).

A ProMP is a Gaussian over basis weights, ``w ~ N(mu, Sigma)``, with DoF-major
weights ``w = [w_1; ...; w_d]``; the position of DoF ``j`` at time ``t`` is
``phi(t/duration) . w_j`` (Eq. 1). Batch semantics follow
``torch.distributions``: ``mean (*B, n)``, ``cov (*B, n, n)``, and every
operation broadcasts over ``B``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn
from torch.distributions import MultivariateNormal

from ._linalg import (
    check_finite,
    check_psd,
    robust_cholesky,
    symmetrize,
)
from .basis import GaussianBasis
from .conditioning import (
    OBSERVE,
    apply_observation,
    as_index,
    block_diag_cov,
    condition_factors,
    dense_cov,
    marginal_variance,
    observation_rows,
)

__all__ = ["ProMP", "product"]

_ShapeLike = torch.Size | Sequence[int] | int


class ProMP(nn.Module):
    r"""Probabilistic movement primitive: a Gaussian over DoF-major basis weights.

    Parameters
    ----------
    mean:
        Weight mean ``(*B, n)`` with ``n = n_dof * basis.n_basis``.
    cov:
        Weight covariance ``(*B, n, n)`` (broadcasts against ``mean``), symmetric PSD.
    basis:
        The :class:`GaussianBasis` shared by all DoF.
    duration:
        Length of the movement; phase is ``z = t / duration``.
    noise_cov:
        Observation noise ``Sigma_y`` ``(d, d)`` added to every trajectory marginal
        (Eq. 1), or None for none.
    cov_factor:
        Optional low-rank downdate ``V (*B, n, r)``: the covariance is then
        ``cov - V V^T``. Conditioning returns posteriors in this form, so that many
        posteriors of one prior share its dense ``cov``; :attr:`cov` materialises.
    validate:
        Check shapes, finiteness and PSD-ness of the inputs (skip only for inputs
        that are known to be valid).

    Buffers (``state_dict``): ``mean``, ``cov_base``, ``cov_factor`` (when present),
    ``noise_cov`` (when present), ``duration`` and the basis' ``centers``/``width``.
    """

    mean: Tensor
    cov_base: Tensor
    cov_factor: Tensor | None
    noise_cov: Tensor | None
    duration: Tensor

    def __init__(
        self,
        mean: Tensor,
        cov: Tensor,
        basis: GaussianBasis,
        duration: float | Tensor = 1.0,
        noise_cov: Tensor | None = None,
        *,
        cov_factor: Tensor | None = None,
        validate: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(basis, GaussianBasis):
            raise TypeError(f"basis must be a GaussianBasis, got {type(basis).__name__}")
        if not isinstance(mean, Tensor) or not isinstance(cov, Tensor):
            raise TypeError("mean and cov must be torch tensors")
        if not mean.is_floating_point():
            raise TypeError(f"mean must be a floating-point tensor, got {mean.dtype}")
        duration = torch.as_tensor(duration, dtype=mean.dtype, device=mean.device)
        if validate:
            _validate_params(mean, cov, basis, duration, noise_cov, cov_factor)
        self.basis = basis
        self.register_buffer("mean", mean)
        self.register_buffer("cov_base", cov)
        self.register_buffer("cov_factor", cov_factor)
        self.register_buffer("noise_cov", noise_cov)
        self.register_buffer("duration", duration)

    # ------------------------------------------------------------------ shapes
    @property
    def n_basis(self) -> int:
        return self.basis.n_basis

    @property
    def n_weights(self) -> int:
        return self.mean.shape[-1]

    @property
    def n_dof(self) -> int:
        return self.n_weights // self.n_basis

    @property
    def batch_shape(self) -> torch.Size:
        shapes = [self.mean.shape[:-1], self.cov_base.shape[:-2]]
        if self.cov_factor is not None:
            shapes.append(self.cov_factor.shape[:-2])
        return torch.broadcast_shapes(*shapes)

    @property
    def dtype(self) -> torch.dtype:
        return self.mean.dtype

    @property
    def device(self) -> torch.device:
        return self.mean.device

    @property
    def cov(self) -> Tensor:
        """Dense weight covariance ``(*B, n, n)`` (materialised from the factors, in
        cache-sized chunks: for thousands of posteriors this is memory-bound)."""
        return dense_cov(self.cov_base, self.cov_factor, self.batch_shape)

    def _derived(self, mean: Tensor, base: Tensor, factor: Tensor | None) -> ProMP:
        """A ProMP sharing this one's basis, duration and noise."""
        return ProMP(mean, base, self.basis, self.duration, self.noise_cov,
                     cov_factor=factor, validate=False)

    def _apply(self, fn, recurse=True):
        # .to()/.float()/.cuda() convert submodules in place, and derived ProMPs share
        # their prior's basis: convert a private copy, or posterior.to(torch.float32)
        # would silently round the prior's centres to float32 too.
        self.basis = copy.deepcopy(self.basis)
        return super()._apply(fn, recurse)

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Tensor], validate: bool = True) -> ProMP:
        """Rebuild a ProMP, basis included, from :meth:`state_dict` (whatever its batch
        shape and whether or not it has a ``cov_factor``). ``load_state_dict`` needs a
        module of exactly the same shapes; this does not."""
        missing = {"mean", "cov_base", "duration", "basis.centers", "basis.width"} - set(state)
        if missing:
            raise ValueError(f"state is missing {sorted(missing)}")
        centers = state["basis.centers"]
        basis = GaussianBasis(centers.numel(), width=float(state["basis.width"]),
                              centers=centers, dtype=centers.dtype, device=centers.device)
        return cls(state["mean"], state["cov_base"], basis, state["duration"],
                   state.get("noise_cov"), cov_factor=state.get("cov_factor"),
                   validate=validate)

    def __getitem__(self, index) -> ProMP:
        """Index the batch: ``p[i]``, ``p[:, 2]`` ... (event dims are untouched)."""
        b = self.batch_shape
        mean = self.mean.expand(*b, self.n_weights)[index]
        base = self.cov_base.expand(*b, *self.cov_base.shape[-2:])[index]
        factor = self.cov_factor
        if factor is not None:
            factor = factor.expand(*b, *factor.shape[-2:])[index]
        return self._derived(mean, base, factor)

    def extra_repr(self) -> str:
        return (f"n_dof={self.n_dof}, n_basis={self.n_basis}, "
                f"batch_shape={tuple(self.batch_shape)}, duration={self.duration.item():.4g}")

    # ------------------------------------------------------------------ inputs
    def _tensor(self, x, name: str) -> Tensor:
        """Convert an input to this ProMP's dtype/device, refusing silent mismatches."""
        if isinstance(x, Tensor):
            if x.device != self.device:
                raise ValueError(f"{name} is on {x.device} but the ProMP is on {self.device}")
            if x.is_floating_point() and x.dtype != self.dtype:
                raise TypeError(f"{name} has dtype {x.dtype} but the ProMP has {self.dtype}")
            x = x.to(self.dtype)
        else:
            x = torch.as_tensor(x, dtype=self.dtype, device=self.device)
        check_finite(x, name)
        return x

    def _times(self, t, name: str = "t") -> Tensor:
        t = self._tensor(t, name)
        dur = self.duration.item()
        tol = 1e-9 * max(dur, 1.0)
        if t.numel() and (t.min() < -tol or t.max() > dur + tol):
            raise ValueError(
                f"{name} must lie in [0, duration={dur:g}], got values in "
                f"[{t.min().item():g}, {t.max().item():g}]"
            )
        return t

    def _via_point_cov(self, cov, qk: torch.Size, m: int) -> Tensor | None:
        """Validate per-point covariances ``(*Q, K, m, m)`` (None: hard constraints) and
        return them block-diagonal ``(*Q, K m, K m)`` for via-point shape ``qk = (*Q, K)``."""
        if cov is None:
            return None
        cov = self._tensor(cov, "cov")
        if cov.ndim < 3 or cov.shape[-2:] != (m, m):
            raise ValueError(f"cov must have shape (*Q, K, {m}, {m}), got {tuple(cov.shape)}")
        check_psd(cov, "cov")
        return block_diag_cov(cov.expand(*torch.broadcast_shapes(qk, cov.shape[:-2]), m, m))

    def _rows(self, t: Tensor, observe: str) -> Tensor:
        return observation_rows(self.basis, t, self.duration, observe)

    def _obs_dim(self, observe: str, dofs: Tensor | None) -> int:
        if observe not in OBSERVE:
            raise ValueError(f"observe must be one of {sorted(OBSERVE)}, got {observe!r}")
        m = self.n_dof if dofs is None else dofs.numel()
        return m * len(OBSERVE[observe])

    # --------------------------------------------------------------- marginals
    def marginals(self, t, observe: str = "position", dofs: Sequence[int] | None = None,
                  noise: bool = True) -> tuple[Tensor, Tensor]:
        """Per-time trajectory marginals ``N(Phi_t^T mu, Phi_t^T Sigma Phi_t + Sigma_y)``
        (paper Eqs. 1-2, the integrand of Eq. 3).

        t ``(T,)`` -> mean ``(*B, T, m)``, cov ``(*B, T, m, m)``; ``m = d`` for
        positions or velocities, ``2d`` for ``observe="state"`` (positions first).
        ``dofs`` selects a subset of DoF. The observation noise (positions only) is
        included when set and ``noise`` is true.
        """
        t = self._times(t)
        idx = as_index(dofs, self.n_dof, self.device)
        rows = self._rows(t, observe).unsqueeze(-3)  # (T, 1, R, Nf): T queries, K = 1
        mean = apply_observation(self.mean.unsqueeze(-2), rows, self.n_dof, idx)
        cov = self._marginal_cov(rows, idx, diag=False)
        if noise:
            cov = cov + self._noise_block(observe, idx)
        # the covariance may be shared by a batch of means: give it the batch shape too
        return mean, cov.expand(*self.batch_shape, *cov.shape[-3:])

    def mean_trajectory(self, t) -> Tensor:
        """Mean positions ``(*B, T, d)`` at times ``t (T,)``."""
        t = self._times(t)
        rows = self._rows(t, "position").unsqueeze(-3)
        return apply_observation(self.mean.unsqueeze(-2), rows, self.n_dof)

    def variance_trajectory(self, t, noise: bool = True) -> Tensor:
        """Per-DoF marginal position variances ``(*B, T, d)`` at times ``t (T,)``.

        Cheaper than :meth:`marginals` for posteriors in factored form: it never
        forms a ``d x d`` block per time step and posterior.
        """
        t = self._times(t).reshape(-1)
        phi = self._rows(t, "position")[..., 0, :]  # (T, Nf)
        # only the DoF-diagonal blocks of the base enter; the downdate in chunks
        var = marginal_variance(self.cov_base, self.cov_factor, phi, self.n_dof)
        if noise and self.noise_cov is not None:
            var = var + self.noise_cov.diagonal()
        return var.expand(*self.batch_shape, *var.shape[-2:])

    def _marginal_cov(self, rows: Tensor, idx: Tensor | None, diag: bool) -> Tensor:
        """``H_t Sigma H_t^T`` per time for rows ``(T, 1, R, Nf)`` -> ``(*B, T, m, m)``
        (or its diagonal ``(*B, T, m)``)."""
        rows_b = rows.unsqueeze(-4)  # (T, 1, 1, R, Nf): broadcast over matrix rows
        # (*Bc, 1, n, n) -> (*Bc, T, n, m) -> (*Bc, T, m, m)
        u = apply_observation(self.cov_base.unsqueeze(-3), rows_b, self.n_dof, idx)
        huh = apply_observation(u.mT, rows_b, self.n_dof, idx)
        out = huh.diagonal(dim1=-2, dim2=-1) if diag else symmetrize(huh)
        if self.cov_factor is not None:
            # (*Bv, 1, r, n) -> (*Bv, T, r, m)
            hv = apply_observation(self.cov_factor.mT.unsqueeze(-3), rows_b, self.n_dof, idx)
            out = out - (hv.square().sum(-2) if diag else hv.mT @ hv)
        return out

    def _noise_block(self, observe: str, idx: Tensor | None) -> Tensor | float:
        if self.noise_cov is None or observe == "velocity":
            return 0.0
        s = self.noise_cov
        if idx is not None:
            s = s[idx][:, idx]
        if observe == "state":  # noise on positions only
            m = s.shape[-1]
            out = torch.zeros(2 * m, 2 * m, dtype=s.dtype, device=s.device)
            out[:m, :m] = s
            s = out
        return s

    # ----------------------------------------------------------------- weights
    def scale_tril(self) -> Tensor:
        """Cholesky factor ``(*B, n, n)`` of the weight covariance (jittered where
        the covariance is only semi-definite)."""
        # a factored posterior's round-off is relative to its prior's scale
        scale = None
        if self.cov_factor is not None:
            scale = self.cov_base.diagonal(dim1=-2, dim2=-1).mean(-1)
        return robust_cholesky(self.cov, "the ProMP weight covariance", scale=scale)

    def weight_distribution(self) -> MultivariateNormal:
        """The weight distribution ``N(mu, Sigma)`` as a ``torch.distributions`` object."""
        return MultivariateNormal(self.mean.expand(*self.batch_shape, self.n_weights),
                                  scale_tril=self.scale_tril())

    def rsample_weights(self, sample_shape: _ShapeLike = (),
                        generator: torch.Generator | None = None) -> Tensor:
        """Reparametrised weight samples ``(*S, *B, n)``."""
        shape = _size(sample_shape) + self.batch_shape + (self.n_weights,)
        eps = torch.randn(shape, dtype=self.dtype, device=self.device, generator=generator)
        return self.mean + (self.scale_tril() @ eps.unsqueeze(-1)).squeeze(-1)

    def rsample(self, t, sample_shape: _ShapeLike = (),
                generator: torch.Generator | None = None) -> Tensor:
        """Reparametrised trajectory samples ``(*S, *B, T, d)`` at times ``t (T,)``,
        with observation noise when it is set."""
        t = self._times(t)
        w = self.rsample_weights(sample_shape, generator)
        y = self.trajectory(w, t)
        if self.noise_cov is not None:
            chol = robust_cholesky(self.noise_cov, "noise_cov")
            eps = torch.randn(y.shape, dtype=self.dtype, device=self.device, generator=generator)
            y = y + eps @ chol.mT
        return y

    def sample(self, t, sample_shape: _ShapeLike = (),
               generator: torch.Generator | None = None) -> Tensor:
        """Trajectory samples ``(*S, *B, T, d)`` (no gradient; see :meth:`rsample`)."""
        with torch.no_grad():
            return self.rsample(t, sample_shape, generator)

    def trajectory(self, weights: Tensor, t, observe: str = "position") -> Tensor:
        """Positions (or velocities, or states) of given weights: ``weights (*W, n)``,
        ``t (T,)`` -> ``(*W, T, m)``."""
        t = self._times(t)
        weights = self._tensor(weights, "weights")
        if weights.shape[-1] != self.n_weights:
            raise ValueError(f"weights must have shape (*, {self.n_weights}), "
                             f"got {tuple(weights.shape)}")
        rows = self._rows(t, observe).unsqueeze(-3)
        return apply_observation(weights.unsqueeze(-2), rows, self.n_dof)

    # ---------------------------------------------------------- log-likelihood
    def log_prob(self, y, t) -> Tensor:
        """Log-density of whole trajectories ``y (*B, T, d)`` observed at ``t (T,)``.

        The trajectory is jointly Gaussian, ``N(H mu, H Sigma H^T + I_T kron Sigma_y)``
        (Eq. 3 without the independence-across-time shortcut). It is evaluated in
        weight space through the matrix determinant lemma and Woodbury's identity,
        so the cost is ``O(n^3)`` instead of ``O((T d)^3)``, and singular weight
        covariances are fine. Needs ``noise_cov`` (otherwise the density of a long
        trajectory does not exist).
        """
        if self.noise_cov is None:
            raise ValueError("log_prob needs an observation noise: set noise_cov")
        t = self._times(t)
        y = self._tensor(y, "y")
        T, d = t.shape[-1], self.n_dof
        if y.ndim < 2 or y.shape[-2:] != (T, d):
            raise ValueError(f"y must have shape (*B, {T}, {d}), got {tuple(y.shape)}")
        phi = self._rows(t, "position")[..., 0, :]  # (T, Nf)
        resid = y - self.mean_trajectory(t)  # (*, T, d)
        chol_y = robust_cholesky(self.noise_cov, "noise_cov")
        # R^-1 r per time step, R = Sigma_y
        rinv_r = torch.cholesky_solve(resid.mT, chol_y).mT  # (*, T, d)
        # H^T R^-1 H = Sigma_y^-1 kron (Phi^T Phi) in DoF-major order
        sy_inv = torch.cholesky_solve(torch.eye(d, dtype=self.dtype, device=self.device), chol_y)
        # (d, d), (Nf, Nf) -> (d, Nf, d, Nf) -> (n, n); not torch.kron, which fails on
        # the column-major result of cholesky_solve ("view size is not compatible").
        g = torch.einsum("jk,fg->jfkg", sy_inv, phi.mT @ phi).reshape(self.n_weights, -1)
        lw = self.scale_tril()  # (*B, n, n)
        m = torch.eye(self.n_weights, dtype=self.dtype, device=self.device) + lw.mT @ g @ lw
        chol_m = robust_cholesky(m, "I + L^T H^T R^-1 H L")
        # H^T R^-1 r: (*, T, d), (T, Nf) -> (*, d, Nf) -> (*, n)
        ht_r = torch.einsum("...tj,tf->...jf", rinv_r, phi).flatten(-2)
        b = (lw.mT @ ht_r.unsqueeze(-1))
        c = torch.linalg.solve_triangular(chol_m, b, upper=False).squeeze(-1)
        quad = (resid * rinv_r).sum((-2, -1)) - c.square().sum(-1)
        logdet = (T * 2.0 * chol_y.diagonal().log().sum()
                  + 2.0 * chol_m.diagonal(dim1=-2, dim2=-1).log().sum(-1))
        return -0.5 * (T * d * math.log(2 * math.pi) + logdet + quad)

    # ------------------------------------------------------------ conditioning
    def condition(
        self,
        t,
        y,
        cov=None,
        method: str = "exact",
        observe: str = "position",
        dofs: Sequence[int] | None = None,
        include_prior: bool = False,
    ) -> ProMP:
        """Condition on ``K`` via-points jointly, for a batch of queries (Eqs. 4-8).

        Parameters
        ----------
        t:
            Via-point times ``(*Q, K)`` (a 0-dim or ``(K,)`` tensor for one query).
        y:
            Targets ``(*Q, K, m)``: positions, velocities or states (positions then
            velocities) of the DoF in ``dofs`` (all by default).
        cov:
            Target covariances ``(*Q, K, m, m)``, or None for hard constraints.
        method:
            ``"exact"``: joint Gaussian conditioning on all points (equal to
            conditioning sequentially). ``"product"``: the paper's Section II-B,
            condition the prior independently on each point and combine the ``K``
            posteriors with Eqs. 7-8. Since each posterior carries the prior once,
            their product equals exact conditioning of ``N(mu, Sigma / K)``, which is
            how it is computed (one batched solve, stable for tight via-points).
        observe:
            ``"position"``, ``"velocity"`` or ``"state"``.
        include_prior:
            With ``method="product"``, multiply the prior itself in as one more
            factor (Algorithm 2's blend chain starts from the initial ProMP), i.e.
            condition ``N(mu, Sigma / (K + 1))``.

        Returns a ProMP with batch shape ``broadcast(B, Q)``; its covariance is kept
        as the prior's minus a rank ``K m`` downdate.
        """
        if method not in ("exact", "product"):
            raise ValueError(f"method must be 'exact' or 'product', got {method!r}")
        if include_prior and method != "product":
            raise ValueError("include_prior=True only applies to method='product'")
        t = self._times(t)
        if t.ndim == 0:
            t = t.reshape(1)
        idx = as_index(dofs, self.n_dof, self.device)
        m = self._obs_dim(observe, idx)
        y = self._tensor(y, "y")
        if y.ndim == 1 and t.ndim == 1 and t.shape[0] == 1:
            y = y.unsqueeze(0)
        if y.ndim < 2 or y.shape[-1] != m:
            raise ValueError(f"y must have shape (*Q, K, {m}) for observe={observe!r}, "
                             f"got {tuple(y.shape)}")
        try:
            qk = torch.broadcast_shapes(t.shape, y.shape[:-1])
        except RuntimeError:
            raise ValueError(f"t {tuple(t.shape)} and y {tuple(y.shape)} do not broadcast "
                             "as (*Q, K) and (*Q, K, m)") from None
        try:
            torch.broadcast_shapes(self.batch_shape, qk[:-1])
        except RuntimeError:
            raise ValueError(f"the query batch {tuple(qk[:-1])} (t {tuple(t.shape)}, "
                             f"y {tuple(y.shape)}) does not broadcast with the ProMP's "
                             f"batch_shape {tuple(self.batch_shape)}") from None
        t = t.expand(qk)
        k = qk[-1]
        if k == 0:
            raise ValueError("t and y hold no via-points (K = 0): condition needs K >= 1")
        obs_cov = self._via_point_cov(cov, qk, m)
        rows = self._rows(t, observe)  # (*Q, K, R, Nf)
        scale = 1.0 if method == "exact" else 1.0 / (k + int(include_prior))
        mean, base, factor = condition_factors(
            self.mean, self.cov_base, self.cov_factor, rows, self.n_dof, idx,
            y.flatten(-2), obs_cov, prior_scale=scale,
        )
        return self._derived(mean, base, factor)

    # ------------------------------------------------------------ construction
    @classmethod
    def fit(
        cls,
        t,
        demos: Tensor,
        basis: GaussianBasis,
        duration: float | None = None,
        ridge: float = 1e-6,
        cov_reg: float = 1e-6,
        noise: bool = True,
    ) -> ProMP:
        """Fit from demonstrations (paper Section II-A).

        ``demos (N, T, d)`` sampled at ``t (T,)`` (``duration`` defaults to
        ``t[-1]``). Per demonstration, ridge least squares
        ``w_k = argmin ||Y_k - Phi w||^2 + ridge ||w||^2``; ``mu`` is their mean and
        ``Sigma`` their sample covariance plus ``cov_reg * I`` (fewer demonstrations
        than weights leave the sample covariance rank-deficient; the regulariser is
        the prior variance of the unseen directions). With ``noise``, ``Sigma_y`` is
        the covariance of the fit residuals, divided by their degrees of freedom
        ``N (T - tr(hat))`` so that it is unbiased (floored at ``1e-10 I``).
        """
        if not isinstance(demos, Tensor) or demos.ndim != 3:
            raise ValueError(f"demos must be a tensor (N, T, d), got "
                             f"{tuple(demos.shape) if isinstance(demos, Tensor) else type(demos)}")
        if not demos.is_floating_point():
            raise TypeError(f"demos must be a floating-point tensor, got {demos.dtype}")
        check_finite(demos, "demos")
        t = torch.as_tensor(t, dtype=demos.dtype, device=demos.device)
        check_finite(t, "t")
        n_demo, n_t, d = demos.shape
        if t.shape != (n_t,):
            raise ValueError(f"t must have shape ({n_t},) to match demos, got {tuple(t.shape)}")
        if not ridge >= 0:
            raise ValueError(f"ridge must be non-negative, got {ridge}")
        if not cov_reg >= 0:
            raise ValueError(f"cov_reg must be non-negative, got {cov_reg}")
        dur = float(t[-1]) if duration is None else float(duration)
        if dur <= 0 or t.min() < 0 or t.max() > dur * (1 + 1e-9):
            raise ValueError(f"t must lie in [0, duration={dur:g}]")
        phi = basis(t / dur)  # (T, Nf)
        nf = phi.shape[-1]
        gram = phi.mT @ phi + ridge * torch.eye(nf, dtype=phi.dtype, device=phi.device)
        rhs = torch.einsum("tf,ntj->njf", phi, demos)  # (N, d, Nf)
        chol = torch.linalg.cholesky(gram)
        w = torch.cholesky_solve(rhs.reshape(-1, nf).mT, chol).mT
        w = w.reshape(n_demo, d * nf)
        mean = w.mean(0)
        centred = w - mean
        cov = centred.mT @ centred / max(n_demo - 1, 1)
        cov = symmetrize(cov) + cov_reg * torch.eye(d * nf, dtype=w.dtype, device=w.device)
        noise_cov = None
        if noise:
            resid = demos - torch.einsum("njf,tf->ntj", w.reshape(n_demo, d, nf), phi)
            r = resid.reshape(-1, d)
            # Unbiased: each demonstration's residuals keep T - tr(hat) degrees of
            # freedom per DoF (tr(hat) = tr(gram^-1 Phi^T Phi) ~ Nf effective weights);
            # dividing by N T instead underestimates Sigma_y by a factor (T - Nf) / T.
            hat = torch.cholesky_solve(phi.mT @ phi, chol).diagonal().sum()
            dof = (n_demo * (n_t - hat)).clamp_min(1.0)
            noise_cov = symmetrize(r.mT @ r / dof)
            noise_cov = noise_cov + 1e-10 * torch.eye(d, dtype=w.dtype, device=w.device)
        return cls(mean, cov, basis, dur, noise_cov)

    @classmethod
    def from_endpoints(
        cls,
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
    ) -> ProMP:
        """Demonstration-free initialisation (paper Algorithm 2); see
        :func:`torchpromp.init.from_endpoints`."""
        from .prior import from_endpoints

        return from_endpoints(y0, yT, basis, prior_var, fixed_t, fixed_y, lam, duration,
                              n_fit, dtype, device)


def product(p1: ProMP, p2: ProMP) -> ProMP:
    """Product of two ProMPs over the same basis (paper Eqs. 7-8).

    ``mu = Sigma_2 S^-1 mu_1 + Sigma_1 S^-1 mu_2``, ``Sigma = Sigma_1 S^-1 Sigma_2``
    with ``S = Sigma_1 + Sigma_2``, evaluated as ``X_i = L^-1 Sigma_i`` from the
    Cholesky factor of ``S`` (jittered where ``S`` is singular): no inverse, and
    finite when both covariances are nearly singular (tight via-points). The mean
    is computed in the equivalent form
    ``(mu_1 + mu_2)/2 + (Sigma_1 - Sigma_2) S^-1 (mu_2 - mu_1)/2``, which keeps
    directions in which both factors are certain. Batch shapes broadcast.
    """
    if not isinstance(p1, ProMP) or not isinstance(p2, ProMP):
        raise TypeError("product needs two ProMPs (p1, p2)")
    if p1.dtype != p2.dtype:
        raise TypeError(f"p1 has dtype {p1.dtype} but p2 has {p2.dtype}")
    if p1.device != p2.device:
        raise ValueError(f"p1 is on {p1.device} but p2 is on {p2.device}")
    if p1.n_weights != p2.n_weights or p1.n_basis != p2.n_basis:
        raise ValueError(f"p1 and p2 need the same basis size and DoF count, got "
                         f"{p1.n_dof}x{p1.n_basis} and {p2.n_dof}x{p2.n_basis}")
    # Weights of different bases or durations are different coordinates: their
    # product would be meaningless.
    b1, b2 = p1.basis, p2.basis
    if not (torch.equal(b1.centers, b2.centers.to(b1.centers)) and torch.equal(
            b1.width, b2.width.to(b1.width)) and torch.equal(p1.duration, p2.duration)):
        raise ValueError("p1 and p2 must share the basis (centres, width) and duration")
    s1, s2 = p1.cov, p2.cov
    chol = robust_cholesky(s1 + s2, "Sigma_1 + Sigma_2")
    x1 = torch.linalg.solve_triangular(chol, s1, upper=False)
    x2 = torch.linalg.solve_triangular(chol, s2, upper=False)
    # Eq. 7 rewritten with Sigma_2 S^-1 = I - Sigma_1 S^-1 (and symmetrised):
    # mu = (mu_1 + mu_2)/2 + (Sigma_1 - Sigma_2) S^-1 (mu_2 - mu_1) / 2. As printed,
    # Eq. 7 multiplies both means by a covariance, so where S is singular (both
    # factors certain in a shared direction, e.g. one hard posterior with itself)
    # the jittered solve would zero the mean there; this form keeps it.
    diff = (p2.mean - p1.mean).unsqueeze(-1).expand(*chol.shape[:-1], 1)
    z = torch.linalg.solve_triangular(chol, diff, upper=False)
    mean = 0.5 * (p1.mean + p2.mean) + 0.5 * ((x1 - x2).mT @ z).squeeze(-1)
    cov = symmetrize(x1.mT @ x2)
    return p1._derived(mean, cov, None)


def _size(shape: _ShapeLike) -> torch.Size:
    return torch.Size((shape,)) if isinstance(shape, int) else torch.Size(shape)


def _validate_params(mean, cov, basis, duration, noise_cov, cov_factor) -> None:
    if mean.ndim < 1:
        raise ValueError("mean must have shape (*B, n)")
    n = mean.shape[-1]
    if n % basis.n_basis != 0:
        raise ValueError(f"mean has {n} weights, not a multiple of n_basis={basis.n_basis}")
    if cov.ndim < 2 or cov.shape[-2:] != (n, n):
        raise ValueError(f"cov must have shape (*B, {n}, {n}), got {tuple(cov.shape)}")
    for name, x in (("cov", cov), ("noise_cov", noise_cov), ("cov_factor", cov_factor)):
        if x is None:
            continue
        if x.dtype != mean.dtype:
            raise TypeError(f"{name} has dtype {x.dtype} but mean has {mean.dtype}")
        if x.device != mean.device:
            raise ValueError(f"{name} is on {x.device} but mean is on {mean.device}")
    try:
        torch.broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
    except RuntimeError:
        raise ValueError(f"mean {tuple(mean.shape)} and cov {tuple(cov.shape)} batch shapes "
                         "do not broadcast") from None
    check_finite(mean, "mean")
    if cov_factor is None:
        check_psd(cov, "cov")
    else:
        check_finite(cov, "cov")
        check_finite(cov_factor, "cov_factor")
        if cov_factor.ndim < 2 or cov_factor.shape[-2] != n:
            raise ValueError(f"cov_factor must have shape (*B, {n}, r)")
    if not bool(duration > 0) or not torch.isfinite(duration):
        raise ValueError(f"duration must be positive and finite, got {duration.item()}")
    if noise_cov is not None:
        d = n // basis.n_basis
        if noise_cov.shape != (d, d):
            raise ValueError(f"noise_cov must have shape ({d}, {d}), got {tuple(noise_cov.shape)}")
        check_psd(noise_cov, "noise_cov")

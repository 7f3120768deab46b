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
    _resolve,
    as_tensor_like,
    check_psd,
    robust_cholesky,
    same_version_key,
    symmetrize,
    version_key,
)
from ._validation import ViaPointShapeWarning, _param_like, _validate_params, _warn_ambiguous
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
from .estimation import fit_weights

__all__ = ["ProMP", "ViaPointShapeWarning"]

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
        Check shapes, finiteness and PSD-ness of the constructor's inputs (default:
        ``validate_args``; pass False only for inputs known to be valid).
    validate_args:
        Check the values of every method's inputs (finite, times within the
        duration, PSD covariances). None (default) follows the global
        :class:`torchpromp.set_validate_args`; False makes the methods free of
        data-dependent Python control flow (``torch.func.vmap``, ``torch.compile``).
        ProMPs derived from this one (posteriors, ``p[i]``) inherit it.

    Inputs of a lower floating precision than ``mean`` (and integers, Python numbers)
    are converted to ``mean``'s dtype; a lossy conversion is refused
    (:func:`torchpromp._linalg.as_tensor_like`).

    State (``state_dict``): ``mean``, ``cov_base``, ``cov_factor`` (when present),
    ``noise_cov`` (when present), ``duration`` and the basis' ``centers``/``width``.
    Those given as ``nn.Parameter`` are registered as parameters (so
    ``promp.parameters()`` can be optimised), the others as buffers.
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
        validate: bool | None = None,
        validate_args: bool | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(basis, GaussianBasis):
            raise TypeError(f"basis must be a GaussianBasis, got {type(basis).__name__}")
        if not isinstance(mean, Tensor):
            raise TypeError(f"mean must be a torch tensor, got {type(mean).__name__}")
        if not mean.is_floating_point():
            raise TypeError(f"mean must be a floating-point tensor, got {mean.dtype}")
        if validate_args is not None and not isinstance(validate_args, bool):
            raise TypeError(f"validate_args must be None or a bool, got {validate_args!r}")
        self.validate_args = validate_args
        check = _resolve(validate_args if validate is None else validate)
        # lower-precision covariances (a float32 torch.eye as noise) promote losslessly
        cov = _param_like(cov, mean, "cov")
        noise_cov = None if noise_cov is None else _param_like(noise_cov, mean, "noise_cov")
        if cov_factor is not None:
            cov_factor = _param_like(cov_factor, mean, "cov_factor")
        duration = as_tensor_like(duration, mean, "duration", validate=False)
        if check:
            _validate_params(mean, cov, basis, duration, noise_cov, cov_factor)
        self.basis = basis
        # nn.Parameters stay parameters (promp.parameters() feeds an optimiser); the
        # rest are buffers, so .to() and state_dict() carry them either way
        for name, x in (("mean", mean), ("cov_base", cov), ("cov_factor", cov_factor),
                        ("noise_cov", noise_cov), ("duration", duration)):
            if isinstance(x, nn.Parameter):
                self.register_parameter(name, x)
            else:
                self.register_buffer(name, x)
        self._chol_cache: tuple | None = None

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

    @property
    def _checks(self) -> bool:
        """Whether value checks run (this ProMP's ``validate_args``, else the global)."""
        return _resolve(self.validate_args)

    def _derived(self, mean: Tensor, base: Tensor, factor: Tensor | None) -> ProMP:
        """A ProMP sharing this one's basis, duration, noise and validation setting."""
        return ProMP(mean, base, self.basis, self.duration, self.noise_cov,
                     cov_factor=factor, validate=False, validate_args=self.validate_args)

    def _apply(self, fn, recurse=True):
        # .to()/.float()/.cuda() convert submodules in place, and derived ProMPs share
        # their prior's basis: convert a private copy, or posterior.to(torch.float32)
        # would silently round the prior's centres to float32 too.
        self.basis = copy.deepcopy(self.basis)
        self._chol_cache = None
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
        """Index the batch: ``p[i]``, ``p[:, 2]``, ``p[None]`` ... (event dims are
        untouched). An unbatched ProMP only takes ``None``/``...`` (new batch dims)."""
        b = self.batch_shape
        parts = index if isinstance(index, tuple) else (index,)
        if len(b) == 0 and not all(i is None or i is Ellipsis for i in parts):
            raise IndexError(f"an unbatched ProMP (batch_shape ()) cannot be indexed with "
                             f"{index!r}: it has no batch dimension (index its mean/cov, "
                             "or add one with p[None])")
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
        """An input in this ProMP's dtype/device (lossless promotion, see
        :func:`~torchpromp._linalg.as_tensor_like`), checked finite when validating."""
        return as_tensor_like(x, self.mean, name, validate=self._checks)

    def _times(self, t, name: str = "t") -> Tensor:
        t = self._tensor(t, name)
        if not self._checks:
            return t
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
        if cov.ndim < 3 or cov.shape[-2:] != (m, m) or cov.shape[-3] not in (1, qk[-1]):
            raise ValueError(f"cov must have shape (*Q, K={qk[-1]}, {m}, {m}), "
                             f"got {tuple(cov.shape)}")
        if self._checks:
            check_psd(cov, "cov")
        try:
            shape = torch.broadcast_shapes(qk, cov.shape[:-2])
        except RuntimeError:
            raise ValueError(f"cov {tuple(cov.shape)} does not broadcast with the via-points' "
                             f"(*Q, K) = {tuple(qk)} (plus ({m}, {m}))") from None
        return block_diag_cov(cov.expand(*shape, m, m))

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
        the covariance is only semi-definite).

        Computed once and kept, like ``MultivariateNormal.scale_tril``: the cache is
        keyed on the covariance tensors themselves and their in-place version
        counters, so replacing them, ``load_state_dict``, ``.to()`` or an optimiser step
        recompute it. A factor that carries an autograd graph is never kept (it would
        hold a stale graph), nor one computed under ``vmap``/``torch.compile``.
        """
        key = version_key((self.cov_base, self.cov_factor))
        cached = self._chol_cache
        if key is not None and cached is not None and same_version_key(cached[0], key):
            return cached[1]
        # a factored posterior's round-off is relative to its prior's scale
        scale = None
        if self.cov_factor is not None:
            scale = self.cov_base.diagonal(dim1=-2, dim2=-1).mean(-1)
        chol = robust_cholesky(self.cov, "the ProMP weight covariance", scale=scale,
                               validate=self._checks)
        if key is not None and not chol.requires_grad:
            self._chol_cache = (key, chol)
        return chol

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
            chol = robust_cholesky(self.noise_cov, "noise_cov", validate=self._checks)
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
    def log_prob(self, y, t, observe: str = "position", noise=None) -> Tensor:
        """Log-density of whole trajectories ``y (*B, T, m)`` observed at ``t (T,)``.

        The trajectory is jointly Gaussian, ``N(H mu, H Sigma H^T + I_T kron R)``
        (Eq. 3 without the independence-across-time shortcut). It is evaluated in
        weight space through the matrix determinant lemma and Woodbury's identity,
        so the cost is ``O(n^3)`` instead of ``O((T m)^3)``, and singular weight
        covariances are fine.

        ``observe``: ``"position"`` (``m = d``), ``"velocity"`` (``m = d``) or
        ``"state"`` (``m = 2d``, positions then velocities), as in :meth:`marginals`.
        ``noise``: the per-step observation noise ``R (m, m)``; default ``noise_cov``
        for positions. Velocities and states need it given (the ProMP's ``noise_cov``
        is a position noise, and without noise the density of a long trajectory does
        not exist).
        """
        if observe not in OBSERVE:
            raise ValueError(f"observe must be one of {sorted(OBSERVE)}, got {observe!r}")
        m = self.n_dof * len(OBSERVE[observe])
        if noise is None:
            if observe != "position":
                raise ValueError(f"log_prob(observe={observe!r}) needs noise: the ({m}, {m}) "
                                 "covariance of the observation noise per step")
            if self.noise_cov is None:
                raise ValueError("log_prob needs an observation noise: set noise_cov (e.g. "
                                 "from_endpoints(..., noise_cov=...)) or pass noise")
            noise = self.noise_cov
        noise = self._tensor(noise, "noise")
        if noise.shape != (m, m):
            raise ValueError(f"noise must have shape ({m}, {m}), got {tuple(noise.shape)}")
        t = self._times(t)
        y = self._tensor(y, "y")
        T, d, r = t.shape[-1], self.n_dof, len(OBSERVE[observe])
        if t.ndim != 1:
            raise ValueError(f"t must have shape (T,), got {tuple(t.shape)}")
        if y.ndim < 2 or y.shape[-2:] != (T, m):
            raise ValueError(f"y must have shape (*B, {T}, {m}) for t ({T},) and "
                             f"observe={observe!r}, got {tuple(y.shape)}")
        rows = self._rows(t, observe)  # (T, R, Nf)
        resid = y - apply_observation(self.mean.unsqueeze(-2), rows.unsqueeze(-3), d)
        chol_y = robust_cholesky(noise, "noise", validate=self._checks)
        # R^-1 r per time step
        rinv_r = torch.cholesky_solve(resid.mT, chol_y).mT  # (*, T, m)
        r_inv = torch.cholesky_solve(torch.eye(m, dtype=self.dtype, device=self.device), chol_y)
        # H^T (I_T kron R^-1) H in DoF-major order, with R^-1 indexed (row kind, DoF):
        # (R, d, R, d), (T, R, Nf), (T, R, Nf) -> (d, Nf, d, Nf) -> (n, n)
        g = torch.einsum("rjsk,trf,tsg->jfkg", r_inv.reshape(r, d, r, d), rows, rows)
        g = g.reshape(self.n_weights, self.n_weights)
        lw = self.scale_tril()  # (*B, n, n)
        eye = torch.eye(self.n_weights, dtype=self.dtype, device=self.device)
        chol_m = robust_cholesky(eye + lw.mT @ g @ lw, "I + L^T H^T R^-1 H L",
                                 validate=self._checks)
        # H^T R^-1 r: (*, T, R, d), (T, R, Nf) -> (*, d, Nf) -> (*, n)
        ht_r = torch.einsum("...trj,trf->...jf", rinv_r.unflatten(-1, (r, d)), rows).flatten(-2)
        c = torch.linalg.solve_triangular(chol_m, lw.mT @ ht_r.unsqueeze(-1),
                                          upper=False).squeeze(-1)
        quad = (resid * rinv_r).sum((-2, -1)) - c.square().sum(-1)
        logdet = (T * 2.0 * chol_y.diagonal().log().sum()
                  + 2.0 * chol_m.diagonal(dim1=-2, dim2=-1).log().sum(-1))
        return -0.5 * (T * m * math.log(2 * math.pi) + logdet + quad)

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
            A ``(K,)`` t with a ``(K, m)`` y is one query of K via-points; since
            that reads like K queries of one point each, it warns
            (:class:`ViaPointShapeWarning`): spell it ``t (1, K)``, ``y (1, K, m)``
            (a batch of one) or silence the warning; K queries of one point are
            ``t (K, 1)``, ``y (K, 1, m)``.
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
        if t.shape[-1] != y.shape[-2]:
            raise ValueError(f"t and y must hold the same number of via-points K: t "
                             f"{tuple(t.shape)} has K = {t.shape[-1]} (its last dim), y "
                             f"{tuple(y.shape)} has K = {y.shape[-2]} (its second-to-last)")
        if t.ndim == 1 and y.ndim == 2 and t.shape[0] > 1:
            _warn_ambiguous(t.shape[0], m)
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
        demos: Tensor | Sequence[Tensor],
        basis: GaussianBasis,
        duration: float | None = None,
        ridge: float = 1e-6,
        cov_reg: float = 1e-6,
        noise: bool = True,
    ) -> ProMP:
        """Fit from demonstrations (paper Section II-A).

        Either ``demos (N, T, d)`` all sampled at ``t (T,)`` (``duration`` defaults to
        ``t[-1]``, phase ``t / duration``), or demonstrations of different lengths and
        sampling: lists ``t = [t_i (T_i,)]``, ``demos = [y_i (T_i, d)]``, each on its
        own phase ``t_i / t_i[-1]`` (time normalisation; ``duration`` defaults to the
        mean of the ``t_i[-1]``).

        Per demonstration, ridge least squares
        ``w_k = argmin ||Y_k - Phi_k w||^2 + ridge ||w||^2`` (all demonstrations in one
        batched solve, shorter ones padded with zero rows); ``mu`` is their mean and
        ``Sigma`` their sample covariance plus ``cov_reg * I`` (fewer demonstrations
        than weights leave the sample covariance rank-deficient; the regulariser is
        the prior variance of the unseen directions). With ``noise``, ``Sigma_y`` is
        the covariance of the fit residuals divided by their degrees of freedom
        ``sum_k (T_k - tr(hat_k))``, so that it is unbiased (floored at ``1e-10 I``).
        The dtype is that of the demonstrations (promoted across a list).
        """
        mean, cov, noise_cov, dur = fit_weights(t, demos, basis, duration, ridge, cov_reg,
                                                noise)
        return cls(mean, cov, basis, dur, noise_cov)


def _size(shape: _ShapeLike) -> torch.Size:
    return torch.Size((shape,)) if isinstance(shape, int) else torch.Size(shape)



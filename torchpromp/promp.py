"""The ProMP distribution over trajectories (paper Section II).

A ProMP is a Gaussian over basis weights, ``w ~ N(mu, Sigma)``, with DoF-major
weights ``w = [w_1; ...; w_d]``; the position of DoF ``j`` at time ``t`` is
``phi(t/duration) . w_j`` (Eq. 1). Batch semantics follow
``torch.distributions``: ``mean (*B, n)``, ``cov (*B, n, n)``, and every
operation broadcasts over ``B``.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn
from torch.distributions import MultivariateNormal

from ._linalg import (
    _resolve,
    as_tensor_like,
    robust_cholesky,
    same_version_key,
    symmetrize,
    version_key,
)
from ._validation import ViaPointShapeWarning, _param_like, _validate_params
from .basis import GaussianBasis
from .conditioning import (
    OBSERVE,
    apply_observation,
    as_index,
    block_marginal_cov,
    condition_promp,
    dense_cov,
    marginal_variance,
    observation_rows,
    tril_marginal_cov,
    tril_marginal_variance,
    via_point_cov,
)
from .distributions import TrajectoryDistribution, trajectory_log_prob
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
        Give either ``cov`` or ``scale_tril``.
    basis:
        The :class:`GaussianBasis` shared by all DoF (required).
    duration:
        Length of the movement; phase is ``z = t / duration``.
    noise_cov:
        Observation noise ``Sigma_y`` ``(d, d)`` added to every trajectory marginal
        (Eq. 1), or None for none.
    scale_tril:
        Instead of ``cov``: a lower-triangular factor ``L (*B, n, n)`` with a positive
        diagonal, ``Sigma = L L^T``, as ``MultivariateNormal(scale_tril=...)`` takes it
        (what a network that predicts a covariance outputs). It is used as it is:
        marginals, variances, samples and log-densities work from ``L`` (no ``L L^T``
        in their paths, no re-factorisation); :attr:`cov` forms ``L L^T`` when asked.
    cov_factor:
        Optional low-rank downdate ``V (*B, n, r)``: the covariance is then
        ``cov - V V^T``. Conditioning returns posteriors in this form, so that many
        posteriors of one prior share its dense ``cov``; :attr:`cov` materialises.
    validate:
        Check shapes, finiteness and PSD-ness of the constructor's inputs (default:
        ``validate_args``; pass False only for inputs known to be valid). The PSD check
        of ``cov`` is one batched ``cholesky_ex`` (an eigen-check only for the elements
        where it fails, the semi-definite ones); its factor is kept for later calls
        (:attr:`scale_tril`). ``scale_tril`` is checked lower triangular with a positive
        diagonal, without any factorisation.
    validate_args:
        Check the values of every method's inputs (finite, times within the
        duration, PSD covariances). None (default) follows the global
        :class:`torchpromp.set_validate_args`; False makes the methods free of
        data-dependent Python control flow (``torch.func.vmap``, ``torch.compile``).
        ProMPs derived from this one (posteriors, ``p[i]``) inherit it.

    Inputs of a lower floating precision than ``mean`` (and integers, Python numbers)
    are converted to ``mean``'s dtype; a lossy conversion is refused
    (:func:`torchpromp._linalg.as_tensor_like`).

    State (``state_dict``): ``mean``, ``cov_base`` (or ``cov_tril`` when built from
    ``scale_tril``), ``cov_factor`` (when present),
    ``noise_cov`` (when present), ``duration`` and the basis' ``centers``/``width``.
    Those given as ``nn.Parameter`` are registered as parameters (so
    ``promp.parameters()`` can be optimised), the others as buffers.
    """

    mean: Tensor
    cov_tril: Tensor | None
    cov_factor: Tensor | None
    noise_cov: Tensor | None
    duration: Tensor

    def __init__(
        self,
        mean: Tensor,
        cov: Tensor | None = None,
        basis: GaussianBasis | None = None,
        duration: float | Tensor = 1.0,
        noise_cov: Tensor | None = None,
        *,
        scale_tril: Tensor | None = None,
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
        if (cov is None) == (scale_tril is None):
            raise ValueError("pass exactly one of cov (a covariance) and scale_tril (its "
                             "lower Cholesky factor)")
        if scale_tril is not None and cov_factor is not None:
            raise ValueError("cov_factor downdates a dense cov; it cannot go with scale_tril")
        self.validate_args = validate_args
        check = _resolve(validate_args if validate is None else validate)
        # lower-precision covariances (a float32 torch.eye as noise) promote losslessly
        if cov is not None:
            cov = _param_like(cov, mean, "cov")
        if scale_tril is not None:
            scale_tril = _param_like(scale_tril, mean, "scale_tril")
        noise_cov = None if noise_cov is None else _param_like(noise_cov, mean, "noise_cov")
        if cov_factor is not None:
            cov_factor = _param_like(cov_factor, mean, "cov_factor")
        duration = as_tensor_like(duration, mean, "duration", validate=False)
        chol = noise_chol = None
        if check:
            chol, noise_chol = _validate_params(mean, cov, basis, duration, noise_cov, cov_factor,
                                    scale_tril)
        self.basis = basis
        self._kept: dict[str, tuple] = {}  # derived tensors: name -> (key, graph, value)
        # nn.Parameters stay parameters (promp.parameters() feeds an optimiser); the
        # rest are buffers, so .to() and state_dict() carry them either way
        for name, x in (("mean", mean), ("cov_tril", scale_tril), ("cov_factor", cov_factor),
                        ("noise_cov", noise_cov), ("duration", duration)):
            if isinstance(x, nn.Parameter):
                self.register_parameter(name, x)
            else:
                self.register_buffer(name, x)
        if cov is not None:
            # cov_base is a property (it derives L L^T for a scale_tril ProMP), so it is
            # stored past register_buffer's clash check; state_dict/.to()/load see it
            (self._parameters if isinstance(cov, nn.Parameter) else self._buffers)["cov_base"] = cov
            if chol is not None:  # the validation's factor, kept for later calls
                self._keep("chol", (cov, None), chol)
        if noise_chol is not None:
            self._keep("noise_chol", (noise_cov,), noise_chol)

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
        shapes = [self.mean.shape[:-1], self._cov_param.shape[:-2]]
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
    def _cov_param(self) -> Tensor:
        """The stored covariance parameter: ``cov_base`` or ``cov_tril``."""
        x = self._parameters.get("cov_base")
        if x is None:
            x = self._buffers.get("cov_base")
        return self.cov_tril if x is None else x

    @property
    def cov_base(self) -> Tensor:
        """The base ``C (*B, n, n)`` of ``Sigma = C - V V^T`` (``V``: :attr:`cov_factor`);
        for a ProMP built from ``scale_tril``, ``L L^T``, formed on first use and kept."""
        x = self._cov_param
        if self.cov_tril is None:
            return x
        return self._derive("tril_cov", (x,), lambda: symmetrize(x @ x.mT))

    @property
    def cov(self) -> Tensor:
        """Dense weight covariance ``(*B, n, n)`` (materialised from the factors, in
        cache-sized chunks: for thousands of posteriors this is memory-bound)."""
        return dense_cov(self.cov_base, self.cov_factor, self.batch_shape)

    def _keep(self, name: str, tensors: tuple, value: Tensor) -> None:
        """Keep ``value``, derived from ``tensors``, until one of them changes."""
        key = version_key(tensors, keep_graph=True)
        if key is not None:
            self._kept[name] = (key, value.requires_grad, value)

    def _derive(self, name: str, tensors: tuple, compute) -> Tensor:
        """``compute()``, kept across calls while ``tensors`` are unchanged (identity and
        in-place version). A kept value without a graph is not reused where one is
        needed (it was computed under ``no_grad``)."""
        key = version_key(tensors, keep_graph=True)
        kept = self._kept.get(name)
        graph = torch.is_grad_enabled() and any(x is not None and x.requires_grad
                                                for x in tensors)
        if (key is not None and kept is not None and kept[1] == graph
                and same_version_key(kept[0], key)):
            return kept[2]
        value = compute()
        if key is not None:
            self._kept[name] = (key, value.requires_grad, value)
        return value

    @property
    def _checks(self) -> bool:
        """Whether value checks run (this ProMP's ``validate_args``, else the global)."""
        return _resolve(self.validate_args)

    def _derived(self, mean: Tensor, base: Tensor | None, factor: Tensor | None,
                 scale_tril: Tensor | None = None) -> ProMP:
        """A ProMP sharing this one's basis, duration, noise and validation setting."""
        return ProMP(mean, base, self.basis, self.duration, self.noise_cov,
                     scale_tril=scale_tril, cov_factor=factor, validate=False,
                     validate_args=self.validate_args)

    def _apply(self, fn, recurse=True):
        # .to()/.float()/.cuda() convert submodules in place, and derived ProMPs share
        # their prior's basis: convert a private copy, or posterior.to(torch.float32)
        # would silently round the prior's centres to float32 too.
        self.basis = copy.deepcopy(self.basis)
        self._kept = {}
        return super()._apply(fn, recurse)

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Tensor], validate: bool = True) -> ProMP:
        """Rebuild a ProMP, basis included, from :meth:`state_dict` (whatever its batch
        shape and whether or not it has a ``cov_factor``). ``load_state_dict`` needs a
        module of exactly the same shapes; this does not."""
        missing = {"mean", "duration", "basis.centers", "basis.width"} - set(state)
        if not {"cov_base", "cov_tril"} & set(state):
            missing.add("cov_base")
        if missing:
            raise ValueError(f"state is missing {sorted(missing)}")
        centers = state["basis.centers"]
        basis = GaussianBasis(centers.numel(), width=float(state["basis.width"]),
                              centers=centers, dtype=centers.dtype, device=centers.device)
        return cls(state["mean"], state.get("cov_base"), basis, state["duration"],
                   state.get("noise_cov"), scale_tril=state.get("cov_tril"),
                   cov_factor=state.get("cov_factor"), validate=validate)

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
        cov = self._cov_param
        cov = cov.expand(*b, *cov.shape[-2:])[index]
        factor = self.cov_factor
        if factor is not None:
            factor = factor.expand(*b, *factor.shape[-2:])[index]
        if self.cov_tril is not None:
            return self._derived(mean, None, None, scale_tril=cov)
        return self._derived(mean, cov, factor)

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
        """:func:`~torchpromp.conditioning.via_point_cov` of this ProMP."""
        return via_point_cov(self, cov, qk, m)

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
        rows = self._rows(t.reshape(-1), observe)  # (T, R, Nf)
        # (*B, 1, n), (T, 1, R, Nf) -> (*B, T, R m)
        mean = apply_observation(self.mean.unsqueeze(-2), rows.unsqueeze(-3), self.n_dof, idx)
        cov = self._marginal_cov(rows, idx)
        if noise:
            cov = cov + self._noise_block(observe, idx)
        # the covariance may be shared by a batch of means: give it the batch shape too
        return mean, cov.expand(*self.batch_shape, *cov.shape[-3:])

    def mean_trajectory(self, t) -> Tensor:
        """Mean positions ``(*B, T, d)`` at times ``t (T,)``."""
        t = self._times(t)
        phi = self._rows(t.reshape(-1), "position")[..., 0, :]  # (T, Nf)
        # (*B, d, Nf), (T, Nf) -> (*B, T, d)
        return torch.einsum("...jf,tf->...tj", self.mean.unflatten(-1, (self.n_dof, -1)), phi)

    def variance_trajectory(self, t, noise: bool = True) -> Tensor:
        """Per-DoF marginal position variances ``(*B, T, d)`` at times ``t (T,)``.

        Cheaper than :meth:`marginals` for posteriors in factored form: it never
        forms a ``d x d`` block per time step and posterior.
        """
        t = self._times(t).reshape(-1)
        phi = self._rows(t, "position")[..., 0, :]  # (T, Nf)
        if self.cov_tril is not None:  # the DoF-diagonal blocks L_j L_j^T only
            var = tril_marginal_variance(self.cov_tril, phi, self.n_dof)
        else:  # only the DoF-diagonal blocks of the base enter; the downdate in chunks
            var = marginal_variance(self.cov_base, self.cov_factor, phi, self.n_dof)
        if noise and self.noise_cov is not None:
            var = var + self.noise_cov.diagonal()
        return var.expand(*self.batch_shape, *var.shape[-2:])

    def _marginal_cov(self, rows: Tensor, idx: Tensor | None) -> Tensor:
        """``H_t Sigma H_t^T`` per time for rows ``(T, R, Nf)`` -> ``(*B', T, m, m)``,
        by the DoF blocks ``phi_t^T Sigma_ij phi_t`` (:mod:`~torchpromp.conditioning`)."""
        # from scale_tril too: L L^T (kept) and its blocks beat (H_t L)(H_t L)^T per time
        out = block_marginal_cov(self.cov_base, rows, self.n_dof, idx)
        if self.cov_factor is not None:
            out = out - tril_marginal_cov(self.cov_factor, rows, self.n_dof, idx)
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
    @property
    def scale_tril(self) -> Tensor:
        """Lower Cholesky factor ``(*B', n, n)`` of the weight covariance (``B'``
        broadcasts to the batch shape; jittered where the covariance is only
        semi-definite, e.g. after hard via-points: see :func:`robust_cholesky`).

        The ``scale_tril`` the ProMP was built from, else computed once and kept, like
        ``MultivariateNormal.scale_tril`` (the constructor's validation keeps the factor
        of its PSD check): the cache is keyed on the covariance tensors themselves and
        their in-place version counters, so replacing them, ``load_state_dict``,
        ``.to()`` or an optimiser step recompute it. A factor with an autograd graph is
        kept only when the covariance is not a leaf (a network's output: rebuilt every
        step); for an ``nn.Parameter`` it is recomputed per call. Nothing is kept under
        ``vmap``/``torch.compile``.
        """
        if self.cov_tril is not None:
            return self.cov_tril
        return self._derive("chol", (self.cov_base, self.cov_factor), self._factorise)

    @property
    def _noise_tril(self) -> Tensor:
        """Cholesky factor ``(d, d)`` of ``noise_cov``, kept like :attr:`scale_tril`."""
        noise = self.noise_cov
        return self._derive("noise_chol", (noise,), lambda: robust_cholesky(
            noise, "noise_cov", validate=self._checks))

    def _factorise(self) -> Tensor:
        # a factored posterior's round-off is relative to its prior's scale
        scale = None
        if self.cov_factor is not None:
            scale = self.cov_base.diagonal(dim1=-2, dim2=-1).mean(-1)
        return robust_cholesky(self.cov, "the ProMP weight covariance", scale=scale,
                               validate=self._checks)

    @property
    def weight_distribution(self) -> MultivariateNormal:
        """The weight distribution ``N(mu, Sigma)`` as a ``MultivariateNormal`` (batch shape
        ``B``, event ``(n,)``), on this ProMP's kept factor :attr:`scale_tril`.

        A singular ``Sigma`` (a posterior on hard via-points) has no density in weight
        space; its factor carries the tiny jitter of :attr:`scale_tril`, so
        ``log_prob`` of this distribution is dominated by that jitter there. Score
        trajectories instead (:meth:`at`), where the observation noise makes the
        density exist."""
        return MultivariateNormal(self.mean.expand(*self.batch_shape, self.n_weights),
                                  scale_tril=self.scale_tril, validate_args=False)

    def rsample_weights(self, sample_shape: _ShapeLike = (),
                        generator: torch.Generator | None = None) -> Tensor:
        """Reparametrised weight samples ``(*S, *B, n)``."""
        shape = _size(sample_shape) + self.batch_shape + (self.n_weights,)
        eps = torch.randn(shape, dtype=self.dtype, device=self.device, generator=generator)
        return self.mean + (self.scale_tril @ eps.unsqueeze(-1)).squeeze(-1)

    def rsample(self, sample_shape: _ShapeLike = (), *, t,
                generator: torch.Generator | None = None) -> Tensor:
        """Reparametrised trajectory samples ``(*S, *B, T, d)`` at times ``t (T,)``
        (keyword-only), with observation noise when it is set. ``sample_shape`` first,
        as in ``torch.distributions``; ``p.at(t).rsample(sample_shape)`` is the same."""
        t = self._times(t)
        w = self.rsample_weights(sample_shape, generator)
        y = self.trajectory(w, t=t)
        if self.noise_cov is not None:
            chol = self._noise_tril
            eps = torch.randn(y.shape, dtype=self.dtype, device=self.device, generator=generator)
            y = y + eps @ chol.mT
        return y

    def sample(self, sample_shape: _ShapeLike = (), *, t,
               generator: torch.Generator | None = None) -> Tensor:
        """Trajectory samples ``(*S, *B, T, d)`` at times ``t (T,)`` (no gradient; see
        :meth:`rsample`)."""
        with torch.no_grad():
            return self.rsample(sample_shape, t=t, generator=generator)

    def trajectory(self, weights: Tensor, *, t, observe: str = "position") -> Tensor:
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
    def log_prob(self, y, *, t, observe: str = "position", noise=None) -> Tensor:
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
        return trajectory_log_prob(self, y, t, observe, noise)

    def at(self, t, validate_args: bool | None = None):
        """The trajectory distribution at times ``t (T,)`` as a
        ``torch.distributions.Distribution`` (batch shape ``B``, event ``(T, d)``), the
        observation noise included: see
        :class:`~torchpromp.distributions.TrajectoryDistribution`."""
        return TrajectoryDistribution(self, t, validate_args=validate_args)

    # ------------------------------------------------------------ conditioning
    def condition(
        self,
        y,
        *,
        t,
        cov=None,
        method: str = "exact",
        observe: str = "position",
        dofs: Sequence[int] | None = None,
        include_prior: bool = False,
    ) -> ProMP:
        """Condition on ``K`` via-points ``y (*Q, K, m)`` at times ``t (*Q, K)`` jointly, for
        a batch of queries (Eqs. 4-8): see :func:`torchpromp.conditioning.condition_promp`
        (targets first, everything else keyword-only: ``p.condition(y, t=t, cov=cov)``)."""
        return condition_promp(self, y, t=t, cov=cov, method=method, observe=observe,
                               dofs=dofs, include_prior=include_prior)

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
        *,
        dtype: torch.dtype | None = None,
        trainable: bool = False,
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
        dtype: like every torch operation, the fit follows its inputs: the dtype of the
        demonstrations (promoted across a list; float32 demonstrations give a float32
        ProMP), unless ``dtype`` is given (e.g. ``torch.float64`` for float32 recordings
        that will meet float64 network outputs): the demonstrations are then converted
        before the fit.

        trainable: the result holds ``mean`` and ``cov_base`` as buffers
        (``parameters()`` is empty) unless ``trainable=True`` makes them
        ``nn.Parameter`` objects (to refine the fit by gradient).
        """
        if dtype is not None:
            if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
                raise TypeError(f"dtype must be a floating torch.dtype or None, got {dtype!r}")
            demos = (demos.to(dtype) if isinstance(demos, Tensor)
                     else [torch.as_tensor(y).to(dtype) for y in demos])
        mean, cov, noise_cov, dur = fit_weights(t, demos, basis, duration, ridge, cov_reg,
                                                noise)
        if trainable:
            mean, cov = nn.Parameter(mean), nn.Parameter(cov)
        return cls(mean, cov, basis, dur, noise_cov)


def _size(shape: _ShapeLike) -> torch.Size:
    if isinstance(shape, Tensor) and shape.is_floating_point():
        raise TypeError("sample_shape must be an int or a sequence of ints, got a floating "
                        "tensor: times go in t=... (sample(sample_shape, t=t))")
    return torch.Size((shape,)) if isinstance(shape, int) else torch.Size(shape)



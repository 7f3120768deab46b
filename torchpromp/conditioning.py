"""Gaussian conditioning of ProMP weights on via-points (paper Eqs. 4-8).

The observation operator ``H`` maps weights ``w (n,)`` to what a via-point sees:
positions and/or velocities of a subset of DoF at one time. With DoF-major
weights ``w = [w_1; ...; w_d]`` it is never built densely: applying it is a
contraction of ``w.view(d, Nf)`` with the basis rows at that time.

Covariances travel as ``Sigma = C - V V^T`` (a base ``C`` and a low-rank
downdate factor ``V``): a posterior is its prior minus a rank-``K m`` term, so
thousands of posteriors of one prior cost ``n K m`` numbers each, and their
marginals follow from the factors without forming ``Sigma'``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ._linalg import check_psd, robust_cholesky, symmetrize
from ._validation import _warn_ambiguous

__all__ = [
    "OBSERVE",
    "apply_observation",
    "block_marginal_cov",
    "condition_factors",
    "condition_promp",
    "dense_cov",
    "marginal_variance",
    "observation_rows",
    "tril_marginal_cov",
    "tril_marginal_variance",
    "whiten_weights",
]

# Working-set target for the chunked CPU kernels below: small enough that a
# chunk's intermediates stay in the last-level cache, large enough that the
# Python loop over chunks costs nothing next to the arithmetic.
_CHUNK_BYTES = 4 * 2**20

# What a via-point observes -> the basis derivative orders that form its rows.
OBSERVE: dict[str, tuple[int, ...]] = {
    "position": (0,),
    "velocity": (1,),
    "state": (0, 1),
}


def observation_rows(basis, t: Tensor, duration: Tensor, observe: str = "position") -> Tensor:
    """Basis rows for observations at times ``t (*shape)`` -> ``(*shape, R, Nf)``.

    ``R`` is 1 for ``"position"``/``"velocity"`` and 2 for ``"state"``
    (positions first). Velocity rows are ``dphi/dt = (dphi/dz) / duration``.
    """
    if observe not in OBSERVE:
        raise ValueError(f"observe must be one of {sorted(OBSERVE)}, got {observe!r}")
    derivs = OBSERVE[observe]
    rows = basis.rows(t / duration, derivs)
    scale = torch.stack([duration.to(rows) ** -k for k in derivs])  # (R,)
    return rows * scale[:, None]


def apply_observation(x: Tensor, rows: Tensor, n_dof: int, dofs: Tensor | None = None) -> Tensor:
    """Apply ``H`` to the last dim of ``x``.

    x:    ``(*a, n)`` with ``n = n_dof * Nf`` (DoF-major).
    rows: ``(*b, K, R, Nf)``; ``*a`` and ``*b`` broadcast.
    dofs: indices of the observed DoF (``m`` of them), or None for all.
    Returns ``(*broadcast(a, b), K * R * m)``, ordered (via-point, row kind, DoF).
    """
    xv = x.unflatten(-1, (n_dof, -1))  # (*a, d, Nf)
    # (*a, d, Nf), (*b, K, R, Nf) -> (*ab, K, R, d)
    out = torch.einsum("...jf,...krf->...krj", xv, rows)
    if dofs is not None:
        out = out.index_select(-1, dofs)
    return out.flatten(-3)


def block_diag_cov(cov: Tensor) -> Tensor:
    """``(*q, K, m, m)`` per-point covariances -> block-diagonal ``(*q, K m, K m)``."""
    k = cov.shape[-3]
    eye = torch.eye(k, dtype=cov.dtype, device=cov.device)
    # (*q, K, m, m), (K, K) -> (*q, K, m, K, m)
    return torch.einsum("...kab,kl->...kalb", cov, eye).flatten(-4, -3).flatten(-2)


def project_cov(base: Tensor, factor: Tensor | None, rows: Tensor, n_dof: int,
                dofs: Tensor | None) -> tuple[Tensor, Tensor]:
    """``U = Sigma H^T`` and ``H Sigma H^T`` for ``Sigma = base - factor factor^T``.

    base ``(*c, n, n)``, factor ``(*v, n, r)`` or None, rows ``(*q, K, R, Nf)``.
    Returns U ``(*, n, Km)`` and ``H Sigma H^T`` ``(*, Km, Km)``.
    """
    rows_b = rows.unsqueeze(-4)  # broadcast against the matrix row index
    if base.ndim == 2:
        u = _base_ht(base, rows, n_dof, dofs)  # (*q, n, Km), one GEMM
    else:
        u = apply_observation(base, rows_b, n_dof, dofs)  # (*, n, Km)
    if factor is not None:
        hv = apply_observation(factor.mT, rows_b, n_dof, dofs)  # (*, r, Km)
        u = u - factor @ hv
    huh = _h_cols(u, rows, n_dof, dofs)  # (*, Km, Km)
    return u, 0.5 * (huh + huh.mT)


def _base_ht(base: Tensor, rows: Tensor, n_dof: int, dofs: Tensor | None) -> Tensor:
    """``base H^T`` for one (unbatched) ``base (n, n)`` and rows ``(*q, K, R, Nf)`` ->
    ``(*q, n, K R m)``.

    One GEMM, ``(*q K R, Nf) @ (Nf, n m)``, whose output is already in the
    ``(*q, n, Km)`` order for single-row observations (``K R = 1``); the layout then
    serves the triangular solve of :func:`condition_factors` without a copy.
    """
    n, nf = base.shape[-1], rows.shape[-1]
    *q, k, r, _ = rows.shape
    # base[a, j Nf + f] -> right[f, a, j]: the GEMM's right factor (a small copy)
    right = base.view(n, n_dof, nf).permute(2, 0, 1)
    if dofs is not None:
        right = right.index_select(-1, dofs)
    m = right.shape[-1]
    # (*q K R, Nf) @ (Nf, n m) -> (*q, K, R, n, m) -> (*q, n, K, R, m)
    u = (rows.reshape(-1, nf) @ right.reshape(nf, n * m)).view(*q, k, r, n, m)
    return u.movedim(-2, -4).reshape(*q, n, k * r * m)


def _h_cols(u: Tensor, rows: Tensor, n_dof: int, dofs: Tensor | None) -> Tensor:
    """``H u`` for a stack of columns ``u (*, n, c)`` -> ``(*, K R m, c)``.

    Batched over ``(*, DoF)``: ``(K R, Nf) @ (Nf, c)`` per DoF block of ``u``, which
    reads ``u`` in place (a contiguous ``u`` needs no copy).
    """
    nf = rows.shape[-1]
    *q, k, r, _ = rows.shape
    u4 = u.unflatten(-2, (n_dof, nf))  # (*, d, Nf, c)
    if dofs is not None:
        u4 = u4.index_select(-3, dofs)
    # (*q, 1, K R, Nf) @ (*, m, Nf, c) -> (*, m, K R, c) -> (*, K R, m, c)
    out = rows.reshape(*q, 1, k * r, nf) @ u4
    return out.movedim(-3, -2).flatten(-3, -2)


def condition_factors(
    mean: Tensor,
    base: Tensor,
    factor: Tensor | None,
    rows: Tensor,
    n_dof: int,
    dofs: Tensor | None,
    y: Tensor,
    obs_cov: Tensor | None,
    prior_scale: float = 1.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact joint conditioning (Eqs. 4-6 with stacked via-points).

    Conditions ``N(mean, prior_scale * Sigma)`` on ``y = H w + eps``,
    ``eps ~ N(0, obs_cov)`` (``obs_cov=None``: hard constraints).

    mean ``(*b, n)``, y ``(*q, K m)``, obs_cov ``(*q, K m, K m)`` or None.
    Returns the posterior mean ``(*, n)``, base ``(*c, n, n)`` and factor
    ``(*, n, r')`` with ``Sigma' = base - factor factor^T``.
    """
    u, huh = project_cov(base, factor, rows, n_dof, dofs)
    if prior_scale != 1.0:
        u = prior_scale * u
    a = prior_scale * huh
    if obs_cov is not None:
        a = a + obs_cov
    chol = robust_cholesky(a, "the via-point covariance S* + Phi^T Sigma Phi")
    resid = y - apply_observation(mean, rows, n_dof, dofs)  # (*, Km)
    # W = U L^-T, so that U A^-1 U^T = W W^T and U A^-1 r = W (L^-1 r)
    w_t = torch.linalg.solve_triangular(chol, u.mT, upper=False)  # (*, Km, n)
    z = torch.linalg.solve_triangular(chol, resid.unsqueeze(-1), upper=False)  # (*, Km, 1)
    new_mean = mean + (w_t.mT @ z).squeeze(-1)
    new_base = base if prior_scale == 1.0 else prior_scale * base
    w = w_t.mT
    if factor is not None:
        w = cat_factors(factor * prior_scale**0.5, w)
    return new_mean, new_base, w


def cat_factors(a: Tensor, b: Tensor) -> Tensor:
    """Concatenate two factors ``(*a, n, r1)``, ``(*b, n, r2)`` along the rank dim."""
    shape = torch.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    return torch.cat([a.expand(*shape, a.shape[-1]), b.expand(*shape, b.shape[-1])], dim=-1)


def as_index(dofs: Sequence[int] | Tensor | None, n_dof: int, device) -> Tensor | None:
    """Validate a DoF selection -> long tensor (or None for all DoF)."""
    if dofs is None:
        return None
    idx = torch.as_tensor(dofs, dtype=torch.long, device=device).reshape(-1)
    if idx.numel() == 0 or (idx < 0).any() or (idx >= n_dof).any():
        raise ValueError(f"dofs must be indices in [0, {n_dof}), got {idx.tolist()}")
    if idx.unique().numel() != idx.numel():
        raise ValueError(f"dofs must not repeat, got {idx.tolist()}")
    return idx


# ----------------------------------------------------------------- fast paths
def _needs_grad(*xs: Tensor | None) -> bool:
    return torch.is_grad_enabled() and any(x is not None and x.requires_grad for x in xs)


def _chunk(numel_per_item: int, x: Tensor, budget: int | None = None) -> int:
    """Batch items per chunk: the whole batch off the CPU, ``budget`` bytes
    (default ``_CHUNK_BYTES``) on it."""
    budget = _CHUNK_BYTES if budget is None else budget
    if x.device.type != "cpu":  # no cache to fit; just bound the scratch memory
        budget = max(budget, 2**28)
    return max(1, budget // max(1, numel_per_item * x.element_size()))


def whiten_weights(x: Tensor, chol_r: Tensor, chol_phi: Tensor) -> Tensor:
    """``A x`` over the row index of ``x (*, n, c)``, with ``A W = L_R^-1 W L_Phi`` on the
    DoF-major weights ``W (d, Nf)`` of each column: the square root ``A^T A = R^-1
    kron Phi^T Phi`` of a trajectory's information ``H^T (I_T kron R^-1) H`` (``R =
    L_R L_R^T`` (d, d), ``Phi^T Phi = L_Phi L_Phi^T`` (Nf, Nf))."""
    d, nf = chol_r.shape[-1], chol_phi.shape[-1]
    w = x.unflatten(-2, (d, nf)).movedim(-1, -3)  # (*, c, d, Nf)
    w = torch.linalg.solve_triangular(chol_r, w, upper=False) @ chol_phi
    return w.movedim(-3, -1).flatten(-3, -2)


def _dof_blocks(x: Tensor, n_dof: int, dofs: Tensor | None) -> Tensor:
    """``x (*c, n, k)`` -> DoF-major view ``(*c, m, Nf, k)`` of the observed DoF."""
    xv = x.unflatten(-2, (n_dof, -1))
    return xv if dofs is None else xv.index_select(-3, dofs)


def block_marginal_cov(base: Tensor, rows: Tensor, n_dof: int, dofs: Tensor | None = None
                       ) -> Tensor:
    """``H_t C H_t^T`` per time for a dense ``C (*c, n, n)``, by its DoF blocks.

    With ``H_t = I_d kron phi_t`` (per row kind) the ``(i, j)`` entry is
    ``phi_t^T C_ij phi_t``: rows ``(T, R, Nf)`` -> ``(*c, T, R m, R m)`` ordered
    (row kind, DoF), no dense ``H``. Exactly symmetric.
    """
    nf = rows.shape[-1]
    t_len, r = rows.shape[:2]
    cv = base.unflatten(-1, (n_dof, nf)).unflatten(-3, (n_dof, nf))  # (*c, i, f, j, g)
    if dofs is not None:
        cv = cv.index_select(-4, dofs).index_select(-2, dofs)
    m = cv.shape[-2]
    # (T, R, f), (*c, i, f, j, g), (T, S, g) -> (*c, T, R, i, S, j); torch contracts f
    # first, one GEMM whose output is already time-major for the per-time g contraction
    out = torch.einsum("trf,...ifjg,tsg->...trisj", rows, cv, rows)
    out = out.reshape(*out.shape[:-5], t_len, r * m, r * m)
    return symmetrize(out)


def tril_marginal_cov(tril: Tensor, rows: Tensor, n_dof: int, dofs: Tensor | None = None
                      ) -> Tensor:
    """``H_t L L^T H_t^T`` per time from a factor ``L (*c, n, k)``: ``A_t = H_t L`` by
    its DoF blocks, then ``A_t A_t^T``. rows ``(T, R, Nf)`` -> ``(*c, T, R m, R m)``."""
    lv = _dof_blocks(tril, n_dof, dofs)  # (*c, m, Nf, k)
    # (T, R, Nf), (*c, m, Nf, k) -> (*c, T, R, m, k) -> (*c, T, R m, k)
    a = torch.einsum("trf,...ifk->...trik", rows, lv).flatten(-3, -2)
    return a @ a.mT


def tril_marginal_variance(tril: Tensor, rows: Tensor, n_dof: int) -> Tensor:
    """Per-DoF variances ``phi_t^T L_j L_j^T phi_t`` from a factor ``L (*c, n, k)``
    (``L_j``: the ``Nf`` rows of DoF ``j``): rows ``(T, Nf)`` -> ``(*c, T, d)``.

    Only the diagonal DoF blocks ``L_j L_j^T (Nf, Nf)`` are formed (``d Nf^2 k`` per
    element, against ``n^2 k`` for ``L L^T``)."""
    lv = tril.unflatten(-2, (n_dof, -1))  # (*c, d, Nf, k)
    blocks = lv @ lv.mT  # (*c, d, Nf, Nf)
    # (T, Nf), (*c, d, Nf, Nf), (T, Nf) -> (*c, T, d)
    return torch.einsum("tf,...jfg,tg->...tj", rows, blocks, rows)


def marginal_variance(base: Tensor, factor: Tensor | None, rows: Tensor, n_dof: int) -> Tensor:
    """Per-DoF marginal variances ``diag(H_t Sigma H_t^T)`` for ``Sigma = base - V V^T``.

    base ``(*c, n, n)``, factor ``V (*v, n, r)`` or None, rows ``(T, Nf)`` (one basis
    row per time: positions or velocities) -> ``(*broadcast(c, v), T, d)``.

    Only the DoF-diagonal ``Nf x Nf`` blocks of ``base`` enter, and the downdate is
    ``sum_r (phi_t . V_j[:, r])^2``: one GEMM per chunk of the batch, so the
    ``(*v, T, d, r)`` intermediate never exists for the whole batch at once (for
    10,000 posteriors over 100 steps it would be 400 MB).
    """
    nf = rows.shape[-1]
    # (*c, n, n) -> (*c, d, Nf, d, Nf) -> diagonal DoF blocks (*c, Nf, Nf, d)
    blocks = base.unflatten(-1, (n_dof, nf)).unflatten(-3, (n_dof, nf))
    blocks = blocks.diagonal(dim1=-4, dim2=-2)
    # (T, Nf), (*c, Nf, Nf, d), (T, Nf) -> (*c, T, d)
    var = torch.einsum("tf,...fgj,tg->...tj", rows, blocks, rows)
    if factor is None:
        return var
    red = _factor_variance(factor, rows, n_dof, out_like=var)
    if red.requires_grad or torch.broadcast_shapes(var.shape, red.shape) != red.shape:
        return var - red
    return red.neg_().add_(var)  # in place: saves a (*B, T, d) allocation


def _factor_variance(factor: Tensor, rows: Tensor, n_dof: int, out_like: Tensor) -> Tensor:
    """``sum_r (phi_t . V_j[:, r])^2``: factor ``(*v, n, r)``, rows ``(T, Nf)`` ->
    ``(*v, T, d)``."""
    *bv, _, r = factor.shape
    t_len, nf = rows.shape
    # (*v, n, r) -> (Bv, d, Nf, r) -> (Bv, d, r, Nf): rows of the GEMM below
    vt = factor.reshape(-1, n_dof, nf, r).transpose(-1, -2)
    if _needs_grad(factor, rows):
        # (Bv, d, r, Nf), (Nf, T) -> (Bv, d, r, T) -> (Bv, T, d)
        return (vt @ rows.mT).square().sum(-2).mT.reshape(*bv, t_len, n_dof)
    b = vt.shape[0]
    out = torch.empty(b, t_len, n_dof, dtype=out_like.dtype, device=out_like.device)
    step = max(1, min(b, _chunk(n_dof * r * t_len, factor)))
    # scratch reused by every chunk: fresh per-chunk allocations cost page faults
    hv_buf = factor.new_empty(step * n_dof * r, t_len)
    red_buf = factor.new_empty(step, n_dof, t_len)
    for s in range(0, b, step):
        e = min(b, s + step)
        a = vt[s:e].reshape(-1, nf)  # (c d r, Nf), a small copy
        # (c d r, Nf) @ (Nf, T) -> (c, d, r, T); squared in place, summed over r into a
        # contiguous scratch (a reduction through a transposed view is several times
        # slower), then transposed into the output
        hv = torch.mm(a, rows.mT, out=hv_buf[: a.shape[0]]).view(e - s, n_dof, r, t_len)
        red = torch.sum(hv.square_(), -2, out=red_buf[: e - s])
        out[s:e] = red.mT
    return out.view(*bv, t_len, n_dof)


def dense_cov(base: Tensor, factor: Tensor | None,
              batch_shape: torch.Size | tuple[int, ...] = (), *,
              out: Tensor | None = None) -> Tensor:
    """Materialise ``Sigma = base - V V^T`` as an exactly symmetric ``(*B, n, n)`` tensor.

    base ``(*c, n, n)`` (symmetric), factor ``(*v, n, r)`` or None; ``B =
    broadcast(c, v, batch_shape)``. ``out``: an optional preallocated ``(*B, n, n)``
    tensor to write into (reusing one avoids the page faults of a fresh allocation,
    which dominate for large batches).

    The output is written once, chunk by chunk: ``X = base/2 - V V^T/2`` by
    ``baddbmm`` into a cache-sized scratch, then ``X + X^T`` into the output
    (exactly symmetric; halving is exact). The plain ``symmetrize(base - V @ V.mT)``
    makes four passes over ``B n^2`` numbers, 1.6 GB each for 10,000 posteriors of
    140 weights. Under autograd it falls back to that plain expression.
    """
    n = base.shape[-1]
    if factor is None:
        shape = torch.broadcast_shapes(base.shape[:-2], tuple(batch_shape))
        res = base.expand(*shape, n, n)
        return res if out is None else out.copy_(res)
    shape = torch.broadcast_shapes(base.shape[:-2], factor.shape[:-2], tuple(batch_shape))
    if out is not None and (out.shape != (*shape, n, n) or not out.is_contiguous()):
        raise ValueError(f"out must be a contiguous tensor of shape {(*shape, n, n)}, "
                         f"got {tuple(out.shape)}")
    if _needs_grad(base, factor) or base.shape[:-2] not in ((), shape):
        cov = base - factor @ factor.mT
        res = (0.5 * (cov + cov.mT)).expand(*shape, n, n)
        return res if out is None else out.copy_(res)
    r = factor.shape[-1]
    v = factor.expand(*shape, n, r).reshape(-1, n, r)
    base_f = base if base.ndim == 2 else base.reshape(-1, n, n)
    if out is None:
        out = torch.empty(*shape, n, n, dtype=base.dtype, device=base.device)
    out_f = out.view(-1, n, n)
    step = max(1, min(out_f.shape[0], _chunk(n * n, base, _CHUNK_BYTES // 2)))
    scratch = torch.empty(step, n, n, dtype=base.dtype, device=base.device)
    for s in range(0, out_f.shape[0], step):
        e = min(out_f.shape[0], s + step)
        x = scratch[: e - s]
        b = base_f if base_f.ndim == 2 else base_f[s:e]
        torch.baddbmm(b, v[s:e], v[s:e].mT, beta=0.5, alpha=-0.5, out=x)
        torch.add(x, x.mT, out=out_f[s:e])
    return out


def condition_promp(
    p,
    y,
    *,
    t,
    cov=None,
    method: str = "exact",
    observe: str = "position",
    dofs: Sequence[int] | None = None,
    include_prior: bool = False,
):
    """Condition on ``K`` via-points jointly, for a batch of queries (Eqs. 4-8).

    The targets come first, everything else is keyword-only:
    ``p.condition(y, t=t, cov=cov)``.

    Parameters
    ----------
    y:
        Targets ``(*Q, K, m)``: positions, velocities or states (positions then
        velocities) of the DoF in ``dofs`` (all by default).
    t:
        Via-point times ``(*Q, K)`` (a 0-dim or ``(K,)`` tensor for one query).
        A ``(K,)`` t with a ``(K, m)`` y is one query of K via-points; since
        that reads like K queries of one point each, it warns
        (:class:`ViaPointShapeWarning`): spell it ``t (1, K)``, ``y (1, K, m)``
        (a batch of one) or silence the warning; K queries of one point are
        ``t (K, 1)``, ``y (K, 1, m)``.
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

    Returns a ProMP (``p._derived``) with batch shape ``broadcast(B, Q)``; its covariance is kept
    as the prior's minus a rank ``K m`` downdate.
    """
    if method not in ("exact", "product"):
        raise ValueError(f"method must be 'exact' or 'product', got {method!r}")
    if include_prior and method != "product":
        raise ValueError("include_prior=True only applies to method='product'")
    t = p._times(t)
    if t.ndim == 0:
        t = t.reshape(1)
    idx = as_index(dofs, p.n_dof, p.device)
    m = p._obs_dim(observe, idx)
    y = p._tensor(y, "y")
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
        torch.broadcast_shapes(p.batch_shape, qk[:-1])
    except RuntimeError:
        raise ValueError(f"the query batch {tuple(qk[:-1])} (t {tuple(t.shape)}, "
                         f"y {tuple(y.shape)}) does not broadcast with the ProMP's "
                         f"batch_shape {tuple(p.batch_shape)}") from None
    t = t.expand(qk)
    k = qk[-1]
    if k == 0:
        raise ValueError("t and y hold no via-points (K = 0): condition needs K >= 1")
    obs_cov = via_point_cov(p, cov, qk, m)
    rows = p._rows(t, observe)  # (*Q, K, R, Nf)
    scale = 1.0 if method == "exact" else 1.0 / (k + int(include_prior))
    mean, base, factor = condition_factors(
        p.mean, p.cov_base, p.cov_factor, rows, p.n_dof, idx,
        y.flatten(-2), obs_cov, prior_scale=scale,
    )
    return p._derived(mean, base, factor)


def via_point_cov(p, cov, qk: torch.Size, m: int) -> Tensor | None:
    """Validate per-point covariances ``(*Q, K, m, m)`` (None: hard constraints) and
    return them block-diagonal ``(*Q, K m, K m)`` for via-point shape ``qk = (*Q, K)``."""
    if cov is None:
        return None
    cov = p._tensor(cov, "cov")
    if cov.ndim < 3 or cov.shape[-2:] != (m, m) or cov.shape[-3] not in (1, qk[-1]):
        raise ValueError(f"cov must have shape (*Q, K={qk[-1]}, {m}, {m}), "
                         f"got {tuple(cov.shape)}")
    if p._checks:
        check_psd(cov, "cov")
    try:
        shape = torch.broadcast_shapes(qk, cov.shape[:-2])
    except RuntimeError:
        raise ValueError(f"cov {tuple(cov.shape)} does not broadcast with the via-points' "
                         f"(*Q, K) = {tuple(qk)} (plus ({m}, {m}))") from None
    return block_diag_cov(cov.expand(*shape, m, m))

"""Paper mode (Eqs. 16-18): the exact d-dimensional reduction of the weight problem,
solved to its global optimum by enumerating stationary points (d <= 2) or a secular
equation / certified Lagrangian bisection (d >= 3), vectorised over problems.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._linalg import robust_cholesky, symmetrize
from ..conditioning import project_cov
from ..promp import ProMP
from .result import AvoidResult, AvoidStatus


# ================================================================= paper mode
def _avoid_paper(promp: ProMP, obstacles: Tensor, clearance: Tensor, m: Tensor,
                 b: Tensor | None, t, skip_clear: bool) -> AvoidResult:
    """Eqs. 16-18 through the exact reduction to the ``d``-dim problem."""
    d, nf = promp.n_dof, promp.n_basis
    n_obs = obstacles.shape[-2]
    batch = torch.broadcast_shapes(promp.batch_shape, obstacles.shape[:-2],
                                   clearance.shape[:-1] if clearance.ndim else ())
    obs = obstacles.expand(*batch, n_obs, d)
    dd = clearance.expand(*batch, n_obs)
    bb = None if b is None else b.expand(batch)
    mean = promp.mean.expand(*batch, promp.n_weights)
    if n_obs == 0 or mean.numel() == 0:  # nothing to avoid (or no problem): the mean, CLEAR
        return _nothing_to_avoid(promp, mean, batch, n_obs)

    t_star = _closest_time(promp, mean, obs, t)  # (*B, O)
    phi = promp.basis(t_star / promp.duration)  # (*B, O, Nf)
    mean_v = mean.unflatten(-1, (d, nf)).unsqueeze(-3)  # (*B, 1, d, Nf)
    z0 = torch.einsum("...jf,...f->...j", mean_v, phi)  # (*B, O, d)
    # marginal covariance at each t*: rows (*B, O, K=1, R=1, Nf)
    base = promp.cov_base.unsqueeze(-3)
    factor = None if promp.cov_factor is None else promp.cov_factor.unsqueeze(-3)
    _, s_cov = project_cov(base, factor, phi[..., None, None, :], d, None)  # (*B, O, d, d)
    s_cov = s_cov.expand(*batch, n_obs, d, d)
    # a point the ProMP fixes (zero marginal variance at t*) inside a clearance: no
    # trajectory of the distribution avoids it. Those blocks get an identity
    # covariance so that no degenerate factor (or NaN) reaches LAPACK.
    a = z0 - obs  # ball centre (the mean) relative to each obstacle
    dist0 = _mdist(a, m)  # (*B, O)
    active = dist0 < dd if skip_clear else torch.ones_like(dist0, dtype=torch.bool)
    var_scale = promp.cov.detach().diagonal(dim1=-2, dim2=-1).amax(-1)  # (*Bp,)
    var_scale = var_scale.expand(batch)[..., None] * phi.square().sum(-1)  # (*B, O)
    s_tr = s_cov.diagonal(dim1=-2, dim2=-1).sum(-1)
    pinned = (s_tr <= 1e-10 * var_scale) & (dist0 < dd)  # (*B, O)
    eye_d = torch.eye(d, dtype=s_cov.dtype, device=s_cov.device)
    s_cov = torch.where(pinned[..., None, None], eye_d, s_cov)
    chol_s = robust_cholesky(s_cov, "the marginal covariance at the closest time")

    # Gram of the obstacles' basis vectors: delta_i = z_i - z0_i = sum_k G_ik alpha_k
    gram = phi @ phi.mT  # (*B, O, O)
    chol_g = robust_cholesky(gram, "the Gram matrix of the obstacles' basis rows")
    eye = torch.eye(n_obs, dtype=gram.dtype, device=gram.device)
    h = torch.cholesky_solve(eye.expand_as(gram), chol_g)  # G^-1, O x O (tiny)

    delta = torch.zeros_like(a)  # (*B, O, d)
    ok = torch.ones((*batch, n_obs), dtype=torch.bool, device=a.device)
    failed = torch.zeros_like(ok)
    uncertified = torch.zeros_like(ok)
    sweeps = 1 if n_obs == 1 else 50
    it_count = torch.zeros(batch, dtype=torch.long, device=a.device)
    for _ in range(sweeps):
        prev = delta.clone()
        for i in range(n_obs):
            # objective in block i: h_ii ||delta_i - c_i||^2 + const
            hii = h[..., i, i].unsqueeze(-1)
            cross = torch.einsum("...k,...kj->...j", h[..., i, :], delta) - hii * delta[..., i, :]
            c = -cross / hii
            x, st = _reduced_single(
                a[..., i, :] + c, a[..., i, :], m, dd[..., i], chol_s[..., i, :, :],
                None if bb is None else bb,
            )
            act = active[..., i]
            new = torch.where(act[..., None], x - a[..., i, :], c)
            delta = delta.clone()
            delta[..., i, :] = torch.nan_to_num(new)
            # NOT_CONVERGED (d >= 3, no duality certificate): feasible, not certified
            ok[..., i] = ~act | (st == AvoidStatus.SOLVED) | (st == AvoidStatus.NOT_CONVERGED)
            uncertified[..., i] = act & (st == AvoidStatus.NOT_CONVERGED)
            failed[..., i] = act & (st == AvoidStatus.SOLVER_FAILED)
        change = (delta - prev).abs().amax((-2, -1))
        it_count = it_count + (change > 0).long()
        if n_obs == 1 or bool((change <= 1e-13 * (1 + delta.abs().amax())).all()):
            break
    converged = (delta - prev).abs().amax((-2, -1)) <= 1e-10 * (1 + delta.abs().amax())
    if n_obs == 1:  # one block: the single solve is the answer
        converged = torch.ones_like(converged)

    alpha = torch.einsum("...ik,...kj->...ij", h, delta)  # (*B, O, d)
    # w - mu = sum_i phi_i (x) alpha_i, DoF-major: (*B, O, d), (*B, O, Nf) -> (*B, d, Nf)
    dw = torch.einsum("...oj,...of->...jf", alpha, phi).flatten(-2)
    weights = mean + dw
    obj = (delta * alpha).sum((-2, -1))
    maha = torch.linalg.solve_triangular(chol_s, delta.unsqueeze(-1), upper=False)
    maha = maha.squeeze(-1).norm(dim=-1)  # (*B, O)
    z = z0 + delta
    clear = (_mdist(z - obs, m) - dd).amin(-1)

    any_active = active.any(-1)
    feasible = ok.all(-1)
    if bb is not None:
        feasible = feasible & ((maha <= bb[..., None] * (1 + 1e-7)) | ~active).all(-1)
    status = torch.full(batch, int(AvoidStatus.SOLVED), dtype=torch.long, device=a.device)
    status = torch.where(failed.any(-1), int(AvoidStatus.SOLVER_FAILED), status)
    status = torch.where(~feasible & ~failed.any(-1), int(AvoidStatus.INFEASIBLE), status)
    status = torch.where(feasible & (~converged | uncertified.any(-1)),
                         int(AvoidStatus.NOT_CONVERGED), status)
    status = torch.where(~any_active, int(AvoidStatus.CLEAR), status)
    feasible = feasible | ~any_active
    stuck = pinned.any(-1)
    status = torch.where(stuck, int(AvoidStatus.INFEASIBLE), status)
    feasible = feasible & ~stuck
    codes = torch.where(stuck, 1, torch.where(status == int(AvoidStatus.INFEASIBLE), 2, 0))
    texts = {0: "", 1: "an obstacle's clearance contains a point the ProMP fixes (zero "
             "variance at the closest time)",
             2: "no point at the clearance lies inside the Mahalanobis bound at the closest "
             "time"}
    reason = [texts[c] for c in codes.reshape(-1).tolist()]
    nan = torch.tensor(float("nan"), dtype=a.dtype, device=a.device)
    weights = torch.where(feasible[..., None], weights, nan)
    obj = torch.where(feasible, obj, nan)
    maha = torch.where(feasible, maha.amax(-1), nan)
    clear = torch.where(feasible, clear, nan)
    return AvoidResult(weights, feasible, status, promp, obj, maha, clear,
                       closest_time=t_star, iterations=it_count, info={"reason": reason})


def _nothing_to_avoid(promp: ProMP, mean: Tensor, batch: torch.Size, n_obs: int
                      ) -> AvoidResult:
    """No obstacle, or an empty batch: every problem keeps its mean, ``CLEAR`` (zero
    objective and Mahalanobis distance, infinite clearance), as trajectory mode says."""
    dev, dt = mean.device, mean.dtype
    zero = mean.new_zeros(batch)
    return AvoidResult(mean.clone(), torch.ones(batch, dtype=torch.bool, device=dev),
                       torch.full(batch, int(AvoidStatus.CLEAR), dtype=torch.long, device=dev),
                       promp, zero, zero.clone(), torch.full(batch, math.inf, dtype=dt,
                                                             device=dev),
                       closest_time=mean.new_zeros((*batch, n_obs)),
                       iterations=torch.zeros(batch, dtype=torch.long, device=dev),
                       info={"reason": [""] * math.prod(batch)})


def _mdist(x: Tensor, m: Tensor) -> Tensor:
    """Metric distance ``sqrt(x^T diag(m) x)``: ``(*, k)`` -> ``(*)``."""
    return (x.square() * m).sum(-1).clamp_min(0).sqrt()


def _closest_time(promp: ProMP, mean: Tensor, obs: Tensor, t) -> Tensor:
    """Time ``(*B, O)`` where the mean passes closest (Euclidean) to each obstacle:
    the best point of a grid, refined by golden-section search on its two cells."""
    dur = promp.duration
    grid = (torch.linspace(0, 1, 257, dtype=promp.dtype, device=promp.device) * dur
            if t is None else promp._times(t).reshape(-1))
    d, nf = promp.n_dof, promp.n_basis
    mean_v = mean.unflatten(-1, (d, nf)).unsqueeze(-3)  # (*B, 1, d, Nf)
    ygrid = promp.trajectory(mean, t=grid)  # (*B, T, d)
    dist = (ygrid.unsqueeze(-2) - obs.unsqueeze(-3)).square().sum(-1)  # (*B, T, O)
    idx = dist.argmin(-2)  # (*B, O)
    last = grid.numel() - 1
    lo = grid[(idx - 1).clamp(0, last)]
    hi = grid[(idx + 1).clamp(0, last)]

    def f(tt: Tensor) -> Tensor:
        y = torch.einsum("...jf,...f->...j", mean_v, promp.basis(tt / dur))
        return (y - obs).square().sum(-1)

    g = (math.sqrt(5) - 1) / 2
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = f(x1), f(x2)
    for _ in range(45):  # the bracket shrinks by 0.618 per evaluation
        left = f1 < f2  # the minimum lies in [lo, x2]
        hi = torch.where(left, x2, hi)
        lo = torch.where(left, lo, x1)
        x_new = torch.where(left, hi - g * (hi - lo), lo + g * (hi - lo))
        f_new = f(x_new)
        x1, f1, x2, f2 = (torch.where(left, x_new, x2), torch.where(left, f_new, f2),
                          torch.where(left, x1, x_new), torch.where(left, f1, f_new))
    best = 0.5 * (lo + hi)
    # never worse than the grid point itself
    return torch.where(f(best) <= f(grid[idx]), best, grid[idx])


# ---------------------------------------------------- the reduced d-dim problem
def _reduced_single(p: Tensor, a: Tensor, m: Tensor, dist: Tensor, chol_s: Tensor,
                    b: Tensor | None) -> tuple[Tensor, Tensor]:
    """Global solution of ``min ||x - p||^2`` s.t. ``x^T diag(m) x = D^2`` and
    ``(x - a)^T S^-1 (x - a) <= b^2`` (coordinates relative to the obstacle).

    p, a ``(*N, d)``; m ``(d,)`` (``>= 0``, not all 0); dist ``(*N,)``; chol_s
    ``(*N, d, d)`` (Cholesky of S); b ``(*N,)`` or None.
    Returns x ``(*N, d)`` and status ``(*N,)`` (SOLVED / INFEASIBLE / SOLVER_FAILED).
    """
    d = p.shape[-1]
    pos = m > 0
    if d == 1:
        return _reduced_points(p, a, m, dist, chol_s, b)
    if d == 2 and bool(pos.all()):
        return _reduced_ellipse(p, a, m, dist, chol_s, b)
    if d == 2:
        return _reduced_slab(p, a, m, dist, chol_s, b)
    return _reduced_lagrangian(p, a, m, dist, chol_s, b)


def _maha2(e: Tensor, chol_s: Tensor) -> Tensor:
    """``e^T S^-1 e`` for ``e (*N, C, d)`` and ``chol_s (*N, d, d)`` -> ``(*N, C)``."""
    y = torch.linalg.solve_triangular(chol_s.unsqueeze(-3), e.unsqueeze(-1), upper=False)
    return y.squeeze(-1).square().sum(-1)


def _pick(cand: Tensor, p: Tensor, a: Tensor, chol_s: Tensor, b: Tensor | None,
          extra_ok: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Best feasible candidate: cand ``(*N, C, d)`` -> x ``(*N, d)``, status ``(*N,)``."""
    f = (cand - p.unsqueeze(-2)).square().sum(-1)  # (*N, C)
    ok = torch.isfinite(f)
    if extra_ok is not None:
        ok = ok & extra_ok
    if b is not None:
        g = _maha2(cand - a.unsqueeze(-2), chol_s)
        ok = ok & (g <= (b.square() * (1 + 1e-9)).unsqueeze(-1))
    f = torch.where(ok, f, torch.inf)
    best = f.argmin(-1)
    x = torch.gather(cand, -2, best[..., None, None].expand(*best.shape, 1, cand.shape[-1]))
    feasible = ok.any(-1)
    status = torch.where(feasible, int(AvoidStatus.SOLVED), int(AvoidStatus.INFEASIBLE))
    return x.squeeze(-2), status


def _reduced_points(p, a, m, dist, chol_s, b):
    """d = 1: the surface is the two points ``+-D / sqrt(m)``."""
    r = dist / m[0].sqrt()
    cand = torch.stack([r, -r], -1).unsqueeze(-1)  # (*N, 2, 1)
    return _pick(cand, p, a, chol_s, b)


def _reduced_slab(p, a, m, dist, chol_s, b):
    """d = 2 with one zero metric entry: the surface is two lines ``x_i = +-c``.

    On each line the objective is ``(+-c - p_i)^2 + (x_j - p_j)^2`` and the bound an
    interval of ``x_j`` (a quadratic inequality), so the optimum is ``p_j``
    clamped to that interval: exact."""
    i = int(torch.nonzero(m > 0)[0])
    j = 1 - i
    c = dist / m[i].sqrt()  # (*N,)
    ei = torch.zeros(2, dtype=p.dtype, device=p.device)
    ei[i] = 1.0
    ej = 1.0 - ei
    cands, oks = [], []
    for sign in (1.0, -1.0):
        xi = sign * c
        if b is None:
            xj = p[..., j]
            okl = torch.ones_like(xi, dtype=torch.bool)
        else:
            # e = x - a = (xi - a_i) e_i + s e_j; ||L^-1 e||^2 = |al + s be|^2 <= b^2
            al = torch.linalg.solve_triangular(
                chol_s, ((xi - a[..., i])[..., None] * ei).unsqueeze(-1), upper=False
            ).squeeze(-1)
            be = torch.linalg.solve_triangular(
                chol_s, ej.expand_as(a).unsqueeze(-1), upper=False
            ).squeeze(-1)
            qa = be.square().sum(-1)
            qb = (al * be).sum(-1)
            qc = al.square().sum(-1) - b.square()
            disc = qb.square() - qa * qc
            okl = disc >= 0
            sq = disc.clamp_min(0).sqrt()
            s_lo, s_hi = (-qb - sq) / qa, (-qb + sq) / qa
            s = (p[..., j] - a[..., j]).clamp(min=s_lo, max=s_hi)
            xj = a[..., j] + s
        x = xi[..., None] * ei + xj[..., None] * ej
        cands.append(x)
        oks.append(okl)
    cand = torch.stack(cands, -2)
    # the quadratic interval is exact; _pick re-checks the bound with a tolerance
    return _pick(cand, p, a, chol_s, b, torch.stack(oks, -1))


def _trig_eval(k: Tensor, th: Tensor) -> Tensor:
    """``k0 + k1 cos + k2 sin + k3 cos 2th + k4 sin 2th``: k ``(*N, 5)``, th ``(*N, C)``."""
    k = k.unsqueeze(-2)
    return (k[..., 0] + k[..., 1] * th.cos() + k[..., 2] * th.sin()
            + k[..., 3] * (2 * th).cos() + k[..., 4] * (2 * th).sin())


def _trig_deriv(k: Tensor) -> Tensor:
    """Coefficients of the derivative of a degree-2 trigonometric polynomial."""
    z = torch.zeros_like(k[..., 0])
    return torch.stack([z, k[..., 2], -k[..., 1], 2 * k[..., 4], -2 * k[..., 3]], -1)


def _trig_roots(k: Tensor) -> Tensor:
    """All (up to 4) roots of a degree-2 trigonometric polynomial, ``(*N, 5)`` ->
    angles ``(*N, 4)``: eigenvalues of the companion matrix of ``z^2 p(z)`` in
    ``z = e^{i th}``, then Newton-polished on the real function. Spurious angles
    (complex roots) are returned too; callers treat all as candidates."""
    # no NaN/inf may reach LAPACK (it aborts the process): such rows get a benign
    # polynomial and NaN angles back (callers drop non-finite candidates)
    bad = ~torch.isfinite(k).all(-1)
    benign = torch.zeros_like(k)
    benign[..., 3] = 1.0  # cos 2th: roots at +-pi/4, +-3pi/4
    k = torch.where(bad[..., None], benign, k)
    kc = k.to(torch.complex128 if k.dtype == torch.float64 else torch.complex64)
    c4 = (kc[..., 3] - 1j * kc[..., 4]) / 2
    c3 = (kc[..., 1] - 1j * kc[..., 2]) / 2
    c2 = kc[..., 0]
    c1 = c3.conj()
    c0 = c4.conj()
    scale = k.abs().amax(-1).clamp_min(torch.finfo(k.dtype).tiny)
    tiny = 1e-13 * scale
    # a vanishing leading coefficient (degree drop) only sends two roots to infinity
    c4 = torch.where(c4.abs() < tiny, tiny.to(c4.dtype), c4)
    comp = torch.zeros(*k.shape[:-1], 4, 4, dtype=kc.dtype, device=k.device)
    comp[..., 0, :] = -torch.stack([c3, c2, c1, c0], -1) / c4.unsqueeze(-1)
    comp[..., 1, 0] = 1
    comp[..., 2, 1] = 1
    comp[..., 3, 2] = 1
    ok = torch.isfinite(torch.view_as_real(comp)).flatten(-3).all(-1)
    comp = torch.where(ok[..., None, None], comp, torch.zeros_like(comp))  # finite always
    bad = bad | ~ok
    th = torch.linalg.eigvals(comp).angle().to(k.dtype)  # (*N, 4)
    dk = _trig_deriv(k)
    for _ in range(4):
        v, dv = _trig_eval(k, th), _trig_eval(dk, th)
        step = torch.where(dv.abs() > 1e-300, v / dv, torch.zeros_like(v))
        nxt = th - step.clamp(-0.5, 0.5)
        better = _trig_eval(k, nxt).abs() <= v.abs()
        th = torch.where(better, nxt, th)
    return torch.where(bad[..., None], torch.full_like(th, float("nan")), th)


def _reduced_ellipse(p, a, m, dist, chol_s, b):
    """d = 2, both metric entries positive: the surface is the ellipse
    ``x = (r1 cos th, r2 sin th)``. The objective and the bound are degree-2
    trigonometric polynomials in ``th``; the optimum over the feasible arcs is a
    stationary point of the objective or an arc end (a root of ``g - b^2``), all
    of them roots of quartics: enumerate, keep the feasible, take the best."""
    r = dist.unsqueeze(-1) / m.sqrt()  # (*N, 2)
    r1, r2 = r[..., 0], r[..., 1]
    p1, p2 = p[..., 0], p[..., 1]
    zero = torch.zeros_like(r1)
    kf = torch.stack([(r1.square() + r2.square()) / 2 + p.square().sum(-1),
                      -2 * p1 * r1, -2 * p2 * r2, (r1.square() - r2.square()) / 2, zero], -1)
    ths = [_trig_roots(_trig_deriv(kf))]
    if b is not None:
        # g(th) = ||B c(th) - beta||^2, B = L^-1 diag(r), beta = L^-1 a
        bm = torch.linalg.solve_triangular(chol_s, torch.diag_embed(r), upper=False)
        beta = torch.linalg.solve_triangular(chol_s, a.unsqueeze(-1), upper=False).squeeze(-1)
        gm = bm.mT @ bm
        q = (bm.mT @ beta.unsqueeze(-1)).squeeze(-1)
        kg = torch.stack([(gm[..., 0, 0] + gm[..., 1, 1]) / 2 + beta.square().sum(-1)
                          - b.square(), -2 * q[..., 0], -2 * q[..., 1],
                          (gm[..., 0, 0] - gm[..., 1, 1]) / 2, gm[..., 0, 1]], -1)
        ths.append(_trig_roots(kg))
    fixed = torch.arange(4, dtype=p.dtype, device=p.device) * (math.pi / 2)
    ths.append(fixed.expand(*p.shape[:-1], 4))
    th = torch.cat(ths, -1)  # (*N, C)
    cand = torch.stack([r1.unsqueeze(-1) * th.cos(), r2.unsqueeze(-1) * th.sin()], -1)
    return _pick(cand, p, a, chol_s, b)


# ------------------------------------------------------------ d >= 3 (secular)
def _secular(c: Tensor, lam: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """Global ``min ||y - c||^2`` s.t. ``sum_i lam_i y_i^2 = D^2`` (``lam >= 0``).

    The stationary points are ``y_i = c_i / (1 + nu lam_i)``; the global minimum
    is the root of the secular equation with ``1 + nu max(lam) > 0`` (unique there,
    the function is decreasing), found by bisection on ``s = 1 + nu max(lam)``;
    the "hard case" (``c`` orthogonal to the top eigenspace) is handled
    explicitly. c, lam ``(*N, k)``, dist ``(*N,)`` -> y ``(*N, k)``, ok ``(*N,)``.
    """
    lmax = lam.amax(-1, keepdim=True)
    rr = lam / lmax  # in [0, 1]
    top = rr >= 1 - 1e-12
    d2 = dist.square()

    def g(s: Tensor) -> Tensor:
        den = (1 - rr) + s.unsqueeze(-1) * rr
        return (lam * c.square() / den.square()).sum(-1) - d2

    hi = torch.ones_like(dist)
    for _ in range(200):
        need = g(hi) > 0
        if not bool(need.any()):
            break
        hi = torch.where(need, 2 * hi, hi)
    lo = torch.zeros_like(dist)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        pos = g(mid) > 0
        lo = torch.where(pos, mid, lo)
        hi = torch.where(pos, hi, mid)
    s = hi
    y = c / ((1 - rr) + s.unsqueeze(-1) * rr)
    # hard case: the top part of c vanishes and g(0+) <= 0
    ctop = (c.square() * top).sum(-1)
    rest = torch.where(top, torch.zeros_like(c), c / (1 - rr).clamp_min(1e-300))
    g0 = (lam * rest.square()).sum(-1) - d2
    scale = d2 / lmax.squeeze(-1)
    hard = (ctop <= 1e-24 * scale) & (g0 <= 0)
    first = top & (torch.cumsum(top.long(), -1) == 1)
    direction = torch.where(ctop.unsqueeze(-1) > 0, c * top, first.to(c.dtype))
    direction = direction / direction.norm(dim=-1, keepdim=True)
    yh = rest + direction * (-g0 / lmax.squeeze(-1)).clamp_min(0).sqrt().unsqueeze(-1)
    y = torch.where(hard.unsqueeze(-1), yh, y)
    ok = torch.isfinite(y).all(-1) & (g(hi) <= 0)
    return y, ok | hard


def _closest_on_quadric(c: Tensor, q: Tensor, nmat: Tensor, dist: Tensor
                        ) -> tuple[Tensor, Tensor]:
    """Global ``min (x - c)^T Q (x - c)`` s.t. ``x^T N x = D^2``; Q SPD, N PSD
    ``(*N, k, k)``: whiten Q, diagonalise the metric, solve the secular equation."""
    rq = robust_cholesky(q, "Q")
    kmat = torch.linalg.solve_triangular(rq, symmetrize(nmat), upper=False)
    cmat = torch.linalg.solve_triangular(rq, kmat.mT, upper=False)  # R^-1 N R^-T
    lam, u = torch.linalg.eigh(symmetrize(cmat))
    lam = lam.clamp_min(0)
    cw = (u.mT @ (rq.mT @ c.unsqueeze(-1))).squeeze(-1)
    y, ok = _secular(cw, lam, dist)
    x = torch.linalg.solve_triangular(rq.mT, (u @ y.unsqueeze(-1)), upper=True).squeeze(-1)
    return x, ok


def _reduced_lagrangian(p, a, m, dist, chol_s, b):
    """d >= 3. Unbounded: the closest point on the ellipsoid (secular equation).
    Bounded: in ``xi = L^-1 x`` the Lagrangian ``||x - p||^2 + mu ||L^-1 (x - a)||^2``
    is a quadratic whose minimum over the surface is again a secular problem; the
    Mahalanobis value decreases with ``mu``, and bisection finds the ``mu`` where it
    equals ``b^2``. Reaching it certifies the global optimum (weak duality); where
    the minimiser jumps across ``b^2`` (a duality gap) the feasible side is returned
    with status ``NOT_CONVERGED``."""
    mm = torch.diag_embed(m).expand(*p.shape[:-1], m.numel(), m.numel())
    eye = torch.eye(p.shape[-1], dtype=p.dtype, device=p.device)
    x0, ok0 = _closest_on_quadric(p, eye.expand_as(mm), mm, dist)
    fail = torch.where(ok0, int(AvoidStatus.SOLVED), int(AvoidStatus.SOLVER_FAILED))
    if b is None:
        return x0, fail
    ll = chol_s
    nmat = ll.mT @ mm @ ll  # metric in xi coordinates
    alpha = torch.linalg.solve_triangular(ll, a.unsqueeze(-1), upper=False).squeeze(-1)
    ltp = (ll.mT @ p.unsqueeze(-1)).squeeze(-1)
    gram = ll.mT @ ll
    b2 = b.square()

    def solve(mu: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        qm = gram + mu[..., None, None] * eye
        ctr = torch.linalg.solve(qm, (ltp + mu.unsqueeze(-1) * alpha).unsqueeze(-1)).squeeze(-1)
        xi, okk = _closest_on_quadric(ctr, qm, nmat, dist)
        return (ll @ xi.unsqueeze(-1)).squeeze(-1), (xi - alpha).square().sum(-1), okk

    # feasibility: the smallest Mahalanobis value on the surface (mu -> infinity)
    xi_min, okm = _closest_on_quadric(alpha, eye.expand_as(mm), nmat, dist)
    gmin = (xi_min - alpha).square().sum(-1)
    feasible = gmin <= b2 * (1 + 1e-9)
    g0 = _maha2((x0 - a).unsqueeze(-2), ll).squeeze(-1)
    inside = g0 <= b2
    mu_lo = torch.zeros_like(b2)
    mu_hi = torch.ones_like(b2)
    for _ in range(80):
        _, gh, _ = solve(mu_hi)
        need = (gh > b2) & feasible & ~inside
        if not bool(need.any()):
            break
        mu_hi = torch.where(need, 4 * mu_hi, mu_hi)
    for _ in range(60):
        mid = 0.5 * (mu_lo + mu_hi)
        _, gm, _ = solve(mid)
        over = gm > b2
        mu_lo = torch.where(over, mid, mu_lo)
        mu_hi = torch.where(over, mu_hi, mid)
    xb, gb, okb = solve(mu_hi)
    certified = (gb - b2).abs() <= 1e-6 * b2
    x = torch.where(inside.unsqueeze(-1), x0, xb)
    # a duality gap leaves the feasible side; fall back to the Mahalanobis-closest point
    x = torch.where((~inside & ~(gb <= b2 * (1 + 1e-9))).unsqueeze(-1),
                    (ll @ xi_min.unsqueeze(-1)).squeeze(-1), x)
    status = torch.full_like(mu_lo, int(AvoidStatus.SOLVED), dtype=torch.long)
    status = torch.where(~inside & ~certified, int(AvoidStatus.NOT_CONVERGED), status)
    status = torch.where(~feasible, int(AvoidStatus.INFEASIBLE), status)
    status = torch.where(~(ok0 & okm & okb), int(AvoidStatus.SOLVER_FAILED), status)
    return x, status

"""Batched solver for the trajectory-mode SCP subproblems (thousands at once, in torch).

Each problem ``i`` of a batch, in whitened coordinates ``w = mu + L u``::

    min  1/2 u^T (diag(D) + V V^T) u + c^T u  (+ pen * 1^T e)
    s.t. G u >= h                  (clearance rows; ``G u + e >= h, e >= 0`` when elastic)
         lo <= A u <= hi           (position bounds, ``A`` shared or per problem)
         ||u|| <= b                (Mahalanobis ball)
         ||u - u_k|| <= rho        (trust region)

Method: a primal-dual interior point method (CVXOPT's ``coneqp`` scheme) with
Nesterov-Todd scaling for the two second-order cones and Mehrotra's
predictor-corrector. The Newton system is reduced to the ``(n_x, n_x)`` dense
system ``P + G^T W^-2 G`` of each problem (``n_x = n`` or ``n + rows`` when
elastic); the cones contribute identity-plus-rank-two terms, shared ``A`` enters
by broadcasting (never expanded), and it is solved by a batched Cholesky with
static regularisation and one step of iterative refinement. Problems that
converge leave the active set (the tensors are compacted), so the cost follows
the unfinished ones.

Infeasibility: a problem the IPM does not solve within ``max_iter`` (or whose
iterates stop being finite) is handed to a phase-one problem,
``min t`` s.t. every non-elastic row relaxed by ``t`` (rows normalised, so ``t``
is a distance in ``u``) and both balls' radii by ``t``, with ``t >= -1``. That
problem is strictly feasible by construction, so the same IPM solves it; its
optimum is ``> 0`` exactly when the original constraints have no common point,
and the status is then ``INFEASIBLE`` (the phase-one dual objective, a lower
bound on ``t``, is stored as the certificate). Otherwise the status is
``MAX_ITER``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import torch
from torch import Tensor

__all__ = ["QPSolution", "QPStatus", "solve_qp"]


class QPStatus(IntEnum):
    """Per-problem outcome of :func:`solve_qp`."""

    #: Converged: residuals and duality gap below ``tol`` (relative).
    SOLVED = 0
    #: The constraints have no common point (phase-one optimum ``> 0``).
    INFEASIBLE = 1
    #: Not converged in ``max_iter`` iterations and not proven infeasible.
    MAX_ITER = 2


@dataclass
class QPSolution:
    """Result of :func:`solve_qp` for a batch ``(B,)``.

    ``u (B, n)``; ``status (B,)`` :class:`QPStatus` codes; ``iterations (B,)``
    (main IPM plus phase one); ``objective (B,)`` the primal objective (including the
    elastic penalty); ``slack (B, m)`` elastic slacks (zeros when not elastic);
    multipliers ``z_clear (B, m)`` (zero on masked rows), ``z_lo``/``z_hi`` ``(B, r)``,
    ``nu_ball``/``nu_trust`` ``(B,)``; ``certificate (B,)`` the phase-one lower bound
    on the relaxation ``t`` (NaN where phase one was not run). Entries of problems
    not SOLVED are the last iterate."""

    u: Tensor
    status: Tensor
    iterations: Tensor
    objective: Tensor
    slack: Tensor
    z_clear: Tensor
    z_lo: Tensor
    z_hi: Tensor
    nu_ball: Tensor
    nu_trust: Tensor
    certificate: Tensor

    def active_clearance(self, tol: float = 1e-6) -> Tensor:
        """``(B, m)`` bool: clearance rows with a multiplier above ``tol`` (relative to
        the largest one of the problem, at least ``tol``)."""
        if self.z_clear.shape[-1] == 0:
            return torch.zeros_like(self.z_clear, dtype=torch.bool)
        scale = self.z_clear.abs().amax(-1, keepdim=True).clamp_min(1.0)
        return self.z_clear > tol * scale


# =============================================================== cone blocks
class _Lin:
    """Non-negative rows ``s = h - mask * (G x[:nb]) >= 0``; ``G (m, nb)`` shared or
    ``(B, m, nb)``; masked rows read ``s = 1``."""

    def __init__(self, g: Tensor, h: Tensor, mask: Tensor, nx: int) -> None:
        self.g, self.mask, self.nx, self.nb = g, mask, nx, g.shape[-1]
        self.h = torch.where(mask > 0, h, torch.ones_like(h))
        self.deg = h.shape[-1]

    def take(self, idx: Tensor) -> _Lin:
        out = _Lin.__new__(_Lin)
        out.g = self.g if self.g.ndim == 2 else self.g[idx]
        out.h, out.mask, out.nx, out.nb, out.deg = self.h[idx], self.mask[idx], self.nx, \
            self.nb, self.deg
        return out

    def mv(self, x: Tensor) -> Tensor:
        return self.mask * _bmv(self.g, x[:, :self.nb])

    def rmv(self, y: Tensor) -> Tensor:
        return _pad(_bmtv(self.g, self.mask * y), self.nx)

    def gram(self, sig: Tensor) -> Tensor:
        gt = self.g.transpose(-1, -2)
        return torch.matmul(gt * (self.mask * sig)[:, None, :], self.g)  # (B, nb, nb)

    def unit(self, like: Tensor) -> Tensor:
        return torch.ones_like(like)


class _Soc:
    """Second-order cone ``s = (h0 - g0 . x, x[:n] - center)``, ``||s_1|| <= s_0``."""

    deg = 1

    def __init__(self, h0: Tensor, g0: Tensor | None, center: Tensor, nx: int) -> None:
        self.h0, self.g0, self.center, self.nx = h0, g0, center, nx
        self.n = center.shape[-1]
        self.h = torch.cat([h0[:, None], -center], -1)

    def take(self, idx: Tensor) -> _Soc:
        return _Soc(self.h0[idx], None if self.g0 is None else self.g0[idx],
                    self.center[idx], self.nx)

    def mv(self, x: Tensor) -> Tensor:
        g0x = x.new_zeros(x.shape[0]) if self.g0 is None else (self.g0 * x).sum(-1)
        return torch.cat([g0x[:, None], -x[:, :self.n]], -1)

    def rmv(self, y: Tensor) -> Tensor:
        r = _pad(-y[:, 1:], self.nx)
        return r if self.g0 is None else r + self.g0 * y[:, :1]

    def unit(self, like: Tensor) -> Tensor:
        e = torch.zeros_like(like)
        e[:, 0] = 1
        return e


def _bmv(g: Tensor, x: Tensor) -> Tensor:
    """``g x`` for ``g (m, k)`` shared (one GEMM) or ``(B, m, k)`` (bmm)."""
    if g.ndim == 2:
        return x @ g.transpose(0, 1)
    return torch.bmm(g, x[..., None]).squeeze(-1)


def _bmtv(g: Tensor, y: Tensor) -> Tensor:
    """``g^T y`` for ``g (m, k)`` or ``(B, m, k)``, ``y (B, m)``."""
    if g.ndim == 2:
        return y @ g
    return torch.bmm(y[:, None, :], g).squeeze(1)


def _pad(r: Tensor, nx: int) -> Tensor:
    return r if r.shape[-1] == nx else torch.nn.functional.pad(r, (0, nx - r.shape[-1]))


# SOC algebra (Jordan product, its inverse, NT scaling); x (B, k+1)
def _jdot(x: Tensor) -> Tensor:
    return x[:, 0] ** 2 - x[:, 1:].square().sum(-1)


def _circ(x: Tensor, y: Tensor) -> Tensor:
    """Jordan product ``(x . y, x_0 y_1 + y_0 x_1)`` (no concatenation: fewer ops)."""
    out = x[:, :1] * y + y[:, :1] * x
    out[:, 0] = (x * y).sum(-1)
    return out


def _circ_solve(lam: Tensor, v: Tensor) -> Tensor:
    """``t`` with ``lam o t = v``."""
    t0 = (lam[:, 0] * v[:, 0] - (lam[:, 1:] * v[:, 1:]).sum(-1)) / _jdot(lam)
    out = (v - t0[:, None] * lam) / lam[:, :1]
    out[:, 0] = t0
    return out


def _nt(s: Tensor, z: Tensor):
    """Nesterov-Todd scaling ``W = beta (2 v v^T - J)`` with ``W z = W^-1 s = lam``."""
    ss, zz = _jdot(s).clamp_min(1e-300).sqrt(), _jdot(z).clamp_min(1e-300).sqrt()
    sb, zb = s / ss[:, None], z / zz[:, None]
    gam = ((1 + (sb * zb).sum(-1)) / 2).clamp_min(1e-300).sqrt()
    wb = (sb + _jv(zb)) / (2 * gam[:, None])
    v = wb.clone()
    v[:, 0] += 1
    v = v / (2 * (wb[:, 0] + 1)).sqrt()[:, None]
    beta = (ss / zz).sqrt()
    return beta, v


def _jv(v: Tensor) -> Tensor:
    """``J v`` with ``J = diag(1, -1, ..., -1)``."""
    out = v.neg()
    out[:, 0] = v[:, 0]
    return out


def _w_apply(beta, v, x, inverse: bool = False):
    if inverse:
        a = _jv(v)
        return (2 * a * (a * x).sum(-1, keepdim=True) - _jv(x)) / beta[:, None]
    return beta[:, None] * (2 * v * (v * x).sum(-1, keepdim=True) - _jv(x))


def _soc_step(lam: Tensor, d: Tensor) -> Tensor:
    """Largest ``alpha`` with ``lam + alpha d`` in the cone (``inf`` if none)."""
    a = _jdot(d)
    b = lam[:, 0] * d[:, 0] - (lam[:, 1:] * d[:, 1:]).sum(-1)
    c = _jdot(lam).clamp_min(0)
    disc = b * b - a * c
    sq = disc.clamp_min(0).sqrt()
    qq = -(b + torch.where(b >= 0, sq, -sq))
    inf = torch.full_like(a, float("inf"))
    r1 = torch.where(a != 0, qq / torch.where(a != 0, a, 1.0), inf)
    r2 = torch.where(qq != 0, c / torch.where(qq != 0, qq, 1.0), inf)
    r1 = torch.where(r1 > 0, r1, inf)
    r2 = torch.where(r2 > 0, r2, inf)
    alpha = torch.minimum(r1, r2)
    # no real root: the cone is never left (q > 0 throughout) unless d leaves the nappe
    alpha = torch.where(disc < 0, inf, alpha)
    return torch.where(c <= 0, torch.zeros_like(alpha), alpha)


class _Elastic(_Lin):
    """Elastic clearance rows ``G u + e >= h`` and ``e >= 0`` on ``x = (u, e)``:
    ``s = (G u + e - h, e)``, ``G (B, m, n)``."""

    def __init__(self, g: Tensor, h: Tensor, mask: Tensor, nx: int) -> None:
        self.gc, self.mask, self.nx, self.nb = g, torch.cat([mask, mask], -1), nx, nx
        self.m, self.n = g.shape[1], g.shape[2]
        hh = torch.cat([-h, torch.zeros_like(h)], -1)
        self.h = torch.where(self.mask > 0, hh, torch.ones_like(hh))
        self.deg = 2 * self.m
        self.g = g  # for phase one's row norms (unused: elastic rows are dropped there)

    def take(self, idx: Tensor) -> _Elastic:
        out = _Elastic.__new__(_Elastic)
        out.gc = out.g = self.gc[idx]
        out.mask, out.h = self.mask[idx], self.h[idx]
        out.nx, out.nb, out.m, out.n, out.deg = self.nx, self.nb, self.m, self.n, self.deg
        return out

    def mv(self, x: Tensor) -> Tensor:
        u, e = x[:, :self.n], x[:, self.n:]
        gu = _bmv(self.gc, u)
        return self.mask * torch.cat([-(gu + e), -e], -1)

    def rmv(self, y: Tensor) -> Tensor:
        y = self.mask * y
        yc, ye = y[:, :self.m], y[:, self.m:]
        ru = -_bmtv(self.gc, yc)
        return torch.cat([ru, -(yc + ye)], -1)


# ====================================================== Newton system solvers
class _DenseHess:
    """Dense ``P (B, nx, nx)``; Newton systems ``P + sum G^T W^-2 G`` by Cholesky."""

    def __init__(self, pmat: Tensor, init_reg: float = 0.0) -> None:
        self.pmat, self.init_reg = pmat, init_reg
        self.reg = 1e-13 * (1 + pmat.diagonal(dim1=-2, dim2=-1).abs().amax(-1))

    def take(self, idx: Tensor) -> _DenseHess:
        out = _DenseHess.__new__(_DenseHess)
        out.pmat, out.reg, out.init_reg = self.pmat[idx], self.reg[idx], self.init_reg
        return out

    def pmv(self, x: Tensor) -> Tensor:
        return torch.matmul(self.pmat, x[..., None]).squeeze(-1)

    def factor(self, blks, sigs, init: bool = False):
        k = self.pmat.clone()
        for blk, sg in zip(blks, sigs, strict=True):
            if isinstance(blk, _Lin):
                k[:, :blk.nb, :blk.nb] += blk.gram(sg)
            else:
                beta, v = sg
                a = _jv(v)
                # G^T W^-2 G = beta^-2 (G^T G + U C U^T), U = G^T [a, v], C = [[4a.a, -2], [-2, 0]]
                uu = torch.stack([blk.rmv(a), blk.rmv(v)], -1)  # (B, nx, 2)
                inv_b2 = beta.pow(-2)
                aa = a.square().sum(-1)
                cu = torch.stack([4 * aa[:, None] * uu[..., 0] - 2 * uu[..., 1],
                                  -2 * uu[..., 0]], -1)
                if blk.g0 is not None:
                    uu = torch.cat([uu, blk.g0[..., None]], -1)
                    cu = torch.cat([cu, blk.g0[..., None]], -1)
                k.baddbmm_(cu * inv_b2[:, None, None], uu.transpose(-1, -2))
                dg = k.diagonal(dim1=-2, dim2=-1)
                dg[:, :blk.n] += inv_b2[:, None]
        reg = self.reg + (self.init_reg if init else 0.0)
        k.diagonal(dim1=-2, dim2=-1).add_(reg[:, None])
        return _chol_solver(k)


def _chol_solver(k: Tensor):
    """A solve ``k^-1 r`` (with one step of iterative refinement) by Cholesky; where the
    factorisation fails, a stronger diagonal shift."""
    chol, info = torch.linalg.cholesky_ex(k)
    bad = info > 0
    if bool(bad.any()):
        dmax = k.diagonal(dim1=-2, dim2=-1).abs().amax(-1)
        kfix = k.clone()
        kfix.diagonal(dim1=-2, dim2=-1).add_((1e-8 * (1 + dmax))[:, None])
        chol2, _ = torch.linalg.cholesky_ex(kfix)
        chol = torch.where(bad[:, None, None], chol2, chol)

    def solve(r: Tensor) -> Tensor:
        x = torch.cholesky_solve(r[..., None], chol)
        res = r[..., None] - torch.matmul(k, x)
        return (x + torch.cholesky_solve(res, chol)).squeeze(-1)

    return solve


class _StructHess:
    """The subproblem's own structure: ``P = diag(D) + V V^T`` on ``u`` (zero on the
    elastic slacks), blocks in :func:`solve_qp`'s order (clearance, bounds, cones).

    The Newton system over ``(u, e)`` is reduced to ``u`` (the slacks' block is
    diagonal); the ``u`` system is ``diag(Dg) + F S F^T (+ A^T S_A A)`` with ``Dg``
    the diagonal (``D`` plus the cones' ``beta^-2``), ``F`` the clearance rows, the
    cones' rank-one terms (the ``u``-block of an SOC's ``W^-2`` is
    ``beta^-2 (I + 8 (1 + |v_1|^2) v_1 v_1^T)``) and ``V``. Without bound rows and with
    fewer such columns than ``n`` it is solved through Woodbury's identity (a
    ``(k, k)`` Cholesky of ``S^-1 + F^T Dg^-1 F``), else densely; both refined once
    against the exact product."""

    def __init__(self, d: Tensor, v: Tensor | None, n: int, elastic: bool, n_clear: int,
                 has_box: bool) -> None:
        self.d, self.v, self.n, self.elastic = d, v, n, elastic
        self.n_clear, self.has_box = n_clear, has_box

    def take(self, idx: Tensor) -> _StructHess:
        return _StructHess(self.d[idx], None if self.v is None else self.v[idx], self.n,
                           self.elastic, self.n_clear, self.has_box)

    def pmv(self, x: Tensor) -> Tensor:
        u = x[:, :self.n]
        pu = self.d * u
        if self.v is not None:
            pu = pu + torch.matmul(self.v, torch.matmul(self.v.transpose(-1, -2),
                                                        u[..., None])).squeeze(-1)
        return _pad(pu, x.shape[-1])

    def factor(self, blks, sigs, init: bool = False):
        n = self.n
        j = 0
        dg = self.d.clone()
        cols, wts = [], []
        g = None
        w_e = None
        if self.n_clear:
            blk, sg = blks[0], sigs[0]
            if self.elastic:
                m = blk.m
                sc, se = sg[:, :m] * blk.mask[:, :m], sg[:, m:] * blk.mask[:, m:]
                tot = (sc + se).clamp_min(1e-300)
                sig_c = sc * se / tot
                g = blk.gc
                w_e = (sc, tot)
            else:
                sig_c = sg * blk.mask
                g = blk.g  # = -G (sign is immaterial in G^T S G)
            j = 1
        box = None
        if self.has_box:
            box = (blks[j].g, sigs[j] * blks[j].mask + sigs[j + 1] * blks[j + 1].mask)
            j += 2
        for beta, v in sigs[j:]:
            inv_b2 = beta.pow(-2)
            dg = dg + inv_b2[:, None]
            v1 = v[:, 1:]
            cols.append(v1[..., None])
            wts.append((8 * inv_b2 * (1 + v1.square().sum(-1)))[:, None])
        if self.v is not None:
            cols.append(self.v)
            wts.append(torch.ones_like(self.v[:, 0, :]))
        fcols = torch.cat(cols, -1) if cols else None
        fw = torch.cat(wts, -1) if wts else None
        k = (0 if g is None else g.shape[1]) + (0 if fcols is None else fcols.shape[-1])
        dg = dg + 1e-13 * (1 + dg.amax(-1, keepdim=True))

        def hmv(x):  # the exact u-system product
            y = dg * x
            if g is not None:
                y = y + _bmtv(g, sig_c * _bmv(g, x))
            if fcols is not None:
                y = y + torch.matmul(fcols, (fw * torch.matmul(fcols.transpose(-1, -2),
                                                               x[..., None]).squeeze(-1))
                                     [..., None]).squeeze(-1)
            if box is not None:
                a, sa = box
                y = y + _bmtv(a, sa * _bmv(a, x))
            return y

        if k == 0 and box is None:
            def usolve(r):
                return r / dg
        elif box is None and k < n:
            # Woodbury: (Dg + F S F^T)^-1 = Dg^-1 - Dg^-1 F (S^-1 + F^T Dg^-1 F)^-1 F^T Dg^-1
            parts, sw = [], []
            if g is not None:
                parts.append(g.transpose(-1, -2))
                sw.append(sig_c)
            if fcols is not None:
                parts.append(fcols)
                sw.append(fw)
            ff = torch.cat(parts, -1)  # (B, n, k)
            s_all = torch.cat(sw, -1)
            sinv = torch.where(s_all > 1e-30, 1 / s_all.clamp_min(1e-30),
                               torch.full_like(s_all, 1e30))
            fd = ff / dg[..., None]
            cap = torch.matmul(ff.transpose(-1, -2), fd)
            cap.diagonal(dim1=-2, dim2=-1).add_(sinv)
            chol, info = torch.linalg.cholesky_ex(cap)
            if bool((info > 0).any()):
                cap.diagonal(dim1=-2, dim2=-1).add_(
                    1e-10 * (1 + cap.diagonal(dim1=-2, dim2=-1).abs().amax(-1, keepdim=True)))
                chol, _ = torch.linalg.cholesky_ex(cap)

            def usolve(r):
                y = r / dg
                t = torch.cholesky_solve(torch.matmul(ff.transpose(-1, -2), y[..., None]), chol)
                return y - torch.matmul(fd, t).squeeze(-1)
        else:
            kd = torch.diag_embed(dg)
            if g is not None:
                kd = kd + torch.matmul(g.transpose(-1, -2) * sig_c[:, None, :], g)
            if fcols is not None:
                kd = kd + torch.matmul(fcols * fw[:, None, :], fcols.transpose(-1, -2))
            if box is not None:
                a, sa = box
                kd = kd + torch.matmul(a.transpose(-1, -2) * sa[:, None, :], a)
            chol, info = torch.linalg.cholesky_ex(kd)
            if bool((info > 0).any()):
                kd.diagonal(dim1=-2, dim2=-1).add_(
                    1e-10 * (1 + kd.diagonal(dim1=-2, dim2=-1).abs().amax(-1, keepdim=True)))
                chol, _ = torch.linalg.cholesky_ex(kd)

            def usolve(r):
                return torch.cholesky_solve(r[..., None], chol).squeeze(-1)

        def solve(r: Tensor) -> Tensor:
            ru = r[:, :n]
            if w_e is not None:  # eliminate the slacks: K_ue = G^T S_c, K_ee = S_c + S_e
                sc, tot = w_e
                re = r[:, n:]
                ru = ru - _bmtv(g, sc * re / tot)
            du = usolve(ru)
            du = du + usolve(ru - hmv(du))  # iterative refinement
            if w_e is None:
                return du
            de = (re - sc * _bmv(g, du)) / tot
            return torch.cat([du, de], -1)

        return solve


def _winv(b, sc, y: Tensor) -> Tensor:
    return y / sc[0] if isinstance(b, _Lin) else _w_apply(sc[0], sc[1], y, True)


def _wmul(b, sc, y: Tensor) -> Tensor:
    return y * sc[0] if isinstance(b, _Lin) else _w_apply(sc[0], sc[1], y)


def _newton(blks, scal, rz, rx, solve, ts):
    """Direction for ``lam o (W dz + W^-1 ds) = lam o t`` (and the linear equations)."""
    u = [_winv(b, sc, _winv(b, sc, r) + t) for b, sc, r, t in
         zip(blks, scal, rz, ts, strict=True)]  # W^-1 (W^-1 rz + t)
    rhs = -rx - sum((b.rmv(ui) for b, ui in zip(blks, u, strict=True)), torch.zeros_like(rx))
    dx = solve(rhs)
    dz = [_winv(b, sc, _winv(b, sc, b.mv(dx))) + ui for b, sc, ui in
          zip(blks, scal, u, strict=True)]
    ds = [-r - b.mv(dx) for b, r in zip(blks, rz, strict=True)]
    return dx, ds, dz


def _step(blks, scal, lam, ds, dz, like: Tensor) -> Tensor:
    """Largest step keeping ``s`` and ``z`` in their cones (scaled: ``lam + a d``)."""
    alpha = torch.full_like(like, float("inf"))
    for b, sc, li, dsi, dzi in zip(blks, scal, lam, ds, dz, strict=True):
        dst, dzt = _winv(b, sc, dsi), _wmul(b, sc, dzi)
        if isinstance(b, _Lin):
            for dd in (dst, dzt):
                r = torch.where(dd < 0, -li / dd.clamp_max(-1e-300),
                                torch.full_like(dd, float("inf")))
                alpha = torch.minimum(alpha, r.amin(-1))
        else:
            alpha = torch.minimum(alpha, torch.minimum(_soc_step(li, dst), _soc_step(li, dzt)))
    return alpha


# =================================================================== the IPM
def _ipm(hess, q: Tensor, blocks: list, tol: float, max_iter: int, stall: bool = True):
    """Solve ``min 1/2 x^T P x + q^T x  s.t.  h - G x in K`` for ``(B,)`` problems;
    ``hess`` is a :class:`_DenseHess` or :class:`_StructHess` (``P`` and the Newton
    systems).

    Returns ``x, s, z (lists per block), converged (B,), iterations (B,), pobj, dobj``.
    """
    bsz, nx = q.shape
    dev = q.device
    # outputs
    out_x = q.new_zeros(bsz, nx)
    out_s = [q.new_zeros(blk.h.shape) for blk in blocks]
    out_z = [q.new_zeros(blk.h.shape) for blk in blocks]
    out_ok = torch.zeros(bsz, dtype=torch.bool, device=dev)
    out_it = torch.zeros(bsz, dtype=torch.long, device=dev)
    out_p = q.new_full((bsz,), float("nan"))
    out_d = q.new_full((bsz,), float("nan"))
    if bsz == 0:
        return out_x, out_s, out_z, out_ok, out_it, out_p, out_d
    if not blocks:  # unconstrained: one Newton step
        out_x = hess.factor([], [])(-q)
        px = hess.pmv(out_x)
        out_p = 0.5 * (out_x * px).sum(-1) + (q * out_x).sum(-1)
        return out_x, out_s, out_z, torch.ones_like(out_ok), out_it, out_p, out_p.clone()
    deg = sum(blk.deg for blk in blocks)
    hnorm = torch.stack([blk.h.abs().amax(-1) for blk in blocks], -1).amax(-1)
    qnorm = q.abs().amax(-1)

    # ---- initial point: (P + G^T G) x = -q + G^T h, s = h - G x, z = -s, shifted inside
    idx = torch.arange(bsz, device=dev)
    blks = blocks
    hs, qq = hess, q
    # W = I: sigma = 1 on the rows; for an SOC beta = 1, v = e
    unit = [torch.ones_like(b.h) if isinstance(b, _Lin) else
            (torch.ones_like(b.h0), b.unit(b.h)) for b in blks]
    rhs = -qq + sum((b.rmv(b.h) for b in blks), torch.zeros_like(qq))
    x = hs.factor(blks, unit, init=True)(rhs)
    s = [b.h - b.mv(x) for b in blks]
    z = [-si for si in s]

    def shift(vs):
        viol = []
        for b, vi in zip(blks, vs, strict=True):
            if isinstance(b, _Lin):
                viol.append(torch.where(b.mask > 0, -vi, torch.full_like(vi, -1.0)).amax(-1))
            else:
                viol.append(vi[:, 1:].norm(dim=-1) - vi[:, 0])
        al = torch.stack(viol, -1).amax(-1)
        out = [vi + torch.where(al >= 0, 1 + al, torch.zeros_like(al))[:, None] * b.unit(vi)
               for b, vi in zip(blks, vs, strict=True)]
        # absent rows: s = z = 1 (they stay decoupled: G and h are zero there)
        return [torch.where(b.mask > 0, vi, torch.ones_like(vi)) if isinstance(b, _Lin) else vi
                for b, vi in zip(blks, out, strict=True)]

    s, z = shift(s), shift(z)
    it = torch.zeros(bsz, dtype=torch.long, device=dev)
    data = (hs, qq, hnorm, qnorm)
    best_m = q.new_full((bsz,), float("inf"))
    # primal residuals of the last iterations: one that stagnates far from feasibility
    # (an infeasible problem) leaves for phase one early instead of running max_iter
    pres_hist = q.new_full((bsz, _STAG_WINDOW), float("inf"))
    bx, bs, bz = x, s, z
    bp, bd = q.new_zeros(bsz), q.new_zeros(bsz)

    for _ in range(max_iter):
        hs, qq, hnorm, qnorm = data
        gx = [b.mv(x) for b in blks]
        rz = [g + si - b.h for g, si, b in zip(gx, s, blks, strict=True)]
        px = hs.pmv(x)
        rx = px + qq + sum((b.rmv(zi) for b, zi in zip(blks, z, strict=True)),
                           torch.zeros_like(qq))
        pobj = 0.5 * (x * px).sum(-1) + (qq * x).sum(-1)
        hz = sum(((b.h * zi).sum(-1) for b, zi in zip(blks, z, strict=True)),
                 torch.zeros_like(pobj))
        dobj = -0.5 * (x * px).sum(-1) - hz
        gap = sum(((si * zi).sum(-1) for si, zi in zip(s, z, strict=True)),
                  torch.zeros_like(pobj))
        pres = torch.stack([r.abs().amax(-1) for r in rz], -1).amax(-1) / (1 + hnorm)
        dres = rx.abs().amax(-1) / (1 + qnorm)
        rgap = gap / torch.maximum(torch.ones_like(gap), torch.minimum(pobj.abs(), dobj.abs()))
        finite = torch.isfinite(pres) & torch.isfinite(dres) & torch.isfinite(rgap)
        merit = torch.maximum(torch.maximum(pres, dres), rgap)
        conv = (merit <= tol) & finite
        # round-off ruins the reduced system once s and z of a degenerate row both vanish:
        # where the residuals grow a hundredfold past a best that already has reduced
        # accuracy, stop with the best iterate (Clarabel's "almost solved")
        better = finite & (merit < best_m)
        best_m = torch.where(better, merit, best_m)
        bx = torch.where(better[:, None], x, bx)
        bs = [torch.where(better[:, None], si, b_) for si, b_ in zip(s, bs, strict=True)]
        bz = [torch.where(better[:, None], zi, b_) for zi, b_ in zip(z, bz, strict=True)]
        bp, bd = torch.where(better, pobj, bp), torch.where(better, dobj, bd)
        almost = (best_m <= _REDUCED * tol) & (~finite | (merit > 100 * best_m))
        stagnant = stall & (it >= 2 * _STAG_WINDOW) & (pres > 1e-4) & (pres > 0.5 * pres_hist[:, 0])
        pres_hist = torch.cat([pres_hist[:, 1:], pres[:, None]], -1)
        done = conv | ~finite | almost | stagnant
        worse = almost | ~finite
        if bool(worse.any()):  # back to the best (finite) iterate
            x = torch.where(worse[:, None], bx, x)
            s = [torch.where(worse[:, None], b_, si) for si, b_ in zip(s, bs, strict=True)]
            z = [torch.where(worse[:, None], b_, zi) for zi, b_ in zip(z, bz, strict=True)]
            pobj, dobj = torch.where(worse, bp, pobj), torch.where(worse, bd, dobj)
            conv = conv | almost
        if bool(done.any()):
            sel = idx[done]
            out_x[sel] = x[done]
            for j in range(len(blks)):
                out_s[j][sel], out_z[j][sel] = s[j][done], z[j][done]
            out_ok[sel], out_it[sel] = conv[done], it[done]
            out_p[sel], out_d[sel] = pobj[done], dobj[done]
            keep = (~done).nonzero().squeeze(-1)
            if keep.numel() == 0:
                return out_x, out_s, out_z, out_ok, out_it, out_p, out_d
            idx, x, it = idx[keep], x[keep], it[keep]
            bx, best_m, bp, bd = bx[keep], best_m[keep], bp[keep], bd[keep]
            pres_hist = pres_hist[keep]
            bs, bz = [b_[keep] for b_ in bs], [b_[keep] for b_ in bz]
            s, z = [si[keep] for si in s], [zi[keep] for zi in z]
            rz, rx = [r[keep] for r in rz], rx[keep]
            blks = [b.take(keep) for b in blks]
            data = (hs.take(keep), qq[keep], hnorm[keep], qnorm[keep])
            hs, qq, hnorm, qnorm = data
        it = it + 1
        mu = sum(((si * zi).sum(-1) for si, zi in zip(s, z, strict=True)),
                 torch.zeros_like(x[:, 0])) / deg
        # scalings and lam
        scal, lam = [], []
        for b, si, zi in zip(blks, s, z, strict=True):
            if isinstance(b, _Lin):
                scal.append(((si / zi).sqrt(), zi / si))
                lam.append((si * zi).sqrt())
            else:
                beta, v = _nt(si, zi)
                scal.append((beta, v))
                lam.append(_w_apply(beta, v, zi))
        sigs = [sc[1] if isinstance(b, _Lin) else sc for b, sc in zip(blks, scal, strict=True)]
        solve = hs.factor(blks, sigs)

        # predictor
        ta = [-li for li in lam]
        _, dsa, dza = _newton(blks, scal, rz, rx, solve, ta)
        aa = _step(blks, scal, lam, dsa, dza, mu).clamp_max(1.0)
        sigma = (1 - aa).clamp(0, 1) ** 3
        # corrector
        tc = []
        for b, sc, li, dsi, dzi in zip(blks, scal, lam, dsa, dza, strict=True):
            dst, dzt = _winv(b, sc, dsi), _wmul(b, sc, dzi)
            e = b.unit(li)
            if isinstance(b, _Lin):
                dsv = -li * li - dst * dzt + (sigma * mu)[:, None] * e
                tc.append(dsv / li)
            else:
                dsv = -_circ(li, li) - _circ(dst, dzt) + (sigma * mu)[:, None] * e
                tc.append(_circ_solve(li, dsv))
        dx, ds, dz = _newton(blks, scal, rz, rx, solve, tc)
        alpha = (0.99 * _step(blks, scal, lam, ds, dz, mu)).clamp_max(1.0)
        x = x + alpha[:, None] * dx
        s = [si + alpha[:, None] * d for si, d in zip(s, ds, strict=True)]
        z = [zi + alpha[:, None] * d for zi, d in zip(z, dz, strict=True)]
    # out of iterations
    hs, qq, hnorm, qnorm = data
    px = hs.pmv(x)
    out_x[idx] = x
    for j in range(len(blks)):
        out_s[j][idx], out_z[j][idx] = s[j], z[j]
    out_it[idx] = it
    out_p[idx] = 0.5 * (x * px).sum(-1) + (qq * x).sum(-1)
    return out_x, out_s, out_z, out_ok, out_it, out_p, out_d


#: stagnation window (iterations) of the primal residual, see :func:`_ipm`
_STAG_WINDOW = 5
#: accuracy (in units of ``tol``) accepted when round-off stops the IPM short of ``tol``
_REDUCED = 100.0


def _chol_solve(k: Tensor, rhs: Tensor) -> Tensor:
    chol, info = torch.linalg.cholesky_ex(k)
    if bool((info > 0).any()):
        dmax = k.diagonal(dim1=-2, dim2=-1).abs().amax(-1)
        eye = torch.eye(k.shape[-1], dtype=k.dtype, device=k.device)
        chol, _ = torch.linalg.cholesky_ex(k + (1e-8 * (1 + dmax))[:, None, None] * eye)
    return torch.cholesky_solve(rhs[..., None], chol).squeeze(-1)


# ================================================================ public API
def solve_qp(
    diag: Tensor,
    c: Tensor,
    G: Tensor | None = None,
    h: Tensor | None = None,
    mask: Tensor | None = None,
    *,
    A: Tensor | None = None,
    lo: Tensor | None = None,
    hi: Tensor | None = None,
    ball: Tensor | float | None = None,
    trust_center: Tensor | None = None,
    trust_radius: Tensor | float | None = None,
    penalty: Tensor | float | None = None,
    lowrank: Tensor | None = None,
    tol: float = 1e-8,
    max_iter: int = 60,
) -> QPSolution:
    """Solve a batch of SCP subproblems (see the module docstring).

    Parameters
    ----------
    diag: ``(B, n)`` positive diagonal ``D`` of the Hessian.
    c: ``(B, n)`` linear term.
    G, h: ``(B, m, n)``, ``(B, m)`` clearance rows ``G u >= h`` (``m`` may be 0).
    mask: ``(B, m)`` bool, rows that exist (padding rows are False); default all.
    A: ``(r, n)`` shared or ``(B, r, n)`` bound rows; ``lo``/``hi`` ``(B, r)`` (``+-inf``
        entries are unbounded).
    ball: ``b`` scalar or ``(B,)``: ``||u|| <= b``.
    trust_center, trust_radius: ``(B, n)`` and scalar/``(B,)``: ``||u - u_k|| <= rho``.
    penalty: scalar or ``(B,)``: elastic clearance rows with this L1 weight.
    lowrank: ``(B, n, r)`` ``V``: the Hessian is ``diag(D) + V V^T``.
    tol: relative residual / gap tolerance; max_iter: IPM iterations (phase one gets
        as many again).

    Device and dtype follow ``c``.
    """
    if not isinstance(c, Tensor) or c.ndim != 2:
        raise ValueError(f"c must be a (B, n) tensor, got {getattr(c, 'shape', type(c))}")
    bsz, n = c.shape
    dt, dev = c.dtype, c.device

    def ten(x, name, shape):
        t = torch.as_tensor(x, dtype=dt, device=dev)
        try:
            return t.expand(shape)
        except RuntimeError:
            raise ValueError(f"{name} must broadcast to {shape}, got {tuple(t.shape)}") from None

    diag = ten(diag, "diag", (bsz, n))
    if bool((~(diag > 0)).any()):
        raise ValueError("diag must be positive (and not NaN)")
    if G is None:
        G, h = c.new_zeros(bsz, 0, n), c.new_zeros(bsz, 0)
    if G.ndim != 3 or G.shape[0] != bsz or G.shape[2] != n:
        raise ValueError(f"G must have shape ({bsz}, m, {n}), got {tuple(G.shape)}")
    m = G.shape[1]
    G = G.to(dt)
    h = ten(h, "h", (bsz, m))
    mask = torch.ones(bsz, m, dtype=torch.bool, device=dev) if mask is None else \
        torch.as_tensor(mask, device=dev).to(torch.bool).expand(bsz, m)
    for name, val in (("G", G), ("h", h), ("c", c)):
        if not bool(torch.isfinite(val).all()):
            raise ValueError(f"{name} must be finite")
    elastic = penalty is not None and m > 0
    nx = n + (m if elastic else 0)
    if lowrank is not None and (lowrank.ndim != 3 or lowrank.shape[:2] != (bsz, n)):
        raise ValueError(f"lowrank must have shape ({bsz}, {n}, r), got "
                         f"{tuple(getattr(lowrank, 'shape', ()))}")
    q = c.new_zeros(bsz, nx)
    q[:, :n] = c
    mf = mask.to(dt)
    blocks: list = []
    if elastic:
        pen = ten(penalty, "penalty", (bsz,))
        q[:, n:] = pen[:, None] * mf
        blocks.append(_Elastic(G, h, mf, nx))  # G u + e >= h, e >= 0
    elif m:
        blocks.append(_Lin(-G, -h, mf, nx))
    n_lim = 0
    if A is not None and A.shape[-2] == 0:
        A = None
    if A is not None:
        if A.ndim not in (2, 3) or A.shape[-1] != n or (A.ndim == 3 and A.shape[0] != bsz):
            raise ValueError(f"A must have shape (r, {n}) or ({bsz}, r, {n}), got "
                             f"{tuple(A.shape)}")
        n_lim = A.shape[-2]
        lo = ten(-torch.inf if lo is None else lo, "lo", (bsz, n_lim))
        hi = ten(torch.inf if hi is None else hi, "hi", (bsz, n_lim))
        if bool((lo > hi).any()) or bool(torch.isnan(lo).any() | torch.isnan(hi).any()):
            raise ValueError("lo must not exceed hi (and neither be NaN)")
        blocks.append(_Lin(A.to(dt), torch.nan_to_num(hi, posinf=1.0), torch.isfinite(hi).to(dt),
                           nx))
        blocks.append(_Lin(-A.to(dt), torch.nan_to_num(-lo, posinf=1.0),
                           torch.isfinite(lo).to(dt), nx))
    cones = []
    if ball is not None:
        bb = ten(ball, "ball", (bsz,))
        if bool((~(bb > 0)).any()):
            raise ValueError("ball must be positive")
        cones.append(("ball", bb, c.new_zeros(bsz, n)))
    if trust_radius is not None:
        rr = ten(trust_radius, "trust_radius", (bsz,))
        if bool((~(rr > 0)).any()):
            raise ValueError("trust_radius must be positive")
        ctr = c.new_zeros(bsz, n) if trust_center is None else ten(trust_center,
                                                                   "trust_center", (bsz, n))
        cones.append(("trust", rr, ctr))
    blocks += [_Soc(r, None, ctr, nx) for _, r, ctr in cones]

    hess = _StructHess(diag, None if lowrank is None else lowrank.to(dt), n, elastic,
                       m if (elastic or m) else 0, A is not None)
    x, _, z, ok, its, pobj, _ = _ipm(hess, q, blocks, tol, max_iter)
    status = torch.where(ok, int(QPStatus.SOLVED), int(QPStatus.MAX_ITER)).to(torch.long)
    cert = c.new_full((bsz,), float("nan"))
    fail = (~ok).nonzero().squeeze(-1)
    if fail.numel():
        _, t_low, t_ok, t_it = _phase_one(blocks, fail, elastic, n, tol, max_iter)
        its[fail] += t_it
        cert[fail] = t_low
        infeas = t_ok & (t_low > 1e-8)
        status[fail] = torch.where(infeas, int(QPStatus.INFEASIBLE), status[fail])
    # unpack multipliers
    j = 0
    if elastic:
        z_clear, e = z[0][:, :m] * mf, x[:, n:]
        j = 1
    else:
        z_clear, e = (z[0] * mf if m else c.new_zeros(bsz, 0)), c.new_zeros(bsz, m)
        j = 1 if m else 0
    if A is not None:
        z_hi, z_lo = z[j] * blocks[j].mask, z[j + 1] * blocks[j + 1].mask
        j += 2
    else:
        z_hi = z_lo = c.new_zeros(bsz, 0)
    nus = {name: z[j + i][:, 0] for i, (name, _, _) in enumerate(cones)}
    zero = c.new_zeros(bsz)
    return QPSolution(x[:, :n], status, its, pobj, e, z_clear, z_lo, z_hi,
                      nus.get("ball", zero), nus.get("trust", zero), cert)


def _phase_one(blocks, fail, elastic, n, tol, max_iter):
    """``min t`` over the non-elastic rows and the balls, each relaxed by ``t``."""
    blks = [b.take(fail) for b in blocks]
    if elastic:
        blks = blks[1:]  # elastic rows can always be met
    bsz = fail.numel()
    ref = blks[0].h if blks else None
    if ref is None:  # nothing but elastic rows: always feasible
        z = torch.zeros(bsz, dtype=torch.bool, device=fail.device)
        return None, torch.full((bsz,), -1.0, device=fail.device), ~z, \
            torch.zeros(bsz, dtype=torch.long, device=fail.device)
    dt, dev = ref.dtype, ref.device
    ny = n + 1  # (u, t)
    out = []
    for b in blks:
        if isinstance(b, _Lin):
            # rows act on u only; normalised, so that t is a distance (shared rows stay shared)
            nrm = b.g.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # (.., m, 1)
            out.append(_Lin(torch.cat([b.g, -nrm], -1), b.h, b.mask, ny))
        else:
            g0 = torch.zeros(bsz, ny, dtype=dt, device=dev)
            g0[:, n] = -1.0
            out.append(_Soc(b.h0, g0, b.center, ny))
    # t >= -1 keeps the phase-one problem bounded
    gt = torch.zeros(1, ny, dtype=dt, device=dev)
    gt[0, n] = -1.0
    out.append(_Lin(gt, torch.ones(bsz, 1, dtype=dt, device=dev),
                    torch.ones(bsz, 1, dtype=dt, device=dev), ny))
    q = torch.zeros(bsz, ny, dtype=dt, device=dev)
    q[:, n] = 1.0
    pmat = torch.zeros(bsz, ny, ny, dtype=dt, device=dev)
    pmat.diagonal(dim1=-2, dim2=-1)[:, :n] = 1e-10  # keeps the reduced system definite
    x, _, _, ok, its, pobj, dobj = _ipm(_DenseHess(pmat, init_reg=1.0), q, out, tol,
                                        max_iter, stall=False)
    # the dual objective bounds t from below (weak duality), up to the 1e-10 term
    low = torch.where(ok, torch.minimum(dobj, x[:, n]), torch.full_like(pobj, float("nan")))
    return x[:, n], low, ok, its

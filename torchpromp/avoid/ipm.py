"""The batched primal-dual interior-point method behind
:func:`torchpromp.avoid.qp.solve_qp` (CVXOPT's ``coneqp`` scheme: Nesterov-Todd
scaling, Mehrotra predictor-corrector) and its reduced Newton systems (dense, or
structured: Woodbury / dense ``u`` systems with the elastic slacks eliminated)."""

from __future__ import annotations

import torch
from torch import Tensor

from .cones import (
    _bmtv,
    _bmv,
    _circ,
    _circ_solve,
    _jv,
    _Lin,
    _nt,
    _pad,
    _soc_step,
    _w_apply,
)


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


def _cholesky_shifted(k: Tensor) -> Tensor:
    """Batched Cholesky factor of ``k``; where any factorisation fails, every matrix
    gets a relative diagonal shift of 1e-10 (in place) and is factored again."""
    chol, info = torch.linalg.cholesky_ex(k)
    if bool((info > 0).any()):
        k.diagonal(dim1=-2, dim2=-1).add_(
            1e-10 * (1 + k.diagonal(dim1=-2, dim2=-1).abs().amax(-1, keepdim=True)))
        chol, _ = torch.linalg.cholesky_ex(k)
    return chol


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
            chol = _cholesky_shifted(cap)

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
            chol = _cholesky_shifted(kd)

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

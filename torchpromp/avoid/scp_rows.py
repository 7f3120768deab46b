"""The SCP's subproblem rows (:mod:`torchpromp.avoid.scp`): the tangent half-spaces of
the clearance at an iterate, built for all problems at once in torch, padded for the
batched solvers or handed to DAQP per problem with their real rows."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .qp import QPStatus, solve_qp

__all__ = ["SubproblemRows"]


class SubproblemRows:
    """The rows of :class:`~torchpromp.avoid.scp._Engine`'s subproblems (a mixin: it uses
    the engine's ``phi``, ``ell``, ``dd``, ``m``, ``T``, ``n``, ``qp`` and limits)."""

    def rows(self, pid, u, jac, pts, obs, f, act, common: bool = False):
        """Tangent half-spaces ``G u >= h`` of ``||p(u) - c||_M >= D (1 + margin)`` for
        the active rows, padded: ``G (R, m, n)``, ``h (R, m)``, ``mask (R, m)``.

        The metric distance is convex, so ``||p - c||_M >= n^T (p - c)`` with
        ``n = M (p_k - c) / ||p_k - c||_M``: the half-space lies inside the feasible
        set (an inner approximation); ``p`` is linearised through ``J``. Any unit
        direction gives such a half-space (``||x||_M >= (M n)^T x / ||n||_M``):
        ``common`` uses one per obstacle, that of its closest point of the path, for
        all of its rows (it pushes a whole stretch of the path aside, where the
        rows' own normals ask to stretch it around a close obstacle). ``pts
        (R, Ta, P, k)`` the points, ``obs (R, O, k)`` the obstacles."""
        r = pid.numel()
        ri, _, cnt, ti, pi, oi, fr, cj = self.row_terms(jac, pts, obs, f, act,
                                                        self.dd[pid] if common else None)
        # G_row = (c (x) phi_t)^T L: coefficient on the weights, then through L
        cw = (cj[:, :, None] * self.phi[ti][:, None, :]).reshape(-1, self.n)
        mmax = _row_bucket(int(cnt.max()) if r else 0, few=self.qp is not solve_qp)
        start = torch.cumsum(cnt, 0) - cnt
        slot = torch.arange(ri.numel(), device=ri.device) - start[ri]
        gw = u.new_zeros(r, mmax, self.n)
        gw[ri, slot] = cw
        g = gw @ self.ell[0] if self.shared else torch.bmm(gw, self.ell[pid])
        h = u.new_full((r, mmax), -1.0)
        mask = torch.zeros(r, mmax, dtype=torch.bool, device=u.device)
        mask[ri, slot] = True
        gu = (g * u[:, None, :]).sum(-1)
        h[ri, slot] = (self.dd[pid][ri, pi, oi] * (1 + self.margin) - fr + gu[ri, slot])
        return g, h, mask

    def row_terms(self, jac, pts, obs, f, act, common: Tensor | None = None):
        """The rows of :meth:`rows`, flat: problem ``ri (Q,)``, flat index ``ci`` into
        ``act[r]``, counts ``(R,)``, time, point and obstacle indexes, the distances
        ``fr (Q,)`` and the coefficients on the joint position at the row's time,
        ``cj (Q, d)`` (the row on ``w`` is ``cj (x) phi_t``, on ``u`` that times
        ``L``). ``common``: the problems' required distances ``(R, P, O)``, for the
        sideways start: rows inside an obstacle's clearance take its one sideways
        normal (:meth:`_lateral_normals`), the others keep their own (a pinned start
        or end behind the obstacle could not keep one half-plane for the whole
        path)."""
        flat = act.flatten(1)
        cnt = flat.sum(-1)
        ri, ci = flat.nonzero(as_tuple=True)
        n_p, n_o = act.shape[-2:]
        ti, rest = ci // (n_p * n_o), ci % (n_p * n_o)
        pi, oi = rest // n_o, rest % n_o
        fr = f.flatten(1)[ri, ci]
        dv = pts[ri, ti, pi] - obs[ri, oi]  # (Q, k): the row's point minus the centre
        nrm = self.m * dv / fr.clamp_min(1e-12)[:, None]
        degenerate = fr < 1e-12
        if bool(degenerate.any()):  # the path runs through a centre: any normal will do
            e = torch.zeros_like(self.m)
            e[int(self.m.argmax())] = 1.0 / self.m.max().sqrt()
            nrm = torch.where(degenerate[:, None], self.m * e, nrm)
        if common is not None:  # per (problem, obstacle): one sideways normal
            nco, ok = self._lateral_normals(pts, obs, f)
            inside = ok[ri, oi] & (fr < common[ri, pi, oi])
            nrm = torch.where(inside[:, None], nco[ri, oi], nrm)
        # (Q, d); the identity map (no jac): J = I
        cj = nrm if jac is None else torch.einsum("qk,qkd->qd", nrm, jac[ri, ti, pi])
        return ri, ci, cnt, ti, pi, oi, fr, cj

    def _lateral_normals(self, pts, obs, f) -> tuple[Tensor, Tensor]:
        """Per (problem, obstacle) one normal ``(R, O, k)`` for all of its rows: at the
        path's grid point closest to the obstacle, the offset from the centre with its
        component along the path removed (sideways: a path through an obstacle is pushed
        round it to the side it already leans to, not stretched back and forth along
        itself by the radial normals of its points before and after the centre), and
        ``ok (R, O)`` where that direction exists. Any unit direction gives an inner
        half-space (:meth:`rows`)."""
        n_t, n_p = self.T, f.shape[2]
        fo = f[:, :n_t].permute(0, 3, 1, 2).flatten(2)  # (R, O, T P)
        arg = fo.argmin(-1)  # (R, O)
        ti, pi = arg // n_p, arg % n_p
        r_idx = torch.arange(f.shape[0], device=f.device)[:, None]
        o_idx = torch.arange(f.shape[3], device=f.device)[None, :]
        c = obs[r_idx, o_idx]  # (R, O, k)
        dvo = pts[r_idx, ti, pi] - c  # (R, O, k): the closest point minus the centre
        ahead = pts[r_idx, (ti + 1).clamp_max(n_t - 1), pi] - c
        behind = pts[r_idx, (ti - 1).clamp_min(0), pi] - c
        tangent = ahead - behind  # the path's direction there (the centre cancels)
        tangent = tangent / tangent.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        side = dvo - (dvo * tangent).sum(-1, keepdim=True) * tangent
        size = side.norm(dim=-1)
        ok = size > 1e-9 * dvo.norm(dim=-1).clamp_min(1e-300)
        return self.m * side / size.clamp_min(1e-300)[..., None], ok

    def solve_daqp(self, pid, u, jac, pts, obs, f, act, common, d2, rho, pen, loc, warm):
        """The subproblems of problems ``pid`` solved by DAQP one at a time with their
        real rows (:func:`~torchpromp.avoid.daqp_qp.solve_unit_rows`).

        Batched in torch: the rows on the weights, ``cj (x) phi_t`` ``(Q, n)``, and
        their offsets. Per problem in numpy, with no padding: the rows on ``u`` (that
        times ``L``: one matrix product, or one for all where ``L`` is shared), at unit
        norm, and after the solve ``L u``. ``loc (R,)`` are the problems' indexes in
        this run; ``warm`` maps them to their last rows' flat indexes and DAQP's
        answer, the next solve's warm start. The trust region is the box
        ``|u - u_k| <= rho`` on this path (DAQP's own bounds).
        Returns ``status (R,)``, ``u (R, n)`` and ``L u (R, n)``."""
        from .daqp_qp import solve_unit_rows

        ri, ci, cnt, ti, pi, oi, fr, cj = self.row_terms(jac, pts, obs, f, act,
                                                         self.dd[pid] if common else None)
        r, n = pid.numel(), self.n
        f64 = torch.float64
        # each row on w (Q, n), and its right-hand side at w_k (Q,)
        cw = _np((cj.to(f64)[:, :, None] * self.phi.to(f64)[ti][:, None, :]).reshape(-1, n))
        hw = _np((self.dd[pid][ri, pi, oi] * (1 + self.margin) - fr).to(f64))
        ri_n, ci_n, u_n, d_n = _np(ri), _np(ci), _np(u.to(f64)), _np(d2.to(f64))
        pid_n, loc_n = _np(pid), _np(loc)
        off = np.concatenate([[0], np.cumsum(_np(cnt))])
        ell = self._ell_numpy()  # (E, n, n)
        if self.shared:  # the rows on u, (Q, n)
            g = cw @ ell[0]
        else:  # one product per problem with its own L, into one array
            g = np.empty_like(cw)
            for i in range(r):
                np.matmul(cw[off[i]:off[i + 1]], ell[pid_n[i]], out=g[off[i]:off[i + 1]])
        h = hw + np.einsum("qn,qn->q", g, u_n[ri_n])
        # unit rows; a vanishing row (the path cannot move there) is vacuous when met
        # and proves the subproblem infeasible when not (hard rows)
        nrm = np.sqrt(np.einsum("qn,qn->q", g, g))
        top = torch.zeros(r, dtype=f64).scatter_reduce_(0, ri.cpu(), torch.from_numpy(nrm),
                                                        "amax").numpy()  # per problem
        live = nrm > 1e-12 * (1 + top[ri_n])
        dead = np.zeros(r, dtype=bool)
        if not live.all():
            if self.linear:
                dead[ri_n[~live & (h > 0)]] = True
            g, h, nrm, ci_n, ri_n = g[live], h[live], nrm[live], ci_n[live], ri_n[live]
            off = np.concatenate([[0], np.cumsum(np.bincount(ri_n, minlength=r))])
        g, h = g / nrm[:, None], h / nrm
        b = None if self.b is None else float(self.b)
        rho_n, pen_n = _np(rho.to(f64)), _np(pen.to(f64))
        if self.lo is not None:
            amat = self._amat_np if self._amat_np is not None else self._numpy_bounds()
            q0g = _np(self.q0[pid, :self.T].reshape(r, -1).to(f64))
            lo_n, hi_n = _np(self.lo.reshape(-1).to(f64)) - q0g, \
                _np(self.hi.reshape(-1).to(f64)) - q0g
        out_u = np.zeros((r, n))
        status = np.full(r, int(QPStatus.INFEASIBLE), dtype=np.int64)
        zero = np.zeros(n)
        for i in range(r):  # per problem: its own rows, no padding
            if dead[i]:
                continue
            e0, e1 = off[i], off[i + 1]
            idx = ci_n[e0:e1]
            key = int(loc_n[i])
            lam0, nu0 = _warm_start(warm.get(key), idx)
            kw = {}
            if self.lo is not None:
                kw.update(A=amat[0 if self.shared else pid_n[i]], lo=lo_n[i], hi=hi_n[i])
            if not self.linear:
                ui = u_n[i]
                kw.update(lb=ui - rho_n[i], ub=ui + rho_n[i], penalty=pen_n[i] * nrm[e0:e1])
            res = solve_unit_rows(d_n[i], zero, g[e0:e1], h[e0:e1], ball=b, lam0=lam0,
                                  nu0=nu0, **kw)
            status[i] = res.status
            out_u[i] = res.u
            if res.status == int(QPStatus.SOLVED):
                warm[key] = (idx, res)
        # L u, the step's path in weights (rows of unsolved problems are never used)
        lu = out_u @ ell[0].T if self.shared else np.einsum("rnk,rk->rn", ell[pid_n], out_u)
        t = torch.as_tensor
        return (t(status, device=u.device), t(out_u, device=u.device).to(u.dtype),
                t(lu, device=u.device).to(u.dtype))

    def _ell_numpy(self) -> np.ndarray:
        """``L`` ``(E, n, n)`` as a float64 numpy array, made once."""
        if self._ell_np is None:
            self._ell_np = _np(self.ell.to(torch.float64))
        return self._ell_np

    def _numpy_bounds(self) -> np.ndarray:
        """float64 numpy copies of the bound rows for the DAQP path."""
        self._amat_np = _np(self.amat.to(torch.float64))
        return self._amat_np


def _np(x: Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


def _warm_start(prev, idx: np.ndarray):
    """DAQP multipliers ``(box, rows, bound rows)`` for rows ``idx`` (flat indexes into
    the activity mask) from a problem's last solve ``(idx, DaqpResult)``: rows it had
    keep their multipliers, new rows start inactive, the box and the bound rows keep
    theirs; and its ball multiplier. ``(None, 0.0)`` without one."""
    if prev is None:
        return None, 0.0
    p_idx, res = prev
    rows = np.zeros(idx.shape[0])
    if p_idx.shape[0] and idx.shape[0]:
        pos = np.minimum(np.searchsorted(p_idx, idx), p_idx.shape[0] - 1)
        hit = p_idx[pos] == idx
        rows[hit] = res.lam_rows[pos[hit]]
    return (res.lam_box, rows, res.lam_bounds), res.nu


def _row_bucket(k: int, few: bool = True) -> int:
    """Row capacity of the padded subproblems (at least 16): a power of two ``>= k``
    where few shapes matter (Clarabel's solvers are cached per shape), else the next
    multiple of 16 (the batched solver's work grows with the padding)."""
    if few:
        return max(16, 1 << max(k - 1, 0).bit_length())
    return max(16, -(-k // 16) * 16)

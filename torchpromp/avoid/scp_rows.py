"""The SCP's subproblem rows (:mod:`torchpromp.avoid.scp`): the tangent half-spaces of
the clearance at an iterate, built for all problems at once in torch, padded for the
batched solvers or handed to DAQP per problem with their real rows."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from torch import Tensor

from .qp import QPStatus, solve_qp

__all__ = ["SubproblemRows"]

#: subproblems with the ball through :mod:`~torchpromp.avoid.active_set` (False: one
#: problem at a time, for comparisons)
_BATCHED = True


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
        r, ta, n_p, n_o = act.shape
        k = pts.shape[-1]
        flat = act.reshape(r, -1)
        cnt = flat.sum(-1)
        # flat indexes: gi into act, pt into the points (R Ta P), then their parts
        gi = flat.reshape(-1).nonzero().squeeze(-1)
        pt = gi // n_o
        oi = gi - pt * n_o
        ri = pt // (ta * n_p)
        ci = gi - ri * flat.shape[1]
        ti = pt // n_p - ri * ta
        pi = pt - (pt // n_p) * n_p
        fr = f.reshape(-1).take(gi)
        # (Q, k): the row's point minus the centre
        dv = pts.reshape(-1, k).index_select(0, pt) - \
            obs.reshape(-1, k).index_select(0, ri * n_o + oi)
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
        cj = nrm if jac is None else torch.einsum(
            "qk,qkd->qd", nrm, jac.reshape(-1, *jac.shape[-2:]).index_select(0, pt))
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
        this run; ``warm`` maps them to their last rows' keys (:func:`_warm_rows`)
        and DAQP's answer, the next solve's warm start (the box, the bound rows and
        the ball keep their multipliers). The trust region is the box
        ``|u - u_k| <= rho`` on this path (DAQP's own bounds).
        Returns ``status (R,)``, ``u (R, n)`` and ``L u (R, n)``."""
        from .daqp_qp import solve_unit_rows

        ri, ci, cnt, ti, pi, oi, fr, cj = self.row_terms(jac, pts, obs, f, act,
                                                         self.dd[pid] if common else None)
        r, n = pid.numel(), self.n
        f64 = torch.float64
        # each row on w (Q, n), and its right-hand side at w_k (Q,)
        cw = _np(_outer(cj.to(f64), self.phi.to(f64).index_select(0, ti)))
        hw = _np((self.dd[pid][ri, pi, oi] * (1 + self.margin) - fr).to(f64))
        ri_n, ci_n, u_n, d_n = _np(ri), _np(ci), _np(u.to(f64)), _np(d2.to(f64))
        cnt_n = _np(cnt)
        pid_l, loc_l = _np(pid).tolist(), _np(loc).tolist()
        off = np.concatenate([[0], np.cumsum(cnt_n)])
        ell = self._ell_numpy()  # (E, n, n)
        if self.shared:  # the rows on u, (Q, n)
            g = cw @ ell[0]
        else:  # one product per problem with its own L, into one array
            g = np.empty_like(cw)
            o = off.tolist()
            for i in range(r):
                np.matmul(cw[o[i]:o[i + 1]], ell[pid_l[i]], out=g[o[i]:o[i + 1]])
        # (ri is sorted: u_n[ri] is each problem's u repeated over its rows)
        h = hw + np.einsum("qn,qn->q", g, np.repeat(u_n, cnt_n, axis=0))
        # unit rows; a vanishing row (the path cannot move there) is vacuous when met
        # and proves the subproblem infeasible when not (hard rows)
        nrm = np.sqrt(np.einsum("qn,qn->q", g, g))
        top = torch.zeros(r, dtype=f64).scatter_reduce_(0, ri.cpu(), torch.from_numpy(nrm),
                                                        "amax").numpy()  # per problem
        live = nrm > 1e-12 * (1 + np.repeat(top, cnt_n))
        dead = np.zeros(r, dtype=bool)
        if not live.all():
            if self.linear:
                dead[ri_n[~live & (h > 0)]] = True
            g, h, nrm, ci_n, ri_n = g[live], h[live], nrm[live], ci_n[live], ri_n[live]
            cnt_n = np.bincount(ri_n, minlength=r)
            off = np.concatenate([[0], np.cumsum(cnt_n)])
        g /= nrm[:, None]
        h /= nrm
        # the rows' keys in this run (problem, flat index into act[r]), sorted, and the
        # multipliers that the same rows had at each problem's last solve
        keys = np.repeat(np.asarray(loc_l, dtype=np.int64) * act[0].numel(), cnt_n) + ci_n
        lam_rows = _warm_rows(warm, loc_l, keys)
        b = None if self.b is None else float(self.b)
        rho_n, pen_n = _np(rho.to(f64)), _np(pen.to(f64))
        if self.lo is not None:
            amat = self._amat_np if self._amat_np is not None else self._numpy_bounds()
            q0g = _np(self.q0[pid, :self.T].reshape(r, -1).to(f64))
            lo_n, hi_n = _np(self.lo.reshape(-1).to(f64)) - q0g, \
                _np(self.hi.reshape(-1).to(f64)) - q0g
        out_u = np.zeros((r, n))
        status = [int(QPStatus.INFEASIBLE)] * r
        solved = int(QPStatus.SOLVED)
        zero = np.zeros(n)
        # with the ball: all at once, on their last active sets (one QP each without
        # the ball is what DAQP alone does as fast, warm-started)
        batched = _BATCHED and b is not None and (self.lo is None or self.shared)
        if batched:
            from .active_set import Extra

            ex = Extra()
            if self.lo is not None:
                ex.A, ex.lo, ex.hi = amat[0], lo_n, hi_n
            if not self.linear:
                ex.lb, ex.ub = u_n - rho_n[:, None], u_n + rho_n[:, None]
                ex.penalty = pen_n[ri_n] * nrm
            self._solve_batched(g, h, off, keys, lam_rows, d_n, b, ex, dead, loc_l, warm,
                                out_u, status)
        o, dead_l = off.tolist(), dead.tolist()
        for i in range(0 if batched else r):  # per problem: its own rows, no padding
            if dead_l[i]:
                continue
            e0, e1 = o[i], o[i + 1]
            key = loc_l[i]
            prev = warm.get(key)
            lam0, nu0 = (None, 0.0) if prev is None else \
                ((prev[1].lam_box, lam_rows[e0:e1], prev[1].lam_bounds), prev[1].nu)
            kw = {}
            if self.lo is not None:
                kw.update(A=amat[0 if self.shared else pid_l[i]], lo=lo_n[i], hi=hi_n[i])
            if not self.linear:
                ui = u_n[i]
                kw.update(lb=ui - rho_n[i], ub=ui + rho_n[i], penalty=pen_n[i] * nrm[e0:e1])
            res = solve_unit_rows(d_n[i], zero, g[e0:e1], h[e0:e1], ball=b, lam0=lam0,
                                  nu0=nu0, **kw)
            status[i] = res.status
            out_u[i] = res.u
            if res.status == solved:
                warm[key] = (keys[e0:e1], res)
        # L u, the step's path in weights (rows of unsolved problems are never used)
        lu = out_u @ ell[0].T if self.shared else np.einsum("rnk,rk->rn", ell[pid_l], out_u)
        t = torch.as_tensor
        return (torch.tensor(status, dtype=torch.long, device=u.device),
                t(out_u, device=u.device).to(u.dtype), t(lu, device=u.device).to(u.dtype))

    def _solve_batched(self, g, h, off, keys, lam_rows, diag, ball, ex, dead, loc, warm,
                       out_u, status) -> None:
        """The subproblems of the live problems at once on their last active sets
        (:func:`~torchpromp.avoid.active_set.solve_batch`; ``ex`` their box, bound rows
        and penalties; ``lam_rows`` the rows' last multipliers), into ``out_u`` and
        ``status``."""
        from .active_set import solve_batch

        alive = np.flatnonzero(~dead)
        if not alive.size:
            return
        rows = np.repeat(~dead, np.diff(off)) if dead.any() else slice(None)
        sub = np.concatenate([[0], np.cumsum(np.diff(off)[alive])])
        n, nr = diag.shape[1], 0 if ex.A is None else ex.A.shape[0]
        nu0 = np.zeros(alive.size)
        box0, bounds0 = np.zeros((alive.size, n)), np.zeros((alive.size, nr))
        for j, i in enumerate(alive.tolist()):
            prev = warm.get(loc[i])
            if prev is not None:
                box0[j], bounds0[j], nu0[j] = prev[1].lam_box, prev[1].lam_bounds, prev[1].nu
        ex = replace(ex, **{k: getattr(ex, k)[alive] for k in ("lb", "ub", "lo", "hi")
                            if getattr(ex, k) is not None},
                     penalty=None if ex.penalty is None else ex.penalty[rows])
        res = solve_batch(diag[alive], g[rows], h[rows], sub, ball, lam_rows[rows], nu0, ex,
                          box0=box0, bounds0=bounds0)
        o = off.tolist()
        solved = int(QPStatus.SOLVED)
        for j, i in enumerate(alive.tolist()):
            status[i] = res[j].status
            out_u[i] = res[j].u
            if res[j].status == solved:
                warm[loc[i]] = (keys[o[i]:o[i + 1]], res[j])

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


def _outer(cj: Tensor, ph: Tensor) -> Tensor:
    """The rows on the weights ``cj (x) phi_t`` ``(Q, d Nf)`` of ``cj (Q, d)``, ``ph
    (Q, Nf)``: one product per dof into its slice (a broadcast over the trailing
    ``(d, Nf)`` would run torch's short inner loops)."""
    q, d = cj.shape
    out = cj.new_empty(q, d, ph.shape[1])
    for j in range(d):
        torch.mul(ph, cj[:, j, None], out=out[:, j])
    return out.reshape(q, -1)


def _warm_rows(warm: dict, loc: list, keys: np.ndarray) -> np.ndarray:
    """DAQP's multipliers for the rows ``keys (Q,)`` (sorted; ``loc * width + flat
    index``) of problems ``loc`` from each one's last solve (``warm[loc] = (its rows'
    keys, DaqpResult)``): rows it had keep their multipliers, new rows start at 0."""
    prev = [warm[k] for k in loc if k in warm]
    out = np.zeros(keys.shape[0])
    if not prev or not keys.shape[0]:
        return out
    p_keys = np.concatenate([p[0] for p in prev])
    if not p_keys.shape[0]:
        return out
    p_lam = np.concatenate([p[1].lam_rows for p in prev])
    pos = np.minimum(np.searchsorted(p_keys, keys), p_keys.shape[0] - 1)
    hit = p_keys[pos] == keys
    out[hit] = p_lam[pos[hit]]
    return out


def _row_bucket(k: int, few: bool = True) -> int:
    """Row capacity of the padded subproblems (at least 16): a power of two ``>= k``
    where few shapes matter (Clarabel's solvers are cached per shape), else the next
    multiple of 16 (the batched solver's work grows with the padding)."""
    if few:
        return max(16, 1 << max(k - 1, 0).bit_length())
    return max(16, -(-k // 16) * 16)

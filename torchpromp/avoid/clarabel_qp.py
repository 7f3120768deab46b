"""Reference solver for the SCP subproblems: Clarabel's own Python API, one problem
at a time (the problem is that of :func:`torchpromp.avoid.qp.solve_qp`).

The conic data are built in numpy / scipy.sparse CSC with a sparsity pattern that
depends only on the shape (``n``, rows, bound rows, which cones, elastic or not,
low-rank Hessian or not): absent rows (masks, infinite bounds) keep their
structural entries with value zero. One ``clarabel.DefaultSolver`` is kept per
shape and its data are replaced in place with ``solver.update(P=, q=, A=, b=)``
(allowed with presolve off), so neither cvxpy's canonicalisation nor Clarabel's
set-up run again for a problem of a known shape. Equilibration is off for these
solvers: an updated solver keeps the scaling of the first problem it was built for,
which made answers depend on what the process had solved before (outputs must be
reproducible); a problem they do not decide (about 1 in 1000 of the random tests)
is solved again by a fresh, equilibrated solver.

Variables ``x = (u, e)`` (``e`` the elastic slacks, if any); rows, in Clarabel's
``A x + s = b, s in K`` form: clearance ``-(G u + e) + s = -h`` (``s >= 0``), then
``-e + s = 0``, bounds ``A u + s = hi`` and ``-A u + s = -lo``, the ball
``(0, -u) + s = (b, 0)`` and the trust region ``(0, -u) + s = (rho, -u_k)`` (SOCs).
"""

from __future__ import annotations

import numpy as np
import torch

from .qp import QPSolution, QPStatus

__all__ = ["ClarabelQP", "solve_qp_clarabel"]


class ClarabelQP:
    """Persistent Clarabel solvers, one per problem shape, updated in place."""

    def __init__(self, tol: float = 1e-10, max_iter: int = 200) -> None:
        self.tol, self.max_iter = tol, max_iter
        self._cache: dict[tuple, tuple] = {}

    def _settings(self, equilibrate: bool = False):
        import clarabel

        st = clarabel.DefaultSettings()
        st.verbose = False
        st.presolve_enable = False  # data updates need the full row set
        st.input_sparse_dropzeros = False  # the pattern is structural, zeros included
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = self.tol
        st.tol_ktratio = 1e-8
        st.max_iter = self.max_iter
        st.max_threads = 1
        # updated data keep the equilibration of the first problem of a shape, which
        # makes answers depend on what was solved before: off, so that a problem's
        # answer is the same whatever the process solved earlier
        st.equilibrate_enable = equilibrate
        return st

    @staticmethod
    def _pattern(n, m, elastic, r, ball, trust, lowrank):
        """Dense 0/1 patterns of P (upper triangle) and A, and the cone list."""
        nx = n + (m if elastic else 0)
        pp = np.zeros((nx, nx), dtype=bool)
        if lowrank:
            pp[:n, :n] = np.triu(np.ones((n, n), dtype=bool))
        else:
            pp[np.arange(n), np.arange(n)] = True
        rows = []
        if m:
            blk = np.zeros((m, nx), dtype=bool)
            blk[:, :n] = True
            if elastic:
                blk[:, n:] = np.eye(m, dtype=bool)
            rows.append(blk)
        if elastic and m:
            blk = np.zeros((m, nx), dtype=bool)
            blk[:, n:] = np.eye(m, dtype=bool)
            rows.append(blk)
        for _ in range(2 if r else 0):
            blk = np.zeros((r, nx), dtype=bool)
            blk[:, :n] = True
            rows.append(blk)
        for flag in (ball, trust):
            if flag:
                blk = np.zeros((n + 1, nx), dtype=bool)
                blk[1 + np.arange(n), np.arange(n)] = True
                rows.append(blk)
        aa = np.concatenate(rows, 0) if rows else np.zeros((0, nx), dtype=bool)
        return pp, aa

    def solve(self, diag, c, G, h, mask, A, lo, hi, ball, trust_center, trust_radius,
              penalty, lowrank):
        """One problem (numpy float64 arrays; see :func:`solve_qp_clarabel`)
        -> (x, z, status, iterations, objective)."""
        import clarabel
        import scipy.sparse as sp

        n, m = c.shape[0], G.shape[0]
        elastic = penalty is not None
        r = 0 if A is None else A.shape[0]
        key = (n, m, elastic, r, ball is not None, trust_radius is not None,
               None if lowrank is None else lowrank.shape[1])
        nx = n + (m if elastic else 0)
        # dense values
        pv = np.zeros((nx, nx))
        pv[np.arange(n), np.arange(n)] = diag
        if lowrank is not None:
            pv[:n, :n] += lowrank @ lowrank.T
        q = np.zeros(nx)
        q[:n] = c
        rows, bs, cones = [], [], []
        gm = np.where(mask[:, None], G, 0.0)
        hm = np.where(mask, h, -1.0)  # absent rows: 0 >= -1
        if m:
            blk = np.zeros((m, nx))
            blk[:, :n] = -gm
            if elastic:
                blk[:, n:] = -np.eye(m)
                q[n:] = penalty * mask
            rows.append(blk)
            bs.append(-hm)
            cones.append(clarabel.NonnegativeConeT(m))
        if elastic and m:
            blk = np.zeros((m, nx))
            blk[:, n:] = -np.eye(m)
            rows.append(blk)
            bs.append(np.zeros(m))
            cones.append(clarabel.NonnegativeConeT(m))
        if r:
            for sign, bound in ((1.0, hi), (-1.0, -lo)):
                fin = np.isfinite(bound)
                blk = np.zeros((r, nx))
                blk[:, :n] = sign * np.where(fin[:, None], A, 0.0)
                rows.append(blk)
                bs.append(np.where(fin, bound, 1.0))
            cones.append(clarabel.NonnegativeConeT(2 * r))
        for rad, ctr in ((ball, None), (trust_radius, trust_center)):
            if rad is None:
                continue
            blk = np.zeros((n + 1, nx))
            blk[1 + np.arange(n), np.arange(n)] = -1.0
            rows.append(blk)
            bs.append(np.concatenate([[rad], np.zeros(n) if ctr is None else -ctr]))
            cones.append(clarabel.SecondOrderConeT(n + 1))
        av = np.concatenate(rows, 0) if rows else np.zeros((0, nx))
        b = np.concatenate(bs) if bs else np.zeros(0)
        if key not in self._cache:
            pp, aa = self._pattern(n, m, elastic, r, ball is not None,
                                   trust_radius is not None, lowrank is not None)
            pcsc = sp.csc_matrix(pp.astype(float))
            acsc = sp.csc_matrix(aa.astype(float))
            pr, pc = _rows_cols(pcsc)
            ar, ac = _rows_cols(acsc)
            pcsc.data = np.triu(pv)[pr, pc]
            acsc.data = av[ar, ac]
            solver = clarabel.DefaultSolver(pcsc, q, acsc, b, cones, self._settings())
            self._cache[key] = (solver, (pr, pc), (ar, ac))
        else:
            solver, (pr, pc), (ar, ac) = self._cache[key]
            solver.update(P=np.ascontiguousarray(np.triu(pv)[pr, pc]), q=q,
                          A=np.ascontiguousarray(av[ar, ac]), b=b)
        sol = solver.solve()
        st = sol.status
        if st not in _decided():  # a fresh, equilibrated solver for the hard ones
            fresh = clarabel.DefaultSolver(sp.csc_matrix(np.triu(pv)), q, sp.csc_matrix(av), b,
                                           cones, self._settings(equilibrate=True))
            sol = fresh.solve()
            st = sol.status
        if st in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
            status = QPStatus.SOLVED
        elif st in (clarabel.SolverStatus.PrimalInfeasible,
                    clarabel.SolverStatus.AlmostPrimalInfeasible):
            status = QPStatus.INFEASIBLE
        else:
            status = QPStatus.MAX_ITER
        return np.asarray(sol.x), np.asarray(sol.z), status, int(sol.iterations), \
            float(sol.obj_val)


def _decided():
    import clarabel

    s = clarabel.SolverStatus
    return (s.Solved, s.AlmostSolved, s.PrimalInfeasible, s.AlmostPrimalInfeasible)


def _rows_cols(a) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of every stored entry of a CSC matrix, in storage order."""
    cols = np.repeat(np.arange(a.shape[1]), np.diff(a.indptr))
    return a.indices.copy(), cols


_DEFAULT = ClarabelQP()


def rows_numpy(c, G, h, mask, A, lo, hi):
    """A padded batch's rows as float64 numpy arrays (``c (B, n)`` sets the shapes):
    ``G (B, m, n)``, ``h (B, m)``, ``mask (B, m)`` bool, and the bound rows ``A (B, r, n)``,
    ``lo``/``hi`` ``(B, r)`` (None without them; missing sides infinite)."""
    bsz, n = c.shape

    def np_(x, shape):
        return torch.as_tensor(x, dtype=torch.float64).cpu().expand(shape).numpy()

    if G is None:
        G, h = c.new_zeros(bsz, 0, n), c.new_zeros(bsz, 0)
    m = G.shape[1]
    mask_n = np.ones((bsz, m), dtype=bool) if mask is None else \
        torch.as_tensor(mask).cpu().expand(bsz, m).numpy().astype(bool)
    if A is None:
        return np_(G, (bsz, m, n)), np_(h, (bsz, m)), mask_n, None, None, None
    r = A.shape[-2]
    return (np_(G, (bsz, m, n)), np_(h, (bsz, m)), mask_n, np_(A, (bsz, r, n)),
            np_(-torch.inf if lo is None else lo, (bsz, r)),
            np_(torch.inf if hi is None else hi, (bsz, r)))


def solve_qp_clarabel(diag, c, G=None, h=None, mask=None, *, A=None, lo=None, hi=None,
                      ball=None, trust_center=None, trust_radius=None, penalty=None,
                      lowrank=None, solver: ClarabelQP | None = None) -> QPSolution:
    """The batch of :func:`~torchpromp.avoid.qp.solve_qp` solved one problem at a time
    by Clarabel (same arguments and result; ``iterations`` are Clarabel's)."""
    solver = solver or _DEFAULT
    bsz, n = c.shape
    dt, dev = c.dtype, c.device

    def np_(x, shape):
        if x is None:
            return None
        t = torch.as_tensor(x, dtype=torch.float64).cpu()
        return t.expand(shape).numpy() if shape is not None else t.numpy()

    diag_n = np_(diag, (bsz, n))
    c_n = np_(c, None)
    g_n, h_n, mask_n, a_n, lo_n, hi_n = rows_numpy(c, G, h, mask, A, lo, hi)
    m, r = g_n.shape[1], 0 if a_n is None else a_n.shape[1]
    b_n = None if ball is None else np_(ball, (bsz,))
    rho_n = None if trust_radius is None else np_(trust_radius, (bsz,))
    ctr_n = None if trust_radius is None else (
        np.zeros((bsz, n)) if trust_center is None else np_(trust_center, (bsz, n)))
    pen_n = None if penalty is None else np_(penalty, (bsz,))
    lr_n = None if lowrank is None else np_(lowrank, None)
    u = np.zeros((bsz, n))
    e = np.zeros((bsz, m))
    zc = np.zeros((bsz, m))
    zl, zh = np.zeros((bsz, r)), np.zeros((bsz, r))
    nb, nt = np.zeros(bsz), np.zeros(bsz)
    status = np.zeros(bsz, dtype=np.int64)
    its = np.zeros(bsz, dtype=np.int64)
    obj = np.zeros(bsz)
    for i in range(bsz):  # the reference: one problem at a time
        x, z, st, it, ob = solver.solve(
            diag_n[i], c_n[i], g_n[i], h_n[i], mask_n[i],
            None if a_n is None else a_n[i], None if lo_n is None else lo_n[i],
            None if hi_n is None else hi_n[i], None if b_n is None else float(b_n[i]),
            None if ctr_n is None else ctr_n[i], None if rho_n is None else float(rho_n[i]),
            None if pen_n is None else float(pen_n[i]), None if lr_n is None else lr_n[i])
        u[i] = x[:n]
        if pen_n is not None:
            e[i] = x[n:]
        j = 0
        if m:
            zc[i] = z[:m] * mask_n[i]
            j = 2 * m if pen_n is not None else m
        if r:
            zh[i], zl[i] = z[j:j + r], z[j + r:j + 2 * r]
            j += 2 * r
        if b_n is not None:
            nb[i] = z[j]
            j += n + 1
        if rho_n is not None:
            nt[i] = z[j]
        status[i], its[i], obj[i] = int(st), it, ob

    def t(a, dtype=dt):
        return torch.as_tensor(a, dtype=dtype, device=dev)

    return QPSolution(t(u), t(status, torch.long), t(its, torch.long), t(obj), t(e), t(zc),
                      t(zl), t(zh), t(nb), t(nt), torch.full((bsz,), float("nan"), dtype=dt,
                                                             device=dev))

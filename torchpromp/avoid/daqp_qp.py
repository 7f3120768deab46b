"""The CPU solver of the trajectory-mode SCP subproblems: DAQP (a dual active-set
method in C for small dense QPs) on one problem at a time, with its real rows.

One problem, in whitened coordinates ``w = mu + L u`` (``n`` weights)::

    min  1/2 u^T diag(D) u + c^T u  (+ pen * sum_i e_i)
    s.t. G u >= h                  (clearance rows; ``G u + e >= h, e >= 0`` when elastic)
         lo <= A u <= hi           (position bounds)
         lb <= u <= ub             (a box: the SCP's trust region on this path)
         ||u|| <= b                (Mahalanobis ball)

Without the ball this is one QP for DAQP. Elastic rows get explicit slacks
``e >= 0`` with the linear weight ``pen`` and a tiny curvature (DAQP needs a positive
definite Hessian); DAQP's own soft constraints were not accurate enough for the
SCP's large penalties.

The ball is one scalar: with its multiplier ``nu`` the problem is the QP above with
Hessian ``diag(D) + nu I``, whose solution ``u(nu)`` has a norm non-increasing in
``nu``. If ``||u(0)|| <= b`` the ball is inactive; else ``nu`` is found by a
safeguarded secant on ``1/||u(nu)|| - 1/b`` inside a bracket (nearly linear in
``nu``, as in trust-region subproblems), each QP warm-started from the previous
one's active set. As ``nu -> inf``, ``u(nu)`` tends to the minimum-norm point of the
hard constraints; when that point lies outside the ball, the problem is infeasible
(the certificate is that point's norm).

Multipliers follow :class:`~torchpromp.avoid.qp.QPSolution`: ``z >= 0`` on the rows
``G u >= h``, ``z_lo``/``z_hi`` on the bounds, ``nu_ball`` the ball's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .clarabel_qp import rows_numpy
from .qp import QPSolution, QPStatus

__all__ = ["DaqpResult", "solve_one", "solve_qp_daqp", "solve_unit_rows"]

#: DAQP's primal feasibility tolerance (in its normalised rows): the SCP asks rows for
#: ``D (1 + 1e-7)``, so they must hold far tighter than DAQP's default ``1e-6``
PRIMAL_TOL = 1e-10
#: the ball's root is accepted when ``| ||u|| - b | <= BALL_TOL b``
BALL_TOL = 1e-9
#: QPs per ball search at most (a bracket and a secant/bisection sequence)
MAX_QPS = 80
#: curvature of the elastic slacks relative to the largest penalty (DAQP needs a
#: positive definite Hessian; DAQP's own soft rows missed Clarabel's L1 optimum by up
#: to 5e-2 relative on SCP subproblems with penalties ~1e7, these agree to 1e-8)
_EPS_SLACK = 1e-8
_OPTIMAL, _INFEASIBLE = 1, -1


@dataclass
class DaqpResult:
    """One problem's answer: ``u (n,)``; DAQP's multipliers (negative where a lower
    side is active) of the box ``lam_box (n,)`` (zeros without one), of the rows
    ``lam_rows (m,)`` and of the bound rows ``lam_bounds (r,)``; ``status`` a
    :class:`QPStatus`, ``qps`` QPs solved, ``iterations`` DAQP's active-set
    iterations over all of them, ``nu`` the ball's multiplier."""

    u: np.ndarray
    lam_box: np.ndarray
    lam_rows: np.ndarray
    lam_bounds: np.ndarray
    status: int
    qps: int
    iterations: int
    nu: float


class _Problem:
    """The stacked QP of one problem, ``x = (u, e)`` (``e`` the elastic slacks, with a
    curvature ``_EPS_SLACK`` times the largest penalty so that DAQP's Hessian is
    positive definite: ``pen e + eps e^2 / 2`` is the L1 penalty to ``eps e^2``),
    and the QPs of its ball search. Constraint order (DAQP's): simple bounds on ``x``
    (the box, ``e >= 0``) when there are any, the rows, the bound rows."""

    def __init__(self, diag, c, G, h, A, lo, hi, lb, ub, penalty, lam0, tol):
        import daqp

        self.daqp = daqp
        n, m = c.shape[0], G.shape[0]
        self.diag, self.c, self.n, self.m, self.tol = diag, c, n, m, tol
        me = m if penalty is not None else 0
        self.me, self.nx = me, n + me
        self.eps = _EPS_SLACK * (1.0 if penalty is None or not m else float(penalty.max()))
        self.r = 0 if A is None else A.shape[0]
        self.nb = self.nx if (lb is not None or me) else 0
        self.f = c if penalty is None else np.concatenate([c, penalty])
        if not (me or self.r or self.nb):  # the plain QP: the rows as they are
            self.A, self.bu, self.bl = np.ascontiguousarray(G), np.full(m, np.inf), h
            self.lam = None if lam0 is None else lam0[1]
            self.qps = self.iters = 0
            return
        rows = [np.concatenate([G, np.eye(m)], 1) if me else G]
        upper, lower = [np.full(m, np.inf)], [h]
        if A is not None:
            rows.append(np.concatenate([A, np.zeros((self.r, me))], 1) if me else A)
            upper.append(hi)
            lower.append(lo)
        if self.nb:
            upper.insert(0, np.concatenate([np.full(n, np.inf) if ub is None else ub,
                                            np.full(me, np.inf)]))
            lower.insert(0, np.concatenate([np.full(n, -np.inf) if lb is None else lb,
                                            np.zeros(me)]))
        self.A = np.ascontiguousarray(np.concatenate(rows, 0))
        self.bu, self.bl = np.concatenate(upper), np.concatenate(lower)
        self.lam = None
        if lam0 is not None:  # (box, rows, bounds) -> DAQP's order
            box, lr, lbd = lam0
            pre = np.zeros(self.nb)
            if box is not None and self.nb:
                pre[:n] = box
            self.lam = np.concatenate([pre, lr, lbd])
        self.qps = self.iters = 0

    def hess(self, nu: float) -> np.ndarray:
        """The diagonal of the Hessian ``(nx,)`` with the ball's multiplier ``nu``."""
        if not self.me:
            return self.diag + nu
        return np.concatenate([self.diag + nu, np.full(self.me, self.eps)])

    def solve(self, nu: float, hard_only: bool = False):
        """``u(nu)``, DAQP's exit flag and multipliers (warm-started from the last
        answer); ``hard_only``: the min-norm point of the constraints other than the
        elastic rows (a point of the ball exists where it lies inside)."""
        hd, f, bl = self.hess(nu), self.f, self.bl
        if hard_only:
            hd, f = np.concatenate([np.ones(self.n), hd[self.n:]]), np.zeros(self.nx)
            if self.me:
                bl = bl.copy()
                bl[self.nb:self.nb + self.m] = -np.inf
        lam0 = None if hard_only else self.lam
        x, _, flag, info = self.daqp.solve(np.diag(hd), f, self.A, self.bu, bl,
                                           primal_tol=self.tol, dual_start=lam0)
        if flag != _OPTIMAL and lam0 is not None:  # a warm start that failed: start cold
            x, _, flag, info = self.daqp.solve(np.diag(hd), f, self.A, self.bu, bl,
                                               primal_tol=self.tol)
        self.qps += 1
        self.iters += int(info["iterations"])
        lam = np.asarray(info["lam"], dtype=float)
        if flag == _OPTIMAL and not hard_only:
            self.lam = lam
        return np.asarray(x, dtype=float)[:self.n], flag, lam

    def result(self, u, lam, status, nu) -> DaqpResult:
        nb, m = self.nb, self.m
        box = lam[:self.n] if nb else np.zeros(self.n)
        return DaqpResult(u, box, lam[nb:nb + m], lam[nb + m:], int(status), self.qps,
                          self.iters, nu)


def _status(flag: int) -> int:
    if flag == _OPTIMAL:
        return QPStatus.SOLVED
    return int(QPStatus.INFEASIBLE) if flag == _INFEASIBLE else QPStatus.MAX_ITER


def solve_one(diag: np.ndarray, c: np.ndarray, G: np.ndarray, h: np.ndarray, *,
              A: np.ndarray | None = None, lo: np.ndarray | None = None,
              hi: np.ndarray | None = None, lb: np.ndarray | None = None,
              ub: np.ndarray | None = None, ball: float | None = None,
              penalty: float | None = None, lam0: np.ndarray | None = None,
              nu0: float = 0.0, tol: float = PRIMAL_TOL) -> DaqpResult:
    """One subproblem (see the module docstring), numpy float64.

    ``diag (n,)`` positive, ``c (n,)``; rows ``G (m, n)``, ``h (m,)``; bound rows
    ``A (r, n)``, ``lo``/``hi`` ``(r,)`` (``+-inf`` allowed); box ``lb``/``ub`` ``(n,)``;
    ``ball`` ``b``; ``penalty`` makes the rows elastic; ``lam0`` DAQP multipliers to
    warm-start from, ``(box (n,) or None, rows (m,), bound rows (r,))`` (e.g. the
    previous SCP step's, mapped onto these rows); ``nu0`` a first guess for the
    ball's multiplier (the previous step's)."""
    if G.ndim != 2 or G.shape[1] != c.shape[0] or h.shape != (G.shape[0],):
        raise ValueError(f"G must have shape (m, {c.shape[0]}) and h (m,), got "
                         f"{G.shape} and {h.shape}")
    # rows are handed over at unit norm: DAQP takes a row whose norm (in its metric)
    # is below its zero tolerance for an empty one and calls the problem infeasible,
    # which the SCP's rows at nearly fixed times (hard via-points) can be; rows that
    # really vanish are vacuous when met and prove infeasibility when not
    nrm = np.sqrt((G * G).sum(-1))
    live = nrm > 1e-12 * (1.0 + (nrm.max() if nrm.size else 0.0))
    if penalty is None and bool((h[~live] > 0).any()):
        return DaqpResult(np.zeros_like(c), np.zeros_like(c), np.zeros(h.shape[0]),
                          np.zeros(0 if A is None else A.shape[0]), int(QPStatus.INFEASIBLE),
                          0, 0, 0.0)
    sc = nrm[live]
    G, h = G[live] / sc[:, None], h[live] / sc
    pen = None if penalty is None else penalty * sc  # the slack of a scaled row, scaled
    if lam0 is not None:
        lam0 = (lam0[0], lam0[1][live] * sc, lam0[2])
    res = solve_unit_rows(diag, c, G, h, A=A, lo=lo, hi=hi, lb=lb, ub=ub, ball=ball,
                          penalty=pen, lam0=lam0, nu0=nu0, tol=tol)
    rows = np.zeros(live.shape[0])
    rows[live] = res.lam_rows / sc
    res.lam_rows = rows
    return res


def row_past_ball(g: np.ndarray, h: np.ndarray, off: np.ndarray, b: float,
                   tol: float) -> np.ndarray:
    """``(R,)``: problems with a hard row ``g u >= h`` that no ``||u|| <= b`` meets,
    ``h > ||g|| b`` (beyond the tolerances the solvers hold rows and ball to). Most
    first SCP steps through an obstacle are infeasible so, and proved at once."""
    r_n = off.shape[0] - 1
    reach = np.sqrt(np.einsum("qn,qn->q", g, g)) * b * (1 + 1e-9) + tol
    owner = np.repeat(np.arange(r_n), np.diff(off))
    return np.bincount(owner[h > reach], minlength=r_n) > 0


def solve_unit_rows(diag: np.ndarray, c: np.ndarray, G: np.ndarray, h: np.ndarray, *,
                    A=None, lo=None, hi=None, lb=None, ub=None, ball: float | None = None,
                    penalty: np.ndarray | None = None, lam0=None, nu0: float = 0.0,
                    tol: float = PRIMAL_TOL) -> DaqpResult:
    """:func:`solve_one` for rows ``G`` already of unit norm, none vanishing; the
    elastic ``penalty`` per row ``(m,)`` (that of the row before it was scaled, times
    its norm). The SCP builds its rows so, for all problems at once."""
    pb = _Problem(diag, c, G, h, A, lo, hi, lb, ub, penalty, lam0, tol)
    if ball is not None and penalty is None and \
            row_past_ball(G, h, np.array([0, G.shape[0]]), float(ball), tol)[0]:
        return pb.result(np.zeros(diag.shape[0]), np.zeros(pb.nb + pb.m + pb.r),
                         QPStatus.INFEASIBLE, 0.0)
    # a known multiplier (the last SCP step's) is tried first: most steps keep the ball
    # active, and then u(0) is never needed
    first = nu0 if ball is not None and nu0 > 0 else 0.0
    u, flag, lam = pb.solve(first)
    if flag != _OPTIMAL or ball is None:
        return pb.result(u, lam, _status(flag), 0.0)
    b = float(ball)
    r = float(np.linalg.norm(u))
    # safeguarded Newton on psi(nu) = 1/||u(nu)|| - 1/b inside a bracket [lo, hi]; while
    # no upper end is known, steps grow at most 10x (at a vertex of the rows u(nu) barely
    # moves and Newton overshoots), and the first such step checks that the ball meets
    # the hard constraints at all: their min-norm point, u(inf), is inside it
    lo, hi, best, checked = 0.0, math.inf, None, False
    if first > 0 and abs(r - b) <= BALL_TOL * b:
        return pb.result(u, lam, QPStatus.SOLVED, first)
    if first > 0 and r < b:  # the ball may be inactive: u(0) decides
        hi, best = first, (u, lam)
        u, flag, lam = pb.solve(0.0)
        r = float(np.linalg.norm(u))
    elif first > 0:
        lo = first
    if lo == 0 and r <= b:
        return pb.result(u, lam, QPStatus.SOLVED, 0.0)
    scale = float(diag.max())
    nu = _newton(pb, lo, u, lam, r, b)
    for _ in range(MAX_QPS):
        if not math.isfinite(hi):
            cap = 10.0 * max(lo, scale)
            if not nu <= cap:  # NaN, or past the cap
                if not checked:
                    checked = True
                    u_mn, fl, _ = pb.solve(0.0, hard_only=True)
                    if fl == _INFEASIBLE or float(np.linalg.norm(u_mn)) > b * (1 + 1e-9):
                        return pb.result(u, lam, QPStatus.INFEASIBLE, lo)
                nu = cap
            if nu > 1e14 * (1.0 + scale):
                break
        elif not lo < nu < hi:
            nu = math.sqrt(lo * hi) if lo > 0 and hi > 100 * lo else 0.5 * (lo + hi)
        u, flag, lam = pb.solve(nu)
        if flag != _OPTIMAL:
            return pb.result(u, lam, _status(flag), nu)
        r = float(np.linalg.norm(u))
        if abs(r - b) <= BALL_TOL * b:
            return pb.result(u, lam, QPStatus.SOLVED, nu)
        if r > b:
            lo = nu
        else:
            hi, best = nu, (u, lam)
        if math.isfinite(hi) and hi - lo <= 1e-13 * hi:
            break
        nu = _newton(pb, nu, u, lam, r, b)
    if best is None:
        return pb.result(u, lam, QPStatus.MAX_ITER, nu)
    return pb.result(best[0], best[1], QPStatus.SOLVED, hi)


def _off_rows(rows: np.ndarray, y: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``y - H^-1 A^T z`` with ``A H^-1 A^T z = A y`` (``H = diag(h)``, ``A`` the active
    ``rows``): ``y`` with its part along the active rows, in the ``H`` metric, taken off
    (least squares where those rows are dependent)."""
    if not rows.shape[0]:
        return y
    s = (rows / h) @ rows.T
    try:
        z = np.linalg.solve(s, rows @ y)
    except np.linalg.LinAlgError:
        z = np.linalg.lstsq(s, rows @ y, rcond=None)[0]
    return y - (rows.T @ z) / h


def _newton(pb: _Problem, nu: float, u: np.ndarray, lam: np.ndarray, r: float,
            b: float) -> float:
    """The Newton step on ``psi(nu) = 1/||u(nu)|| - 1/b`` for the active set of ``u``
    (exact while it stays): with the active rows ``A_a`` as equalities and ``P`` the
    ``u`` part of ``x``, ``dx/dnu = -(y - H^-1 A_a^T z)`` where ``y = H^-1 P^T u``,
    ``A_a H^-1 A_a^T z = A_a y`` (coordinates at a simple bound do not move). NaN
    where the slope is not positive."""
    hd = pb.hess(nu)
    if not pb.nb:  # no simple bounds: every coordinate is free
        y = _off_rows(pb.A[lam != 0], u / hd, hd)
        slope = float(u @ y) / r**3
        return nu - (1.0 / r - 1.0 / b) / slope if slope > 0 else math.nan
    free = lam[:pb.nb] == 0
    rows = pb.A[lam[pb.nb:] != 0][:, free]
    hf = hd[free]
    y = np.zeros(pb.nx)
    y[:pb.n] = u / hd[:pb.n]
    y = _off_rows(rows, y[free], hf)
    du = np.zeros(pb.nx)
    du[free] = -y
    slope = -float(u @ du[:pb.n]) / r**3
    if not slope > 0:
        return math.nan
    return nu - (1.0 / r - 1.0 / b) / slope


def solve_qp_daqp(diag, c, G=None, h=None, mask=None, *, A=None, lo=None, hi=None,
                  ball=None, lb=None, ub=None, penalty=None,
                  tol: float = PRIMAL_TOL) -> QPSolution:
    """A padded batch (the arguments of :func:`~torchpromp.avoid.qp.solve_qp`, with the
    trust region as a box ``lb <= u <= ub``, ``(B, n)`` each) solved one problem at a
    time by :func:`solve_one`; masked rows are dropped, not padded. ``iterations``
    counts DAQP's QPs per problem."""
    bsz, n = c.shape
    dt, dev = c.dtype, c.device

    def np_(x, shape):
        if x is None:
            return None
        return torch.as_tensor(x, dtype=torch.float64).cpu().expand(shape).numpy()

    d_n, c_n = np_(diag, (bsz, n)), np_(c, (bsz, n))
    g_n, h_n, mask_n, a_n, lo_n, hi_n = rows_numpy(c, G, h, mask, A, lo, hi)
    m, r = g_n.shape[1], 0 if a_n is None else a_n.shape[1]
    lb_n, ub_n = np_(lb, (bsz, n)), np_(ub, (bsz, n))
    b_n = None if ball is None else np_(ball, (bsz,))
    pen_n = None if penalty is None else np_(penalty, (bsz,))
    u, zc = np.zeros((bsz, n)), np.zeros((bsz, m))
    zl, zh = np.zeros((bsz, r)), np.zeros((bsz, r))
    nus, obj = np.zeros(bsz), np.zeros(bsz)
    slack = np.zeros((bsz, m))
    status, qps = np.zeros(bsz, dtype=np.int64), np.zeros(bsz, dtype=np.int64)
    box = lb_n is not None
    for i in range(bsz):  # one problem at a time, its real rows only
        keep = mask_n[i]
        res = solve_one(d_n[i], c_n[i], g_n[i][keep], h_n[i][keep],
                        A=None if a_n is None else a_n[i], lo=None if lo_n is None else lo_n[i],
                        hi=None if hi_n is None else hi_n[i],
                        lb=None if not box else lb_n[i], ub=None if not box else ub_n[i],
                        ball=None if b_n is None else float(b_n[i]),
                        penalty=None if pen_n is None else float(pen_n[i]), tol=tol)
        u[i], status[i], qps[i], nus[i] = res.u, res.status, res.qps, res.nu
        zc[i, keep] = -res.lam_rows
        if r:
            zh[i], zl[i] = np.maximum(res.lam_bounds, 0), np.maximum(-res.lam_bounds, 0)
        mi = int(keep.sum())
        e = np.zeros(m)
        if pen_n is not None and mi:
            e[keep] = np.maximum(h_n[i][keep] - g_n[i][keep] @ res.u, 0)
        slack[i] = e
        obj[i] = 0.5 * res.u @ (d_n[i] * res.u) + c_n[i] @ res.u + (
            0.0 if pen_n is None else float(pen_n[i]) * e.sum())

    def t(a, dtype=dt):
        return torch.as_tensor(a, dtype=dtype, device=dev)

    zero = torch.zeros(bsz, dtype=dt, device=dev)
    return QPSolution(t(u), t(status, torch.long), t(qps, torch.long), t(obj), t(slack),
                      t(zc), t(zl), t(zh), t(nus), zero,
                      torch.full((bsz,), float("nan"), dtype=dt, device=dev))

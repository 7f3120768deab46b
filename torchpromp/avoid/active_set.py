"""The trajectory-mode SCP's plain subproblems, many at once, on known active sets.

One problem ``i`` of a batch (``n`` whitened weights, unit rows, the Mahalanobis ball
optional)::

    min  1/2 u^T diag(D_i) u   s.t.  G_i u >= h_i,  ||u|| <= b

On an active set ``A`` (rows held as equalities) the answer with the ball's multiplier
``nu`` is closed form, ``u = H^-1 A^T y`` with ``A H^-1 A^T y = h_A``,
``H = diag(D) + nu``, and it is the QP's answer exactly when the KKT conditions hold:
``y > 0`` and every other row kept. Consecutive SCP steps mostly keep their active
set, and the ball's multiplier moves the answer smoothly between the isolated ``nu``
where the set changes. So each problem starts on the active set of its last step
(mapped onto the new rows) and finds the ball's root by a safeguarded Newton on
``1/||u(nu)|| - 1/b`` on that set, checking the KKT conditions at every step, in a
compiled loop over all problems (numba: a step is a few microseconds, where the same
numpy code is tens of microseconds of call overhead). DAQP
(:mod:`~torchpromp.avoid.daqp_qp`) is called only where the KKT conditions fail, the
active set changing: its answer gives the new set. The ball's emptiness test (the rows'
minimum-norm point outside it) and what the loop cannot settle go to DAQP and to
:func:`~torchpromp.avoid.daqp_qp.solve_unit_rows`, the one-problem search.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .daqp_qp import BALL_TOL, PRIMAL_TOL, DaqpResult, solve_unit_rows
from .qp import QPStatus

__all__ = ["solve_plain_batch"]

#: rounds of (compiled Newton steps, DAQP where the active set changed)
MAX_ROUNDS = 40
#: Newton steps and active-set changes per round
MAX_STEPS = 100
#: active-set changes per problem and round before DAQP is asked
MAX_UPDATES = 20
_OPTIMAL, _INFEASIBLE = 1, -1
# per-problem states of the compiled loop
_OPEN, _DONE, _NEED_QP, _NEED_CHECK, _STUCK = 0, 1, 2, 3, 4


def solve_plain_batch(diag: np.ndarray, g: np.ndarray, h: np.ndarray, off: np.ndarray,
                      ball: float | None, lam0: np.ndarray, nu0: np.ndarray,
                      tol: float = PRIMAL_TOL) -> list[DaqpResult]:
    """The plain subproblems of ``R`` problems (module docstring).

    ``diag (R, n)`` positive; rows ``g (Q, n)`` of unit norm, ``h (Q,)``, problem ``i``
    owning ``g[off[i]:off[i + 1]]``; ``ball`` ``b`` or None; warm start ``lam0 (Q,)``
    in DAQP's signs (negative on an active row, zero elsewhere) and ``nu0 (R,)`` the
    ball's multipliers (the previous SCP step's). Returns one :class:`DaqpResult` per
    problem, as :func:`~torchpromp.avoid.daqp_qp.solve_unit_rows` would (``qps``
    counts DAQP's QPs)."""
    r_n, n = diag.shape
    diag = np.ascontiguousarray(diag, dtype=np.float64)
    g = np.ascontiguousarray(g, dtype=np.float64)
    h = np.ascontiguousarray(h, dtype=np.float64)
    off = np.ascontiguousarray(off, dtype=np.int64)
    lam = np.array(lam0, dtype=np.float64)
    nu = np.zeros(r_n) if ball is None else np.maximum(np.array(nu0, dtype=np.float64), 0.0)
    lo, hi = np.zeros(r_n), np.full(r_n, math.inf)
    flags = np.zeros((r_n, 3), dtype=np.bool_)  # u(0) leaves the ball, checked, fresh
    state = np.full(r_n, _OPEN, dtype=np.int64)
    u = np.zeros((r_n, n))
    qps, iters = np.zeros(r_n, dtype=np.int64), np.zeros(r_n, dtype=np.int64)
    out: list[DaqpResult | None] = [None] * r_n
    b = -1.0 if ball is None else float(ball)
    for _ in range(MAX_ROUNDS):
        _newton_on_sets(diag, g, h, off, lam, nu, lo, hi, flags, state, u, b, tol,
                        BALL_TOL, MAX_STEPS, MAX_UPDATES)
        for i in np.flatnonzero(state == _NEED_QP):  # the active set changes at nu
            e0, e1 = off[i], off[i + 1]
            flag, lam_i, it = _daqp(diag[i] + nu[i], g[e0:e1], h[e0:e1], lam[e0:e1], tol)
            qps[i] += 1
            iters[i] += it
            if flag != _OPTIMAL:
                st = int(QPStatus.INFEASIBLE) if flag == _INFEASIBLE else int(QPStatus.MAX_ITER)
                out[i] = DaqpResult(np.zeros(n), np.zeros(n), lam_i, np.zeros(0), st,
                                    int(qps[i]), int(iters[i]), 0.0)
                state[i] = _DONE
                continue
            lam[e0:e1] = lam_i
            flags[i, 2] = True  # DAQP's set: evaluated next, at the same nu
            state[i] = _OPEN
        check = state == _NEED_CHECK
        if check.any():  # does the ball meet the rows? Their min-norm point, same loop
            mn_state = np.where(check, _OPEN, _DONE)
            mn_lam, mn_u = lam.copy(), np.zeros((r_n, n))
            _newton_on_sets(np.ones((r_n, n)), g, h, off, mn_lam, np.zeros(r_n),
                            np.zeros(r_n), np.full(r_n, math.inf),
                            np.zeros((r_n, 3), dtype=np.bool_), mn_state, mn_u, -1.0, tol,
                            BALL_TOL, MAX_STEPS, MAX_UPDATES)
        for i in np.flatnonzero(check):
            e0, e1 = off[i], off[i + 1]
            if mn_state[i] == _DONE:
                flag, u_mn = _OPTIMAL, mn_u[i]
            else:
                flag, _, it, u_mn = _daqp(np.ones(n), g[e0:e1], h[e0:e1], None, tol,
                                          with_x=True)
                qps[i] += 1
                iters[i] += it
            if flag == _INFEASIBLE or float(np.linalg.norm(u_mn)) > b * (1 + 1e-9):
                out[i] = DaqpResult(u[i].copy(), np.zeros(n), lam[e0:e1].copy(), np.zeros(0),
                                    int(QPStatus.INFEASIBLE), int(qps[i]), int(iters[i]),
                                    float(lo[i]))
                state[i] = _DONE
            else:
                flags[i, 1] = True
                state[i] = _OPEN
        if not (state == _OPEN).any():
            break
    for i in range(r_n):
        if out[i] is not None:
            continue
        e0, e1 = off[i], off[i + 1]
        if state[i] == _DONE:
            out[i] = DaqpResult(u[i].copy(), np.zeros(n), lam[e0:e1].copy(), np.zeros(0),
                                int(QPStatus.SOLVED), int(qps[i]), int(iters[i]),
                                float(nu[i]))
        else:  # what the loop could not settle: the one-problem search, from here
            res = solve_unit_rows(diag[i], np.zeros(n), g[e0:e1], h[e0:e1], ball=ball,
                                  lam0=(None, lam[e0:e1], np.zeros(0)), nu0=float(nu[i]),
                                  tol=tol)
            res.qps += int(qps[i])
            res.iterations += int(iters[i])
            out[i] = res
    return out  # type: ignore[return-value]


def _daqp(hd, g, h, lam, tol, with_x: bool = False):
    """DAQP on one plain QP with Hessian ``diag(hd)``, warm-started from ``lam`` (if
    any row is active in it): ``(flag, lam, iterations[, x])``."""
    import daqp

    hess = np.diag(hd)
    upper, f = np.full(h.shape[0], np.inf), np.zeros(hd.shape[0])
    warm = lam if lam is not None and bool((lam != 0).any()) else None
    x, _, flag, info = daqp.solve(hess, f, g, upper, h, primal_tol=tol, dual_start=warm)
    its = int(info["iterations"])
    if flag != _OPTIMAL and warm is not None:  # a warm start that failed: start cold
        x, _, flag, info = daqp.solve(hess, f, g, upper, h, primal_tol=tol)
        its += int(info["iterations"])
    out = (flag, np.asarray(info["lam"], dtype=float), its)
    return (*out, np.asarray(x, dtype=float)) if with_x else out


@njit(cache=True, nogil=True)
def _newton_on_sets(diag, g, h, off, lam, nu, lo, hi, flags, state, u_out, b, tol,
                    ball_tol, max_steps, max_updates):  # pragma: no cover - compiled
    """For every open problem: Newton on the ball's multiplier on the active set of
    ``lam`` (its nonzero rows), the KKT conditions checked at every step. Leaves each
    problem ``_DONE`` (``u_out``, ``lam``, ``nu`` its answer), ``_NEED_QP`` (the set
    changes at ``nu``: ``lam`` is still the last good set), ``_NEED_CHECK`` (no upper
    end of the bracket known and the step past its cap: is the ball empty?),
    ``_STUCK`` (for the one-problem search) or ``_OPEN`` (out of steps).
    ``flags[i] = (u(0) leaves the ball, the ball was checked, the set is DAQP's)``."""
    r_n, n = diag.shape
    for i in range(r_n):
        if state[i] != _OPEN:
            continue
        e0, e1 = off[i], off[i + 1]
        m = e1 - e0
        scale = 0.0
        for j in range(n):
            scale = max(scale, diag[i, j])
        idx = np.empty(m, dtype=np.int64)
        updates = 0
        for _ in range(max_steps):
            k = 0
            for q in range(e0, e1):
                if lam[q] != 0.0:
                    idx[k] = q
                    k += 1
            hd = diag[i] + nu[i]
            w = np.empty((k, n))
            for a in range(k):
                for j in range(n):
                    w[a, j] = g[idx[a], j] / hd[j]
            mat = np.empty((k, k))
            for a in range(k):
                for c in range(a + 1):
                    s = 0.0
                    for j in range(n):
                        s += w[a, j] * g[idx[c], j]
                    mat[a, c] = s
                    mat[c, a] = s
            chol, good = _cholesky(mat)
            if not good:
                state[i] = _STUCK if flags[i, 2] else _NEED_QP
                break
            rhs = np.empty(k)
            for a in range(k):
                rhs[a] = h[idx[a]]
            y = _cho_solve(chol, rhs)
            u = np.zeros(n)
            drop, y_min = -1, 0.0
            for a in range(k):
                if not y[a] > y_min:
                    drop, y_min = a, y[a]
                for j in range(n):
                    u[j] += y[a] * w[a, j]
            add, worst = -1, tol
            if drop < 0:  # every other row kept (DAQP's tolerance)?
                for q in range(e0, e1):
                    s = h[q]
                    for j in range(n):
                        s -= g[q, j] * u[j]
                    if s > worst and lam[q] == 0.0:
                        add, worst = q, s
            if drop >= 0 or add >= 0:  # the active set changes here
                if flags[i, 2]:  # DAQP's own set fails the check (tolerance-level)
                    state[i] = _STUCK
                    break
                if updates >= max_updates:
                    state[i] = _NEED_QP
                    break
                # one change at a time, as an active-set method: a row with a multiplier
                # of the wrong sign leaves, else the most violated row joins; DAQP
                # decides when that does not settle it
                updates += 1
                if drop >= 0:
                    lam[idx[drop]] = 0.0
                else:
                    lam[add] = -1.0  # a placeholder: the next solve gives its multiplier
                continue
            flags[i, 2] = False
            for a in range(k):
                lam[idx[a]] = -y[a]
            r = 0.0
            for j in range(n):
                r += u[j] * u[j]
            r = math.sqrt(r)
            nui = nu[i]
            if b < 0.0 or (nui == 0.0 and r <= b) or (nui > 0.0 and abs(r - b) <= ball_tol * b):
                u_out[i] = u
                state[i] = _DONE
                break
            # the slope of ||u|| on this set: du = -H^-1 (u - A^T z), M z = A H^-1 u
            wu = np.empty(k)
            for a in range(k):
                s = 0.0
                for j in range(n):
                    s += w[a, j] * u[j]
                wu[a] = s
            z = _cho_solve(chol, wu)
            dr = 0.0
            for j in range(n):
                s = u[j]
                for a in range(k):
                    s -= z[a] * g[idx[a], j]
                dr -= u[j] * s / hd[j]
            dr = dr / r if r > 0.0 else math.nan
            if r > b:
                lo[i] = nui
                if nui == 0.0:
                    flags[i, 0] = True
            else:
                hi[i] = nui
            step = nui + (1.0 / r - 1.0 / b) * r * r / dr if dr < 0.0 else math.nan
            may_zero = lo[i] == 0.0 and not flags[i, 0]
            if step <= 0.0 and may_zero:
                step = 0.0  # below the bracket's lower end 0: test the ball inactive
            fine = math.isfinite(step) and step < hi[i] and (
                step > lo[i] or (step == 0.0 and may_zero))
            if not math.isinf(hi[i]):
                if hi[i] - lo[i] <= 1e-13 * hi[i]:
                    state[i] = _STUCK
                    break
                if not fine:
                    if lo[i] > 0.0 and hi[i] > 100.0 * lo[i]:
                        step = math.sqrt(lo[i] * hi[i])
                    else:
                        step = 0.5 * (lo[i] + hi[i])
            else:
                cap = 10.0 * max(lo[i], scale)
                if not step <= cap:  # NaN, or past the cap
                    if not flags[i, 1]:
                        state[i] = _NEED_CHECK
                        break
                    step = cap
                if step > 1e14 * (1.0 + scale):
                    state[i] = _STUCK
                    break
            nu[i] = step


@njit(cache=True, nogil=True)
def _cholesky(mat):  # pragma: no cover - compiled
    """Lower Cholesky factor of a small symmetric matrix, and whether it is positive
    definite (relative to its diagonal)."""
    k = mat.shape[0]
    low = np.zeros((k, k))
    top = 0.0
    for a in range(k):
        top = max(top, mat[a, a])
    for a in range(k):
        for c in range(a + 1):
            s = mat[a, c]
            for j in range(c):
                s -= low[a, j] * low[c, j]
            if a == c:
                if not s > 1e-14 * top:
                    return low, False
                low[a, a] = math.sqrt(s)
            else:
                low[a, c] = s / low[c, c]
    return low, True


@njit(cache=True, nogil=True)
def _cho_solve(low, rhs):  # pragma: no cover - compiled
    k = rhs.shape[0]
    x = rhs.copy()
    for a in range(k):
        for j in range(a):
            x[a] -= low[a, j] * x[j]
        x[a] /= low[a, a]
    for a in range(k - 1, -1, -1):
        for j in range(a + 1, k):
            x[a] -= low[j, a] * x[j]
        x[a] /= low[a, a]
    return x

"""The trajectory-mode SCP's subproblems with the Mahalanobis ball, many at once, on
known active sets.

One problem ``i`` of a batch (``n`` whitened weights, unit rows; the box, the bound
rows and elastic rows as the SCP asks, see :mod:`~torchpromp.avoid.daqp_qp`)::

    min  1/2 u^T diag(D_i) u (+ pen . e)   s.t.  G_i u (+ e) >= h_i,  ||u|| <= b, ...

On an active set (constraints held as equalities, coordinates held at a bound) the
answer with the ball's multiplier ``nu`` is closed form, ``x_F = H_F^-1 (A_F^T y -
f_F)`` with ``A_F H_F^-1 A_F^T y = beta - A_X x_X + A_F H_F^-1 f_F``,
``H = diag(D) + nu`` on ``u`` (the slacks' curvature unchanged), and it is the QP's
answer exactly when the KKT conditions hold: every multiplier of the right sign and
every other constraint kept. Consecutive SCP steps mostly keep their active set, and
the ball's multiplier moves the answer smoothly between the isolated ``nu`` where the
set changes. So each problem starts on the active set of its last step (mapped onto
the new rows) and finds the ball's root by a safeguarded Newton on
``1/||u(nu)|| - 1/b`` on that set, checking the KKT conditions at every step and
changing the set one constraint at a time where they fail, in a compiled loop over
all problems (numba: a step costs microseconds, where the same numpy code is tens of
microseconds of call overhead). DAQP (:mod:`~torchpromp.avoid.daqp_qp`) is called
only where that does not settle the set, for the ball's emptiness test, and, through
:func:`~torchpromp.avoid.daqp_qp.solve_unit_rows` (the one-problem search), for what
the loop cannot settle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .compiled import cho_solve, cholesky, compiled
from .daqp_qp import (
    _EPS_SLACK,
    BALL_TOL,
    PRIMAL_TOL,
    DaqpResult,
    _Problem,
    row_past_ball,
    solve_unit_rows,
)
from .qp import QPStatus

__all__ = ["BatchAnswer", "Extra", "solve_arrays", "solve_batch"]

#: rounds of (compiled Newton steps, DAQP where the active set changed)
MAX_ROUNDS = 40
#: Newton steps and active-set changes per round
MAX_STEPS = 100
#: active-set changes per problem and round before DAQP is asked
MAX_UPDATES = 20
_OPTIMAL, _INFEASIBLE = 1, -1
# per-problem states of the compiled loop
_OPEN, _DONE, _NEED_QP, _NEED_CHECK, _STUCK = 0, 1, 2, 3, 4


@dataclass
class Extra:
    """The other constraints of a batch's problems, each optional: the box
    ``lb <= u <= ub`` ``(R, n)`` each (the SCP's trust region), bound rows
    ``lo <= A u <= hi`` with ``A (r, n)`` shared and ``lo``/``hi`` ``(R, r)``, and
    elastic rows: ``penalty (Q,)`` per (unit) row, the L1 price of its shortfall,
    with the slacks' curvature of :mod:`~torchpromp.avoid.daqp_qp`."""

    lb: np.ndarray | None = None
    ub: np.ndarray | None = None
    A: np.ndarray | None = None
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    penalty: np.ndarray | None = None


@dataclass
class BatchAnswer:
    """The answers of :func:`solve_arrays`' ``R`` problems: ``status (R,)``
    (:class:`QPStatus`), ``u (R, n)``, DAQP's multipliers (its signs) of the rows
    ``lam_rows (Q,)`` (problem ``i``'s at ``off[i]:off[i + 1]``), of the box
    ``lam_box (R, n)`` and of the bound rows ``lam_bounds (R, r)``, the ball's ``nu
    (R,)``, DAQP's QPs ``qps (R,)`` and iterations ``iterations (R,)``."""

    off: np.ndarray
    status: np.ndarray
    u: np.ndarray
    lam_rows: np.ndarray
    lam_box: np.ndarray
    lam_bounds: np.ndarray
    nu: np.ndarray
    qps: np.ndarray
    iterations: np.ndarray

    def result(self, i: int) -> DaqpResult:
        """Problem ``i``'s answer alone."""
        e0, e1 = self.off[i], self.off[i + 1]
        return DaqpResult(self.u[i].copy(), self.lam_box[i].copy(),
                          self.lam_rows[e0:e1].copy(), self.lam_bounds[i].copy(),
                          int(self.status[i]), int(self.qps[i]), int(self.iterations[i]),
                          float(self.nu[i]))


def solve_batch(diag: np.ndarray, g: np.ndarray, h: np.ndarray, off: np.ndarray,
                ball: float | None, lam0: np.ndarray, nu0: np.ndarray,
                extra: Extra | None = None, box0: np.ndarray | None = None,
                bounds0: np.ndarray | None = None,
                tol: float = PRIMAL_TOL) -> list[DaqpResult]:
    """:func:`solve_arrays`, one :class:`DaqpResult` per problem, as
    :func:`~torchpromp.avoid.daqp_qp.solve_unit_rows` would answer it."""
    ans = solve_arrays(diag, g, h, off, ball, lam0, nu0, extra, box0, bounds0, tol)
    return [ans.result(i) for i in range(ans.status.shape[0])]


def solve_arrays(diag: np.ndarray, g: np.ndarray, h: np.ndarray, off: np.ndarray,
                 ball: float | None, lam0: np.ndarray, nu0: np.ndarray,
                 extra: Extra | None = None, box0: np.ndarray | None = None,
                 bounds0: np.ndarray | None = None,
                 tol: float = PRIMAL_TOL) -> BatchAnswer:
    """The subproblems of ``R`` problems (module docstring).

    ``diag (R, n)`` positive; rows ``g (Q, n)`` of unit norm, ``h (Q,)``, problem ``i``
    owning ``g[off[i]:off[i + 1]]``; ``ball`` ``b`` or None; ``extra`` the box, bound
    rows and penalties (:class:`Extra`). Warm start, in DAQP's signs (negative where
    a lower side is active, positive an upper, zero elsewhere): ``lam0 (Q,)`` the
    rows', ``box0 (R, n)`` the box's, ``bounds0 (R, r)`` the bound rows'; ``nu0 (R,)``
    the ball's multipliers (the previous SCP step's). The answers as arrays
    (:class:`BatchAnswer`; ``qps`` counts DAQP's QPs)."""
    ex = Extra() if extra is None else extra
    r_n, n = diag.shape
    f64 = np.float64
    diag = np.ascontiguousarray(diag, dtype=f64)
    g = np.ascontiguousarray(g, dtype=f64)
    h = np.ascontiguousarray(h, dtype=f64)
    off = np.ascontiguousarray(off, dtype=np.int64)
    has_box, elastic = ex.lb is not None, ex.penalty is not None
    lb = np.ascontiguousarray(ex.lb, dtype=f64) if has_box else np.full((r_n, n), -np.inf)
    ub = np.ascontiguousarray(ex.ub, dtype=f64) if has_box else np.full((r_n, n), np.inf)
    amat = np.zeros((0, n)) if ex.A is None else np.ascontiguousarray(ex.A, dtype=f64)
    nr = amat.shape[0]
    alo = np.zeros((r_n, 0)) if ex.A is None else np.ascontiguousarray(ex.lo, dtype=f64)
    ahi = np.zeros((r_n, 0)) if ex.A is None else np.ascontiguousarray(ex.hi, dtype=f64)
    pen = np.ascontiguousarray(ex.penalty, dtype=f64) if elastic else np.zeros(g.shape[0])
    lam = np.array(lam0, dtype=f64)
    lbox = np.zeros((r_n, n)) if box0 is None or not has_box else np.array(box0, dtype=f64)
    lbnd = np.zeros((r_n, nr)) if bounds0 is None or not nr else np.array(bounds0, dtype=f64)
    # the slacks start at their bound 0 (most rows are met); DAQP's warm starts know
    # nothing of them
    lslack = np.full(g.shape[0], -1.0 if elastic else 0.0)
    nu = np.zeros(r_n) if ball is None else np.maximum(np.array(nu0, dtype=f64), 0.0)
    lo, hi = np.zeros(r_n), np.full(r_n, math.inf)
    flags = np.zeros((r_n, 3), dtype=np.bool_)  # u(0) leaves the ball, checked, fresh
    state = np.full(r_n, _OPEN, dtype=np.int64)
    u = np.zeros((r_n, n))
    qps, iters = np.zeros(r_n, dtype=np.int64), np.zeros(r_n, dtype=np.int64)
    status = np.full(r_n, -1, dtype=np.int64)  # -1: not decided yet
    nu_out = np.zeros(r_n)
    data = (g, h, off, lb, ub, amat, alo, ahi, pen)
    b = -1.0 if ball is None else float(ball)

    def problem(i: int) -> _Problem:
        """Problem ``i`` as DAQP's stacked QP, warm-started from the loop's set."""
        e0, e1 = off[i], off[i + 1]
        pb = _Problem(diag[i], np.zeros(n), g[e0:e1], h[e0:e1], amat if nr else None,
                      alo[i] if nr else None, ahi[i] if nr else None,
                      lb[i] if has_box else None, ub[i] if has_box else None,
                      pen[e0:e1] if elastic else None, None, tol)
        parts = ([lbox[i]] if has_box else [np.zeros(n)] if pb.nb else []) + \
            ([lslack[e0:e1]] if elastic else []) + [lam[e0:e1], lbnd[i]]
        pb.lam = np.concatenate(parts)
        return pb

    def take(i: int, pb: _Problem, lam_all: np.ndarray) -> None:
        """DAQP's multipliers back into the loop's arrays."""
        e0, e1, nb, m = off[i], off[i + 1], pb.nb, pb.m
        if has_box:
            lbox[i] = lam_all[:n]
        if elastic:
            lslack[e0:e1] = lam_all[n:nb]
        lam[e0:e1] = lam_all[nb:nb + m]
        lbnd[i] = lam_all[nb + m:]
        qps[i] += pb.qps
        iters[i] += pb.iters

    def decide(i: int, st: int, nu_i: float) -> None:
        """Problem ``i``'s answer is as the loop leaves it."""
        status[i], nu_out[i], state[i] = st, nu_i, _DONE

    if ball is not None and not elastic:  # one row beyond the ball's reach proves it
        for i in np.flatnonzero(row_past_ball(g, h, off, b, tol)):
            decide(i, QPStatus.INFEASIBLE, 0.0)
    for _ in range(MAX_ROUNDS):
        _newton_on_sets(diag, *data, lam, lbox, lbnd, lslack, nu, lo, hi, flags, state, u,
                        b, has_box, elastic, tol, BALL_TOL, _EPS_SLACK, MAX_STEPS,
                        MAX_UPDATES)
        for i in np.flatnonzero(state == _NEED_QP):  # the active set changes at nu
            pb = problem(i)
            _, flag, lam_all = pb.solve(float(nu[i]))
            take(i, pb, lam_all if flag == _OPTIMAL else pb.lam)
            if flag != _OPTIMAL:  # infeasible rows (hard ones): the search says so
                state[i] = _STUCK
                continue
            flags[i, 2] = True  # DAQP's set: evaluated next, at the same nu
            state[i] = _OPEN
        check = state == _NEED_CHECK
        if check.any() and not elastic:  # does the ball meet the rest? Their min-norm
            mn_state = np.where(check, _OPEN, _DONE)  # point, by the same loop
            mn_u = np.zeros((r_n, n))
            _newton_on_sets(np.ones((r_n, n)), *data, lam.copy(), lbox.copy(), lbnd.copy(),
                            lslack.copy(), np.zeros(r_n), np.zeros(r_n),
                            np.full(r_n, math.inf), np.zeros((r_n, 3), dtype=np.bool_),
                            mn_state, mn_u, -1.0, has_box, False, tol, BALL_TOL, _EPS_SLACK,
                            MAX_STEPS, MAX_UPDATES)
        for i in np.flatnonzero(check):
            if not elastic and mn_state[i] == _DONE:
                u_mn, flag = mn_u[i], _OPTIMAL
            else:  # (with elastic rows: the min-norm point of the box and bound rows)
                pb = problem(i)
                u_mn, flag, _ = pb.solve(0.0, hard_only=True)
                qps[i] += pb.qps
                iters[i] += pb.iters
            if flag == _INFEASIBLE or float(np.linalg.norm(u_mn)) > b * (1 + 1e-9):
                decide(i, QPStatus.INFEASIBLE, lo[i])
            else:
                flags[i, 1] = True
                state[i] = _OPEN
        if not (state == _OPEN).any():
            break
    for i in np.flatnonzero(status < 0):
        if state[i] == _DONE:
            status[i], nu_out[i] = QPStatus.SOLVED, nu[i]
            continue
        e0, e1 = off[i], off[i + 1]
        # what the loop could not settle: the one-problem search, from here
        kw = {} if not nr else {"A": amat, "lo": alo[i], "hi": ahi[i]}
        if has_box:
            kw.update(lb=lb[i], ub=ub[i])
        if elastic:
            kw["penalty"] = pen[e0:e1]
        res = solve_unit_rows(diag[i], np.zeros(n), g[e0:e1], h[e0:e1], ball=ball,
                              lam0=(lbox[i] if has_box else None, lam[e0:e1], lbnd[i]),
                              nu0=float(nu[i]), tol=tol, **kw)
        u[i], lam[e0:e1], lbox[i], lbnd[i] = res.u, res.lam_rows, res.lam_box, res.lam_bounds
        status[i], nu_out[i] = res.status, res.nu
        qps[i] += res.qps
        iters[i] += res.iterations
    return BatchAnswer(off, status, u, lam, lbox, lbnd, nu_out, qps, iters)


@compiled
def _newton_on_sets(diag, g, h, off, lb, ub, amat, alo, ahi, pen, lam, lbox, lbnd, lslack,
                    nu, lo, hi, flags, state, u_out, b, has_box, elastic, tol, ball_tol,
                    eps_slack, max_steps, max_updates):  # pragma: no cover - compiled
    """For every open problem: Newton on the ball's multiplier on the active set of
    its multipliers (``lam`` the rows', ``lbox`` the box's, ``lbnd`` the bound rows',
    ``lslack`` the slacks' bounds: nonzero where active, negative at a lower side),
    the KKT conditions checked at every step and the set changed one constraint at a
    time where they fail. Variables ``x = (u, e)``, ``e`` the slacks of elastic rows.
    Leaves each problem ``_DONE`` (``u_out``, the multipliers and ``nu`` its answer),
    ``_NEED_QP`` (the set changes at ``nu`` and one change at a time did not settle
    it: the multipliers are the last good set's), ``_NEED_CHECK`` (no upper end of the
    bracket known and the step past its cap: is the ball empty?), ``_STUCK`` (for the
    one-problem search) or ``_OPEN`` (out of steps). ``flags[i] = (u(0) leaves the
    ball, the ball was checked, the set is DAQP's)``."""
    r_n, n = diag.shape
    nr = amat.shape[0]
    anorm = np.empty(nr)
    for t in range(nr):
        anorm[t] = math.sqrt((amat[t] * amat[t]).sum())
    for i in range(r_n):
        if state[i] != _OPEN:
            continue
        e0, e1 = off[i], off[i + 1]
        m = e1 - e0
        me = m if elastic else 0
        nx = n + me
        scale, eps = 0.0, 0.0
        for j in range(n):
            scale = max(scale, diag[i, j])
        if elastic:  # the slacks' curvature, as daqp_qp's
            for q in range(e0, e1):
                eps = max(eps, pen[q])
            eps = eps_slack * (eps if m else 1.0)
        hx = np.empty(nx)  # the Hessian's diagonal, and the linear term
        fx = np.zeros(nx)
        for q in range(me):
            hx[n + q] = eps
            fx[n + q] = pen[e0 + q]
        lower = np.full(nx, -np.inf)
        upper = np.full(nx, np.inf)
        for j in range(n):
            lower[j], upper[j] = lb[i, j], ub[i, j]
        for q in range(me):
            lower[n + q] = 0.0
        mult = np.zeros(nx)  # the simple bounds' multipliers (box, then slacks)
        vec = np.empty((m + nr, nx))  # the active constraints, signed: a . x >= beta
        beta = np.empty(m + nr)
        where = np.empty(m + nr, dtype=np.int64)  # row q, or -1 - t for bound row t
        free = np.ones(nx, dtype=np.bool_)
        xfix = np.zeros(nx)
        updates = 0
        # the fixed set's work arrays, grown when more constraints are held
        room = max(1, min(m + nr, nx))
        w, mat, low = np.empty((room, nx)), np.empty((room, room)), np.empty((room, room))
        rhs, y, res, dy = np.empty(room), np.empty(room), np.empty(room), np.empty(room)
        wu, z, x = np.empty(room), np.empty(room), np.empty(nx)
        ref_x = np.zeros(nx)  # where the rows' slacks were last checked, and lower
        ref_sl = np.full(m + nr, -np.inf)  # bounds of them (none yet)
        for _ in range(max_steps):
            for j in range(n):
                mult[j] = lbox[i, j] if has_box else 0.0
            for q in range(me):
                mult[n + q] = lslack[e0 + q]
            for j in range(nx):
                free[j] = mult[j] == 0.0
                xfix[j] = 0.0 if free[j] else (lower[j] if mult[j] < 0.0 else upper[j])
            k = 0
            for q in range(e0, e1):
                if lam[q] != 0.0:
                    vec[k] = 0.0
                    vec[k, :n] = g[q]
                    if elastic:
                        vec[k, n + q - e0] = 1.0
                    beta[k] = h[q]
                    where[k] = q
                    k += 1
            for t in range(nr):
                if lbnd[i, t] != 0.0:
                    sg = 1.0 if lbnd[i, t] < 0.0 else -1.0
                    vec[k] = 0.0
                    for j in range(n):
                        vec[k, j] = sg * amat[t, j]
                    beta[k] = sg * (alo[i, t] if sg > 0.0 else ahi[i, t])
                    where[k] = -1 - t
                    k += 1
            for j in range(n):
                hx[j] = diag[i, j] + nu[i]
            if k > room:
                room = k
                w, mat, low = np.empty((room, nx)), np.empty((room, room)), np.empty((room, room))
                rhs, y, res, dy = np.empty(room), np.empty(room), np.empty(room), np.empty(room)
                wu, z = np.empty(room), np.empty(room)
            for a in range(k):
                s = beta[a]
                for j in range(nx):
                    if free[j]:
                        w[a, j] = vec[a, j] / hx[j]
                        s += w[a, j] * fx[j]
                    else:
                        w[a, j] = 0.0
                        s -= vec[a, j] * xfix[j]
                rhs[a] = s
            for a in range(k):
                for c in range(a + 1):
                    s = 0.0
                    for j in range(nx):
                        s += w[a, j] * vec[c, j]
                    mat[a, c] = s
                    mat[c, a] = s
            if not cholesky(mat, low, k):
                state[i] = _STUCK if flags[i, 2] else _NEED_QP
                break
            cho_solve(low, k, rhs, y)
            x[:] = xfix
            for j in range(nx):
                if free[j]:
                    s = -fx[j]
                    for a in range(k):
                        s += y[a] * vec[a, j]
                    x[j] = s / hx[j]
            # one step of iterative refinement on the held constraints (their system is
            # ill-conditioned where slacks' small curvature meets large multipliers)
            for a in range(k):
                s = beta[a]
                for j in range(nx):
                    s -= vec[a, j] * x[j]
                res[a] = s
            cho_solve(low, k, res, dy)
            for a in range(k):
                y[a] += dy[a]
            for j in range(nx):
                if free[j]:
                    s = 0.0
                    for a in range(k):
                        s += dy[a] * vec[a, j]
                    x[j] += s / hx[j]
            # the held constraints hold (a nearly dependent set can pass the factorisation
            # and miss them): else DAQP decides
            held = True
            for a in range(k):  # to rounding: the residual against the terms' size
                s, size = -beta[a], abs(beta[a])
                for j in range(nx):
                    s += vec[a, j] * x[j]
                    size += abs(vec[a, j] * x[j])
                if abs(s) > tol + 1e-9 * size:
                    held = False
            if not held:
                state[i] = _STUCK if flags[i, 2] else _NEED_QP
                break
            # KKT: the most negative multiplier leaves (a row's, or a held coordinate's)
            drop, worst = -1, 0.0
            for a in range(k):
                if not y[a] > worst:
                    drop, worst = a, y[a]
            release = -1
            for j in range(nx):
                if not free[j]:
                    s = hx[j] * x[j] + fx[j]
                    for a in range(k):
                        s -= y[a] * vec[a, j]
                    mu = s if mult[j] < 0.0 else -s
                    if not mu > worst:
                        release, worst = j, mu
            add, side, viol = -1, 0.0, tol
            if drop < 0 and release < 0:  # the most violated constraint joins
                for j in range(nx):
                    if free[j]:
                        if lower[j] - x[j] > viol:
                            add, side, viol = j, -1.0, lower[j] - x[j]
                        elif x[j] - upper[j] > viol:
                            add, side, viol = j, 1.0, x[j] - upper[j]
                # rows move by at most |du| (unit rows; the bound rows by |a| |du|) from
                # their slack at the last check: only those that could now fall short
                # are computed, the others keep a lower bound of their slack
                du = 0.0
                for j in range(n):
                    du += (x[j] - ref_x[j]) ** 2
                du = math.sqrt(du)
                for q in range(e0, e1):
                    c = q - e0
                    if lam[q] != 0.0:
                        ref_sl[c] = 0.0
                        continue
                    bound = ref_sl[c] - du - (abs(x[n + c] - ref_x[n + c]) if elastic else 0.0)
                    if bound >= -tol:
                        ref_sl[c] = bound
                        continue
                    s = h[q] - (x[n + c] if elastic else 0.0)
                    for j in range(n):
                        s -= g[q, j] * x[j]
                    ref_sl[c] = -s
                    if s > viol:
                        add, side, viol = nx + q, -1.0, s
                for t in range(nr):
                    if lbnd[i, t] != 0.0:
                        ref_sl[m + t] = 0.0
                        continue
                    nn = anorm[t]
                    bound = ref_sl[m + t] - du * nn
                    if bound >= -tol * nn:
                        ref_sl[m + t] = bound
                        continue
                    s = 0.0
                    for j in range(n):
                        s += amat[t, j] * x[j]
                    ref_sl[m + t] = min(s - alo[i, t], ahi[i, t] - s)
                    if (alo[i, t] - s) > viol * nn:
                        add, side, viol = nx + e1 + t, -1.0, (alo[i, t] - s) / nn
                    elif (s - ahi[i, t]) > viol * nn:
                        add, side, viol = nx + e1 + t, 1.0, (s - ahi[i, t]) / nn
                ref_x[:] = x
            if drop >= 0 or release >= 0 or add >= 0:  # the active set changes here
                if flags[i, 2]:  # DAQP's own set fails the check (tolerance-level)
                    state[i] = _STUCK
                    break
                if updates >= max_updates:
                    state[i] = _NEED_QP
                    break
                # one change at a time, as an active-set method; DAQP decides when
                # that does not settle it (placeholders: the next solve gives values)
                updates += 1
                if release >= 0:
                    _set_bound(lbox, lslack, i, n, e0, release, 0.0)
                elif drop >= 0:
                    if where[drop] >= 0:
                        lam[where[drop]] = 0.0
                    else:
                        lbnd[i, -1 - where[drop]] = 0.0
                elif add < nx:
                    _set_bound(lbox, lslack, i, n, e0, add, side)
                elif add < nx + e1:
                    lam[add - nx] = side
                else:
                    lbnd[i, add - nx - e1] = side
                continue
            flags[i, 2] = False
            for a in range(k):  # DAQP's signs: H x + f + A^T lam + lam_bounds = 0
                if where[a] >= 0:
                    lam[where[a]] = -y[a]
                else:
                    t = -1 - where[a]
                    lbnd[i, t] = -y[a] if lbnd[i, t] < 0.0 else y[a]
            for j in range(nx):
                if not free[j]:
                    s = hx[j] * x[j] + fx[j]
                    for a in range(k):
                        s -= y[a] * vec[a, j]
                    _set_bound(lbox, lslack, i, n, e0, j, -s)
            r = 0.0
            for j in range(n):
                r += x[j] * x[j]
            r = math.sqrt(r)
            nui = nu[i]
            if b < 0.0 or (nui == 0.0 and r <= b) or (nui > 0.0 and abs(r - b) <= ball_tol * b):
                u_out[i] = x[:n]
                state[i] = _DONE
                break
            # the slope of ||u|| on this set: nu multiplies u only (P), so
            # dx_F = H_F^-1 (A_F^T z - P x_F) with M z = A_F H_F^-1 P x_F
            for a in range(k):
                s = 0.0
                for j in range(n):
                    s += w[a, j] * x[j]
                wu[a] = s
            cho_solve(low, k, wu, z)
            dr = 0.0
            for j in range(n):
                if free[j]:
                    s = -x[j]
                    for a in range(k):
                        s += z[a] * vec[a, j]
                    dr += x[j] * s / hx[j]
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


@compiled
def _set_bound(lbox, lslack, i, n, e0, j, value):  # pragma: no cover - compiled
    """Simple bound ``j`` of problem ``i``'s ``x = (u, e)``: the box's, or a slack's."""
    if j < n:
        lbox[i, j] = value
    else:
        lslack[e0 + j - n] = value

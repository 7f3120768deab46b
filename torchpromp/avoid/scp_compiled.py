"""The trajectory-mode SCP (:class:`~torchpromp.avoid.scp._Engine`) compiled for the
problems it serves most often: the path itself as the points (no ``points_fn``), no
joint limits, DAQP's subproblems; with or without the Mahalanobis ball, one
covariance for the batch or one per problem (the job's avoidance, bench_avoid's
Fig. 4 batch).

The same algorithm as the engine's torch code, step for step (the same rows,
thresholds, merit, acceptance, convergence and stall tests, the same warm starts);
only where the work runs differs. Per SCP step the torch code is a few hundred small
tensor operations whatever the number of problems, which is most of the time where
few problems remain (the tail of every run, and every multi-start run), and it hands
the rows to the subproblem solver through numpy. Here each step is three calls: the
rows of every open problem in one compiled loop, their subproblems (with the ball
all at once, :func:`~torchpromp.avoid.active_set.solve_arrays`; without it one DAQP
QP each, as the torch code), and one compiled loop that takes the answers,
evaluates the new iterates and decides acceptance and convergence. Answers equal
the torch code's to rounding (the same operations in another order).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from . import active_set
from .compiled import compiled
from .qp import QPStatus
from .result import AvoidStatus
from .scp_compiled_rows import rows as compiled_rows

__all__ = ["eligible", "run"]

#: the compiled SCP where it applies (False: the torch code, for comparisons)
ENABLED = True
#: the most entries of the rows' maps kept per engine (float64: 256 MiB)
_AMAT_MAX = 2**25


def eligible(eng) -> bool:
    """Whether :func:`run` serves this engine's problems (module docstring)."""
    return ENABLED and eng.linear and eng.lo is None and eng.qp is None


class _Data:
    """The engine's data as float64 numpy arrays, made once per engine: the basis
    ``phi (Ta, Nf)`` and its transpose, ``L`` as ``ell (E, n, n)`` (``E = 1``:
    shared), the mean paths dof-major ``q0 (nb, d, Ta)``, ``obs (nb, O, k)``, ``m
    (k,)``, the clearances ``dd (nb, O)``, the rows' maps ``amat (E, Ta, d, n)``
    (``phi_t^T L_j``: a row on ``u`` is ``sum_j c_j amat[e, t, j]``; none where they
    would be too large, then each row is made from ``L``), the objective's weights
    ``wv (E, n)`` and the subproblems' Hessian diagonals ``d2 (E, n)``."""

    def __init__(self, eng) -> None:
        f64 = torch.float64

        def np_(x: Tensor) -> np.ndarray:
            return np.ascontiguousarray(x.detach().to(f64).cpu().numpy())

        self.phi, self.ell = np_(eng.phi), np_(eng.ell)
        self.phi_t, self.q0 = np.ascontiguousarray(self.phi.T), np_(eng.q0c)
        self.obs, self.m = np_(eng.obs), np_(eng.m)
        self.dd = np_(eng.dd[:, 0, :])  # the identity map has one point
        nf, d = eng.nf, eng.d
        e, n = self.ell.shape[0], self.ell.shape[-1]
        if e * self.phi.shape[0] * d * n <= _AMAT_MAX:
            amat = torch.einsum("tf,ejfn->etjn", eng.phi.to(f64), eng.ell.to(f64)
                                .unflatten(1, (d, nf)))
            self.amat = np.ascontiguousarray(amat.cpu().numpy())
        else:  # too large to keep: each row from L itself
            self.amat = np.zeros((0, self.phi.shape[0], d, n))
        self.wv = np_(eng.wv)
        self.d2 = 2 * self.wv**2


def run(eng, pid: Tensor, u0: Tensor, on: Tensor, from_mean: bool,
        common_first: bool, penalty: float, stall_gain: float, stall_steps: int,
        overlap: bool = True) -> dict:
    """:meth:`~torchpromp.avoid.scp._Engine.run` for problems ``pid``, from ``u0
    (R, n)``, obstacles ``on (R, O)``; ``overlap``: the rows between two overlapping
    clearances share one normal (:mod:`~torchpromp.avoid.scp_overlap`). The same
    dictionary of answers, the verdicts not yet mapped (the caller does)."""
    if eng.dd is None:  # the clearances are checked and laid out by the first evaluation
        eng.evaluate(pid[:1], u0[:1], on[:1])
    if getattr(eng, "_cdata", None) is None:
        eng._cdata = _Data(eng)
    dt, dev = u0.dtype, u0.device
    data = eng._cdata
    r, n = u0.shape
    ta, d, n_o = data.phi.shape[0], eng.d, data.dd.shape[1]
    b = -1.0 if eng.b is None else float(eng.b)  # (-1: no ball)
    pidx = pid.cpu().numpy().astype(np.int64)
    on_n = on.cpu().numpy().astype(np.bool_)
    u = np.ascontiguousarray(u0.detach().to(torch.float64).cpu().numpy())
    st = _State(r, n, ta, d, n_o, eng.max_iter, stall_steps)
    # the scalars the loops read: margin, tol, the ball (-1: none), penalty, stall gain
    params = np.array([eng.margin, eng.tol, b, penalty, stall_gain])
    _start(pidx, u, on_n, data.phi_t, data.ell, data.q0, data.obs, data.m, data.dd, data.wv,
           eng.T, from_mean, params, *st.arrays())
    for step_i in range(eng.max_iter):
        open_idx = np.flatnonzero(st.open)
        if not open_idx.size:
            break
        st.it[open_idx] += 1
        g, h, cnt, cell, lam0, dead = compiled_rows(
            open_idx, pidx, st.u, st.q, st.f, st.act, st.lamw, data.obs, data.m, data.dd,
            data.amat, data.phi_t, data.ell, eng.T, eng.margin, common_first and step_i == 0,
            overlap)
        n_open = open_idx.size
        status = np.full(n_open, int(QPStatus.INFEASIBLE), dtype=np.int64)
        u_new, nu_new, lam = np.zeros((n_open, n)), np.zeros(n_open), np.zeros(g.shape[0])
        alive = np.flatnonzero(~dead)
        if alive.size:
            off = np.concatenate([[0], np.cumsum(cnt[alive])])
            live = open_idx[alive]
            diag = np.repeat(data.d2, alive.size, 0) if eng.shared else data.d2[pidx[live]]
            if b > 0:  # with the ball: all at once, on their last active sets
                ans = active_set.solve_arrays(diag, g, h, off, b, lam0, st.nu[live])
                status[alive], u_new[alive], nu_new[alive] = ans.status, ans.u, ans.nu
                lam = ans.lam_rows
            else:  # one QP each: what DAQP alone does as fast, warm-started
                _solve_each(diag, g, h, off, lam0, st.warm[live], alive, status, u_new, lam)
        _advance(open_idx, pidx, status, u_new, nu_new, lam, cnt, cell, on_n, data.phi_t,
                 data.ell, data.q0, data.obs, data.m, data.dd, data.wv, eng.T, params,
                 *st.arrays())
    _retire_all(np.flatnonzero(st.open), pidx, data.dd, eng.T, b, st.u, st.f, st.act, st.top,
                st.it, st.open, st.out_u, st.feasible, st.short, st.iters)

    def t(x, dtype=None):
        return torch.as_tensor(x, device=dev, dtype=dtype)

    return {"u": t(st.out_u, dt), "status": t(st.status, torch.long),
            "feasible": t(st.feasible, torch.bool), "iterations": t(st.iters, torch.long),
            "short": t(st.short, dt), "history": t(st.hist, dt)}


def _solve_each(diag, g, h, off, lam0, warm, alive, status, u_new, lam) -> None:
    """The plain subproblems one at a time by DAQP (as the engine's one-problem path:
    warm-started from the last solve's multipliers where there was one), into
    ``status``, ``u_new`` (at the places ``alive``) and ``lam``."""
    from .daqp_qp import solve_unit_rows

    zero = np.zeros(diag.shape[1])
    o = off.tolist()
    for j, a in enumerate(alive.tolist()):
        e0, e1 = o[j], o[j + 1]
        res = solve_unit_rows(diag[j], zero, g[e0:e1], h[e0:e1],
                              lam0=(None, lam0[e0:e1], None) if warm[j] else None)
        status[a], u_new[a] = res.status, res.u
        lam[e0:e1] = res.lam_rows


class _State:
    """A run's per-problem state (``R`` problems): the iterate ``u (R, n)``, its path
    ``q (R, d, Ta)`` and distances ``f (R, O, Ta)``, the rows held ``act (R, O, Ta)``,
    the last solve's multipliers per row ``lamw (R, O, Ta)`` and the ball's ``nu``
    (``warm``: whether there was a last solve), merit, penalty, largest clearance
    ``top`` and reach ``(R, O)``, accepted steps and their merits, iterations,
    status, whether open; the answers ``out_u``, ``feasible``, ``short``, ``iters``
    and the merit history."""

    def __init__(self, r, n, ta, d, n_o, max_iter, stall_steps) -> None:
        self.u, self.q = np.zeros((r, n)), np.zeros((r, d, ta))
        self.f, self.act = np.zeros((r, n_o, ta)), np.zeros((r, n_o, ta), dtype=np.bool_)
        self.lamw, self.nu = np.zeros((r, n_o, ta)), np.zeros(r)
        self.warm = np.zeros(r, dtype=np.bool_)
        self.merit, self.pen, self.top = np.zeros(r), np.zeros(r), np.zeros(r)
        self.reach = np.zeros((r, n_o))
        self.n_acc, self.it = np.zeros(r, dtype=np.int64), np.zeros(r, dtype=np.int64)
        self.acc_hist = np.full((r, stall_steps + 1), math.inf)
        self.status = np.full(r, int(AvoidStatus.NOT_CONVERGED), dtype=np.int64)
        self.open = np.ones(r, dtype=np.bool_)
        self.out_u, self.feasible = np.zeros((r, n)), np.zeros(r, dtype=np.bool_)
        self.short, self.iters = np.zeros(r), np.zeros(r, dtype=np.int64)
        self.hist = np.full((r, max_iter + 1), math.nan)

    def arrays(self) -> tuple:
        """The arrays in the compiled loops' argument order."""
        return (self.u, self.q, self.f, self.act, self.lamw, self.nu, self.warm, self.merit,
                self.pen, self.top, self.reach, self.n_acc, self.it, self.acc_hist,
                self.status, self.open, self.out_u, self.feasible, self.short, self.iters,
                self.hist)


# AvoidStatus and QPStatus codes, for the compiled code
_SOLVED, _CLEAR = int(AvoidStatus.SOLVED), int(AvoidStatus.CLEAR)
_INFEASIBLE, _FAILED = int(AvoidStatus.INFEASIBLE), int(AvoidStatus.SOLVER_FAILED)
_QP_SOLVED, _QP_INFEASIBLE = int(QPStatus.SOLVED), int(QPStatus.INFEASIBLE)


@compiled
def _evaluate(u_i, p, on_i, phi_t, ell, q0, obs, m, q_i, f_i):  # pragma: no cover - compiled
    """The path ``q_i (d, Ta)`` of ``w = mu + L u_i`` for problem ``p`` (``L u`` first,
    then the basis ``phi_t (Nf, Ta)``), and its metric distances ``f_i (O, Ta)``
    (``inf`` for obstacles switched off). Loops run along ``Ta``, the long axis."""
    n = u_i.shape[0]
    nf, ta = phi_t.shape
    d, n_o, k = q_i.shape[0], f_i.shape[0], obs.shape[2]
    e = p if ell.shape[0] > 1 else 0  # L (E, n, n): shared, or problem p's
    lu = np.zeros(n)
    for a in range(n):
        s = 0.0
        for c in range(n):
            s += ell[e, a, c] * u_i[c]
        lu[a] = s
    for j in range(d):
        for t in range(ta):
            q_i[j, t] = 0.0
        for c in range(nf):
            w = lu[j * nf + c]
            for t in range(ta):
                q_i[j, t] += w * phi_t[c, t]
        for t in range(ta):
            q_i[j, t] += q0[p, j, t]
    for o in range(n_o):
        if not on_i[o]:
            f_i[o, :] = np.inf
            continue
        f_i[o, :] = 0.0
        for c in range(k):
            for t in range(ta):
                dv = q_i[c, t] - obs[p, o, c]
                f_i[o, t] += dv * dv * m[c]
        for t in range(ta):
            f_i[o, t] = math.sqrt(f_i[o, t])


@compiled
def _shortfall(f_i, act_i, dd_p, n_grid):  # pragma: no cover - compiled
    """The L1 violation, the largest shortfall and the largest on the grid of an
    iterate: rows on the grid and enforced check rows against ``D``, the other check
    rows against ``0.99 D``."""
    viol, top, grid = 0.0, -np.inf, -np.inf
    for o in range(f_i.shape[0]):
        for t in range(f_i.shape[1]):
            s = dd_p[o] - f_i[o, t]
            if t >= n_grid and not act_i[o, t]:
                s -= 0.01 * dd_p[o]
            if s > 0.0:
                viol += s
            top = max(top, s)
            if t < n_grid:
                grid = max(grid, s)
    return viol, top, grid


@compiled
def _norm2(x):  # pragma: no cover - compiled
    s = 0.0
    for j in range(x.shape[0]):
        s += x[j] * x[j]
    return s


@compiled
def _in_ball(u_i, b):  # pragma: no cover - compiled
    """``||u_i|| <= b`` (to ``1e-6`` relative); always, without a ball (``b < 0``)."""
    return b < 0.0 or math.sqrt(_norm2(u_i)) <= b * (1 + 1e-6)


@compiled
def _objective(u_i, wv, p):  # pragma: no cover - compiled
    """``||wv u_i||^2`` with problem ``p``'s weights (``wv (E, n)``, ``E = 1``: shared)."""
    e = p if wv.shape[0] > 1 else 0
    s = 0.0
    for j in range(u_i.shape[0]):
        s += (wv[e, j] * u_i[j]) ** 2
    return s


@compiled
def _retire(i, p, dd, n_grid, b, u, f, act, top, it, open_, out_u, feasible, short,
            iters):  # pragma: no cover - compiled
    """Problem ``i``'s answer as it stands: ``u``, whether it keeps its contract
    (shortfall at most ``1e-7`` of its largest clearance, the ball ``b``), the grid's
    shortfall, its iterations; it leaves the open problems."""
    _, worst, grid = _shortfall(f[i], act[i], dd[p], n_grid)
    out_u[i] = u[i]
    feasible[i] = worst <= 1e-7 * top[i] and _in_ball(u[i], b)
    short[i] = grid
    iters[i] = it[i]
    open_[i] = False


@compiled
def _retire_all(idx, pidx, dd, n_grid, b, u, f, act, top, it, open_, out_u, feasible, short,
                iters):  # pragma: no cover - compiled
    for i in idx:
        _retire(i, pidx[i], dd, n_grid, b, u, f, act, top, it, open_, out_u, feasible, short,
                iters)


@compiled
def _start(pidx, u0, on, phi_t, ell, q0, obs, m, dd, wv, n_grid, from_mean, params, u, q, f,
           act, lamw, nu, warm, merit, pen, top, reach, n_acc, it, acc_hist, status, open_, out_u,
           feasible, short, iters, hist):  # pragma: no cover - compiled
    """The run's first iterates: rows within reach of the grid (``D (1 + margin)`` plus
    the largest ``D``) and check rows short of ``0.99 D`` held, the merit's penalty
    (``penalty`` times the objective's scale over the largest ``D``); from the mean, a
    path clear on the grid is CLEAR at once."""
    margin, b, penalty = params[0], params[2], params[3]
    n_o = dd.shape[1]
    for i in range(u0.shape[0]):
        p = pidx[i]
        u[i] = u0[i]
        _evaluate(u[i], p, on[i], phi_t, ell, q0, obs, m, q[i], f[i])
        tp = -np.inf
        for o in range(n_o):
            tp = max(tp, dd[p, o])
        top[i] = tp
        for o in range(n_o):
            reach[i, o] = dd[p, o] * (1 + margin) + tp
        for o in range(n_o):
            for t in range(f.shape[2]):
                act[i, o, t] = f[i, o, t] < (reach[i, o] if t < n_grid else 0.99 * dd[p, o])
        obj = _objective(u[i], wv, p)
        viol, _, grid = _shortfall(f[i], act[i], dd[p], n_grid)
        pen[i] = penalty * max(1.0, obj, b * b if b > 0.0 else 1.0) / tp
        merit[i] = obj + pen[i] * viol
        hist[i, 0] = merit[i]
        acc_hist[i, -1] = merit[i]
        if grid <= 0.0 and from_mean:
            status[i] = _CLEAR
            _retire(i, p, dd, n_grid, b, u, f, act, top, it, open_, out_u, feasible, short,
                    iters)


@compiled
def _advance(open_idx, pidx, qp_status, u_new, nu_new, lam, cnt, cell, on, phi_t, ell, q0, obs,
             m, dd, wv, n_grid, params, u, q, f, act, lamw, nu, warm, merit, pen, top, reach, n_acc,
             it, acc_hist, status, open_, out_u, feasible, short, iters,
             hist):  # pragma: no cover - compiled
    """One SCP step of the open problems from their subproblems' answers (as the
    engine's ``_step``, the identity map's case): an infeasible subproblem ends the
    run INFEASIBLE, a failed one SOLVER_FAILED; a solved one's iterate is evaluated,
    rows it missed join (and then every grid row within reach; it is solved again),
    else it is taken; converged (a small step or merit change) or stalled problems
    finish."""
    tol, b, stall_gain = params[1], params[2], params[4]
    n_o, ta = f.shape[1], f.shape[2]
    n = u.shape[1]
    n_stall = acc_hist.shape[1] - 1
    qn, fn = np.empty((q.shape[1], ta)), np.empty((n_o, ta))
    pos = 0
    for a in range(open_idx.shape[0]):
        i = open_idx[a]
        p = pidx[i]
        rows = cnt[a]
        done = False
        if qp_status[a] == _QP_INFEASIBLE:
            status[i] = _INFEASIBLE
            done = True
        elif qp_status[a] != _QP_SOLVED:
            status[i] = _FAILED
            done = True
        else:
            lamw[i] = 0.0  # the warm start: this solve's multipliers, by row
            for r_ in range(pos, pos + rows):
                lamw[i, cell[r_] % n_o, cell[r_] // n_o] = lam[r_]
            nu[i] = nu_new[a]
            warm[i] = True
            un = u_new[a]
            _evaluate(un, p, on[i], phi_t, ell, q0, obs, m, qn, fn)
            missed = False
            for o in range(n_o):
                for t in range(ta):
                    need = dd[p, o] if t < n_grid else 0.99 * dd[p, o]
                    if fn[o, t] < need and not act[i, o, t]:
                        act[i, o, t] = True
                        missed = True
            if missed:  # every grid row within reach joins
                for o in range(n_o):
                    for t in range(n_grid):
                        if fn[o, t] < reach[i, o]:
                            act[i, o, t] = True
            viol, worst, _ = _shortfall(fn, act[i], dd[p], n_grid)
            obj = _objective(un, wv, p)
            merit_n = obj + pen[i] * viol
            step = 0.0
            for j in range(n):
                step += (un[j] - u[i, j]) ** 2
            step = math.sqrt(step)
            gain = merit[i] - merit_n
            if not missed:  # the identity map keeps the clearance: take the step
                u[i] = un
                q[i] = qn
                f[i] = fn
                merit[i] = merit_n
                n_acc[i] += 1
                if n_acc[i] == 1:  # only the check rows the iterate violates stay
                    for o in range(n_o):
                        for t in range(n_grid, ta):
                            act[i, o, t] = f[i, o, t] < 0.99 * dd[p, o]
                    viol, worst, _ = _shortfall(f[i], act[i], dd[p], n_grid)
                    merit[i] = obj + pen[i] * viol
                for c in range(n_stall):
                    acc_hist[i, c] = acc_hist[i, c + 1]
                acc_hist[i, n_stall] = merit_n
                hist[i, it[i]] = merit_n
                r_n = math.sqrt(_norm2(un))
                small = step <= tol * (1 + r_n) or (
                    it[i] > 1 and abs(gain) <= tol * max(abs(merit_n), 1e-12))
                feas_now = worst <= 1e-7 * top[i] and _in_ball(un, b)
                if small:
                    status[i] = _SOLVED
                    done = True
                elif n_acc[i] >= n_stall and not feas_now and (
                        acc_hist[i, 0] - merit[i] <= stall_gain * max(abs(merit[i]), 1e-12)):
                    done = True
        pos += rows
        if done:
            _retire(i, p, dd, n_grid, b, u, f, act, top, it, open_, out_u, feasible, short,
                    iters)

"""Trajectory mode: whole-trajectory clearance by sequential convex programming in
whitened coordinates ``w = mu + L u`` (tangent half-spaces of the convex metric
distance, an inner approximation; link points through their Jacobian), for a whole
batch of problems at once.

All problems of a batch advance together: one evaluation of the points (and their
Jacobians) for every unfinished problem, one linearisation in torch, then the
subproblems: one at a time by DAQP with each problem's real rows handed over as
numpy arrays and warm-started from its previous step
(:mod:`~torchpromp.avoid.daqp_qp`, the CPU default; those with the Mahalanobis
ball all at once on their last active sets, :mod:`~torchpromp.avoid.active_set`,
DAQP only where a set changes), all at once padded
(:func:`~torchpromp.avoid.qp.solve_qp`), or one at a time by Clarabel
(:mod:`~torchpromp.avoid.clarabel_qp`); then per-problem acceptance, trust regions
and convergence; finished problems leave the active set. Problems whose SCP stalls
are restarted from each obstacle's own solution (multi-start) and the best feasible
answer is kept. The iterates are computed in :mod:`~torchpromp.avoid.scp_iterates`,
the subproblems' rows in :mod:`~torchpromp.avoid.scp_rows`; without a points map and
joint limits (DAQP's subproblems) each run is compiled: :mod:`.scp_compiled`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._linalg import one_thread, symmetrize
from ..promp import ProMP
from . import scp_compiled
from .paper import _mdist
from .qp import QPStatus, solve_qp
from .result import AvoidResult, AvoidStatus
from .scp_iterates import Iterates, _identity_points, _thr_rows
from .scp_overlap import overlap_rows
from .scp_rows import SubproblemRows

#: L1 penalty on clearance shortfall, relative to the objective's scale (the start's
#: objective, b^2, or 1) per clearance D; large enough to be exact in practice.
_PENALTY = 1e3
#: a start is abandoned when its merit improved by less than this (relatively) over
#: the last ``_STALL_STEPS`` accepted steps while it still violates the clearance
_STALL_GAIN, _STALL_STEPS = 1e-3, 5
# A first SCP answer with a component of u (standard deviations of the ProMP along an
# eigen-direction of its covariance) above this is retried from the other starts: on
# the default recipe the sane answers stay below 10, the far loops above 90. Rare since
# the rows between overlapping clearances (scp_overlap), still needed: 1 of 1000
# problems of seeds 11, 12, 21, 31 ends its first start in a far loop, 119x longer.
_WILD_U = 30.0
#: rows between two overlapping clearances share one normal (False: radial, to compare)
_OVERLAP_ROWS = True


def _shared_cov(cov: Tensor, batch, n: int) -> Tensor | None:
    """The one ``(n, n)`` covariance of the batch if all problems share it (one
    un-batched matrix, an expanded view, or equal copies), else None."""
    if math.prod(cov.shape[:-2]) <= 1:
        return cov.reshape(n, n)
    full = cov.expand(*batch, n, n).reshape(-1, n, n)
    if full.stride(0) == 0 or bool((full == full[:1]).all()):
        return full[0]
    return None


_SOLVERS = ("auto", "daqp", "batched", "clarabel")


def _qp_solver(solver: str | None, device: torch.device):
    """The subproblem solver by name: ``solve_qp`` (batched), ``solve_qp_clarabel``, or
    None for DAQP (the engine hands it one problem at a time, its real rows). ``"auto"``:
    DAQP on CPU, the batched interior point on CUDA."""
    if solver is not None and solver not in _SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(map(repr, _SOLVERS))}, "
                         f"got {solver!r}")
    if solver in (None, "auto"):
        solver = "batched" if device.type == "cuda" else "daqp"
    if solver == "batched":
        return solve_qp
    if solver == "clarabel":
        from .clarabel_qp import solve_qp_clarabel  # its persistent solvers, one per shape

        return solve_qp_clarabel
    return None


def _avoid_trajectory(promp, obstacles, clearance, m, b, t, points_fn, q_min, q_max,
                      objective, max_iter, tol, margin, trust_radius, solver) -> AvoidResult:
    n = promp.n_weights
    if not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive int, got {max_iter!r}")
    if not trust_radius > 0:
        raise ValueError(f"trust_radius must be positive, got {trust_radius}")
    if b is not None and b.ndim:
        raise ValueError("mahalanobis must be a scalar in trajectory mode")
    qp = _qp_solver(solver, promp.device)
    with one_thread(), torch.no_grad():
        return _solve_batch(promp, obstacles, clearance, m, b, t, points_fn, q_min, q_max,
                            objective, max_iter, tol, margin, trust_radius, qp, n)


def _solve_batch(promp, obstacles, clearance, m, b, t, points_fn, q_min, q_max, objective,
                 max_iter, tol, margin, trust_radius, qp, n) -> AvoidResult:
    dt, dev = promp.dtype, promp.device
    tt = (torch.linspace(0, 1, 100, dtype=dt, device=dev) * promp.duration
          if t is None else promp._times(t).reshape(-1))
    n_obs, k = obstacles.shape[-2:]
    cl_batch = clearance.shape[:-2] if clearance.ndim > 2 else ()
    batch = torch.broadcast_shapes(promp.batch_shape, obstacles.shape[:-2], cl_batch)
    nb = math.prod(batch)
    mean = promp.mean.detach().expand(*batch, n).reshape(nb, n)
    if nb == 0 or n_obs == 0:  # nothing to solve: the mean, CLEAR
        st = torch.full((nb,), int(AvoidStatus.CLEAR), dtype=torch.long, device=dev)
        zero = mean.new_zeros(nb)
        return AvoidResult(mean.reshape(*batch, n), torch.ones(batch, dtype=torch.bool,
                                                               device=dev),
                           st.reshape(batch), promp, zero.reshape(batch), zero.reshape(batch),
                           torch.full(batch, math.inf, dtype=dt, device=dev),
                           iterations=st.new_zeros(batch), info={"reason": [""] * nb})
    obs = obstacles.detach().expand(*batch, n_obs, k).reshape(nb, n_obs, k)
    lo_b, hi_b = _limits(promp, q_min, q_max, tt.numel())

    # w = mu + L u with L = U sqrt(lam): directions of zero variance (hard via-points)
    # are dropped exactly, so they cannot move. A covariance shared by the batch is
    # factored once.
    cov = promp.cov.detach()
    shared = _shared_cov(cov, batch, n)
    covs = shared[None] if shared is not None else cov.expand(*batch, n, n).reshape(nb, n, n)
    lam, vec = torch.linalg.eigh(symmetrize(covs))
    keep = lam > 1e-10 * lam.amax(-1, keepdim=True).clamp_min(torch.finfo(lam.dtype).tiny)
    sq = torch.where(keep, lam.clamp_min(0).sqrt(), torch.zeros_like(lam))
    ell = vec * sq.unsqueeze(-2)  # (E, n, n), E = 1 when shared
    # ||w - mu||^2 = ||L u||^2 = sum lam u^2; dropped directions get weight 1 (u = 0)
    wv = torch.where(keep, sq, torch.ones_like(sq)) if objective == "euclidean" \
        else torch.ones_like(sq)

    # Between grid points: 3 more times per interval where clearance is checked, and
    # enforced too wherever an iterate falls short by more than 1% of D. Without it a
    # trajectory pinned inside an obstacle (a hard via-point there) could dodge the
    # grid by oscillating between its points.
    frac = torch.tensor([0.25, 0.5, 0.75], dtype=dt, device=dev)
    t_fine = (tt[:-1, None] + (tt[1:] - tt[:-1])[:, None] * frac).reshape(-1)
    t_all = torch.cat([tt, t_fine])
    phi = promp.basis(t_all / promp.duration).detach()  # (Ta, Nf)
    q0 = promp.trajectory(mean, t=t_all).detach()  # (nb, Ta, d)

    eng = _Engine(q0, ell, wv, phi, tt.numel(), promp.n_dof, obs, m, clearance, b, lo_b, hi_b,
                  points_fn, max_iter, tol, margin, trust_radius, qp)
    pid = torch.arange(nb, device=dev)
    on = torch.ones(nb, n_obs, dtype=torch.bool, device=dev)
    first = eng.run(pid, mean.new_zeros(nb, n), on, from_mean=True)
    u, status, feas, iters = first["u"], first["status"], first["feasible"], first["iterations"]
    short, starts = first["short"], torch.ones(nb, dtype=torch.long, device=dev)
    reason = [""] * nb
    proof = eng.proof(promp, tt, mean)  # (nb,) reason codes, 0: none
    for i in proof.nonzero().squeeze(-1).tolist():
        reason[i] = _REASONS[int(proof[i])]
    status = torch.where(proof > 0, int(AvoidStatus.INFEASIBLE), status)
    feas = feas & (proof == 0)

    # a start that ran off along the covariance's near-null directions (a step of tens
    # of standard deviations: the first linearisation's rows pull the path back and
    # forth along itself where the mean runs through an obstacle) has a feasible but
    # absurd answer, a far loop round the obstacles: the other starts run for it as for
    # an unsolved problem, and it is kept only where none of them solves
    wild = feas & (u.abs().amax(-1) > _WILD_U)
    kept = {key: v[wild].clone() for key, v in (("u", u), ("short", short),
                                                   ("status", status))}
    feas = feas & ~wild

    # multi-start where the SCP did not solve (and no proof says there is nothing to find)
    retry = ~feas & (proof == 0) & (status != int(AvoidStatus.CLEAR))
    retry_ids = retry.nonzero().squeeze(-1)
    best_obj = torch.where(feas, (wv.expand(nb, n) * u).square().sum(-1)
                           if wv.shape[0] == 1 else (wv * u).square().sum(-1),
                           torch.full_like(short, math.inf))
    if retry_ids.numel():  # a start whose first step pushes whole stretches aside
        alt = eng.run(retry_ids, mean.new_zeros(retry_ids.numel(), n), on[retry_ids],
                      from_mean=True, common_first=True)
        win = alt["feasible"] & (alt["status"] != int(AvoidStatus.CLEAR))
        pick = retry_ids[win]
        u[pick], short[pick], status[pick] = alt["u"][win], alt["short"][win], \
            alt["status"][win]
        feas[pick] = True
        best_obj[pick] = (eng.wv_of(pick) * u[pick]).square().sum(-1)
        iters[retry_ids] += alt["iterations"]
        starts[retry_ids] += 1
        retry_ids = retry_ids[~win]
    if retry_ids.numel() and n_obs > 1:  # from each obstacle's own solution
        r_pid = retry_ids.repeat_interleave(n_obs)
        one = torch.eye(n_obs, dtype=torch.bool, device=dev).repeat(retry_ids.numel(), 1)
        alone = eng.run(r_pid, mean.new_zeros(r_pid.numel(), n), one, from_mean=True)
        again = eng.run(r_pid, alone["u"], on[r_pid], from_mean=False)
        obj = (eng.wv_of(r_pid) * again["u"]).square().sum(-1)
        obj = torch.where(again["feasible"], obj, torch.full_like(obj, math.inf))
        obj = obj.reshape(-1, n_obs)
        best, arg = obj.min(-1)
        pick = r_pid.reshape(-1, n_obs)[:, 0]
        sel = torch.arange(pick.numel(), device=dev) * n_obs + arg
        win = torch.isfinite(best)
        for key, dst in (("u", u), ("short", short)):
            dst[pick[win]] = again[key][sel[win]]
        status[pick[win]] = again["status"][sel[win]]
        feas[pick[win]] = True
        best_obj[pick[win]] = best[win]
        iters[pick] += (alone["iterations"] + again["iterations"]).reshape(-1, n_obs).sum(-1)
        starts[pick] += n_obs
    # a wild first answer that no other start improved on stays (it is feasible)
    back = wild & ~feas
    idx = back[wild]
    u[back], short[back], status[back] = kept["u"][idx], kept["short"][idx], \
        kept["status"][idx]
    feas = feas | back
    # every start stalled or failed without a proof: locally infeasible
    lost = ~feas & (proof == 0) & (status != int(AvoidStatus.CLEAR)) & \
        (status != int(AvoidStatus.SOLVER_FAILED))
    status = torch.where(lost, int(AvoidStatus.LOCALLY_INFEASIBLE), status)
    for i in lost.nonzero().squeeze(-1).tolist():
        reason[i] = "no start of the SCP reached a point with the clearance"

    weights = mean + eng.l_times(pid, u)
    nan = torch.tensor(float("nan"), dtype=dt, device=dev)
    weights = torch.where(feas[:, None], weights, nan).reshape(*batch, n)
    obj = (weights - promp.mean.detach().expand(*batch, n)).square().sum(-1)
    return AvoidResult(weights, feas.reshape(batch), status.reshape(batch), promp, obj,
                       torch.where(feas, u.norm(dim=-1), nan).reshape(batch),
                       -short.reshape(batch), iterations=iters.reshape(batch),
                       info={"reason": reason, "starts": starts.reshape(batch),
                             "merit_history": first["history"]})


_REASONS = {1: "a fixed point of the trajectory lies inside an obstacle's clearance",
            2: "the Mahalanobis ball's image at some time lies inside an obstacle's "
               "clearance (the ball is disjoint from the clear set)"}


class _Engine(SubproblemRows, Iterates):
    """The batched SCP over problems ``pid`` of one call (see module docstring).

    Data: ``q0 (nb, Ta, d)`` the mean path on the grid (first ``T``) and the check
    times, ``ell (E, n, n)`` (``E = 1``: shared), ``phi (Ta, Nf)``, ``obs (nb, O, k)``.

    The iterates (path, points, distances, shortfall, feasibility) come from
    :class:`~torchpromp.avoid.scp_iterates.Iterates`, the subproblems' rows from
    :class:`~torchpromp.avoid.scp_rows.SubproblemRows`; here the SCP itself."""

    def __init__(self, q0, ell, wv, phi, n_grid, d, obs, m, clearance, b, lo, hi, points_fn,
                 max_iter, tol, margin, trust_radius, qp) -> None:
        self.q0, self.ell, self.wv, self.phi, self.T, self.d = q0, ell, wv, phi, n_grid, d
        self.q0c = q0.transpose(1, 2).contiguous()  # (nb, d, Ta): the layout of path()
        self.obs, self.m, self.b, self.lo, self.hi = obs, m, b, lo, hi
        self.linear = points_fn is None
        self.points_fn = _identity_points if self.linear else points_fn
        self.max_iter, self.tol, self.margin, self.tr = max_iter, tol, margin, trust_radius
        self.qp = qp
        self._ell_np = self._amat_np = None
        self.nf = phi.shape[-1]
        self.n = ell.shape[-1]
        self.dd = None
        self._rows_dd = None  # (R, P, O): the D's of the problems whose rows are built
        self.clearance = clearance
        self.shared = ell.shape[0] == 1
        if lo is not None:  # bound rows on the grid: A (T d, n), shared when L is
            amat = torch.einsum("tf,ejfn->etjn", phi[:n_grid],
                                ell.unflatten(1, (d, self.nf)))
            self.amat = amat.reshape(ell.shape[0], n_grid * d, self.n)

    def run(self, pid: Tensor, u0: Tensor, on: Tensor, from_mean: bool,
            common_first: bool = False) -> dict:
        """SCP for problems ``pid`` from ``u0``, obstacles ``on (R, O)``; with
        ``common_first`` the first linearisation uses one normal per obstacle.

        The unfinished problems' state is kept compact (indexed by their place ``gl``
        in this run): a step where every problem solved and accepted replaces it
        whole, and it shrinks only when problems finish."""
        if scp_compiled.eligible(self):
            return _verdicts(scp_compiled.run(self, pid, u0, on, from_mean, common_first,
                                              _PENALTY, _STALL_GAIN, _STALL_STEPS,
                                              _OVERLAP_ROWS))
        r = u0.shape[0]
        dev, dt = u0.device, u0.dtype
        T, linear = self.T, self.linear
        status = torch.full((r,), int(AvoidStatus.NOT_CONVERGED), dtype=torch.long,
                            device=dev)
        iters = torch.zeros(r, dtype=torch.long, device=dev)
        hist = torch.full((r, self.max_iter + 1), math.nan, dtype=dt, device=dev)
        out = {"u": u0.clone(), "feasible": torch.zeros(r, dtype=torch.bool, device=dev),
               "short": torch.zeros(r, dtype=dt, device=dev)}
        on_all = bool(on.all())
        obs = self.obs.index_select(0, pid)
        u = u0.clone()
        q, pts, jac, f = self.evaluate(pid, u, on, obs=obs, on_all=on_all)
        dd = self.dd[pid][:, None]  # (R, 1, P, O)
        c = self.thresholds(dd, f.shape[1])
        top = dd.flatten(1).amax(-1)  # the largest D (R,)
        reach = dd * (1 + self.margin) + top[:, None, None, None]
        act = torch.cat([f[:, :T] < reach, f[:, T:] < c["need"][:, T:]], 1)
        wv = self.wv_of(pid)
        obj = (wv * u).square().sum(-1)
        sf = self.shortfall(c, f, act)
        grid_clear = sf[:, :T].flatten(1).amax(-1) <= 0
        if self.lo is not None:
            qg = q[:, :T]
            grid_clear &= ((qg >= self.lo) & (qg <= self.hi)).flatten(1).all(-1)
        done = grid_clear & from_mean
        status[done] = int(AvoidStatus.CLEAR)
        scale = torch.maximum(torch.ones_like(obj), obj)
        if self.b is not None:
            scale = torch.maximum(scale, torch.full_like(obj, float(self.b) ** 2))
        pen = _PENALTY * scale / top
        merit = obj + pen * self.violation(sf, q)
        hist[:, 0] = merit
        acc_hist = torch.full((r, _STALL_STEPS + 1), math.inf, dtype=dt, device=dev)
        acc_hist[:, -1] = merit
        # the unfinished problems' state, compact
        s = {"gl": torch.arange(r, device=dev), "pid": pid, "u": u, "q": q, "pts": pts,
             "jac": jac, "f": f, "act": act, "on": on, "obs": obs, "reach": reach,
             "rho": torch.full((r,), self.tr, dtype=dt, device=dev), "pen": pen,
             "merit": merit, "n_acc": torch.zeros(r, dtype=torch.long, device=dev),
             "acc_hist": acc_hist, "it": iters.clone(), "d2": 2 * wv.square(), "top": top,
             "thr": c}
        s = self._retire(s, done, out, iters)
        warm: dict = {}  # DAQP: per problem of this run, its last rows and multipliers
        for step_i in range(self.max_iter):
            n_a = s["gl"].numel()
            if n_a == 0:
                break
            s["it"] += 1
            done = torch.zeros(n_a, dtype=torch.bool, device=dev)
            st, sol_u, sol_lu = self._subproblems(s, common_first and step_i == 0, warm)
            # infeasible subproblem: widen the trust region (bounds out of its reach), or stop
            inf = st == int(QPStatus.INFEASIBLE)
            if bool(inf.any()):
                rho = s["rho"]
                widen = inf & (not linear) & (rho < 1e3 * self.tr)
                rho[widen] *= 4.0
                stop = inf & ~widen
                status[s["gl"][stop]] = int(AvoidStatus.INFEASIBLE)
                done |= stop
            fail = st == int(QPStatus.MAX_ITER)
            if bool(fail.any()):
                status[s["gl"][fail]] = int(AvoidStatus.SOLVER_FAILED)
                done |= fail
            ok = st == int(QPStatus.SOLVED)
            n_ok = int(ok.sum())
            if n_ok:
                sel = None if n_ok == n_a else ok.nonzero().squeeze(-1)
                done = self._step(s, sel, sol_u, sol_lu, on_all, status, hist, done)
            s = self._retire(s, done, out, iters)
        self._retire(s, torch.ones(s["gl"].numel(), dtype=torch.bool, device=dev), out, iters)
        return _verdicts({"u": out["u"], "status": status, "feasible": out["feasible"],
                          "iterations": iters, "short": out["short"], "history": hist})

    def _subproblems(self, s: dict, common: bool, warm: dict):
        """Solve the subproblems of the unfinished problems ``s`` at their iterates:
        ``status (R,)``, ``u (R, n)``, ``L u (R, n)`` (None where not known)."""
        pa, ua = s["pid"], s["u"]
        pts = self.points(s["q"], s["pts"])
        self._rows_dd = self.dd.index_select(0, pa)  # the D's of row_terms' problems
        if self.qp is None:
            return self.solve_daqp(pa, ua, s["jac"], pts, s["obs"], s["f"], s["act"], common,
                                   s["d2"], s["rho"], s["pen"], s["gl"], warm)
        g, h, mask = self.rows(pa, ua, s["jac"], pts, s["obs"], s["f"], s["act"],
                               common=common)
        kw: dict = {}
        if self.lo is not None:
            q0g = self.q0[pa, :self.T].reshape(pa.numel(), -1)
            kw.update(A=self.amat[0] if self.shared else self.amat[pa],
                      lo=self.lo.reshape(-1) - q0g, hi=self.hi.reshape(-1) - q0g)
        if self.b is not None:
            kw["ball"] = float(self.b)
        if not self.linear:
            kw.update(trust_center=ua, trust_radius=s["rho"], penalty=s["pen"])
        sol = self.qp(s["d2"], torch.zeros_like(ua), g, h, mask, **kw)
        return sol.status, sol.u, None

    def row_terms(self, jac, pts, obs, f, act, common: Tensor | None = None):
        """:meth:`SubproblemRows.row_terms`, with one common normal for both rows at a
        point between two overlapping clearances (the identity map, not in the
        sideways start; :mod:`~torchpromp.avoid.scp_overlap` says why and what it
        changed). ``self._rows_dd`` holds the D's of the problems whose rows are
        built."""
        terms = super().row_terms(jac, pts, obs, f, act, common)
        if common is not None or not self.linear or not _OVERLAP_ROWS:
            return terms
        ri, ci, cnt, ti, pi, oi, fr, cj = terms  # identity map: cj is the normal
        fr, cj = overlap_rows(pts, obs, f, self._rows_dd, self.m, ri, ti, pi, oi, fr, cj)
        return ri, ci, cnt, ti, pi, oi, fr, cj

    def _step(self, s: dict, sel: Tensor | None, sol_u: Tensor, sol_lu: Tensor | None,
              on_all: bool, status: Tensor, hist: Tensor, done: Tensor) -> Tensor:
        """One SCP step for the problems ``sel`` of ``s`` (None: all) whose subproblem
        solved (answers ``sol_u``, ``sol_lu`` for all of ``s``): the new iterate's rows,
        merit, acceptance, trust regions and convergence; ``s``, ``status``, ``hist``
        updated in place. Returns ``done (R,)``, the problems of ``s`` that finish."""
        T, linear = self.T, self.linear

        def take(x):
            return x if sel is None or x is None else x.index_select(0, sel)

        un, lu, ps = take(sol_u), take(sol_lu), take(s["pid"])
        qn, pn, jn, fn = self.evaluate(ps, un, take(s["on"]), lu, obs=take(s["obs"]),
                                       on_all=on_all)
        c = s["thr"] if sel is None else _thr_rows(s["thr"], sel)
        # rows the step missed (short of D on the grid, of 0.99 D between); where any
        # was, every grid row within reach joins
        act_s = take(s["act"])
        missed = (fn < c["need"]) & ~act_s
        any_missed = missed.flatten(1).any(-1)
        if bool(any_missed.any()):
            act_s = act_s | missed
            act_s[:, :T] |= any_missed[:, None, None, None] & (fn[:, :T] < take(s["reach"]))
            if sel is None:
                s["act"] = act_s
            else:
                s["act"][sel] = act_s
        sf_n = self.shortfall(c, fn, act_s)
        merit_n = (self.wv_of(ps) * un).square().sum(-1) + take(s["pen"]) * \
            self.violation(sf_n, qn)
        merit_s = take(s["merit"])
        step = (un - take(s["u"])).norm(dim=-1)
        gain = merit_s - merit_n
        if linear:  # every iterate keeps the clearance: take it, unless rows were
            accept = ~any_missed  # missed (then solve again with them)
            rej = None
        else:
            accept = merit_n <= merit_s + 1e-12 * (1 + merit_s.abs())
            rej = ~accept
        n_take = int(accept.sum())
        everyone = sel is None and n_take == accept.numel()
        # accepted: the new iterates replace the old ones
        acc_i = None if everyone else accept.nonzero().squeeze(-1)  # in sel
        acc = None if everyone else (acc_i if sel is None else sel[acc_i])  # in s
        if everyone:
            s.update(u=un, q=qn, pts=pn, jac=jn, f=fn, merit=merit_n)
        elif n_take:
            for key, new in (("u", un), ("q", qn), ("pts", pn), ("jac", jn), ("f", fn),
                             ("merit", merit_n)):
                if new is not None:
                    s[key][acc] = new.index_select(0, acc_i)

        def acc_of(x):
            return x if acc is None else x.index_select(0, acc)

        if n_take:
            rho, n_acc = s["rho"], s["n_acc"]
            if acc is None:
                rho.mul_(2).clamp_(max=1e3 * self.tr)
                n_acc += 1
                nn = n_acc
            else:
                rho[acc] = torch.clamp(2 * rho[acc], max=1e3 * self.tr)
                n_acc[acc] += 1
                nn = n_acc[acc]
            mn = merit_n if acc_i is None else merit_n[acc_i]
            sf_a = sf_n if acc_i is None else sf_n.index_select(0, acc_i)
            # the check rows that the mean violated steady the first step; after it only
            # those the iterate itself violates stay (kept, they held the solution to
            # D at points where 0.99 D is the contract, and were most of the rows)
            fresh_i = (nn == 1).nonzero().squeeze(-1)  # in the accepted
            if fresh_i.numel():
                fresh = fresh_i if acc is None else acc[fresh_i]  # in s
                fs = {key: s[key].index_select(0, fresh)
                      for key in ("act", "f", "pid", "u", "pen", "q")}
                cf = _thr_rows(s["thr"], fresh)
                act_f = fs["act"]
                act_f[:, T:] = fs["f"][:, T:] < cf["need"][:, T:]
                s["act"][fresh] = act_f
                sf_f = self.shortfall(cf, fs["f"], act_f)
                merit = s["merit"]
                if merit is merit_n:  # merit_n is read below as it was
                    merit = s["merit"] = merit.clone()
                merit[fresh] = (self.wv_of(fs["pid"]) * fs["u"]).square().sum(-1) + \
                    fs["pen"] * self.violation(sf_f, fs["q"])
                sf_a = sf_a.clone() if acc_i is None else sf_a
                sf_a[fresh_i] = sf_f
            ah = acc_of(s["acc_hist"])
            ah = torch.cat([ah[:, 1:], mn[:, None]], -1)
            if acc is None:
                s["acc_hist"] = ah
            else:
                s["acc_hist"][acc] = ah
            it_a = acc_of(s["it"])
            hist[acc_of(s["gl"]), it_a] = mn
            un_a = un if acc_i is None else un[acc_i]
            step_a, gain_a = (step, gain) if acc_i is None else (step[acc_i], gain[acc_i])
            small = (step_a <= self.tol * (1 + un_a.norm(dim=-1))) | (
                (it_a > 1) & (gain_a.abs() <= self.tol * mn.abs().clamp_min(1e-12)))
            feas_now = self.feasible(sf_a, acc_of(s["top"]), acc_of(s["q"]), un_a)
            fin = small & (feas_now | linear)
            if bool(fin.any()):
                status[acc_of(s["gl"])[fin]] = int(AvoidStatus.SOLVED)
            # stalled: little merit gain over the last accepted steps, still infeasible
            m_a = acc_of(s["merit"])
            stall = (nn >= _STALL_STEPS) & ~feas_now & ~fin & (
                ah[:, 0] - m_a <= _STALL_GAIN * m_a.abs().clamp_min(1e-12))
            if acc is None:
                done = done | fin | stall
            else:
                done[acc] |= fin | stall
        if rej is not None and bool(rej.any()):  # rejected: shrink the trust region
            rj = rej.nonzero().squeeze(-1) if sel is None else sel[rej]
            rho = s["rho"]
            rho[rj] *= 0.5
            hist[s["gl"][rj], s["it"][rj]] = s["merit"][rj]
            done[rj[rho[rj] < 1e-10]] = True  # no descent left within any trust region
        return done

    def _retire(self, s: dict, done: Tensor, out: dict, iters: Tensor) -> dict:
        """Write the answers of the problems of ``s`` that are ``done (R,)`` into
        ``out`` (``u``, raw ``feasible``, grid shortfall ``short``) and ``iters``; the
        others' state, compact."""
        if not bool(done.any()):
            return s
        d = done.nonzero().squeeze(-1)
        gone = {key: s[key].index_select(0, d) for key in ("gl", "q", "f", "act", "u", "it",
                                                             "top")}
        gl = gone["gl"]
        sf = self.shortfall(_thr_rows(s["thr"], d), gone["f"], gone["act"])
        out["u"][gl] = gone["u"]
        out["feasible"][gl] = self.feasible(sf, gone["top"], gone["q"], gone["u"])
        out["short"][gl] = sf[:, :self.T].flatten(1).amax(-1)
        iters[gl] = gone["it"]
        if d.numel() == done.numel():
            return {"gl": s["gl"][:0]}
        keep = (~done).nonzero().squeeze(-1)
        return {key: _thr_rows(v, keep) if key == "thr" else
                None if v is None else v.index_select(0, keep) for key, v in s.items()}

    def proof(self, promp: ProMP, tt: Tensor, mean: Tensor) -> Tensor:
        """Reason codes ``(nb,)`` where infeasibility is proven: 1, a fixed point
        (zero marginal variance) inside a clearance; 2 (identity map, bound ``b``), at
        some grid time ``t`` even the farthest point of the ball's image,
        ``||q0_t - c||_M + b sigma_max(M^1/2 A_t)``, is inside the clearance."""
        nb = mean.shape[0]
        dev = mean.device
        tg = tt
        phi = promp.basis(tg / promp.duration)  # (T, Nf)
        ell = self.ell.unflatten(1, (self.d, self.nf))  # (E, d, Nf, n)
        a_t = torch.einsum("tf,ejfn->etjn", phi, ell)  # (E, T, d, n)
        q0 = self.q0[:, :self.T]
        pts, _ = self.points_fn(q0.reshape(-1, self.d))
        pts = pts.reshape(nb, self.T, -1, pts.shape[-1])
        f = _mdist(pts.unsqueeze(-2) - self.obs[:, None, None], self.m)  # (nb, T, P, O)
        dd = self.dd[:, None]
        scale = a_t.abs().amax((-1, -2), keepdim=False)  # (E, T)
        tiny = 1e-12 * (1 + a_t.abs().amax())
        fixed = scale <= tiny  # (E, T)
        code = torch.zeros(nb, dtype=torch.long, device=dev)
        inside = (f < dd * (1 - 1e-9))  # (nb, T, P, O)
        fixed_in = (inside & fixed.expand(nb, -1)[..., None, None]).flatten(1).any(-1)
        code[fixed_in] = 1
        if self.linear and self.b is not None:
            ma = a_t * self.m.sqrt()[:, None]  # rows scaled by M^1/2
            gram = symmetrize(ma @ ma.transpose(-1, -2))  # (E, T, d, d)
            gram = torch.nan_to_num(gram)
            smax = torch.linalg.eigvalsh(gram)[..., -1].clamp_min(0).sqrt()  # (E, T)
            far = f + float(self.b) * smax.expand(nb, -1)[..., None, None]
            ball_in = (far < dd * (1 - 1e-9)).flatten(1).any(-1) & (code == 0)
            code[ball_in] = 2
        return code


def _verdicts(out: dict) -> dict:
    """A run's answers (``u``, ``status``, raw ``feasible``, ...) with its verdicts: a
    converged answer that misses its contract is NOT_CONVERGED; feasible are the
    CLEAR and the solved or unconverged that keep it."""
    status, feas = out["status"], out["feasible"]
    status = torch.where((status == int(AvoidStatus.SOLVED)) & ~feas,
                         int(AvoidStatus.NOT_CONVERGED), status)
    clear = status == int(AvoidStatus.CLEAR)
    good = (status == int(AvoidStatus.SOLVED)) | (status == int(AvoidStatus.NOT_CONVERGED))
    return {**out, "status": status, "feasible": (feas & good) | clear}


def _limits(promp: ProMP, q_min, q_max, n_t: int) -> tuple[Tensor | None, Tensor | None]:
    """Position bounds -> ``(T, d)`` tensors (or None when neither is given)."""
    if q_min is None and q_max is None:
        return None, None
    d = promp.n_dof
    out = []
    for name, val, fill in (("q_min", q_min, -math.inf), ("q_max", q_max, math.inf)):
        if val is None:
            x = torch.full((n_t, d), fill, dtype=promp.dtype, device=promp.device)
        else:
            x = torch.as_tensor(val, dtype=promp.dtype, device=promp.device)
            if x.shape not in ((d,), (n_t, d)):
                raise ValueError(f"{name} must have shape ({d},) or ({n_t}, {d}), "
                                 f"got {tuple(x.shape)}")
            if torch.isnan(x).any():
                raise ValueError(f"{name} must not contain NaN")
            x = x.expand(n_t, d)
        out.append(x)
    if bool((out[0] > out[1]).any()):
        raise ValueError("q_min must not exceed q_max")
    # infinite bounds become vacuous finite ones (the rows stay well scaled)
    big = 1e6 * (1 + max(float(x[torch.isfinite(x)].abs().max()) if torch.isfinite(x).any()
                         else 1.0 for x in out))
    return out[0].clamp_min(-big), out[1].clamp_max(big)

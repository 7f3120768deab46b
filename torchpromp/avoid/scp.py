"""Trajectory mode: whole-trajectory clearance by sequential convex programming in
whitened coordinates ``w = mu + L u`` (tangent half-spaces of the convex metric
distance, an inner approximation; link points through their Jacobian).
"""

from __future__ import annotations

import math
import warnings
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from .._linalg import symmetrize
from ..promp import ProMP
from .paper import _mdist
from .result import AvoidResult, AvoidStatus


# ============================================================ trajectory mode
@lru_cache(maxsize=32)
def _subproblem(n: int, m_clear: int, m_lim: int, bounded: bool, trust: bool):
    """The convex SCP subproblem for ``n`` weights coordinates, built once per shape
    and reused (DPP: only parameters change, so cvxpy never recompiles)::

        min  || wv * u ||^2  (+ pen * sum(s))
        s.t. G u >= h        (- s, s >= 0)  (tangent half-spaces of the clearance)
             lo <= A u <= hi                (position bounds, if any)
             ||u|| <= b                     (Mahalanobis bound, if any)
             ||u - u_k|| <= rho             (trust region, for non-linear points)

    With a trust region (non-linear points) the clearance rows are elastic (slack
    ``s`` with an exact L1 penalty), so a short step is always possible.
    """
    import cvxpy as cp

    u = cp.Variable(n)
    par = {"wv": cp.Parameter(n, nonneg=True), "G": cp.Parameter((m_clear, n)),
           "h": cp.Parameter(m_clear)}
    cost = cp.sum_squares(cp.multiply(par["wv"], u))
    if trust:
        slack = cp.Variable(m_clear, nonneg=True)
        par["pen"] = cp.Parameter(nonneg=True)
        cons = [par["G"] @ u + slack >= par["h"]]
        cost = cost + par["pen"] * cp.sum(slack)
    else:
        cons = [par["G"] @ u >= par["h"]]
    if m_lim:
        par["A"] = cp.Parameter((m_lim, n))
        par["lo"] = cp.Parameter(m_lim)
        par["hi"] = cp.Parameter(m_lim)
        cons += [par["A"] @ u >= par["lo"], par["A"] @ u <= par["hi"]]
    if bounded:
        par["b"] = cp.Parameter(nonneg=True)
        cons.append(cp.norm(u, 2) <= par["b"])
    if trust:
        par["uk"] = cp.Parameter(n)
        par["rho"] = cp.Parameter(nonneg=True)
        cons.append(cp.norm(u - par["uk"], 2) <= par["rho"])
    prob = cp.Problem(cp.Minimize(cost), cons)
    assert prob.is_dcp(dpp=True)
    return prob, u, par


def _identity_points(q: Tensor) -> tuple[Tensor, Tensor]:
    """Default ``points_fn``: the trajectory itself, ``P = 1``, ``k = d``."""
    t, d = q.shape
    eye = torch.eye(d, dtype=q.dtype, device=q.device)
    return q.unsqueeze(1), eye.expand(t, 1, d, d)


def _avoid_trajectory(promp, obstacles, clearance, m, b, t, points_fn, q_min, q_max,
                      objective, max_iter, tol, margin, trust_radius, solver) -> AvoidResult:
    import cvxpy as cp

    n = promp.n_weights
    if not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive int, got {max_iter!r}")
    if not trust_radius > 0:
        raise ValueError(f"trust_radius must be positive, got {trust_radius}")
    if b is not None and b.ndim:
        raise ValueError("mahalanobis must be a scalar in trajectory mode")
    tt = (torch.linspace(0, 1, 100, dtype=promp.dtype, device=promp.device) * promp.duration
          if t is None else promp._times(t).reshape(-1))
    n_obs, k = obstacles.shape[-2:]
    batch = torch.broadcast_shapes(promp.batch_shape, obstacles.shape[:-2])
    nb = math.prod(batch)
    # the conic solver sees numbers, not graphs: trajectory mode is not differentiable
    mean = promp.mean.detach().expand(*batch, n).reshape(nb, n)
    cov = promp.cov.detach().expand(*batch, n, n).reshape(nb, n, n)
    obs = obstacles.detach().expand(*batch, n_obs, k).reshape(nb, n_obs, k)
    clearance = clearance.detach()
    lo_b, hi_b = _limits(promp, q_min, q_max, tt.numel())

    # w = mu + L u with L = U sqrt(lam): directions of zero variance (hard via-points)
    # are dropped exactly, so they cannot move.
    lam, vec = torch.linalg.eigh(symmetrize(cov))
    keep = lam > 1e-10 * lam.amax(-1, keepdim=True).clamp_min(torch.finfo(lam.dtype).tiny)
    sq = torch.where(keep, lam.clamp_min(0).sqrt(), torch.zeros_like(lam))
    ell = vec * sq.unsqueeze(-2)  # (nb, n, n)
    phi = promp.basis(tt / promp.duration)  # (T, Nf)
    # positions of each column of L: (nb, d, Nf, n), (T, Nf) -> (nb, T, d, n)
    amat = torch.einsum("bjfr,tf->btjr", ell.unflatten(1, (promp.n_dof, -1)), phi.detach())
    y0 = promp.trajectory(mean, tt).detach()  # (nb, T, d)
    # ||w - mu||^2 = ||L u||^2 = sum lam u^2; dropped directions get weight 1 (u = 0)
    wv = torch.where(keep, sq, torch.ones_like(sq)) if objective == "euclidean" \
        else torch.ones_like(sq)

    # Between grid points: 3 more times per interval where clearance is checked, and
    # enforced too (rows added, problem solved again) where it falls short by more
    # than 1% of D. Without it a trajectory pinned inside an obstacle (a hard
    # via-point there) could dodge the grid by oscillating between its points.
    frac = torch.tensor([0.25, 0.5, 0.75], dtype=promp.dtype, device=promp.device)
    t_fine = (tt[:-1, None] + (tt[1:] - tt[:-1])[:, None] * frac).reshape(-1)
    amat_f = torch.einsum("bjfr,tf->btjr", ell.unflatten(1, (promp.n_dof, -1)),
                          promp.basis(t_fine / promp.duration).detach())
    y0_f = promp.trajectory(mean, t_fine).detach()

    scp = _SCP(points_fn, m, clearance, b, lo_b, hi_b, max_iter, tol, margin, trust_radius,
               solver or cp.CLARABEL)
    u_all = torch.zeros(nb, n, dtype=promp.dtype, device=promp.device)
    status = torch.zeros(nb, dtype=torch.long)
    feasible = torch.zeros(nb, dtype=torch.bool)
    iters = torch.zeros(nb, dtype=torch.long)
    short = torch.zeros(nb, dtype=promp.dtype)
    n_t = tt.numel()
    for i in range(nb):  # one conic solve at a time: cvxpy has no batched solve
        extra = torch.zeros(t_fine.numel(), dtype=torch.bool, device=tt.device)
        total, u = 0, None
        for _ in range(4):
            u, st, ok, it, sh = scp.solve(torch.cat([y0[i], y0_f[i][extra]]),
                                          torch.cat([amat[i], amat_f[i][extra]]), obs[i],
                                          wv[i], n_t, u)
            total += it
            if not ok or t_fine.numel() == 0:
                break
            pts, _ = scp.points_fn(y0_f[i] + amat_f[i] @ u)
            f = _mdist(pts.unsqueeze(-2) - obs[i], m)  # (F, P, O)
            dip = (f < scp.dd * 0.99).flatten(1).any(-1) & ~extra
            if not bool(dip.any()):
                break
            extra |= dip
        else:
            st, ok = AvoidStatus.NOT_CONVERGED, False
        u_all[i], feasible[i], iters[i], short[i], status[i] = u, ok, total, sh, int(st)
    dev = promp.device
    weights = mean + (ell @ u_all.unsqueeze(-1)).squeeze(-1)
    nan = torch.tensor(float("nan"), dtype=promp.dtype, device=dev)
    feasible, status = feasible.to(dev), status.to(dev)
    weights = torch.where(feasible[:, None], weights, nan).reshape(*batch, n)
    obj = (weights - promp.mean.expand(*batch, n)).square().sum(-1)
    return AvoidResult(weights, feasible.reshape(batch), status.reshape(batch), promp, obj,
                       torch.where(feasible, u_all.norm(dim=-1), nan).reshape(batch),
                       -short.to(dev).reshape(batch),
                       iterations=iters.to(dev).reshape(batch))


class _SCP:
    """Sequential convex programming for one problem at a time (see :func:`avoid`).

    Holds what all problems of one call share; the cvxpy problem itself is cached
    across calls by :func:`_subproblem`."""

    def __init__(self, points_fn, m, clearance, b, lo, hi, max_iter, tol, margin,
                 trust_radius, solver) -> None:
        self.linear = points_fn is None
        self.points_fn = _identity_points if self.linear else points_fn
        self.m, self.clearance, self.b, self.lo, self.hi = m, clearance, b, lo, hi
        self.max_iter, self.tol, self.margin = max_iter, tol, margin
        self.trust_radius, self.solver = trust_radius, solver
        self.dd: Tensor | None = None
        self.n_lim = 0
        self.pen = _PENALTY

    def _eval(self, u: Tensor, q0: Tensor, amat: Tensor, obs: Tensor):
        """Points, Jacobians and metric distances at ``w = mu + L u``."""
        q = q0 + amat @ u  # (T, d)
        pts, jac = self.points_fn(q)
        if self.dd is None:
            self._check_points(pts, jac, q, obs)
        diff = pts.unsqueeze(-2) - obs  # (T, P, O, k)
        return q, jac, diff, _mdist(diff, self.m)

    def _check_points(self, pts: Tensor, jac: Tensor, q: Tensor, obs: Tensor) -> None:
        n_t, d = q.shape
        n_obs, k = obs.shape
        if pts.ndim != 3 or pts.shape[0] != n_t or pts.shape[-1] != k:
            raise ValueError(f"points_fn must return p of shape ({n_t}, P, {k}) (k = the "
                             f"obstacles' dimension), got {tuple(pts.shape)}")
        n_pts = pts.shape[1]
        if tuple(jac.shape) != (n_t, n_pts, k, d):
            raise ValueError(f"points_fn must return J of shape ({n_t}, {n_pts}, {k}, {d}), "
                             f"got {tuple(jac.shape)}")
        try:
            self.dd = self.clearance.expand(n_pts, n_obs)
        except RuntimeError:
            raise ValueError(f"clearance must broadcast to (P, O) = ({n_pts}, {n_obs}), got "
                             f"{tuple(self.clearance.shape)}") from None

    def _feasible(self, q: Tensor, f: Tensor, u: Tensor) -> tuple[bool, float]:
        short = float((self.dd - f).amax())
        ok = short <= 1e-7 * float(self.dd.max()) and _within(q[:self.n_lim], self.lo,
                                                                self.hi, 1e-7)
        if self.b is not None:
            ok = ok and float(u.norm()) <= float(self.b) * (1 + 1e-6)
        return ok, short

    def solve(self, q0: Tensor, amat: Tensor, obs: Tensor, wv: Tensor, n_lim: int,
              u0: Tensor | None = None):
        """q0 ``(T, d)`` mean path, amat ``(T, d, n)`` its map from u, obs ``(O, k)``,
        wv ``(n,)`` objective weights; the position bounds apply to the first
        ``n_lim`` times; ``u0`` a warm start (default the mean)
        -> (u, status, feasible, iterations, shortfall)."""
        import cvxpy as cp

        _, d, n = amat.shape
        self.n_lim = n_lim
        u = torch.zeros(n, dtype=q0.dtype, device=q0.device) if u0 is None else u0
        q, jac, diff, f = self._eval(u, q0, amat, obs)
        dd = self.dd
        clear = bool((dd - f).amax() <= 0) and _within(q[:n_lim], self.lo, self.hi)
        if clear and u0 is None:
            return u, AvoidStatus.CLEAR, True, 0, float((dd - f).amax())
        m_lim = 0 if self.lo is None else n_lim * d
        loaded: dict[int, tuple] = {}

        def problem(cap: int):
            """The cached subproblem with ``cap`` clearance rows, loaded with this
            problem's fixed data."""
            if cap not in loaded:
                prob, var, par = _subproblem(n, cap, m_lim, self.b is not None, not self.linear)
                par["wv"].value = wv.cpu().numpy()
                if self.b is not None:
                    par["b"].value = float(self.b)
                if m_lim:
                    par["A"].value = amat[:n_lim].reshape(n_lim * d, n).cpu().numpy()
                    par["lo"].value = (self.lo - q0[:n_lim]).reshape(-1).cpu().numpy()
                    par["hi"].value = (self.hi - q0[:n_lim]).reshape(-1).cpu().numpy()
                loaded[cap] = (prob, var, par)
            return loaded[cap]

        # Clearance rows enter the subproblem only near an obstacle (within twice the
        # largest clearance); a step that violates a row left out brings it in and is
        # solved again, so every accepted iterate is checked against all of them.
        reach = dd * (1 + self.margin) + dd.amax()
        active = f < reach
        rho = self.trust_radius
        # exact-penalty weight in objective units per unit of distance
        scale = max(1.0, float((wv * u).square().sum()),
                    0.0 if self.b is None else float(self.b) ** 2)
        self.pen = _PENALTY * scale / float(dd.max())
        merit = self._merit(float((wv * u).square().sum()), dd - f, q[:n_lim])
        status, it = AvoidStatus.NOT_CONVERGED, 0
        while it < self.max_iter:
            it += 1
            gmat, hvec = self._linearise(u, diff, f, jac, amat)
            rows = active.reshape(-1).nonzero().squeeze(-1)
            cap = min(_row_bucket(rows.numel()), active.numel())
            prob, var, par = problem(cap)
            g_np = np.zeros((cap, n))
            h_np = -np.ones(cap)  # padding rows: 0 >= -1
            g_np[:rows.numel()] = gmat[rows].cpu().numpy()
            h_np[:rows.numel()] = hvec[rows].cpu().numpy()
            par["G"].value = g_np
            par["h"].value = h_np
            if not self.linear:
                par["uk"].value = u.cpu().numpy()
                par["rho"].value = rho
                par["pen"].value = self.pen
            try:
                with warnings.catch_warnings():  # "inaccurate": we check the answer ourselves
                    warnings.simplefilter("ignore", UserWarning)
                    prob.solve(solver=self.solver, warm_start=False)
            except cp.error.SolverError:
                status = AvoidStatus.SOLVER_FAILED
                break
            if prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
                if not self.linear and rho < 1e3 * self.trust_radius:
                    rho *= 4.0  # position bounds out of the trust region's reach
                    continue
                # the convex inner approximation has no point inside the bound
                status = AvoidStatus.INFEASIBLE
                break
            if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or var.value is None:
                status = AvoidStatus.SOLVER_FAILED
                break
            u_new = torch.as_tensor(var.value, dtype=q0.dtype, device=q0.device)
            q_n, jac_n, diff_n, f_n = self._eval(u_new, q0, amat, obs)
            missed = (f_n < dd) & ~active
            if bool(missed.any()):
                active |= missed | (f_n < reach)
                if self.linear:
                    continue  # same linearisation, more rows
            merit_new = self._merit(float((wv * u_new).square().sum()), dd - f_n, q_n[:n_lim])
            step = float((u_new - u).norm())
            gain = merit - merit_new
            # identity map: every iterate keeps the clearance (inner approximation), so
            # every step is taken; otherwise a merit test drives the trust region
            accept = self.linear or merit_new <= merit + 1e-12 * (1 + abs(merit))
            if accept:
                u, q, jac, diff, f, merit = u_new, q_n, jac_n, diff_n, f_n, merit_new
                rho = min(2 * rho, 1e3 * self.trust_radius)
                small = step <= self.tol * (1 + float(u.norm())) or (
                    it > 1 and abs(gain) <= self.tol * max(abs(merit), 1e-12))
                if small and (self.linear or self._feasible(q, f, u)[0]):
                    status = AvoidStatus.SOLVED
                    break
            else:
                rho *= 0.5
                if rho < 1e-10:  # no descent left within any trust region
                    break
        ok, short = self._feasible(q, f, u)
        if status == AvoidStatus.SOLVED and not ok:
            status = AvoidStatus.NOT_CONVERGED
        ok = ok and status in (AvoidStatus.SOLVED, AvoidStatus.NOT_CONVERGED)
        return u, status, ok, it, short

    def _merit(self, obj: float, short: Tensor, q: Tensor) -> float:
        """Exact-penalty merit for the trust-region test: objective plus a large
        multiple of the clearance shortfall and the bound violations."""
        viol = float(short.clamp_min(0).sum())
        if self.lo is not None:
            viol += float((self.lo - q).clamp_min(0).sum() + (q - self.hi).clamp_min(0).sum())
        return obj + self.pen * viol

    def _linearise(self, u, diff, f, jac, amat) -> tuple[Tensor, Tensor]:
        """Tangent half-spaces ``G u >= h`` of ``||p(u) - c||_M >= D (1 + margin)``.

        The metric distance is convex, so ``||p - c||_M >= n^T (p - c)`` with
        ``n = M (p_k - c) / ||p_k - c||_M``: the half-space lies inside the feasible
        set (an inner approximation); ``p`` is linearised through ``J``."""
        m = self.m
        nrm = m * diff / f.clamp_min(1e-12).unsqueeze(-1)  # (T, P, O, k)
        degenerate = f < 1e-12
        if bool(degenerate.any()):  # the path runs through a centre: any normal will do
            e = torch.zeros(m.numel(), dtype=m.dtype, device=m.device)
            e[int(m.argmax())] = 1.0 / m.max().sqrt()
            nrm = torch.where(degenerate.unsqueeze(-1), m * e, nrm)
        # G = n^T J A: (T,P,O,k), (T,P,k,d), (T,d,n) -> (T,P,O,n)
        gmat = torch.einsum("tpok,tpkd,tdn->tpon", nrm, jac, amat)
        hvec = self.dd * (1 + self.margin) - f + gmat @ u
        return gmat.reshape(-1, gmat.shape[-1]), hvec.reshape(-1)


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
    # infinite bounds become vacuous finite ones (solvers dislike inf)
    big = 1e6 * (1 + max(float(x[torch.isfinite(x)].abs().max()) if torch.isfinite(x).any()
                         else 1.0 for x in out))
    return out[0].clamp_min(-big), out[1].clamp_max(big)


def _within(q: Tensor, lo: Tensor | None, hi: Tensor | None, tol: float = 0.0) -> bool:
    if lo is None:
        return True
    return bool(((q >= lo - tol) & (q <= hi + tol)).all())


def _row_bucket(k: int) -> int:
    """Row capacity of the cached subproblem: a power of two ``>= k`` (at least 16),
    so that a handful of shapes serve every call."""
    return max(16, 1 << max(k - 1, 0).bit_length())


#: L1 penalty on clearance shortfall, relative to the objective's scale (the start's
#: objective, b^2, or 1) per clearance D; large enough to be exact in practice.
_PENALTY = 1e3

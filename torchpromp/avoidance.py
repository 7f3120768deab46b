"""Obstacle avoidance for ProMPs (paper Section IV, Eqs. 16-18), and the
whole-trajectory version users need.

Two modes behind one function, :func:`avoid`:

``mode="paper"``
    Exactly Eq. 16: the weight closest to the mean (Euclidean) whose position at
    the time ``t*`` where the mean passes closest to the obstacle lies at metric
    distance ``D`` from it, optionally within Mahalanobis distance ``b`` of the
    marginal there. Only ``z = Phi_t*^T w`` enters the constraints and the
    minimum-norm weight change for a given ``z`` is
    ``w = mu + Phi_t* (z - z0) / ||phi||^2``, so the problem reduces exactly to the
    ``d``-dimensional ``min ||z - z0||^2`` over the ellipsoid (or slab, when the
    metric has zeros) ``(z - y_o)^T M (z - y_o) = D^2`` intersected with the
    Mahalanobis ball. The equality is not convex and has several stationary
    points; for ``d <= 2`` the reduced problem is solved to its global optimum by
    enumerating all candidates (the objective's stationary points on the
    ellipse and the ends of its feasible arcs, roots of quartics; on a slab,
    closed form), vectorised over thousands of problems. For ``d >= 3`` the
    unbounded problem is a secular equation (global), the bounded one a
    bisection on the Lagrange multiplier whose answer is certified globally
    optimal by weak duality; where a duality gap leaves no certificate the
    status says so (``NOT_CONVERGED``, feasible). Several obstacles (Eq. 18) are
    solved by exact block-coordinate descent over the obstacles in the span of
    their ``Phi_ti`` (each block globally; the whole only blockwise optimal).

``mode="trajectory"``
    Clearance as an inequality at every time step of a grid, several obstacles
    with their own radii, the solution kept inside the distribution
    (``w = mu + L u``, ``L L^T = Sigma``, ``||u|| <= b``, which also keeps hard
    via-points where they are), clearance optionally defined on points computed
    from the trajectory (forward kinematics) through the ``points_fn`` hook, and
    optional position bounds. Solved by sequential convex programming: the
    clearance is replaced by the tangent half-space of the (convex) metric
    distance, an inner approximation, and the points map by its Jacobian; the
    convex subproblem is one cached, DPP-parametrised cvxpy problem, solved by
    Clarabel (or any conic solver cvxpy has).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from ._linalg import robust_cholesky, symmetrize
from .conditioning import project_cov
from .promp import ProMP

__all__ = ["AvoidResult", "AvoidStatus", "PointsFn", "avoid"]

#: ``points_fn(q (T, d)) -> (p (T, P, k), J (T, P, k, d))``; see :func:`avoid`.
PointsFn = Callable[[Tensor], tuple[Tensor, Tensor]]


class AvoidStatus(IntEnum):
    """Why a problem ended where it did (``AvoidResult.status`` holds these codes)."""

    #: Solved: the constraints hold at the returned weights (paper mode, one
    #: obstacle: the global optimum; several: a blockwise-optimal point;
    #: trajectory mode: the SCP converged).
    SOLVED = 0
    #: Nothing to avoid: the mean already has the clearance; returned unchanged.
    CLEAR = 1
    #: No point at the clearance lies inside the Mahalanobis bound (trajectory
    #: mode: the convex inner approximation has none, see :func:`avoid`).
    INFEASIBLE = 2
    #: The numerical solver failed (cvxpy status other than optimal/infeasible,
    #: or a root finder that did not bracket).
    SOLVER_FAILED = 3
    #: Not certified: trajectory mode stopped at ``max_iter`` (``feasible`` says
    #: whether the last iterate keeps the clearance); paper mode, the block descent
    #: over several obstacles did not settle, or (``d >= 3``) no duality
    #: certificate of global optimality exists: the weights are feasible.
    NOT_CONVERGED = 4


@dataclass
class AvoidResult:
    """Outcome of :func:`avoid` for a batch of problems ``(*B,)``.

    Attributes
    ----------
    weights:
        ``(*B, n)`` avoiding weights; NaN where ``feasible`` is False, so that an
        infeasible problem cannot be executed by accident.
    feasible:
        ``(*B,)`` bool: the weights satisfy the constraints.
    status:
        ``(*B,)`` long, :class:`AvoidStatus` codes; :meth:`status_names` spells them.
    objective:
        ``(*B,)`` ``||w - mu||^2`` (NaN where infeasible).
    mahalanobis:
        ``(*B,)`` Mahalanobis distance of the solution: paper mode, the largest over
        obstacles of the marginal one at ``t*`` (Eq. 17, square-rooted); trajectory
        mode ``||u||``, the weight-space one (it bounds every marginal one). NaN
        where infeasible.
    clearance:
        ``(*B,)`` the smallest metric distance to an obstacle minus its clearance
        ``D`` at the solution, over the closest times (paper) or the grid
        (trajectory); ``>= 0`` up to round-off when feasible. Where infeasible:
        NaN (paper) or the last SCP iterate's shortfall (trajectory, negative).
    closest_time:
        Paper mode: ``(*B, O)`` times ``t*`` at which each obstacle is handled.
    iterations:
        ``(*B,)`` SCP iterations (trajectory) or block sweeps (paper).
    """

    weights: Tensor
    feasible: Tensor
    status: Tensor
    promp: ProMP
    objective: Tensor
    mahalanobis: Tensor
    clearance: Tensor
    closest_time: Tensor | None = None
    iterations: Tensor | None = None
    info: dict = field(default_factory=dict)

    def trajectory(self, t, observe: str = "position") -> Tensor:
        """Positions of the avoiding weights at ``t (T,)`` -> ``(*B, T, m)``; NaN
        rows for infeasible problems."""
        w = torch.nan_to_num(self.weights)
        y = self.promp.trajectory(w, t, observe)
        bad = ~self.feasible
        return y.masked_fill(bad[..., None, None], float("nan"))

    def status_names(self) -> list[str]:
        """The status of every problem, flattened in batch order, as names."""
        return [AvoidStatus(int(s)).name for s in self.status.reshape(-1).tolist()]


# ======================================================================== API
def avoid(
    promp: ProMP,
    obstacles,
    clearance,
    metric=None,
    mahalanobis: float | Tensor | None = None,
    mode: str = "paper",
    *,
    t=None,
    skip_clear: bool = True,
    points_fn: PointsFn | None = None,
    q_min=None,
    q_max=None,
    objective: str = "euclidean",
    max_iter: int = 30,
    tol: float = 1e-5,
    margin: float = 1e-7,
    trust_radius: float = 1.0,
    solver: str | None = None,
) -> AvoidResult:
    r"""Move a ProMP's mean away from obstacles (paper Eqs. 16-18, and beyond).

    Parameters
    ----------
    promp:
        The ProMP, batch shape ``B``; one problem per batch element.
    obstacles:
        ``(*Bo, O, k)`` obstacle centres; ``Bo`` broadcasts against ``B``. ``k = d``
        unless ``points_fn`` maps the trajectory to another space.
    clearance:
        ``D > 0``: a scalar, ``(O,)`` per obstacle, or (trajectory mode) anything
        broadcasting to ``(P, O)`` (per point and obstacle, e.g. link radius plus
        obstacle radius). Paper mode also accepts ``(*Bo, O)``.
    metric:
        ``v (k,)`` non-negative, not all zero: distances use
        ``M = diag(v) / ||v||`` (paper Section IV); zeros make the clearance a slab.
        Default: all ones.
    mahalanobis:
        ``b > 0`` or None (no bound). Paper: ``D_M <= b^2`` at ``t*`` (Eq. 17).
        Trajectory: ``||u|| <= b`` for ``w = mu + L u``.
    mode:
        ``"paper"`` (Eq. 16/18: equality at the closest time) or ``"trajectory"``
        (inequality at every time step; what users normally want).
    t:
        Paper: the grid ``(T,)`` on which the closest time is searched (then refined
        by golden section); default 257 points. Trajectory: the times ``(T,)`` at
        which clearance and bounds are enforced; default 100 points over
        ``[0, duration]``. Between them clearance is checked at three more times
        per interval and enforced there as well wherever it falls short by more
        than 1% of ``D`` (so a trajectory cannot dodge the grid; smaller dips,
        like a chord's sagitta, are accepted).
    skip_clear:
        Paper mode: obstacles whose metric distance at ``t*`` already is ``>= D``
        get no equality (Eq. 16 would pull the trajectory towards them); a problem
        where all are clear is returned unchanged with status ``CLEAR``. Set False
        to solve Eq. 16 literally.
    points_fn:
        Trajectory mode hook for task-space clearance. Called with joint positions
        ``q (T, d)`` of one trajectory (same dtype/device as the ProMP; ``T`` varies:
        the grid ``t``, the grid plus check times, or the check times between grid
        points alone) it returns the points that must keep clearance,
        ``p (T, P, k)``, and their Jacobians ``J (T, P, k, d) = dp/dq`` (e.g.
        forward kinematics of ``P`` link points and their geometric Jacobians); it
        must be a pure function of ``q``. At every SCP iteration the clearance is
        linearised through ``J``: ``p(q) ~ p_k + J (q - q_k)``; obstacles then live
        in the ``k``-dimensional point space. Default: identity (``P = 1``,
        ``k = d``), for which every SCP iterate keeps the clearance exactly. For a
        non-linear map a trust region ``||u - u_k|| <= trust_radius`` (adapted by
        a merit test) keeps the linearisation honest.
    q_min, q_max:
        Trajectory mode: position bounds ``(d,)`` or ``(T, d)`` (joint limits), linear
        in ``w``; ``-inf``/``inf`` entries are unbounded.
    objective:
        Trajectory mode: ``"euclidean"`` minimises ``||w - mu||^2`` (the paper's
        objective), ``"mahalanobis"`` minimises ``||u||^2`` (the most likely
        trajectory).
    max_iter, tol:
        Trajectory mode: SCP iterations, and convergence when an accepted step is
        ``||u_{k+1} - u_k|| <= tol (1 + ||u_k||)`` or improves the objective (merit)
        by at most ``tol`` relatively.
    margin:
        Trajectory mode: the subproblem asks for ``D (1 + margin)``, so that a
        solver's feasibility tolerance cannot leave the answer just below ``D``.
    solver:
        Trajectory mode: cvxpy solver name (default Clarabel).

    Returns
    -------
    AvoidResult
        Batch shape ``broadcast(B, Bo)``.

    Notes
    -----
    Trajectory mode's ``INFEASIBLE`` means the convex subproblem at the mean (the
    tangent half-spaces there, inside the bound) has no solution. For the identity
    map that subproblem is an inner approximation, so ``INFEASIBLE`` is conclusive
    when the half-space is the only way around (e.g. an obstacle on a fixed point),
    but a solution around the far side of an obstacle may exist that it does not
    see. Trajectory mode solves one problem at a time (cvxpy has no batched solve).
    """
    if not isinstance(promp, ProMP):
        raise TypeError(f"promp must be a ProMP, got {type(promp).__name__}")
    if mode not in ("paper", "trajectory"):
        raise ValueError(f"mode must be 'paper' or 'trajectory', got {mode!r}")
    obstacles = promp._tensor(obstacles, "obstacles")
    if obstacles.ndim < 2:
        raise ValueError(f"obstacles must have shape (*B, O, k), got {tuple(obstacles.shape)}")
    k = obstacles.shape[-1]
    if (mode == "paper" or points_fn is None) and k != promp.n_dof:
        raise ValueError(f"obstacles must have shape (*B, O, {promp.n_dof}) (one position per "
                         f"obstacle in the ProMP's {promp.n_dof}-dim space), got "
                         f"{tuple(obstacles.shape)}")
    clearance = promp._tensor(clearance, "clearance")
    if clearance.numel() == 0 or bool((clearance <= 0).any()):
        raise ValueError(f"clearance must be positive, got {clearance.tolist()}")
    m = _metric(promp, metric, k)
    b = _bound(promp, mahalanobis)
    if points_fn is not None and mode == "paper":
        raise ValueError("points_fn is only supported with mode='trajectory'")
    if (q_min is not None or q_max is not None) and mode == "paper":
        raise ValueError("q_min/q_max are only supported with mode='trajectory'")
    if objective not in ("euclidean", "mahalanobis"):
        raise ValueError(f"objective must be 'euclidean' or 'mahalanobis', got {objective!r}")
    if mode == "paper":
        return _avoid_paper(promp, obstacles, clearance, m, b, t, skip_clear)
    return _avoid_trajectory(promp, obstacles, clearance, m, b, t, points_fn, q_min, q_max,
                             objective, max_iter, tol, margin, trust_radius, solver)


def _metric(promp: ProMP, metric, k: int) -> Tensor:
    """``v (k,)`` -> the diagonal of ``M = diag(v) / ||v||``."""
    if metric is None:
        v = torch.ones(k, dtype=promp.dtype, device=promp.device)
    else:
        v = promp._tensor(metric, "metric")
    if v.shape != (k,):
        raise ValueError(f"metric must have shape ({k},), got {tuple(v.shape)}")
    if bool((v < 0).any()):
        raise ValueError(f"metric must be non-negative, got {v.tolist()}")
    if not bool((v > 0).any()):
        raise ValueError("metric must have at least one positive entry (it is all zeros)")
    return v / v.norm()


def _bound(promp: ProMP, mahalanobis) -> Tensor | None:
    if mahalanobis is None:
        return None
    b = promp._tensor(mahalanobis, "mahalanobis")
    if bool((b <= 0).any()):
        raise ValueError(f"mahalanobis must be positive (or None), got {b.tolist()}")
    return b


# ================================================================= paper mode
def _avoid_paper(promp: ProMP, obstacles: Tensor, clearance: Tensor, m: Tensor,
                 b: Tensor | None, t, skip_clear: bool) -> AvoidResult:
    """Eqs. 16-18 through the exact reduction to the ``d``-dim problem."""
    d, nf = promp.n_dof, promp.n_basis
    n_obs = obstacles.shape[-2]
    batch = torch.broadcast_shapes(promp.batch_shape, obstacles.shape[:-2],
                                   clearance.shape[:-1] if clearance.ndim else ())
    obs = obstacles.expand(*batch, n_obs, d)
    dd = clearance.expand(*batch, n_obs)
    bb = None if b is None else b.expand(batch)
    mean = promp.mean.expand(*batch, promp.n_weights)

    t_star = _closest_time(promp, mean, obs, t)  # (*B, O)
    phi = promp.basis(t_star / promp.duration)  # (*B, O, Nf)
    mean_v = mean.unflatten(-1, (d, nf)).unsqueeze(-3)  # (*B, 1, d, Nf)
    z0 = torch.einsum("...jf,...f->...j", mean_v, phi)  # (*B, O, d)
    # marginal covariance at each t*: rows (*B, O, K=1, R=1, Nf)
    base = promp.cov_base.unsqueeze(-3)
    factor = None if promp.cov_factor is None else promp.cov_factor.unsqueeze(-3)
    _, s_cov = project_cov(base, factor, phi[..., None, None, :], d, None)  # (*B, O, d, d)
    s_cov = s_cov.expand(*batch, n_obs, d, d)
    chol_s = robust_cholesky(s_cov, "the marginal covariance at the closest time")

    a = z0 - obs  # ball centre (the mean) relative to each obstacle
    dist0 = _mdist(a, m)  # (*B, O)
    active = dist0 < dd if skip_clear else torch.ones_like(dist0, dtype=torch.bool)

    # Gram of the obstacles' basis vectors: delta_i = z_i - z0_i = sum_k G_ik alpha_k
    gram = phi @ phi.mT  # (*B, O, O)
    chol_g = robust_cholesky(gram, "the Gram matrix of the obstacles' basis rows")
    eye = torch.eye(n_obs, dtype=gram.dtype, device=gram.device)
    h = torch.cholesky_solve(eye.expand_as(gram), chol_g)  # G^-1, O x O (tiny)

    delta = torch.zeros_like(a)  # (*B, O, d)
    ok = torch.ones((*batch, n_obs), dtype=torch.bool, device=a.device)
    failed = torch.zeros_like(ok)
    uncertified = torch.zeros_like(ok)
    sweeps = 1 if n_obs == 1 else 50
    it_count = torch.zeros(batch, dtype=torch.long, device=a.device)
    for _ in range(sweeps):
        prev = delta.clone()
        for i in range(n_obs):
            # objective in block i: h_ii ||delta_i - c_i||^2 + const
            hii = h[..., i, i].unsqueeze(-1)
            cross = torch.einsum("...k,...kj->...j", h[..., i, :], delta) - hii * delta[..., i, :]
            c = -cross / hii
            x, st = _reduced_single(
                a[..., i, :] + c, a[..., i, :], m, dd[..., i], chol_s[..., i, :, :],
                None if bb is None else bb,
            )
            act = active[..., i]
            new = torch.where(act[..., None], x - a[..., i, :], c)
            delta = delta.clone()
            delta[..., i, :] = torch.nan_to_num(new)
            # NOT_CONVERGED (d >= 3, no duality certificate): feasible, not certified
            ok[..., i] = ~act | (st == AvoidStatus.SOLVED) | (st == AvoidStatus.NOT_CONVERGED)
            uncertified[..., i] = act & (st == AvoidStatus.NOT_CONVERGED)
            failed[..., i] = act & (st == AvoidStatus.SOLVER_FAILED)
        change = (delta - prev).abs().amax((-2, -1))
        it_count = it_count + (change > 0).long()
        if n_obs == 1 or bool((change <= 1e-13 * (1 + delta.abs().amax())).all()):
            break
    converged = (delta - prev).abs().amax((-2, -1)) <= 1e-10 * (1 + delta.abs().amax())
    if n_obs == 1:  # one block: the single solve is the answer
        converged = torch.ones_like(converged)

    alpha = torch.einsum("...ik,...kj->...ij", h, delta)  # (*B, O, d)
    # w - mu = sum_i phi_i (x) alpha_i, DoF-major: (*B, O, d), (*B, O, Nf) -> (*B, d, Nf)
    dw = torch.einsum("...oj,...of->...jf", alpha, phi).flatten(-2)
    weights = mean + dw
    obj = (delta * alpha).sum((-2, -1))
    maha = torch.linalg.solve_triangular(chol_s, delta.unsqueeze(-1), upper=False)
    maha = maha.squeeze(-1).norm(dim=-1)  # (*B, O)
    z = z0 + delta
    clear = (_mdist(z - obs, m) - dd).amin(-1)

    any_active = active.any(-1)
    feasible = ok.all(-1)
    if bb is not None:
        feasible = feasible & ((maha <= bb[..., None] * (1 + 1e-7)) | ~active).all(-1)
    status = torch.full(batch, int(AvoidStatus.SOLVED), dtype=torch.long, device=a.device)
    status = torch.where(failed.any(-1), int(AvoidStatus.SOLVER_FAILED), status)
    status = torch.where(~feasible & ~failed.any(-1), int(AvoidStatus.INFEASIBLE), status)
    status = torch.where(feasible & (~converged | uncertified.any(-1)),
                         int(AvoidStatus.NOT_CONVERGED), status)
    status = torch.where(~any_active, int(AvoidStatus.CLEAR), status)
    feasible = feasible | ~any_active
    nan = torch.tensor(float("nan"), dtype=a.dtype, device=a.device)
    weights = torch.where(feasible[..., None], weights, nan)
    obj = torch.where(feasible, obj, nan)
    maha = torch.where(feasible, maha.amax(-1), nan)
    clear = torch.where(feasible, clear, nan)
    return AvoidResult(weights, feasible, status, promp, obj, maha, clear,
                       closest_time=t_star, iterations=it_count)


def _mdist(x: Tensor, m: Tensor) -> Tensor:
    """Metric distance ``sqrt(x^T diag(m) x)``: ``(*, k)`` -> ``(*)``."""
    return (x.square() * m).sum(-1).clamp_min(0).sqrt()


def _closest_time(promp: ProMP, mean: Tensor, obs: Tensor, t) -> Tensor:
    """Time ``(*B, O)`` where the mean passes closest (Euclidean) to each obstacle:
    the best point of a grid, refined by golden-section search on its two cells."""
    dur = promp.duration
    grid = (torch.linspace(0, 1, 257, dtype=promp.dtype, device=promp.device) * dur
            if t is None else promp._times(t).reshape(-1))
    d, nf = promp.n_dof, promp.n_basis
    mean_v = mean.unflatten(-1, (d, nf)).unsqueeze(-3)  # (*B, 1, d, Nf)
    ygrid = promp.trajectory(mean, grid)  # (*B, T, d)
    dist = (ygrid.unsqueeze(-2) - obs.unsqueeze(-3)).square().sum(-1)  # (*B, T, O)
    idx = dist.argmin(-2)  # (*B, O)
    last = grid.numel() - 1
    lo = grid[(idx - 1).clamp(0, last)]
    hi = grid[(idx + 1).clamp(0, last)]

    def f(tt: Tensor) -> Tensor:
        y = torch.einsum("...jf,...f->...j", mean_v, promp.basis(tt / dur))
        return (y - obs).square().sum(-1)

    g = (math.sqrt(5) - 1) / 2
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = f(x1), f(x2)
    for _ in range(45):  # the bracket shrinks by 0.618 per evaluation
        left = f1 < f2  # the minimum lies in [lo, x2]
        hi = torch.where(left, x2, hi)
        lo = torch.where(left, lo, x1)
        x_new = torch.where(left, hi - g * (hi - lo), lo + g * (hi - lo))
        f_new = f(x_new)
        x1, f1, x2, f2 = (torch.where(left, x_new, x2), torch.where(left, f_new, f2),
                          torch.where(left, x1, x_new), torch.where(left, f1, f_new))
    best = 0.5 * (lo + hi)
    # never worse than the grid point itself
    return torch.where(f(best) <= f(grid[idx]), best, grid[idx])


# ---------------------------------------------------- the reduced d-dim problem
def _reduced_single(p: Tensor, a: Tensor, m: Tensor, dist: Tensor, chol_s: Tensor,
                    b: Tensor | None) -> tuple[Tensor, Tensor]:
    """Global solution of ``min ||x - p||^2`` s.t. ``x^T diag(m) x = D^2`` and
    ``(x - a)^T S^-1 (x - a) <= b^2`` (coordinates relative to the obstacle).

    p, a ``(*N, d)``; m ``(d,)`` (``>= 0``, not all 0); dist ``(*N,)``; chol_s
    ``(*N, d, d)`` (Cholesky of S); b ``(*N,)`` or None.
    Returns x ``(*N, d)`` and status ``(*N,)`` (SOLVED / INFEASIBLE / SOLVER_FAILED).
    """
    d = p.shape[-1]
    pos = m > 0
    if d == 1:
        return _reduced_points(p, a, m, dist, chol_s, b)
    if d == 2 and bool(pos.all()):
        return _reduced_ellipse(p, a, m, dist, chol_s, b)
    if d == 2:
        return _reduced_slab(p, a, m, dist, chol_s, b)
    return _reduced_lagrangian(p, a, m, dist, chol_s, b)


def _maha2(e: Tensor, chol_s: Tensor) -> Tensor:
    """``e^T S^-1 e`` for ``e (*N, C, d)`` and ``chol_s (*N, d, d)`` -> ``(*N, C)``."""
    y = torch.linalg.solve_triangular(chol_s.unsqueeze(-3), e.unsqueeze(-1), upper=False)
    return y.squeeze(-1).square().sum(-1)


def _pick(cand: Tensor, p: Tensor, a: Tensor, chol_s: Tensor, b: Tensor | None,
          extra_ok: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Best feasible candidate: cand ``(*N, C, d)`` -> x ``(*N, d)``, status ``(*N,)``."""
    f = (cand - p.unsqueeze(-2)).square().sum(-1)  # (*N, C)
    ok = torch.isfinite(f)
    if extra_ok is not None:
        ok = ok & extra_ok
    if b is not None:
        g = _maha2(cand - a.unsqueeze(-2), chol_s)
        ok = ok & (g <= (b.square() * (1 + 1e-9)).unsqueeze(-1))
    f = torch.where(ok, f, torch.inf)
    best = f.argmin(-1)
    x = torch.gather(cand, -2, best[..., None, None].expand(*best.shape, 1, cand.shape[-1]))
    feasible = ok.any(-1)
    status = torch.where(feasible, int(AvoidStatus.SOLVED), int(AvoidStatus.INFEASIBLE))
    return x.squeeze(-2), status


def _reduced_points(p, a, m, dist, chol_s, b):
    """d = 1: the surface is the two points ``+-D / sqrt(m)``."""
    r = dist / m[0].sqrt()
    cand = torch.stack([r, -r], -1).unsqueeze(-1)  # (*N, 2, 1)
    return _pick(cand, p, a, chol_s, b)


def _reduced_slab(p, a, m, dist, chol_s, b):
    """d = 2 with one zero metric entry: the surface is two lines ``x_i = +-c``.

    On each line the objective is ``(+-c - p_i)^2 + (x_j - p_j)^2`` and the bound an
    interval of ``x_j`` (a quadratic inequality), so the optimum is ``p_j``
    clamped to that interval: exact."""
    i = int(torch.nonzero(m > 0)[0])
    j = 1 - i
    c = dist / m[i].sqrt()  # (*N,)
    ei = torch.zeros(2, dtype=p.dtype, device=p.device)
    ei[i] = 1.0
    ej = 1.0 - ei
    cands, oks = [], []
    for sign in (1.0, -1.0):
        xi = sign * c
        if b is None:
            xj = p[..., j]
            okl = torch.ones_like(xi, dtype=torch.bool)
        else:
            # e = x - a = (xi - a_i) e_i + s e_j; ||L^-1 e||^2 = |al + s be|^2 <= b^2
            al = torch.linalg.solve_triangular(
                chol_s, ((xi - a[..., i])[..., None] * ei).unsqueeze(-1), upper=False
            ).squeeze(-1)
            be = torch.linalg.solve_triangular(
                chol_s, ej.expand_as(a).unsqueeze(-1), upper=False
            ).squeeze(-1)
            qa = be.square().sum(-1)
            qb = (al * be).sum(-1)
            qc = al.square().sum(-1) - b.square()
            disc = qb.square() - qa * qc
            okl = disc >= 0
            sq = disc.clamp_min(0).sqrt()
            s_lo, s_hi = (-qb - sq) / qa, (-qb + sq) / qa
            s = (p[..., j] - a[..., j]).clamp(min=s_lo, max=s_hi)
            xj = a[..., j] + s
        x = xi[..., None] * ei + xj[..., None] * ej
        cands.append(x)
        oks.append(okl)
    cand = torch.stack(cands, -2)
    # the quadratic interval is exact; _pick re-checks the bound with a tolerance
    return _pick(cand, p, a, chol_s, b, torch.stack(oks, -1))


def _trig_eval(k: Tensor, th: Tensor) -> Tensor:
    """``k0 + k1 cos + k2 sin + k3 cos 2th + k4 sin 2th``: k ``(*N, 5)``, th ``(*N, C)``."""
    k = k.unsqueeze(-2)
    return (k[..., 0] + k[..., 1] * th.cos() + k[..., 2] * th.sin()
            + k[..., 3] * (2 * th).cos() + k[..., 4] * (2 * th).sin())


def _trig_deriv(k: Tensor) -> Tensor:
    """Coefficients of the derivative of a degree-2 trigonometric polynomial."""
    z = torch.zeros_like(k[..., 0])
    return torch.stack([z, k[..., 2], -k[..., 1], 2 * k[..., 4], -2 * k[..., 3]], -1)


def _trig_roots(k: Tensor) -> Tensor:
    """All (up to 4) roots of a degree-2 trigonometric polynomial, ``(*N, 5)`` ->
    angles ``(*N, 4)``: eigenvalues of the companion matrix of ``z^2 p(z)`` in
    ``z = e^{i th}``, then Newton-polished on the real function. Spurious angles
    (complex roots) are returned too; callers treat all as candidates."""
    kc = k.to(torch.complex128 if k.dtype == torch.float64 else torch.complex64)
    c4 = (kc[..., 3] - 1j * kc[..., 4]) / 2
    c3 = (kc[..., 1] - 1j * kc[..., 2]) / 2
    c2 = kc[..., 0]
    c1 = c3.conj()
    c0 = c4.conj()
    scale = k.abs().amax(-1).clamp_min(torch.finfo(k.dtype).tiny)
    tiny = 1e-13 * scale
    # a vanishing leading coefficient (degree drop) only sends two roots to infinity
    c4 = torch.where(c4.abs() < tiny, tiny.to(c4.dtype), c4)
    comp = torch.zeros(*k.shape[:-1], 4, 4, dtype=kc.dtype, device=k.device)
    comp[..., 0, :] = -torch.stack([c3, c2, c1, c0], -1) / c4.unsqueeze(-1)
    comp[..., 1, 0] = 1
    comp[..., 2, 1] = 1
    comp[..., 3, 2] = 1
    th = torch.linalg.eigvals(comp).angle().to(k.dtype)  # (*N, 4)
    dk = _trig_deriv(k)
    for _ in range(4):
        v, dv = _trig_eval(k, th), _trig_eval(dk, th)
        step = torch.where(dv.abs() > 1e-300, v / dv, torch.zeros_like(v))
        nxt = th - step.clamp(-0.5, 0.5)
        better = _trig_eval(k, nxt).abs() <= v.abs()
        th = torch.where(better, nxt, th)
    return th


def _reduced_ellipse(p, a, m, dist, chol_s, b):
    """d = 2, both metric entries positive: the surface is the ellipse
    ``x = (r1 cos th, r2 sin th)``. The objective and the bound are degree-2
    trigonometric polynomials in ``th``; the optimum over the feasible arcs is a
    stationary point of the objective or an arc end (a root of ``g - b^2``), all
    of them roots of quartics: enumerate, keep the feasible, take the best."""
    r = dist.unsqueeze(-1) / m.sqrt()  # (*N, 2)
    r1, r2 = r[..., 0], r[..., 1]
    p1, p2 = p[..., 0], p[..., 1]
    zero = torch.zeros_like(r1)
    kf = torch.stack([(r1.square() + r2.square()) / 2 + p.square().sum(-1),
                      -2 * p1 * r1, -2 * p2 * r2, (r1.square() - r2.square()) / 2, zero], -1)
    ths = [_trig_roots(_trig_deriv(kf))]
    if b is not None:
        # g(th) = ||B c(th) - beta||^2, B = L^-1 diag(r), beta = L^-1 a
        bm = torch.linalg.solve_triangular(chol_s, torch.diag_embed(r), upper=False)
        beta = torch.linalg.solve_triangular(chol_s, a.unsqueeze(-1), upper=False).squeeze(-1)
        gm = bm.mT @ bm
        q = (bm.mT @ beta.unsqueeze(-1)).squeeze(-1)
        kg = torch.stack([(gm[..., 0, 0] + gm[..., 1, 1]) / 2 + beta.square().sum(-1)
                          - b.square(), -2 * q[..., 0], -2 * q[..., 1],
                          (gm[..., 0, 0] - gm[..., 1, 1]) / 2, gm[..., 0, 1]], -1)
        ths.append(_trig_roots(kg))
    fixed = torch.arange(4, dtype=p.dtype, device=p.device) * (math.pi / 2)
    ths.append(fixed.expand(*p.shape[:-1], 4))
    th = torch.cat(ths, -1)  # (*N, C)
    cand = torch.stack([r1.unsqueeze(-1) * th.cos(), r2.unsqueeze(-1) * th.sin()], -1)
    return _pick(cand, p, a, chol_s, b)


# ------------------------------------------------------------ d >= 3 (secular)
def _secular(c: Tensor, lam: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """Global ``min ||y - c||^2`` s.t. ``sum_i lam_i y_i^2 = D^2`` (``lam >= 0``).

    The stationary points are ``y_i = c_i / (1 + nu lam_i)``; the global minimum
    is the root of the secular equation with ``1 + nu max(lam) > 0`` (unique there,
    the function is decreasing), found by bisection on ``s = 1 + nu max(lam)``;
    the "hard case" (``c`` orthogonal to the top eigenspace) is handled
    explicitly. c, lam ``(*N, k)``, dist ``(*N,)`` -> y ``(*N, k)``, ok ``(*N,)``.
    """
    lmax = lam.amax(-1, keepdim=True)
    rr = lam / lmax  # in [0, 1]
    top = rr >= 1 - 1e-12
    d2 = dist.square()

    def g(s: Tensor) -> Tensor:
        den = (1 - rr) + s.unsqueeze(-1) * rr
        return (lam * c.square() / den.square()).sum(-1) - d2

    hi = torch.ones_like(dist)
    for _ in range(200):
        need = g(hi) > 0
        if not bool(need.any()):
            break
        hi = torch.where(need, 2 * hi, hi)
    lo = torch.zeros_like(dist)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        pos = g(mid) > 0
        lo = torch.where(pos, mid, lo)
        hi = torch.where(pos, hi, mid)
    s = hi
    y = c / ((1 - rr) + s.unsqueeze(-1) * rr)
    # hard case: the top part of c vanishes and g(0+) <= 0
    ctop = (c.square() * top).sum(-1)
    rest = torch.where(top, torch.zeros_like(c), c / (1 - rr).clamp_min(1e-300))
    g0 = (lam * rest.square()).sum(-1) - d2
    scale = d2 / lmax.squeeze(-1)
    hard = (ctop <= 1e-24 * scale) & (g0 <= 0)
    first = top & (torch.cumsum(top.long(), -1) == 1)
    direction = torch.where(ctop.unsqueeze(-1) > 0, c * top, first.to(c.dtype))
    direction = direction / direction.norm(dim=-1, keepdim=True)
    yh = rest + direction * (-g0 / lmax.squeeze(-1)).clamp_min(0).sqrt().unsqueeze(-1)
    y = torch.where(hard.unsqueeze(-1), yh, y)
    ok = torch.isfinite(y).all(-1) & (g(hi) <= 0)
    return y, ok | hard


def _closest_on_quadric(c: Tensor, q: Tensor, nmat: Tensor, dist: Tensor
                        ) -> tuple[Tensor, Tensor]:
    """Global ``min (x - c)^T Q (x - c)`` s.t. ``x^T N x = D^2``; Q SPD, N PSD
    ``(*N, k, k)``: whiten Q, diagonalise the metric, solve the secular equation."""
    rq = robust_cholesky(q, "Q")
    kmat = torch.linalg.solve_triangular(rq, symmetrize(nmat), upper=False)
    cmat = torch.linalg.solve_triangular(rq, kmat.mT, upper=False)  # R^-1 N R^-T
    lam, u = torch.linalg.eigh(symmetrize(cmat))
    lam = lam.clamp_min(0)
    cw = (u.mT @ (rq.mT @ c.unsqueeze(-1))).squeeze(-1)
    y, ok = _secular(cw, lam, dist)
    x = torch.linalg.solve_triangular(rq.mT, (u @ y.unsqueeze(-1)), upper=True).squeeze(-1)
    return x, ok


def _reduced_lagrangian(p, a, m, dist, chol_s, b):
    """d >= 3. Unbounded: the closest point on the ellipsoid (secular equation).
    Bounded: in ``xi = L^-1 x`` the Lagrangian ``||x - p||^2 + mu ||L^-1 (x - a)||^2``
    is a quadratic whose minimum over the surface is again a secular problem; the
    Mahalanobis value decreases with ``mu``, and bisection finds the ``mu`` where it
    equals ``b^2``. Reaching it certifies the global optimum (weak duality); where
    the minimiser jumps across ``b^2`` (a duality gap) the feasible side is returned
    with status ``NOT_CONVERGED``."""
    mm = torch.diag_embed(m).expand(*p.shape[:-1], m.numel(), m.numel())
    eye = torch.eye(p.shape[-1], dtype=p.dtype, device=p.device)
    x0, ok0 = _closest_on_quadric(p, eye.expand_as(mm), mm, dist)
    fail = torch.where(ok0, int(AvoidStatus.SOLVED), int(AvoidStatus.SOLVER_FAILED))
    if b is None:
        return x0, fail
    ll = chol_s
    nmat = ll.mT @ mm @ ll  # metric in xi coordinates
    alpha = torch.linalg.solve_triangular(ll, a.unsqueeze(-1), upper=False).squeeze(-1)
    ltp = (ll.mT @ p.unsqueeze(-1)).squeeze(-1)
    gram = ll.mT @ ll
    b2 = b.square()

    def solve(mu: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        qm = gram + mu[..., None, None] * eye
        ctr = torch.linalg.solve(qm, (ltp + mu.unsqueeze(-1) * alpha).unsqueeze(-1)).squeeze(-1)
        xi, okk = _closest_on_quadric(ctr, qm, nmat, dist)
        return (ll @ xi.unsqueeze(-1)).squeeze(-1), (xi - alpha).square().sum(-1), okk

    # feasibility: the smallest Mahalanobis value on the surface (mu -> infinity)
    xi_min, okm = _closest_on_quadric(alpha, eye.expand_as(mm), nmat, dist)
    gmin = (xi_min - alpha).square().sum(-1)
    feasible = gmin <= b2 * (1 + 1e-9)
    g0 = _maha2((x0 - a).unsqueeze(-2), ll).squeeze(-1)
    inside = g0 <= b2
    mu_lo = torch.zeros_like(b2)
    mu_hi = torch.ones_like(b2)
    for _ in range(80):
        _, gh, _ = solve(mu_hi)
        need = (gh > b2) & feasible & ~inside
        if not bool(need.any()):
            break
        mu_hi = torch.where(need, 4 * mu_hi, mu_hi)
    for _ in range(60):
        mid = 0.5 * (mu_lo + mu_hi)
        _, gm, _ = solve(mid)
        over = gm > b2
        mu_lo = torch.where(over, mid, mu_lo)
        mu_hi = torch.where(over, mu_hi, mid)
    xb, gb, okb = solve(mu_hi)
    certified = (gb - b2).abs() <= 1e-6 * b2
    x = torch.where(inside.unsqueeze(-1), x0, xb)
    # a duality gap leaves the feasible side; fall back to the Mahalanobis-closest point
    x = torch.where((~inside & ~(gb <= b2 * (1 + 1e-9))).unsqueeze(-1),
                    (ll @ xi_min.unsqueeze(-1)).squeeze(-1), x)
    status = torch.full_like(mu_lo, int(AvoidStatus.SOLVED), dtype=torch.long)
    status = torch.where(~inside & ~certified, int(AvoidStatus.NOT_CONVERGED), status)
    status = torch.where(~feasible, int(AvoidStatus.INFEASIBLE), status)
    status = torch.where(~(ok0 & okm & okb), int(AvoidStatus.SOLVER_FAILED), status)
    return x, status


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




"""The entry point of obstacle avoidance for ProMPs (paper Section IV, Eqs. 16-18), and the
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
    distance, an inner approximation, and the points map by its Jacobian. All
    problems of a batch advance together (batched linearisation in torch); their
    convex subproblems are solved one at a time by DAQP (``solver="daqp"``, the CPU
    default), in one batched interior-point solve (``solver="batched"``, the CUDA
    default), or one at a time by Clarabel (``solver="clarabel"``, the reference);
    stalled problems are restarted from each obstacle's own solution.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..promp import ProMP
from .paper import _avoid_paper
from .result import AvoidResult, PointsFn
from .scp import _avoid_trajectory

__all__ = ["PointsFn", "avoid"]

#: ``points_fn(q (T, d)) -> (p (T, P, k), J (T, P, k, d))``; see :func:`avoid`.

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
    metric_norm: str = "euclidean",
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
        ``v (k,)`` non-negative, not all zero: distances are
        ``sqrt((x - c)^T M (x - c))`` with ``M = diag(v)`` (``metric_norm="euclidean"``,
        the default: all ones is the Euclidean distance, in the units of ``clearance``)
        or the paper's ``M = diag(v) / ||v||`` (``metric_norm="paper"``, Section IV;
        then a clearance of 0.1 with ``v = (1, 1)`` is 0.119 Euclidean). Zeros make the
        clearance a slab. Default: all ones.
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
        Trajectory mode, how the SCP's subproblems are solved (the SCP itself is
        batched either way): ``"daqp"``: DAQP (a dual active-set method in C) on one
        subproblem at a time with its real rows, float64 on the CPU
        (:mod:`torchpromp.avoid.daqp_qp`; the Mahalanobis bound by a search on its
        multiplier, in a compiled loop over all problems on their last active sets,
        :mod:`torchpromp.avoid.active_set`, DAQP where a set changes; with
        ``points_fn`` the trust region as the box ``|u - u_k|_inf <= rho``);
        ``"batched"``: all unfinished problems'
        subproblems in one call of :func:`torchpromp.avoid.qp.solve_qp` (CPU or
        CUDA); ``"clarabel"``: Clarabel on one subproblem at a time
        (:mod:`torchpromp.avoid.clarabel_qp`, the reference); ``"auto"`` (default):
        DAQP on CPU, batched on CUDA. Code whose output must not depend on where it
        runs names one.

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
    see. Statuses: ``SOLVED``; ``CLEAR``; ``INFEASIBLE`` with ``info["reason"]``
    where proven; ``LOCALLY_INFEASIBLE`` where every start stalled;
    ``NOT_CONVERGED`` (feasible, not certified) at ``max_iter``. ``clearance`` may
    also be ``(*B, P, O)``, per problem.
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
    m = _metric(promp, metric, k, metric_norm)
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


def _metric(promp: ProMP, metric, k: int, metric_norm: str = "euclidean") -> Tensor:
    """``v (k,)`` -> the diagonal of ``M``: ``diag(v)`` or the paper's ``diag(v) / ||v||``."""
    if metric_norm not in ("euclidean", "paper"):
        raise ValueError(f"metric_norm must be 'euclidean' or 'paper', got {metric_norm!r}")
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
    return v / v.norm() if metric_norm == "paper" else v


def _bound(promp: ProMP, mahalanobis) -> Tensor | None:
    if mahalanobis is None:
        return None
    b = promp._tensor(mahalanobis, "mahalanobis")
    if bool((b <= 0).any()):
        raise ValueError(f"mahalanobis must be positive (or None), got {b.tolist()}")
    return b

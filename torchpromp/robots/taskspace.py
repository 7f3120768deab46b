"""Task-space views of a joint-space ProMP through forward kinematics.

A joint-space ProMP ``w ~ N(mu, Sigma)`` induces, at each time, a Gaussian over
joint positions ``q_t ~ N(Phi_t^T mu, Phi_t^T Sigma Phi_t)`` (paper Eq. 3) and
through forward kinematics ``x = f(q)`` a (non-Gaussian) distribution over
Cartesian positions. This module gives

* :func:`task_marginals`: its per-time mean and covariance, linearised
  (``f(q_bar)``, ``J Sigma_q J^T``) or estimated by sampling;
* :func:`condition_task`: conditioning of the joint-space ProMP on Cartesian
  via-points, Eqs. 4-6 with the observation ``x = f(Phi_t^T w)`` linearised at the
  current posterior mean and iterated to convergence (an iterated extended
  Kalman update, i.e. Gauss-Newton on the posterior mode, as in probabilistic
  inverse kinematics);
* :func:`avoid_task`: Cartesian obstacle avoidance (Section IV, in task space)
  through the trajectory mode of :func:`torchpromp.avoid.avoid`, with the
  forward kinematics of the flange and of points along the links linearised at
  every SCP iteration, and the joint limits as position bounds.

Kinematics come from :class:`torchpromp.robots.kinematics.Kinematics`; points default
to the flange.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from .._linalg import robust_cholesky
from ..avoid import AvoidResult, AvoidStatus, avoid
from ..conditioning import (
    apply_observation,
    cat_factors,
    observation_rows,
    project_cov,
)
from ..promp import ProMP
from .kinematics import Kinematics, LinkPoints

__all__ = ["TaskConditioning", "avoid_task", "condition_task", "task_marginals", "task_mean"]

_N_BACKTRACK = 8  # step fractions 1, 1/2, ..., 1/128 tried per Gauss-Newton iteration


def _check_inputs(promp: ProMP, kin: Kinematics) -> None:
    if not isinstance(promp, ProMP):
        raise TypeError(f"promp must be a ProMP, got {type(promp).__name__}")
    if not isinstance(kin, Kinematics):
        raise TypeError(f"kin must be a torchpromp.Kinematics, got {type(kin).__name__}")
    if promp.n_dof != kin.n_joints:
        raise ValueError(f"the ProMP has {promp.n_dof} DoF but the arm has {kin.n_joints} "
                         f"joints {kin.joint_names}")


def _points(kin: Kinematics, points: LinkPoints | None) -> tuple[LinkPoints, bool]:
    """The points to map (the flange when None) and whether to drop the P axis."""
    if points is None:
        return LinkPoints.origins(kin.end_frame), True
    if not isinstance(points, LinkPoints):
        raise TypeError(f"points must be LinkPoints or None, got {type(points).__name__}")
    return points, False


def task_mean(promp: ProMP, kin: Kinematics, t, points: LinkPoints | None = None) -> Tensor:
    """Cartesian path of the mean joint trajectory, ``f(Phi_t^T mu)``.

    t ``(T,)`` -> ``(*B, T, 3)`` for the flange, or ``(*B, T, P, 3)`` for ``points``.
    (This is the image of the mean, the linearised mean of the task-space
    distribution; :func:`task_marginals` with ``method="sample"`` gives the true one.)
    """
    _check_inputs(promp, kin)
    pts, squeeze = _points(kin, points)
    x = kin.points(promp.mean_trajectory(t), pts)
    return x.squeeze(-2) if squeeze else x


def task_marginals(
    promp: ProMP,
    kin: Kinematics,
    t,
    points: LinkPoints | None = None,
    method: str = "linear",
    n_samples: int = 1000,
    generator: torch.Generator | None = None,
    noise: bool = True,
) -> tuple[Tensor, Tensor]:
    """Per-time Cartesian mean and covariance of a joint-space ProMP.

    ``method="linear"``: first-order propagation of the joint marginal
    ``N(q_bar_t, Sigma_q,t)`` (paper Eq. 3) through ``f``: mean ``f(q_bar_t)`` and
    covariance ``J(q_bar_t) Sigma_q,t J(q_bar_t)^T``.
    ``method="sample"``: sample mean and covariance of ``f(q)`` over ``n_samples``
    joint trajectories (Monte Carlo; exact as ``n_samples`` grows).

    t ``(T,)`` -> mean ``(*B, T, 3)``, cov ``(*B, T, 3, 3)`` for the flange, or
    ``(*B, T, P, 3)`` and ``(*B, T, P, 3, 3)`` for ``points``. ``noise`` includes the
    ProMP's observation noise in the joint marginals (and samples).
    """
    _check_inputs(promp, kin)
    pts, squeeze = _points(kin, points)
    if method == "linear":
        q_mean, q_cov = promp.marginals(t, noise=noise)  # (*B, T, 7), (*B, T, 7, 7)
        x, jac = kin.point_jacobians(q_mean, pts)  # (*B, T, P, 3), (*B, T, P, 3, 7)
        cov = jac @ q_cov.unsqueeze(-3) @ jac.mT
        cov = 0.5 * (cov + cov.mT)
    elif method == "sample":
        if not isinstance(n_samples, int) or n_samples < 2:
            raise ValueError(f"n_samples must be an int >= 2, got {n_samples!r}")
        with torch.no_grad():
            q = (promp.rsample((n_samples,), t=t, generator=generator) if noise
                 else promp.trajectory(promp.rsample_weights((n_samples,), generator), t=t))
        xs = kin.points(q, pts)  # (S, *B, T, P, 3)
        x = xs.mean(0)
        c = xs - x
        cov = torch.einsum("s...a,s...b->...ab", c, c) / (n_samples - 1)
    else:
        raise ValueError(f"method must be 'linear' or 'sample', got {method!r}")
    if squeeze:
        return x.squeeze(-2), cov.squeeze(-3)
    return x, cov


@dataclass
class TaskConditioning:
    """Result of :func:`condition_task`.

    promp: the conditioned joint-space ProMP, batch ``broadcast(B, Q)``.
    error: ``(*BQ, K)`` distance ``||f(Phi_t^T mu') - x||`` of the posterior mean's
        point from each target (over the conditioned components).
    converged: ``(*BQ,)`` whether the linearisation point stopped moving (joint step
        below ``tol``) within ``max_iter`` iterations.
    iterations: the number of linearisations done.
    """

    promp: ProMP
    error: Tensor
    converged: Tensor
    iterations: int


def condition_task(
    promp: ProMP,
    kin: Kinematics,
    t,
    x,
    cov=None,
    point: LinkPoints | None = None,
    dims: Sequence[int] | None = None,
    max_iter: int = 100,
    tol: float = 1e-6,
) -> TaskConditioning:
    """Condition a joint-space ProMP on Cartesian via-points (Eqs. 4-6, linearised).

    The observation of via-point ``k`` is ``x_k = f(Phi_tk^T w)`` (components
    ``dims`` of the position of ``point``) plus ``N(0, cov_k)``. Linearising ``f``
    at the current joint estimate ``q_k = Phi_tk^T mu_i`` gives a linear Gaussian
    observation with ``H_k = J_k Phi_tk^T``; the *prior* is conditioned on it with
    Eqs. 4-6, and the linearisation point moves to the new posterior mean, until
    it stops moving (iterated EKF = Gauss-Newton on the posterior mode). The
    returned covariance is the prior's minus the rank-``K c`` downdate of the last
    linearisation.

    Parameters
    ----------
    t: via-point times ``(*Q, K)`` (0-dim or ``(K,)`` for one query).
    x: targets ``(*Q, K, c)`` in the base frame, ``c = len(dims)`` (3 by default).
    cov: target covariances ``(*Q, K, c, c)``, or None for hard constraints.
    point: a single :class:`LinkPoints` point (default: the flange origin).
    dims: Cartesian components constrained, e.g. ``(0, 1)`` for X and Y only.
    max_iter, tol: iteration limit and the joint-space step (radians) that stops it.
        Far hard targets converge quickly onto the target and then linearly along
        the arm's null space (Gauss-Newton ignores the constraint's curvature);
        ``error`` tells how close the target is reached either way.
    """
    _check_inputs(promp, kin)
    pts, _ = _points(kin, point)
    if len(pts) != 1:
        raise ValueError(f"point must hold exactly one point, got {len(pts)}")
    dims_t = torch.arange(3) if dims is None else torch.as_tensor(list(dims), dtype=torch.long)
    if dims_t.ndim != 1 or dims_t.numel() == 0 or dims_t.unique().numel() != dims_t.numel() \
            or (dims_t < 0).any() or (dims_t > 2).any():
        raise ValueError(f"dims must be distinct Cartesian components in 0..2, got {dims!r}")
    dims_t = dims_t.to(promp.device)
    c = dims_t.numel()
    if not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive int, got {max_iter!r}")

    t = promp._times(t)
    if t.ndim == 0:
        t = t.reshape(1)
    x = promp._tensor(x, "x")
    if x.ndim == 1 and t.shape == (1,):
        x = x.unsqueeze(0)
    if x.ndim < 2 or x.shape[-1] != c:
        raise ValueError(f"x must have shape (*Q, K, {c}), got {tuple(x.shape)}")
    try:
        qk = torch.broadcast_shapes(t.shape, x.shape[:-1])
    except RuntimeError:
        raise ValueError(f"t {tuple(t.shape)} and x {tuple(x.shape)} do not broadcast as "
                         "(*Q, K) and (*Q, K, c)") from None
    t = t.expand(qk)
    k = qk[-1]
    obs_cov = promp._via_point_cov(cov, qk, c)

    d = promp.n_dof
    rows = observation_rows(promp.basis, t, promp.duration, "position")  # (*Q, K, 1, Nf)
    # Sigma Phi (*, n, K d) and Phi^T Sigma Phi (*, K d, K d): fixed across iterations
    u_q, huh_q = project_cov(promp.cov_base, promp.cov_factor, rows, d, None)
    huh_q = huh_q.unflatten(-1, (k, d)).unflatten(-3, (k, d))  # (*, K, d, K, d)
    mu0 = promp.mean
    q0 = apply_observation(mu0, rows, d).unflatten(-1, (k, d))  # (*, K, d)

    def linearise(q_lin: Tensor) -> tuple[Tensor, Tensor]:
        f, jac = kin.point_jacobians(q_lin, pts)  # (*, K, 1, 3), (*, K, 1, 3, d)
        return f[..., 0, :].index_select(-1, dims_t), jac[..., 0, :, :].index_select(-2, dims_t)

    def update(q_lin: Tensor) -> tuple[Tensor, Tensor]:
        f, jac = linearise(q_lin)  # (*, K, c), (*, K, c, d)
        # U = Sigma H^T: (*, n, K, d) x (*, K, c, d) -> (*, n, K c)
        u = torch.einsum("...nkd,...kcd->...nkc", u_q.unflatten(-1, (k, d)), jac).flatten(-2)
        # H Sigma H^T: (*, K, c, d) (*, K, d, L, e) (*, L, b, e) -> (*, K c, L b)
        a = torch.einsum("...kcd,...kdle,...lbe->...kclb", jac, huh_q, jac).flatten(-4, -3) \
            .flatten(-2)
        a = 0.5 * (a + a.mT)
        if obs_cov is not None:
            a = a + obs_cov
        # residual of the linearised observation at the prior mean:
        # x - [f(q_lin) + J (q0 - q_lin)]
        r = (x - f - (jac @ (q0 - q_lin).unsqueeze(-1)).squeeze(-1)).flatten(-2)
        chol = robust_cholesky(a, "J Phi^T Sigma Phi J^T + S* (task-space via-points)")
        w_t = torch.linalg.solve_triangular(chol, u.mT, upper=False)  # (*, K c, n)
        z = torch.linalg.solve_triangular(chol, r.unsqueeze(-1), upper=False)
        return mu0 + (w_t.mT @ z).squeeze(-1), w_t.mT

    def residual(w: Tensor) -> Tensor:
        """Largest distance of a mean's points from their targets, ``(*, )``."""
        f, _ = linearise(apply_observation(w, rows, d).unflatten(-1, (k, d)))
        return (f - x).norm(dim=-1).amax(-1)

    # Gauss-Newton with backtracking: the full step is taken unless it moves the
    # points away from their targets; then the largest step fraction that does
    # not is (per query, all fractions evaluated in one batched FK call).
    alphas = torch.tensor([2.0**-i for i in range(_N_BACKTRACK)], dtype=mu0.dtype,
                          device=mu0.device)
    w = mu0.expand(q0.shape[:-2] + mu0.shape[-1:])
    res = residual(w)
    # residuals below this are round-off (or curvature along the constraint): any
    # step that keeps them there is accepted
    floor = max(1e-9, 100 * torch.finfo(mu0.dtype).eps)
    converged = torch.zeros(q0.shape[:-2], dtype=torch.bool, device=promp.device)
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is reported)
        w_gn, _ = update(apply_observation(w, rows, d).unflatten(-1, (k, d)))
        shape = (-1,) + (1,) * w.ndim
        cand = w + alphas.view(shape) * (w_gn - w)  # (A, *, n)
        res_c = residual(cand)  # (A, *)
        ok = res_c <= res * (1.0 + 1e-3) + floor
        # first acceptable fraction, or the smallest one when none is
        pick = torch.where(ok.any(0), ok.int().argmax(0), torch.full_like(res, len(alphas) - 1,
                                                                          dtype=torch.long))
        w_new = cand.gather(0, pick.view(1, *pick.shape, 1).expand(1, *w.shape)).squeeze(0)
        res = res_c.gather(0, pick.unsqueeze(0)).squeeze(0)
        step = apply_observation(w_new - w, rows, d).abs().amax(-1)
        w = w_new
        converged = step <= tol
        if bool(converged.all()):
            break
    q_lin = apply_observation(w, rows, d).unflatten(-1, (k, d))
    # the posterior of the final linearisation point
    mean, factor = update(q_lin)
    q_fin = apply_observation(mean, rows, d).unflatten(-1, (k, d))
    f, _ = linearise(q_fin)
    error = (f - x).norm(dim=-1)
    if promp.cov_factor is not None:
        factor = cat_factors(promp.cov_factor, factor)
    post = promp._derived(mean, promp.cov_base, factor)
    return TaskConditioning(post, error, converged, it)


def avoid_task(
    promp: ProMP,
    kin: Kinematics,
    obstacles,
    clearance,
    points: LinkPoints | None = None,
    *,
    t=None,
    joint_limits: bool = True,
    metric=None,
    metric_norm: str = "euclidean",
    mahalanobis: float | None = None,
    activation: float = 0.0,
    max_rounds: int = 5,
    tol: float = 1e-3,
    trust_radius: float = 50.0,
    **kwargs,
) -> AvoidResult:
    """Keep arm points clear of Cartesian obstacles (paper Section IV in task space).

    A joint-space ProMP's mean is moved to the closest weights (``||w - mu||^2``, or
    the Mahalanobis objective) for which every point of ``points`` (the flange by
    default) keeps distance ``>= clearance`` from every obstacle centre at every
    time of ``t``, with the joints inside their limits. Each solve is the
    trajectory mode of :func:`torchpromp.avoid.avoid` with ``points_fn`` the
    forward kinematics of the points and their Jacobians, linearised at each
    sequential convex programming iteration.

    Constraint generation keeps the convex subproblems small: only the points and
    times (padded by one grid step) where the mean comes within ``activation`` of
    an obstacle's clearance, and the joint limits only if the mean comes within
    ``activation`` radians of one, are handed to the solver; the solution is then
    checked on the whole grid with every point and the limits, and whatever it
    violates is added and solved again (at most ``max_rounds`` solves). The returned
    ``feasible``/``clearance`` are those of the full check.

    Parameters
    ----------
    obstacles: ``(*Bo, O, 3)`` obstacle centres in the chain's base frame.
    clearance: scalar, ``(O,)`` per obstacle, or ``(P, O)`` per point and obstacle
        (obstacle radius plus the link's radius at that point).
    points: :class:`LinkPoints` to keep clear (e.g.
        :func:`torchpromp.robots.wam7_link_points`, which ends at the flange).
    t: ``(T,)`` times where the constraints hold (default: 100 over the duration).
        Between grid points the clearance is not guaranteed: use a grid fine
        enough for the speed of the motion.
    joint_limits: keep the joints inside the chain's limits (position bounds).
    metric: None (default) for Euclidean distance in the base frame's units;
        otherwise ``v (3,)``, ``M = diag(v)`` or, with ``metric_norm="paper"``, the
        paper's ``diag(v) / ||v||`` (as in :func:`~torchpromp.avoid.avoid`).
    mahalanobis: as in :func:`~torchpromp.avoid.avoid`.
    activation: distance (and joint-limit margin) within which constraints are
        passed to the solver from the start (0: only the violated ones, which keeps
        the subproblems smallest; larger values can save rounds).
    max_rounds: solves at most; a solution still violating the full check then is
        reported infeasible.
    tol: the SCP's convergence tolerance (relative; see
        :func:`~torchpromp.avoid.avoid`).
    trust_radius: the SCP's initial trust region in whitened weight units
        (``w = mu + L u``). Kinematic corrections of a few centimetres are nearly
        linear, so a wide first region saves iterations; it shrinks on its own when
        a step is rejected.
    kwargs: further trajectory-mode options (``objective``, ``max_iter``,
        ``solver``, ``margin``).

    Returns an :class:`~torchpromp.avoidance.AvoidResult`; ``clearance`` is the
    smallest distance minus clearance over the whole grid and all points.
    """
    _check_inputs(promp, kin)
    pts, _ = _points(kin, points)
    for key in ("points_fn", "mode", "q_min", "q_max"):
        if key in kwargs:
            raise ValueError(f"avoid_task sets {key} itself")
    if not isinstance(max_rounds, int) or max_rounds < 1:
        raise ValueError(f"max_rounds must be a positive int, got {max_rounds!r}")
    if not activation >= 0:
        raise ValueError(f"activation must be non-negative, got {activation!r}")
    obstacles = promp._tensor(obstacles, "obstacles")
    if obstacles.ndim < 2 or obstacles.shape[-1] != 3:
        raise ValueError(f"obstacles must have shape (*B, O, 3) (Cartesian centres), got "
                         f"{tuple(obstacles.shape)}")
    n_obs, n_pts = obstacles.shape[-2], len(pts)
    clearance = promp._tensor(clearance, "clearance")
    try:
        dd = clearance.expand(n_pts, n_obs)
    except RuntimeError:
        raise ValueError(f"clearance must be a scalar, (O,) = ({n_obs},) or (P, O) = "
                         f"({n_pts}, {n_obs}), got {tuple(clearance.shape)}") from None
    if bool((dd <= 0).any()):
        raise ValueError("clearance must be positive")
    tt = (torch.linspace(0, 1, 100, dtype=promp.dtype, device=promp.device) * promp.duration
          if t is None else promp._times(t).reshape(-1))
    if metric_norm not in ("euclidean", "paper"):
        raise ValueError(f"metric_norm must be 'euclidean' or 'paper', got {metric_norm!r}")
    if metric is None:
        m_diag = None
    else:
        v = promp._tensor(metric, "metric")
        if v.shape != (3,) or bool((v < 0).any()) or not bool((v > 0).any()):
            raise ValueError(f"metric must be 3 non-negative weights, not all zero, got {v}")
        m_diag = v / v.norm() if metric_norm == "paper" else v
    lo, hi = kin.lower.to(promp.mean), kin.upper.to(promp.mean)

    def check(q: Tensor) -> tuple[Tensor, Tensor]:
        """Clearance slack ``(*, T, P)`` (min over obstacles) and limit slack ``(*, T)``
        of joint trajectories ``q (*, T, d)``."""
        # (*B, T, P, 1, 3) - (*Bo, 1, 1, O, 3) -> (*, T, P, O, 3)
        diff = (kin.points(q, pts, enforce_limits=False).unsqueeze(-2)
                - obstacles.unsqueeze(-3).unsqueeze(-3))
        dist = diff.norm(dim=-1) if m_diag is None \
            else (diff.square() * m_diag).sum(-1).clamp_min(0).sqrt()  # (*, T, P, O)
        slack = (dist - dd).amin(-1)
        lim = torch.minimum(q - lo, hi - q).amin(-1)
        return slack, lim

    def points_fn(q: Tensor) -> tuple[Tensor, Tensor]:
        # q (T, d) -> p (T, P', 3), J (T, P', 3, d); limits are constraints, not checks
        return kin.point_jacobians(q, active_pts, enforce_limits=False)

    slack, lim = check(promp.mean_trajectory(tt))
    batch_dims = tuple(range(slack.ndim - 2))
    near = (slack < activation).any(batch_dims) if batch_dims else slack < activation  # (T, P)
    lim_t = (lim < activation).any(batch_dims) if batch_dims else lim < activation  # (T,)
    limits_on = joint_limits and bool(lim_t.any())
    if not bool(near.any()):  # nothing close: let avoid() confirm at the closest pair
        flat = slack.reshape(-1, *slack.shape[-2:]).amin(0).argmin()
        near = near.clone().view(-1)
        near[flat] = True
        near = near.view(tt.numel(), n_pts)
    tol_short = 1e-7 * float(dd.max())
    res = None
    for _ in range(max_rounds):
        t_on = near.any(-1) | (lim_t if limits_on else torch.zeros_like(lim_t))
        pad = t_on.clone()  # pad by one grid step on either side
        pad[1:] |= t_on[:-1]
        pad[:-1] |= t_on[1:]
        t_on = pad
        p_on = near.any(0)
        active_pts = LinkPoints(tuple(n for n, a in zip(pts.links, p_on.tolist(), strict=True)
                                      if a), pts.offsets[p_on.cpu()])
        opts = dict(kwargs)
        if limits_on:
            opts.update(q_min=lo, q_max=hi)
        res = avoid(promp, obstacles, dd[p_on], metric=metric, metric_norm=metric_norm,
                    mahalanobis=mahalanobis,
                    mode="trajectory", t=tt[t_on], points_fn=points_fn, tol=tol,
                    trust_radius=trust_radius, **opts)
        q = promp.trajectory(torch.nan_to_num(res.weights), t=tt)
        slack, lim = check(q)
        ok = res.feasible.unsqueeze(-1).unsqueeze(-1)
        bad_pts = (slack < -tol_short) & ok  # (*, T, P)
        bad_lim = (lim < -1e-7) & ok.squeeze(-1) if joint_limits \
            else torch.zeros_like(lim, dtype=torch.bool)
        if batch_dims:
            bad_pts, bad_lim = bad_pts.any(batch_dims), bad_lim.any(batch_dims)
        if not bool(bad_pts.any()) and not bool(bad_lim.any()):
            break
        near = near | bad_pts
        if bool(bad_lim.any()):
            limits_on = True
            lim_t = lim_t | bad_lim
    assert res is not None
    # the full check decides feasibility; infeasible weights are NaN, as in avoid()
    slack_all = slack.amin((-2, -1))
    full_ok = slack_all >= -tol_short
    if joint_limits:
        full_ok = full_ok & (lim.amin(-1) >= -1e-7)
    feasible = res.feasible & full_ok
    # a solution the full check still rejects after max_rounds: no feasible point found
    # (NOT_CONVERGED promises feasible weights)
    status = torch.where(res.feasible & ~full_ok,
                         torch.full_like(res.status, int(AvoidStatus.LOCALLY_INFEASIBLE)),
                         res.status)
    nan = torch.tensor(float("nan"), dtype=promp.dtype, device=promp.device)
    return replace(res, feasible=feasible, status=status,
                   weights=torch.where(feasible.unsqueeze(-1), res.weights, nan),
                   clearance=torch.where(res.feasible, slack_all, nan))

"""Inverse kinematics of the flange, batched over targets, and the differential IK that
lifts plane paths to the arm (:func:`lift_plane`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


def solve_ik(kin, x: Tensor, q_home: Tensor, iters: int = 200, damping: float = 1e-2,
             posture: float = 0.1, tol: float = 1e-10) -> tuple[Tensor, Tensor]:
    """Flange inverse kinematics by damped least squares, batched over targets.

    x ``(N, 3)`` Cartesian flange positions -> q ``(N, 7)`` and the residual
    ``||f(q) - x||`` ``(N,)``. Starts at ``q_home``; the redundancy (7 joints, 3
    constraints) is resolved towards ``q_home`` in the Jacobian's null space, and
    every iterate is clamped to the joint limits.
    """
    q = q_home.expand(x.shape[0], -1).clone()
    lo, hi = kin.lower.to(x), kin.upper.to(x)
    eye3 = torch.eye(3, dtype=x.dtype, device=x.device)
    eye7 = torch.eye(q.shape[-1], dtype=x.dtype, device=x.device)
    for it in range(iters):
        p = kin.flange_position(q)
        err = x - p
        if bool((err.norm(dim=-1) < tol).all()):
            break
        if it == iters // 2:  # settle the task exactly: no posture pull, light damping
            posture, damping = 0.0, 1e-4
        jac = kin.jacobian(q)[..., :3, :]  # (N, 3, 7) linear part
        jjt = jac @ jac.mT + damping**2 * eye3
        step = jac.mT @ torch.linalg.solve(jjt, err.unsqueeze(-1))  # (N, 7, 1)
        null = eye7 - jac.mT @ torch.linalg.solve(jjt, jac)
        step = step.squeeze(-1) + posture * (null @ (q_home - q).unsqueeze(-1)).squeeze(-1)
        q = torch.minimum(torch.maximum(q + step, lo), hi)
    return q, (kin.flange_position(q) - x).norm(dim=-1)



#: lift_plane's default weight of the pull towards q_home in the null space.
POSTURE = 0.05


@dataclass
class PlaneLift:
    """Result of :func:`lift_plane`.

    q: joint trajectories ``(*B, T, 7)``.
    plane_error: ``(*B, T)`` flange position error ``||f(q) - x||`` (m).
    axis_error: ``(*B, T)`` angle (rad) between the tool axis and straight down.
    margin: ``(*B, T)`` smallest ``distance - radius_p - clearance`` over arm points
        and obstacles (``inf`` without obstacles).
    """

    q: Tensor
    plane_error: Tensor
    axis_error: Tensor
    margin: Tensor


def lift_plane(kin, xy: Tensor, height: float, q_home: Tensor, *, points=None,
               point_radii: Tensor | None = None, obstacles: Tensor | None = None,
               obstacle_radii: Tensor | None = None, shape: str = "sphere",
               bottom: float = 0.0, top: float = 0.0, clearance: float = 0.0,
               first_iters: int = 100, iters: int = 4, damping: float = 1e-3,
               posture: float | Tensor = POSTURE, push: float = 20.0,
               buffer: float | Tensor = 0.05,
               rise: Tensor | None = None, limit_band: float = 0.15,
               limit_push: float = 1.0, max_swing: float | None = 0.02) -> PlaneLift:
    """Differential IK of plane paths: the flange on ``xy`` at ``z = height`` with the
    tool axis (flange z) pointing straight down, batched over trajectories.

    The task has 5 rows for 7 joints: the flange position (3) and the tool axis'
    tilt (2, as the horizontal offset of a point 10 cm along the flange's z axis).
    The first frame is solved from ``q_home`` (``first_iters`` damped least-squares
    steps); every later frame starts from the previous one (``iters`` steps), so
    the joint trajectory follows the path on one branch. The 2-D null space (the
    elbow's swivel, the roll about the tool) serves secondary goals: the posture
    ``q_home`` and the clearance of ``points`` (e.g.
    :func:`~torchpromp.robots.wam7_arm_points`): every point within ``buffer`` of
    its required distance ``point_radius + clearance`` from an obstacle
    (:func:`~torchpromp.robots.clearance.obstacle_distance`) is pushed out along
    the distance's gradient through its Jacobian; points with ``rise (P,) > 0`` (e.g.
    the upper arm, for cylinders standing on a table) are pushed upwards as well, by
    that weight: the way over the top, which the horizontal gradient does not see.
    The last keeps the joints off their limits: a joint within ``limit_band``
    (rad) of a limit is pulled back by ``limit_push`` times its depth in the band (a
    reach that runs two joints into their limits loses the plane and then jumps
    branch: 11 of 520 default-recipe reaches failed so without it, 1 with it).
    Each secondary step moves a joint by at most ``max_swing`` (rad; None: no cap): an
    arm point that nears an obstacle fast would otherwise swing the elbow by up to
    0.2 rad a frame (59 of 1,095 solved default-recipe reaches had a joint faster
    than 2 rad/s, up to 3.8; with the cap none is faster than 0.93 rad/s, and as many
    are solved). Each frame's last two steps drop the secondary goals and the damping
    (the task is settled exactly). Joints are clamped to the limits at every step.

    xy ``(*B, T, 2)``; obstacles ``(*B, O, 3)``, obstacle_radii ``(*B, O)``;
    q_home ``(7,)`` or one posture per path ``(*B, 7)``; ``posture`` and ``buffer`` a
    float or one per path ``(*B,)`` (several variants of one path in one call).
    Returns :class:`PlaneLift`.
    """
    from .clearance import obstacle_distance, obstacle_distance_grad
    from .kinematics import LinkPoints

    if xy.ndim < 2 or xy.shape[-1] != 2:
        raise ValueError(f"xy must have shape (*B, T, 2), got {tuple(xy.shape)}")
    if not isinstance(iters, int) or iters < 1 or not isinstance(first_iters, int):
        raise ValueError(f"iters must be an int >= 1, got {iters!r}")
    batch, n_t = xy.shape[:-2], xy.shape[-2]
    flat = xy.reshape(-1, n_t, 2)
    n = flat.shape[0]
    target = torch.cat([flat, torch.full_like(flat[..., :1], float(height))], -1)  # (N, T, 3)
    home = q_home.to(xy).expand(*batch, q_home.shape[-1]).reshape(n, -1)
    posture = _per_path(posture, "posture", batch, xy).reshape(n, 1)
    buffer = _per_path(buffer, "buffer", batch, xy).reshape(n, 1, 1)
    if max_swing is not None and not (isinstance(max_swing, int | float) and max_swing > 0):
        raise ValueError(f"max_swing must be a positive number of radians or None, got "
                         f"{max_swing!r}")
    lo, hi = kin.lower.to(xy), kin.upper.to(xy)
    eye5 = torch.eye(5, dtype=xy.dtype, device=xy.device)
    eye7 = torch.eye(home.shape[-1], dtype=xy.dtype, device=xy.device)
    tool = LinkPoints.origins(kin.end_frame) + LinkPoints.at((kin.end_frame, (0.0, 0.0, 0.1)))
    use_obs = obstacles is not None and points is not None and obstacles.shape[-2] > 0
    if use_obs:
        obs = obstacles.reshape(n, -1, 3)
        o_rad = obstacle_radii.reshape(n, -1)
        need = point_radii.to(xy)[:, None] + clearance  # (P, 1)
        lift_w = rise.to(xy) if rise is not None else None

    def evaluate(q: Tensor, x: Tensor, secondary: bool, margins: bool = False):
        """Task error (N, 5), task Jacobian (N, 5, 7), margins (N, P, O) where asked,
        clearance push (N, 7) on secondary steps."""
        frames = kin.frames(q)
        pos, jac = frames.point_jacobians(tool)
        err = torch.cat([x - pos[:, 0], pos[:, 0, :2] - pos[:, 1, :2]], -1)
        jt = torch.cat([jac[:, 0], (jac[:, 1] - jac[:, 0])[:, :2]], -2)
        if not use_obs or not (secondary or margins):
            return err, jt, None, None
        p = frames.points(points)  # (N, P, 3)
        if not secondary:
            return err, jt, obstacle_distance(p, obs, o_rad, shape, bottom, top) - need, None
        dist, grad = obstacle_distance_grad(p, obs, o_rad, shape, bottom, top)
        m = dist - need
        # the push is the gradient of sum(deficit * distance) (+ the points' height,
        # weighted by rise) with the deficit held fixed, mapped to the joints by J^T
        deficit = (buffer - m).clamp_min(0)  # (N, P, O)
        force = (deficit.unsqueeze(-1) * grad).sum(-2)  # (N, P, 3)
        if lift_w is not None:  # points that may also escape over a standing obstacle
            force[..., 2] += deficit.sum(-1) * lift_w
        return err, jt, m, frames.jacobian_transpose(points, force)

    def step(q: Tensor, x: Tensor, secondary: bool) -> Tensor:
        err, jt, _, g = evaluate(q, x, secondary)
        a = jt @ jt.mT + (damping**2 if secondary else 1e-10) * eye5
        dq = (jt.mT @ torch.linalg.solve(a, err.unsqueeze(-1))).squeeze(-1)
        if secondary:
            goal = posture * (home - q) + (push * g if g is not None else 0.0)
            if limit_band > 0:  # joints within limit_band of a limit are pushed back
                goal = goal + limit_push * ((lo + limit_band - q).clamp_min(0)
                                            - (q - hi + limit_band).clamp_min(0))
            null = eye7 - jt.mT @ torch.linalg.solve(a, jt)
            swing = (null @ goal.unsqueeze(-1)).squeeze(-1)
            if max_swing is not None:  # the null-space step, at most max_swing per joint
                big = swing.abs().amax(-1, keepdim=True)
                swing = swing * (max_swing / big.clamp_min(max_swing))
            dq = dq + swing
        return torch.minimum(torch.maximum(q + dq, lo), hi)

    q = home.clone()
    for it in range(first_iters):  # the first frame, from q_home
        q = step(q, target[:, 0], it < first_iters - 5)
    out, p_err, a_err, marg = [], [], [], []
    for k in range(n_t):  # time steps, each batched over the trajectories
        for it in range(iters):
            q = step(q, target[:, k], it < iters - 2)
        err, _, m, _ = evaluate(q, target[:, k], False, margins=True)
        out.append(q)
        p_err.append(err[:, :3].norm(dim=-1))
        a_err.append(torch.arctan(err[:, 3:].norm(dim=-1) / 0.1))
        marg.append(m.amin((-2, -1)) if m is not None else torch.full_like(p_err[-1], math.inf))
    shape_bt = (*batch, n_t)
    return PlaneLift(torch.stack(out, -2).reshape(*shape_bt, -1),
                     torch.stack(p_err, -1).reshape(shape_bt),
                     torch.stack(a_err, -1).reshape(shape_bt),
                     torch.stack(marg, -1).reshape(shape_bt))


def _per_path(value: float | Tensor, name: str, batch: torch.Size, like: Tensor) -> Tensor:
    """A float, or one value per path ``batch``, as a tensor of shape ``batch``."""
    v = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if v.ndim and v.shape != batch:
        raise ValueError(f"{name} must be a float or one value per path {tuple(batch)}, got "
                         f"shape {tuple(v.shape)}")
    if not bool(torch.isfinite(v).all()):
        raise ValueError(f"{name} must be finite")
    return v.expand(batch)

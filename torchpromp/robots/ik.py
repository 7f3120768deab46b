"""Inverse kinematics of the flange, batched over targets."""

from __future__ import annotations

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


"""Closed-form inverse kinematics of the 7-DoF Barrett WAM with the tool pointing down,
parametrised by the elbow's swivel angle.

The WAM is a spherical shoulder (joints 1-3 meet at the shoulder), one elbow with
offsets (``a3 = -a4 = 0.045``) and a spherical wrist (joints 5-7 meet at the wrist
centre), see :data:`~torchpromp.robots.wam.WAM7_DH`. For a flange position ``p`` with
the tool axis (flange z) pointing straight down:

1. the wrist centre is ``W = p + d7 e_z``;
2. ``|W|`` fixes the elbow: ``|W|^2 = d3^2 + d5^2 + 2 a3^2 + 2 (d3 d5 - a3^2) cos q4
   + 2 a3 (d3 + d5) sin q4``, two roots (``elbow = +1`` the bent arm);
3. the shoulder-elbow-wrist triangle is then rigid and turns about the shoulder-wrist
   axis: its angle there is the *swivel* ``psi`` (0: the elbow as high as it goes,
   ``psi > 0`` turning right-handed about the axis from the shoulder to the wrist: for
   a reach along +x, to the arm's right, -y); ``R = Rz(q1) Ry(q2) Rz(q3)`` maps the
   triangle's frame to the swivelled one, and its ZYZ Euler angles are q1..q3 (two
   roots, ``shoulder`` = the sign of q2);
4. the tool axis in frame 4 gives q5, q6 (two roots, ``wrist`` = the sign of q6);
5. q7 turns the flange about the tool axis: the flange's x axis points along the
   world ``heading`` (an angle in the horizontal plane), so a held object keeps its
   orientation in the world.

Every frame of every trajectory is one batched evaluation of these formulas: no
iteration, exact to round-off (the flange in place, the tool vertical), and
differentiable (``torch.func.jvp`` gives joint velocities from flange velocities and
the swivel's rate). Joint limits are not applied here; :func:`within_limits` tells.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .wam import WAM7_D7_MANUAL, WAM7_DH, WAM7_JOINT_LIMITS

__all__ = ["WamBranch", "elbow_points", "flange_heading", "flange_rotation",
           "ik_down_with_elbow", "wam7_ik_down", "wam7_swivel", "within_limits"]

_A3, _D3 = WAM7_DH[2][0], WAM7_DH[2][2]
_D5 = WAM7_DH[4][2]
# |W|^2 = _C0 + _R cos(q4 - _PHI)
_C0 = _D3**2 + _D5**2 + 2 * _A3**2
_KC, _KS = 2 * (_D3 * _D5 - _A3**2), 2 * _A3 * (_D3 + _D5)
_R = math.hypot(_KC, _KS)
_PHI = math.atan2(_KS, _KC)
_Q5_HIGH = WAM7_JOINT_LIMITS[4][1]


class WamBranch(NamedTuple):
    """The discrete IK solution: each sign picks one of two roots.

    shoulder: sign of q2; elbow: ``q4 = phi + elbow * acos(.)`` (+1: the bent arm);
    wrist: sign of q6.
    """

    shoulder: int = 1
    elbow: int = 1
    wrist: int = 1


_DEFAULT_BRANCH = WamBranch()


def _triangle(q4: Tensor) -> tuple[Tensor, Tensor]:
    """Wrist centre ``v`` and elbow point ``e`` (DH frame 3's origin) in the frame that
    ``Rz(q1) Ry(q2) Rz(q3)`` turns to the world, both in its x-z plane: ``(..., 3)``."""
    c4, s4 = q4.cos(), q4.sin()
    v = torch.stack([_A3 * (1 - c4) + _D5 * s4, torch.zeros_like(q4),
                     _D3 + _A3 * s4 + _D5 * c4], -1)
    e = torch.tensor([_A3, 0.0, _D3], dtype=q4.dtype, device=q4.device).expand_as(v)
    return v, e


def _frame(axis: Tensor, ref: Tensor) -> tuple[Tensor, Tensor]:
    """Unit ``axis`` and the unit part of ``ref`` perpendicular to it ``(..., 3)``."""
    a = axis / axis.norm(dim=-1, keepdim=True)
    r = ref - (ref * a).sum(-1, keepdim=True) * a
    return a, r / r.norm(dim=-1, keepdim=True)


def _up(like: Tensor) -> Tensor:
    """``e_z`` broadcast to ``like``'s shape (by shape: ``expand_as`` of a forward-mode
    dual tensor would take a slow decomposition)."""
    return torch.tensor([0.0, 0.0, 1.0], dtype=like.dtype, device=like.device).expand(
        like.shape)


def wam7_ik_down(flange: Tensor, swivel: Tensor, heading: Tensor | float = 0.0,
                 branch: WamBranch = _DEFAULT_BRANCH, d7: float = WAM7_D7_MANUAL
                 ) -> tuple[Tensor, Tensor]:
    """Joints that put the flange at ``flange`` with the tool pointing straight down.

    flange ``(..., 3)`` in the shoulder frame (DH frame 0); swivel ``(...)`` (rad, see the
    module docstring); heading: the flange x axis' angle in the horizontal plane, a
    float or ``(...)``; broadcast together. Returns ``q (..., 7)`` and ``reachable
    (...)`` (False where the wrist is out of the elbow's reach; q is NaN there).
    """
    q, reachable, _ = ik_down_with_elbow(flange, swivel, heading, branch, d7)
    return q, reachable


def ik_down_with_elbow(flange: Tensor, swivel: Tensor, heading: Tensor | float = 0.0,
                       branch: WamBranch = _DEFAULT_BRANCH, d7: float = WAM7_D7_MANUAL
                       ) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`wam7_ik_down` and the elbow point (DH frame 3's origin) ``(..., 3)`` it
    puts the arm through, which the closed form knows without forward kinematics."""
    # what does not depend on the swivel (the wrist, q4, the triangle) is computed at
    # the flange's shape and broadcast from there (a search over many swivels per flange)
    swivel = torch.as_tensor(swivel, dtype=flange.dtype, device=flange.device)
    heading = torch.as_tensor(heading, dtype=flange.dtype, device=flange.device)
    up = _up(flange)
    w = flange + d7 * up  # the wrist centre
    r2 = (w * w).sum(-1)
    cos_rel = (r2 - _C0) / _R
    reachable = cos_rel.abs() <= 1
    q4 = _PHI + branch.elbow * torch.acos(cos_rel.clamp(-1, 1))
    v, e = _triangle(q4)
    # the triangle's frame (v, the elbow's perpendicular, their normal) and the world's
    v_hat, n_hat = _frame(v, e)
    w_hat, ref = _frame(w, up)
    c, s = swivel.cos().unsqueeze(-1), swivel.sin().unsqueeze(-1)
    e_dir = c * ref + s * torch.linalg.cross(w_hat, ref)  # the elbow's direction
    elbow = (e * v_hat).sum(-1, keepdim=True) * w_hat + (e * n_hat).sum(-1, keepdim=True) * e_dir
    local = torch.stack([v_hat, n_hat, torch.linalg.cross(v_hat, n_hat)], -1)
    w_hat = w_hat.expand_as(e_dir)
    world = torch.stack([w_hat, e_dir, torch.linalg.cross(w_hat, e_dir)], -1)
    rot = world @ local.mT  # Rz(q1) Ry(q2) Rz(q3): (..., 3, 3)
    sg = float(branch.shoulder)
    q2 = sg * torch.acos(rot[..., 2, 2].clamp(-1, 1))
    q1 = torch.atan2(sg * rot[..., 1, 2], sg * rot[..., 0, 2])
    q3 = torch.atan2(sg * rot[..., 2, 1], -sg * rot[..., 2, 0])
    # frame 4's orientation is rot Ry(q4); the tool axis -e_z in it -> q5, q6
    c4, s4 = q4.cos(), q4.sin()
    down = -(rot[..., 2, :])  # rot^T (-e_z): (..., 3)
    dx = c4 * down[..., 0] - s4 * down[..., 2]
    dz = s4 * down[..., 0] + c4 * down[..., 2]
    dy = down[..., 1]
    sw = float(branch.wrist)
    q6 = sw * torch.acos(dz.clamp(-1, 1))
    q5 = torch.atan2(sw * dy, sw * dx)
    q5 = torch.where(q5 > _Q5_HIGH, q5 - 2 * math.pi, q5)  # joint 5's range is [-4.76, 1.24]
    # q7: the flange x axis along the heading. Frame 6's x and y axes are horizontal
    # (its z is the tool axis); both are columns of rot Ry(q4) Rz(q5) Ry(q6), whose x
    # and y rows are all q7 needs (column by column: no batched 3 x 3 products)
    top = rot[..., :2, :]  # (..., 2, 3): the x and y rows
    a0 = top[..., 0] * c4.unsqueeze(-1) - top[..., 2] * s4.unsqueeze(-1)  # rot Ry(q4)
    a2 = top[..., 0] * s4.unsqueeze(-1) + top[..., 2] * c4.unsqueeze(-1)
    c5, s5 = q5.cos().unsqueeze(-1), q5.sin().unsqueeze(-1)
    b0, b1 = a0 * c5 + top[..., 1] * s5, top[..., 1] * c5 - a0 * s5  # ... Rz(q5)
    x6 = b0 * q6.cos().unsqueeze(-1) - a2 * q6.sin().unsqueeze(-1)  # ... Ry(q6): x axis
    hx, hy = heading.cos(), heading.sin()
    q7 = torch.atan2(hx * b1[..., 0] + hy * b1[..., 1], hx * x6[..., 0] + hy * x6[..., 1])
    q = torch.stack(torch.broadcast_tensors(q1, q2, q3, q4, q5, q6, q7), -1)
    reachable = reachable.expand(q.shape[:-1])
    nan = torch.full_like(q, math.nan)
    return torch.where(reachable.unsqueeze(-1), q, nan), reachable, elbow


def _rz(a: Tensor) -> Tensor:
    c, s, z, o = a.cos(), a.sin(), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).unflatten(-1, (3, 3))


def _ry(a: Tensor) -> Tensor:
    c, s, z, o = a.cos(), a.sin(), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([c, z, s, z, o, z, -s, z, c], -1).unflatten(-1, (3, 3))


def _rot_03(q: Tensor) -> Tensor:
    """``Rz(q1) Ry(q2) Rz(q3)`` of postures ``(..., 7)`` -> ``(..., 3, 3)``."""
    return _rz(q[..., 0]) @ _ry(q[..., 1]) @ _rz(q[..., 2])


def elbow_points(q: Tensor) -> tuple[Tensor, Tensor]:
    """The elbow point (DH frame 3's origin) and the wrist centre ``(..., 3)`` of
    postures ``q (..., 7)``, in the shoulder frame."""
    v, e = _triangle(q[..., 3])
    rot = _rot_03(q)
    return (rot @ e.unsqueeze(-1)).squeeze(-1), (rot @ v.unsqueeze(-1)).squeeze(-1)


def wam7_swivel(q: Tensor) -> tuple[Tensor, WamBranch]:
    """The swivel angle ``(...)`` of postures ``q (..., 7)`` and the branch of the first
    one (:func:`wam7_ik_down`'s inverse for these two; a mixed batch takes the first's
    signs). The heading of a tool-down posture is :func:`flange_heading`."""
    elbow, wrist = elbow_points(q)
    w_hat, ref = _frame(wrist, _up(wrist))
    e = elbow - (elbow * w_hat).sum(-1, keepdim=True) * w_hat
    psi = torch.atan2((torch.linalg.cross(ref, e) * w_hat).sum(-1), (e * ref).sum(-1))
    first = q.reshape(-1, 7)[0]
    elbow_sign = 1 if float(first[3]) >= _PHI else -1
    return psi, WamBranch(1 if float(first[1]) >= 0 else -1, elbow_sign,
                          1 if float(first[5]) >= 0 else -1)


def flange_rotation(q: Tensor) -> Tensor:
    """The flange's orientation ``(..., 3, 3)`` of postures ``q (..., 7)`` in the shoulder
    frame (the product of the DH rotations, ``Rz Ry`` pairs)."""
    return _rot_03(q) @ _ry(q[..., 3]) @ _rz(q[..., 4]) @ _ry(q[..., 5]) @ _rz(q[..., 6])


def flange_heading(q: Tensor) -> Tensor:
    """The angle ``(...)`` of the flange's x axis in the horizontal plane."""
    r = flange_rotation(q)
    return torch.atan2(r[..., 1, 0], r[..., 0, 0])


def within_limits(q: Tensor, margin: float = 0.0) -> Tensor:
    """``(...)``: every joint of ``q (..., 7)`` within Barrett's limits, ``margin`` (rad)
    inside them (NaN joints are not)."""
    lim = torch.tensor(WAM7_JOINT_LIMITS, dtype=q.dtype, device=q.device)
    return ((q >= lim[:, 0] + margin) & (q <= lim[:, 1] - margin)).all(-1)

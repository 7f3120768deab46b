"""Forward kinematics and Jacobians of a serial arm on joint trajectories.

:class:`Kinematics` wraps a pytorch-kinematics ``SerialChain`` (e.g.
:func:`torchpromp.robots.wam7`) and evaluates, for configurations
``q (*batch, n_joints)`` (typically ``(*B, T, 7)`` trajectories), the flange pose,
the positions of chosen points on the links and their Jacobians. Everything is
batched (one flattened FK call), differentiable, and follows the dtype and
device of ``q``.

Point Jacobians use the geometric formula: a point ``p`` rigidly attached to
link ``f`` moves with revolute joint ``j`` (an ancestor of ``f``, axis ``z_j``
through ``o_j`` in the base frame) as ``dp/dq_j = z_j x (p - o_j)``, and with a
prismatic joint as ``z_j``.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import pytorch_kinematics as pk
import torch
from torch import Tensor

from .._linalg import check_finite

__all__ = ["Frames", "Kinematics", "LinkPoints"]


@dataclass(frozen=True)
class LinkPoints:
    """Points rigidly attached to links: ``links[i]`` carries ``offsets[i]``.

    links: link (frame) names, one per point, ``P`` of them.
    offsets: ``(P, 3)`` coordinates of each point in its link's frame.
    """

    links: tuple[str, ...]
    offsets: Tensor

    def __post_init__(self) -> None:
        links = tuple(self.links)
        if not all(isinstance(n, str) for n in links):
            raise TypeError("LinkPoints.links must be link names (str)")
        off = torch.as_tensor(self.offsets, dtype=torch.float64) \
            if not isinstance(self.offsets, Tensor) else self.offsets
        if off.ndim != 2 or off.shape != (len(links), 3):
            raise ValueError(f"LinkPoints.offsets must have shape ({len(links)}, 3), "
                             f"got {tuple(off.shape)}")
        check_finite(off, "LinkPoints.offsets")
        object.__setattr__(self, "links", links)
        object.__setattr__(self, "offsets", off)

    @classmethod
    def at(cls, *points: tuple[str, Sequence[float]]) -> LinkPoints:
        """``LinkPoints.at(("wam_link3", (0, 0, 0.2)), ...)``."""
        links = tuple(p[0] for p in points)
        offs = torch.tensor([[float(v) for v in p[1]] for p in points], dtype=torch.float64)
        return cls(links, offs.reshape(len(points), 3))

    @classmethod
    def origins(cls, *links: str) -> LinkPoints:
        """The origins of the named link frames."""
        return cls(tuple(links), torch.zeros(len(links), 3, dtype=torch.float64))

    def __len__(self) -> int:
        return len(self.links)

    def __add__(self, other: LinkPoints) -> LinkPoints:
        return LinkPoints(self.links + other.links,
                          torch.cat([self.offsets, other.offsets.to(self.offsets)]))


class Kinematics:
    """Batched forward kinematics of a pytorch-kinematics ``SerialChain``.

    Parameters
    ----------
    chain:
        The arm (a ``SerialChain``, or a ``Kinematics`` whose chain is shared); its end
        frame is the flange. Build it in float64 for float64 work
        (a float32 chain is refused for float64 inputs: its offsets are already
        rounded). Copies for other dtypes/devices are made on first use.
    enforce_limits:
        Default for every method's ``enforce_limits``: raise ValueError for
        configurations outside the chain's joint limits (by more than ``limit_tol``).
    limit_tol:
        Slack on the limits, radians (or metres for prismatic joints).
    analytical_grad:
        Passed to ``forward_kinematics_tensor``: pytorch-kinematics' analytical
        backward is faster but first-order only; use False for second derivatives.
    """

    def __init__(self, chain: pk.SerialChain, enforce_limits: bool = False,
                 limit_tol: float = 1e-9, analytical_grad: bool = True) -> None:
        if isinstance(chain, Kinematics):  # e.g. Kinematics(tp.robots.wam7(), ...)
            chain = chain.chain
        if not isinstance(chain, pk.SerialChain):
            raise TypeError(f"chain must be a pytorch_kinematics.SerialChain or a Kinematics, "
                            f"got {type(chain).__name__}")
        self.chain = chain
        self.enforce_limits = bool(enforce_limits)
        self.limit_tol = float(limit_tol)
        self.analytical_grad = bool(analytical_grad)
        self._chains: dict[tuple[torch.dtype, torch.device], pk.SerialChain] = {
            (chain.dtype, torch.device(chain.device)): chain}
        self.joint_names: list[str] = list(chain.get_joint_parameter_names())
        self.n_joints = len(self.joint_names)
        self.frame_names: list[str] = [chain.idx_to_frame[i] for i in range(chain._num_frames)]
        self.end_frame = self.frame_names[chain._serial_eef_frame_idx]
        lo, hi = chain.get_joint_limits()
        self.lower = torch.tensor(lo, dtype=torch.float64)
        self.upper = torch.tensor(hi, dtype=torch.float64)
        # frame index of each DoF, and which DoF move which frame (ancestor mask)
        dof_frame = [0] * self.n_joints
        for f in range(chain._num_frames):
            j = int(chain.joint_indices[f])
            if j >= 0:
                dof_frame[j] = f
        self._dof_frame = torch.tensor(dof_frame, dtype=torch.long)
        mask = torch.zeros(chain._num_frames, self.n_joints, dtype=torch.bool)
        for f in range(chain._num_frames):
            anc = {int(a) for a in chain.parents_indices[f]}
            for j, fj in enumerate(dof_frame):
                mask[f, j] = fj in anc
        self._moves = mask  # (F, n): joint j moves frame f
        types = [chain.joint_type_indices[f].item() for f in dof_frame]
        self._revolute = torch.tensor([t == 1 for t in types], dtype=torch.bool)

    def get_joint_limits(self) -> tuple[list[float], list[float]]:
        """The chain's joint limits ``(lower, upper)``, as ``SerialChain`` gives them."""
        return self.chain.get_joint_limits()

    def __repr__(self) -> str:
        return (f"Kinematics(n_joints={self.n_joints}, end_frame={self.end_frame!r}, "
                f"dtype={self.chain.dtype})")

    # ------------------------------------------------------------------ inputs
    def _chain_for(self, q: Tensor) -> pk.SerialChain:
        key = (q.dtype, q.device)
        chain = self._chains.get(key)
        if chain is None:
            src = self.chain
            if torch.finfo(q.dtype).bits > torch.finfo(src.dtype).bits:
                raise TypeError(
                    f"q has dtype {q.dtype} but the chain was built in {src.dtype}; build "
                    f"the chain in {q.dtype} (e.g. tp.robots.wam7(dtype={q.dtype}))")
            chain = copy.deepcopy(src).to(dtype=q.dtype, device=q.device)
            self._chains[key] = chain
        return chain

    def check_limits(self, q: Tensor, name: str = "q") -> None:
        """Raise ValueError naming the first joint of ``q (*batch, n)`` that is
        outside the limits (by more than ``limit_tol``)."""
        lo = self.lower.to(q) - self.limit_tol
        hi = self.upper.to(q) + self.limit_tol
        bad = (q < lo) | (q > hi)
        if bool(bad.any()):
            idx = bad.nonzero()[0].tolist()
            j = idx[-1]
            raise ValueError(
                f"{name}{idx[:-1]} is outside the joint limits: {self.joint_names[j]} = "
                f"{q[tuple(idx)].item():.6g} not in [{self.lower[j].item():g}, "
                f"{self.upper[j].item():g}]")

    def _validate(self, q, name: str, enforce_limits: bool | None) -> Tensor:
        if not isinstance(q, Tensor):
            raise TypeError(f"{name} must be a torch tensor (*batch, {self.n_joints}), "
                            f"got {type(q).__name__}")
        if not q.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {q.dtype}")
        if q.ndim < 1 or q.shape[-1] != self.n_joints:
            raise ValueError(f"{name} must have shape (*batch, {self.n_joints}) (one value per "
                             f"joint {self.joint_names}), got {tuple(q.shape)}")
        check_finite(q.detach(), name)
        if self.enforce_limits if enforce_limits is None else enforce_limits:
            self.check_limits(q.detach(), name)
        return q

    def _frame_index(self, links: Sequence[str]) -> Tensor:
        unknown = [n for n in links if n not in self.frame_names]
        if unknown:
            raise ValueError(f"unknown link name(s) {unknown}; the chain's links are "
                             f"{self.frame_names}")
        return torch.tensor([self.frame_names.index(n) for n in links], dtype=torch.long)

    def _transforms(self, q: Tensor) -> Tensor:
        """All frame poses: ``q (*batch, n)`` -> ``(F, N, 4, 4)``, ``N = prod(batch)``."""
        chain = self._chain_for(q)
        flat = q.reshape(-1, self.n_joints)  # pytorch-kinematics wants (N, n)
        return chain.forward_kinematics_tensor(flat, analytical_grad=self.analytical_grad)

    # ------------------------------------------------------------------ poses
    def frame_poses(self, q: Tensor, links: Sequence[str] | None = None,
                    enforce_limits: bool | None = None) -> Tensor:
        """Base-frame poses of link frames: ``q (*batch, n)`` -> ``(*batch, L, 4, 4)``
        (all frames of the chain, root first, when ``links`` is None)."""
        q = self._validate(q, "q", enforce_limits)
        tf = self._transforms(q)
        if links is not None:
            tf = tf[self._frame_index(links).to(q.device)]
        return tf.movedim(0, 1).reshape(*q.shape[:-1], tf.shape[0], 4, 4)

    def flange_pose(self, q: Tensor, enforce_limits: bool | None = None) -> Tensor:
        """End-frame pose ``(*batch, 4, 4)`` of ``q (*batch, n)``."""
        return self.frame_poses(q, [self.end_frame], enforce_limits)[..., 0, :, :]

    def flange_position(self, q: Tensor, enforce_limits: bool | None = None) -> Tensor:
        """End-frame position ``(*batch, 3)``."""
        return self.flange_pose(q, enforce_limits)[..., :3, 3]

    def points(self, q: Tensor, points: LinkPoints,
               enforce_limits: bool | None = None) -> Tensor:
        """Base-frame positions ``(*batch, P, 3)`` of link points."""
        return self.frames(q, enforce_limits).points(points)

    # -------------------------------------------------------------- Jacobians
    def jacobian(self, q: Tensor, enforce_limits: bool | None = None,
                 return_pose: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Geometric Jacobian of the end frame in the base frame, ``(*batch, 6, n)``:
        rows ``[v; omega]`` (linear velocity of the frame origin, angular velocity).
        With ``return_pose``, also the end-frame pose ``(*batch, 4, 4)`` from the same
        FK pass."""
        q = self._validate(q, "q", enforce_limits)
        tf = self._transforms(q)
        z, o = self._axes(tf, q)
        pose = tf[self.chain._serial_eef_frame_idx]  # (N, 4, 4)
        p = pose[:, :3, 3]
        rev = self._revolute.to(q.device)[:, None, None]
        lin = torch.where(rev, torch.cross(z, p - o, dim=-1), z)  # (n, N, 3)
        ang = torch.where(rev, z, torch.zeros_like(z))
        jac = torch.cat([lin, ang], dim=-1).permute(1, 2, 0)  # (N, 6, n)
        jac = jac.reshape(*q.shape[:-1], 6, self.n_joints)
        if return_pose:
            return jac, pose.reshape(*q.shape[:-1], 4, 4)
        return jac

    def point_jacobians(self, q: Tensor, points: LinkPoints,
                        enforce_limits: bool | None = None) -> tuple[Tensor, Tensor]:
        """Positions ``(*batch, P, 3)`` and position Jacobians ``(*batch, P, 3, n)``
        of link points, from one FK pass."""
        return self.frames(q, enforce_limits).point_jacobians(points)

    def frames(self, q: Tensor, enforce_limits: bool | None = None) -> Frames:
        """One FK pass of ``q (*batch, n)``, queried for several point sets (positions,
        Jacobians, Jacobian-transpose products) without recomputing it."""
        q = self._validate(q, "q", enforce_limits)
        return Frames(self, self._transforms(q), q)

    def _axes(self, tf: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
        """Joint axes ``z_j`` and origins ``o_j`` in the base frame, ``(n, N, 3)`` each."""
        chain = self._chain_for(q)
        tj = tf[self._dof_frame.to(q.device)]  # (n, N, 4, 4)
        # the joint rotates about its axis after the static offset, so z_j = R_j a_j
        z = torch.einsum("jnab,jb->jna", tj[..., :3, :3], chain.axes)
        return z, tj[..., :3, 3]


class Frames:
    """The frame poses of one FK pass (:meth:`Kinematics.frames`) and what follows
    from them for points on the links. ``q (*batch, n)``; outputs keep ``*batch``."""

    def __init__(self, kin: Kinematics, tf: Tensor, q: Tensor) -> None:
        self.kin, self.tf, self.q = kin, tf, q  # tf (F, N, 4, 4), N = prod(batch)
        self._axes: tuple[Tensor, Tensor] | None = None
        # per point set asked for (kept alive with it): frame indices, positions
        self._placed: dict[int, tuple[LinkPoints, Tensor, Tensor]] = {}

    def _flat_points(self, points: LinkPoints) -> tuple[Tensor, Tensor]:
        """Frame indices ``(P,)`` and base-frame positions ``(P, N, 3)``, computed once
        per point set (positions, then a Jacobian product, reuse them)."""
        hit = self._placed.get(id(points))
        if hit is not None and hit[0] is points:
            return hit[1], hit[2]
        if not isinstance(points, LinkPoints):
            raise TypeError(f"points must be LinkPoints, got {type(points).__name__}")
        fidx = self.kin._frame_index(points.links).to(self.q.device)
        tp_ = self.tf[fidx]  # (P, N, 4, 4)
        pos = torch.einsum("pnab,pb->pna", tp_[..., :3, :3], points.offsets.to(self.q)) \
            + tp_[..., :3, 3]
        self._placed[id(points)] = (points, fidx, pos)
        return fidx, pos

    def _joint_axes(self) -> tuple[Tensor, Tensor]:
        if self._axes is None:
            self._axes = self.kin._axes(self.tf, self.q)
        return self._axes

    def points(self, points: LinkPoints) -> Tensor:
        """Base-frame positions ``(*batch, P, 3)``."""
        _, pos = self._flat_points(points)
        return pos.movedim(0, 1).reshape(*self.q.shape[:-1], len(points), 3)

    def point_jacobians(self, points: LinkPoints) -> tuple[Tensor, Tensor]:
        """Positions ``(*batch, P, 3)`` and position Jacobians ``(*batch, P, 3, n)``."""
        kin, batch = self.kin, self.q.shape[:-1]
        fidx, pos = self._flat_points(points)
        z, o = self._joint_axes()  # (n, N, 3)
        # (1, n, N, 3) x (P, 1, N, 3) -> (P, n, N, 3)
        lin = torch.cross(z.unsqueeze(0).expand(len(points), -1, -1, -1),
                          pos.unsqueeze(1) - o.unsqueeze(0), dim=-1)
        lin = torch.where(kin._revolute.to(self.q.device)[None, :, None, None], lin,
                          z.unsqueeze(0))
        lin = lin * kin._moves.to(self.q.device)[fidx][:, :, None, None].to(lin.dtype)
        # (P, n, N, 3) -> (N, P, 3, n)
        jac = lin.permute(2, 0, 3, 1).reshape(*batch, len(points), 3, kin.n_joints)
        return pos.movedim(0, 1).reshape(*batch, len(points), 3), jac

    def jacobian_transpose(self, points: LinkPoints, forces: Tensor) -> Tensor:
        """``sum_p J_p^T f_p``: forces ``(*batch, P, 3)`` on the points -> ``(*batch, n)``
        joint torques, without forming the Jacobians. For a revolute joint
        ``f . (z x (p - o)) = z . (p x f - o x f)``, so only the sums of ``p x f`` and
        ``f`` over the points each joint moves are needed."""
        kin, batch = self.kin, self.q.shape[:-1]
        fidx, pos = self._flat_points(points)  # (P, N, 3)
        f = forces.reshape(-1, len(points), 3).movedim(1, 0)  # (P, N, 3)
        moves = kin._moves.to(self.q.device)[fidx].to(f.dtype)  # (P, n)
        sum_f = torch.einsum("pj,pnc->jnc", moves, f)  # (n, N, 3)
        sum_m = torch.einsum("pj,pnc->jnc", moves, torch.cross(pos, f, dim=-1))
        z, o = self._joint_axes()
        rev = kin._revolute.to(self.q.device)[:, None]
        tau = torch.where(rev, (z * (sum_m - torch.cross(o, sum_f, dim=-1))).sum(-1),
                          (z * sum_f).sum(-1))  # (n, N)
        return tau.mT.reshape(*batch, kin.n_joints)

"""Forward kinematics and Jacobians of a serial arm on joint trajectories.

:class:`Kinematics` takes a pytorch-kinematics ``SerialChain`` (e.g.
:func:`torchpromp.robots.wam7`) and evaluates, for configurations
``q (*batch, n_joints)`` (typically ``(*B, T, 7)`` trajectories), the flange pose,
the positions of chosen points on the links and their Jacobians. Everything is
batched, differentiable (plain torch operations, so autograd to any order), and
follows the dtype and device of ``q``.

The forward pass is compiled from the chain once (:class:`_Plan`): every joint
frame is rotated so that its axis is its ``z`` axis, the fixed transforms between
joints are multiplied out ahead of time, and each joint then costs one small
matrix product with a constant plus the ``cos``/``sin`` mixing of two columns (no
generic axis-angle matrices, no fixed frames unless asked for). Poses are kept
as their four columns ``(4, 3, N)`` (axes ``x, y, z`` and origin, ``N`` the
flattened batch): each joint's step is one GEMM over the whole batch. The same
batch gives the same bytes on any thread count; the same configuration in a batch
of another size can differ in the last bit (a few 1e-16 m: the BLAS kernels
handle a GEMM's last columns their own way).

Point Jacobians use the geometric formula: a point ``p`` rigidly attached to
link ``f`` moves with revolute joint ``j`` (an ancestor of ``f``, axis ``z_j``
through ``o_j`` in the base frame) as ``dp/dq_j = z_j x (p - o_j)
= z_j x p + o_j x z_j``, and with a prismatic joint as ``z_j``. That is linear in
``(p, 1)``, so the Jacobians of all points are one batched product
``(N, P, 4) @ (N, 4, 3 n)``, written straight into the ``(N, P, 3, n)`` layout.
"""

from __future__ import annotations

import math
from collections import OrderedDict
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


# ------------------------------------------------------------ the compiled chain
def _z_to(axis: Tensor) -> Tensor:
    """A rotation ``(3, 3)`` taking ``e_z`` to the unit vector ``axis`` (the identity
    for ``e_z`` itself, so z-axis joints keep their numbers exactly)."""
    a = axis / axis.norm()
    if bool((a == torch.tensor([0.0, 0.0, 1.0], dtype=a.dtype)).all()):
        return torch.eye(3, dtype=a.dtype)
    helper = torch.tensor([1.0, 0.0, 0.0] if abs(float(a[0])) < 0.9 else [0.0, 1.0, 0.0],
                          dtype=a.dtype)
    x = torch.linalg.cross(helper, a)
    x = x / x.norm()
    return torch.stack([x, torch.linalg.cross(a, x), a], 1)


def _homogeneous(rot: Tensor) -> Tensor:
    m = torch.eye(4, dtype=rot.dtype)
    m[:3, :3] = rot
    return m


# The second half of a joint's step matrix: the columns that cos/sin (revolute) or the
# displacement (prismatic) multiply. Revolute about z: x' = c x + s y, y' = c y - s x;
# prismatic along z: o' = o + d z.
_MIX_REVOLUTE = torch.tensor([[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0],
                              [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
_MIX_PRISMATIC = torch.zeros(4, 4, dtype=torch.float64)
_MIX_PRISMATIC[3, 2] = 1.0


class _Plan:
    """The chain compiled for :class:`Frames`, float64 on the CPU.

    Poses live in *slots*: slot 0 is the base (the identity), slot ``i + 1`` the
    ``i``-th joint frame (in frame order) with its axis turned onto ``z``, so that
    ``T'_i = T'_anchor M_i J_z(q)``. Every frame ``f`` (fixed ones included) is
    ``T_f = T'_slot(f) local_f``.

    Attributes, per joint frame (``J`` of them): ``anchor`` the slot it hangs from,
    ``dof`` its joint's index in ``q``, ``step`` the ``(8, 4)`` matrix
    ``[M^T; mix M^T]`` (on column stacks ``X (4, 3, N)``, ``H = step @ X`` and
    ``X' = H[:4] * C + H[4:] * S`` with ``C, S`` the joint's cos/sin or 1/displacement),
    ``revolute``; ``order`` the joint frame of each joint; per frame ``slot`` and
    ``local (F, 4, 4)``; ``moves (J + 1, n)``: which joints move each slot. The chain
    is read once, at construction.
    """

    def __init__(self, chain: pk.SerialChain, n_joints: int) -> None:
        n_frames = chain._num_frames
        static = chain._static_offsets.detach().to("cpu", torch.float64)
        axes = chain.axes.detach().to("cpu", torch.float64)
        anchor, dof, step, revolute = [], [], [], []
        slot = [0] * n_frames
        local: list[Tensor] = [torch.eye(4, dtype=torch.float64)] * n_frames
        for f in range(n_frames):
            anc = [int(a) for a in chain.parents_indices[f]]
            parent = anc[-2] if len(anc) > 1 else -1
            if parent >= f:
                raise ValueError("the chain's frames must come after their parents")
            # T_f = T_parent S_f J_f(q) = T'_slot(parent) (local_parent S_f) J_f(q)
            pre = static[f] if parent < 0 else local[parent] @ static[f]
            base = 0 if parent < 0 else slot[parent]
            kind = int(chain.joint_type_indices[f])
            if kind == 0:  # fixed: folded into whatever hangs from it
                slot[f], local[f] = base, pre
                continue
            if kind not in (1, 2):
                raise ValueError(f"frame {chain.idx_to_frame[f]!r} has an unsupported "
                                 f"joint type index {kind}")
            j = int(chain.joint_indices[f])
            align = _homogeneous(_z_to(axes[j]))
            m_t = (pre @ align).mT
            mix = _MIX_REVOLUTE if kind == 1 else _MIX_PRISMATIC
            anchor.append(base)
            dof.append(j)
            step.append(torch.cat([m_t, mix @ m_t]))
            revolute.append(kind == 1)
            slot[f], local[f] = len(anchor), align.mT
        if sorted(dof) != list(range(n_joints)):
            raise ValueError("every joint of the chain must drive exactly one frame")
        self.anchor, self.dof, self.revolute = anchor, dof, revolute
        self.order = [dof.index(j) for j in range(n_joints)]  # joint -> its joint frame
        self.step = step  # per joint frame (8, 4)
        self.slot = slot
        self.local = torch.stack(local)
        moves = torch.zeros(len(anchor) + 1, n_joints, dtype=torch.bool)
        for i, (a, j) in enumerate(zip(anchor, dof, strict=True)):
            moves[i + 1] = moves[a]
            moves[i + 1, j] = True
        self.moves = moves


@dataclass(frozen=True)
class _Consts:
    """A :class:`_Plan`'s tensors in one dtype/device."""

    step: list[Tensor]  # per joint frame: (8, 4), or, hung on the base, (2, 4, 3, 1) halves
    base: Tensor  # (4, 3, 1): the base slot's columns (identity rotation, zero origin)
    revolute: Tensor  # (n,) bool, by joint index
    all_revolute: bool
    b_rows: Tensor  # (12,) long: B's rows (k, c) from (0, z, -z, w), see point_jacobians


@dataclass(frozen=True)
class _Placement:
    """How a point set (or a set of frames) is read off the slots: rows
    ``mat (R, 4 A) @ stack(X[slots]) (4 A, 3 N)``; ``mask (P, 3 n)`` zeroes the
    Jacobian columns of joints that do not move a point (None: all move all)."""

    slots: tuple[int, ...]
    mat: Tensor
    mask: Tensor | None
    moves: Tensor  # (P, n) bool


class Kinematics:
    """Batched forward kinematics of a pytorch-kinematics ``SerialChain``.

    Parameters
    ----------
    chain:
        The arm (a ``SerialChain``, or a ``Kinematics`` whose chain is shared); its end
        frame is the flange. Build it in float64 for float64 work
        (a float32 chain is refused for float64 inputs: its offsets are already
        rounded). pytorch-kinematics parses the chain; the forward pass is this
        class's own (:class:`_Plan`).
    enforce_limits:
        Default for every method's ``enforce_limits``: raise ValueError for
        configurations outside the chain's joint limits (by more than ``limit_tol``).
    limit_tol:
        Slack on the limits, radians (or metres for prismatic joints).
    analytical_grad:
        Kept for compatibility, no effect: the forward pass is plain torch
        operations, differentiated by autograd (second derivatives included).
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
        self.joint_names: list[str] = list(chain.get_joint_parameter_names())
        self.n_joints = len(self.joint_names)
        self.frame_names: list[str] = [chain.idx_to_frame[i] for i in range(chain._num_frames)]
        self.end_frame = self.frame_names[chain._serial_eef_frame_idx]
        lo, hi = chain.get_joint_limits()
        self.lower = torch.tensor(lo, dtype=torch.float64)
        self.upper = torch.tensor(hi, dtype=torch.float64)
        self._plan = _Plan(chain, self.n_joints)
        self._consts: dict[tuple[torch.dtype, torch.device], _Consts] = {}
        # placements of the point sets and frame lists asked for, most recent last
        self._placements: OrderedDict[tuple, tuple[object, _Placement]] = OrderedDict()
        self._end = LinkPoints.origins(self.end_frame)

    def get_joint_limits(self) -> tuple[list[float], list[float]]:
        """The chain's joint limits ``(lower, upper)``, as ``SerialChain`` gives them."""
        return self.chain.get_joint_limits()

    def __repr__(self) -> str:
        return (f"Kinematics(n_joints={self.n_joints}, end_frame={self.end_frame!r}, "
                f"dtype={self.chain.dtype})")

    # ------------------------------------------------------------------ inputs
    def _consts_for(self, q: Tensor) -> _Consts:
        key = (q.dtype, q.device)
        c = self._consts.get(key)
        if c is None:
            if torch.finfo(q.dtype).bits > torch.finfo(self.chain.dtype).bits:
                raise TypeError(
                    f"q has dtype {q.dtype} but the chain was built in {self.chain.dtype}; "
                    f"build the chain in {q.dtype} (e.g. tp.robots.wam7(dtype={q.dtype}))")
            plan = self._plan
            base = torch.zeros(4, 3, 1, dtype=torch.float64)
            base[:3, :, 0] = torch.eye(3, dtype=torch.float64)
            rev = torch.tensor([plan.revolute[i] for i in plan.order], dtype=torch.bool)
            # a joint frame hung on the base has a constant step product
            step = [(m @ base.reshape(4, 3)).reshape(2, 4, 3, 1) if a == 0 else m
                    for m, a in zip(plan.step, plan.anchor, strict=True)]
            # (0, zx, zy, zz, -zx, -zy, -zz, wx, wy, wz) -> [0, zz, -zy; -zz, 0, zx;
            # zy, -zx, 0; wx, wy, wz]
            b_rows = torch.tensor([0, 3, 5, 6, 0, 1, 2, 4, 0, 7, 8, 9], device=q.device)
            c = _Consts([m.to(q.device, q.dtype) for m in step], base.to(q.device, q.dtype),
                        rev.to(q.device), bool(rev.all()), b_rows)
            self._consts[key] = c
        return c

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

    def _frame_index(self, links: Sequence[str]) -> list[int]:
        unknown = [n for n in links if n not in self.frame_names]
        if unknown:
            raise ValueError(f"unknown link name(s) {unknown}; the chain's links are "
                             f"{self.frame_names}")
        return [self.frame_names.index(n) for n in links]

    def _placement(self, what: LinkPoints | tuple[str, ...], q: Tensor) -> _Placement:
        """The placement of a point set (one row per point) or of a tuple of frame
        names (four rows per frame: its columns), in ``q``'s dtype/device; cached
        per object (points) or per names (frames)."""
        is_points = isinstance(what, LinkPoints)
        key = (id(what) if is_points else what, q.dtype, q.device)
        hit = self._placements.get(key)
        # a point set is known by its identity (kept alive here), frame names by value
        if hit is not None and (hit[0] is what or not is_points):
            self._placements.move_to_end(key)
            return hit[1]
        if is_points:
            frames = self._frame_index(what.links)
            off = torch.cat([what.offsets.detach().to("cpu", torch.float64),
                             torch.ones(len(what), 1, dtype=torch.float64)], 1)
            # (P, 4): the point in its slot's columns
            rows = torch.einsum("pab,pb->pa", self._plan.local[frames], off)[:, None]
        else:
            frames = self._frame_index(what)
            rows = self._plan.local[frames].mT  # (L, 4, 4): frame columns from slot columns
        slot = [self._plan.slot[f] for f in frames]
        slots = tuple(sorted(set(slot)))
        per = rows.shape[1]
        mat = torch.zeros(len(frames), per, len(slots), 4, dtype=torch.float64)
        mat[torch.arange(len(frames)), :, torch.tensor([slots.index(s) for s in slot])] = rows
        moves = self._plan.moves[slot]  # (P, n)
        mask = None if bool(moves.all()) else moves.repeat(1, 3).to(q.device, q.dtype)
        pl = _Placement(slots, mat.reshape(len(frames) * per, -1).to(q.device, q.dtype), mask,
                        moves.to(q.device))
        self._placements[key] = (what, pl)
        if len(self._placements) > 32:
            self._placements.popitem(last=False)
        return pl

    # ------------------------------------------------------------------ poses
    def frame_poses(self, q: Tensor, links: Sequence[str] | None = None,
                    enforce_limits: bool | None = None) -> Tensor:
        """Base-frame poses of link frames: ``q (*batch, n)`` -> ``(*batch, L, 4, 4)``
        (all frames of the chain, root first, when ``links`` is None)."""
        return self.frames(q, enforce_limits).poses(links)

    def flange_pose(self, q: Tensor, enforce_limits: bool | None = None) -> Tensor:
        """End-frame pose ``(*batch, 4, 4)`` of ``q (*batch, n)``."""
        return self.frame_poses(q, [self.end_frame], enforce_limits)[..., 0, :, :]

    def flange_position(self, q: Tensor, enforce_limits: bool | None = None) -> Tensor:
        """End-frame position ``(*batch, 3)``."""
        return self.points(q, self._end, enforce_limits)[..., 0, :]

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
        fr = self.frames(q, enforce_limits)
        _, lin = fr.point_jacobians(self._end)  # (*batch, 1, 3, n)
        pl = self._placement(self._end, fr.q)
        z, _ = fr._axes()  # (n, 3, N)
        ang = z * (fr.consts.revolute & pl.moves[0]).to(z.dtype)[:, None, None]
        ang = ang.permute(2, 1, 0).reshape(*fr.batch, 3, self.n_joints)
        jac = torch.cat([lin[..., 0, :, :], ang], -2)
        if return_pose:
            return jac, fr.poses([self.end_frame])[..., 0, :, :]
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
        return Frames(self, q)


class Frames:
    """The joint frames of one FK pass (:meth:`Kinematics.frames`) and what follows
    from them for points on the links. ``q (*batch, n)``; outputs keep ``*batch``."""

    def __init__(self, kin: Kinematics, q: Tensor) -> None:
        self.kin, self.q, self.batch = kin, q, q.shape[:-1]
        self.n = math.prod(self.batch)
        self.consts = kin._consts_for(q)
        self._x = self._forward(q.reshape(self.n, kin.n_joints))  # slot -> (4, 3, N)
        self._zo: tuple[Tensor, Tensor] | None = None
        self._placed: dict[int, tuple[LinkPoints, Tensor]] = {}  # positions (P, 3, N)

    def _forward(self, q: Tensor) -> list[Tensor]:
        """Column stacks ``(4, 3, N)`` of the base and every joint frame (axis on z)."""
        plan, c = self.kin._plan, self.consts
        qt = q.mT.contiguous()  # (n, N)
        cos, sin = torch.cos(qt), torch.sin(qt)
        one, zero = torch.ones_like(cos), torch.zeros_like(cos)
        if c.all_revolute:
            mix = torch.stack([cos, cos, one, one, sin, sin, zero, zero], 1)
        else:
            rev = c.revolute[:, None]
            cr, sr = torch.where(rev, cos, one), torch.where(rev, sin, zero)
            mix = torch.stack([cr, cr, one, one, sr, sr, zero, torch.where(rev, zero, qt)], 1)
        # per joint, the multipliers of the step's two halves: (2, 4, 1, N) each
        mix = mix.reshape(qt.shape[0], 2, 4, 1, qt.shape[1]).unbind(0)
        x = [c.base]
        for step, a, j in zip(c.step, plan.anchor, plan.dof, strict=True):
            if a == 0:  # a constant product: broadcast it
                h = step * mix[j]
            else:
                n = x[a].shape[-1]
                h = (step @ x[a].reshape(4, 3 * n)).reshape(2, 4, 3, n)
                h.mul_(mix[j])
            x.append(h[0] + h[1])
        return x  # the base stays (4, 3, 1): what hangs from it broadcasts

    def _gather(self, pl: _Placement, rows_last: bool = False) -> Tensor:
        """``pl.mat @ stack(X[slots])`` -> ``(R, 3, N)``, or ``(3, N, R)`` with
        ``rows_last`` (the same products, laid out for per-configuration matrices)."""
        n = self.n
        xs = [self._x[s].expand(4, 3, n) for s in pl.slots]
        stack = (xs[0] if len(xs) == 1 else torch.cat(xs)).reshape(4 * len(xs), 3 * n)
        rows = pl.mat.shape[0]
        if rows_last:
            return (stack.mT @ pl.mat.mT).reshape(3, n, rows)
        return (pl.mat @ stack).reshape(rows, 3, n)

    def _axes(self) -> tuple[Tensor, Tensor]:
        """Joint axes ``z_j`` and origins ``o_j`` in the base frame, ``(n, 3, N)`` each,
        by joint index."""
        if self._zo is None:
            zo = torch.stack([self._x[i + 1][2:] for i in self.kin._plan.order])  # (n, 2, 3, N)
            self._zo = (zo[:, 0], zo[:, 1])
        return self._zo

    def _positions(self, points: LinkPoints) -> tuple[_Placement, Tensor]:
        """The placement and base-frame positions ``(P, 3, N)``, computed once per point
        set (positions, then a Jacobian product, reuse them)."""
        if not isinstance(points, LinkPoints):
            raise TypeError(f"points must be LinkPoints, got {type(points).__name__}")
        pl = self.kin._placement(points, self.q)
        hit = self._placed.get(id(points))
        if hit is not None and hit[0] is points:
            return pl, hit[1]
        pos = self._gather(pl)
        self._placed[id(points)] = (points, pos)
        return pl, pos

    def poses(self, links: Sequence[str] | None = None) -> Tensor:
        """Base-frame poses ``(*batch, L, 4, 4)`` of the named frames (all, root first,
        when None)."""
        names = tuple(self.kin.frame_names if links is None else links)
        cols = self._gather(self.kin._placement(names, self.q), rows_last=True)
        n = cols.shape[1]
        top = cols.reshape(3, n, len(names), 4).permute(1, 2, 0, 3)  # (N, L, 3, 4)
        bottom = torch.zeros(4, dtype=cols.dtype, device=cols.device)
        bottom[3] = 1.0
        tf = torch.cat([top, bottom.expand(n, len(names), 1, 4)], -2)
        return tf.reshape(*self.batch, len(names), 4, 4)

    def points(self, points: LinkPoints) -> Tensor:
        """Base-frame positions ``(*batch, P, 3)``."""
        _, pos = self._positions(points)
        return pos.permute(2, 0, 1).reshape(*self.batch, len(points), 3)

    def point_jacobians(self, points: LinkPoints) -> tuple[Tensor, Tensor]:
        """Positions ``(*batch, P, 3)`` and position Jacobians ``(*batch, P, 3, n)``."""
        n_j, c = self.kin.n_joints, self.consts
        pl, pos = self._positions(points)
        n_p, n = pos.shape[0], pos.shape[-1]
        ones = torch.ones(n, n_p, 1, dtype=pos.dtype, device=pos.device)
        xh = torch.cat([pos.permute(2, 0, 1), ones], -1)  # (N, P, 4): (x, y, z, 1)
        z, o = self._axes()
        w = torch.linalg.cross(o, z, dim=1)  # (n, 3, N)
        if not c.all_revolute:  # a prismatic joint moves every point by z: no z x p
            rev = c.revolute[:, None, None]
            w = torch.where(rev, w, z)
            z = z * rev.to(z.dtype)
        # (N, 4, 3 n): row k multiplies (x, y, z, 1)[k], column (c, j) is J[c, j]; rows
        # 0-2 are z x (the skew matrix of z, transposed), row 3 is w
        parts = torch.cat([torch.zeros_like(z[:, :1]), z, -z, w], 1)  # (n, 10, N)
        b = parts.index_select(1, c.b_rows).permute(2, 1, 0).reshape(n, 4, 3 * n_j)
        jac = torch.bmm(xh, b)  # (N, P, 3 n)
        if pl.mask is not None:
            jac.mul_(pl.mask)
        return (xh[..., :3].reshape(*self.batch, n_p, 3),
                jac.reshape(*self.batch, n_p, 3, n_j))

    def jacobian_transpose(self, points: LinkPoints, forces: Tensor) -> Tensor:
        """``sum_p J_p^T f_p``: forces ``(*batch, P, 3)`` on the points -> ``(*batch, n)``
        joint torques, without forming the Jacobians. For a revolute joint
        ``f . (z x (p - o)) = z . (p x f - o x f)``, so only the sums of ``p x f`` and
        ``f`` over the points each joint moves are needed."""
        pl, pos = self._positions(points)  # (P, 3, N)
        f = forces.reshape(self.n, len(points), 3).permute(1, 2, 0)  # (P, 3, N)
        moves = pl.moves.to(f.dtype)  # (P, n)
        sum_f = torch.einsum("pj,pcn->jcn", moves, f)  # (n, 3, N)
        sum_m = torch.einsum("pj,pcn->jcn", moves, torch.linalg.cross(pos, f, dim=1))
        z, o = self._axes()
        rev = self.consts.revolute[:, None]
        tau = torch.where(rev, (z * (sum_m - torch.linalg.cross(o, sum_f, dim=1))).sum(1),
                          (z * sum_f).sum(1))  # (n, N)
        return tau.mT.reshape(*self.batch, self.kin.n_joints)

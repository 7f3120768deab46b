"""Vectorised ROS 2 CDR (little-endian) encoders of the per-frame messages a recording
carries: ``sensor_msgs/msg/JointState`` and ``tf2_msgs/msg/TFMessage``.

Each message type has a fixed layout once its names are fixed (joint names; parent
and child frame names), so one byte template is built once and ``T`` messages are
that template repeated with the numbers written at fixed offsets: one numpy pass per
trajectory (mcap-ros2-support's per-message encoder costs ~20 us a message; the
tests decode these bytes with it).
"""

from __future__ import annotations

import itertools
import struct
from collections.abc import Sequence

import numpy as np

# ROS 2 message definitions (MCAP's ``ros2msg`` schema encoding: the message, then each
# dependency after a line of '=' and ``MSG: package/msg/Type``).
_SEP = "=" * 80
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
JOINT_STATE_MSGDEF = (
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
    f"float64[] effort\n{_SEP}\n{_HEADER}{_SEP}\n{_TIME}")
TF_MESSAGE_MSGDEF = (
    f"geometry_msgs/TransformStamped[] transforms\n{_SEP}\n"
    "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
    f"geometry_msgs/Transform transform\n{_SEP}\n{_HEADER}{_SEP}\n{_TIME}{_SEP}\n"
    "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n"
    f"{_SEP}\nMSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n{_SEP}\n"
    "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n")
_ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR, little-endian


class _Template:
    """A CDR message body with fixed strings, built field by field; ``mark`` records
    the offset (from the message start, header included) of a numeric field left zero."""

    def __init__(self) -> None:
        self.body = bytearray()

    def align(self, k: int) -> None:  # CDR aligns each primitive to its size
        self.body.extend(b"\0" * (-len(self.body) % k))

    def u32(self, v: int) -> None:
        self.align(4)
        self.body.extend(struct.pack("<I", v))

    def string(self, s: str) -> None:
        raw = s.encode() + b"\0"
        self.u32(len(raw))
        self.body.extend(raw)

    def mark(self, size: int, align: int) -> int:
        self.align(align)
        at = len(_ENCAPSULATION) + len(self.body)
        self.body.extend(b"\0" * size)
        return at

    def bytes(self) -> np.ndarray:
        return np.frombuffer(_ENCAPSULATION + bytes(self.body), dtype=np.uint8)


def _fill(template: np.ndarray, n: int) -> np.ndarray:
    buf = np.empty((n, template.size), dtype=np.uint8)
    buf[:] = template
    return buf


def _put(buf: np.ndarray, offset: int, values: np.ndarray) -> None:
    """Write ``values (n, k)`` (their little-endian bytes) at ``offset`` of each row."""
    raw = np.ascontiguousarray(values).view(np.uint8).reshape(buf.shape[0], -1)
    buf[:, offset:offset + raw.shape[1]] = raw


def _stamps(stamps_ns: np.ndarray) -> np.ndarray:
    """``(n,)`` int64 ns -> ``(n, 2)`` (sec int32, nanosec uint32) as little-endian u4."""
    out = np.empty((stamps_ns.shape[0], 2), dtype="<u4")
    out[:, 0] = stamps_ns // 1_000_000_000
    out[:, 1] = stamps_ns % 1_000_000_000
    return out


class JointStateEncoder:
    """``sensor_msgs/msg/JointState`` with fixed joint names and empty ``effort``:
    stamp, frame_id, names, position and velocity (float64, 8-aligned)."""

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        self.n_dof = len(names)
        tpl = _Template()
        self._stamp = tpl.mark(8, 4)
        tpl.string(frame_id)
        tpl.u32(len(names))
        for n in names:
            tpl.string(n)
        self._offsets = []
        for _ in range(2):  # position, velocity
            tpl.u32(self.n_dof)
            self._offsets.append(tpl.mark(8 * self.n_dof, 8))
        tpl.u32(0)  # effort: empty
        self._template = tpl.bytes()
        self.size = self._template.size

    def encode(self, stamps_ns: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``stamps_ns (T,) int64``, ``q, qd (T, d) float64`` -> ``(T, size) uint8``, one
        message a row."""
        buf = _fill(self._template, stamps_ns.shape[0])
        _put(buf, self._stamp, _stamps(stamps_ns))
        for off, x in zip(self._offsets, (q, qd), strict=True):
            _put(buf, off, np.asarray(x, dtype="<f8"))
        return buf


class TFMessageEncoder:
    """``tf2_msgs/msg/TFMessage`` of a serial chain: one ``TransformStamped`` per joint,
    ``frames[i-1] -> frames[i]`` (frame_id the parent, child_frame_id the child), as a
    robot_state_publisher publishes a URDF's links."""

    def __init__(self, frames: Sequence[str]) -> None:
        frames = [str(f) for f in frames]
        if len(frames) < 2:
            raise ValueError(f"frames must name a chain of at least two frames, got {frames}")
        self.frames = frames
        tpl = _Template()
        tpl.u32(len(frames) - 1)
        self._stamp, self._pose = [], []
        for parent, child in itertools.pairwise(frames):
            self._stamp.append(tpl.mark(8, 4))
            tpl.string(parent)
            tpl.string(child)
            self._pose.append(tpl.mark(7 * 8, 8))  # translation xyz, rotation xyzw
        self._template = tpl.bytes()
        self.size = self._template.size
        # the byte offsets of each transform's stamp (8) and pose (56), in that order
        self._where = np.concatenate([np.r_[a:a + 8, b:b + 56]
                                      for a, b in zip(self._stamp, self._pose, strict=True)])

    def encode(self, stamps_ns: np.ndarray, rel: np.ndarray) -> np.ndarray:
        """``stamps_ns (T,)``, ``rel (T, F-1, 7)`` each frame in its parent's (translation
        xyz, quaternion xyzw; :func:`relative_transforms`) -> ``(T, size) uint8``, one
        message a row."""
        n, f = rel.shape[:2]
        if f != len(self.frames) - 1 or rel.shape[2] != 7:
            raise ValueError(f"rel must have shape (T, {len(self.frames) - 1}, 7) for the "
                             f"chain {self.frames}, got {rel.shape}")
        # every transform's numbers, stamp then pose, as bytes: one scatter into the rows
        vals = np.empty((n, f, 64), dtype=np.uint8)
        vals[:, :, :8] = _stamps(stamps_ns).view(np.uint8)[:, None]
        vals[:, :, 8:] = np.ascontiguousarray(rel, dtype="<f8").view(np.uint8)
        buf = _fill(self._template, n)
        buf[:, self._where] = vals.reshape(n, -1)
        return buf


def relative_transforms(poses: np.ndarray) -> np.ndarray:
    """Each frame in its parent's: ``poses (*batch, F, 4, 4)`` root-frame poses of a
    serial chain -> ``(*batch, F-1, 7)``: translation xyz and unit quaternion xyzw of
    ``pose[i-1]^-1 pose[i]`` (a rigid inverse: ``R^T``, ``-R^T p``)."""
    r_p, p_p = poses[..., :-1, :3, :3], poses[..., :-1, :3, 3]
    r_c, p_c = poses[..., 1:, :3, :3], poses[..., 1:, :3, 3]
    r_pt = np.swapaxes(r_p, -1, -2)
    rot = r_pt @ r_c
    trans = (r_pt @ (p_c - p_p)[..., None])[..., 0]
    return np.concatenate([trans, quaternion_xyzw(rot)], axis=-1)


class ChainTransforms:
    """Each link of a serial :class:`~torchpromp.robots.Kinematics` chain in its parent's
    frame as a function of ``q``, what ``/tf`` carries: the joint's fixed offset (the
    chain's own, read as its transform at ``q = 0``) times its motion about (along) the
    chain's joint axis, as quaternion products over all frames at once (no forward
    kinematics per frame; the tests hold it against :func:`relative_transforms` of the
    chain's forward kinematics)."""

    def __init__(self, kin) -> None:
        import torch

        chain = kin.chain
        zero = torch.zeros(1, kin.n_joints, dtype=torch.float64)
        base = relative_transforms(kin.frame_poses(zero)[0].numpy())  # (F-1, 7)
        self.frames = list(kin.frame_names)
        self._t0, self._q0 = base[:, :3], base[:, 3:]
        dof = chain.joint_indices[1:].tolist()  # each child frame's joint (-1: fixed)
        kind = chain.joint_type_indices[1:].tolist()  # 0 fixed, 1 revolute, 2 prismatic
        axes = chain.axes.detach().to("cpu", torch.float64).numpy()
        self._rev = [(j, d) for j, (d, k) in enumerate(zip(dof, kind, strict=True)) if k == 1]
        self._pri = [(j, d) for j, (d, k) in enumerate(zip(dof, kind, strict=True)) if k == 2]
        rev_axes = np.array([axes[d] for _, d in self._rev]).reshape(-1, 3)
        self._pri_axes = np.array([axes[d] for _, d in self._pri]).reshape(-1, 3)
        self._rev_frame = [j for j, _ in self._rev]
        self._rev_dof = [d for _, d in self._rev]
        base_rev = self._q0[self._rev_frame]  # (J, 4)
        self._rev_sin = _quat_mul(base_rev, np.concatenate(
            [rev_axes, np.zeros((len(self._rev), 1))], -1))
        self._rev_cos = base_rev

    def relative(self, q: np.ndarray) -> np.ndarray:
        """``q (T, n)`` -> ``(T, F-1, 7)``: translation xyz and quaternion xyzw (``w >= 0``)
        of every frame in its parent's."""
        n = q.shape[0]
        out = np.empty((n, *self._t0.shape[:1], 7))
        out[:, :, :3] = self._t0
        out[:, :, 3:] = self._q0
        if self._rev:
            # q0 (axis sin(h), cos(h)) = sin(h) (q0 (axis, 0)) + cos(h) q0: two constants
            half = q[:, self._rev_dof] / 2  # (T, J)
            quat = (np.sin(half)[..., None] * self._rev_sin
                    + np.cos(half)[..., None] * self._rev_cos)
            out[:, self._rev_frame, 3:] = quat * np.where(quat[..., 3:] < 0, -1.0, 1.0)
        if self._pri:
            j, d = (list(x) for x in zip(*self._pri, strict=True))
            out[:, j, :3] += _quat_rotate(out[:, j, 3:], self._pri_axes * q[:, d][..., None])
        return out


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a b`` of quaternions ``(..., 4)`` xyzw."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], -1)


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectors ``v (..., 3)`` rotated by unit quaternions ``q (..., 4)``."""
    u, w = q[..., :3], q[..., 3:]
    t = 2 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quaternion_xyzw(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(*batch, 4)`` (x, y, z, w; ``w >= 0``) of rotation matrices
    ``(*batch, 3, 3)``: each from the largest of ``1 + trace`` and ``1 + 2 R_ii - trace``
    (Shepperd's choice: no division by a small number)."""
    m = rot
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack([1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr,
                     1 + 2 * m[..., 2, 2] - tr], axis=-1)  # 4 w^2, 4 x^2, 4 y^2, 4 z^2
    k = np.argmax(cand, axis=-1)[..., None]
    s = 2 * np.sqrt(np.take_along_axis(cand, k, -1)[..., 0])  # 4 |component|
    d = {"zy": m[..., 2, 1] - m[..., 1, 2], "xz": m[..., 0, 2] - m[..., 2, 0],
         "yx": m[..., 1, 0] - m[..., 0, 1], "xy": m[..., 0, 1] + m[..., 1, 0],
         "xz+": m[..., 0, 2] + m[..., 2, 0], "yz": m[..., 1, 2] + m[..., 2, 1]}
    # rows: (x, y, z, w) for each choice of the largest component
    by_w = np.stack([d["zy"], d["xz"], d["yx"], s * s / 4], -1)
    by_x = np.stack([s * s / 4, d["xy"], d["xz+"], d["zy"]], -1)
    by_y = np.stack([d["xy"], s * s / 4, d["yz"], d["xz"]], -1)
    by_z = np.stack([d["xz+"], d["yz"], s * s / 4, d["yx"]], -1)
    q = np.take_along_axis(np.stack([by_w, by_x, by_y, by_z], -2), k[..., None], -2)[..., 0, :]
    q = q / s[..., None]
    q = np.where(q[..., 3:4] < 0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)

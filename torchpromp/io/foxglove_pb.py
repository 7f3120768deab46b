"""Foxglove's protobuf messages of the recording's views, encoded from whole arrays:
``foxglove.PosesInFrame`` (``/ee_path``) and ``foxglove.SceneUpdate`` (``/scene``:
obstacles as spheres or vertical cylinders, the tube as a line and ellipsoids).

Protobuf's wire format is a key per field (field number << 3 | wire type) and its value:
a varint, 8 little-endian bytes (a double) or a length-prefixed payload (a string, a
message). A message whose fields are all written (defaults included, which every
parser accepts) has a fixed size, so the T poses of a path, or the points of a line,
are one byte template repeated with the doubles written at fixed offsets, one numpy
pass for all of them (what :mod:`torchpromp.io.cdr` does for CDR). The schemas are
Foxglove's own (:mod:`torchpromp.io.foxglove_descriptors`); the tests decode these
bytes with Foxglove's published classes.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

_VARINT, _FIXED64, _BYTES = 0, 1, 2


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _key(num: int, wire: int) -> bytes:
    return _varint(num << 3 | wire)


def _field(num: int, payload: bytes) -> bytes:
    """A length-delimited field: a message or a string."""
    return _key(num, _BYTES) + _varint(len(payload)) + payload


def _string(num: int, s: str) -> bytes:
    return _field(num, s.encode())


def _int(num: int, v: int) -> bytes:
    return _key(num, _VARINT) + _varint(v)


def _time(num: int, ns: int) -> bytes:
    """A ``google.protobuf.Timestamp`` (or ``Duration``) of ``ns`` >= 0 nanoseconds."""
    return _field(num, _int(1, ns // 1_000_000_000) + _int(2, ns % 1_000_000_000))


class _Tpl:
    """Message bytes with named double slots at known offsets (``slots[name]``)."""

    def __init__(self, data: bytes = b"", slots: dict[str, int] | None = None) -> None:
        self.data, self.slots = data, dict(slots or {})

    def __add__(self, other: _Tpl) -> _Tpl:
        return _Tpl(self.data + other.data,
                    {**self.slots, **{k: v + len(self.data) for k, v in other.slots.items()}})

    def field(self, num: int) -> _Tpl:
        """This message as field ``num`` of another."""
        head = _key(num, _BYTES) + _varint(len(self.data))
        return _Tpl(head + self.data, {k: v + len(head) for k, v in self.slots.items()})

    def repeat(self, values: dict[str, np.ndarray]) -> bytes:
        """``n`` copies with each slot's ``values[name] (n,)`` written in."""
        n = len(next(iter(values.values())))
        buf = np.empty((n, len(self.data)), dtype=np.uint8)
        buf[:] = np.frombuffer(self.data, dtype=np.uint8)
        for name, v in values.items():
            at = self.slots[name]
            buf[:, at:at + 8] = np.ascontiguousarray(v, dtype="<f8").view(np.uint8).reshape(n, 8)
        return buf.tobytes()


def _double(num: int, value: float = 0.0, slot: str | None = None) -> _Tpl:
    key = _key(num, _FIXED64)
    return _Tpl(key + struct.pack("<d", value), {slot: len(key)} if slot else None)


def _message(*fields: _Tpl) -> _Tpl:
    out = _Tpl()
    for f in fields:
        out = out + f
    return out


def _xyz(prefix: str | None, values: Sequence[float] = (0.0, 0.0, 0.0)) -> _Tpl:
    """A ``Vector3`` / ``Point3``: slots ``prefix + "x"``, ... (constants without one)."""
    return _message(*(_double(i + 1, v, None if prefix is None else prefix + c)
                      for i, (c, v) in enumerate(zip("xyz", values, strict=True))))


def _pose(prefix: str | None) -> _Tpl:
    """A ``Pose`` with its position in slots, the identity orientation."""
    quat = _message(*(_double(i + 1, v) for i, v in enumerate((0.0, 0.0, 0.0, 1.0))))
    return _message(_xyz(prefix).field(1), quat.field(2))


def _color(rgba: Sequence[float]) -> _Tpl:
    return _message(*(_double(i + 1, v) for i, v in enumerate(rgba)))


# ----------------------------------------------------------------- PosesInFrame
_POSE_ELEMENT = _pose("").field(3)  # PosesInFrame.poses


def poses_in_frame(stamp_ns: int, frame_id: str, points: np.ndarray) -> bytes:
    """``foxglove.PosesInFrame``: ``points (T, 3)`` as poses (identity orientation)."""
    poses = _POSE_ELEMENT.repeat({c: points[:, i] for i, c in enumerate("xyz")}) \
        if len(points) else b""
    return _time(1, stamp_ns) + _string(2, frame_id) + poses


# ------------------------------------------------------------------ SceneUpdate
def _sphere(rgba: Sequence[float]) -> _Tpl:  # SceneEntity.spheres
    return _message(_pose("").field(1), _xyz("s").field(2), _color(rgba).field(3)).field(9)


def _cylinder(rgba: Sequence[float]) -> _Tpl:  # SceneEntity.cylinders
    return _message(_pose("").field(1), _xyz("s").field(2), _double(3, 1.0), _double(4, 1.0),
                    _color(rgba).field(5)).field(10)


_POINT_ELEMENT = _xyz("").field(5)  # LinePrimitive.points


class SceneEncoder:
    """``foxglove.SceneUpdate`` messages of one recording: a deletion of everything
    before (each trajectory's scene replaces the previous one's), then entities
    carrying the trajectory's index as metadata, each made of spheres, cylinders and
    at most one line strip (``rgba`` colours per kind)."""

    def __init__(self, frame_id: str, obstacle_rgba: Sequence[float],
                 tube_rgba: Sequence[float], line_rgba: Sequence[float],
                 line_thickness: float) -> None:
        self.frame_id = frame_id
        self._sphere = {"obstacles": _sphere(obstacle_rgba), "tube": _sphere(tube_rgba)}
        self._cylinder = _cylinder(obstacle_rgba)
        # LinePrimitive: LINE_STRIP, identity pose, thickness, not scale-invariant; the
        # points go between this and the colour
        self._line_head = (_int(1, 0) + _pose(None).field(2).data
                           + _double(3, line_thickness).data + _int(4, 0))
        self._line_color = _color(line_rgba).field(6).data

    def encode(self, stamp_ns: int, index: int,
               entities: Sequence[tuple[str, dict[str, np.ndarray]]]) -> bytes:
        """One message: ``entities`` are ``(id, parts)`` with parts ``"spheres"`` /
        ``"cylinders"`` ``(n, 6)`` (centre xyz, size xyz; ids ``"obstacles"`` or
        ``"tube"`` pick the colour) and ``"line" (n, 3)``, each optional."""
        stamp = _time(1, stamp_ns)
        out = [_field(1, stamp + _int(2, 1) + _string(3, ""))]  # SceneEntityDeletion ALL
        head = (stamp + _string(2, self.frame_id))
        meta = _field(6, _string(1, "trajectory") + _string(2, str(index)))
        for eid, parts in entities:
            body = [head, _string(3, eid), _field(4, b""), _int(5, 0), meta]
            for kind, tpl in (("spheres", self._sphere.get(eid, self._sphere["obstacles"])),
                              ("cylinders", self._cylinder)):
                x = parts.get(kind)
                if x is not None and len(x):
                    body.append(tpl.repeat({**{c: x[:, i] for i, c in enumerate("xyz")},
                                            **{"s" + c: x[:, 3 + i]
                                               for i, c in enumerate("xyz")}}))
            line = parts.get("line")
            if line is not None and len(line):
                points = _POINT_ELEMENT.repeat({c: line[:, i] for i, c in enumerate("xyz")})
                body.append(_field(11, self._line_head + points + self._line_color))
            out.append(_field(2, b"".join(body)))
        return b"".join(out)

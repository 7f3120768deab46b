"""MCAP recording and replay of generated trajectories (DESIGN.md section 7).

One MCAP file per generation run; every trajectory becomes one chunk, with messages on

- ``/joint_states``: ``sensor_msgs/msg/JointState`` (ROS 2 ``ros2msg`` schema, CDR), one
  message per time step: what Foxglove's URDF layer and ROS tools play;
- ``/ee_path``: ``foxglove.PosesInFrame`` (JSON Schema), the end-effector path;
- ``/scene``: ``foxglove.SceneUpdate`` (JSON Schema), obstacles as spheres and the mean
  +/- 2 sigma tube as a line with ellipsoids;
- ``/torchpromp/primitive``: ``torchpromp.Primitive`` (JSON Schema), each distinct
  primitive once (weight mean and covariance, basis, duration, noise), in the chunk of
  the first trajectory that follows it;
- ``/torchpromp/trajectory``: ``torchpromp.Trajectory`` (JSON Schema), the exact tensors
  of the trajectory and its context; written last, so its presence commits the chunk.

Exact tensors are JSON objects ``{"dtype": "float64", "shape": [T, d], "data": <base64>}``
whose data is the tensor's little-endian bytes, so float64 (and float32) values come
back bit-identical. Two metadata records describe the run: ``torchpromp.run`` (the
caller's strings: recipe, seed, ...) and ``torchpromp.format`` (library and format
versions, compression). Nothing wall-clock enters the file: log times are derived from
the trajectory index and the trajectory's own times (trajectories are laid end to end on
one timeline with a fixed gap), so the same content gives a byte-identical file.

Crash safety: each :meth:`Recorder.write_trajectory` ends its chunk and flushes the file,
so a killed writer loses at most the trajectory in progress. Such a file has no footer;
:func:`read_recording` refuses it and :func:`recover_recording` scans it in file order,
keeps every trajectory whose commit record arrived intact (chunk CRCs checked), and can
rewrite it as a valid, indexed file (byte-identical to what a clean run that stopped
there would have written).
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import math
import os
import struct
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import lz4.frame
import numpy as np
import torch
import zstandard
from mcap import __version__ as _mcap_version
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, Footer, Header, Message, Metadata
from mcap.records import Schema as McapSchema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer
from torch import Tensor

from .basis import GaussianBasis
from .promp import ProMP

__all__ = [
    "PrimitiveRecord",
    "Recorder",
    "Recording",
    "RecordingError",
    "TrajectoryRecord",
    "iter_joint_states",
    "read_recording",
    "recover_recording",
    "summarize",
]

FORMAT_VERSION = "1"
MCAP_MAGIC = b"\x89MCAP0\r\n"

TOPIC_JOINT_STATES = "/joint_states"
TOPIC_EE_PATH = "/ee_path"
TOPIC_SCENE = "/scene"
TOPIC_ROBOT_DESCRIPTION = "/robot_description"
TOPIC_PRIMITIVE = "/torchpromp/primitive"
TOPIC_TRAJECTORY = "/torchpromp/trajectory"

_COMPRESSION = {None: CompressionType.NONE, "none": CompressionType.NONE,
                "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
_CHUNK_COMPRESSION = {"": None, "lz4": "lz4", "zstd": "zstd"}
# Chunks end only where a trajectory ends (Recorder flushes), never by size.
_NO_AUTO_CHUNK = 1 << 62


class RecordingError(ValueError):
    """A file that is not a (readable) torchpromp MCAP recording."""


# ---------------------------------------------------------------------------- schemas
# ROS 2 message definition of sensor_msgs/msg/JointState with its dependencies, in the
# concatenated form MCAP's ``ros2msg`` schema encoding uses.
JOINT_STATE_MSGDEF = """std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def _obj(title: str | None, props: dict, required: Sequence[str] | None = None) -> dict:
    out: dict[str, Any] = {"type": "object", "properties": props,
                           "required": list(props) if required is None else list(required)}
    if title:
        out = {"title": title, **out}
    return out


def _num() -> dict:
    return {"type": "number"}


def _xyz(title: str) -> dict:
    return _obj(title, {"x": _num(), "y": _num(), "z": _num()})


_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0},
    "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration", "properties": {
    "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_QUAT = _obj("foxglove.Quaternion", {"x": _num(), "y": _num(), "z": _num(), "w": _num()})
_POSE = _obj("foxglove.Pose", {"position": _xyz("foxglove.Vector3"), "orientation": _QUAT})
_COLOR = _obj("foxglove.Color", {"r": _num(), "g": _num(), "b": _num(), "a": _num()})


def _poses_in_frame_schema() -> dict:
    """JSON Schema of ``foxglove.PosesInFrame`` (field names and types as Foxglove's)."""
    return {"title": "foxglove.PosesInFrame",
            **_obj(None, {"timestamp": _TIME, "frame_id": {"type": "string"},
                          "poses": {"type": "array", "items": _POSE}})}


def _scene_update_schema() -> dict:
    """JSON Schema of ``foxglove.SceneUpdate``: Foxglove's fields; the primitive kinds this
    recorder writes (spheres, lines) are spelled out, the others are declared arrays."""
    sphere = _obj("foxglove.SpherePrimitive", {"pose": _POSE, "size": _xyz("foxglove.Vector3"),
                                               "color": _COLOR})
    line = _obj("foxglove.LinePrimitive", {
        "type": {"title": "foxglove.LineType", "oneOf": [
            {"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1},
            {"title": "LINE_LIST", "const": 2}]},
        "pose": _POSE, "thickness": _num(), "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _xyz("foxglove.Point3")},
        "color": _COLOR, "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}})
    other = {"type": "array", "items": {"type": "object"}}
    entity = _obj("foxglove.SceneEntity", {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
        "lifetime": _DURATION, "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": _obj("foxglove.KeyValuePair", {
            "key": {"type": "string"}, "value": {"type": "string"}})},
        "arrows": other, "cubes": other, "spheres": {"type": "array", "items": sphere},
        "cylinders": other, "lines": {"type": "array", "items": line},
        "triangles": other, "texts": other, "models": other})
    deletion = _obj("foxglove.SceneEntityDeletion", {
        "timestamp": _TIME,
        "type": {"title": "foxglove.SceneEntityDeletionType", "oneOf": [
            {"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]},
        "id": {"type": "string"}})
    return {"title": "foxglove.SceneUpdate",
            **_obj(None, {"deletions": {"type": "array", "items": deletion},
                          "entities": {"type": "array", "items": entity}})}


_TENSOR_SCHEMA = {
    "type": "object",
    "description": "A tensor: little-endian bytes of a C-contiguous array, base64-encoded.",
    "properties": {
        "dtype": {"enum": ["float64", "float32", "int64", "int32", "bool"]},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "data": {"type": "string", "contentEncoding": "base64"}},
    "required": ["dtype", "shape", "data"]}
_OPT_TENSOR = {"oneOf": [{"$ref": "#/$defs/tensor"}, {"type": "null"}]}


def _primitive_schema() -> dict:
    return {
        "title": "torchpromp.Primitive",
        "description": "A ProMP: Gaussian over DoF-major basis weights (paper Eq. 1-3).",
        "$defs": {"tensor": _TENSOR_SCHEMA},
        **_obj(None, {
            "id": {"type": "string", "description": "content hash, referenced by trajectories"},
            "name": {"type": ["string", "null"]},
            "n_dof": {"type": "integer"}, "n_basis": {"type": "integer"},
            "mean": {"$ref": "#/$defs/tensor", "description": "weight mean (n,)"},
            "cov": {"$ref": "#/$defs/tensor", "description": "weight covariance (n, n)"},
            "centers": {"$ref": "#/$defs/tensor", "description": "basis centres (Nf,)"},
            "width": {"$ref": "#/$defs/tensor", "description": "basis variance h ()"},
            "duration": {"$ref": "#/$defs/tensor", "description": "duration ()"},
            "noise_cov": {**_OPT_TENSOR, "description": "observation noise (d, d) or null"}}),
    }


def _trajectory_schema() -> dict:
    return {
        "title": "torchpromp.Trajectory",
        "description": "One generated trajectory with its context, exact tensors.",
        "$defs": {"tensor": _TENSOR_SCHEMA},
        **_obj(None, {
            "index": {"type": "integer"},
            "start_ns": {"type": "integer", "description": "log time of its first step"},
            "primitive": {"type": ["string", "null"]},
            "status": {"type": "string"},
            "t": {"$ref": "#/$defs/tensor", "description": "times (T,)"},
            "q": {"$ref": "#/$defs/tensor", "description": "joint positions (T, d)"},
            "qd": {"$ref": "#/$defs/tensor", "description": "joint velocities (T, d)"},
            "weights": _OPT_TENSOR,
            "mean": {**_OPT_TENSOR, "description": "weight mean (n,) of its distribution"},
            "cov_factor": {**_OPT_TENSOR, "description": "V (n, r): cov = primitive cov - V V^T"},
            "context": {"type": "object", "additionalProperties": {"$ref": "#/$defs/tensor"}},
            "obstacles": _OPT_TENSOR, "obstacle_radii": _OPT_TENSOR,
            "ee_path": _OPT_TENSOR, "tube_mean": _OPT_TENSOR, "tube_std": _OPT_TENSOR,
            "info": {"type": "object"}}),
    }


def _json_bytes(obj: Any) -> bytes:
    # sort_keys: the bytes must not depend on the caller's dict order (determinism).
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


# ---------------------------------------------------------------------------- tensors
_DTYPE_NAMES = {torch.float64: "float64", torch.float32: "float32", torch.int64: "int64",
                torch.int32: "int32", torch.bool: "bool"}
_NP_DTYPES = {"float64": "<f8", "float32": "<f4", "int64": "<i8", "int32": "<i4", "bool": "|b1"}


def _as_tensor(x: Any, name: str) -> Tensor:
    if isinstance(x, Tensor):
        t = x.detach()
    else:
        try:
            t = torch.from_numpy(np.array(x))  # python floats -> float64, ints -> int64
        except (TypeError, ValueError) as e:
            raise TypeError(f"{name} must be a tensor or array-like, got {type(x).__name__}") from e
    if t.dtype not in _DTYPE_NAMES:
        raise TypeError(f"{name} has dtype {t.dtype}; expected one of "
                        f"{', '.join(map(str, _DTYPE_NAMES))}")
    return t.to("cpu")


def _encode_tensor(x: Tensor) -> dict:
    """Tensor -> ``{"dtype", "shape", "data": base64 of little-endian bytes}`` (exact)."""
    name = _DTYPE_NAMES[x.dtype]
    arr = np.ascontiguousarray(x.numpy(), dtype=_NP_DTYPES[name])
    return {"dtype": name, "shape": list(x.shape),
            "data": base64.b64encode(arr.tobytes()).decode("ascii")}


def _decode_tensor(obj: Any, name: str) -> Tensor:
    try:
        dtype, shape, data = obj["dtype"], [int(s) for s in obj["shape"]], obj["data"]
        arr = np.frombuffer(base64.b64decode(data, validate=True), dtype=_NP_DTYPES[dtype])
        arr = arr.reshape(shape)
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(f"malformed tensor {name!r} in recording: {e}") from None
    return torch.from_numpy(arr.astype(arr.dtype.newbyteorder("="), copy=True))


def _opt(x: Tensor | None) -> dict | None:
    return None if x is None else _encode_tensor(x)


def _opt_decode(obj: Any, name: str) -> Tensor | None:
    return None if obj is None else _decode_tensor(obj, name)


# ----------------------------------------------------------------- JointState encoding
class _JointStateEncoder:
    """Vectorised CDR (little-endian) encoder of ``sensor_msgs/msg/JointState`` messages
    with fixed joint names and empty ``effort``: T messages from ``q, qd (T, d)`` in one
    numpy pass (mcap-ros2-support's per-message encoder costs ~20 us a message).

    Layout (offsets after the 4-byte encapsulation header; CDR aligns each primitive to
    its size): stamp.sec int32, stamp.nanosec uint32, frame_id string, name sequence,
    position (uint32 count, pad to 8, float64 data), velocity (same), effort (count 0).
    """

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        self.n_dof = len(names)
        body = bytearray(8)  # stamp, filled per message

        def align(k: int) -> None:
            body.extend(b"\0" * (-len(body) % k))

        def string(s: str) -> None:
            align(4)
            raw = s.encode() + b"\0"
            body.extend(struct.pack("<I", len(raw)) + raw)

        string(frame_id)
        align(4)
        body.extend(struct.pack("<I", len(names)))
        for n in names:
            string(n)
        self._offsets = []
        for _ in range(2):  # position, velocity
            align(4)
            body.extend(struct.pack("<I", self.n_dof))
            align(8)
            self._offsets.append(4 + len(body))
            body.extend(b"\0" * (8 * self.n_dof))
        align(4)
        body.extend(struct.pack("<I", 0))  # effort: empty
        self._template = np.frombuffer(b"\x00\x01\x00\x00" + bytes(body), dtype=np.uint8)
        self.size = self._template.size

    def encode(self, stamps_ns: np.ndarray, q: np.ndarray, qd: np.ndarray) -> bytes:
        """``stamps_ns (T,) int64``, ``q, qd (T, d) float64`` -> T messages concatenated
        (each ``self.size`` bytes)."""
        n = stamps_ns.shape[0]
        buf = np.empty((n, self.size), dtype=np.uint8)
        buf[:] = self._template
        stamp = np.empty((n, 2), dtype="<u4")
        stamp[:, 0] = stamps_ns // 1_000_000_000
        stamp[:, 1] = stamps_ns % 1_000_000_000
        buf[:, 4:12] = stamp.view(np.uint8).reshape(n, 8)
        for off, x in zip(self._offsets, (q, qd), strict=True):
            buf[:, off:off + 8 * self.n_dof] = (
                np.ascontiguousarray(x, dtype="<f8").view(np.uint8).reshape(n, -1))
        return buf.tobytes()


# ------------------------------------------------------------------- low-level writer
_SCHEMAS: list[tuple[str, str, bytes]] = []  # filled below: (name, encoding, data)
_CHANNELS: list[tuple[str, str, int]] = [  # (topic, message encoding, schema index + 1)
    (TOPIC_PRIMITIVE, "json", 1),
    (TOPIC_TRAJECTORY, "json", 2),
    (TOPIC_JOINT_STATES, "cdr", 3),
    (TOPIC_EE_PATH, "json", 4),
    (TOPIC_SCENE, "json", 5),
]
# Messages that stand alone (not part of a trajectory): kept by recovery without a commit.
_STANDALONE_TOPICS = (TOPIC_PRIMITIVE, TOPIC_ROBOT_DESCRIPTION)


def _default_schemas() -> list[tuple[str, str, bytes]]:
    if not _SCHEMAS:
        _SCHEMAS.extend([
            ("torchpromp.Primitive", "jsonschema", _json_bytes(_primitive_schema())),
            ("torchpromp.Trajectory", "jsonschema", _json_bytes(_trajectory_schema())),
            ("sensor_msgs/msg/JointState", "ros2msg", JOINT_STATE_MSGDEF.encode()),
            ("foxglove.PosesInFrame", "jsonschema", _json_bytes(_poses_in_frame_schema())),
            ("foxglove.SceneUpdate", "jsonschema", _json_bytes(_scene_update_schema())),
            ("std_msgs/msg/String", "ros2msg", b"string data"),
        ])
    return _SCHEMAS


class _Sink:
    """The MCAP writer both :class:`Recorder` and recovery use, so that a recovered file
    is laid out exactly as a clean one: header, the two metadata records, then one chunk
    per trajectory (the first also carrying schemas and channels), then the summary with
    chunk and message indexes, statistics and CRCs."""

    def __init__(self, stream: IO[bytes], compression: str | None, library: str,
                 metadata: Sequence[tuple[str, dict[str, str]]],
                 schemas: Sequence[tuple[str, str, bytes]],
                 channels: Sequence[tuple[str, str, int, dict[str, str]]]) -> None:
        self.stream = stream
        self.writer = Writer(stream, chunk_size=_NO_AUTO_CHUNK,
                             compression=_COMPRESSION[compression],
                             enable_crcs=True, enable_data_crcs=True)
        self.writer.start(profile="", library=library)
        for name, data in metadata:
            self.writer.add_metadata(name, data)
        for name, encoding, data in schemas:
            self.writer.register_schema(name, encoding, data)
        self.channel_ids = {}
        for topic, encoding, schema_id, meta in channels:
            self.channel_ids[topic] = self.writer.register_channel(topic, encoding, schema_id,
                                                                   meta)

    def add(self, topic: str, log_time: int, data: bytes, sequence: int = 0) -> None:
        self.writer.add_message(self.channel_ids[topic], log_time, data, log_time, sequence)

    def commit(self, fsync: bool = False) -> None:
        """End the chunk and push it to the OS (and to disk with ``fsync``)."""
        self.writer.flush()
        if fsync:
            os.fsync(self.stream.fileno())

    def finish(self) -> None:
        self.writer.finish()


def _library_version() -> str:
    import torchpromp  # the package is fully imported by the time this runs

    return str(getattr(torchpromp, "__version__", "unknown"))


# ---------------------------------------------------------------------------- records
@dataclass
class PrimitiveRecord:
    """A primitive as stored: weight mean ``(n,)``, covariance ``(n, n)``, the basis
    (``centers (Nf,)``, ``width ()``), ``duration ()`` and ``noise_cov (d, d)`` or None."""

    id: str
    name: str | None
    n_dof: int
    mean: Tensor
    cov: Tensor
    centers: Tensor
    width: Tensor
    duration: Tensor
    noise_cov: Tensor | None = None

    def promp(self) -> ProMP:
        """Rebuild the :class:`ProMP` (bit-identical buffers)."""
        basis = GaussianBasis(self.centers.numel(), width=float(self.width),
                              centers=self.centers, dtype=self.centers.dtype)
        return ProMP(self.mean, self.cov, basis, self.duration, self.noise_cov)


@dataclass
class TrajectoryRecord:
    """One recorded trajectory: ``t (T,)``, ``q``/``qd (T, d)`` and what it came from.

    ``tube`` is ``(mean (T, 3), std (T, 3))`` or None; ``context`` maps names to tensors.
    """

    index: int
    t: Tensor
    q: Tensor
    qd: Tensor
    primitive: str | None = None
    status: str = "solved"
    context: dict[str, Tensor] = field(default_factory=dict)
    obstacles: Tensor | None = None
    obstacle_radii: Tensor | None = None
    ee_path: Tensor | None = None
    tube: tuple[Tensor, Tensor] | None = None
    weights: Tensor | None = None
    mean: Tensor | None = None
    cov_factor: Tensor | None = None
    info: dict[str, Any] = field(default_factory=dict)
    start_ns: int = 0


@dataclass
class Recording:
    """A recording read back: run ``metadata`` (the caller's strings), ``format``
    (library/format versions), ``primitives`` by id and ``trajectories`` in order.

    ``complete`` is False for a recording recovered from an unfinished file;
    ``dropped`` counts messages recovery discarded because no commit record followed
    them in their chunk (0 for files this recorder wrote: a chunk reaches the file
    whole or fails its CRC); ``topics`` counts messages per topic; ``chunks`` counts
    chunks."""

    metadata: dict[str, str]
    format: dict[str, str]
    primitives: dict[str, PrimitiveRecord]
    trajectories: list[TrajectoryRecord]
    complete: bool = True
    dropped: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    chunks: int = 0

    def __len__(self) -> int:
        return len(self.trajectories)

    def distribution(self, i: int) -> ProMP:
        """The distribution trajectory ``i`` came from: its primitive, with the recorded
        ``mean`` and ``cov_factor`` when present (``N(mean, Sigma_p - V V^T)``)."""
        r = self.trajectories[i]
        if r.primitive is None:
            raise ValueError(f"trajectory {i} does not reference a primitive")
        p = self.primitives[r.primitive].promp()
        if r.mean is None and r.cov_factor is None:
            return p
        mean = p.mean if r.mean is None else r.mean
        return ProMP(mean, p.cov_base, p.basis, p.duration, p.noise_cov, cov_factor=r.cov_factor)

    def stacked(self, key: str = "q") -> Tensor:
        """``t``, ``q`` or ``qd`` of all trajectories stacked: ``(N, T)`` / ``(N, T, d)``
        (all trajectories must have the same length)."""
        if not self.trajectories:
            raise ValueError("the recording has no trajectories")
        xs = [getattr(r, key) for r in self.trajectories]
        if len({tuple(x.shape) for x in xs}) != 1:
            raise ValueError(f"trajectories have different shapes for {key!r}; stack them "
                             "yourself")
        return torch.stack(xs)


# --------------------------------------------------------------------------- recorder
class Recorder:
    """Write generated trajectories to one MCAP file (context manager).

    Parameters
    ----------
    path:
        Output file (overwritten).
    metadata:
        Run description as string key/values (e.g. ``{"recipe": toml_text, "seed": "0"}``);
        stored in the ``torchpromp.run`` metadata record. Keep it free of timestamps and
        host names if the file must be reproducible.
    compression:
        ``"zstd"`` (default), ``"lz4"`` or None, per chunk (one chunk per trajectory).
    robot_joint_names:
        Names in the ``JointState`` messages (match the URDF for Foxglove's URDF layer);
        default ``joint_1 .. joint_d`` with ``d`` taken from the first trajectory.
    frame_id:
        Frame of the end-effector path, obstacles and tube.
    gap:
        Seconds of timeline between consecutive trajectories.
    fsync:
        Also ``os.fsync`` after each trajectory (survives power loss, not only a killed
        process; slower).
    view_every:
        Show every k-th time step (and the last) in the views: ``/joint_states`` messages,
        end-effector path poses and tube ellipsoids. The exact record always keeps every
        step; ``k > 1`` only thins what Foxglove and ROS tools see, which is most of the
        writing cost (one MCAP message per step, a few hundred JSON objects per tube).
    robot_description:
        URDF text to publish once on ``/robot_description`` (ROS 2 ``std_msgs/msg/String``,
        log time 0), so that Foxglove's URDF layer (source: topic) needs no other file.
    """

    def __init__(self, path: str | os.PathLike, metadata: Mapping[str, str] | None = None,
                 compression: str | None = "zstd",
                 robot_joint_names: Sequence[str] | None = None,
                 frame_id: str = "world", gap: float = 0.5, fsync: bool = False,
                 view_every: int = 1, robot_description: str | None = None) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be 'zstd', 'lz4' or None, got {compression!r}")
        metadata = dict(metadata or {})
        for k, v in metadata.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise TypeError(f"metadata must map str to str; got {k!r}: {type(v).__name__}")
        if not (isinstance(gap, int | float) and math.isfinite(gap) and gap >= 0):
            raise ValueError(f"gap must be a non-negative number of seconds, got {gap!r}")
        if not (isinstance(view_every, int) and view_every >= 1):
            raise ValueError(f"view_every must be an int >= 1, got {view_every!r}")
        self._every = view_every
        if robot_description is not None and not isinstance(robot_description, str):
            raise TypeError(f"robot_description must be URDF text (str), got "
                            f"{type(robot_description).__name__}")
        if robot_joint_names is not None:
            robot_joint_names = [str(n) for n in robot_joint_names]
            if not robot_joint_names:
                raise ValueError("robot_joint_names must not be empty")
        self.path = Path(path)
        self.frame_id = str(frame_id)
        self._gap_ns = round(gap * 1e9)
        self._fsync = fsync
        self._names = robot_joint_names
        self._encoder = None if robot_joint_names is None else _JointStateEncoder(
            robot_joint_names)
        fmt = {"format": "torchpromp-recording", "format_version": FORMAT_VERSION,
               "torchpromp_version": _library_version(), "mcap_version": _mcap_version,
               "compression": compression or "none"}
        self._file = open(self.path, "wb")  # closed in close()
        self._sink = _Sink(
            self._file, None if compression == "none" else compression,
            library=f"torchpromp/{fmt['torchpromp_version']} mcap-python/{_mcap_version}",
            metadata=[("torchpromp.format", fmt), ("torchpromp.run", metadata)],
            schemas=_default_schemas(),
            channels=[(topic, enc, sid, {}) for topic, enc, sid in _CHANNELS]
            + ([(TOPIC_ROBOT_DESCRIPTION, "cdr", 6, {})] if robot_description is not None
               else []))
        self._file.flush()  # header and metadata reach the OS before any trajectory
        self._primitives: set[str] = set()
        # standalone messages (topic, data) waiting for the next chunk
        self._pending: list[tuple[str, bytes]] = []
        if robot_description is not None:
            raw = robot_description.encode() + b"\0"  # CDR string: u32 length incl. NUL
            self._pending.append((TOPIC_ROBOT_DESCRIPTION,
                                  b"\x00\x01\x00\x00" + struct.pack("<I", len(raw)) + raw))
        self._count = 0
        self._clock_ns = 0
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        # Finish even after an exception: what was committed stays readable.
        self.close()

    def close(self) -> None:
        """Write the summary (indexes, statistics, CRCs) and close the file."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._pending:  # e.g. primitives added after the last trajectory
                self._write_pending(self._clock_ns)
                self._sink.commit(self._fsync)
            self._sink.finish()
        finally:
            self._file.close()

    def _write_pending(self, log_time: int) -> None:
        for topic, data in self._pending:
            self._sink.add(topic, 0 if topic == TOPIC_ROBOT_DESCRIPTION else log_time, data)
        self._pending.clear()

    @property
    def n_trajectories(self) -> int:
        return self._count

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("the recorder is closed")

    # ----------------------------------------------------------------- primitives
    def add_primitive(self, promp: ProMP, name: str | None = None) -> str:
        """Store a primitive once and return its id (a hash of its content: adding the
        same primitive again returns the same id and writes nothing). ``promp`` must have
        an empty batch shape (index a batch: ``p[i]``). It is written in the chunk of the
        next trajectory."""
        self._check_open()
        if not isinstance(promp, ProMP):
            raise TypeError(f"promp must be a ProMP, got {type(promp).__name__}")
        if promp.batch_shape != ():
            raise ValueError(f"promp must have an empty batch_shape, got "
                             f"{tuple(promp.batch_shape)}; index it (p[i]) first")
        content = {
            "name": None if name is None else str(name),
            "n_dof": promp.n_dof, "n_basis": promp.n_basis,
            "mean": _encode_tensor(_as_tensor(promp.mean, "mean")),
            "cov": _encode_tensor(_as_tensor(promp.cov, "cov")),
            "centers": _encode_tensor(_as_tensor(promp.basis.centers, "centers")),
            "width": _encode_tensor(_as_tensor(promp.basis.width, "width")),
            "duration": _encode_tensor(_as_tensor(promp.duration, "duration")),
            "noise_cov": _opt(None if promp.noise_cov is None
                              else _as_tensor(promp.noise_cov, "noise_cov")),
        }
        pid = hashlib.sha256(_json_bytes(content)).hexdigest()[:16]
        if pid not in self._primitives:
            self._primitives.add(pid)
            self._pending.append((TOPIC_PRIMITIVE, _json_bytes({"id": pid, **content})))
        return pid

    # --------------------------------------------------------------- trajectories
    def write_trajectory(
        self,
        t: Tensor,
        q: Tensor,
        qd: Tensor,
        primitive: str | None = None,
        context: Mapping[str, Any] | None = None,
        obstacles: Tensor | None = None,
        obstacle_radii: Tensor | None = None,
        status: str = "solved",
        ee_path: Tensor | None = None,
        tube: tuple[Tensor, Tensor] | None = None,
        weights: Tensor | None = None,
        mean: Tensor | None = None,
        cov_factor: Tensor | None = None,
        info: Mapping[str, Any] | None = None,
    ) -> int:
        """Record one trajectory as one chunk, flushed to the OS; returns its index.

        Parameters
        ----------
        t:
            Times ``(T,)``, strictly increasing (seconds).
        q, qd:
            Joint positions and velocities ``(T, d)``.
        primitive:
            Id from :meth:`add_primitive` of the primitive it came from, or None.
        context:
            Named tensors (via-points, ``xi``, ...), stored exactly.
        obstacles, obstacle_radii:
            Obstacle centres ``(O, c)`` and radii ``(O,)``; shown in Foxglove as spheres
            when ``c`` is 2 or 3 (``z = 0`` for planar tasks).
        status:
            Solver status (``"solved"``, ``"infeasible"``, ...).
        ee_path:
            End-effector positions ``(T, 3)`` (or ``(T, 2)``): ``foxglove.PosesInFrame``.
        tube:
            ``(mean (T, 3), std (T, 3))`` of the end-effector distribution: drawn as the
            mean line and ``mean +/- 2 std`` ellipsoids.
        weights:
            The trajectory's basis weights ``(n,)``, stored exactly.
        mean, cov_factor:
            The distribution the trajectory was drawn from, when it is not the primitive
            itself but derived from it: weight mean ``(n,)`` and downdate ``V (n, r)``,
            meaning ``N(mean, Sigma_p - V V^T)`` with ``Sigma_p`` the primitive's
            covariance (how :meth:`ProMP.condition` returns posteriors; a contextual
            ProMP with shared ``xi`` has its own ``mean`` and no factor). Needs
            ``primitive``; see :meth:`Recording.distribution`.
        info:
            Extra JSON-serialisable values (numbers, strings, booleans).
        """
        self._check_open()
        t = _as_tensor(t, "t")
        if t.ndim != 1 or t.numel() == 0 or not t.is_floating_point():
            raise ValueError(f"t must be a non-empty floating-point tensor (T,), got "
                             f"{tuple(t.shape)} {t.dtype}")
        n_t = t.shape[0]
        t64 = t.to(torch.float64)
        if not torch.isfinite(t64).all() or (n_t > 1 and not bool((t64.diff() > 0).all())):
            raise ValueError("t must be finite and strictly increasing")
        q, qd = _as_tensor(q, "q"), _as_tensor(qd, "qd")
        for name, x in (("q", q), ("qd", qd)):
            if x.ndim != 2 or x.shape[0] != n_t or not x.is_floating_point():
                raise ValueError(f"{name} must be a floating-point tensor (T={n_t}, d), got "
                                 f"{tuple(x.shape)} {x.dtype}")
        if q.shape != qd.shape:
            raise ValueError(f"q {tuple(q.shape)} and qd {tuple(qd.shape)} must have the same "
                             "shape")
        d = q.shape[1]
        if self._encoder is None:
            self._names = [f"joint_{i + 1}" for i in range(d)]
            self._encoder = _JointStateEncoder(self._names)
        if d != self._encoder.n_dof:
            raise ValueError(f"q has {d} DoF but the recording has {self._encoder.n_dof} "
                             f"joints ({self._names})")
        if primitive is not None and primitive not in self._primitives:
            raise ValueError(f"primitive {primitive!r} is unknown; use the id returned by "
                             "add_primitive")
        if not isinstance(status, str):
            raise TypeError(f"status must be a str, got {type(status).__name__}")
        ctx = {}
        for k, v in (context or {}).items():
            if not isinstance(k, str):
                raise TypeError(f"context keys must be str, got {k!r}")
            ctx[k] = _as_tensor(v, f"context[{k!r}]")
        obs = None if obstacles is None else _as_tensor(obstacles, "obstacles")
        if obs is not None and (obs.ndim != 2 or not obs.is_floating_point()):
            raise ValueError(f"obstacles must be a floating-point tensor (O, c), got "
                             f"{tuple(obs.shape)}")
        radii = None if obstacle_radii is None else _as_tensor(obstacle_radii, "obstacle_radii")
        if radii is not None and (obs is None or radii.shape != (obs.shape[0],)):
            raise ValueError("obstacle_radii must have shape (O,) matching obstacles (O, c)")
        ee = None if ee_path is None else _as_tensor(ee_path, "ee_path")
        if ee is not None and (ee.ndim != 2 or ee.shape[0] != n_t or ee.shape[1] not in (2, 3)):
            raise ValueError(f"ee_path must have shape (T={n_t}, 3) or (T, 2), got "
                             f"{tuple(ee.shape)}")
        tube_t = None
        if tube is not None:
            if not (isinstance(tube, tuple | list) and len(tube) == 2):
                raise TypeError("tube must be a pair (mean (T, 3), std (T, 3))")
            tube_t = (_as_tensor(tube[0], "tube mean"), _as_tensor(tube[1], "tube std"))
            for name, x in zip(("tube mean", "tube std"), tube_t, strict=True):
                if x.ndim != 2 or x.shape[0] != n_t or x.shape[1] not in (2, 3):
                    raise ValueError(f"{name} must have shape (T={n_t}, 3), got "
                                     f"{tuple(x.shape)}")
        w = None if weights is None else _as_tensor(weights, "weights")
        mu = None if mean is None else _as_tensor(mean, "mean")
        factor = None if cov_factor is None else _as_tensor(cov_factor, "cov_factor")
        if (mu is not None or factor is not None) and primitive is None:
            raise ValueError("mean and cov_factor describe a distribution derived from a "
                             "primitive: pass primitive= as well")
        if mu is not None and mu.ndim != 1:
            raise ValueError(f"mean must have shape (n,), got {tuple(mu.shape)}")
        if factor is not None and factor.ndim != 2:
            raise ValueError(f"cov_factor must have shape (n, r), got {tuple(factor.shape)}")
        for name, x in (("obstacles", obs), ("obstacle_radii", radii), ("ee_path", ee),
                        *zip(("tube mean", "tube std"), tube_t or (), strict=False)):
            if x is not None and not bool(torch.isfinite(x).all()):
                raise ValueError(f"{name} must be finite (it contains NaN or inf)")
        info = dict(info or {})
        for k, v in info.items():
            if not isinstance(k, str) or not (v is None or isinstance(v, str | bool | int)
                                              or (isinstance(v, float) and math.isfinite(v))):
                raise TypeError(f"info must map str to str, bool, int, finite float or None; "
                                f"got {k!r}: {type(v).__name__}")

        # Timeline: this trajectory starts where the previous one ended plus the gap.
        start = self._clock_ns
        stamps = start + np.rint((t64 - t64[0]).numpy() * 1e9).astype(np.int64)
        index = self._count
        record = _json_bytes({
            "index": index, "start_ns": start, "primitive": primitive, "status": status,
            "t": _encode_tensor(t), "q": _encode_tensor(q), "qd": _encode_tensor(qd),
            "weights": _opt(w), "mean": _opt(mu), "cov_factor": _opt(factor),
            "context": {k: _encode_tensor(x) for k, x in ctx.items()},
            "obstacles": _opt(obs), "obstacle_radii": _opt(radii), "ee_path": _opt(ee),
            "tube_mean": _opt(None if tube_t is None else tube_t[0]),
            "tube_std": _opt(None if tube_t is None else tube_t[1]),
            "info": info,
        })
        steps = np.arange(0, n_t, self._every)  # what the views show
        if steps[-1] != n_t - 1:
            steps = np.append(steps, n_t - 1)
        joints = self._encoder.encode(stamps[steps], q.to(torch.float64).numpy()[steps],
                                      qd.to(torch.float64).numpy()[steps])
        sel = torch.from_numpy(steps)
        ee_msg = None if ee is None else self._poses_message(start, ee[sel])
        scene_msg = self._scene_message(start, index, obs, radii, None if tube_t is None
                                        else (tube_t[0][sel], tube_t[1][sel]))

        # Every payload is built: from here on nothing can fail half-way through.
        sink = self._sink
        self._write_pending(start)
        size = self._encoder.size
        for j, k in enumerate(steps.tolist()):
            sink.add(TOPIC_JOINT_STATES, int(stamps[k]), joints[j * size:(j + 1) * size], k)
        if ee_msg is not None:
            sink.add(TOPIC_EE_PATH, start, ee_msg, index)
        sink.add(TOPIC_SCENE, start, scene_msg, index)
        sink.add(TOPIC_TRAJECTORY, start, record, index)  # the commit record, last
        sink.commit(self._fsync)
        self._count += 1
        self._clock_ns = int(stamps[-1]) + self._gap_ns
        return index

    # ------------------------------------------------------------- Foxglove views
    # These messages are for looking at, built from string templates (json.dumps of a
    # few hundred small dicts costs ~0.5 ms a trajectory) with 6 significant digits;
    # the exact values are in the trajectory record.
    def _poses_message(self, start: int, ee: Tensor) -> bytes:
        poses = ",".join(_POSE_TPL % p for p in _rows3(ee))
        return (f'{{"timestamp":{_stamp(start)},"frame_id":{json.dumps(self.frame_id)},'
                f'"poses":[{poses}]}}').encode()

    def _scene_message(self, start: int, index: int, obs: Tensor | None,
                       radii: Tensor | None, tube: tuple[Tensor, Tensor] | None) -> bytes:
        stamp = _stamp(start)
        head = (f'"timestamp":{stamp},"frame_id":{json.dumps(self.frame_id)},'
                '"lifetime":{"sec":0,"nsec":0},"frame_locked":false,'
                f'"metadata":[{{"key":"trajectory","value":"{index}"}}],'
                '"arrows":[],"cubes":[],"cylinders":[],"triangles":[],"texts":[],"models":[]')
        entities = []
        if obs is not None and obs.shape[1] in (2, 3) and obs.shape[0] > 0:
            r = [0.02] * obs.shape[0] if radii is None else radii.to(torch.float64).tolist()
            spheres = ",".join(_SPHERE_TPL % (*c, 2 * ri, 2 * ri, 2 * ri, *_OBSTACLE_RGBA)
                               for c, ri in zip(_rows3(obs), r, strict=True))
            entities.append(f'{{{head},"id":"obstacles","spheres":[{spheres}],"lines":[]}}')
        if tube is not None:
            mean = _rows3(tube[0])
            size = [tuple(4.0 * abs(v) for v in s) for s in _rows3(tube[1])]  # +/- 2 std
            spheres = ",".join(_SPHERE_TPL % (*m, *sz, *_TUBE_RGBA)
                               for m, sz in zip(mean, size, strict=True))
            points = ",".join(_XYZ_TPL % m for m in mean)
            line = ('{"type":0,"pose":' + _IDENTITY_POSE + ',"thickness":0.005,'
                    '"scale_invariant":false,"points":[' + points + '],'
                    '"color":{"r":0.1,"g":0.2,"b":0.8,"a":1},"colors":[],"indices":[]}')
            entities.append(f'{{{head},"id":"tube","spheres":[{spheres}],"lines":[{line}]}}')
        return (f'{{"deletions":[{{"timestamp":{stamp},"type":1,"id":""}}],'
                f'"entities":[{",".join(entities)}]}}').encode()


_XYZ_TPL = '{"x":%.6g,"y":%.6g,"z":%.6g}'
_IDENTITY_POSE = '{"position":{"x":0,"y":0,"z":0},"orientation":{"x":0,"y":0,"z":0,"w":1}}'
_POSE_TPL = '{"position":' + _XYZ_TPL + ',"orientation":{"x":0,"y":0,"z":0,"w":1}}'
_SPHERE_TPL = ('{"pose":{"position":' + _XYZ_TPL + ',"orientation":{"x":0,"y":0,"z":0,"w":1}},'
               '"size":' + _XYZ_TPL + ',"color":{"r":%.3g,"g":%.3g,"b":%.3g,"a":%.3g}}')
_OBSTACLE_RGBA = (0.85, 0.2, 0.2, 0.8)
_TUBE_RGBA = (0.2, 0.4, 0.9, 0.15)


def _stamp(ns: int) -> str:
    return f'{{"sec":{ns // 1_000_000_000},"nsec":{ns % 1_000_000_000}}}'


def _rows3(x: Tensor) -> list[tuple[float, float, float]]:
    """``(N, 2|3)`` -> N ``(x, y, z)`` tuples (``z = 0`` for planar points)."""
    a = x.to(torch.float64).numpy()
    if a.shape[1] == 2:
        a = np.concatenate([a, np.zeros((a.shape[0], 1))], axis=1)
    return [tuple(r) for r in a.tolist()]


# ---------------------------------------------------------------------------- reading
def _decode_primitive(data: bytes) -> PrimitiveRecord:
    try:
        obj = json.loads(data)
        return PrimitiveRecord(
            id=obj["id"], name=obj["name"], n_dof=int(obj["n_dof"]),
            mean=_decode_tensor(obj["mean"], "mean"), cov=_decode_tensor(obj["cov"], "cov"),
            centers=_decode_tensor(obj["centers"], "centers"),
            width=_decode_tensor(obj["width"], "width"),
            duration=_decode_tensor(obj["duration"], "duration"),
            noise_cov=_opt_decode(obj["noise_cov"], "noise_cov"))
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(f"malformed primitive record: {e}") from None


def _decode_trajectory(data: bytes) -> TrajectoryRecord:
    try:
        obj = json.loads(data)
        tm, ts = obj["tube_mean"], obj["tube_std"]
        return TrajectoryRecord(
            index=int(obj["index"]), t=_decode_tensor(obj["t"], "t"),
            q=_decode_tensor(obj["q"], "q"), qd=_decode_tensor(obj["qd"], "qd"),
            primitive=obj["primitive"], status=obj["status"],
            context={k: _decode_tensor(v, k) for k, v in obj["context"].items()},
            obstacles=_opt_decode(obj["obstacles"], "obstacles"),
            obstacle_radii=_opt_decode(obj["obstacle_radii"], "obstacle_radii"),
            ee_path=_opt_decode(obj["ee_path"], "ee_path"),
            tube=None if tm is None else (_decode_tensor(tm, "tube_mean"),
                                          _decode_tensor(ts, "tube_std")),
            weights=_opt_decode(obj["weights"], "weights"),
            mean=_opt_decode(obj.get("mean"), "mean"),
            cov_factor=_opt_decode(obj.get("cov_factor"), "cov_factor"),
            info=dict(obj["info"]),
            start_ns=int(obj["start_ns"]))
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(f"malformed trajectory record: {e}") from None


def _check_magic(path: Path) -> None:
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path} is not an MCAP file (it does not start with the MCAP "
                             "magic bytes)")


# Everything a damaged file can make the mcap parser raise (zstd/lz4 errors included).
_PARSE_ERRORS: tuple[type[BaseException], ...] = (
    McapError, struct.error, ValueError, EOFError, RuntimeError, MemoryError, OverflowError,
    zstandard.ZstdError)


class _Collector:
    """Turns records in file order into a :class:`Recording`."""

    def __init__(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, McapChannel] = {}
        self.primitives: dict[str, PrimitiveRecord] = {}
        self.trajectories: list[TrajectoryRecord] = []
        self.topics: Counter[str] = Counter()
        self.chunks = 0

    def message(self, msg: Message) -> None:
        self.payload(msg.channel_id, msg.data)

    def payload(self, channel_id: int, data: bytes | memoryview) -> None:
        ch = self.channels.get(channel_id)
        if ch is None:
            raise RecordingError(f"message on unknown channel {channel_id}")
        self.topics[ch.topic] += 1
        if ch.topic == TOPIC_PRIMITIVE:
            p = _decode_primitive(bytes(data))
            self.primitives[p.id] = p
        elif ch.topic == TOPIC_TRAJECTORY:
            self.trajectories.append(_decode_trajectory(bytes(data)))

    def chunk(self, chunk: Chunk) -> None:
        """Read a chunk's records, decoding only torchpromp's own messages: walking the
        raw records is ~10x faster than parsing every JointState into a Message."""
        data = _chunk_bytes(chunk)
        view = memoryview(data)
        off, end = 0, len(data)
        head, u16, message = _RECORD_HEAD.unpack_from, _U16.unpack_from, Opcode.MESSAGE
        counts: Counter[int] = Counter()
        own = self._own
        while off < end:
            opcode, length = head(data, off)
            off += 9
            if off + length > end:
                raise RecordingError("a record overruns its chunk")
            if opcode == message:
                # channel_id u16, sequence u32, log_time u64, publish_time u64, data
                (channel_id,) = u16(data, off)
                if channel_id in own:
                    self.payload(channel_id, view[off + 22:off + length])
                else:
                    counts[channel_id] += 1
            elif opcode == Opcode.CHANNEL:
                ch = McapChannel.read(ReadDataStream(io.BytesIO(data[off:off + length])))
                self.channels[ch.id] = ch
                own = self._own
            off += length
        for channel_id, n in counts.items():
            ch = self.channels.get(channel_id)
            if ch is None:
                raise RecordingError(f"message on unknown channel {channel_id}")
            self.topics[ch.topic] += n
        self.chunks += 1

    @property
    def _own(self) -> set[int]:
        return {k for k, c in self.channels.items() if c.topic in _OWN_TOPICS}

    def recording(self, path: Path, complete: bool, dropped: int = 0) -> Recording:
        fmt = self.metadata.get("torchpromp.format")
        if fmt is None or fmt.get("format") != "torchpromp-recording":
            raise RecordingError(f"{path} is an MCAP file but not a torchpromp recording "
                                 "(no torchpromp.format metadata)")
        return Recording(metadata=dict(self.metadata.get("torchpromp.run", {})),
                         format=dict(fmt), primitives=self.primitives,
                         trajectories=self.trajectories, complete=complete, dropped=dropped,
                         topics=dict(self.topics), chunks=self.chunks)


def read_recording(path: str | os.PathLike) -> Recording:
    """Read a finished recording back into tensors (bit-identical to what was written).

    The file must be complete: footer and summary present (the summary's CRC is checked),
    and every chunk's CRC and the data section's CRC are validated while reading. An
    unfinished or damaged file raises :class:`RecordingError` (try
    :func:`recover_recording`); a file that is not MCAP too.
    """
    path = Path(path)
    _check_magic(path)
    with open(path, "rb") as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()  # seeking before the start is an OSError
        except (*_PARSE_ERRORS, OSError):
            raise RecordingError(
                f"{path} has no valid footer and summary: the recording is unfinished or "
                "truncated; recover it with recover_recording() or "
                "`torchpromp replay --recover`") from None
        if summary is None or (not summary.chunk_indexes and summary.statistics is None):
            raise RecordingError(f"{path} has no summary section; recover it with "
                                 "recover_recording()")
        col = _Collector()
        try:
            summary_start = _check_summary_crc(f, path)
            _check_data_crc(f, path, summary_start)
            col.channels = dict(summary.channels)
            for m in reader.iter_metadata():
                col.metadata[m.name] = dict(m.metadata)
            # Chunks through the chunk index, in file order: the message indexes between
            # them are not needed here, and parsing them costs more than the chunks.
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                f.seek(ci.chunk_start_offset)
                opcode, _ = _RECORD_HEAD.unpack(f.read(9))
                if opcode != Opcode.CHUNK:
                    raise RecordingError(f"{path}: the chunk index points at a record "
                                         f"that is not a chunk (opcode {opcode})")
                col.chunk(Chunk.read(ReadDataStream(f)))
        except RecordingError:
            raise
        except _PARSE_ERRORS as e:
            raise RecordingError(f"{path} is damaged ({type(e).__name__}: {e}); "
                                 "recover_recording() keeps the intact prefix") from None
    return col.recording(path, complete=True)


_RECORD_HEAD = struct.Struct("<BQ")
_OWN_TOPICS = (TOPIC_PRIMITIVE, TOPIC_TRAJECTORY)
_U16 = struct.Struct("<H")


def _chunk_bytes(chunk: Chunk) -> bytes:
    """The decompressed records of a chunk, checked against the chunk's CRC."""
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise RecordingError(f"unsupported chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size or (
            chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc):
        raise RecordingError("chunk CRC mismatch: the file is damaged; recover_recording() "
                             "keeps the intact prefix")
    return data


def _check_summary_crc(f: IO[bytes], path: Path) -> int:
    """Validate the footer's summary CRC (the seeking mcap reader does not); return the
    offset where the summary starts (0: no summary)."""
    f.seek(-(8 + 20 + 1 + 8), os.SEEK_END)  # footer record (opcode, length, 20 B) + magic
    raw = f.read(29)
    opcode, length, summary_start, _, crc = struct.unpack("<BQQQI", raw)
    if opcode != Opcode.FOOTER or length != 20:
        raise RecordingError(f"{path}: no footer record before the closing magic")
    if crc == 0 or summary_start == 0:
        return summary_start
    end = f.seek(0, os.SEEK_END) - 8 - 29
    f.seek(summary_start)
    body = f.read(end - summary_start)
    calc = zlib.crc32(raw[:-4], zlib.crc32(body))
    if calc != crc:
        raise RecordingError(f"{path}: summary CRC mismatch (expected {crc}, got {calc}); "
                             "the file is damaged; recover_recording() keeps the intact data")
    return summary_start


def _check_data_crc(f: IO[bytes], path: Path, summary_start: int) -> None:
    """Validate the data-section CRC stored in the DataEnd record (everything from the
    leading magic up to DataEnd), in 1 MiB blocks."""
    if summary_start == 0:
        return
    data_end = summary_start - 13  # DataEnd: opcode, length 4, crc u32
    f.seek(data_end)
    opcode, length, crc = struct.unpack("<BQI", f.read(13))
    if opcode != Opcode.DATA_END or length != 4:
        raise RecordingError(f"{path}: no DataEnd record before the summary")
    if crc == 0:
        return
    f.seek(0)
    calc, left = 0, data_end
    while left > 0:
        block = f.read(min(left, 1 << 20))
        if not block:
            break
        calc = zlib.crc32(block, calc)
        left -= len(block)
    if calc != crc:
        raise RecordingError(f"{path}: data-section CRC mismatch (expected {crc}, got "
                             f"{calc}); the file is damaged; recover_recording() keeps the "
                             "intact prefix")


def recover_recording(path: str | os.PathLike,
                      out_path: str | os.PathLike | None = None) -> Recording:
    """Recover an unfinished or truncated recording by scanning it in file order.

    Records are read until the first one that is truncated or fails its CRC. A
    trajectory counts when its commit record (``/torchpromp/trajectory``, the last
    message of its chunk) was read intact; messages of an uncommitted trailing
    trajectory are dropped (counted in ``Recording.dropped``). With ``out_path``, the
    recovered content is rewritten as a valid, indexed MCAP file (same layout and
    compression as the original; a killed run rewritten this way equals, byte for byte,
    the file a clean run that stopped at the same trajectory writes).

    Raises :class:`RecordingError` when the file is not MCAP or is truncated before its
    torchpromp metadata (nothing to recover).
    """
    path = Path(path)
    _check_magic(path)
    col = _Collector()
    header: Header | None = None
    metadata_order: list[tuple[str, dict[str, str]]] = []
    schemas: dict[int, McapSchema] = {}
    channel_order: list[McapChannel] = []
    committed: list[list[tuple[str, Message]]] = []  # per chunk: (topic, message)
    compression: str | bool | None = False  # False: not seen yet
    complete = False
    pending = 0
    size = path.stat().st_size
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=size)
        try:
            for rec in reader.records:
                if isinstance(rec, Header):
                    header = rec
                elif isinstance(rec, Metadata):
                    col.metadata[rec.name] = dict(rec.metadata)
                    metadata_order.append((rec.name, dict(rec.metadata)))
                elif isinstance(rec, Chunk):
                    inner = breakup_chunk(rec, validate_crc=True)  # raises on damage
                    if compression is False:
                        compression = _CHUNK_COMPRESSION.get(rec.compression)
                    group: list[tuple[str, Message]] = []
                    for r in inner:
                        if isinstance(r, McapSchema):
                            schemas[r.id] = r
                        elif isinstance(r, McapChannel):
                            col.channels[r.id] = r
                            channel_order.append(r)
                        elif isinstance(r, Message):
                            ch = col.channels.get(r.channel_id)
                            if ch is None:
                                raise RecordingError(f"message on unknown channel "
                                                     f"{r.channel_id}")
                            group.append((ch.topic, r))
                    # Commit up to the last trajectory record of the chunk (a chunk is
                    # written whole, so this is all of it, unless a chunk of standalone
                    # messages (primitives, robot description) closed the file).
                    keep = 1 + max((i for i, (tp, _) in enumerate(group)
                                    if tp == TOPIC_TRAJECTORY), default=-1)
                    if all(tp in _STANDALONE_TOPICS for tp, _ in group[keep:]):
                        keep = len(group)
                    for _, m in group[:keep]:
                        col.message(m)
                    pending += len(group) - keep
                    if keep:
                        committed.append(group[:keep])
                    col.chunks += 1
                elif isinstance(rec, Footer):
                    complete = True
                    break
        except RecordingError:
            raise
        except _PARSE_ERRORS:
            pass  # the intact prefix is what we keep
    if header is None:
        raise RecordingError(f"{path} is truncated beyond recovery (no MCAP header)")
    if not complete and "torchpromp.format" not in col.metadata:
        raise RecordingError(f"{path} is truncated beyond recovery (it ends before the "
                             "torchpromp metadata)")
    recording = col.recording(path, complete=complete, dropped=pending)
    if compression is False:
        compression = _normalise_compression(recording.format.get("compression"))
    if out_path is not None:
        _rewrite(Path(out_path), header, metadata_order, schemas, channel_order, committed,
                 compression)
    return recording


def _normalise_compression(name: str | None) -> str | None:
    return None if name in (None, "", "none") else name


def _rewrite(out: Path, header: Header, metadata: list[tuple[str, dict[str, str]]],
             schemas: dict[int, McapSchema], channels: list[McapChannel],
             groups: list[list[tuple[str, Message]]], compression: str | None) -> None:
    """Write the recovered content as a valid indexed file: one chunk per group."""
    if not groups:  # nothing committed: a valid file with the run metadata only
        channels, schemas = [], {}
    ordered = [schemas[k] for k in sorted(schemas)]
    if [s.id for s in ordered] != list(range(1, len(ordered) + 1)):
        raise RecordingError("cannot rewrite: schema ids are not 1..n")
    with open(out, "wb") as f:
        sink = _Sink(f, compression, header.library, metadata,
                     [(s.name, s.encoding, s.data) for s in ordered],
                     [(c.topic, c.message_encoding, c.schema_id, dict(c.metadata))
                      for c in channels])
        for group in groups:
            for topic, m in group:
                sink.writer.add_message(sink.channel_ids[topic], m.log_time, m.data,
                                        m.publish_time, m.sequence)
            sink.commit()
        sink.finish()


def iter_joint_states(path: str | os.PathLike) -> Iterator[tuple[int, Any]]:
    """Decode the ``/joint_states`` channel with mcap-ros2-support's decoder:
    yields ``(log_time_ns, JointState)``, as a ROS 2 tool would see them."""
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, msg, decoded in reader.iter_decoded_messages(topics=[TOPIC_JOINT_STATES]):
            yield msg.log_time, decoded


def summarize(recording: Recording) -> list[tuple[str, str]]:
    """Rows ``(key, value)`` describing a recording (what ``torchpromp replay`` prints)."""
    trajs = recording.trajectories
    rows = [("complete", "yes" if recording.complete else "no (recovered)"),
            ("torchpromp version", recording.format.get("torchpromp_version", "?")),
            ("compression", recording.format.get("compression", "?")),
            ("chunks", str(recording.chunks)),
            ("primitives", str(len(recording.primitives))),
            ("trajectories", str(len(trajs)))]
    for k in sorted(recording.metadata):
        v = recording.metadata[k]
        first = v.splitlines()[0] if v else ""
        more = f" ... ({len(v.splitlines())} lines)" if "\n" in v.strip() else ""
        rows.append((f"metadata.{k}", (first[:60] + more)))
    if trajs:
        lengths = [r.t.numel() for r in trajs]
        dofs = sorted({r.q.shape[1] for r in trajs})
        durations = [float(r.t[-1] - r.t[0]) for r in trajs]
        rows += [("steps per trajectory", _range(lengths)),
                 ("DoF", ",".join(map(str, dofs))),
                 ("duration [s]", _range(durations, "{:.4g}")),
                 ("dtype", ",".join(sorted({str(r.q.dtype).replace('torch.', '')
                                            for r in trajs})))]
        for status, n in sorted(Counter(r.status for r in trajs).items()):
            rows.append((f"status.{status}", str(n)))
        n_obs = [0 if r.obstacles is None else r.obstacles.shape[0] for r in trajs]
        rows.append(("obstacles per trajectory", _range(n_obs)))
    if recording.dropped:
        rows.append(("dropped messages (uncommitted)", str(recording.dropped)))
    for topic in sorted(recording.topics):
        rows.append((f"messages {topic}", str(recording.topics[topic])))
    return rows


def _range(xs: Iterable[float], fmt: str = "{}") -> str:
    xs = list(xs)
    lo, hi = min(xs), max(xs)
    return fmt.format(lo) if lo == hi else f"{fmt.format(lo)} .. {fmt.format(hi)}"

"""The torchpromp MCAP format: topics, message schemas, exact tensor encoding and
the records a recording reads back into.

The views ``/ee_path`` (``foxglove.PosesInFrame``) and ``/scene``
(``foxglove.SceneUpdate``) are protobuf messages with Foxglove's own schemas
(:mod:`torchpromp.io.foxglove_descriptors`, checked field by field against Foxglove's
published package in the tests); torchpromp's own records are JSON with a JSON Schema.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from mcap.writer import CompressionType
from torch import Tensor

from ..basis import GaussianBasis
from ..promp import ProMP
from . import foxglove_descriptors
from .cdr import JOINT_STATE_MSGDEF, TF_MESSAGE_MSGDEF

FORMAT_VERSION = "2"  # 2: the views in protobuf (1: in JSON)
MCAP_MAGIC = b"\x89MCAP0\r\n"

TOPIC_JOINT_STATES = "/joint_states"
TOPIC_EE_PATH = "/ee_path"
TOPIC_SCENE = "/scene"
TOPIC_ROBOT_DESCRIPTION = "/robot_description"
TOPIC_TF = "/tf"
TOPIC_PRIMITIVE = "/torchpromp/primitive"
TOPIC_TRAJECTORY = "/torchpromp/trajectory"

_COMPRESSION = {None: CompressionType.NONE, "none": CompressionType.NONE,
                "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
_CHUNK_COMPRESSION = {"": None, "lz4": "lz4", "zstd": "zstd"}


class RecordingError(ValueError):
    """A file that is not a (readable) torchpromp MCAP recording."""


# ---------------------------------------------------------------------------- schemas
def _obj(title: str | None, props: dict, required: Sequence[str] | None = None) -> dict:
    out: dict[str, Any] = {"type": "object", "properties": props,
                           "required": list(props) if required is None else list(required)}
    if title:
        out = {"title": title, **out}
    return out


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


# ------------------------------------------------------------------- low-level writer
_SCHEMAS: list[tuple[str, str, bytes]] = []  # filled below: (name, encoding, data)
_CHANNELS: list[tuple[str, str, int]] = [  # (topic, message encoding, schema index + 1)
    (TOPIC_PRIMITIVE, "json", 1),
    (TOPIC_TRAJECTORY, "json", 2),
    (TOPIC_JOINT_STATES, "cdr", 3),
    (TOPIC_EE_PATH, "protobuf", 4),
    (TOPIC_SCENE, "protobuf", 5),
]
# schema ids (1-based positions in _default_schemas) of the optional channels
SCHEMA_STRING, SCHEMA_TF = 6, 7
# Messages that stand alone (not part of a trajectory): kept by recovery without a commit.
_STANDALONE_TOPICS = (TOPIC_PRIMITIVE, TOPIC_ROBOT_DESCRIPTION)


def _default_schemas() -> list[tuple[str, str, bytes]]:
    if not _SCHEMAS:
        _SCHEMAS.extend([
            ("torchpromp.Primitive", "jsonschema", _json_bytes(_primitive_schema())),
            ("torchpromp.Trajectory", "jsonschema", _json_bytes(_trajectory_schema())),
            ("sensor_msgs/msg/JointState", "ros2msg", JOINT_STATE_MSGDEF.encode()),
            ("foxglove.PosesInFrame", "protobuf", foxglove_descriptors.POSES_IN_FRAME),
            ("foxglove.SceneUpdate", "protobuf", foxglove_descriptors.SCENE_UPDATE),
            ("std_msgs/msg/String", "ros2msg", b"string data"),
            ("tf2_msgs/msg/TFMessage", "ros2msg", TF_MESSAGE_MSGDEF.encode()),
        ])
    return _SCHEMAS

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
    ``dropped`` counts messages recovery discarded: those no commit record followed in
    their chunk (none in files this recorder wrote: a chunk reaches the file whole or
    fails its CRC) and those of damaged chunks, where their message indexes say how
    many; ``skipped`` counts the damaged parts of the file recovery went past (a chunk,
    or the records between two intact chunks); ``topics`` counts messages per topic;
    ``chunks`` counts chunks."""

    metadata: dict[str, str]
    format: dict[str, str]
    primitives: dict[str, PrimitiveRecord]
    trajectories: list[TrajectoryRecord]
    complete: bool = True
    dropped: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    chunks: int = 0
    skipped: int = 0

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

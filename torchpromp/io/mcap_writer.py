"""Writing recordings: :class:`Recorder` and the low-level MCAP sink it shares with
recovery. Chunking, compression, indexes and CRCs are ``mcap``'s own writer; the
JointState CDR encoder is vectorised here (one numpy pass per trajectory).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from mcap import __version__ as _mcap_version
from mcap.data_stream import RecordBuilder
from mcap.writer import Writer
from torch import Tensor

from ..promp import ProMP
from .schemas import (
    _CHANNELS,
    _COMPRESSION,
    _NO_AUTO_CHUNK,
    FORMAT_VERSION,
    TOPIC_EE_PATH,
    TOPIC_JOINT_STATES,
    TOPIC_PRIMITIVE,
    TOPIC_ROBOT_DESCRIPTION,
    TOPIC_SCENE,
    TOPIC_TRAJECTORY,
    _as_tensor,
    _default_schemas,
    _encode_tensor,
    _json_bytes,
    _opt,
)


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
        _pack_chunk_indexes(self.writer)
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


class _PackedChunkIndexes:
    """Stands in for mcap ``Writer``'s list of chunk indexes, which it keeps until it
    writes the summary: as ``ChunkIndex`` objects they take ~0.65 KB a chunk (a chunk a
    trajectory: 65 MB for a merged file of 100,000 trajectories), as their serialized
    records ~140 B in one buffer. The summary gets the same bytes: ``Writer.finish``
    iterates the list and writes each entry, and this yields one entry, the buffer."""

    def __init__(self) -> None:
        self._records = bytearray()
        self._count = 0

    def append(self, index) -> None:
        builder = RecordBuilder()
        index.write(builder)
        self._records += builder.end()
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def __iter__(self):
        yield self

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self._records)


def _pack_chunk_indexes(writer: Writer) -> None:
    """Swap ``writer``'s chunk-index list for :class:`_PackedChunkIndexes` (a private
    attribute of mcap's ``Writer``; where a version names it otherwise, the list stays
    and only the memory differs)."""
    name = "_Writer__chunk_indices"
    current = getattr(writer, name, None)
    if isinstance(current, list) and not current:
        setattr(writer, name, _PackedChunkIndexes())


def _library_version() -> str:
    import torchpromp  # the package is fully imported by the time this runs

    return str(getattr(torchpromp, "__version__", "unknown"))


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

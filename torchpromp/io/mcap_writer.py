"""Writing recordings: :class:`Recorder`. The file's records are written by
:class:`~torchpromp.io.mcap_sink.McapSink` (from whole arrays; chunks of finished
recordings are copied as bytes by :meth:`Recorder.append_recording`), the per-frame
ROS 2 messages by the vectorised encoders of :mod:`torchpromp.io.cdr`.

Layout: header, the two metadata records, a chunk of the standalone messages
(primitives, robot description; the first chunk also carries schemas and channels),
then one chunk per trajectory on a timeline that depends on the trajectory's index
only (``index * (span + gap)``), so that a shard recorded with ``first_index`` holds
the very chunks the run's merged file holds, and the merge copies them.
"""

from __future__ import annotations

import hashlib
import math
import os
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from mcap import __version__ as _mcap_version
from torch import Tensor

from ..promp import ProMP
from .cdr import ChainTransforms, JointStateEncoder, TFMessageEncoder, relative_transforms
from .foxglove_pb import SceneEncoder, poses_in_frame
from .mcap_sink import McapSink
from .schemas import (
    _CHANNELS,
    _COMPRESSION,
    FORMAT_VERSION,
    SCHEMA_STRING,
    SCHEMA_TF,
    TOPIC_EE_PATH,
    TOPIC_JOINT_STATES,
    TOPIC_PRIMITIVE,
    TOPIC_ROBOT_DESCRIPTION,
    TOPIC_SCENE,
    TOPIC_TF,
    TOPIC_TRAJECTORY,
    _as_tensor,
    _default_schemas,
    _encode_tensor,
    _json_bytes,
    _opt,
)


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
        ``"zstd"`` (default), ``"lz4"`` or None, per chunk (one chunk per trajectory, one
        for the standalone messages before it).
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
    kinematics:
        A :class:`~torchpromp.robots.Kinematics` (its frames are the URDF's links, root
        first): each frame of a trajectory then carries ``/tf`` (``tf2_msgs/msg/TFMessage``,
        every link in its parent's frame, as robot_state_publisher would publish them),
        from the ``link_poses`` given to :meth:`write_trajectory` or, without them, from
        ``q`` by one batched forward-kinematics call. Foxglove then moves the URDF with no
        ROS running. Without ``link_poses`` the transforms come from the chain's joint
        offsets and axes (a quaternion product a joint, no forward kinematics).
    obstacle_shape, obstacle_height, obstacle_extent:
        How ``/scene`` draws the obstacles: ``"sphere"`` (default) of the given radius,
        or ``"cylinder"``, vertical, from ``centre z + bottom`` to ``centre z + top``
        with ``obstacle_extent = (bottom, top)``. ``obstacle_height`` is the ``z`` of
        2-D centres (a planar task's plane in ``frame_id``; default 0).
    first_index:
        Index of the first trajectory written (default 0). A trajectory's index and its
        start on the timeline (``index * (span + gap)`` for equal spans) depend on it
        only, so a shard of a run recorded with its first index holds the chunks of the
        run's merged file (see :meth:`append_recording`).
    """

    def __init__(self, path: str | os.PathLike, metadata: Mapping[str, str] | None = None,
                 compression: str | None = "zstd",
                 robot_joint_names: Sequence[str] | None = None,
                 frame_id: str = "world", gap: float = 0.5, fsync: bool = False,
                 view_every: int = 1, robot_description: str | None = None,
                 kinematics=None, obstacle_shape: str = "sphere",
                 obstacle_height: float = 0.0,
                 obstacle_extent: tuple[float, float] | None = None,
                 first_index: int = 0) -> None:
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
        if obstacle_shape not in ("sphere", "cylinder"):
            raise ValueError(f"obstacle_shape must be 'sphere' or 'cylinder', got "
                             f"{obstacle_shape!r}")
        if obstacle_shape == "cylinder" and not (
                isinstance(obstacle_extent, tuple | list) and len(obstacle_extent) == 2
                and all(math.isfinite(float(v)) for v in obstacle_extent)
                and float(obstacle_extent[0]) < float(obstacle_extent[1])):
            raise ValueError(f"obstacle_extent must be (bottom, top) with bottom < top for "
                             f"cylinders, got {obstacle_extent!r}")
        if not math.isfinite(float(obstacle_height)):
            raise ValueError(f"obstacle_height must be finite, got {obstacle_height!r}")
        if isinstance(first_index, bool) or not isinstance(first_index, int) or first_index < 0:
            raise ValueError(f"first_index must be an int >= 0, got {first_index!r}")
        self._obstacle_view = (obstacle_shape, float(obstacle_height),
                               None if obstacle_extent is None
                               else tuple(float(v) for v in obstacle_extent))
        self._kin = kinematics
        self._tf = None if kinematics is None else TFMessageEncoder(kinematics.frame_names)
        self._chain_tf = None if kinematics is None else ChainTransforms(kinematics)
        self.path = Path(path)
        self.frame_id = str(frame_id)
        self._scene = SceneEncoder(self.frame_id, _OBSTACLE_RGBA, _TUBE_RGBA, _LINE_RGBA, 0.005)
        self._gap_ns = round(gap * 1e9)
        self._fsync = fsync
        self._names = robot_joint_names
        self._encoder = None if robot_joint_names is None else JointStateEncoder(
            robot_joint_names)
        fmt = {"format": "torchpromp-recording", "format_version": FORMAT_VERSION,
               "torchpromp_version": _library_version(), "mcap_version": _mcap_version,
               "compression": compression or "none"}
        self._file = open(self.path, "wb")  # closed in close()
        self._sink = McapSink(
            self._file, None if compression == "none" else compression,
            library=f"torchpromp/{fmt['torchpromp_version']} mcap-python/{_mcap_version}",
            metadata=[("torchpromp.format", fmt), ("torchpromp.run", metadata)],
            schemas=_default_schemas(),
            channels=[(topic, enc, sid, {}) for topic, enc, sid in _CHANNELS]
            + ([(TOPIC_ROBOT_DESCRIPTION, "cdr", SCHEMA_STRING, {})]
               if robot_description is not None else [])
            + ([(TOPIC_TF, "cdr", SCHEMA_TF, {})] if self._tf is not None else []))
        self._file.flush()  # header and metadata reach the OS before any trajectory
        self._primitives: set[str] = set()
        # standalone messages (topic, data) waiting for the next chunk
        self._pending: list[tuple[str, bytes]] = []
        if robot_description is not None:
            raw = robot_description.encode() + b"\0"  # CDR string: u32 length incl. NUL
            self._pending.append((TOPIC_ROBOT_DESCRIPTION,
                                  b"\x00\x01\x00\x00" + struct.pack("<I", len(raw)) + raw))
        self._first = first_index
        self._count = first_index
        self._clock_ns: int | None = None  # set by the first trajectory (first_index)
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
                self._write_pending(self._clock_ns or 0)
            self._sink.finish()
        finally:
            self._file.close()

    def _write_pending(self, log_time: int) -> None:
        """The standalone messages as a chunk of their own (trajectory chunks hold one
        trajectory each, so a merge can copy them)."""
        if not self._pending:
            return
        for topic, data in self._pending:
            self._sink.add(topic, 0 if topic == TOPIC_ROBOT_DESCRIPTION else log_time, data)
        self._pending.clear()
        self._sink.commit(self._fsync)

    @property
    def n_trajectories(self) -> int:
        """Trajectories written (copied ones included)."""
        return self._count - self._first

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
        link_poses: Tensor | None = None,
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
            Named tensors (via-points, ``xi``, ...), stored exactly. Two names are the
            lift's and are checked: ``"branch"``, an integer tensor of shape ``()``
            (0: the recipe's home elbow side, 1: the mirrored elbow; also written to the
            record's ``info["branch"]``), and ``"swivel"``, the elbow's swivel angle per
            frame ``(T,)`` in radians.
        obstacles, obstacle_radii:
            Obstacle centres ``(O, c)`` and radii ``(O,)``; drawn in Foxglove when ``c``
            is 2 or 3 as the recorder's ``obstacle_shape`` says (2-D centres at
            ``obstacle_height``).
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
        link_poses:
            Root-frame poses ``(T, F, 4, 4)`` of the recorder's ``kinematics`` frames (what
            ``Kinematics.frame_poses(q)`` returns): the ``/tf`` messages. Without them
            (the usual case, and cheaper) they are computed from ``q``.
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
            self._encoder = JointStateEncoder(self._names)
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
        branch = ctx.get("branch")
        if branch is not None and (branch.shape != () or branch.dtype not in (
                torch.int64, torch.int32) or int(branch) not in (0, 1)):
            raise ValueError(f"context['branch'] must be an integer tensor of shape () that is "
                             f"0 or 1, got {tuple(branch.shape)} {branch.dtype}")
        swivel = ctx.get("swivel")
        if swivel is not None and (swivel.shape != (n_t,) or not swivel.is_floating_point()):
            raise ValueError(f"context['swivel'] must be a floating-point tensor (T={n_t},), "
                             f"got {tuple(swivel.shape)} {swivel.dtype}")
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
        if branch is not None:
            info["branch"] = int(branch)
        for k, v in info.items():
            if not isinstance(k, str) or not (v is None or isinstance(v, str | bool | int)
                                              or (isinstance(v, float) and math.isfinite(v))):
                raise TypeError(f"info must map str to str, bool, int, finite float or None; "
                                f"got {k!r}: {type(v).__name__}")

        tf_rel = None
        if self._tf is not None and link_poses is not None:
            poses = _as_tensor(link_poses, "link_poses")
            n_f = len(self._tf.frames)
            if poses.shape != (n_t, n_f, 4, 4) or not poses.is_floating_point():
                raise ValueError(f"link_poses must have shape (T={n_t}, {n_f}, 4, 4) (the "
                                 f"kinematics' frames {self._tf.frames}), got "
                                 f"{tuple(poses.shape)}")
            tf_rel = relative_transforms(poses.to(torch.float64).numpy())

        # Timeline: this trajectory starts where the previous one ended plus the gap; the
        # first one at first_index * (its span + gap), where a run's merged file has it.
        rel = np.rint((t64 - t64[0]).numpy() * 1e9).astype(np.int64)
        if self._clock_ns is None:
            self._clock_ns = self._first * (int(rel[-1]) + self._gap_ns)
        start = self._clock_ns
        stamps = start + rel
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
        every_step, sel = steps.size == n_t, torch.from_numpy(steps)

        def shown(x):  # the shown steps of an array or tensor (every step: no copy)
            return x if every_step else x[steps] if isinstance(x, np.ndarray) else x[sel]
        q64 = shown(q.to(torch.float64).numpy())
        view_stamps = shown(stamps)
        joints = self._encoder.encode(view_stamps, q64, shown(qd.to(torch.float64).numpy()))
        tf = None
        if self._tf is not None:
            tf_rel = self._chain_tf.relative(q64) if tf_rel is None else shown(tf_rel)
            tf = self._tf.encode(view_stamps, tf_rel)
        ee_msg = None if ee is None else self._poses_message(start, shown(ee))
        scene_msg = self._scene_message(start, index, obs, radii, None if tube_t is None
                                        else (shown(tube_t[0]), shown(tube_t[1])))

        # Every payload is built: from here on nothing can fail half-way through.
        sink = self._sink
        self._write_pending(start)
        sink.add_batch(TOPIC_JOINT_STATES, view_stamps, steps, joints)
        if tf is not None:
            sink.add_batch(TOPIC_TF, view_stamps, steps, tf)
        if ee_msg is not None:
            sink.add(TOPIC_EE_PATH, start, ee_msg, index)
        sink.add(TOPIC_SCENE, start, scene_msg, index)
        sink.add(TOPIC_TRAJECTORY, start, record, index)  # the commit record, last
        sink.commit(self._fsync)
        self._count += 1
        self._clock_ns = int(stamps[-1]) + self._gap_ns
        return index

    # ------------------------------------------------------------------ merging
    def append_recording(self, path: str | os.PathLike) -> int:
        """Append the trajectories of a finished recording; returns how many.

        Where ``path`` was written with this recorder's options and continues its
        timeline (a shard recorded with ``first_index`` = this file's count, as
        ``torchpromp generate`` writes them), its trajectory chunks are copied as bytes
        after both of the file's CRCs are checked, and only its primitives are decoded.
        Otherwise each trajectory is read back and written again, with the same result
        as writing it here in the first place (``/tf`` recomputed from ``q``)."""
        from .mcap_reader import copyable_chunks, read_recording

        self._check_open()
        plan = copyable_chunks(path, self._sink, self._count, self._clock_ns, self._gap_ns)
        if plan is None:
            shard = read_recording(path)
            ids = {pid: self.add_primitive(p.promp(), p.name)
                   for pid, p in shard.primitives.items()}
            for r in shard.trajectories:
                self.write_trajectory(
                    r.t, r.q, r.qd, primitive=ids.get(r.primitive), context=r.context,
                    obstacles=r.obstacles, obstacle_radii=r.obstacle_radii, status=r.status,
                    ee_path=r.ee_path, tube=r.tube, weights=r.weights, mean=r.mean,
                    cov_factor=r.cov_factor, info=r.info)
            return len(shard.trajectories)
        for pid, data in plan.primitives:
            if pid not in self._primitives:
                self._primitives.add(pid)
                self._pending.append((TOPIC_PRIMITIVE, data))
        if plan.chunks:
            self._write_pending(plan.chunks[0].message_start_time)
            with open(path, "rb") as f:
                self._sink.copy_chunks(f, plan.chunks, plan.counts)
            self._sink.commit(self._fsync)
            self._count += plan.n_trajectories
            self._clock_ns = plan.end_ns + self._gap_ns
        return plan.n_trajectories

    # ------------------------------------------------------------- Foxglove views
    def _poses_message(self, start: int, ee: Tensor) -> bytes:
        return poses_in_frame(start, self.frame_id, _xyz3(ee))

    def _scene_message(self, start: int, index: int, obs: Tensor | None,
                       radii: Tensor | None, tube: tuple[Tensor, Tensor] | None) -> bytes:
        entities = []
        if obs is not None and obs.shape[1] in (2, 3) and obs.shape[0] > 0:
            entities.append(("obstacles", self._obstacles(obs, radii)))
        if tube is not None:
            mean = _xyz3(tube[0])
            # the band's ellipsoids overlap at every step: at most _TUBE_SPHERES of them
            # (and the last) draw the same band for a third of the bytes
            every = -(-len(mean) // _TUBE_SPHERES)
            keep = np.arange(0, len(mean), every)
            if (len(mean) - 1) % every:
                keep = np.append(keep, len(mean) - 1)
            two_sd = 4.0 * np.abs(_xyz3(tube[1]))[keep]  # +/- 2 std (z = 0 when planar)
            entities.append(("tube", {"spheres": np.concatenate([mean[keep], two_sd], 1),
                                      "line": mean}))
        return self._scene.encode(start, index, entities)

    def _obstacles(self, obs: Tensor, radii: Tensor | None) -> dict[str, np.ndarray]:
        """The obstacles entity's ``spheres`` or ``cylinders`` ``(O, 6)``: centre and
        size; a vertical cylinder stands from ``z + bottom`` to ``z + top`` (its pose
        is its centre)."""
        shape, height, extent = self._obstacle_view
        centres = obs.to(torch.float64).numpy()
        if centres.shape[1] == 2:
            centres = np.concatenate([centres, np.full((centres.shape[0], 1), height)], 1)
        d = 2 * (np.full(centres.shape[0], 0.02) if radii is None else
                 radii.to(torch.float64).numpy())
        if shape == "sphere":
            return {"spheres": np.stack([*centres.T, d, d, d], 1)}
        bottom, top = extent
        x, y, z = centres.T
        return {"cylinders": np.stack([x, y, z + (bottom + top) / 2, d, d,
                                       np.full_like(d, top - bottom)], 1)}


_OBSTACLE_RGBA = (0.85, 0.2, 0.2, 0.8)
_TUBE_RGBA = (0.2, 0.4, 0.9, 0.15)
_LINE_RGBA = (0.1, 0.2, 0.8, 1.0)
_TUBE_SPHERES = 40


def _xyz3(x: Tensor) -> np.ndarray:
    """``(N, 2|3)`` -> ``(N, 3)`` float64 (``z = 0`` for planar points)."""
    a = x.to(torch.float64).numpy()
    if a.shape[1] == 2:
        a = np.concatenate([a, np.zeros((a.shape[0], 1))], axis=1)
    return a

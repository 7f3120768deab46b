"""Writing LeRobot datasets (format v3.0): export of generated trajectories, and a
streaming merge of per-shard datasets.

What lerobot 0.4.4's own writer does, per episode (``add_frame`` x T, then
``save_episode``): a Python dict per frame, a pandas lookup of the task per frame, a
``datasets.Dataset.from_dict`` with its fingerprint hashing (about half of the time),
``compute_episode_stats`` (per-column 5,000-bin histograms in a Python loop, a third),
and ``info.json``/``stats.json`` rewritten (stats re-aggregated) after every episode;
the data parquet gets one row group per episode and its open writer keeps every row
group's metadata until ``finalize``. ``save_episode(episode_data=...)`` takes a whole
episode buffer as arrays, but runs the same steps (measured: ~0.8x the time of the
frame-by-frame path), so lerobot's writer cannot be made several times faster by
calling it differently.

So this module writes the same files with pyarrow directly, a row group of episodes
as whole arrays: the data table (the schema lerobot derives from the features, with its
``huggingface`` metadata), per-episode stats equal to ``compute_episode_stats``'s
(:mod:`torchpromp.io.lerobot_stats`: the same histogram quantiles, batched over the
row group's episodes; tested against lerobot's), the episodes metadata table
(lerobot's columns), ``tasks.parquet`` and ``info.json``; the dataset stats are
lerobot's ``aggregate_stats`` over the episodes, one row group at a time. Files are
written when a row group fills (``EPISODES_PER_GROUP``) and at
:meth:`LeRobotWriter.close`; ``stats.json`` has sorted keys (lerobot's iterates a
set), so the whole folder is a function of the episodes, byte for byte. Writing needs
no lerobot import (:mod:`torchpromp.io.lerobot_format` restates the few pieces of its
format that it uses); the result is read with lerobot's own
``LeRobotDataset(repo_id, root=...)``.

Scale-out: each worker writes its shard's episodes with its own :class:`LeRobotWriter`
(an ordinary, loadable dataset); :func:`~torchpromp.io.lerobot_merge.merge_lerobot`
streams the shards, one row group at a time, into the final dataset through the same
sink, so memory stays flat in the number of episodes and the merged folder is
byte-identical to a direct export of the same episodes in the same order.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch import Tensor

from . import lerobot_format as fmt
from .lerobot_stats import aggregate_stats, episode_stats, feature_stats, stack_stats
from .parquet_pages import PARQUET_WRITE_OPTIONS

__all__ = ["Episode", "LeRobotWriter", "export_lerobot", "feature_stats", "lerobot_features"]

DEFAULT_REPO_ID = "torchpromp/generated"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
ENV_KEY = "observation.environment_state"
BRANCH_KEY = "observation.branch"  # the lift's elbow branch, constant per episode
SWIVEL_KEY = "observation.swivel"  # the elbow's swivel angle per frame (rad)
# Episodes per parquet row group (data and episodes metadata); part of the layout, so a
# merge must use the same value as the direct export it is to equal.
EPISODES_PER_GROUP = 64
# Frames per data file (None: lerobot's data_files_size_in_mb over the uncompressed row
# width); like the row groups, the same for a merge and the export it is to equal.
FRAMES_PER_FILE: int | None = None


# --------------------------------------------------------------------- episodes
@dataclass
class Episode:
    """One trajectory to export.

    t ``(T,)`` times (must be ``k / fps``; None means exactly that), q ``(T, d)``
    joint positions, qd ``(T, d)`` joint velocities, env ``(e,)`` (constant over the
    episode) or ``(T, e)`` environment state, task a description.
    """

    q: Any
    qd: Any
    t: Any = None
    env: Any = None
    task: str | None = None


def lerobot_features(n_dof: int, env_dim: int = 0, dof_names: Sequence[str] | None = None,
                     env_names: Sequence[str] | None = None, branch: bool = False,
                     swivel: bool = False) -> dict[str, dict]:
    """The lerobot feature spec of an exported dataset (shapes are tuples, float32), with
    ``observation.branch`` ((1,) int64: 0 the recipe's home elbow side, 1 the mirrored
    elbow) and ``observation.swivel`` ((1,) float32, rad) when asked for: scalar columns,
    as lerobot stores every (1,) feature."""
    # lerobot 0.4.4 maps shape-(1,) features to scalar columns; its reader and stats then
    # see (T,) arrays where these datasets have vectors: refuse early.
    if isinstance(n_dof, bool) or not isinstance(n_dof, int) or n_dof < 2:
        raise ValueError(f"n_dof must be an int >= 2 (lerobot 0.4.4 cannot write the "
                         f"length-1 action of a 1-DoF primitive), got {n_dof!r}")
    if isinstance(env_dim, bool) or not isinstance(env_dim, int) or env_dim < 0 or env_dim == 1:
        raise ValueError(f"env_dim must be 0 or an int >= 2 (lerobot 0.4.4 cannot write "
                         f"length-1 features; pad with a constant column), got {env_dim!r}")
    names = list(dof_names) if dof_names is not None else [f"q{j}" for j in range(n_dof)]
    if len(names) != n_dof:
        raise ValueError(f"dof_names must have {n_dof} entries, got {len(names)}")
    features = {
        STATE_KEY: {"dtype": "float32", "shape": (2 * n_dof,),
                    "names": [*names, *(f"{n}_vel" for n in names)]},
        ACTION_KEY: {"dtype": "float32", "shape": (n_dof,), "names": list(names)},
    }
    if env_dim:
        if env_names is not None and len(env_names) != env_dim:
            raise ValueError(f"env_names must have {env_dim} entries, got {len(env_names)}")
        features[ENV_KEY] = {"dtype": "float32", "shape": (env_dim,),
                             "names": list(env_names) if env_names is not None else None}
    if branch:
        features[BRANCH_KEY] = {"dtype": "int64", "shape": (1,), "names": ["branch"]}
    if swivel:
        features[SWIVEL_KEY] = {"dtype": "float32", "shape": (1,), "names": ["swivel"]}
    return features


def _as_f32(x, name: str) -> np.ndarray:
    """Any tensor/array-like -> a C-contiguous float32 numpy array on the CPU."""
    if isinstance(x, Tensor):
        x = x.detach().to("cpu")
        if not x.is_floating_point():
            x = x.double()
        x = x.numpy()
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.number):
        raise TypeError(f"{name} must be numeric, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    return a


def _sorted_json(data: dict, path: Path) -> None:
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False, sort_keys=True))


# ------------------------------------------------------------------------- sink
#: The three columns a dataset numbers globally; the sink sets them (and their stats).
_GLOBAL = ("episode_index", "index", "task_index")


@dataclass
class _Pending:
    """One episode waiting for its row group: its data ``columns`` (``(T,)`` or
    ``(T, c)``, every feature but the global index columns), the per-episode stats given
    for some of them (row ``row`` of ``stats[key][stat]``, a block of episodes' stats;
    the rest are computed at the flush), its ``tasks`` and per-frame
    ``task_index (T,)``, and where it goes."""

    columns: dict[str, np.ndarray]
    stats: dict[str, dict[str, np.ndarray]]
    row: int
    tasks: list[str]
    task_index: np.ndarray
    episode: int
    start: int
    chunk: int
    file: int

    @property
    def length(self) -> int:
        return self.task_index.shape[0]


class _Sink:
    """The files of one dataset, written in row groups of ``EPISODES_PER_GROUP`` episodes.
    Takes each episode's data columns (and, where it has them, its per-episode stats);
    numbers the episodes, frames and tasks; computes the missing stats a row group at a
    time (:func:`~torchpromp.io.lerobot_stats.episode_stats`, batched over the
    episodes). :class:`LeRobotWriter` and :func:`merge_lerobot` both feed it."""

    def __init__(self, root: Path, fps: int, features: dict, robot_type: str | None) -> None:
        import pyarrow as pa

        if root.exists() and any(root.iterdir()):
            raise FileExistsError(f"root {root} exists and is not empty")
        self._pa = pa
        self.root, self.fps = root, fps
        self.features = {**features, **fmt.DEFAULT_FEATURES}
        self.info = fmt.create_empty_dataset_info(fps, self.features, robot_type)
        self.schema = fmt.arrow_schema(self.features)
        width = sum(4 * math.prod(f["shape"]) if f["dtype"] == "float32" else
                    8 * math.prod(f["shape"]) for f in self.features.values())
        # lerobot rolls files by measured size; this rule uses the uncompressed row width
        # so that it depends on the content only (direct export == merge, byte for byte)
        self.frames_per_file = FRAMES_PER_FILE or max(
            1, self.info["data_files_size_in_mb"] * 2**20 // width)
        self.tasks: dict[str, int] = {}
        self.n_episodes = self.n_frames = 0
        self.chunk = self.file = 0
        self._file_frames = 0
        self._pending: list[_Pending] = []
        self._local: dict[int, dict] = {}  # T -> stats of frame_index and timestamp
        self.stats: dict | None = None
        self._writers: tuple[Any, Any] | None = None
        root.mkdir(parents=True, exist_ok=True)

    def task_index(self, task: str) -> int:
        return self.tasks.setdefault(task, len(self.tasks))

    def add(self, columns: dict[str, np.ndarray], tasks: list[str],
            task_index: np.ndarray | None = None,
            stats: dict[str, dict[str, np.ndarray]] | None = None, row: int = 0) -> None:
        """One episode: ``columns`` by feature name (``timestamp`` and ``frame_index``
        may be left out: ``k / fps`` and ``k`` then), its ``tasks`` (registered here) and
        the frames' task indices in this dataset (default: all the first task's),
        ``stats[key][stat][row]`` per-episode stats to copy instead of computing them
        (a block of episodes' stats, ``(E, c)`` arrays, shared by them)."""
        n = next(iter(columns.values())).shape[0]
        if self._file_frames and self._file_frames + n > self.frames_per_file:
            self._flush()
            self._close_files()
            self.chunk, self.file = fmt.update_chunk_file_indices(
                self.chunk, self.file, self.info["chunks_size"])
            self._file_frames = 0
        ids = [self.task_index(t) for t in tasks]
        if task_index is None:
            task_index = np.full(n, ids[0], dtype=np.int64)
        self._pending.append(_Pending(dict(columns), stats or {}, row, list(tasks),
                                      task_index, self.n_episodes, self.n_frames,
                                      self.chunk, self.file))
        self.n_episodes += 1
        self.n_frames += n
        self._file_frames += n
        if len(self._pending) >= EPISODES_PER_GROUP:
            self._flush()

    def _columns(self, ep: _Pending) -> dict[str, np.ndarray]:
        """Every data column of ``ep``, in the features' order."""
        n = ep.length
        own = ep.columns
        frame = own.get("frame_index")
        if frame is None:
            frame = np.arange(n, dtype=np.int64)
        glob = {"frame_index": frame,
                "episode_index": np.full(n, ep.episode, dtype=np.int64),
                "index": np.arange(ep.start, ep.start + n, dtype=np.int64),
                "task_index": ep.task_index}
        if "timestamp" not in own:  # lerobot's k / fps, stored as float32
            glob["timestamp"] = (frame / self.fps).astype(np.float32)
        return {k: own[k] if k in own else glob[k] for k in self.features}

    def _episode_stats(self, pending: list[_Pending], columns: list[dict]
                       ) -> dict[str, dict[str, np.ndarray]]:
        """The row group's per-episode stats, stacked: ``[key][stat]`` is ``(E, c)``
        (float64 or int64, as the episodes parquet stores them); the given ones copied,
        the others computed, batched over the episodes of one length."""
        out: dict[str, dict[str, np.ndarray]] = {}
        for k in self.features:
            given = [i for i, ep in enumerate(pending) if k in ep.stats]
            local = k in ("timestamp", "frame_index")
            rows: dict[str, list] = {}
            todo: dict[int, list[int]] = {}  # length -> episodes
            for i, ep in enumerate(pending):
                if k in ep.stats:
                    continue
                if local and k not in ep.columns:  # the same for every episode of a length
                    rows.setdefault("cached", []).append((i, self._local_stats(ep.length)[k]))
                else:
                    todo.setdefault(ep.length, []).append(i)
            parts: list[tuple[list[int], dict[str, np.ndarray]]] = []
            if given:  # rows of the episodes' blocks, each block's taken at once
                blocks: dict[int, tuple[dict, list[int]]] = {}
                for i in given:
                    blocks.setdefault(id(pending[i].stats), (pending[i].stats[k], []))[1].append(
                        pending[i].row)
                parts.append((given, {s: np.concatenate([b[s][r] for b, r in blocks.values()])
                                      for s in pending[given[0]].stats[k]}))
            for i, st in rows.get("cached", []):
                parts.append(([i], {s: v[None] for s, v in st.items()}))
            for n, idx in todo.items():
                x = np.stack([columns[i][k] for i in idx]).reshape(len(idx), n, -1)
                parts.append((idx, {s: _plain(v) for s, v in episode_stats(x).items()}))
            if len(parts) == 1 and parts[0][0] == list(range(len(pending))):
                out[k] = parts[0][1]
                continue
            order = np.argsort(np.concatenate([idx for idx, _ in parts]), kind="stable")
            out[k] = {s: np.concatenate([st[s] for _, st in parts])[order] for s in parts[0][1]}
        return out

    def _local_stats(self, n: int) -> dict:
        """Stats of ``frame_index`` and ``timestamp`` (from the float64 ``k / fps``, as
        lerobot's buffer holds them) of an episode of ``n`` frames: the same for every
        episode of that length."""
        if n not in self._local:
            frame = np.arange(n, dtype=np.int64)
            self._local[n] = {
                k: {s: _plain(v[0]) for s, v in episode_stats(x.reshape(1, n, 1)).items()}
                for k, x in (("timestamp", frame / self.fps), ("frame_index", frame))}
        return self._local[n]

    def _flush(self) -> None:
        if not self._pending:
            return
        import pyarrow.parquet as pq

        pa = self._pa
        pending = self._pending
        columns = [self._columns(ep) for ep in pending]
        stats = self._episode_stats(pending, columns)
        data = pa.Table.from_arrays(
            [fmt.arrow_array(np.concatenate([c[k] for c in columns])) for k in self.features],
            schema=self.schema)
        meta = self._episodes_table(pending, stats)
        if self._writers is None:
            paths = [self.root / p.format(chunk_index=self.chunk, file_index=self.file)
                     for p in (fmt.DEFAULT_DATA_PATH, fmt.DEFAULT_EPISODES_PATH)]
            for p in paths:
                p.parent.mkdir(parents=True, exist_ok=True)
            # dictionaries for the integer columns only: on float columns (every value
            # distinct) they cost 5x the time of the whole write and give larger files
            ints = [k for k, f in self.features.items() if f["dtype"] != "float32"
                    and tuple(f["shape"]) == (1,)]
            self._writers = tuple(pq.ParquetWriter(p, schema=s, use_dictionary=d,
                                                   **PARQUET_WRITE_OPTIONS)
                                  for p, s, d in zip(paths, (self.schema, meta.schema),
                                                     (ints, True), strict=True))
        self._writers[0].write_table(data)
        self._writers[1].write_table(meta.cast(self._writers[1].schema))
        if self.stats is not None:  # the dataset so far, then this row group's episodes
            stats = stack_stats([{k: {s: v[None] for s, v in d.items()}
                                  for k, d in self.stats.items()}, stats])
        self.stats = aggregate_stats(stats)
        self._pending = []

    def _episodes_table(self, pending: list[_Pending], stats: dict):
        """The episodes metadata rows of a row group, lerobot's columns in its order."""
        pa = self._pa
        ints = {"episode_index": [ep.episode for ep in pending], "tasks": None,
                "length": [ep.length for ep in pending],
                "data/chunk_index": [ep.chunk for ep in pending],
                "data/file_index": [ep.file for ep in pending],
                "dataset_from_index": [ep.start for ep in pending],
                "dataset_to_index": [ep.start + ep.length for ep in pending]}
        cols = {k: fmt.arrow_array(np.array(v, dtype=np.int64)) for k, v in ints.items()
                if v is not None}
        cols["tasks"] = fmt.arrow_string_lists([ep.tasks for ep in pending])
        cols = {k: cols[k] for k in ints}
        for key in self.features:
            for s, v in stats[key].items():
                cols[f"stats/{key}/{s}"] = fmt.arrow_lists(v)
        for k in ("chunk_index", "file_index"):
            cols[f"meta/episodes/{k}"] = fmt.arrow_array(
                np.array([getattr(ep, k[:-6]) for ep in pending], dtype=np.int64))
        return pa.Table.from_arrays(list(cols.values()), names=list(cols))

    def _close_files(self) -> None:
        if self._writers is not None:
            for w in self._writers:
                w.close()
            self._writers = None

    def close(self) -> None:
        """Write the pending row group, the parquet footers and the metadata files."""
        self._flush()
        self._close_files()
        if self.tasks:
            fmt.write_tasks(self.tasks, self.root)
        self.info.update(total_episodes=self.n_episodes, total_frames=self.n_frames,
                         total_tasks=len(self.tasks),
                         splits={"train": f"0:{self.n_episodes}"} if self.n_episodes else {})
        # insertion order: the features' column order
        fmt.write_json(self.info, self.root / fmt.INFO_PATH)
        if self.stats is not None:
            _sorted_json(fmt.serialize_stats(self.stats), self.root / fmt.STATS_PATH)


def _plain(v: np.ndarray) -> np.ndarray:
    """A stat as it reads back from the episodes parquet (float64 or int64): the dataset
    stats are aggregated from these, so a merge (which only has the stored values)
    aggregates the same numbers as the direct export."""
    return v.astype(np.int64 if np.issubdtype(v.dtype, np.integer) else np.float64)


# ----------------------------------------------------------------------- writer
class LeRobotWriter:
    """Write trajectories as a LeRobot dataset (v3.0), one episode per trajectory.

    Parameters
    ----------
    root:
        Dataset directory; must not exist or be empty.
    fps:
        Sampling rate (a positive int, as lerobot stores it); frame ``k`` is at ``k / fps``.
    n_dof, env_dim:
        Joint count ``d`` and environment-state length ``e`` (0: no such feature).
    repo_id:
        The dataset's name (only a label for a dataset on disk).
    task:
        Default task string for episodes added without one.
    robot_type, dof_names, env_names:
        Stored in the dataset's metadata.
    branch, swivel:
        Also write ``observation.branch`` / ``observation.swivel`` (then every episode
        must give them to :meth:`add_episode`).

    Episodes are buffered per row group (``EPISODES_PER_GROUP``); use as a context
    manager, or call :meth:`close`, which writes the parquet footers and the metadata:
    a killed writer leaves an unreadable dataset (``count_episodes`` returns None).
    """

    def __init__(self, root: str | Path, fps: int, n_dof: int, env_dim: int = 0, *,
                 repo_id: str = DEFAULT_REPO_ID, task: str = "reach",
                 robot_type: str | None = None, dof_names: Sequence[str] | None = None,
                 env_names: Sequence[str] | None = None, branch: bool = False,
                 swivel: bool = False) -> None:
        if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
            raise ValueError(f"fps must be a positive int, got {fps!r}")
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        features = lerobot_features(n_dof, env_dim, dof_names, env_names, branch, swivel)
        self.branch, self.swivel = bool(branch), bool(swivel)
        self.root = Path(root)
        self.repo_id = repo_id
        self.fps, self.n_dof, self.env_dim, self.task = fps, n_dof, env_dim, task
        self._sink = _Sink(self.root, fps, features, robot_type)
        self._closed = False

    @property
    def num_episodes(self) -> int:
        """Episodes added so far."""
        return self._sink.n_episodes

    def add_episode(self, t, q, qd, env=None, task: str | None = None, branch=None,
                    swivel=None) -> None:
        """Write one trajectory as one episode.

        t ``(T,)`` or None, q ``(T, d)``, qd ``(T, d)``, env ``(e,)`` or ``(T, e)``
        (tensors of any float dtype and device, or arrays), branch an int (0 or 1) or
        a tensor of shape ``()``, swivel ``(T,)``. ``t`` is checked against
        ``k / fps`` (to ``1e-6 T`` of a frame, which lets float32 grids through) and
        the frames are stored at exactly ``k / fps``.
        """
        if self._closed:
            raise RuntimeError("the writer is closed")
        q, qd = _as_f32(q, "q"), _as_f32(qd, "qd")
        d = self.n_dof
        if q.ndim != 2 or q.shape[1] != d or q.shape[0] < 1:
            raise ValueError(f"q must have shape (T, {d}) with T >= 1, got {q.shape}")
        n_t = q.shape[0]
        if qd.shape != q.shape:
            raise ValueError(f"qd must have the shape of q {q.shape}, got {qd.shape}")
        if t is not None:
            t = np.asarray(t.detach().cpu() if isinstance(t, Tensor) else t, dtype=np.float64)
            if t.shape != (n_t,):
                raise ValueError(f"t must have shape ({n_t},) to match q, got {t.shape}")
            err = np.abs(t * self.fps - np.arange(n_t)).max()
            # a float32 time grid is off by ~6e-8 k frames; a wrong grid by ~1 frame
            if not err <= 1e-6 * max(1, n_t):
                raise ValueError(f"t must be sampled exactly at k / fps = k / {self.fps}; "
                                 f"it is off by up to {err:.3g} frames")
        columns = {STATE_KEY: np.concatenate([q, qd], axis=1),
                   # the commanded position at frame k is where the robot goes next
                   ACTION_KEY: np.concatenate([q[1:], q[-1:]], axis=0)}
        if self.env_dim:
            if env is None:
                raise ValueError(f"env is required: the dataset has env_dim={self.env_dim}")
            env = _as_f32(env, "env")
            if env.shape == (self.env_dim,):
                env = np.broadcast_to(env, (n_t, self.env_dim))
            elif env.shape != (n_t, self.env_dim):
                raise ValueError(f"env must have shape ({self.env_dim},) or ({n_t}, "
                                 f"{self.env_dim}), got {env.shape}")
            columns[ENV_KEY] = np.ascontiguousarray(env)
        elif env is not None and np.size(env):
            raise ValueError("env given but the dataset has env_dim=0")
        for key, flag, value in ((BRANCH_KEY, self.branch, branch),
                                 (SWIVEL_KEY, self.swivel, swivel)):
            if flag != (value is not None):
                raise ValueError(f"{key.split('.')[1]} must be given exactly when the writer "
                                 f"was made with {key.split('.')[1]}=True")
        if self.branch:
            b = np.asarray(branch.detach().cpu() if isinstance(branch, Tensor) else branch)
            if b.shape != () or not np.issubdtype(b.dtype, np.integer) or int(b) not in (0, 1):
                raise ValueError(f"branch must be an integer 0 or 1 of shape (), got {branch!r}")
            columns[BRANCH_KEY] = np.full(n_t, int(b), dtype=np.int64)
        if self.swivel:
            sw = _as_f32(swivel, "swivel")
            if sw.shape != (n_t,):
                raise ValueError(f"swivel must have shape ({n_t},), got {sw.shape}")
            columns[SWIVEL_KEY] = sw
        task = self.task if task is None else task
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        self._add(columns, task)

    def add_episodes(self, q, qd, env=None, tasks: Sequence[str] | str | None = None,
                     t=None) -> None:
        """Write a batch of equal-length trajectories, one episode each, in order:
        q, qd ``(E, T, d)``, env ``(E, e)`` or ``(E, T, e)``, tasks one string or E,
        t ``(T,)`` shared or None. Same checks and result as E calls of
        :meth:`add_episode` (lerobot's per-episode stats are per episode, so the
        episodes are still summarised one by one)."""
        q_all, qd_all = _as_f32(q, "q"), _as_f32(qd, "qd")
        if q_all.ndim != 3 or qd_all.shape != q_all.shape:
            raise ValueError(f"q and qd must have the same shape (E, T, d), got {q_all.shape} "
                             f"and {qd_all.shape}")
        n_ep = q_all.shape[0]
        if tasks is None or isinstance(tasks, str):
            tasks = [tasks] * n_ep
        if len(tasks) != n_ep:
            raise ValueError(f"tasks must be one string or {n_ep}, got {len(tasks)}")
        if self.env_dim and env is not None:
            env = _as_f32(env, "env")
            if env.shape[:1] != (n_ep,):
                raise ValueError(f"env must have {n_ep} rows (one per episode), got {env.shape}")
        for i in range(n_ep):
            self.add_episode(t, q_all[i], qd_all[i], None if env is None else env[i], tasks[i])

    def _add(self, columns: dict[str, np.ndarray], task: str) -> None:
        # the sink numbers the frames and computes the stats a row group at a time
        self._sink.add(columns, [task])

    def close(self) -> None:
        """Finish the dataset (last row group, parquet footers, metadata); idempotent."""
        if not self._closed:
            self._closed = True
            self._sink.close()

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _episode_fields(ep) -> tuple:
    """(t, q, qd, env, task) of an Episode, a mapping, or an object with those attributes."""
    get = ep.get if isinstance(ep, Mapping) else (lambda k, default=None: getattr(ep, k, default))
    q, qd = get("q"), get("qd")
    if q is None or qd is None:
        raise ValueError("every episode needs q and qd (as keys or attributes)")
    return get("t"), q, qd, get("env"), get("task")


def export_lerobot(root: str | Path, episodes: Iterable, fps: int, repo_id: str = DEFAULT_REPO_ID,
                   *, task: str = "reach", robot_type: str | None = None,
                   dof_names: Sequence[str] | None = None,
                   env_names: Sequence[str] | None = None) -> int:
    """Write trajectories to a new LeRobot dataset at ``root``; returns the episode count.

    ``episodes`` is any iterable (a generator streams: memory is one row group) of
    :class:`Episode`, mappings, or objects with ``q (T, d)``, ``qd (T, d)`` and
    optionally ``t (T,)``, ``env (e,)`` and ``task``. ``d`` and ``e`` come from the
    first episode and must stay fixed. The dataset is finalised even if writing fails
    midway, so what was written stays readable.
    """
    it: Iterator = iter(episodes)
    try:
        first = next(it)
    except StopIteration:
        raise ValueError("episodes is empty: nothing to export") from None
    _, q, _, env, _ = _episode_fields(first)
    n_dof = int(np.shape(q)[-1])
    env_dim = 0 if env is None else int(np.shape(env)[-1])
    writer = LeRobotWriter(root, fps, n_dof, env_dim, repo_id=repo_id, task=task,
                           robot_type=robot_type, dof_names=dof_names, env_names=env_names)
    try:
        writer.add_episode(*_episode_fields(first))
        del first
        for ep in it:
            writer.add_episode(*_episode_fields(ep))
    finally:
        writer.close()
    return writer.num_episodes

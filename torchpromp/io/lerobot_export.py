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

So this module writes the same files with pyarrow directly, one episode as whole
arrays: the data table (the schema lerobot derives from the features, with its
``huggingface`` metadata), per-episode stats equal to ``compute_episode_stats``'s
(the same histogram quantiles, vectorised over columns; tested against lerobot's),
the episodes metadata table (lerobot's columns), ``tasks.parquet`` (lerobot's
``write_tasks``) and ``info.json`` (lerobot's ``create_empty_dataset_info``); the
dataset stats are lerobot's ``aggregate_stats`` over the episodes, one row group at a
time. Files are written when a row group fills (``episodes_per_group``) and at
:meth:`LeRobotWriter.close`; ``stats.json`` has sorted keys (lerobot's iterates a
set), so the whole folder is a function of the episodes, byte for byte. The result is
read with lerobot's own ``LeRobotDataset(repo_id, root=...)``.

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
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # lerobot's DEFAULT_QUANTILES
_BINS = 5000  # lerobot's RunningQuantileStats num_quantile_bins


def _lerobot_utils():
    """lerobot's dataset helpers, imported lazily (an optional, heavy dependency)."""
    try:
        from lerobot.datasets import compute_stats, utils
    except ImportError as exc:  # pragma: no cover - exercised only without lerobot
        raise ImportError("LeRobot I/O needs lerobot's dataset side: "
                          "pip install 'torchpromp[lerobot]' (see the README)") from exc
    return utils, compute_stats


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


# ------------------------------------------------------------------------ stats
def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """lerobot's ``get_feature_stats(x, axis=0, keepdims=x.ndim == 1)`` for ``x (T,)`` or
    ``(T, c)``: min, max, mean, std, count and the histogram quantiles q01..q99 of
    ``RunningQuantileStats`` (5,000 bins between min and max, linear within a bin),
    with the same floating-point operations, vectorised over the columns.

    The cumulative histogram is never built: with ``s`` the sorted column and ``e`` the
    bin edges, ``cumsum[j] = #(s < e[j+1])`` (the last bin is closed), so the bin
    holding the ``c = q T``-th value is ``#(e[1:B] <= s[ceil(c) - 1])``.
    """
    if x.shape[0] < 2:  # lerobot's own small-sample branch (quantiles = mean)
        return _lerobot_utils()[1].get_feature_stats(x, axis=0, keepdims=x.ndim == 1)
    b = x.reshape(-1, 1) if x.ndim == 1 else x  # (T, c), as lerobot reshapes it
    n = b.shape[0]
    lo, hi = np.min(b, axis=0), np.max(b, axis=0)
    mean = np.mean(b, axis=0)
    # lerobot's running update then adds (mean - mean) * 1 = 0: the same values
    std = np.sqrt(np.maximum(0, np.mean(b**2, axis=0) - mean**2))
    out = {"min": lo, "max": hi, "mean": mean, "std": std, "count": np.array([n])}
    target = np.array([q * n for q in _QUANTILES])  # (Q,), Python floats as lerobot's
    k = np.array([math.ceil(c) for c in target]) - 1
    sorted_b = np.sort(b, axis=0)
    qs = np.empty((len(_QUANTILES), b.shape[1]))
    edges = _edges(lo - 1e-10, hi + 1e-10)  # (B + 1, c)
    for i in range(b.shape[1]):  # a few columns; every step is a binary search
        e = edges[:, i]
        s = sorted_b[:, i]
        idx = np.searchsorted(e[1:_BINS], s[k], side="right")  # searchsorted(cumsum, c)
        e_lo, e_hi = e[idx], e[np.minimum(idx + 1, _BINS)]
        before = np.searchsorted(s, e_lo, side="left").astype(np.float64)  # cumsum[idx-1]
        upto = np.where(idx <= _BINS - 2, np.searchsorted(s, e_hi, side="left"), n)
        in_bin = upto - before
        frac = (target - before) / np.where(in_bin == 0, 1.0, in_bin)
        val = e_lo.astype(np.float64) + frac * (e_hi - e_lo).astype(np.float64)
        qs[:, i] = np.where((idx == 0) | (in_bin == 0), e_lo, val)
    for j, q in enumerate(_QUANTILES):
        out[f"q{int(q * 100):02d}"] = qs[j]
    return out


def _edges(start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """``np.linspace(start[i], stop[i], _BINS + 1)`` for every column ``i`` at once, bit
    for bit (``(B + 1, c)``): numpy's own steps for scalar ends, ``arange * step + start``
    with the last edge set to ``stop`` (and its division-first form where a step
    underflows to 0, which a vector ``linspace`` would apply to every column)."""
    div = _BINS
    dt = np.result_type(start, stop, 1.0)
    delta = np.subtract(stop, start, dtype=dt)
    step = delta / div
    y = np.arange(0, _BINS + 1, dtype=dt).reshape(-1, 1)
    out = y * step
    zero = step == 0
    if zero.any():  # gh-5437's denormal handling, per column
        out = np.where(zero, (y / div) * delta, out)
    out += start
    out[-1] = stop
    return out


def _plain(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, np.ndarray]]:
    """Stats as they read back from the episodes parquet (float64 / int64 arrays): the
    dataset stats are aggregated from these, so a merge (which only has the stored
    values) aggregates the same numbers as the direct export."""
    return {k: {s: np.asarray(v.tolist()) for s, v in d.items()} for k, d in stats.items()}


def _sorted_json(data: dict, path: Path) -> None:
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False, sort_keys=True))


# ------------------------------------------------------------------------- sink
class _Sink:
    """The files of one dataset, written in row groups of ``EPISODES_PER_GROUP`` episodes.
    Takes per-episode data tables (global indices already set) and episodes-metadata
    rows; :class:`LeRobotWriter` and :func:`merge_lerobot` both feed it."""

    def __init__(self, root: Path, fps: int, features: dict, robot_type: str | None) -> None:
        utils, _ = _lerobot_utils()
        import pyarrow as pa

        if root.exists() and any(root.iterdir()):
            raise FileExistsError(f"root {root} exists and is not empty")
        self._utils, self._pa = utils, pa
        self.root = root
        self.features = {**features, **utils.DEFAULT_FEATURES}
        self.info = utils.create_empty_dataset_info(_codebase_version(), fps, self.features,
                                                    False, robot_type)
        self.schema = utils.get_hf_features_from_features(self.features).arrow_schema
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
        self._data: list[Any] = []  # pending per-episode tables
        self._rows: list[dict] = []  # pending episodes-metadata rows
        self._stats: list[dict] = []  # pending per-episode stats (plain)
        self.stats: dict | None = None
        self._writers: tuple[Any, Any] | None = None
        root.mkdir(parents=True, exist_ok=True)

    def task_index(self, task: str) -> int:
        return self.tasks.setdefault(task, len(self.tasks))

    def add(self, table, row: dict, stats: dict) -> None:
        """One episode: its data ``table`` and its metadata ``row`` without the location
        columns (this sink sets them), ``stats`` plain per-episode stats."""
        n = table.num_rows
        if self._file_frames and self._file_frames + n > self.frames_per_file:
            self._flush()
            self._close_files()
            self.chunk, self.file = self._utils.update_chunk_file_indices(
                self.chunk, self.file, self.info["chunks_size"])
            self._file_frames = 0
        loc = {"data/chunk_index": self.chunk, "data/file_index": self.file,
               "dataset_from_index": self.n_frames, "dataset_to_index": self.n_frames + n}
        head = {k: row[k] for k in ("episode_index", "tasks", "length")}
        rest = {k: v for k, v in row.items() if k.startswith("stats/")}
        self._rows.append({**head, **loc, **rest, "meta/episodes/chunk_index": self.chunk,
                           "meta/episodes/file_index": self.file})
        self._data.append(table)
        self._stats.append(stats)
        self.n_episodes += 1
        self.n_frames += n
        self._file_frames += n
        if len(self._rows) >= EPISODES_PER_GROUP:
            self._flush()

    def _flush(self) -> None:
        if not self._rows:
            return
        import pyarrow.parquet as pq

        pa = self._pa
        if self._writers is None:
            paths = [self.root / p.format(chunk_index=self.chunk, file_index=self.file)
                     for p in (self._utils.DEFAULT_DATA_PATH, self._utils.DEFAULT_EPISODES_PATH)]
            for p in paths:
                p.parent.mkdir(parents=True, exist_ok=True)
            episodes_schema = _episodes_table(pa, self._rows[:1]).schema
            self._writers = tuple(pq.ParquetWriter(p, schema=s, **PARQUET_WRITE_OPTIONS)
                                  for p, s in zip(paths, (self.schema, episodes_schema),
                                                  strict=True))
        data, meta = self._writers
        data.write_table(pa.concat_tables(self._data).combine_chunks())
        meta.write_table(_episodes_table(pa, self._rows, meta.schema))
        agg = _lerobot_utils()[1].aggregate_stats
        self.stats = agg(self._stats if self.stats is None else [self.stats, *self._stats])
        self._data.clear()
        self._rows.clear()
        self._stats.clear()

    def _close_files(self) -> None:
        if self._writers is not None:
            for w in self._writers:
                w.close()
            self._writers = None

    def close(self) -> None:
        """Write the pending row group, the parquet footers and the metadata files."""
        self._flush()
        self._close_files()
        utils = self._utils
        if self.tasks:
            import pandas as pd

            # lerobot's write_tasks, with the page checksums
            pd.DataFrame({"task_index": list(self.tasks.values())}, index=list(self.tasks)
                         ).to_parquet(self.root / utils.DEFAULT_TASKS_PATH,
                                      **PARQUET_WRITE_OPTIONS)
        self.info.update(total_episodes=self.n_episodes, total_frames=self.n_frames,
                         total_tasks=len(self.tasks),
                         splits={"train": f"0:{self.n_episodes}"} if self.n_episodes else {})
        utils.write_info(self.info, self.root)  # insertion order: the features' column order
        if self.stats is not None:
            _sorted_json(utils.serialize_dict(self.stats), self.root / utils.STATS_PATH)


def _codebase_version() -> str:
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION

    return CODEBASE_VERSION


def _episodes_table(pa, rows: list[dict], schema=None):
    cols = {k: [r[k] for r in rows] for k in rows[0]}
    return pa.Table.from_pydict(cols, schema=schema)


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
        sink = self._sink
        pa = sink._pa
        n_t = next(iter(columns.values())).shape[0]
        ep, start = sink.n_episodes, sink.n_frames
        frame = np.arange(n_t, dtype=np.int64)
        task_idx = sink.tasks.get(task, len(sink.tasks))  # registered once it is written
        # lerobot's buffer holds timestamps as Python floats k / fps (float64 for the
        # stats), stored as float32
        ts = frame / self.fps
        extra = {"timestamp": ts, "frame_index": frame,
                 "episode_index": np.full(n_t, ep, dtype=np.int64),
                 "index": np.arange(start, start + n_t, dtype=np.int64),
                 "task_index": np.full(n_t, task_idx, dtype=np.int64)}
        arrays = [pa.array(x) if x.ndim == 1 else  # (1,) features: scalar columns
                  pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])
                  for x in columns.values()]
        arrays.append(pa.array(ts.astype(np.float32)))
        arrays += [pa.array(extra[k]) for k in ("frame_index", "episode_index", "index",
                                                 "task_index")]
        table = pa.Table.from_arrays(arrays, schema=sink.schema)
        stats = _plain({k: feature_stats(x) for k, x in {**columns, **extra}.items()})
        row = {"episode_index": ep, "tasks": [task], "length": n_t}
        for key, st in stats.items():
            for name, v in st.items():
                row[f"stats/{key}/{name}"] = v.tolist()
        sink.add(table, row, stats)
        sink.task_index(task)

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

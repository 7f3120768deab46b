"""LeRobot datasets: export generated trajectories, and fit ProMPs from any dataset.

Export goes through lerobot's own writer (``LeRobotDataset.create``,
``add_frame``, ``save_episode``, ``finalize``; dataset format v3.0), one
episode per trajectory, frames exactly at ``k / fps``:

============================== ================ ======================================
feature                        shape            content
============================== ================ ======================================
``observation.state``          ``(2d,)`` f32    ``(q, qdot)``, positions first
``action``                     ``(d,)`` f32     the next commanded ``q`` (the last
                                                frame repeats its own ``q``)
``observation.environment_state`` ``(e,)`` f32  flattened context and obstacles (fixed
                                                length per dataset; omitted if ``e = 0``)
``task``                       string           a task description per frame
============================== ================ ======================================

The writer streams: each episode is handed to lerobot as soon as it is added, and
no trajectory data is kept afterwards. (lerobot's open parquet writers do keep
~16-20 KB of metadata per episode until ``finalize``; one writer per shard keeps
memory flat over any number of shards.)
Independent shards (separate datasets) are merged with :func:`merge_lerobot`
(lerobot's ``aggregate_datasets``).

Import reads any LeRobotDataset on disk, offline, with lerobot's own
``LeRobotDataset(repo_id, root=...)``: :func:`load_episodes` returns
per-episode ``(t, y)`` for a chosen key and column slice;
:func:`fit_promp_from_lerobot` resamples every episode to a common phase and
calls :meth:`ProMP.fit` (paper Section II-A); :func:`fit_contextual_from_lerobot`
regresses the weights on a context read from a feature (a least-squares map,
in the spirit of Eqs. 11-13, from demonstrations instead of synthetic data).

lerobot is an optional dependency (``pip install torchpromp[lerobot]``); it is
imported only when these functions run.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from .._linalg import symmetrize
from ..basis import GaussianBasis
from ..promp import ProMP

__all__ = [
    "Episode",
    "LeRobotWriter",
    "LinearContextProMP",
    "count_episodes",
    "export_lerobot",
    "fit_contextual_from_lerobot",
    "fit_promp_from_lerobot",
    "lerobot_features",
    "load_episodes",
    "merge_lerobot",
]

DEFAULT_REPO_ID = "torchpromp/generated"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
ENV_KEY = "observation.environment_state"
# The decoder lerobot would pick anyway without torchcodec; naming it avoids a
# warning on every open (no video features are ever written here).
_VIDEO_BACKEND = "pyav"

_DofSelect = slice | Sequence[int] | None


def _lerobot():
    """Import lerobot's dataset class lazily (it is an optional, heavy dependency)."""
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.utils.utils import SuppressProgressBars
    except ImportError as exc:  # pragma: no cover - exercised only without lerobot
        raise ImportError("LeRobot I/O needs lerobot's dataset side: "
                          "pip install 'torchpromp[lerobot]' (see the README)") from exc
    return LeRobotDataset, SuppressProgressBars


# --------------------------------------------------------------------- export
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
                     env_names: Sequence[str] | None = None) -> dict[str, dict]:
    """The lerobot feature spec of an exported dataset (shapes are tuples, float32)."""
    # lerobot 0.4.4 maps shape-(1,) features to scalar columns, and then cannot encode
    # the (1,) arrays that add_frame requires (TypeError in save_episode): refuse early.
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


class LeRobotWriter:
    """Stream trajectories into a LeRobot dataset, one episode per call.

    Parameters
    ----------
    root:
        Dataset directory; must not exist (lerobot creates it), unless ``resume``.
    fps:
        Sampling rate (a positive int, as lerobot stores it); frame ``k`` is at
        ``k / fps``.
    n_dof, env_dim:
        Joint count ``d`` and environment-state length ``e`` (0: no such feature).
    repo_id:
        The dataset's name (only a label for a dataset on disk).
    task:
        Default task string for episodes added without one.
    robot_type, dof_names, env_names:
        Stored in the dataset's metadata.
    resume:
        Append to an existing dataset at ``root`` (the one an interrupted run left:
        every episode saved before the interruption is kept; see :meth:`close`).
    fast_save:
        lerobot 0.4.4's ``save_episode`` passes every episode through
        ``embed_images``, a per-row ``datasets.map`` that only does something for
        image features; these datasets have none, and it costs about 3/4 of the
        save. With ``fast_save`` it is skipped (lerobot's module-level
        ``embed_images`` is swapped for the identity during each ``save_episode``;
        not safe while another thread saves an image dataset). The data written
        is the same; only the schema's random ``fingerprint`` is gone.

    Use as a context manager, or call :meth:`close`: lerobot's ``finalize`` writes
    the parquet footers, without which the files cannot be read.
    """

    def __init__(self, root: str | Path, fps: int, n_dof: int, env_dim: int = 0, *,
                 repo_id: str = DEFAULT_REPO_ID, task: str = "reach",
                 robot_type: str | None = None, dof_names: Sequence[str] | None = None,
                 env_names: Sequence[str] | None = None, resume: bool = False,
                 fast_save: bool = True) -> None:
        if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
            raise ValueError(f"fps must be a positive int, got {fps!r}")
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        lerobot_dataset, self._quiet = _lerobot()
        self.root = Path(root)
        self.fps = fps
        self.n_dof = n_dof
        self.env_dim = env_dim
        self.task = task
        features = lerobot_features(n_dof, env_dim, dof_names, env_names)
        if resume and (self.root / "meta" / "info.json").is_file():
            self._ds = _open(self.root, repo_id)
            _check_compatible(self._ds, fps, features)
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise FileExistsError(f"root {self.root} exists and is not empty "
                                      "(pass resume=True to append to a dataset there)")
            if self.root.exists():
                self.root.rmdir()  # lerobot insists on creating the directory itself
            self._ds = lerobot_dataset.create(repo_id, fps, features, root=self.root,
                                              robot_type=robot_type, use_videos=False,
                                              video_backend=_VIDEO_BACKEND)
        self._fast_save = bool(fast_save)
        self._closed = False

    @property
    def num_episodes(self) -> int:
        """Episodes saved so far (including those of a resumed dataset)."""
        return self._ds.meta.total_episodes

    def add_episode(self, t, q, qd, env=None, task: str | None = None) -> None:
        """Write one trajectory as one episode.

        t ``(T,)`` or None, q ``(T, d)``, qd ``(T, d)``, env ``(e,)`` or ``(T, e)``
        (tensors of any float dtype and device, or arrays). ``t`` is checked against
        ``k / fps`` (to ``1e-6 T`` of a frame, which lets float32 grids through) and
        the frames are stored at exactly ``k / fps``.
        """
        if self._closed:
            raise RuntimeError("the writer is closed")
        q = _as_f32(q, "q")
        qd = _as_f32(qd, "qd")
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
        if self.env_dim:
            if env is None:
                raise ValueError(f"env is required: the dataset has env_dim={self.env_dim}")
            env = _as_f32(env, "env")
            if env.shape == (self.env_dim,):
                env = np.broadcast_to(env, (n_t, self.env_dim))
            elif env.shape != (n_t, self.env_dim):
                raise ValueError(f"env must have shape ({self.env_dim},) or ({n_t}, "
                                 f"{self.env_dim}), got {env.shape}")
        elif env is not None and np.size(env):
            raise ValueError("env given but the dataset has env_dim=0")
        task = self.task if task is None else task
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        state = np.concatenate([q, qd], axis=1)
        # The commanded position at frame k is where the robot goes next.
        action = np.concatenate([q[1:], q[-1:]], axis=0)
        ds = self._ds
        try:
            for k in range(n_t):  # lerobot's API takes one frame at a time
                frame = {STATE_KEY: state[k], ACTION_KEY: action[k], "task": task}
                if self.env_dim:
                    frame[ENV_KEY] = np.array(env[k])
                ds.add_frame(frame)
            with self._quiet(), _skip_image_embedding(self._fast_save):
                ds.save_episode()
        except BaseException:
            # never let a half-added episode leak into the next one
            ds.clear_episode_buffer(delete_images=False)
            raise

    def close(self) -> None:
        """Finalise the dataset (parquet footers); idempotent."""
        if not self._closed:
            self._closed = True
            self._ds.finalize()

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextmanager
def _skip_image_embedding(active: bool):
    """Within the block, lerobot's ``save_episode`` skips ``embed_images`` (an
    identity on datasets without image features, and the slowest step of a save)."""
    if not active:
        yield
        return
    import lerobot.datasets.lerobot_dataset as lds

    original = lds.embed_images
    lds.embed_images = _identity
    try:
        yield
    finally:
        lds.embed_images = original


def _identity(dataset):
    return dataset


def _check_compatible(ds, fps: int, features: dict) -> None:
    if ds.fps != fps:
        raise ValueError(f"cannot resume: the dataset at {ds.root} has fps={ds.fps}, not {fps}")
    for key, spec in features.items():
        have = ds.features.get(key)
        if have is None or tuple(have["shape"]) != spec["shape"] or have["dtype"] != spec["dtype"]:
            raise ValueError(f"cannot resume: the dataset at {ds.root} has feature {key!r} = "
                             f"{have}, expected {spec}")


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
                   env_names: Sequence[str] | None = None, fast_save: bool = True) -> int:
    """Write trajectories to a new LeRobot dataset at ``root``; returns the episode count.

    ``episodes`` is any iterable (a generator streams: each episode is written and
    dropped before the next is drawn) of :class:`Episode`, mappings, or objects with
    ``q (T, d)``, ``qd (T, d)`` and optionally ``t (T,)``, ``env (e,)`` and ``task``.
    ``d`` and ``e`` come from the first episode and must stay fixed. The dataset is
    finalised even if writing fails midway, so what was written stays readable.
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
                           robot_type=robot_type, dof_names=dof_names, env_names=env_names,
                           fast_save=fast_save)
    try:
        writer.add_episode(*_episode_fields(first))
        del first
        for ep in it:
            writer.add_episode(*_episode_fields(ep))
    finally:
        writer.close()
    return writer.num_episodes


def merge_lerobot(shards: Sequence[str | Path], root: str | Path,
                  repo_id: str = DEFAULT_REPO_ID,
                  shard_repo_ids: Sequence[str] | None = None) -> int:
    """Merge finished shard datasets (same fps and features) into one at ``root``,
    in the order given, with lerobot's ``aggregate_datasets``; returns the episode count."""
    from lerobot.datasets.aggregate import aggregate_datasets

    roots = [Path(s) for s in shards]
    if not roots:
        raise ValueError("shards is empty: nothing to merge")
    for r in roots:
        if not (r / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"shard {r} is not a LeRobot dataset (no meta/info.json)")
    ids = list(shard_repo_ids) if shard_repo_ids is not None else [
        f"{repo_id}-shard{i}" for i in range(len(roots))]
    _, quiet = _lerobot()
    with quiet():
        aggregate_datasets(ids, repo_id, roots=roots, aggr_root=Path(root))
    return _open(root, repo_id).meta.total_episodes


def count_episodes(root: str | Path, repo_id: str = DEFAULT_REPO_ID) -> int | None:
    """Episodes of a complete, readable dataset at ``root``; None when there is none
    or it cannot be read (e.g. a writer killed before ``finalize`` leaves parquet
    files without footers). Generation can use it to tell finished shards from
    ones to redo."""
    try:
        ds = _open(root, repo_id)
    except (OSError, ValueError, KeyError):  # missing files; pyarrow.ArrowInvalid
        return None
    return ds.meta.total_episodes


# --------------------------------------------------------------------- import
def _open(root: str | Path, repo_id: str, episodes: Sequence[int] | None = None):
    """Open a dataset on disk with lerobot's own class, never touching the Hub."""
    root = Path(root)
    # lerobot downloads whatever it does not find locally; refuse instead.
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"no LeRobot dataset at {root} (meta/info.json is missing)")
    if not any((root / "data").glob("*/*.parquet")):
        raise FileNotFoundError(f"the LeRobot dataset at {root} has no episodes (no "
                                "data/*/*.parquet)")
    lerobot_dataset, _ = _lerobot()
    return lerobot_dataset(repo_id, root=root, episodes=None if episodes is None else
                           list(episodes), video_backend=_VIDEO_BACKEND)


def _column(table, key: str) -> np.ndarray:
    """One column of an arrow table as ``(N, c)`` numpy (scalars become ``c = 1``)."""
    col = table.column(key).combine_chunks()
    n = len(col)
    if hasattr(col, "flatten") and col.type.num_fields:  # list / fixed-size list
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(n, -1)
    return col.to_numpy(zero_copy_only=False).reshape(n, 1)


def _read(root, repo_id: str, keys: Sequence[str], episodes: Sequence[int] | None):
    """Flat columns and episode layout: (dict key -> (N, c), timestamps (N,),
    episode starts (E,), lengths (E,)), frames sorted by (episode, frame)."""
    ds = _open(root, repo_id, episodes)
    table = ds.hf_dataset.data
    for key in keys:
        if key not in table.column_names:
            feats = sorted(k for k in ds.features if k not in ("index", "task_index"))
            raise KeyError(f"key {key!r} is not a feature of the dataset at {root}; "
                           f"it has {feats}")
    ep = _column(table, "episode_index")[:, 0]
    fr = _column(table, "frame_index")[:, 0]
    order = np.lexsort((fr, ep))
    ep = ep[order]
    cols = {k: _column(table, k)[order] for k in keys}
    for key, col in cols.items():
        if not np.issubdtype(col.dtype, np.number):
            raise TypeError(f"key {key!r} is not a numeric feature (dtype {col.dtype})")
    ts = _column(table, "timestamp")[order, 0].astype(np.float64)
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    lengths = np.diff(np.r_[starts, ep.size])
    return cols, ts, starts, lengths


def _select(y: np.ndarray, dofs: _DofSelect, key: str) -> np.ndarray:
    if dofs is None:
        return y
    if isinstance(dofs, slice):
        out = y[:, dofs]
    else:
        idx = list(dofs)
        if not idx or any(not isinstance(i, int | np.integer) for i in idx):
            raise TypeError(f"dofs must be a slice or a non-empty list of ints, got {dofs!r}")
        if max(idx) >= y.shape[1] or min(idx) < -y.shape[1]:
            raise ValueError(f"dofs {idx} out of range for {key!r} with {y.shape[1]} columns")
        out = y[:, idx]
    if out.shape[1] == 0:
        raise ValueError(f"dofs {dofs!r} selects no column of {key!r} ({y.shape[1]} columns)")
    return out


def load_episodes(root: str | Path, repo_id: str = DEFAULT_REPO_ID, key: str = STATE_KEY,
                  dofs: _DofSelect = None, episodes: Sequence[int] | None = None,
                  dtype: torch.dtype = torch.float64) -> list[tuple[Tensor, Tensor]]:
    """Per-episode ``(t (T_e,), y (T_e, m))`` of feature ``key`` of any LeRobot dataset
    on disk (offline), columns chosen by ``dofs`` (a slice or a list of indices; all
    by default), times from the stored timestamps, episodes in index order and
    frames in order."""
    cols, ts, starts, lengths = _read(root, repo_id, [key], episodes)
    y = _select(cols[key], dofs, key)
    t_all = torch.as_tensor(ts, dtype=dtype)
    y_all = torch.as_tensor(y, dtype=dtype)
    return [(t_all[s:s + n], y_all[s:s + n]) for s, n in zip(starts, lengths, strict=True)]


def _resample(ts: np.ndarray, y: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
              n_phase: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Linear interpolation of every episode onto ``n_phase`` points of normalised
    time ``u = (t - t_0) / (t_end - t_0)``: -> demos ``(E, n_phase, m)``,
    durations ``(E,)``. Episodes are padded to a common length, so the interpolation
    is one batched ``searchsorted``."""
    if (lengths < 2).any():
        bad = int(np.flatnonzero(lengths < 2)[0])
        raise ValueError(f"episode {bad} has {lengths[bad]} frame(s); resampling needs >= 2")
    t_all = torch.as_tensor(ts, dtype=dtype)
    y_all = torch.as_tensor(y, dtype=dtype)
    s = torch.as_tensor(starts)
    n = torch.as_tensor(lengths)
    k = torch.arange(int(lengths.max()))
    # (E, Tmax) frame indices, the last frame repeated past each episode's end
    idx = s[:, None] + torch.minimum(k[None, :], n[:, None] - 1)
    t = t_all[idx]
    t0, t1 = t[:, :1], t_all[s + n - 1][:, None]
    dur = (t1 - t0)[:, 0]
    if not (dur > 0).all():
        raise ValueError("every episode needs increasing timestamps (zero duration found)")
    u = (t - t0) / (t1 - t0)
    # keep u strictly increasing past the end: 1, 2, 3, ... on the padding
    pad = (k[None, :] - (n[:, None] - 1)).clamp(min=0).to(dtype)
    u = torch.where(pad > 0, 1.0 + pad, u)
    z = torch.linspace(0.0, 1.0, n_phase, dtype=dtype).expand(len(starts), n_phase).contiguous()
    hi = torch.searchsorted(u.contiguous(), z, right=True)
    hi = torch.minimum(hi.clamp(min=1), (n - 1)[:, None])  # (E, P) in [1, n_e - 1]
    lo = hi - 1
    u_lo, u_hi = u.gather(1, lo), u.gather(1, hi)
    w = ((z - u_lo) / (u_hi - u_lo)).unsqueeze(-1)  # (E, P, 1)
    y_lo, y_hi = y_all[s[:, None] + lo], y_all[s[:, None] + hi]  # (E, P, m)
    return y_lo + w * (y_hi - y_lo), dur


def _phase_demos(root, repo_id, key, dofs, n_phase, episodes, dtype, extra_keys=()):
    if not isinstance(n_phase, int) or n_phase < 2:
        raise ValueError(f"n_phase must be an int >= 2, got {n_phase!r}")
    cols, ts, starts, lengths = _read(root, repo_id, [key, *extra_keys], episodes)
    y = _select(cols[key], dofs, key)
    demos, dur = _resample(ts, y, starts, lengths, n_phase, dtype)
    return demos, dur, cols, starts


def fit_promp_from_lerobot(root: str | Path, repo_id: str = DEFAULT_REPO_ID,
                           basis: GaussianBasis | None = None, key: str = STATE_KEY,
                           dofs: _DofSelect = None, n_phase: int = 100,
                           episodes: Sequence[int] | None = None, *,
                           duration: float | None = None, ridge: float = 1e-6,
                           cov_reg: float = 1e-6, noise: bool = True,
                           dtype: torch.dtype = torch.float64) -> ProMP:
    """Fit a ProMP (paper Section II-A) to the episodes of a LeRobot dataset on disk.

    Each episode's ``key`` columns ``dofs`` are resampled by linear interpolation
    onto ``n_phase`` equally spaced points of normalised time, so episodes of any
    length line up by phase; :meth:`ProMP.fit` then does the ridge fit per episode
    and the Gaussian over weights. ``duration`` defaults to the mean episode
    duration. Note that ``observation.state`` holds ``(q, qdot)``: pass e.g.
    ``dofs=slice(0, d)`` for the positions.
    """
    if not isinstance(basis, GaussianBasis):
        raise TypeError(f"basis must be a GaussianBasis, got {type(basis).__name__}")
    demos, dur, _, _ = _phase_demos(root, repo_id, key, dofs, n_phase, episodes, dtype)
    duration = float(dur.mean()) if duration is None else float(duration)
    t = torch.linspace(0.0, duration, n_phase, dtype=dtype)
    return ProMP.fit(t, demos, basis, duration=duration, ridge=ridge,
                     cov_reg=cov_reg, noise=noise)


class LinearContextProMP(nn.Module):
    r"""A ProMP whose weight mean is a polynomial map of a context (least squares).

    ``mu(c) = B^T f(c)`` with features ``f(c) = [1, c~, c~^2, ..., c~^degree]``
    (elementwise powers, as the paper's ``s_hat`` of Section III-B), ``c~`` the
    context standardised with the training mean and scale; the covariance
    ``Sigma`` is the residual covariance of the weights around that map, the same
    for every context. Calling it gives a ProMP with batch shape ``(*Q,)`` for
    contexts ``(*Q, c)``.

    Buffers: ``coef (p, n)``, ``cov (n, n)``, ``ctx_mean (c,)``, ``ctx_scale (c,)``,
    ``duration``, optional ``noise_cov (d, d)``.
    """

    coef: Tensor
    cov: Tensor
    ctx_mean: Tensor
    ctx_scale: Tensor
    duration: Tensor
    noise_cov: Tensor | None

    def __init__(self, coef: Tensor, cov: Tensor, ctx_mean: Tensor, ctx_scale: Tensor,
                 basis: GaussianBasis, duration: float | Tensor, degree: int,
                 noise_cov: Tensor | None = None) -> None:
        super().__init__()
        self.basis = basis
        self.degree = int(degree)
        self.register_buffer("coef", coef)
        self.register_buffer("cov", cov)
        self.register_buffer("ctx_mean", ctx_mean)
        self.register_buffer("ctx_scale", ctx_scale)
        self.register_buffer("duration", torch.as_tensor(duration, dtype=coef.dtype))
        self.register_buffer("noise_cov", noise_cov)

    @property
    def context_dim(self) -> int:
        return self.ctx_mean.numel()

    def features(self, context: Tensor) -> Tensor:
        """``f(c)``: context ``(*Q, c)`` -> ``(*Q, 1 + degree * c)``."""
        context = torch.as_tensor(context, dtype=self.coef.dtype, device=self.coef.device)
        if context.ndim < 1 or context.shape[-1] != self.context_dim:
            raise ValueError(f"context must have shape (*Q, {self.context_dim}), "
                             f"got {tuple(context.shape)}")
        return _poly_features((context - self.ctx_mean) / self.ctx_scale, self.degree)

    def forward(self, context: Tensor) -> ProMP:
        """context ``(*Q, c)`` -> ProMP with mean ``(*Q, n)`` and the shared ``cov``."""
        mean = self.features(context) @ self.coef
        return ProMP(mean, self.cov, self.basis, self.duration, self.noise_cov, validate=False)


def _poly_features(c: Tensor, degree: int) -> Tensor:
    """``[1, c, c^2, ..., c^degree]``: ``(*Q, c)`` -> ``(*Q, 1 + degree c)``."""
    powers = [c**k for k in range(1, degree + 1)]
    return torch.cat([torch.ones_like(c[..., :1]), *powers], dim=-1)


def fit_contextual_from_lerobot(root: str | Path, repo_id: str = DEFAULT_REPO_ID,
                                basis: GaussianBasis | None = None, key: str = STATE_KEY,
                                dofs: _DofSelect = None, *,
                                context_key: str = ENV_KEY,
                                context_idx: _DofSelect = None, frame: int = 0,
                                degree: int = 1, n_phase: int = 100,
                                episodes: Sequence[int] | None = None,
                                duration: float | None = None, ridge: float = 1e-6,
                                coef_ridge: float = 1e-9, cov_reg: float = 1e-6,
                                noise: bool = True,
                                dtype: torch.dtype = torch.float64) -> LinearContextProMP:
    r"""Fit a context-to-weights map to the episodes of a LeRobot dataset on disk.

    Trajectories come from ``key``/``dofs`` resampled to a common phase as in
    :func:`fit_promp_from_lerobot`; per episode, ridge least squares gives weights
    ``w_k``. The context ``c_k`` is ``context_key[..., context_idx]`` at frame
    ``frame`` of the episode (the first by default; ``-1`` for the last). Then
    (the demonstrated analogue of the paper's Eqs. 11-13)

        B     = argmin ||W - F B||^2 + coef_ridge ||B||^2,   F_k = f(c_k)
        Sigma = (W - F B)^T (W - F B) / max(E - p, 1) + cov_reg I

    with ``p = 1 + degree * c`` features. Needs more episodes than features for a
    meaningful ``Sigma``.
    """
    if not isinstance(basis, GaussianBasis):
        raise TypeError(f"basis must be a GaussianBasis, got {type(basis).__name__}")
    if not isinstance(degree, int) or degree < 1:
        raise ValueError(f"degree must be an int >= 1, got {degree!r}")
    demos, dur, cols, starts = _phase_demos(root, repo_id, key, dofs, n_phase, episodes,
                                            dtype, extra_keys=(context_key,))
    lengths = np.diff(np.r_[starts, cols[context_key].shape[0]])
    if not -int(lengths.min()) <= frame < int(lengths.min()):
        raise ValueError(f"frame={frame} is outside the shortest episode ({lengths.min()} frames)")
    rows = starts + (frame if frame >= 0 else lengths + frame)
    ctx = torch.as_tensor(_select(cols[context_key][rows], context_idx, context_key), dtype=dtype)
    duration = float(dur.mean()) if duration is None else float(duration)
    n_ep, n_t, d = demos.shape
    # per-episode ridge weights: one Cholesky solve of the shared Gram matrix
    phi = basis(torch.linspace(0.0, 1.0, n_t, dtype=dtype))  # (P, Nf)
    nf = phi.shape[-1]
    eye_f = torch.eye(nf, dtype=dtype)
    chol = torch.linalg.cholesky(phi.mT @ phi + ridge * eye_f)
    rhs = torch.einsum("tf,etj->ejf", phi, demos).reshape(-1, nf)  # (E d, Nf)
    w = torch.cholesky_solve(rhs.mT, chol).mT.reshape(n_ep, d * nf)  # (E, n) DoF-major
    c_mean = ctx.mean(0)
    c_scale = ctx.std(0, correction=0) if n_ep > 1 else torch.ones_like(c_mean)
    c_scale = torch.where(c_scale > 0, c_scale, torch.ones_like(c_scale))
    feats = _poly_features((ctx - c_mean) / c_scale, degree)  # (E, p)
    n_feat = feats.shape[-1]
    gram = feats.mT @ feats + coef_ridge * torch.eye(n_feat, dtype=dtype)
    coef = torch.cholesky_solve(feats.mT @ w, torch.linalg.cholesky(gram))  # (p, n)
    resid = w - feats @ coef
    n = d * nf
    cov = symmetrize(resid.mT @ resid / max(n_ep - n_feat, 1)) + cov_reg * torch.eye(n, dtype=dtype)
    noise_cov = None
    if noise:
        r = (demos - torch.einsum("ejf,tf->etj", w.reshape(n_ep, d, nf), phi)).reshape(-1, d)
        noise_cov = symmetrize(r.mT @ r / max(r.shape[0] - 1, 1)) + 1e-10 * torch.eye(d,
                                                                                       dtype=dtype)
    return LinearContextProMP(coef, cov, c_mean, c_scale, basis, duration, degree, noise_cov)


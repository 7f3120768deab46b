"""LeRobot datasets: read any dataset on disk, and fit ProMPs from its episodes.

Reading goes through lerobot's own ``LeRobotDataset(repo_id, root=...)``, offline:
:func:`load_episodes` returns per-episode ``(t, y)`` for a chosen key and column slice;
:func:`fit_promp_from_lerobot` hands the episodes, each on its own phase, to
:meth:`ProMP.fit` (paper Section II-A); :func:`fit_contextual_from_lerobot` fits a
:class:`~torchpromp.context_regression.LinearContextProMP` (weights regressed on a
context read from a feature). The fits are the maths layer's; this module only reads.

Writing is :mod:`torchpromp.io.lerobot_export` (export) and
:mod:`torchpromp.io.lerobot_merge` (streaming merge of shards); their names are
re-exported here.

lerobot is an optional dependency (``pip install torchpromp[lerobot]``); it is
imported only when these functions run.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..basis import GaussianBasis
from ..context_regression import LinearContextProMP
from ..promp import ProMP
from .lerobot_export import (
    ACTION_KEY,
    BRANCH_KEY,
    DEFAULT_REPO_ID,
    ENV_KEY,
    STATE_KEY,
    SWIVEL_KEY,
    Episode,
    LeRobotWriter,
    export_lerobot,
    lerobot_features,
)
from .lerobot_merge import merge_lerobot
from .parquet_pages import verify_parquet

__all__ = [
    "ACTION_KEY",
    "BRANCH_KEY",
    "ENV_KEY",
    "STATE_KEY",
    "SWIVEL_KEY",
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

# The decoder lerobot would pick anyway without torchcodec; naming it avoids a
# warning on every open (no video features are ever written here).
_VIDEO_BACKEND = "pyav"

_DofSelect = slice | Sequence[int] | None


def _lerobot_dataset():
    """lerobot's dataset class, imported lazily (an optional, heavy dependency)."""
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as exc:  # pragma: no cover - exercised only without lerobot
        raise ImportError("LeRobot I/O needs lerobot's dataset side: "
                          "pip install 'torchpromp[lerobot]' (see the README)") from exc
    return LeRobotDataset


def count_episodes(root: str | Path, repo_id: str = DEFAULT_REPO_ID) -> int | None:
    """Episodes of a complete, readable dataset at ``root``; None when there is none
    or it cannot be read (e.g. a writer killed before ``finalize`` leaves parquet
    files without footers). Generation can use it to tell finished shards from
    ones to redo."""
    try:
        ds = _open(root, repo_id)
    except (OSError, ValueError, KeyError):  # missing or damaged files (_open says which)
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
    # lerobot fetches a missing meta file from the Hub (OfflineModeIsEnabled offline)
    for rel in ("meta/tasks.parquet", "meta/episodes/*/*.parquet"):
        if not any(root.glob(rel)):
            raise FileNotFoundError(f"the LeRobot dataset at {root} is incomplete ({rel} is "
                                    "missing)")
    _verify_pages(root)
    lerobot_dataset = _lerobot_dataset()
    try:
        return lerobot_dataset(repo_id, root=root, episodes=None if episodes is None else
                               list(episodes), video_backend=_VIDEO_BACKEND)
    except (FileNotFoundError, KeyError, TypeError):
        raise
    except Exception as exc:  # datasets' and pyarrow's errors name no path: say it
        inner = exc  # the root cause (datasets wraps pyarrow's ArrowInvalid)
        for _ in range(5):
            inner = inner.__cause__ or inner.__context__ or inner
        raise ValueError(f"the LeRobot dataset at {root} cannot be read (damaged or "
                         f"truncated: {type(inner).__name__}: {_first_line(inner)})") from exc


def _first_line(exc: BaseException) -> str:
    """An error's message, one line of at most 160 characters (its type if empty)."""
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]


def _verify_pages(root: Path) -> None:
    """Every page of the dataset's parquet files read once, checking its CRC (lerobot
    reads without, so a flipped bit in a page would be other numbers): a damaged file
    is a ValueError naming it."""
    import pyarrow as pa

    for path in sorted([*root.glob("data/*/*.parquet"), *root.glob("meta/episodes/*/*.parquet"),
                        root / "meta" / "tasks.parquet"]):
        try:
            verify_parquet(path)
        except (OSError, pa.ArrowException) as exc:
            raise ValueError(f"the LeRobot dataset at {root} cannot be read: "
                             f"{path.relative_to(root)} is damaged or truncated "
                             f"({_first_line(exc)})") from exc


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


def _has_feature(root: str | Path, key: str) -> bool:
    try:
        info = json.loads((Path(root) / "meta" / "info.json").read_text())
    except (OSError, ValueError):
        return False  # _open says what is missing
    return key in info.get("features", {})


def _one_branch(root, branch: int | None, cols: dict, starts: np.ndarray) -> np.ndarray | None:
    """Which episodes (by position) a fit uses: all of them (None) where the dataset has
    no ``observation.branch``; else those of ``branch``, and a refusal to average the
    two elbow branches of a dataset that holds both when none is chosen."""
    if branch is not None and (isinstance(branch, bool) or branch not in (0, 1)):
        raise ValueError(f"branch must be 0 (the home elbow side), 1 (the mirrored elbow) or "
                         f"None, got {branch!r}")
    if BRANCH_KEY not in cols:
        if branch is not None:
            raise ValueError(f"branch={branch} was asked for, but the dataset at {root} has "
                             f"no {BRANCH_KEY!r} feature")
        return None
    per_episode = cols[BRANCH_KEY][starts, 0].astype(np.int64)  # constant per episode
    counts = {int(b): int((per_episode == b).sum()) for b in np.unique(per_episode)}
    if branch is None:
        if len(counts) > 1:
            raise ValueError(
                f"the dataset at {root} holds episodes on both elbow branches "
                f"({', '.join(f'branch {b}: {n}' for b, n in counts.items())}); one ProMP "
                "over both averages two postures into one neither uses: pass branch=0 or "
                "branch=1 (or fit each)")
        return None
    keep = np.flatnonzero(per_episode == branch)
    if keep.size == 0:
        raise ValueError(f"the dataset at {root} has no episode on branch {branch} "
                         f"(it has {counts})")
    return keep


def fit_promp_from_lerobot(root: str | Path, repo_id: str = DEFAULT_REPO_ID,
                           basis: GaussianBasis | None = None, key: str = STATE_KEY,
                           dofs: _DofSelect = None,
                           episodes: Sequence[int] | None = None, *,
                           branch: int | None = None,
                           duration: float | None = None, ridge: float = 1e-6,
                           cov_reg: float = 1e-6, noise: bool = True,
                           dtype: torch.dtype = torch.float64) -> ProMP:
    """Fit a ProMP (paper Section II-A) to the episodes of a LeRobot dataset on disk.

    Each episode's ``key`` columns ``dofs`` go to :meth:`ProMP.fit` as they are, on
    their own time stamps: the ragged fit puts every episode on its own phase
    ``t_i / t_i[-1]`` (episodes of any length and rate line up by phase), fits all
    of them in one batched least squares and estimates the noise from each episode's
    own residual degrees of freedom. ``duration`` defaults to the mean episode
    duration. Note that ``observation.state`` holds ``(q, qdot)``: pass e.g.
    ``dofs=slice(0, d)`` for the positions.

    A dataset with ``observation.branch`` (the lift's elbow branch, as ``torchpromp
    generate`` writes it) is fitted one branch at a time: ``branch=0`` or ``1`` fits
    that branch's episodes; with ``branch=None`` a dataset that holds both branches is
    refused (a ProMP over both averages two postures into one neither uses).
    """
    if not isinstance(basis, GaussianBasis):
        raise TypeError(f"basis must be a GaussianBasis, got {type(basis).__name__}")
    extra = [BRANCH_KEY] if _has_feature(root, BRANCH_KEY) and key != BRANCH_KEY else []
    cols, ts, starts, lengths = _read(root, repo_id, [key, *extra], episodes)
    keep = _one_branch(root, branch, cols, starts)
    if keep is not None:
        starts, lengths = starts[keep], lengths[keep]
    if (lengths < 2).any():
        bad = int(np.flatnonzero(lengths < 2)[0])
        raise ValueError(f"episode {bad} has {lengths[bad]} frame(s); a fit needs >= 2")
    y = torch.as_tensor(_select(cols[key], dofs, key), dtype=dtype)
    t = torch.as_tensor(ts, dtype=dtype)
    t_list = [t[a:a + n] - t[a] for a, n in zip(starts, lengths, strict=True)]
    y_list = [y[a:a + n] for a, n in zip(starts, lengths, strict=True)]
    return ProMP.fit(t_list, y_list, basis, duration=duration, ridge=ridge, cov_reg=cov_reg,
                     noise=noise)


def fit_contextual_from_lerobot(root: str | Path, repo_id: str = DEFAULT_REPO_ID,
                                basis: GaussianBasis | None = None, key: str = STATE_KEY,
                                dofs: _DofSelect = None, *,
                                context_key: str = ENV_KEY,
                                context_idx: _DofSelect = None, frame: int = 0,
                                degree: int = 1, n_phase: int = 100,
                                episodes: Sequence[int] | None = None,
                                branch: int | None = None,
                                duration: float | None = None, ridge: float = 1e-6,
                                coef_ridge: float = 1e-9, cov_reg: float = 1e-6,
                                noise: bool = True,
                                dtype: torch.dtype = torch.float64) -> LinearContextProMP:
    r"""Fit a context-to-weights map (:meth:`LinearContextProMP.fit`) to the episodes of
    a LeRobot dataset on disk.

    Trajectories come from ``key``/``dofs`` resampled to a common phase as in
    :func:`fit_promp_from_lerobot`. The context ``c_k`` is
    ``context_key[..., context_idx]`` at frame ``frame`` of the episode (the first by
    default; ``-1`` for the last). Needs more episodes than features
    ``p = 1 + degree * c`` for a meaningful covariance. ``branch``: as
    :func:`fit_promp_from_lerobot` (one elbow branch at a time).
    """
    if not isinstance(basis, GaussianBasis):
        raise TypeError(f"basis must be a GaussianBasis, got {type(basis).__name__}")
    if isinstance(degree, bool) or not isinstance(degree, int) or degree < 1:
        raise ValueError(f"degree must be an int >= 1, got {degree!r}")
    extra = [BRANCH_KEY] if _has_feature(root, BRANCH_KEY) else []
    demos, dur, cols, starts = _phase_demos(root, repo_id, key, dofs, n_phase, episodes,
                                            dtype, extra_keys=(context_key, *extra))
    lengths = np.diff(np.r_[starts, cols[context_key].shape[0]])
    keep = _one_branch(root, branch, cols, starts)
    if keep is not None:
        demos, dur = demos[torch.as_tensor(keep)], dur[torch.as_tensor(keep)]
        starts, lengths = starts[keep], lengths[keep]
    if not -int(lengths.min()) <= frame < int(lengths.min()):
        raise ValueError(f"frame={frame} is outside the shortest episode ({lengths.min()} frames)")
    rows = starts + (frame if frame >= 0 else lengths + frame)
    ctx = torch.as_tensor(_select(cols[context_key][rows], context_idx, context_key), dtype=dtype)
    duration = float(dur.mean()) if duration is None else float(duration)
    # the cross-covariance fit of LinearContextProMP needs every episode on one phase
    # grid, hence the resampling here (fit_promp_from_lerobot fits the ragged episodes)
    t = torch.linspace(0.0, duration, demos.shape[1], dtype=dtype)
    return LinearContextProMP.fit(t, demos, ctx, basis, degree, duration=duration, ridge=ridge,
                                  coef_ridge=coef_ridge, cov_reg=cov_reg, noise=noise)

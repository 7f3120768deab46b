"""Streaming merge of per-shard LeRobot datasets into one (see
:mod:`torchpromp.io.lerobot_export` for the format and the sink both use).

lerobot's own ``aggregate_datasets`` keeps what it merges in memory until it finishes
(+0.15 MB an episode, as measured in issue 14); this merge reads each shard one parquet
row group at a time and writes through
:class:`~torchpromp.io.lerobot_export.LeRobotWriter`'s sink, so its memory does not grow
with the number of episodes, and the merged folder equals a direct export of the same
episodes, byte for byte.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from . import lerobot_format as fmt
from .lerobot_export import _GLOBAL, DEFAULT_REPO_ID, _Sink

__all__ = ["merge_lerobot"]


def merge_lerobot(shards: Iterable[str | Path], root: str | Path,
                  repo_id: str = DEFAULT_REPO_ID) -> int:
    """Merge finished shard datasets (same fps and features) into one at ``root``, in the
    order given; returns the episode count.

    Streams: each shard's data and episodes metadata are read one parquet row group at a
    time, re-indexed (episode, global frame and task indices) and written through the same sink
    as :class:`LeRobotWriter`, so memory does not grow with the number of episodes and
    the result equals, byte for byte, a direct export of the same episodes in the same
    order (shards written by :class:`LeRobotWriter`; per-episode stats are copied, not
    recomputed, but for the re-numbered columns'). ``repo_id`` is only a label. A
    sequence of shards is checked whole before anything is written; an iterator (e.g.
    shards still being generated) is read lazily, each shard checked when it comes.
    """
    import pyarrow.parquet as pq

    if isinstance(shards, (str, Path)):
        raise TypeError("shards must be a sequence of dataset folders, not one path")
    checked = _checked(shards)
    if isinstance(shards, Sequence):  # everything checked before anything is written
        checked = list(checked)
    sink = None
    for r, info in checked:
        if sink is None:
            own = {k: {**v, "shape": tuple(v["shape"])} for k, v in info["features"].items()
                   if k not in fmt.DEFAULT_FEATURES}
            sink = _Sink(Path(root), info["fps"], own, info.get("robot_type"))
        tasks = fmt.read_tasks(r)
        remap = np.zeros(max(tasks.values(), default=-1) + 1, dtype=np.int64)
        for name, ti in tasks.items():
            remap[int(ti)] = sink.task_index(str(name))
        frames = _ShardFrames(r, [k for k in sink.features if k not in _GLOBAL])
        for ep_path in sorted((r / "meta" / "episodes").glob("*/*.parquet")):
            meta = pq.ParquetFile(ep_path, page_checksum_verification=True)
            for g in range(meta.num_row_groups):
                _merge_group(sink, frames, meta.read_row_group(g), remap)
    if sink is None:
        raise ValueError("shards is empty: nothing to merge")
    sink.close()
    return sink.n_episodes


def _checked(shards: Iterable[str | Path]) -> Iterator[tuple[Path, dict]]:
    """``(root, meta/info.json)`` of each shard, checked against the first one's fps and
    features as it is reached."""
    first: tuple[Path, dict] | None = None
    for s in shards:
        root = Path(s)
        if not (root / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"shard {root} is not a LeRobot dataset (no meta/info.json)")
        info = json.loads((root / "meta" / "info.json").read_text())
        if first is None:
            first = (root, info)
        elif info["fps"] != first[1]["fps"] or info["features"] != first[1]["features"]:
            raise ValueError(f"shard {root} has other fps or features than shard {first[0]}")
        yield root, info


class _ShardFrames:
    """The frames of one shard's episodes, in order, read one data row group at a time
    as numpy columns (``keys``: the columns to keep)."""

    def __init__(self, root: Path, keys: list[str]) -> None:
        self.root, self.keys = root, keys
        self.key: tuple | None = None
        self.file = None
        self.table: dict[str, np.ndarray] | None = None
        self.group = self.offset = self.rows = 0

    def take(self, chunk: int, file: int, n: int, episode: int) -> dict[str, np.ndarray]:
        """The next ``n`` data rows (an episode's) of data file ``(chunk, file)``."""
        import pyarrow.parquet as pq

        if self.key != (chunk, file):
            path = self.root / fmt.DEFAULT_DATA_PATH.format(chunk_index=chunk, file_index=file)
            self.file = pq.ParquetFile(path, page_checksum_verification=True)
            self.key, self.table = (chunk, file), None
            self.group = self.offset = self.rows = 0
        parts = []
        while n:
            if self.table is None or self.offset == self.rows:
                if self.group >= self.file.num_row_groups:
                    raise ValueError(f"shard {self.root}: the data ends before episode "
                                     f"{episode}")
                t = self.file.read_row_group(self.group, columns=[*self.keys, "task_index"])
                self.table = {k: fmt.numpy_column(t.column(k)) for k in t.column_names}
                self.rows, self.offset = t.num_rows, 0
                self.group += 1
            k = min(n, self.rows - self.offset)
            parts.append({c: v[self.offset:self.offset + k] for c, v in self.table.items()})
            self.offset += k
            n -= k
        if len(parts) == 1:
            return parts[0]
        return {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}


def _merge_group(sink: _Sink, frames: _ShardFrames, meta, remap: np.ndarray) -> None:
    """One row group of a shard's episodes metadata: each episode's frames, and the
    group's stats as one block, into the sink (the stats of the columns the sink
    re-numbers are left out)."""
    stats: dict[str, dict[str, np.ndarray]] = {}
    for k in meta.column_names:
        if k.startswith("stats/"):
            feat, name = k[len("stats/"):].rsplit("/", 1)
            if feat not in _GLOBAL:
                stats.setdefault(feat, {})[name] = fmt.numpy_column(meta.column(k))
    tasks = meta.column("tasks").to_pylist()
    where = [meta.column(k).to_pylist() for k in ("data/chunk_index", "data/file_index",
                                                  "length", "episode_index")]
    for i, (chunk, file, n, episode) in enumerate(zip(*where, strict=True)):
        data = frames.take(chunk, file, n, episode)
        task_index = remap[data.pop("task_index")]
        sink.add(data, tasks[i], task_index, stats, i)

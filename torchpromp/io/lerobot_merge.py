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

from .lerobot_export import DEFAULT_REPO_ID, _lerobot_utils, _Sink, feature_stats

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
    recomputed). ``repo_id`` is only a label. A sequence of shards is checked whole
    before anything is written; an iterator (e.g. shards still being generated) is
    read lazily, each shard checked when it comes.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    utils, _ = _lerobot_utils()
    if isinstance(shards, (str, Path)):
        raise TypeError("shards must be a sequence of dataset folders, not one path")
    checked = _checked(shards)
    if isinstance(shards, Sequence):  # everything checked before anything is written
        checked = list(checked)
    sink = None
    for r, info in checked:
        if sink is None:
            own = {k: {**v, "shape": tuple(v["shape"])} for k, v in info["features"].items()
                   if k not in utils.DEFAULT_FEATURES}
            sink = _Sink(Path(root), info["fps"], own, info.get("robot_type"))
        tasks = pq.read_table(r / utils.DEFAULT_TASKS_PATH).to_pandas()
        remap = np.zeros(len(tasks), dtype=np.int64)
        for name, ti in zip(tasks.index, tasks["task_index"], strict=True):
            remap[int(ti)] = sink.task_index(str(name))
        frames = _ShardFrames(r, utils)
        for ep_path in sorted((r / "meta" / "episodes").glob("*/*.parquet")):
            meta = pq.ParquetFile(ep_path)
            for g in range(meta.num_row_groups):
                for row in meta.read_row_group(g).to_pylist():
                    _merge_one(sink, pa, frames.take(row), row, remap)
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
    """The frames of one shard's episodes, in order, read one data row group at a time."""

    def __init__(self, root: Path, utils) -> None:
        self.root, self.utils = root, utils
        self.key: tuple | None = None
        self.file = self.table = None
        self.group = self.offset = 0

    def take(self, row: dict):
        """The data rows of the episode described by ``row`` (its metadata row)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        key = (row["data/chunk_index"], row["data/file_index"])
        if self.key != key:
            path = self.root / self.utils.DEFAULT_DATA_PATH.format(chunk_index=key[0],
                                                                   file_index=key[1])
            self.key, self.file, self.group, self.table, self.offset = (
                key, pq.ParquetFile(path), 0, None, 0)
        n, parts = row["length"], []
        while n:
            if self.table is None or self.offset == self.table.num_rows:
                if self.group >= self.file.num_row_groups:
                    raise ValueError(f"shard {self.root}: the data ends before episode "
                                     f"{row['episode_index']}")
                self.table, self.offset = self.file.read_row_group(self.group), 0
                self.group += 1
            k = min(n, self.table.num_rows - self.offset)
            parts.append(self.table.slice(self.offset, k))
            self.offset += k
            n -= k
        return parts[0] if len(parts) == 1 else pa.concat_tables(parts)


def _merge_one(sink: _Sink, pa, data, row: dict, remap: np.ndarray) -> None:
    n = data.num_rows
    ep, start = sink.n_episodes, sink.n_frames
    task_idx = remap[data.column("task_index").to_numpy()]
    names = data.column_names
    cols = [data.column(k).combine_chunks() for k in names]
    cols[names.index("episode_index")] = pa.array(np.full(n, ep, dtype=np.int64))
    cols[names.index("index")] = pa.array(np.arange(start, start + n, dtype=np.int64))
    cols[names.index("task_index")] = pa.array(task_idx)
    table = pa.Table.from_arrays(cols, schema=sink.schema)
    # the index columns' stats follow the new indices; the rest are copied
    redo = {"episode_index": np.full(n, ep, dtype=np.int64),
            "index": np.arange(start, start + n, dtype=np.int64), "task_index": task_idx}
    for key, x in redo.items():
        for name, v in feature_stats(x).items():
            row[f"stats/{key}/{name}"] = v.tolist()
    stats: dict[str, dict[str, np.ndarray]] = {}
    for k, v in row.items():
        if k.startswith("stats/"):
            feat, name = k[len("stats/"):].rsplit("/", 1)
            stats.setdefault(feat, {})[name] = np.asarray(v)
    row = {**row, "episode_index": ep}
    sink.add(table, row, stats)

"""The pieces of lerobot 0.4.4's dataset format (v3.0) that writing a dataset needs:
constants, paths, ``info.json``, the data files' Arrow schema and ``tasks.parquet``.

Importing lerobot's dataset side costs seconds (it loads ``datasets``, ``pandas``,
torchvision and the Hub client), once in every worker process that exports a shard, for
a handful of constants and three small functions. They are restated here, each next to
the lerobot (or ``datasets`` / ``pandas``) function it equals; the tests hold every one
of them against the original. Reading datasets still goes through lerobot
(:mod:`torchpromp.io.lerobot`).
"""

from __future__ import annotations

import json
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from .parquet_pages import PARQUET_WRITE_OPTIONS

CODEBASE_VERSION = "v3.0"  # lerobot.datasets.lerobot_dataset.CODEBASE_VERSION
DEFAULT_CHUNK_SIZE = 1000  # files per chunk folder
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
DEFAULT_TASKS_PATH = "meta/tasks.parquet"
_CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DEFAULT_DATA_PATH = "data/" + _CHUNK_FILE + ".parquet"
DEFAULT_EPISODES_PATH = "meta/episodes/" + _CHUNK_FILE + ".parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/" + _CHUNK_FILE + ".mp4"
DEFAULT_FEATURES = {  # the index columns lerobot adds to every dataset, in its order
    "timestamp": {"dtype": "float32", "shape": (1,), "names": None},
    "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
    "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
    "index": {"dtype": "int64", "shape": (1,), "names": None},
    "task_index": {"dtype": "int64", "shape": (1,), "names": None},
}


def update_chunk_file_indices(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """The next data file's ``(chunk, file)`` (lerobot's ``update_chunk_file_indices``)."""
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


def create_empty_dataset_info(fps: int, features: dict, robot_type: str | None) -> dict:
    """``info.json`` of an empty dataset without videos (lerobot's
    ``create_empty_dataset_info(CODEBASE_VERSION, fps, features, False, robot_type)``)."""
    return {
        "codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
        "total_episodes": 0, "total_frames": 0, "total_tasks": 0,
        "chunks_size": DEFAULT_CHUNK_SIZE,
        "data_files_size_in_mb": DEFAULT_DATA_FILE_SIZE_IN_MB,
        "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        "fps": fps, "splits": {}, "data_path": DEFAULT_DATA_PATH, "video_path": None,
        "features": features,
    }


def write_json(data: dict, path: Path) -> None:
    """lerobot's ``write_json`` (``write_info``): indent 4, UTF-8 kept."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        json.dump(data, f, indent=4, ensure_ascii=False)


_ARROW_TYPES = ("float32", "float64", "int64", "int32")


def arrow_schema(features: dict[str, dict]):
    """The data files' schema: what ``get_hf_features_from_features(features)
    .arrow_schema`` gives (``datasets`` 4.x), for the features this package writes
    (numeric, shape ``(1,)``: a scalar column, or ``(n,)``: a fixed-size list), with the
    ``huggingface`` metadata ``datasets`` reads the features back from."""
    import pyarrow as pa

    fields, hf = [], {}
    for key, ft in features.items():
        dtype, shape = ft["dtype"], tuple(ft["shape"])
        if dtype not in _ARROW_TYPES or len(shape) != 1:
            raise ValueError(f"feature {key!r}: only numeric features of shape (n,) can be "
                             f"written, got dtype {dtype!r} and shape {shape}")
        value = {"dtype": dtype, "_type": "Value"}
        typ = getattr(pa, dtype)()
        if shape == (1,):
            fields.append(pa.field(key, typ))
            hf[key] = value
        else:
            fields.append(pa.field(key, pa.list_(typ, shape[0])))
            hf[key] = {"feature": value, "length": shape[0], "_type": "List"}
    return pa.schema(fields).with_metadata(
        {"huggingface": json.dumps({"info": {"features": hf}})})


def write_tasks(tasks: dict[str, int], root: Path) -> None:
    """``meta/tasks.parquet``: what lerobot's ``write_tasks`` writes for
    ``pandas.DataFrame({"task_index": [...]}, index=[task, ...])`` (``DataFrame
    .to_parquet``), without importing pandas: the index as ``__index_level_0__`` with
    the ``pandas`` metadata that ``pandas.read_parquet`` restores it from."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "str", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "object",
             "numpy_type": "str", "metadata": None}],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": _pandas_version(),
    }
    table = pa.Table.from_arrays(
        [arrow_array(np.array(list(tasks.values()), dtype=np.int64)),
         arrow_strings(list(tasks), large=True)], names=["task_index", "__index_level_0__"])
    path = root / DEFAULT_TASKS_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(meta)}), path,
                   **PARQUET_WRITE_OPTIONS)


def read_tasks(root: Path) -> dict[str, int]:
    """``meta/tasks.parquet`` -> ``{task: task_index}`` (lerobot's ``load_tasks`` as a
    dict; the task names are the pandas index, whatever its column is called)."""
    import pyarrow.parquet as pq

    # ParquetFile: read_table imports pandas
    table = pq.ParquetFile(root / DEFAULT_TASKS_PATH, page_checksum_verification=True).read()
    meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    index = (meta.get("index_columns") or ["__index_level_0__"])[0]
    if not isinstance(index, str):  # a RangeIndex: the names are a column of their own
        raise ValueError(f"{root / DEFAULT_TASKS_PATH}: the tasks are not its index")
    names = table.column(index).to_pylist()
    return dict(zip(names, table.column("task_index").to_pylist(), strict=True))


def _pandas_version() -> str:
    try:
        return metadata.version("pandas")
    except metadata.PackageNotFoundError:  # pragma: no cover - pandas comes with lerobot
        return "3.0.0"


def serialize_stats(stats: dict[str, dict[str, Any]]) -> dict:
    """lerobot's ``serialize_dict`` of dataset stats: arrays to (nested) lists."""
    return {k: {s: v.tolist() if hasattr(v, "tolist") else v for s, v in d.items()}
            for k, d in stats.items()}


# ------------------------------------------------- Arrow <-> numpy, without pandas
# pyarrow imports pandas (~0.4 s, once a process) on ``pa.array``, ``to_numpy`` and
# ``pq.read_table``; these build and read the same arrays from their buffers.
_NUMPY = {"float": np.float32, "double": np.float64, "int64": np.int64, "int32": np.int32}


def arrow_array(x: np.ndarray):
    """A numeric column ``(N,)`` (scalars) or ``(N, c)`` (fixed-size lists of c) as
    Arrow, from its bytes."""
    import pyarrow as pa

    flat = np.ascontiguousarray(x).reshape(-1)
    if flat.dtype.byteorder == ">":
        flat = flat.astype(flat.dtype.newbyteorder("<"))
    typ = {np.dtype(v): getattr(pa, "float32" if k == "float" else
                                "float64" if k == "double" else k)()
           for k, v in _NUMPY.items()}.get(flat.dtype)
    if typ is None:
        raise TypeError(f"cannot write a column of dtype {x.dtype}")
    values = pa.Array.from_buffers(typ, flat.size, [None, pa.py_buffer(flat)])
    return values if x.ndim == 1 else pa.FixedSizeListArray.from_arrays(values, x.shape[1])


def arrow_lists(x: np.ndarray):
    """``(E, c)`` -> E variable-size lists of c values (``list<double|int64>``, as the
    episodes table stores its stats)."""
    import pyarrow as pa

    offsets = np.arange(0, x.size + 1, x.shape[1], dtype=np.int32)
    return pa.ListArray.from_arrays(arrow_array(offsets), arrow_array(x.reshape(-1)))


def arrow_strings(items: list[str], large: bool = False):
    """Python strings as an Arrow ``string`` (``large_string``) array."""
    import pyarrow as pa

    raw = [s.encode() for s in items]
    offsets = np.concatenate([[0], np.cumsum([len(b) for b in raw])]).astype(
        np.int64 if large else np.int32)
    return pa.Array.from_buffers(pa.large_string() if large else pa.string(), len(raw),
                                 [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(raw))])


def arrow_string_lists(items: list[list[str]]):
    """Lists of strings as ``list<string>``."""
    import pyarrow as pa

    offsets = np.concatenate([[0], np.cumsum([len(x) for x in items])]).astype(np.int32)
    return pa.ListArray.from_arrays(arrow_array(offsets),
                                    arrow_strings([s for x in items for s in x]))


def numpy_column(column) -> np.ndarray:
    """An Arrow column without nulls of numbers ``(N,)`` or of (fixed-size or equal-
    length) lists of numbers ``(N, c)`` as numpy (a view of its buffer where it can)."""
    import pyarrow as pa

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if arr.null_count:
        raise ValueError("the column has nulls")
    n = len(arr)
    if pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        values = numpy_column(arr.flatten())
        return values.reshape(n, -1)
    dtype = _NUMPY.get(str(arr.type))
    if dtype is None:
        raise TypeError(f"cannot read a column of type {arr.type}")
    return np.frombuffer(arr.buffers()[1], dtype=dtype, count=arr.offset + n)[arr.offset:]

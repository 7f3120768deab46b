"""The restated pieces of lerobot's dataset format and statistics against lerobot's
own (lerobot 0.4.4, ``datasets``, ``pandas``), and the write path's imports.

Oracles: ``lerobot.datasets.utils`` (constants, ``create_empty_dataset_info``,
``get_hf_features_from_features``, ``write_tasks``, ``load_tasks``,
``update_chunk_file_indices``), ``lerobot.datasets.compute_stats``
(``get_feature_stats``, ``aggregate_stats``) and a fresh interpreter's ``sys.modules``.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before lerobot / huggingface_hub load
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchpromp.io import lerobot_format as fmt
from torchpromp.io import lerobot_stats as ls
from torchpromp.io.lerobot_export import lerobot_features

pytest.importorskip("lerobot")
import pandas as pd
import pyarrow.parquet as pq
from lerobot.datasets import compute_stats, utils
from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION


def test_constants_and_paths_are_lerobots():
    assert fmt.CODEBASE_VERSION == CODEBASE_VERSION
    assert fmt.DEFAULT_FEATURES == utils.DEFAULT_FEATURES
    assert list(fmt.DEFAULT_FEATURES) == list(utils.DEFAULT_FEATURES)
    for name in ("DEFAULT_CHUNK_SIZE", "DEFAULT_DATA_FILE_SIZE_IN_MB",
                 "DEFAULT_VIDEO_FILE_SIZE_IN_MB", "INFO_PATH", "STATS_PATH",
                 "DEFAULT_TASKS_PATH", "DEFAULT_DATA_PATH", "DEFAULT_EPISODES_PATH",
                 "DEFAULT_VIDEO_PATH"):
        assert getattr(fmt, name) == getattr(utils, name), name
    assert ls.QUANTILES == tuple(compute_stats.DEFAULT_QUANTILES)
    for chunk, file, size in ((0, 0, 1000), (0, 999, 1000), (3, 1, 2), (2, 1, 2)):
        assert fmt.update_chunk_file_indices(chunk, file, size) == \
            utils.update_chunk_file_indices(chunk, file, size)


@pytest.mark.parametrize("lift", [False, True])
@pytest.mark.parametrize("robot", [None, "wam7"])
def test_info_and_arrow_schema_are_lerobots(lift, robot):
    features = {**lerobot_features(7, 9, branch=lift, swivel=lift), **utils.DEFAULT_FEATURES}
    mine = fmt.create_empty_dataset_info(20, features, robot)
    ref = utils.create_empty_dataset_info(CODEBASE_VERSION, 20, features, False, robot)
    assert json.dumps(mine) == json.dumps(ref)  # the same keys in the same order
    schema = fmt.arrow_schema(features)
    ref_schema = utils.get_hf_features_from_features(features).arrow_schema
    assert schema.equals(ref_schema, check_metadata=True)


def test_arrow_schema_refuses_what_it_cannot_write():
    with pytest.raises(ValueError, match=r"'image'.*shape"):
        fmt.arrow_schema({"image": {"dtype": "image", "shape": (3, 8, 8), "names": None}})


@pytest.mark.parametrize("tasks", [["reach"], ["reach", "b", "grasp the bottle é"]])
def test_tasks_parquet_is_what_pandas_writes_and_reads_back(tmp_path, tasks):
    mapping = {t: i for i, t in enumerate(tasks)}
    fmt.write_tasks(mapping, tmp_path / "mine")
    frame = pd.DataFrame({"task_index": list(mapping.values())}, index=tasks)
    utils.write_tasks(frame, tmp_path / "ref")
    path = fmt.DEFAULT_TASKS_PATH
    # lerobot's write_tasks is pandas' to_parquet; ours adds the page checksums
    (tmp_path / "crc" / path).parent.mkdir(parents=True)
    frame.to_parquet(tmp_path / "crc" / path, write_page_checksum=True)
    assert (tmp_path / "mine" / path).read_bytes() == (tmp_path / "crc" / path).read_bytes()
    assert fmt.read_tasks(tmp_path / "mine") == fmt.read_tasks(tmp_path / "ref")
    loaded = utils.load_tasks(tmp_path / "mine")
    assert list(loaded.index) == tasks and list(loaded["task_index"]) == list(range(len(tasks)))
    assert fmt.read_tasks(tmp_path / "ref") == mapping


def test_json_and_stats_serialisation_are_lerobots(tmp_path):
    stats = {"a": {"min": np.array([1.0, 2.0]), "count": np.array([3])},
             "b.c": {"mean": np.array([0.5])}}
    assert fmt.serialize_stats(stats) == utils.serialize_dict(stats)
    info = {"é": [1, 2], "x": {"y": None}}
    fmt.write_json(info, tmp_path / "m" / "info.json")
    utils.write_json(info, tmp_path / "r" / "info.json")
    assert (tmp_path / "m" / "info.json").read_bytes() == \
        (tmp_path / "r" / "info.json").read_bytes()


# ------------------------------------------------------------------------ stats
@settings(max_examples=60, deadline=None)
@given(n_ep=st.integers(1, 9), n=st.integers(1, 200), c=st.integers(1, 5),
       dtype=st.sampled_from([np.float32, np.float64, np.int64]), seed=st.integers(0, 2**16),
       kind=st.sampled_from(["normal", "ties", "constant", "narrow", "ramp"]))
def test_batched_episode_stats_equal_lerobots_per_episode(n_ep, n, c, dtype, seed, kind):
    """Each episode of a batch against lerobot's ``get_feature_stats``, bit for bit:
    ties and constant columns (empty and partial bins), a range narrower than the
    float32 spacing (equal bin edges), ramps like the index columns."""
    rng = np.random.default_rng(seed)
    x = 10 * rng.normal(size=(n_ep, n, c))
    if kind == "ties":
        x = np.round(x)
    elif kind == "constant":
        x[:] = x[:, :1]
    elif kind == "narrow":
        x = 1000 + 1e-6 * x
    elif kind == "ramp":
        x = np.arange(n_ep * n * c).reshape(n_ep, n, c) + 10**6
    x = x.astype(dtype)
    got = ls.episode_stats(x)
    for e in range(n_ep):
        col = x[e, :, 0] if c == 1 else x[e]  # a (T,) feature as lerobot gets it
        ref = compute_stats.get_feature_stats(col, axis=0, keepdims=col.ndim == 1)
        assert list(got) == list(ref)
        for k, v in ref.items():
            assert got[k][e].shape == v.shape and np.array_equal(got[k][e], v), (e, k)


@settings(max_examples=30, deadline=None)
@given(k=st.integers(1, 12), c=st.integers(1, 4), seed=st.integers(0, 2**16))
def test_aggregate_stats_equal_lerobots(k, c, seed):
    rng = np.random.default_rng(seed)
    sets = []
    for _ in range(k):
        x = rng.normal(size=(int(rng.integers(1, 30)), c))
        sets.append({"f": {s: np.asarray(v.tolist())
                           for s, v in compute_stats.get_feature_stats(
                               x, axis=0, keepdims=False).items()}})
    ref = compute_stats.aggregate_stats(sets)
    got = ls.aggregate_stats(ls.stack_stats([{"f": {s: v[None] for s, v in d["f"].items()}}
                                             for d in sets]))
    assert got.keys() == ref.keys()
    for s, v in ref["f"].items():
        assert np.array_equal(got["f"][s], v), s


# ---------------------------------------------------------------------- imports
def test_writing_a_dataset_imports_neither_lerobot_nor_pandas(tmp_path):
    """The worker's export and the driver's merge: lerobot's import costs seconds in
    every worker process."""
    code = f"""
import sys
import numpy as np
from torchpromp.io.lerobot_export import LeRobotWriter
from torchpromp.io.lerobot_merge import merge_lerobot
for name in ("a", "b"):
    with LeRobotWriter({str(tmp_path)!r} + "/" + name, 10, 2, 2, branch=True) as w:
        w.add_episode(None, np.zeros((4, 2)), np.ones((4, 2)), np.zeros(2), branch=1)
merge_lerobot([{str(tmp_path)!r} + "/a", {str(tmp_path)!r} + "/b"], {str(tmp_path)!r} + "/m")
print(sorted(m for m in ("lerobot", "pandas", "datasets", "torchvision") if m in sys.modules))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=os.getcwd())
    assert out.stdout.strip() == "[]"
    assert pq.read_table(tmp_path / "m" / fmt.DEFAULT_DATA_PATH.format(
        chunk_index=0, file_index=0)).num_rows == 8

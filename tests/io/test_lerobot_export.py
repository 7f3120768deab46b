"""The LeRobot writer's files against lerobot's own writer, reproducibility, and the
streaming merge of shards.

Oracles: lerobot 0.4.4's writer (``LeRobotDataset.create``, ``add_frame``,
``save_episode``, ``finalize``) on the same episodes, lerobot's ``get_feature_stats``,
lerobot's reader ``LeRobotDataset(repo_id, root=...)``, and a direct export for the merge.
"""

from __future__ import annotations

import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before lerobot / huggingface_hub load
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchpromp.io import lerobot_export as le
from torchpromp.io.lerobot_merge import merge_lerobot

pytest.importorskip("lerobot")
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import get_feature_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset

REPO = "test/export"
FPS, D, E = 10, 2, 3


def _episodes(seed: int = 0, lengths=(5, 8, 3, 6, 4, 7, 2)):
    rng = np.random.default_rng(seed)
    return [dict(q=rng.normal(size=(n, D)), qd=rng.normal(size=(n, D)), env=rng.normal(size=E),
                 task=("a", "b", "c")[i % 3], branch=int(rng.integers(2)),
                 swivel=rng.normal(size=n)) for i, n in enumerate(lengths)]


def _write(root, episodes, lift: bool = False):
    with le.LeRobotWriter(root, FPS, D, E, repo_id=REPO, branch=lift, swivel=lift) as w:
        for ep in episodes:
            kw = {"branch": ep["branch"], "swivel": ep["swivel"]} if lift else {}
            w.add_episode(None, ep["q"], ep["qd"], ep["env"], ep["task"], **kw)
    return root


def _files(root) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


# ------------------------------------------------------------------------ stats
@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64])
@pytest.mark.parametrize("shape", [(161, 14), (5, 3), (2, 2), (161,), (7,), (1, 3), (1,)])
def test_feature_stats_equal_lerobots_bit_for_bit(shape, dtype):
    rng = np.random.default_rng(3)
    x = (10 * rng.normal(size=shape)).astype(dtype)
    if len(shape) == 2:
        x[:, 0] = x[0, 0]  # a constant column (the environment state is one)
    ref = get_feature_stats(x, axis=0, keepdims=x.ndim == 1)
    got = le.feature_stats(x)
    assert list(got) == list(ref)
    for k in ref:
        assert got[k].shape == ref[k].shape and np.array_equal(got[k], ref[k]), k


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 60), c=st.integers(1, 4), seed=st.integers(0, 2**16),
       ties=st.booleans())
def test_feature_stats_match_lerobot_on_random_columns(n, c, seed, ties):
    """Ties (repeated values, as rounded data has) exercise the empty/partial bins."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, c)).astype(np.float32)
    if ties:
        x = np.round(x, 1)
    ref = get_feature_stats(x, axis=0, keepdims=False)
    got = le.feature_stats(x)
    for k in ref:
        assert np.array_equal(got[k], ref[k]), k


# ---------------------------------------------------------- against lerobot's writer
@pytest.mark.parametrize("lift", [False, True])
def test_files_equal_what_lerobots_own_writer_writes(tmp_path, lift, monkeypatch):
    # lift: with the elbow branch and the swivel angle as (1,) features; lerobot 0.4.4
    # validates a (1,) feature as a (1,) array and then stores it as a scalar column,
    # which numpy 2 refuses (int() of a 1-d array): its reference gets the scalars
    import lerobot.datasets.lerobot_dataset as lds

    if lift:
        monkeypatch.setattr(lds, "validate_frame", lambda frame, features: None)
    eps = _episodes()
    features = le.lerobot_features(D, E, branch=lift, swivel=lift)
    ds = LeRobotDataset.create(REPO, FPS, features, root=tmp_path / "ref", use_videos=False)
    for ep in eps:
        q, qd = ep["q"].astype(np.float32), ep["qd"].astype(np.float32)
        state, action = np.concatenate([q, qd], 1), np.concatenate([q[1:], q[-1:]])
        for k in range(len(q)):
            frame = {le.STATE_KEY: state[k], le.ACTION_KEY: action[k],
                     le.ENV_KEY: ep["env"].astype(np.float32), "task": ep["task"]}
            if lift:
                frame[le.BRANCH_KEY] = np.int64(ep["branch"])
                frame[le.SWIVEL_KEY] = np.float32(ep["swivel"][k])
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    _write(tmp_path / "mine", eps, lift)
    ref, mine = tmp_path / "ref", tmp_path / "mine"
    assert sorted(_files(ref)) == sorted(_files(mine))
    for rel in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "meta/tasks.parquet"):
        a, b = pq.read_table(ref / rel), pq.read_table(mine / rel)
        assert a.schema == b.schema and a.equals(b), rel  # values, types, column order
    # lerobot adds a random fingerprint to the data schema; otherwise the metadata agrees
    meta_ref = json.loads(pq.read_schema(ref / "data/chunk-000/file-000.parquet")
                          .metadata[b"huggingface"])
    meta_ref.pop("fingerprint")
    meta = json.loads(pq.read_schema(mine / "data/chunk-000/file-000.parquet")
                      .metadata[b"huggingface"])
    assert meta == meta_ref
    assert (ref / "meta/info.json").read_bytes() == (mine / "meta/info.json").read_bytes()
    # lerobot aggregates float32 stats pairwise per episode, this writer float64 per
    # row group: the same numbers to float32 rounding
    s_ref = json.loads((ref / "meta/stats.json").read_text())
    s_mine = json.loads((mine / "meta/stats.json").read_text())
    assert s_ref.keys() == s_mine.keys()
    for key, stats in s_ref.items():
        assert stats.keys() == s_mine[key].keys()
        for name, v in stats.items():
            np.testing.assert_allclose(s_mine[key][name], v, rtol=2e-6, atol=1e-7,
                                       err_msg=f"{key}/{name}")
    loaded = LeRobotDataset(REPO, root=mine)
    assert loaded.num_episodes == len(eps) and len(loaded) == sum(len(e["q"]) for e in eps)
    assert loaded[5 + 8]["task"] == "c"
    if lift:
        frame = loaded[5 + 8 + 1]  # episode 2, frame 1
        assert int(frame[le.BRANCH_KEY]) == eps[2]["branch"]
        assert float(frame[le.SWIVEL_KEY]) == np.float32(eps[2]["swivel"][1])


def test_two_exports_of_the_same_episodes_are_identical_files(tmp_path):
    eps = _episodes(seed=4)
    a, b = _files(_write(tmp_path / "a", eps)), _files(_write(tmp_path / "b", eps))
    assert a == b and "meta/stats.json" in a
    stats = json.loads(a["meta/stats.json"])
    assert list(stats) == sorted(stats)


def test_batched_episodes_write_the_same_dataset(tmp_path):
    rng = np.random.default_rng(5)
    q, qd, env = rng.normal(size=(4, 6, D)), rng.normal(size=(4, 6, D)), rng.normal(size=(4, E))
    tasks = ["x", "y", "x", "z"]
    with le.LeRobotWriter(tmp_path / "batch", FPS, D, E, repo_id=REPO) as w:
        w.add_episodes(q, qd, env, tasks, t=np.arange(6) / FPS)
    eps = [dict(q=q[i], qd=qd[i], env=env[i], task=tasks[i]) for i in range(4)]
    assert _files(tmp_path / "batch") == _files(_write(tmp_path / "one", eps))
    with le.LeRobotWriter(tmp_path / "bad", FPS, D, E, repo_id=REPO) as w:
        with pytest.raises(ValueError, match="tasks must be"):
            w.add_episodes(q, qd, env, ["x"])
        with pytest.raises(ValueError, match="q and qd"):
            w.add_episodes(q[0], qd[0], env)


# ------------------------------------------------------------------------ merge
@pytest.mark.parametrize("group,frames_per_file", [(2, None), (64, None), (2, 12)])
def test_streaming_merge_equals_a_direct_export_byte_for_byte(tmp_path, monkeypatch, group,
                                                              frames_per_file):
    """Shards of 3, 1 and 3 episodes; row groups of 2 (so shard groups straddle the
    merged ones) and data files of 12 frames (episodes roll over to new files)."""
    monkeypatch.setattr(le, "EPISODES_PER_GROUP", group)
    monkeypatch.setattr(le, "FRAMES_PER_FILE", frames_per_file)
    eps = _episodes(seed=6)
    direct = _files(_write(tmp_path / "direct", eps))
    shards = [_write(tmp_path / f"s{i}", part)
              for i, part in enumerate((eps[:3], eps[3:4], eps[4:]))]
    assert merge_lerobot(shards, tmp_path / "merged", REPO) == len(eps)
    merged = _files(tmp_path / "merged")
    assert sorted(merged) == sorted(direct)
    assert merged == direct
    if frames_per_file:
        assert "data/chunk-000/file-002.parquet" in merged
    ds = LeRobotDataset(REPO, root=tmp_path / "merged")
    assert ds.num_episodes == len(eps)
    assert list(ds.meta.episodes["length"]) == [len(e["q"]) for e in eps]
    state = np.stack([np.asarray(x) for x in ds.hf_dataset.with_format("numpy")[le.STATE_KEY]])
    ref = np.concatenate([np.concatenate([e["q"], e["qd"]], 1) for e in eps]).astype(np.float32)
    assert np.array_equal(state, ref)
    assert [ds[i]["task"] for i in (0, 5, 13)] == ["a", "b", "c"]


def test_merge_refuses_mismatched_or_missing_shards(tmp_path):
    a = _write(tmp_path / "a", _episodes(lengths=(3,)))
    with le.LeRobotWriter(tmp_path / "b", FPS + 1, D, E, repo_id=REPO) as w:
        w.add_episode(None, np.zeros((3, D)), np.zeros((3, D)), np.zeros(E))
    with pytest.raises(ValueError, match="other fps or features"):
        merge_lerobot([a, tmp_path / "b"], tmp_path / "m1")
    with pytest.raises(FileNotFoundError, match="not a LeRobot dataset"):
        merge_lerobot([a, tmp_path / "nothing"], tmp_path / "m2")
    with pytest.raises(ValueError, match="empty"):
        merge_lerobot([], tmp_path / "m3")
    with pytest.raises(FileExistsError, match="not empty"):
        merge_lerobot([a], a)

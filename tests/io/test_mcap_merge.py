"""The MCAP sink and the merge by copying chunks.

Oracles: ``mcap``'s own ``Writer`` given the same records (the sink's bytes must be its
bytes), and one :class:`Recorder` writing every trajectory itself (a merge of shards,
by copy or by decoding, must be that file, byte for byte)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from mcap.writer import CompressionType, Writer

import torchpromp as tp
from torchpromp.io import Recorder, read_recording
from torchpromp.io import mcap_reader as reader_module
from torchpromp.io.mcap_sink import McapSink

F64 = torch.float64


@pytest.mark.parametrize("compression", [None, "zstd", "lz4"])
def test_sink_writes_what_mcaps_writer_writes(compression):
    rng = np.random.default_rng(1)
    metadata = [("a", {"k": "v"}), ("b", {})]
    schemas = [("s1", "jsonschema", b"{}"), ("s2", "ros2msg", b"string data")]
    channels = [("/x", "json", 1, {}), ("/y", "cdr", 2, {"m": "1"}), ("/unused", "json", 1, {})]
    chunks = [[(1, 5, b"{}", 0), (2, 7, bytes(rng.integers(0, 255, 40, dtype=np.uint8)), 3)],
              [(2, 10 + k, bytes(rng.integers(0, 255, 24, dtype=np.uint8)), k)
               for k in range(6)] + [(1, 9, b'{"a":1}', 1)]]
    ref = io.BytesIO()
    w = Writer(ref, chunk_size=1 << 62, compression={None: CompressionType.NONE,
               "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression],
               enable_crcs=True, enable_data_crcs=True)
    w.start(profile="", library="lib")
    for name, data in metadata:
        w.add_metadata(name, data)
    for s in schemas:
        w.register_schema(*s)
    for topic, enc, sid, meta in channels:
        w.register_channel(topic, enc, sid, meta)
    for chunk in chunks:
        for ch, log, data, seq in chunk:
            w.add_message(ch, log, data, log, seq)
        w.flush()
    w.finish()

    out = io.BytesIO()
    sink = McapSink(out, compression, "lib", metadata, schemas, channels, zstd_level=3)
    topic = {i + 1: c[0] for i, c in enumerate(channels)}
    for chunk in chunks:
        batch = [m for m in chunk if m[0] == 2 and len(m[2]) == 24]  # equal sizes: a batch
        for ch, log, data, seq in chunk:
            if (ch, log, data, seq) in batch:
                if batch[0] == (ch, log, data, seq):
                    sink.add_batch(topic[ch], np.array([m[1] for m in batch]),
                                   np.array([m[3] for m in batch]),
                                   np.frombuffer(b"".join(m[2] for m in batch),
                                                 np.uint8).reshape(len(batch), -1))
                continue
            sink.add(topic[ch], log, data, seq)
        sink.commit()
    sink.finish()
    assert out.getvalue() == ref.getvalue()


def _trajectory(i: int, n_t: int = 9) -> dict:
    g = torch.Generator().manual_seed(i)
    t = torch.linspace(0, 0.8, n_t, dtype=F64)
    q = torch.randn(n_t, 7, generator=g, dtype=F64) * 0.3
    return dict(t=t, q=q, qd=torch.randn(n_t, 7, generator=g, dtype=F64),
                context={"targets": torch.randn(2, 2, generator=g, dtype=F64),
                         "branch": torch.tensor(i % 2), "swivel": torch.sin(t + i)},
                obstacles=torch.rand(2, 2, generator=g, dtype=F64),
                obstacle_radii=torch.rand(2, generator=g, dtype=F64) * 0.05,
                ee_path=torch.randn(n_t, 3, generator=g, dtype=F64),
                tube=(torch.randn(n_t, 3, generator=g, dtype=F64),
                      torch.rand(n_t, 3, generator=g, dtype=F64)),
                weights=torch.randn(14, generator=g, dtype=F64),
                status="solved" if i % 3 else "infeasible", info={"i": i})


def _options():
    return dict(kinematics=tp.robots.wam7(), frame_id="wam_base", obstacle_shape="cylinder",
                obstacle_height=-0.3, obstacle_extent=(-0.05, 0.2),
                robot_description="<robot name='x'/>",
                robot_joint_names=[f"wam_j{j}" for j in range(1, 8)])


def _prim():
    basis = tp.GaussianBasis(2, dtype=F64)
    return tp.from_endpoints(torch.zeros(7, dtype=F64), torch.ones(7, dtype=F64), basis,
                             prior_var=0.1)


def _record(path, indices, first_index=0, **opts):
    with Recorder(path, {"run": "r"}, first_index=first_index, **opts) as rec:
        pid = rec.add_primitive(_prim(), name="p")
        for i in indices:
            assert rec.write_trajectory(**_trajectory(i), primitive=pid) == i
    return path


def test_merge_copies_the_shards_chunks_and_equals_one_recording(tmp_path, monkeypatch):
    opts = _options()
    direct = _record(tmp_path / "direct.mcap", range(7), **opts)
    shards = [_record(tmp_path / f"s{k}.mcap", range(a, b), first_index=a, **opts)
              for k, (a, b) in enumerate([(0, 3), (3, 6), (6, 7)])]
    # by copy: no trajectory is decoded (read_recording would be the decoding path)
    monkeypatch.setattr(reader_module, "read_recording", lambda *a: pytest.fail("decoded"))
    merged = tmp_path / "merged.mcap"
    with Recorder(merged, {"run": "r"}, **opts) as rec:
        assert [rec.append_recording(s) for s in shards] == [3, 3, 1]
        assert rec.n_trajectories == 7
    assert merged.read_bytes() == direct.read_bytes()
    monkeypatch.undo()
    back = read_recording(merged)
    assert [r.index for r in back.trajectories] == list(range(7))
    assert [r.info["branch"] for r in back.trajectories] == [i % 2 for i in range(7)]


def test_merge_decodes_shards_of_another_layout_with_the_same_result(tmp_path):
    opts = _options()
    direct = _record(tmp_path / "direct.mcap", range(5), **opts)
    # shards on their own timelines (first_index 0 each): not copyable, decoded instead
    shards = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    _record(shards[0], range(3), **opts)
    with Recorder(shards[1], {"run": "r"}, **opts) as rec:
        pid = rec.add_primitive(_prim(), name="p")
        for i in (3, 4):
            rec.write_trajectory(**_trajectory(i), primitive=pid)
    merged = tmp_path / "merged.mcap"
    with Recorder(merged, {"run": "r"}, **opts) as rec:
        for s in shards:
            rec.append_recording(s)
    assert merged.read_bytes() == direct.read_bytes()


def test_merge_refuses_a_damaged_shard(tmp_path):
    opts = _options()
    shard = _record(tmp_path / "s.mcap", range(2), **opts)
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with Recorder(tmp_path / "m.mcap", **opts) as rec, pytest.raises(reader_module.RecordingError):
        rec.append_recording(shard)


def test_branch_and_swivel_are_checked_and_named(tmp_path):
    with Recorder(tmp_path / "a.mcap") as rec:
        tr = _trajectory(1)
        rec.write_trajectory(**tr)
        for bad in ({"branch": torch.tensor(2)}, {"branch": torch.tensor([1])},
                    {"branch": torch.tensor(1.0)}, {"swivel": torch.zeros(3, dtype=F64)}):
            with pytest.raises(ValueError, match=r"context\['(branch|swivel)'\]"):
                rec.write_trajectory(**{**tr, "context": {**tr["context"], **bad}})
    (r,) = read_recording(tmp_path / "a.mcap").trajectories
    assert r.info == {"i": 1, "branch": 1}
    assert r.context["branch"].dtype == torch.int64 and r.context["branch"].shape == ()
    assert torch.equal(r.context["swivel"], tr["context"]["swivel"])

"""MCAP recording and replay: exactness, MCAP validity, ROS 2 / Foxglove interop, crash
recovery, clear errors, determinism.

Oracles: the tensors that were written (bit patterns), the ``mcap`` package's own
readers with CRC validation, ``mcap-ros2-support``'s decoder and its per-message CDR
serializer, the declared JSON Schemas (checked by a small validator below), chunk
offsets from the file's own chunk index, and a real subprocess killed with SIGKILL.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, make_reader
from mcap.stream_reader import CRCValidationError
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

import torchpromp as tp
from torchpromp.io import (
    Recorder,
    RecordingError,
    iter_joint_states,
    read_recording,
    recover_recording,
    summarize,
)
from torchpromp.io.cdr import JOINT_STATE_MSGDEF
from torchpromp.io.cdr import JointStateEncoder as _JointStateEncoder
from torchpromp.io.schemas import (
    TOPIC_EE_PATH,
    TOPIC_JOINT_STATES,
    TOPIC_SCENE,
)
from torchpromp.jobs import replay

F64 = torch.float64
REPO = Path(__file__).resolve().parents[2]

# Deterministic content shared with the SIGKILL child process (exec'd there too).
MAKE_CODE = textwrap.dedent("""
    import torch

    def make(i, n_t=20, d=3):
        g = torch.Generator().manual_seed(1000 + i)
        t = torch.linspace(0.0, 1.5, n_t, dtype=torch.float64)
        q = torch.randn(n_t, d, generator=g, dtype=torch.float64)
        qd = torch.randn(n_t, d, generator=g, dtype=torch.float64)
        ctx = {"via_y": torch.randn(2, d, generator=g, dtype=torch.float64),
               "xi": torch.rand(2, generator=g, dtype=torch.float64)}
        obs = torch.randn(2, 3, generator=g, dtype=torch.float64)
        radii = torch.rand(2, generator=g, dtype=torch.float64) * 0.1 + 0.05
        ee = torch.randn(n_t, 3, generator=g, dtype=torch.float64)
        tube = (ee, torch.rand(n_t, 3, generator=g, dtype=torch.float64) * 0.02)
        return dict(t=t, q=q, qd=qd, context=ctx, obstacles=obs, obstacle_radii=radii,
                    ee_path=ee, tube=tube, status="solved" if i % 3 else "infeasible",
                    info={"shard": i % 2})

    def primitive(d=3, nf=5):
        import torchpromp as tp
        g = torch.Generator().manual_seed(7)
        a = torch.randn(d * nf, d * nf, generator=g, dtype=torch.float64)
        cov = a @ a.mT / (d * nf) + 0.1 * torch.eye(d * nf, dtype=torch.float64)
        mean = torch.randn(d * nf, generator=g, dtype=torch.float64)
        noise = 1e-4 * torch.eye(d, dtype=torch.float64)
        return tp.ProMP(mean, cov, tp.GaussianBasis(nf), duration=1.5, noise_cov=noise)
""")
_ns: dict = {}
exec(MAKE_CODE, _ns)
make, make_primitive = _ns["make"], _ns["primitive"]


def write(path: Path, n: int, compression: str | None = "zstd", **kw) -> str:
    with Recorder(path, metadata={"recipe": "[task]\nn = 3\n", "seed": "0"},
                  compression=compression, **kw) as rec:
        pid = rec.add_primitive(make_primitive(), name="prior")
        for i in range(n):
            assert rec.write_trajectory(**make(i), primitive=pid) == i
    return pid


def bits(x: torch.Tensor) -> torch.Tensor:
    """Bit pattern of a float tensor (torch.equal would accept -0.0 == 0.0)."""
    return x.contiguous().view({F64: torch.int64, torch.float32: torch.int32}[x.dtype])


def assert_same_bits(a: torch.Tensor, b: torch.Tensor) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape
    assert torch.equal(bits(a), bits(b))


def assert_matches_source(r, i: int) -> None:
    src = make(i)
    assert r.index == i
    for k in ("t", "q", "qd", "obstacles", "obstacle_radii", "ee_path"):
        assert_same_bits(getattr(r, k), src[k])
    for a, b in zip(r.tube, src["tube"], strict=True):
        assert_same_bits(a, b)
    assert r.context.keys() == src["context"].keys()
    for k in src["context"]:
        assert_same_bits(r.context[k], src["context"][k])
    assert r.status == src["status"] and r.info == src["info"]


@pytest.fixture
def recording(tmp_path) -> tuple[Path, str]:
    path = tmp_path / "run.mcap"
    return path, write(path, 6)


# ------------------------------------------------------------------- exactness
def test_float64_round_trip_is_bit_exact(recording):
    path, pid = recording
    rec = read_recording(path)
    assert rec.complete and len(rec) == 6
    for i, r in enumerate(rec.trajectories):
        assert_matches_source(r, i)
        assert r.primitive == pid
    p, stored = make_primitive(), rec.primitives[pid]
    for a, b in ((stored.mean, p.mean), (stored.cov, p.cov), (stored.centers, p.basis.centers),
                 (stored.width, p.basis.width), (stored.duration, p.duration),
                 (stored.noise_cov, p.noise_cov)):
        assert_same_bits(a, b)
    assert rec.metadata == {"recipe": "[task]\nn = 3\n", "seed": "0"}
    assert rec.format["torchpromp_version"] == tp.__version__


def test_rebuilt_primitive_has_identical_marginals(recording):
    path, pid = recording
    p, q = make_primitive(), read_recording(path).primitives[pid].promp()
    t = torch.linspace(0, 1.5, 7, dtype=F64)
    for a, b in zip(p.marginals(t), q.marginals(t), strict=True):
        assert_same_bits(a, b)


@given(st.lists(st.floats(allow_nan=False, width=32), min_size=1, max_size=12),
       st.sampled_from([F64, torch.float32]))
def test_round_trip_keeps_dtype_and_bits_of_extreme_values(tmp_path_factory, values, dtype):
    # subnormals, -0.0, huge magnitudes: the bytes go through untouched
    path = tmp_path_factory.mktemp("x") / "x.mcap"
    x = torch.tensor(values, dtype=dtype)
    t = torch.arange(len(values), dtype=F64)
    q = x.reshape(-1, 1).to(dtype)
    with Recorder(path, compression=None) as rec:
        rec.write_trajectory(t, q, -q, context={"x": x, "k": torch.arange(3)}, weights=x)
    r = read_recording(path).trajectories[0]
    assert_same_bits(r.q, q)
    assert_same_bits(r.qd, -q)
    assert_same_bits(r.weights, x)
    assert_same_bits(r.context["x"], x)
    assert torch.equal(r.context["k"], torch.arange(3))


def test_posterior_distribution_round_trips_through_its_prior(tmp_path):
    path = tmp_path / "post.mcap"
    prior = make_primitive()
    post = prior.condition(torch.randn(2, 1, 3, dtype=F64, generator=torch.Generator()
                                       .manual_seed(3)),
                           t=torch.tensor([[0.5], [1.0]], dtype=F64))  # batch of 2 posteriors
    assert post.cov_factor is not None
    with Recorder(path) as rec:
        pid = rec.add_primitive(prior)
        for i in range(2):
            rec.write_trajectory(**make(i), primitive=pid, mean=post.mean[i],
                                 cov_factor=post.cov_factor[i])
        rec.write_trajectory(**make(2), primitive=pid)
    got = read_recording(path)
    for i in range(2):
        d = got.distribution(i)
        assert_same_bits(d.mean, post.mean[i])
        assert_same_bits(d.cov, post[i].cov)
    assert_same_bits(got.distribution(2).cov, prior.cov)


def test_same_primitive_is_written_once(tmp_path):
    path = tmp_path / "p.mcap"
    p = make_primitive()
    with Recorder(path) as rec:
        a = rec.add_primitive(p)
        assert rec.add_primitive(make_primitive()) == a  # same content, new object
        b = rec.add_primitive(tp.ProMP(p.mean + 1.0, p.cov, p.basis, 1.5))
        assert b != a
        for i in range(4):
            rec.write_trajectory(**make(i), primitive=a if i % 2 else b)
    rec = read_recording(path)
    assert rec.topics["/torchpromp/primitive"] == 2
    assert set(rec.primitives) == {a, b}
    assert [r.primitive for r in rec.trajectories] == [b, a, b, a]


# ------------------------------------------------------------- MCAP validity
def test_file_passes_mcap_reader_with_crc_validation(recording):
    path, _ = recording
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        n = sum(1 for _ in reader.iter_messages(log_time_order=False))
        summary = reader.get_summary()
    with open(path, "rb") as f:  # the non-seeking reader also checks the data-section CRC
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == n
    assert summary.statistics.message_count == n == 1 + 6 * (20 + 3)
    # the primitive's chunk, then one chunk per trajectory
    assert len(summary.chunk_indexes) == 1 + 6
    assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
    assert {c.topic for c in summary.channels.values()} >= {
        TOPIC_JOINT_STATES, TOPIC_EE_PATH, TOPIC_SCENE}
    for c in summary.channels.values():  # every channel has a schema
        assert c.schema_id != 0 and summary.schemas[c.schema_id].data
    names = {s.name for s in summary.schemas.values()}
    assert {"sensor_msgs/msg/JointState", "foxglove.PosesInFrame",
            "foxglove.SceneUpdate"} <= names
    assert summary.metadata_indexes


def test_corrupted_chunk_fails_crc_and_recovery_keeps_every_other_chunk(tmp_path):
    # uncompressed, so that the chunk CRC (not the decompressor) is what notices
    path = tmp_path / "plain.mcap"
    write(path, 6, compression=None)
    with open(path, "rb") as f:
        # chunk 0 holds the primitive, chunk 1 + i trajectory i
        chunk = make_reader(f).get_summary().chunk_indexes[1 + 3]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length - 10] ^= 0xFF  # inside trajectory 3's
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with open(bad, "rb") as f, pytest.raises(CRCValidationError):
        list(make_reader(f, validate_crcs=True).iter_messages())
    with pytest.raises(RecordingError):
        read_recording(bad)
    rec = recover_recording(bad)  # the summary indexes the chunks after the damaged one
    assert len(rec) == 5 and rec.dropped > 0
    for r, i in zip(rec.trajectories, [0, 1, 2, 4, 5], strict=True):
        assert_matches_source(r, i)


def _chunks_of(path: Path):
    """``(offset, length, channels defined, channels used, messages, trajectory indexes)``
    of every chunk of an intact file, from its own chunk index and the chunks' records."""
    import io as _io

    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topic = {c.id: c.topic for c in summary.channels.values()}
    out = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        raw = data[ci.chunk_start_offset:ci.chunk_start_offset + ci.chunk_length]
        inner = breakup_chunk(next(StreamReader(_io.BytesIO(raw), skip_magic=True,
                                                emit_chunks=True).records))
        msgs = [r for r in inner if isinstance(r, Message)]
        n_traj = sum(topic[m.channel_id] == "/torchpromp/trajectory" for m in msgs)
        out.append((ci.chunk_start_offset, ci.chunk_length,
                    {r.id for r in inner if isinstance(r, Channel)},
                    {m.channel_id for m in msgs}, len(msgs), n_traj))
    return out, summary


@pytest.mark.parametrize("compression", [None, "zstd"])
@pytest.mark.parametrize("cut", ["no summary", "no chunk index"])
@pytest.mark.parametrize("where", ["payload", "length"])
def test_recovery_without_a_summary_finds_the_next_chunk_past_a_damaged_one(
        tmp_path, compression, cut, where):
    """A file cut after its data section (or after its summary's schemas and channels),
    one bit flipped in chunk k: recovery scans past the damage to the next chunk record
    and keeps every trajectory but chunk k's, and those of later chunks on a channel
    only chunk k defined where no summary copy of it is left. It counts one skipped part
    per lost chunk and, where the damaged chunk's length still reads (a payload flip),
    exactly its messages as dropped. Oracle: the intact file's own chunk index."""
    src = tmp_path / "ok.mcap"
    write(src, 5, compression=compression)
    chunks, _ = _chunks_of(src)
    data = src.read_bytes()
    with open(src, "rb") as f:
        f.seek(-(8 + 20 + 1 + 8) + 9, os.SEEK_END)
        summary_start = int.from_bytes(f.read(8), "little")
    if cut == "no summary":
        end = summary_start
    else:  # the summary's schemas and channels kept, from its statistics on cut off
        end = summary_start
        while data[end] in (0x03, 0x04):  # schema, channel records
            end += 9 + int.from_bytes(data[end + 1:end + 9], "little")
        assert data[end] == 0x0B and end > summary_start
    first_traj = [sum(c[5] for c in chunks[:k]) for k in range(len(chunks))]
    n_traj = sum(c[5] for c in chunks)
    for k, (offset, length, defines, _, n_msgs, _) in enumerate(chunks):
        bad = bytearray(data[:end])
        bad[offset + (9 + length // 2 if where == "payload" else 4)] ^= 0x20
        path = tmp_path / f"bad{k}.mcap"
        path.write_bytes(bytes(bad))
        # the oracle: chunk k, and later chunks on a channel only chunk k defined
        lost = {k} | ({j for j, c in enumerate(chunks) if j > k and c[3] & defines}
                      if cut == "no summary" else set())
        want = [i for j, c in enumerate(chunks) if j not in lost
                for i in range(first_traj[j], first_traj[j] + c[5])]
        rec = recover_recording(path, tmp_path / f"fixed{k}.mcap")
        assert [r.index for r in rec.trajectories] == want, (k, lost)
        for r in rec.trajectories:
            assert_matches_source(r, r.index)
        assert rec.skipped == len(lost) and not rec.complete
        n_lost = sum(chunks[j][4] for j in lost)
        if where == "payload":
            assert rec.dropped == n_lost
        else:  # the damaged chunk's end is unknown: its message indexes cannot be found
            assert rec.dropped == n_lost - n_msgs
        again = read_recording(tmp_path / f"fixed{k}.mcap")
        assert [r.index for r in again.trajectories] == want
        rows = dict(summarize(rec))  # what replay --recover prints
        assert rows["damaged parts skipped"] == str(len(lost))
        shown = [n for part in rows.get("trajectories missing", "").split(", ") if part
                 for a, _, b in [part.partition("-")] for n in range(int(a), int(b or a) + 1)]
        assert shown == ([i for i in range(want[0], want[-1]) if i not in want] if want else [])
    assert n_traj == 5


def test_replay_recover_fails_when_a_damaged_file_gives_nothing_back(tmp_path, capsys):
    """No summary and chunk 0 (which defines every channel) damaged: nothing can be
    recovered, and replay --recover says so with exit code 2 after its summary; a
    damaged chunk later on keeps the rest and exits 0."""
    src = tmp_path / "ok.mcap"
    write(src, 5)
    chunks, _ = _chunks_of(src)
    data = src.read_bytes()
    with open(src, "rb") as f:
        f.seek(-(8 + 20 + 1 + 8) + 9, os.SEEK_END)
        summary_start = int.from_bytes(f.read(8), "little")
    for k, code in ((0, 2), (len(chunks) - 1, 0)):
        bad = bytearray(data[:summary_start])
        offset, length = chunks[k][:2]
        bad[offset + 9 + length // 2] ^= 0x20
        path = tmp_path / f"bad{k}.mcap"
        path.write_bytes(bytes(bad))
        assert _cli(str(path), "--recover") == code
        out, err = capsys.readouterr()
        assert "damaged parts skipped" in out and "Traceback" not in err
        assert ("nothing could be recovered" in err) == (code == 2)


def test_damage_outside_chunks_fails_the_data_section_crc(recording, tmp_path):
    path, _ = recording
    data = bytearray(path.read_bytes())
    at = data.index(b"[task]")  # inside the run metadata record, which no chunk CRC covers
    data[at] = ord("{")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with open(bad, "rb") as f, pytest.raises(CRCValidationError):
        list(NonSeekingReader(f, validate_crcs=True).iter_messages())
    with pytest.raises(RecordingError, match="data-section CRC"):
        read_recording(bad)


@settings(max_examples=40, deadline=None)
@given(where=st.floats(0, 1, exclude_max=True), flip=st.integers(1, 255))
def test_any_flipped_byte_is_an_error_or_a_correct_prefix(tmp_path_factory, where, flip):
    """One damaged byte anywhere (magic, header, chunks, message indexes, summary, footer):
    reading refuses with RecordingError, and recovery returns RecordingError or
    trajectories equal to the source, never another exception or wrong data."""
    tmp = tmp_path_factory.mktemp("flip")
    path = tmp / "ok.mcap"
    if not path.exists():
        write(path, 3, compression=None)
    data = bytearray(path.read_bytes())
    at = int(where * len(data))
    data[at] ^= flip
    bad = tmp / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError):
        read_recording(bad)
    try:
        rec = recover_recording(bad)
    except RecordingError:
        return
    # source trajectories in order: a prefix, or the others where a damaged chunk was
    # skipped through the summary's index
    indexes = [r.index for r in rec.trajectories]
    assert indexes == sorted(set(indexes))
    for r in rec.trajectories:
        assert_matches_source(r, r.index)


# ---------------------------------------------------------- ROS 2 and Foxglove
def test_joint_states_decode_with_mcap_ros2_decoder(recording):
    path, _ = recording
    msgs = list(iter_joint_states(path))
    assert len(msgs) == 6 * 20
    rec = read_recording(path)
    for i, r in enumerate(rec.trajectories):
        for k in range(20):
            log_time, js = msgs[20 * i + k]
            assert js.name == ["joint_1", "joint_2", "joint_3"]
            assert js.position == r.q[k].tolist() and js.velocity == r.qd[k].tolist()
            assert list(js.effort) == []
            assert js.header.stamp.sec * 10**9 + js.header.stamp.nanosec == log_time
    # through the generic reader API as well, the way ROS tools consume it
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        first = next(reader.iter_decoded_messages(topics=[TOPIC_JOINT_STATES]))
    assert first.schema.encoding == "ros2msg" and first.channel.message_encoding == "cdr"


def test_robot_description_is_a_ros2_string_at_time_zero(tmp_path):
    path = tmp_path / "urdf.mcap"
    from torchpromp.robots.wam import wam7_urdf

    urdf = wam7_urdf()
    names = [f"wam_j{i}" for i in range(1, 8)]
    src = make(0, d=7)
    with Recorder(path, robot_joint_names=names, robot_description=urdf) as rec:
        rec.write_trajectory(src["t"], src["q"], src["qd"])
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        got = list(reader.iter_decoded_messages(topics=["/robot_description"]))
    assert len(got) == 1 and got[0].message.log_time == 0
    assert got[0].decoded_message.data == urdf
    assert next(iter_joint_states(path))[1].name == names
    assert len(read_recording(path)) == 1
    assert len(recover_recording(path)) == 1


@given(st.lists(st.text(min_size=0, max_size=9), min_size=1, max_size=8),
       st.integers(1, 6), st.integers(0, 2**40), st.text(max_size=5))
def test_joint_state_encoder_matches_mcap_ros2_serializer(names, n_t, t0, frame):
    enc = _JointStateEncoder(names, frame_id=frame)
    ref = serialize_dynamic("sensor_msgs/msg/JointState",
                            JOINT_STATE_MSGDEF)["sensor_msgs/msg/JointState"]
    rng = np.random.default_rng(len(names) + n_t)
    q, qd = rng.normal(size=(n_t, len(names))), rng.normal(size=(n_t, len(names)))
    stamps = t0 + np.arange(n_t, dtype=np.int64) * 999_999_999
    out = enc.encode(stamps, q, qd)
    for k in range(n_t):
        want = ref({"header": {"stamp": {"sec": int(stamps[k] // 10**9),
                                         "nanosec": int(stamps[k] % 10**9)},
                               "frame_id": frame},
                    "name": names, "position": q[k].tolist(), "velocity": qd[k].tolist(),
                    "effort": []})
        assert out[k].tobytes() == want


def _validate(value, schema: dict, root: dict, where: str = "$") -> None:
    """A small JSON Schema checker (type, properties, required, items, oneOf/const,
    enum, $ref) for the subset the recorder declares."""
    if "$ref" in schema:
        node = root
        for part in schema["$ref"].lstrip("#/").split("/"):
            node = node[part]
        return _validate(value, node, root, where)
    if "oneOf" in schema:
        ok = 0
        for s in schema["oneOf"]:
            try:
                _validate(value, s, root, where)
                ok += 1
            except AssertionError:
                pass
        assert ok == 1, f"{where}: matches {ok} alternatives of oneOf"
        return None
    if "const" in schema:
        assert value == schema["const"], where
    if "enum" in schema:
        assert value in schema["enum"], where
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        py = {"object": dict, "array": list, "string": str, "boolean": bool,
              "null": type(None), "number": (int, float), "integer": int}
        assert any(isinstance(value, py[t]) and not (t in ("number", "integer")
                   and isinstance(value, bool)) for t in types), f"{where}: not {types}"
    if isinstance(value, dict):
        for k in schema.get("required", []):
            assert k in value, f"{where}: missing {k!r}"
        for k, v in value.items():
            if k in schema.get("properties", {}):
                _validate(v, schema["properties"][k], root, f"{where}.{k}")
            elif isinstance(schema.get("additionalProperties"), dict):
                _validate(v, schema["additionalProperties"], root, f"{where}.{k}")
    if isinstance(value, list) and "items" in schema:
        for i, v in enumerate(value):
            _validate(v, schema["items"], root, f"{where}[{i}]")
    return None


def test_json_messages_match_their_declared_schemas(recording):
    path, _ = recording
    seen = set()
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding != "json":
                continue
            assert schema.encoding == "jsonschema"
            s = json.loads(schema.data)
            assert s["title"] == schema.name
            _validate(json.loads(msg.data), s, s)
            seen.add(schema.name)
    assert seen == {"torchpromp.Primitive", "torchpromp.Trajectory"}


def _views(path) -> list[dict]:
    """The ``/ee_path`` and ``/scene`` messages in file order, decoded by Foxglove's
    published protobuf classes (field names as in the schema)."""
    pytest.importorskip("foxglove_schemas_protobuf")
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from google.protobuf.json_format import MessageToDict

    out = []
    with open(path, "rb") as f:
        for _, channel, msg in make_reader(f).iter_messages(topics=[TOPIC_EE_PATH,
                                                                    TOPIC_SCENE]):
            cls = PosesInFrame if channel.topic == TOPIC_EE_PATH else SceneUpdate
            out.append(MessageToDict(cls.FromString(msg.data), preserving_proto_field_name=True,
                                     always_print_fields_with_no_presence=True))
    return out


def test_foxglove_views_show_the_recorded_geometry(recording):
    path, _ = recording
    decoded = _views(path)
    views = {TOPIC_EE_PATH: decoded[::2], TOPIC_SCENE: decoded[1::2]}
    for i in range(6):
        src = make(i)
        path_pts = [[p["position"][k] for k in "xyz"] for p in views[TOPIC_EE_PATH][i]["poses"]]
        np.testing.assert_allclose(path_pts, src["ee_path"].numpy(), rtol=1e-5, atol=1e-12)
        ents = {e["id"]: e for e in views[TOPIC_SCENE][i]["entities"]}
        diam = [s["size"]["x"] for s in ents["obstacles"]["spheres"]]
        np.testing.assert_allclose(diam, 2 * src["obstacle_radii"].numpy(), rtol=1e-5)
        size = [[s["size"][k] for k in "xyz"] for s in ents["tube"]["spheres"]]
        np.testing.assert_allclose(size, 4 * src["tube"][1].numpy(), rtol=1e-5, atol=1e-12)
        assert views[TOPIC_SCENE][i]["deletions"][0]["type"] == "ALL"  # clear the previous one


def test_thinned_views_keep_exact_record_and_last_step(tmp_path):
    path = tmp_path / "thin.mcap"
    write(path, 2, view_every=6)
    rec = read_recording(path)
    msgs = list(iter_joint_states(path))
    shown = [0, 6, 12, 18, 19]  # and the last step
    assert len(msgs) == 2 * len(shown)
    views = _views(path)
    for i, r in enumerate(rec.trajectories):
        assert_matches_source(r, i)  # the exact record keeps all 20 steps
        for j, k in enumerate(shown):
            assert msgs[5 * i + j][1].position == r.q[k].tolist()
        ee_view, scene = views[2 * i], views[2 * i + 1]
        np.testing.assert_allclose([[p["position"][c] for c in "xyz"] for p in ee_view["poses"]],
                                   r.ee_path[shown].numpy(), rtol=1e-5)
        tube = next(e for e in scene["entities"] if e["id"] == "tube")
        assert len(tube["spheres"]) == len(tube["lines"][0]["points"]) == len(shown)


def test_log_times_follow_trajectory_times_end_to_end(tmp_path):
    path = tmp_path / "t.mcap"
    write(path, 3, gap=0.25)
    rec = read_recording(path)
    stamps = np.array([lt for lt, _ in iter_joint_states(path)]).reshape(3, 20)
    start = 0
    for i, r in enumerate(rec.trajectories):
        want = start + np.rint((r.t - r.t[0]).numpy() * 1e9).astype(np.int64)
        np.testing.assert_array_equal(stamps[i], want)
        assert r.start_ns == start
        start = int(want[-1]) + 250_000_000


# ------------------------------------------------------------- crash safety
CHILD = """
import sys, time
sys.path.insert(0, {repo!r})
{make_code}
from torchpromp.io import Recorder
rec = Recorder(sys.argv[1], metadata={{"recipe": "[task]\\nn = 3\\n", "seed": "0"}})
pid = rec.add_primitive(primitive(), name="prior")
for i in range(100000):
    rec.write_trajectory(**make(i), primitive=pid)
    print(i, flush=True)
    time.sleep(0.002)
"""


def test_sigkill_mid_run_recovers_every_flushed_trajectory(tmp_path):
    path = tmp_path / "killed.mcap"
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(repo=str(REPO), make_code=MAKE_CODE))
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONHASHSEED": "0"})
    flushed = -1
    try:
        while flushed < 8:
            line = proc.stdout.readline()
            assert line, "child exited early"
            flushed = int(line)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    with pytest.raises(RecordingError, match="recover"):
        read_recording(path)
    fixed = tmp_path / "fixed.mcap"
    rec = recover_recording(path, fixed)
    assert not rec.complete
    assert len(rec) >= flushed + 1  # every trajectory reported flushed is there
    for i, r in enumerate(rec.trajectories):
        assert_matches_source(r, i)
    again = read_recording(fixed)  # a valid, indexed file with the same content
    assert again.complete and len(again) == len(rec)
    for i, r in enumerate(again.trajectories):
        assert_matches_source(r, i)
    # ... and exactly what a clean run that stopped there writes
    clean = tmp_path / "clean.mcap"
    write(clean, len(rec))
    assert fixed.read_bytes() == clean.read_bytes()


def _chunk_ends(path: Path) -> list[int]:
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return [c.chunk_start_offset + c.chunk_length for c in s.chunk_indexes]


@pytest.mark.parametrize("compression", ["zstd", None])
def test_truncation_is_recovered_or_rejected_clearly(tmp_path, compression):
    path = tmp_path / "full.mcap"
    write(path, 5, compression=compression)
    data = path.read_bytes()
    ends = _chunk_ends(path)
    rng = np.random.default_rng(0)
    cuts = sorted({0, 3, 8, 9, 20, 60, 200, *ends, *(e - 1 for e in ends), len(data) - 1,
                   len(data) - 9, *rng.integers(0, len(data), 12).tolist()})
    n_rejected = 0
    for cut in cuts:
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        with pytest.raises(RecordingError):
            read_recording(cut_path)
        try:
            rec = recover_recording(cut_path, tmp_path / f"fix{cut}.mcap")
        except RecordingError as e:
            assert "truncated" in str(e) or "not an MCAP" in str(e)
            assert cut <= ends[0]  # only files cut before the first chunk can be hopeless
            n_rejected += 1
            continue
        # exactly the trajectories whose chunk is wholly inside the file, bit-exact (the
        # first chunk holds the primitive)
        assert len(rec) == sum(e <= cut for e in ends[1:])
        for i, r in enumerate(rec.trajectories):
            assert_matches_source(r, i)
        fixed = read_recording(tmp_path / f"fix{cut}.mcap")
        assert len(fixed) == len(rec)
    assert n_rejected >= 3  # cuts inside the magic and header


def test_recovering_a_complete_file_returns_it_unchanged(tmp_path):
    path = tmp_path / "full.mcap"
    p = make_primitive()
    with Recorder(path) as rec:
        a = rec.add_primitive(p)
        for i in range(3):
            rec.write_trajectory(**make(i), primitive=a)
        late = rec.add_primitive(tp.ProMP(p.mean * 2, p.cov, p.basis, 1.5))  # after the last
    got = recover_recording(path, tmp_path / "same.mcap")
    assert got.complete and len(got) == 3 and got.dropped == 0
    assert set(got.primitives) == {a, late} == set(read_recording(path).primitives)
    assert (tmp_path / "same.mcap").read_bytes() == path.read_bytes()


def test_exception_inside_the_recorder_leaves_a_readable_file(tmp_path):
    path = tmp_path / "exc.mcap"
    with pytest.raises(ZeroDivisionError), Recorder(path) as rec:
        for i in range(3):
            rec.write_trajectory(**make(i))
        _ = 1 / 0
    assert len(read_recording(path)) == 3


def test_unfinished_file_without_trajectories_is_recovered_empty(tmp_path):
    path = tmp_path / "open.mcap"
    rec = Recorder(path, metadata={"seed": "3"})
    snapshot = path.read_bytes()  # what a kill right after start leaves
    rec.close()
    (tmp_path / "snap.mcap").write_bytes(snapshot)
    got = recover_recording(tmp_path / "snap.mcap")
    assert len(got) == 0 and got.metadata == {"seed": "3"} and not got.complete


# ------------------------------------------------------------- clear errors
@pytest.mark.parametrize("content", [b"", b"hello, world\n", b"\x89MCAP", bytes(range(256))])
def test_non_mcap_file_gives_clear_error(tmp_path, content):
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match="not an MCAP"):
        read_recording(path)
    with pytest.raises(RecordingError, match="not an MCAP"):
        recover_recording(path)


def test_mcap_that_is_not_a_recording_gives_clear_error(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(RecordingError, match="not a torchpromp recording"):
        read_recording(path)


def test_bad_inputs_are_rejected_with_named_arguments(tmp_path):
    p = make_primitive()
    with pytest.raises(ValueError, match="compression"):
        Recorder(tmp_path / "a.mcap", compression="gzip")
    with pytest.raises(TypeError, match="metadata"):
        Recorder(tmp_path / "a.mcap", metadata={"seed": 0})
    src = make(0)
    with Recorder(tmp_path / "b.mcap") as rec:
        with pytest.raises(ValueError, match="batch_shape"):
            rec.add_primitive(p.condition(torch.zeros(2, 1, 3, dtype=F64),
                                          t=torch.tensor([[0.5], [0.7]], dtype=F64)))
        with pytest.raises(TypeError, match="promp"):
            rec.add_primitive("prior")
        with pytest.raises(ValueError, match="strictly increasing"):
            rec.write_trajectory(src["t"].flip(0), src["q"], src["qd"])
        with pytest.raises(ValueError, match="q must"):
            rec.write_trajectory(src["t"], src["q"][:-1], src["qd"])
        with pytest.raises(ValueError, match="same shape"):
            rec.write_trajectory(src["t"], src["q"], src["qd"][:, :2])
        with pytest.raises(ValueError, match="unknown"):
            rec.write_trajectory(src["t"], src["q"], src["qd"], primitive="deadbeef")
        with pytest.raises(ValueError, match="obstacle_radii"):
            rec.write_trajectory(src["t"], src["q"], src["qd"], obstacles=src["obstacles"],
                                 obstacle_radii=torch.ones(5, dtype=F64))
        with pytest.raises(ValueError, match="ee_path"):
            rec.write_trajectory(src["t"], src["q"], src["qd"], ee_path=src["ee_path"][:3])
        with pytest.raises(ValueError, match="finite"):
            rec.write_trajectory(src["t"], src["q"], src["qd"],
                                 ee_path=torch.full((20, 3), float("nan"), dtype=F64))
        with pytest.raises(TypeError, match="info"):
            rec.write_trajectory(src["t"], src["q"], src["qd"], info={"x": torch.ones(2)})
        rec.write_trajectory(src["t"], src["q"], src["qd"])
        with pytest.raises(ValueError, match="DoF"):
            rec.write_trajectory(src["t"], src["q"][:, :2], src["qd"][:, :2])
    assert len(read_recording(tmp_path / "b.mcap")) == 1  # rejected calls wrote nothing


# ---------------------------------------------------------------- determinism
@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
def test_same_content_gives_byte_identical_files(tmp_path, compression):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write(a, 4, compression=compression)
    write(b, 4, compression=compression)
    assert a.read_bytes() == b.read_bytes()
    assert read_recording(a).format["compression"] == (compression or "none")


# ---------------------------------------------------------------------- CLI
def _cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="torchpromp")
    replay.add_parser(parser.add_subparsers(dest="command"), "replay")
    return replay.run(parser.parse_args(["replay", *argv]))


def test_replay_prints_summary_and_plots(recording, tmp_path, capsys):
    path, _ = recording
    png = tmp_path / "q.png"
    assert _cli(str(path), "--plot", str(png)) == 0
    out = capsys.readouterr().out
    assert "trajectories" in out and " 6\n" in out and "status.infeasible" in out
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_replay_on_truncated_file_exits_cleanly_and_recovers(recording, tmp_path, capsys):
    path, _ = recording
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: _chunk_ends(path)[3] + 5])  # primitive + 3
    assert _cli(str(cut)) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchpromp replay: error:") and "--recover" in err
    assert "Traceback" not in err
    fixed = tmp_path / "fixed.mcap"
    assert _cli(str(cut), "--recover", "--out", str(fixed)) == 0
    assert "no (recovered)" in capsys.readouterr().out
    assert len(read_recording(fixed)) == 3


def test_replay_on_non_mcap_file_exits_with_message(tmp_path, capsys):
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a recording")
    assert _cli(str(bad)) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert _cli(str(tmp_path / "missing.mcap")) == 2
    assert _cli(str(bad), "--out", "x.mcap") == 2  # --out without --recover


# --------------------------------------------------------------------- CUDA
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_and_float32_tensors_are_recorded_exactly(tmp_path):
    path = tmp_path / "cuda.mcap"
    src = make(0)
    q = src["q"].float().cuda()
    p = make_primitive().to("cuda")
    with Recorder(path) as rec:
        pid = rec.add_primitive(p)
        rec.write_trajectory(src["t"].cuda(), q, q, primitive=pid, ee_path=src["ee_path"].cuda())
    r = read_recording(path)
    assert_same_bits(r.trajectories[0].q, q.cpu())
    assert_same_bits(r.primitives[pid].mean, p.mean.cpu())


def test_the_writer_holds_bytes_only_per_trajectory(tmp_path):
    # the chunk indexes are kept as serialized records until the summary (mcap's Writer
    # keeps a ~0.65 KB object a chunk: 65 MB for a merged file of 10^5 trajectories)
    import tracemalloc

    t = torch.linspace(0, 1, 5, dtype=torch.float64)
    q = torch.zeros(5, 3, dtype=torch.float64)
    with Recorder(tmp_path / "a.mcap", {"run": "x"}) as rec:
        for _ in range(20):
            rec.write_trajectory(t, q, q)
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(2000):
            rec.write_trajectory(t, q + 1, q)
        grown = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.stop()
    assert grown < 200 * 2000
    assert len(read_recording(tmp_path / "a.mcap")) == 2020

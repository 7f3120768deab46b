"""The views' protobuf schemas and messages against Foxglove's published definitions
(the ``foxglove-schemas-protobuf`` package): the descriptor sets stored in the file
define Foxglove's messages field by field, and every message the recorder emits is
decoded by Foxglove's own classes into the geometry it was given, with no field
outside the schema.
"""

from __future__ import annotations

import pytest
import torch

from torchpromp.io import Recorder, foxglove_descriptors
from torchpromp.io.schemas import TOPIC_EE_PATH, TOPIC_SCENE, _default_schemas

pytest.importorskip("foxglove_schemas_protobuf")
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pool, unknown_fields
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader

F64 = torch.float64


def _fields(desc) -> list[tuple]:
    return [(f.name, f.number, f.type, f.is_repeated,
             f.message_type.full_name if f.message_type else None,
             f.enum_type.full_name if f.enum_type else None) for f in desc.fields]


def _messages(desc, seen=None) -> dict:
    """Every message type reachable from ``desc``, by full name."""
    seen = {} if seen is None else seen
    if desc.full_name not in seen:
        seen[desc.full_name] = desc
        for f in desc.fields:
            if f.message_type is not None:
                _messages(f.message_type, seen)
    return seen


@pytest.mark.parametrize("data,proto", [(foxglove_descriptors.POSES_IN_FRAME, PosesInFrame),
                                        (foxglove_descriptors.SCENE_UPDATE, SceneUpdate)])
def test_stored_descriptors_define_foxglove_messages_field_by_field(data, proto):
    fds = FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:  # dependencies first, as MCAP readers load them
        pool.Add(f)
    name = proto.DESCRIPTOR.full_name
    mine, ref = _messages(pool.FindMessageTypeByName(name)), _messages(proto.DESCRIPTOR)
    assert mine.keys() == ref.keys()
    for k in ref:
        assert _fields(mine[k]) == _fields(ref[k]), k
    assert [f.name for f in fds.file][-1] == proto.DESCRIPTOR.file.name


def test_the_file_declares_the_views_as_foxglove_protobuf():
    schemas = {n: (enc, d) for n, enc, d in _default_schemas()}
    assert schemas["foxglove.PosesInFrame"] == ("protobuf", foxglove_descriptors.POSES_IN_FRAME)
    assert schemas["foxglove.SceneUpdate"] == ("protobuf", foxglove_descriptors.SCENE_UPDATE)


def _no_unknown_fields(msg, where: str) -> None:
    assert len(unknown_fields.UnknownFieldSet(msg)) == 0, where
    for f, v in msg.ListFields():
        if f.message_type is None:
            continue
        for i, m in enumerate(v if f.is_repeated else [v]):
            _no_unknown_fields(m, f"{where}.{f.name}[{i}]")


def _read(path) -> list:
    out = []
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(
                topics=[TOPIC_EE_PATH, TOPIC_SCENE]):
            assert schema.encoding == channel.message_encoding == "protobuf"
            m = (PosesInFrame if channel.topic == TOPIC_EE_PATH else SceneUpdate).FromString(
                msg.data)
            _no_unknown_fields(m, channel.topic)
            assert m.timestamp.ToNanoseconds() == msg.log_time if channel.topic == \
                TOPIC_EE_PATH else m.deletions[0].timestamp.ToNanoseconds() == msg.log_time
            out.append((channel.topic, m))
    return out


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def test_emitted_messages_decode_with_foxglove_classes_into_the_given_geometry(tmp_path):
    t = torch.linspace(0, 1, 8, dtype=F64)
    q = torch.stack([t, t**2, -t], -1)
    std = 0.01 + 0.1 * q.abs()
    obs, radii = torch.tensor([[0.1, 0.2, 0.3]], dtype=F64), torch.tensor([0.05], dtype=F64)
    with Recorder(path := tmp_path / "r.mcap", frame_id="base") as rec:
        rec.write_trajectory(t, q, q, obstacles=obs, obstacle_radii=radii, ee_path=q,
                             tube=(q, std))
        rec.write_trajectory(t, q, q, ee_path=q[:, :2])  # planar: z = 0, no obstacles
    centres = torch.tensor([[0.1, 0.2], [0.3, 0.1]], dtype=F64)
    cyl_radii = torch.tensor([0.05, 0.03], dtype=F64)
    with Recorder(path2 := tmp_path / "c.mcap", obstacle_shape="cylinder",
                  obstacle_height=-0.3, obstacle_extent=(-0.05, 0.2)) as rec:
        rec.write_trajectory(t, q, q, obstacles=centres, obstacle_radii=cyl_radii, ee_path=q)
    (_, ee0), (_, sc0), (_, ee1), (_, sc1) = _read(path)
    (_, ee2), (_, sc2) = _read(path2)
    for ee, want, frame in ((ee0, q, "base"), (ee1, torch.cat([q[:, :2], 0 * q[:, :1]], 1),
                                               "base"), (ee2, q, "world")):
        assert ee.frame_id == frame
        assert [_xyz(p.position) for p in ee.poses] == want.tolist()  # exact doubles
        assert all([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
                   == [0, 0, 0, 1] for p in ee.poses)
    for i, sc in enumerate((sc0, sc1)):  # each scene clears the one before
        assert [d.type for d in sc.deletions] == [SceneEntityDeletion.ALL]
        for e in sc.entities:
            assert e.frame_id == "base" and not e.frame_locked
            assert e.lifetime.ToNanoseconds() == 0
            assert [(kv.key, kv.value) for kv in e.metadata] == [("trajectory", str(i))]
            assert e.timestamp == sc.deletions[0].timestamp
    obstacles, tube = sc0.entities
    assert (obstacles.id, tube.id) == ("obstacles", "tube")
    (sphere,) = obstacles.spheres
    assert _xyz(sphere.pose.position) == obs[0].tolist()
    assert _xyz(sphere.size) == [0.1] * 3 and not obstacles.cylinders
    assert [_xyz(s.pose.position) for s in tube.spheres] == q.tolist()  # <= 40 steps: all
    assert [_xyz(s.size) for s in tube.spheres] == (4 * std).tolist()
    (line,) = tube.lines
    assert [_xyz(p) for p in line.points] == q.tolist() and line.thickness > 0
    assert all(0 <= c <= 1 for s in tube.spheres for c in (s.color.r, s.color.a))
    assert [e.id for e in sc1.entities] == []  # nothing to draw
    (cyl,) = sc2.entities  # centred between bottom and top above the plane's height
    assert [(_xyz(c.pose.position), _xyz(c.size), c.bottom_scale, c.top_scale)
            for c in cyl.cylinders] == [
        ([x, y, -0.3 + (-0.05 + 0.2) / 2], [2 * r, 2 * r, 0.2 - -0.05], 1, 1)
        for (x, y), r in zip(centres.tolist(), cyl_radii.tolist(), strict=True)]
    assert [e.id for e in sc2.entities] == ["obstacles"] and not cyl.spheres


def test_thinned_tube_keeps_forty_ellipsoids_and_the_last(tmp_path):
    t = torch.linspace(0, 1, 163, dtype=F64)
    q = torch.stack([t, t**2, -t], -1)
    with Recorder(path := tmp_path / "r.mcap") as rec:
        rec.write_trajectory(t, q, q, tube=(q, 0.01 + 0 * q))
    ((_, scene),) = _read(path)
    (tube,) = scene.entities
    keep = [*range(0, 163, 5), 162]  # every ceil(163 / 40) = 5th step, and the last
    assert [_xyz(s.pose.position) for s in tube.spheres] == q[keep].tolist()
    assert len(tube.lines[0].points) == 163

"""The Foxglove JSON schemas of ``io/schemas.py`` against the official definitions, as
shipped by Foxglove's ``foxglove-schemas-protobuf`` package: field by field (names,
types, enums, nesting, repetition), and every field of the messages the recorder emits.

Foxglove's JSON encoding writes ``google.protobuf.Timestamp``/``Duration`` as
``{"sec", "nsec"}`` (its ``time``/``duration``), the rest as the protobuf fields.
"""

from __future__ import annotations

import json

import pytest
import torch

from torchpromp.io import Recorder
from torchpromp.io.schemas import TOPIC_EE_PATH, TOPIC_SCENE, _default_schemas

pytest.importorskip("foxglove_schemas_protobuf")
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor import FieldDescriptor as FD
from mcap.reader import make_reader

_NUMBER = {FD.TYPE_DOUBLE, FD.TYPE_FLOAT}
_INTEGER = {FD.TYPE_INT32, FD.TYPE_INT64, FD.TYPE_UINT32, FD.TYPE_UINT64, FD.TYPE_FIXED32,
            FD.TYPE_FIXED64, FD.TYPE_SFIXED32, FD.TYPE_SFIXED64, FD.TYPE_SINT32,
            FD.TYPE_SINT64}
_TIME = {"google.protobuf.Timestamp": "time", "google.protobuf.Duration": "duration"}


def _schema(name: str) -> dict:
    (data,) = [d for n, enc, d in _default_schemas() if n == name and enc == "jsonschema"]
    return json.loads(data)


def _check_field(js: dict, f, where: str, declared_only: list[str]) -> None:
    """One JSON-schema property against one protobuf field (recursively)."""
    if f.is_repeated:
        assert js.get("type") == "array", f"{where}: repeated in Foxglove's schema"
        items = js["items"]
        if f.type == FD.TYPE_MESSAGE and "properties" not in items:
            assert items == {"type": "object"}, where
            declared_only.append(where)  # declared as an array of objects, never filled
            return
        js = items
    if f.type == FD.TYPE_MESSAGE:
        _check_message(js, f.message_type, where, declared_only)
    elif f.type == FD.TYPE_ENUM:
        # titles are informational: Foxglove's JSON schemas name the enums
        # foxglove.LineType / SceneEntityDeletionType, protobuf nests them as .Type
        assert js["title"].endswith("Type"), where
        assert [(o["title"], o["const"]) for o in js["oneOf"]] == [
            (v.name, v.number) for v in f.enum_type.values], where
    elif f.type in _NUMBER:
        assert js == {"type": "number"}, where
    elif f.type in _INTEGER:
        assert js["type"] == "integer", where
        if f.type in (FD.TYPE_UINT32, FD.TYPE_UINT64, FD.TYPE_FIXED32, FD.TYPE_FIXED64):
            assert js.get("minimum") == 0, f"{where}: unsigned"
    elif f.type == FD.TYPE_STRING:
        assert js == {"type": "string"}, where
    elif f.type == FD.TYPE_BOOL:
        assert js == {"type": "boolean"}, where
    else:  # pragma: no cover - bytes are in no field these schemas spell out
        raise AssertionError(f"{where}: unexpected protobuf type {f.type}")


def _check_message(js: dict, desc, where: str, declared_only: list[str]) -> None:
    assert js["type"] == "object", where
    if desc.full_name in _TIME:  # Foxglove's JSON time/duration: {sec, nsec}
        assert js["title"] == _TIME[desc.full_name], where
        assert sorted(js["properties"]) == ["nsec", "sec"], where
        assert all(p["type"] == "integer" for p in js["properties"].values()), where
        assert js["properties"]["nsec"] == {"type": "integer", "minimum": 0,
                                            "maximum": 999_999_999}, where
        return
    assert js.get("title") == desc.full_name, where
    fields = {f.name: f for f in desc.fields}
    # the same fields, all required (the recorder writes them all); the stored schema
    # has sorted keys, so order is not compared
    assert sorted(js["properties"]) == sorted(fields), where
    assert sorted(js["required"]) == sorted(fields), where
    for name, f in fields.items():
        _check_field(js["properties"][name], f, f"{where}.{name}", declared_only)


@pytest.mark.parametrize("name,proto", [("foxglove.PosesInFrame", PosesInFrame),
                                        ("foxglove.SceneUpdate", SceneUpdate)])
def test_json_schema_matches_foxglove_field_by_field(name, proto):
    declared_only: list[str] = []
    _check_message(_schema(name), proto.DESCRIPTOR, name, declared_only)
    if name == "foxglove.SceneUpdate":  # the primitive kinds the recorder never writes
        assert sorted(p.rsplit(".", 1)[1] for p in declared_only) == [
            "arrows", "cubes", "models", "texts", "triangles"]


def _check_value(value, f, where: str) -> None:
    if f.is_repeated:
        assert isinstance(value, list), where
        for i, v in enumerate(value):
            _check_scalar_or_message(v, f, f"{where}[{i}]")
    else:
        _check_scalar_or_message(value, f, where)


def _check_scalar_or_message(v, f, where: str) -> None:
    if f.type == FD.TYPE_MESSAGE:
        _check_object(v, f.message_type, where)
    elif f.type == FD.TYPE_ENUM:
        assert v in [e.number for e in f.enum_type.values], where
    elif f.type in _NUMBER:
        assert isinstance(v, int | float) and not isinstance(v, bool), where
    elif f.type in _INTEGER:
        assert isinstance(v, int) and not isinstance(v, bool), where
    elif f.type == FD.TYPE_STRING:
        assert isinstance(v, str), where
    elif f.type == FD.TYPE_BOOL:
        assert isinstance(v, bool), where


def _check_object(obj: dict, desc, where: str) -> None:
    """An emitted JSON object: every key a field of the Foxglove message, of its type."""
    assert isinstance(obj, dict), where
    if desc.full_name in _TIME:
        assert set(obj) == {"sec", "nsec"} and 0 <= obj["nsec"] < 10**9, where
        return
    fields = {f.name: f for f in desc.fields}
    assert set(obj) == set(fields), f"{where}: {set(obj) ^ set(fields)}"
    for k, v in obj.items():
        _check_value(v, fields[k], f"{where}.{k}")


def test_emitted_messages_use_only_foxglove_fields_with_their_types(tmp_path):
    path = tmp_path / "r.mcap"
    t = torch.linspace(0, 1, 8, dtype=torch.float64)
    q = torch.stack([t, t**2, -t], -1)
    with Recorder(path) as rec:
        rec.write_trajectory(t, q, q, obstacles=torch.tensor([[0.1, 0.2, 0.3]]),
                             obstacle_radii=torch.tensor([0.05]), ee_path=q,
                             tube=(q, 0.01 + 0 * q))
        rec.write_trajectory(t, q, q, ee_path=q[:, :2])  # planar: z = 0, no obstacles
    with Recorder(path2 := tmp_path / "c.mcap", obstacle_shape="cylinder",
                  obstacle_height=-0.3, obstacle_extent=(-0.05, 0.2)) as rec:
        rec.write_trajectory(t, q, q, obstacles=torch.tensor([[0.1, 0.2], [0.3, 0.1]]),
                             obstacle_radii=torch.tensor([0.05, 0.03]), ee_path=q)
    seen = {TOPIC_EE_PATH: 0, TOPIC_SCENE: 0}
    kinds = set()
    for p in (path, path2):
        with open(p, "rb") as f:
            for _, channel, msg in make_reader(f).iter_messages(topics=list(seen)):
                desc = (PosesInFrame if channel.topic == TOPIC_EE_PATH
                        else SceneUpdate).DESCRIPTOR
                obj = json.loads(msg.data)
                _check_object(obj, desc, channel.topic)
                seen[channel.topic] += 1
                if channel.topic == TOPIC_SCENE:
                    kinds |= {k for e in obj["entities"]
                              for k in ("spheres", "cylinders", "lines") if e[k]}
    assert kinds == {"spheres", "cylinders", "lines"}
    assert seen == {TOPIC_EE_PATH: 3, TOPIC_SCENE: 3}

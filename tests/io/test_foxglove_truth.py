"""What Foxglove shows is the recipe's scene and the arm's motion, read back from the
MCAP independently of the writer: the ``/scene`` cylinders stand where the recipe says
(centre, radius, bottom and top in the arm's base frame) and composing the ``/tf`` chain
(decoded with mcap-ros2-support against the ROS 2 definitions) reproduces the recorded
flange path. The CDR encoder is held against a reference message of ``@foxglove/cdr``'s
tests, and the quaternions against the rotation they come from."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

import torchpromp as tp
from torchpromp.io import Recorder, read_recording
from torchpromp.io.cdr import (
    TF_MESSAGE_MSGDEF,
    ChainTransforms,
    TFMessageEncoder,
    quaternion_xyzw,
    relative_transforms,
)
from torchpromp.io.schemas import TOPIC_SCENE, TOPIC_TF

F64 = torch.float64


# ------------------------------------------------------------------ the encoder
def test_tf_message_bytes_equal_the_foxglove_cdr_reference():
    # @foxglove/cdr's reference TFMessage: one transform base_link -> radar, stamp
    # 1490149580 s 117017840 ns, translation (3.835, 0, 0), identity rotation
    ref = bytes.fromhex(
        "00010000" "01000000" "cce0d158" "f08cf906" "0a000000" "626173655f6c696e6b00" "0000"
        "06000000" "726164617200" "0000" "ae47e17a14ae0e40" + "00" * 8 * 5 + "000000000000f03f")
    poses = np.broadcast_to(np.eye(4), (1, 2, 4, 4)).copy()
    poses[0, 1, 0, 3] = 3.835
    enc = TFMessageEncoder(["base_link", "radar"])
    got = enc.encode(np.array([1490149580 * 10**9 + 117017840]), relative_transforms(poses))
    assert got.tobytes() == ref


def test_tf_definition_is_the_ros2_one():
    # `ros2 interface show tf2_msgs/msg/TFMessage`, flattened: every field, in order
    fields = [ln for ln in TF_MESSAGE_MSGDEF.splitlines()
              if ln and not ln.startswith(("=", "MSG:"))]
    assert fields == [
        "geometry_msgs/TransformStamped[] transforms",
        "std_msgs/Header header", "string child_frame_id", "geometry_msgs/Transform transform",
        "builtin_interfaces/Time stamp", "string frame_id",
        "int32 sec", "uint32 nanosec",
        "Vector3 translation", "Quaternion rotation",
        "float64 x", "float64 y", "float64 z",
        "float64 x 0", "float64 y 0", "float64 z 0", "float64 w 1"]


def _rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of unit quaternions ``(..., 4)`` xyzw (the textbook formula)."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([(1,), (7,), (3, 5)]))
def test_quaternions_give_back_their_rotations(seed, shape):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(*shape, 4))
    q[..., 0] *= rng.choice([1.0, 1e-9], size=shape)  # near-degenerate cases too
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    got = quaternion_xyzw(_rotation(q))
    assert got.shape == (*shape, 4)
    np.testing.assert_allclose(np.abs((got * q).sum(-1)), 1.0, atol=1e-12)  # same up to sign
    np.testing.assert_allclose(_rotation(got), _rotation(q), atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([None, (0.1, -0.2, 0.346)]))
def test_chain_transforms_equal_the_forward_kinematics(seed, base):
    # the /tf transforms (joint offset times the motion about the joint axis) against each
    # frame in its parent's from pytorch-kinematics' FK of the whole chain
    kin = tp.robots.wam7(base_offset=base)
    g = torch.Generator().manual_seed(seed)
    q = kin.lower + (kin.upper - kin.lower) * torch.rand(50, 7, generator=g, dtype=F64)
    got = ChainTransforms(kin).relative(q.numpy())
    ref = relative_transforms(kin.frame_poses(q).numpy())
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


_SLIDER = """<robot name="slider">
  <link name="base"/><link name="carriage"/><link name="arm"/><link name="tip"/>
  <joint name="slide" type="prismatic"><parent link="base"/><child link="carriage"/>
    <origin xyz="0.1 0.2 0.3" rpy="0.3 -0.2 0.1"/><axis xyz="0.6 0 0.8"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="turn" type="revolute"><parent link="carriage"/><child link="arm"/>
    <origin xyz="0 0.5 0" rpy="1.2 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="fixed" type="fixed"><parent link="arm"/><child link="tip"/>
    <origin xyz="0.2 0 0.1" rpy="0 0.4 0"/></joint>
</robot>"""


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_chain_transforms_of_a_prismatic_chain_equal_the_forward_kinematics(seed):
    from torchpromp.robots.kinematics import Kinematics
    from torchpromp.robots.wam import load_serial_chain

    kin = Kinematics(load_serial_chain(_SLIDER, "tip"))
    g = torch.Generator().manual_seed(seed)
    q = 2 * torch.rand(30, 2, generator=g, dtype=F64) - 1
    got = ChainTransforms(kin).relative(q.numpy())
    ref = relative_transforms(kin.frame_poses(q).numpy())
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


# ----------------------------------------------------------- a run read back
def _compose(tf_msg) -> dict[str, np.ndarray]:
    """Root-frame poses of every child frame of a decoded TFMessage, by walking
    ``frame_id -> child_frame_id`` from the root (4x4 matrices)."""
    by_child = {t.child_frame_id: t for t in tf_msg.transforms}
    poses: dict[str, np.ndarray] = {}

    def pose(frame: str) -> np.ndarray:
        if frame not in by_child:
            return np.eye(4)  # the root
        if frame not in poses:
            t = by_child[frame]
            m = np.eye(4)
            r = t.transform.rotation
            m[:3, :3] = _rotation(np.array([r.x, r.y, r.z, r.w]))
            v = t.transform.translation
            m[:3, 3] = [v.x, v.y, v.z]
            poses[frame] = pose(t.header.frame_id) @ m
        return poses[frame]

    return {c: pose(c) for c in by_child}


@pytest.fixture(scope="module")
def wam_run(tmp_path_factory):
    from torchpromp.jobs.generate import generate
    from torchpromp.jobs.recipe import load_recipe

    recipe = load_recipe("datasets/wam_reach.toml").with_overrides(n_trajectories=4,
                                                                   shard_size=2)
    out = tmp_path_factory.mktemp("wam")
    generate(recipe, out, progress=False, plots=False)
    return recipe, out / "trajectories.mcap"


def test_cylinders_stand_where_the_recipe_says(wam_run):
    recipe, path = wam_run
    o, h = recipe.obstacles, recipe.task_space.height
    rec = read_recording(path)
    scenes = {}
    pytest.importorskip("foxglove_schemas_protobuf")
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from google.protobuf.json_format import MessageToDict

    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=[TOPIC_SCENE]):
            obj = MessageToDict(SceneUpdate.FromString(msg.data),
                                preserving_proto_field_name=True,
                                always_print_fields_with_no_presence=True)
            (ent,) = [e for e in obj["entities"] if e["id"] == "obstacles"]
            scenes[int(ent["metadata"][0]["value"])] = ent
    assert sorted(scenes) == list(range(len(rec)))
    for r in rec.trajectories:
        ent = scenes[r.index]
        assert ent["frame_id"] == "wam_base" and not ent["spheres"]
        assert len(ent["cylinders"]) == o.count
        for cyl, c, rad in zip(ent["cylinders"], r.obstacles.tolist(),
                               r.obstacle_radii.tolist(), strict=True):
            p, size = cyl["pose"]["position"], cyl["size"]
            assert cyl["pose"]["orientation"] == {"x": 0, "y": 0, "z": 0, "w": 1}  # vertical
            bottom, top = p["z"] - size["z"] / 2, p["z"] + size["z"] / 2
            assert (p["x"], p["y"]) == pytest.approx(tuple(c), abs=1e-9)
            assert bottom == pytest.approx(h + o.bottom, abs=1e-9)
            assert top == pytest.approx(h + o.top, abs=1e-9)
            assert size["x"] == size["y"] == pytest.approx(2 * rad, abs=1e-9)
            assert cyl["bottom_scale"] == cyl["top_scale"] == 1


def test_the_tf_chain_reproduces_the_recorded_flange_path(wam_run):
    _, path = wam_run
    rec = read_recording(path)
    start = {r.start_ns: r for r in rec.trajectories}
    frames: dict[int, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, msg, tf_msg in reader.iter_decoded_messages(topics=[TOPIC_TF]):
            assert channel.message_encoding == "cdr"
            frames.setdefault(msg.log_time, []).append(tf_msg)
    assert len(frames) == sum(r.t.numel() for r in rec.trajectories)
    worst = 0.0
    for r in rec.trajectories:
        for k in range(r.t.numel()):
            stamp = r.start_ns + round(float(r.t[k] - r.t[0]) * 1e9)
            (msg,) = frames[stamp]
            assert all(t.header.stamp.sec * 10**9 + t.header.stamp.nanosec == stamp
                       for t in msg.transforms)
            flange = _compose(msg)["wam_flange"][:3, 3]
            worst = max(worst, float(np.abs(flange - r.ee_path[k].numpy()).max()))
    assert worst < 1e-6
    assert start  # every trajectory was checked


def test_tf_joints_follow_q_about_the_urdf_axes(tmp_path):
    # a joint's transform is its URDF origin times a rotation by q about z: the angle
    # between consecutive frames, read back, is q (mod 2 pi) for the joints with a
    # zero-rotation origin (j1 here), independent of FK
    kin = tp.robots.wam7()
    t = torch.linspace(0, 1, 6, dtype=F64)
    q = torch.zeros(6, 7, dtype=F64)
    q[:, 0] = torch.linspace(-1.0, 2.0, 6, dtype=F64)
    with Recorder(tmp_path / "a.mcap", kinematics=kin) as rec:
        rec.write_trajectory(t, q, q)
    with open(tmp_path / "a.mcap", "rb") as f:
        msgs = [m for *_, m in make_reader(f, decoder_factories=[DecoderFactory()])
                .iter_decoded_messages(topics=[TOPIC_TF])]
    for k, msg in enumerate(msgs):
        (j1,) = [t for t in msg.transforms if t.child_frame_id == "wam_link1"]
        assert j1.header.frame_id == "wam_shoulder"
        r = j1.transform.rotation
        assert (r.x, r.y) == pytest.approx((0, 0), abs=1e-15)
        assert 2 * math.atan2(r.z, r.w) == pytest.approx(float(q[k, 0]), abs=1e-12)


def test_the_shipped_layout_names_what_a_run_records(wam_run):
    """datasets/foxglove_layout.json: a valid layout tree whose panels exist, whose
    topics and message paths are in the default run's MCAP, in the run's frame."""
    from pathlib import Path

    layout = json.loads((Path(__file__).resolve().parents[2] / "datasets" /
                         "foxglove_layout.json").read_text())
    panels = layout["configById"]

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
    _, path = wam_run
    rec = read_recording(path)
    (three_d,) = [v for k, v in panels.items() if k.startswith("3D!")]
    (urdf,) = [v for v in three_d["layers"].values() if v["layerId"] == "foxglove.Urdf"]
    named = {urdf["topic"], *three_d["topics"]}
    (plot,) = [v for k, v in panels.items() if k.startswith("Plot!")]
    named |= {p["value"].split(".")[0] for p in plot["paths"]}
    (raw,) = [v for k, v in panels.items() if k.startswith("RawMessages!")]
    named.add(raw["topicPath"].split(".")[0])
    assert named <= set(rec.topics) and TOPIC_TF in rec.topics
    assert three_d["followTf"] == "wam_base"
    assert [p["value"] for p in plot["paths"]] == [f"/joint_states.position[{j}]"
                                                   for j in range(7)]
    assert raw["topicPath"] == "/torchpromp/trajectory.info"

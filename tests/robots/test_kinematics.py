"""The compiled forward pass of torchpromp.robots.kinematics against pytorch-kinematics.

Oracles: pytorch-kinematics' own forward kinematics (``forward_kinematics_tensor``,
the chain's parser and reference) on the same chain, autograd through that
reference, and central finite differences. Two chains: the WAM on a rotated base,
and a made-up arm with what the WAM lacks (joint axes off ``z``, a reversed axis,
prismatic joints, fixed frames between joints and before the first).
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchpromp.robots import load_serial_chain, wam7, wam7_link_points
from torchpromp.robots.kinematics import Kinematics, LinkPoints

F64 = torch.float64

# a mount turned about a skew axis, then: revolute about a skew axis, prismatic along
# another, a fixed elbow, revolute about -z, prismatic along y, revolute about x, a tool
_ARM = """<robot name="odd">
  <link name="world"/><link name="mount"/><link name="a"/><link name="b"/>
  <link name="elbow"/><link name="c"/><link name="d"/><link name="e"/><link name="tool"/>
  <joint name="mount" type="fixed"><parent link="world"/><child link="mount"/>
    <origin xyz="0.3 -0.1 0.2" rpy="0.4 -0.7 1.1"/></joint>
  <joint name="j1" type="revolute"><parent link="mount"/><child link="a"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="1 2 -2"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="prismatic"><parent link="a"/><child link="b"/>
    <origin xyz="0.2 0.1 0" rpy="0.3 0 -0.2"/><axis xyz="0.6 0 0.8"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="elbow" type="fixed"><parent link="b"/><child link="elbow"/>
    <origin xyz="0 0.3 0.05" rpy="-0.5 0.2 0.9"/></joint>
  <joint name="j3" type="revolute"><parent link="elbow"/><child link="c"/>
    <origin xyz="0.1 0 0.2" rpy="0 1.0 0"/><axis xyz="0 0 -1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j4" type="prismatic"><parent link="c"/><child link="d"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="j5" type="revolute"><parent link="d"/><child link="e"/>
    <origin xyz="0.05 0.05 0.1" rpy="0.2 0.3 0.4"/><axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="tool" type="fixed"><parent link="e"/><child link="tool"/>
    <origin xyz="0 0 0.12" rpy="0.1 0 0"/></joint>
</robot>"""


def _wam() -> Kinematics:
    turn = torch.eye(4, dtype=F64)
    c, s = math.cos(0.7), math.sin(0.7)
    turn[:3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=F64)
    turn[:3, 3] = torch.tensor([0.1, -0.2, 0.346], dtype=F64)
    return wam7(base_offset=turn)


CHAINS = {"wam": _wam, "odd": lambda: Kinematics(load_serial_chain(_ARM, "tool"))}


def _points(kin: Kinematics) -> LinkPoints:
    """Points on every frame, the root and the fixed ones included."""
    g = torch.Generator().manual_seed(3)
    names = tuple(kin.frame_names) + tuple(kin.frame_names[::-1])
    return LinkPoints(names, 0.3 * torch.randn(len(names), 3, generator=g, dtype=F64))


@pytest.fixture(scope="module", params=sorted(CHAINS))
def kin(request) -> Kinematics:
    return CHAINS[request.param]()


def _q(kin: Kinematics, shape: tuple[int, ...], seed: int, dtype=F64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = kin.lower, kin.upper
    return (lo + (hi - lo) * torch.rand(*shape, kin.n_joints, generator=g, dtype=F64)).to(dtype)


def _pk_frames(kin: Kinematics, q: torch.Tensor) -> torch.Tensor:
    """pytorch-kinematics' poses of every frame, ``(*batch, F, 4, 4)``."""
    flat = q.reshape(-1, kin.n_joints)
    tf = kin.chain.forward_kinematics_tensor(flat, analytical_grad=False)  # (F, N, 4, 4)
    return tf.movedim(0, 1).reshape(*q.shape[:-1], len(kin.frame_names), 4, 4)


def _pk_points(kin: Kinematics, q: torch.Tensor, pts: LinkPoints) -> torch.Tensor:
    tf = _pk_frames(kin, q)[..., [kin.frame_names.index(n) for n in pts.links], :, :]
    return (tf[..., :3, :3] @ pts.offsets.to(q)[..., None])[..., 0] + tf[..., :3, 3]


# ------------------------------------------------------ against pytorch-kinematics
@settings(max_examples=15, deadline=None)
@given(shape=st.lists(st.integers(0, 3), max_size=3).map(tuple),
       seed=st.integers(0, 2**31 - 1))
def test_poses_points_and_jacobians_match_pytorch_kinematics_on_any_batch_shape(shape, seed):
    for make in CHAINS.values():
        kin = make()
        q, pts = _q(kin, shape, seed), _points(kin)
        torch.testing.assert_close(kin.frame_poses(q), _pk_frames(kin, q), atol=1e-14, rtol=0)
        x, jac = kin.point_jacobians(q, pts)
        assert x.shape == (*shape, len(pts), 3) and jac.shape == (*shape, len(pts), 3,
                                                                  kin.n_joints)
        torch.testing.assert_close(x, _pk_points(kin, q, pts), atol=1e-14, rtol=0)
        torch.testing.assert_close(kin.points(q, pts), x, atol=0, rtol=0)
        torch.testing.assert_close(kin.flange_position(q), kin.flange_pose(q)[..., :3, 3],
                                   atol=1e-15, rtol=0)
        if q.numel():  # pytorch-kinematics' geometric Jacobian of the end frame
            ref = kin.chain.jacobian(q.reshape(-1, kin.n_joints))
            torch.testing.assert_close(kin.jacobian(q).reshape(ref.shape), ref, atol=1e-14,
                                       rtol=0)


def test_point_jacobians_are_the_derivatives_of_the_reference_positions(kin):
    pts = _points(kin)
    for q in _q(kin, (3,), seed=5):
        _, jac = kin.point_jacobians(q, pts)
        auto = torch.autograd.functional.jacobian(lambda qq: _pk_points(kin, qq, pts), q)
        torch.testing.assert_close(jac, auto, atol=1e-14, rtol=0)
        cols = []
        for j in range(kin.n_joints):
            e = torch.zeros_like(q)
            e[j] = 1e-6
            cols.append((_pk_points(kin, q + e, pts) - _pk_points(kin, q - e, pts)) / 2e-6)
        torch.testing.assert_close(jac, torch.stack(cols, -1), atol=1e-8, rtol=0)


def test_joints_that_do_not_move_a_point_give_exact_zeros(kin):
    pts = _points(kin)
    _, jac = kin.point_jacobians(_q(kin, (4,), seed=6), pts)
    for p, name in enumerate(pts.links):
        anc = {kin.chain.idx_to_frame[int(a)] for a in
               kin.chain.parents_indices[kin.frame_names.index(name)]}
        for j, joint in enumerate(kin.joint_names):
            frame = next(f.name for f in kin.chain._serial_frames if f.joint.name == joint)
            if frame not in anc:
                assert (jac[:, p, :, j] == 0).all(), (name, joint)


def test_jacobian_transpose_is_j_transpose_f_on_the_odd_chain():
    kin = CHAINS["odd"]()
    pts = _points(kin)
    q = _q(kin, (2, 3), seed=7)
    f = torch.randn(2, 3, len(pts), 3, dtype=F64, generator=torch.Generator().manual_seed(8))
    frames = kin.frames(q)
    _, jac = frames.point_jacobians(pts)
    torch.testing.assert_close(frames.jacobian_transpose(pts, f),
                               torch.einsum("btpcj,btpc->btj", jac, f), atol=1e-14, rtol=0)


# --------------------------------------------------------------------- autograd
def test_autograd_through_positions_and_jacobians_to_second_order(kin):
    pts = _points(kin)
    q = _q(kin, (2,), seed=9).requires_grad_(True)
    # the gradient of the positions is the Jacobian's transpose product
    w = torch.randn(2, len(pts), 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    (grad,) = torch.autograd.grad((kin.points(q, pts) * w).sum(), q)
    _, jac = kin.point_jacobians(q.detach(), pts)
    torch.testing.assert_close(grad, torch.einsum("bpcj,bpc->bj", jac, w), atol=1e-14,
                               rtol=0)
    # and the Jacobians themselves are differentiable (task-space conditioning needs it)
    assert torch.autograd.gradcheck(lambda qq: kin.point_jacobians(qq, pts)[1], (q,))
    assert torch.autograd.gradcheck(lambda qq: kin.frame_poses(qq), (q,))


# ------------------------------------------------------------- dtypes, devices
def test_float32_follows_the_input_and_agrees_with_float64(kin):
    pts = _points(kin)
    q = _q(kin, (50,), seed=10)
    x64, j64 = kin.point_jacobians(q, pts)
    x32, j32 = kin.point_jacobians(q.float(), pts)
    assert x32.dtype == j32.dtype == kin.frame_poses(q.float()).dtype == torch.float32
    torch.testing.assert_close(x32.double(), x64, atol=5e-6, rtol=0)
    torch.testing.assert_close(j32.double(), j64, atol=5e-6, rtol=0)


def test_a_float32_chain_works_in_float32_and_refuses_float64():
    k32 = Kinematics(load_serial_chain(_ARM, "tool", dtype=torch.float32))
    k64 = CHAINS["odd"]()
    q = _q(k64, (20,), seed=11)
    torch.testing.assert_close(k32.frame_poses(q.float()).double(), k64.frame_poses(q),
                               atol=5e-6, rtol=0)
    with pytest.raises(TypeError, match=r"build the chain in torch\.float64"):
        k32.points(q, _points(k32))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_inputs_give_cuda_outputs_equal_to_the_cpu_ones(kin):
    pts = _points(kin)
    q = _q(kin, (64,), seed=12)
    x, jac = kin.point_jacobians(q.cuda(), pts)
    assert x.device.type == jac.device.type == kin.frame_poses(q.cuda()).device.type == "cuda"
    x0, j0 = kin.point_jacobians(q, pts)
    torch.testing.assert_close(x.cpu(), x0, atol=1e-12, rtol=0)
    torch.testing.assert_close(jac.cpu(), j0, atol=1e-12, rtol=0)
    torch.testing.assert_close(kin.frame_poses(q.cuda()).cpu(), kin.frame_poses(q),
                               atol=1e-12, rtol=0)


# ------------------------------------------------------------------ the WAM
def test_wam_link_points_and_flange_agree_with_pytorch_kinematics_on_the_shipped_chain():
    kin = wam7()
    pts = wam7_link_points()
    q = _q(kin, (40, 25), seed=13)
    torch.testing.assert_close(kin.points(q, pts), _pk_points(kin, q, pts), atol=1e-15,
                               rtol=0)
    torch.testing.assert_close(kin.flange_pose(q), _pk_frames(kin, q)[..., -1, :, :],
                               atol=1e-15, rtol=0)


def test_loaded_axes_are_unit_vectors_in_float64():
    kin = CHAINS["odd"]()
    torch.testing.assert_close(kin.chain.axes.norm(dim=-1), torch.ones(5, dtype=F64),
                               atol=3e-16, rtol=0)
    torch.testing.assert_close(kin.chain.axes[1], torch.tensor([0.6, 0.0, 0.8], dtype=F64),
                               atol=1e-16, rtol=0)

"""The shipped WAM model (torchpromp.robots) and batched kinematics (torchpromp.kinematics).

Oracles: an independent numpy implementation of Barrett's standard DH product,
autograd and central finite differences.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchpromp.robots import (
    WAM7_D7_LIBBARRETT,
    WAM7_DH,
    WAM7_JOINT_LIMITS,
    WAM_PEDESTAL_HEIGHT,
    wam7,
    wam7_link_points,
    wam7_urdf,
)
from torchpromp.robots.kinematics import Kinematics, LinkPoints

# The table as printed in Barrett's manual: (a, alpha, d), theta offsets zero.
DH = np.array([
    [0.0, -np.pi / 2, 0.0],
    [0.0, np.pi / 2, 0.0],
    [0.045, -np.pi / 2, 0.55],
    [-0.045, np.pi / 2, 0.0],
    [0.0, -np.pi / 2, 0.3],
    [0.0, np.pi / 2, 0.0],
    [0.0, 0.0, 0.06],
])
LIMITS = np.array([[-2.6, 2.6], [-2.0, 2.0], [-2.8, 2.8], [-0.9, 3.1],
                   [-4.76, 1.24], [-1.6, 1.6], [-3.0, 3.0]])


def dh_frames(q: np.ndarray, dh: np.ndarray = DH) -> np.ndarray:
    """Independent oracle: DH frames 1..7 of ``q (N, 7)`` -> ``(N, 7, 4, 4)``,
    ``T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``."""
    n = q.shape[0]
    out = np.empty((n, 7, 4, 4))
    acc = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for i, (a, al, d) in enumerate(dh):
        ct, st_ = np.cos(q[:, i]), np.sin(q[:, i])
        ca, sa = np.cos(al), np.sin(al)
        A = np.zeros((n, 4, 4))
        A[:, 0] = np.stack([ct, -st_ * ca, st_ * sa, a * ct], -1)
        A[:, 1] = np.stack([st_, ct * ca, -ct * sa, a * st_], -1)
        A[:, 2] = [0.0, sa, ca, d]
        A[:, 3] = [0.0, 0.0, 0.0, 1.0]
        acc = acc @ A
        out[:, i] = acc
    return out


def random_q(n: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    g = np.random.default_rng(seed)
    q = g.uniform(LIMITS[:, 0], LIMITS[:, 1], size=(n, 7))
    return torch.tensor(q, dtype=dtype)


@pytest.fixture(scope="module")
def kin() -> Kinematics:
    return Kinematics(wam7())


# ---------------------------------------------------------------- the model
def test_fk_matches_independent_dh_product_on_1000_random_configurations(kin):
    q = random_q(1000)
    pose = kin.flange_pose(q).numpy()
    ref = dh_frames(q.numpy())[:, -1]
    assert np.abs(pose - ref).max() < 1e-12


def test_flange_at_q0_is_at_0_0_091_with_identity_rotation(kin):
    pose = kin.flange_pose(torch.zeros(7, dtype=torch.float64))
    np.testing.assert_allclose(pose[:3, 3].numpy(), [0.0, 0.0, 0.91], atol=1e-15)
    np.testing.assert_allclose(pose[:3, :3].numpy(), np.eye(3), atol=1e-15)


def test_parser_alone_is_not_float64_exact_which_is_why_offsets_are_rebuilt():
    # pytorch-kinematics 0.10 keeps float32 offsets after .to(float64)
    naive = pk.build_serial_chain_from_urdf(wam7_urdf(), "wam_flange").to(dtype=torch.float64)
    q = random_q(200, seed=1)
    ref = dh_frames(q.numpy())[:, -1]
    err_naive = np.abs(naive.forward_kinematics(q).get_matrix().numpy() - ref).max()
    err_tp = np.abs(Kinematics(wam7()).flange_pose(q).numpy() - ref).max()
    assert err_tp < 1e-13 < err_naive


def test_shipped_urdf_encodes_the_dh_table():
    # the URDF joint i+1 origin is the fixed part of DH row i: translate(a, 0, d), roll alpha
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    robot = URDF.from_xml_string(wam7_urdf())
    joints = {j.name: j for j in robot.joints}
    for i in range(6):
        o = joints[f"wam_j{i + 2}"].origin
        a, al, d = DH[i]
        np.testing.assert_allclose(o.xyz, [a, 0.0, d], atol=0)
        np.testing.assert_allclose(o.rpy, [al, 0.0, 0.0], atol=0)
    assert joints["wam_flange_joint"].origin.xyz == [0.0, 0.0, 0.06]
    np.testing.assert_allclose(np.array(WAM7_DH)[:, :3], DH[:, [0, 1, 2]], atol=0)


def test_joint_limits_are_barretts_table():
    chain = wam7()
    lo, hi = chain.get_joint_limits()
    np.testing.assert_array_equal(np.stack([lo, hi], -1), LIMITS)
    np.testing.assert_array_equal(np.array(WAM7_JOINT_LIMITS), LIMITS)
    kin = Kinematics(chain)
    assert kin.joint_names == [f"wam_j{i}" for i in range(1, 8)]
    np.testing.assert_array_equal(kin.lower.numpy(), LIMITS[:, 0])


def test_libbarrett_d7_and_base_offset_move_the_flange_as_documented():
    q = random_q(50, seed=2)
    base = kin_pose = Kinematics(wam7()).flange_pose(q)
    k = Kinematics(wam7(d7=WAM7_D7_LIBBARRETT))
    dh = DH.copy()
    dh[6, 2] = WAM7_D7_LIBBARRETT
    assert np.abs(k.flange_pose(q).numpy() - dh_frames(q.numpy(), dh)[:, -1]).max() < 1e-12
    # a pedestal translation shifts every pose
    kp = Kinematics(wam7(base_offset=(0.0, 0.0, WAM_PEDESTAL_HEIGHT)))
    shifted = kp.flange_pose(q)
    np.testing.assert_allclose((shifted[:, :3, 3] - base[:, :3, 3]).numpy(),
                               np.tile([0, 0, WAM_PEDESTAL_HEIGHT], (50, 1)), atol=1e-14)
    # a rotated mount composes on the left
    c, s = math.cos(0.3), math.sin(0.3)
    mount = torch.tensor([[c, -s, 0, 0.1], [s, c, 0, -0.2], [0, 0, 1, 0.5], [0, 0, 0, 1.0]],
                         dtype=torch.float64)
    km = Kinematics(wam7(base_offset=mount))
    torch.testing.assert_close(km.flange_pose(q), mount @ kin_pose, atol=1e-14, rtol=0)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7))
def test_every_dh_frame_is_a_link_frame_with_its_fixed_offset(u):
    # DH frame i = URDF link frame i composed with row i's fixed part; checked via
    # the elbow (DH 3 origin = wam_link4 origin) and wrist centre (DH 5 origin =
    # wam_link6 origin) that the link points rely on
    q = LIMITS[:, 0] + np.array(u) * (LIMITS[:, 1] - LIMITS[:, 0])
    kin = Kinematics(wam7())
    poses = kin.frame_poses(torch.tensor(q), ["wam_link4", "wam_link6", "wam_link7"])
    ref = dh_frames(q[None])[0]
    np.testing.assert_allclose(poses[0, :3, 3].numpy(), ref[2, :3, 3], atol=1e-14)
    np.testing.assert_allclose(poses[1, :3, 3].numpy(), ref[4, :3, 3], atol=1e-14)
    np.testing.assert_allclose(poses[2, :3, 3].numpy(), ref[5, :3, 3], atol=1e-14)
    rot = poses[..., :3, :3]
    torch.testing.assert_close(rot @ rot.mT, torch.eye(3, dtype=torch.float64).expand(3, 3, 3))


def test_wam_link_points_lie_on_the_skeleton_segments(kin):
    pts = wam7_link_points(n_upper_arm=4, n_forearm=3, n_hand=2)
    assert len(pts) == 4 + 3 + 2 + 1
    q = random_q(30, seed=3)
    x = kin.points(q, pts).numpy()  # (N, P, 3)
    ref = dh_frames(q.numpy())
    shoulder = np.zeros((30, 3))
    elbow, wrist, flange = ref[:, 2, :3, 3], ref[:, 4, :3, 3], ref[:, 6, :3, 3]
    np.testing.assert_allclose(x[:, 0], shoulder, atol=1e-14)
    np.testing.assert_allclose(x[:, 4], elbow, atol=1e-14)
    np.testing.assert_allclose(x[:, 7], wrist, atol=1e-14)
    np.testing.assert_allclose(x[:, -1], flange, atol=1e-14)
    # interior points on the straight segment between their end points
    s = 2 / 4
    np.testing.assert_allclose(x[:, 2], shoulder + s * (elbow - shoulder), atol=1e-14)
    np.testing.assert_allclose(x[:, 8], wrist + 0.5 * (flange - wrist), atol=1e-14)


def test_urdf_visuals_are_the_clearance_envelope_and_move_with_the_links(kin):
    """Foxglove draws the shipped URDF's visuals: a cylinder per skeleton segment, of
    that segment's radius in WAM7_LINK_RADII, from one DH joint to the next, and a
    sphere at each end; checked at random postures against the DH product (poses of
    the link frames from the chain, rpy from scipy's extrinsic x-y-z rotation)."""
    from pytorch_kinematics.urdf_parser_py.urdf import URDF
    from scipy.spatial.transform import Rotation

    from torchpromp.robots import WAM7_LINK_RADII

    robot = URDF.from_xml_string(wam7_urdf())
    q = random_q(20, seed=5)
    frames = dict(zip(kin.frame_names, kin.frame_poses(q).unbind(1), strict=True))
    ref = dh_frames(q.numpy())
    ends = [np.zeros((20, 3)), ref[:, 2, :3, 3], ref[:, 4, :3, 3], ref[:, 6, :3, 3]]
    for k, (link, r) in enumerate(zip(("wam_link3", "wam_link4", "wam_link7"),
                                      WAM7_LINK_RADII, strict=True)):
        visuals = robot.link_map[link].visuals
        cyl = [v for v in visuals if type(v.geometry).__name__ == "Cylinder"]
        spheres = [v for v in visuals if type(v.geometry).__name__ == "Sphere"]
        assert len(cyl) == 1 and all(v.geometry.radius == r for v in cyl + spheres), link
        local = np.eye(4)
        local[:3, :3] = Rotation.from_euler("xyz", cyl[0].origin.rpy).as_matrix()
        local[:3, 3] = cyl[0].origin.xyz
        pose = frames[link].numpy() @ local
        half = cyl[0].geometry.length / 2
        for sign, want in ((-1, ends[k]), (1, ends[k + 1])):
            np.testing.assert_allclose(pose[:, :3, 3] + sign * half * pose[:, :3, 2], want,
                                       atol=1e-12, err_msg=link)
        centres = [frames[link].numpy()[:, :3, :3] @ np.array(v.origin.xyz)
                   + frames[link].numpy()[:, :3, 3] for v in spheres]
        for c in centres:  # every sphere sits on one of the segment's ends
            assert any(np.allclose(c, e, atol=1e-12) for e in ends[k:k + 2]), link
    assert sum(len(link.visuals) for link in robot.links) == 3 + 2 + 2


def test_urdf_visuals_leave_pytorch_kinematics_fk_unchanged():
    """The chain parsed by pytorch-kinematics from the shipped URDF and from the same
    URDF without its visuals: the same frames, bit for bit."""
    import re

    from torchpromp.robots.wam import load_serial_chain

    bare = re.sub(r"<visual>.*?</visual>", "", wam7_urdf(), flags=re.S)
    assert "<visual>" not in bare and "<visual>" in wam7_urdf()
    q = random_q(50, seed=6)
    for end, n in (("wam_flange", 7), ("wam_link4", 4)):
        for build in (load_serial_chain, pk.build_serial_chain_from_urdf):  # ours, pk's own
            a = build(wam7_urdf(), end).to(dtype=torch.float64).forward_kinematics(
                q[:, :n], end_only=False)
            c = build(bare, end).to(dtype=torch.float64).forward_kinematics(
                q[:, :n], end_only=False)
            assert a.keys() == c.keys()
            for k in a:
                assert torch.equal(a[k].get_matrix(), c[k].get_matrix()), (build, k)
    # pytorch-kinematics reads the links' (first) visuals: the segments' cylinders
    b = pk.build_serial_chain_from_urdf(wam7_urdf(), "wam_flange")
    seen = {n: [(v.geom_type, v.geom_param[0]) for v in b.find_frame(n).link.visuals]
            for n in ("wam_link3", "wam_link4", "wam_link7")}
    assert seen == {"wam_link3": [("cylinder", 0.06)], "wam_link4": [("cylinder", 0.045)],
                    "wam_link7": [("cylinder", 0.045)]}


# ------------------------------------------------------------- Jacobians
def _fd(f, q: torch.Tensor, h: float = 1e-6) -> torch.Tensor:
    """Central differences of ``f: (7,) -> (*out)`` -> ``(*out, 7)``."""
    cols = []
    for j in range(q.shape[-1]):
        e = torch.zeros_like(q)
        e[j] = h
        cols.append((f(q + e) - f(q - e)) / (2 * h))
    return torch.stack(cols, -1)


def test_flange_jacobian_matches_autograd_and_finite_differences(kin):
    for q in random_q(5, seed=4):
        jac = kin.jacobian(q)
        auto = torch.autograd.functional.jacobian(kin.flange_position, q)
        torch.testing.assert_close(jac[:3], auto, atol=1e-13, rtol=0)
        torch.testing.assert_close(jac[:3], _fd(kin.flange_position, q), atol=1e-8, rtol=0)
        # angular rows: dR/dq_j R^T = [omega_j]_x
        rot = lambda qq: kin.flange_pose(qq)[:3, :3]  # noqa: E731
        drot = _fd(rot, q)  # (3, 3, 7)
        r = rot(q)
        w = torch.einsum("abj,cb->acj", drot, r)
        omega = torch.stack([w[2, 1], w[0, 2], w[1, 0]])
        torch.testing.assert_close(jac[3:], omega, atol=1e-8, rtol=0)
        # and pytorch-kinematics' own Jacobian
        torch.testing.assert_close(jac, kin.chain.jacobian(q)[0], atol=1e-14, rtol=0)
        jac2, pose = kin.jacobian(q, return_pose=True)
        torch.testing.assert_close(jac2, jac, atol=0, rtol=0)
        torch.testing.assert_close(pose, kin.flange_pose(q), atol=0, rtol=0)


def test_point_jacobians_match_autograd_and_finite_differences(kin):
    pts = wam7_link_points(3, 3, 1) + LinkPoints.at(("wam_link5", (0.02, -0.01, 0.05)))
    for q in random_q(4, seed=5):
        x, jac = kin.point_jacobians(q, pts)
        torch.testing.assert_close(x, kin.points(q, pts), atol=0, rtol=0)
        auto = torch.autograd.functional.jacobian(lambda qq: kin.points(qq, pts), q)
        torch.testing.assert_close(jac, auto, atol=1e-13, rtol=0)
        torch.testing.assert_close(jac, _fd(lambda qq: kin.points(qq, pts), q), atol=1e-8,
                                   rtol=0)
    # a point on link k does not move with the joints after it (exact zeros)
    assert pts.links[:3] == ("wam_link3",) * 3 and pts.links[3] == "wam_link4"
    assert (jac[:3, :, 3:] == 0).all()  # upper arm (wam_link3): joints 4..7 do nothing
    assert (jac[3, :, 4:] == 0).all()  # the elbow (wam_link4's origin): joints 5..7
    # and the elbow lies on joint 4's axis: that column vanishes up to round-off
    assert jac[3, :, 3].abs().max() < 1e-15


def test_jacobian_transpose_is_the_sum_of_jt_f_and_matches_autograd(kin):
    pts = wam7_link_points(3, 3, 1) + LinkPoints.at(("wam_link5", (0.02, -0.01, 0.05)))
    q = random_q(2 * 3, seed=8).reshape(2, 3, 7)
    forces = torch.randn(2, 3, len(pts), 3, dtype=torch.float64,
                         generator=torch.Generator().manual_seed(9))
    frames = kin.frames(q)
    tau = frames.jacobian_transpose(pts, forces)  # (2, 3, 7)
    _, jac = frames.point_jacobians(pts)  # (2, 3, P, 3, 7)
    torch.testing.assert_close(tau, torch.einsum("btpcj,btpc->btj", jac, forces),
                               atol=1e-14, rtol=0)
    qq = q.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad((kin.points(qq, pts) * forces).sum(), qq)
    torch.testing.assert_close(tau, auto, atol=1e-13, rtol=0)
    torch.testing.assert_close(frames.points(pts), kin.points(q, pts), atol=0, rtol=0)


def test_second_derivatives_through_fk_with_autograd_graph():
    kin = Kinematics(wam7(), analytical_grad=False)
    q = random_q(1, seed=6)[0].requires_grad_(True)
    pts = LinkPoints.origins("wam_flange")
    # d/dq of (J^T J) trace: needs the Jacobian itself to be differentiable
    hess = torch.autograd.functional.hessian(lambda qq: kin.points(qq, pts).square().sum(), q)
    fd = _fd(lambda qq: torch.autograd.grad(kin.points(qq.requires_grad_(True), pts)
                                            .square().sum(), qq)[0], q.detach(), h=1e-5)
    torch.testing.assert_close(hess, fd, atol=1e-7, rtol=0)
    assert torch.autograd.gradcheck(lambda qq: kin.point_jacobians(qq, pts)[1], (q,))


# ---------------------------------------------------------- shapes, dtypes
def test_batched_trajectories_match_the_flattened_evaluation(kin):
    q = random_q(2 * 5 * 3, seed=7)
    qb = q.reshape(2, 5, 3, 7)
    pts = wam7_link_points(2, 2, 1)
    x, jac = kin.point_jacobians(qb, pts)
    assert x.shape == (2, 5, 3, len(pts), 3) and jac.shape == (2, 5, 3, len(pts), 3, 7)
    assert kin.flange_pose(qb).shape == (2, 5, 3, 4, 4)
    assert kin.jacobian(qb).shape == (2, 5, 3, 6, 7)
    assert kin.frame_poses(qb).shape == (2, 5, 3, len(kin.frame_names), 4, 4)
    xf, jf = kin.point_jacobians(q, pts)
    torch.testing.assert_close(x.reshape(-1, len(pts), 3), xf, atol=0, rtol=0)
    torch.testing.assert_close(jac.reshape(-1, len(pts), 3, 7), jf, atol=0, rtol=0)


def test_float32_inputs_work_and_agree_with_float64():
    kin = Kinematics(wam7())  # float64 chain: a float32 copy is made on first use
    q = random_q(100, seed=8)
    x32, j32 = kin.point_jacobians(q.float(), wam7_link_points())
    x64, j64 = kin.point_jacobians(q, wam7_link_points())
    assert x32.dtype == torch.float32 and j32.dtype == torch.float32
    torch.testing.assert_close(x32.double(), x64, atol=2e-6, rtol=0)
    torch.testing.assert_close(j32.double(), j64, atol=2e-6, rtol=0)
    k32 = Kinematics(wam7(dtype=torch.float32))
    torch.testing.assert_close(k32.flange_pose(q.float()).double(), kin.flange_pose(q),
                               atol=2e-6, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    kin = Kinematics(wam7())
    q = random_q(64, seed=9)
    x, jac = kin.point_jacobians(q.cuda(), wam7_link_points())
    assert x.device.type == "cuda"
    x0, j0 = kin.point_jacobians(q, wam7_link_points())
    torch.testing.assert_close(x.cpu(), x0, atol=1e-12, rtol=0)
    torch.testing.assert_close(jac.cpu(), j0, atol=1e-12, rtol=0)


# -------------------------------------------------------------- bad input
def test_wrong_joint_count_is_a_clear_error(kin):
    with pytest.raises(ValueError, match=r"q must have shape \(\*batch, 7\)"):
        kin.flange_pose(torch.zeros(3, 6, dtype=torch.float64))
    with pytest.raises(TypeError, match="q must be a torch tensor"):
        kin.flange_pose([0.0] * 7)
    with pytest.raises(TypeError, match="floating-point"):
        kin.flange_pose(torch.zeros(7, dtype=torch.long))


def test_configurations_outside_limits_raise_only_when_enforced():
    q = torch.zeros(4, 7, dtype=torch.float64)
    q[2, 3] = -1.0  # joint 4's lower limit is -0.9
    Kinematics(wam7()).flange_pose(q)  # not enforced: fine
    with pytest.raises(ValueError, match=r"wam_j4 = -1 not in \[-0.9, 3.1\]"):
        Kinematics(wam7(), enforce_limits=True).flange_pose(q)
    with pytest.raises(ValueError, match="outside the joint limits"):
        Kinematics(wam7()).points(q, wam7_link_points(), enforce_limits=True)
    q[2, 3] = -0.9  # on the limit is inside
    Kinematics(wam7(), enforce_limits=True).flange_pose(q)


def test_unknown_link_names_are_a_clear_error(kin):
    q = torch.zeros(7, dtype=torch.float64)
    with pytest.raises(ValueError, match="unknown link name"):
        kin.points(q, LinkPoints.origins("wam_link9"))
    with pytest.raises(ValueError, match="unknown link name"):
        kin.frame_poses(q, ["elbow"])
    with pytest.raises(ValueError, match="offsets must have shape"):
        LinkPoints(("wam_link3",), torch.zeros(2, 3))


def test_float64_inputs_on_a_float32_chain_are_refused():
    kin = Kinematics(wam7(dtype=torch.float32))
    with pytest.raises(TypeError, match=r"build the chain in torch\.float64"):
        kin.flange_pose(torch.zeros(7, dtype=torch.float64))


def test_bad_base_offset_and_d7_are_clear_errors():
    with pytest.raises(ValueError, match="base_offset must be"):
        wam7(base_offset=(0.0, 1.0))
    with pytest.raises(ValueError, match="orthonormal"):
        wam7(base_offset=torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0])))
    with pytest.raises(ValueError, match="d7"):
        wam7(d7=float("nan"))

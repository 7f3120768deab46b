"""The WAM's closed-form tool-down IK (robots/wam_ik.py) against pytorch-kinematics' FK."""

import itertools
import math

import pytest
import torch
from conftest import WAM_Q_HOME

from torchpromp.robots import WAM7_DH, WAM7_JOINT_LIMITS, LinkPoints, wam7, wam7_mirror_posture
from torchpromp.robots.wam_ik import (
    WamBranch,
    elbow_points,
    flange_heading,
    flange_rotation,
    ik_down_with_elbow,
    wam7_ik_down,
    wam7_swivel,
    within_limits,
)

F64 = torch.float64
Q_HOME = WAM_Q_HOME
DOWN = torch.tensor([0.0, 0.0, -1.0], dtype=F64)


@pytest.fixture(scope="module")
def kin():
    return wam7()


def _wrap(a):
    return torch.atan2(a.sin(), a.cos())


@pytest.mark.parametrize("branch", [WamBranch(*s) for s in itertools.product((1, -1), repeat=3)])
def test_closed_form_ik_matches_fk_at_random_poses_on_every_branch(kin, branch):
    g = torch.Generator().manual_seed(hash(branch) % 2**31)
    n = 10_000
    p = 1.2 * torch.rand(n, 3, dtype=F64, generator=g) - 0.6
    psi = math.pi * (2 * torch.rand(n, dtype=F64, generator=g) - 1)
    heading = math.pi * (2 * torch.rand(n, dtype=F64, generator=g) - 1)
    q, ok = wam7_ik_down(p, psi, heading, branch)
    assert 0.5 * n < int(ok.sum()) < n  # the box holds reachable and unreachable points
    assert bool(torch.isnan(q[~ok]).all())
    pose = kin.flange_pose(q[ok])
    assert (pose[:, :3, 3] - p[ok]).norm(dim=-1).max() < 1e-12
    assert (pose[:, :3, 2] - DOWN).norm(dim=-1).max() < 1e-12  # the tool points down
    assert _wrap(flange_heading(q[ok]) - heading[ok]).abs().max() < 1e-11
    back, found = wam7_swivel(q[ok])
    assert _wrap(back - psi[ok]).abs().max() < 1e-10
    assert found == branch
    # the product of DH rotations is pytorch-kinematics' orientation
    assert (flange_rotation(q[ok]) - pose[:, :3, :3]).abs().max() < 1e-12


def test_the_elbow_point_is_the_dh_frame_3_origin(kin):
    g = torch.Generator().manual_seed(0)
    lim = torch.tensor(WAM7_JOINT_LIMITS, dtype=F64)
    q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(500, 7, dtype=F64, generator=g)
    elbow, wrist = elbow_points(q)
    # the skeleton's ends as wam7_link_points puts them: (a3, 0, d3) on wam_link3 and
    # the wrist centre (a4, -d5, 0) on wam_link4
    pts = LinkPoints.at(("wam_link3", (WAM7_DH[2][0], 0.0, WAM7_DH[2][2])),
                        ("wam_link4", (WAM7_DH[3][0], -WAM7_DH[4][2], 0.0)))
    fk = kin.points(q, pts)
    assert (elbow - fk[:, 0]).abs().max() < 1e-12
    assert (wrist - fk[:, 1]).abs().max() < 1e-12
    # the IK's own elbow point is the posture's
    p = kin.flange_position(q)
    q2, ok, e2 = ik_down_with_elbow(p, torch.zeros(500, dtype=F64))
    assert (e2[ok] - elbow_points(q2[ok])[0]).abs().max() < 1e-12


def test_the_swivel_turns_the_elbow_about_the_shoulder_wrist_axis(kin):
    p = torch.tensor([0.5, -0.1, -0.3], dtype=F64)
    psi = torch.linspace(-3, 3, 13, dtype=F64)
    q, ok = wam7_ik_down(p.expand(13, 3), psi)
    assert bool(ok.all())
    elbow, wrist = elbow_points(q)
    axis = wrist[0] / wrist[0].norm()
    along = elbow @ axis
    radial = elbow - along[:, None] * axis
    assert (along - along[0]).abs().max() < 1e-12  # a circle about the axis
    assert (radial.norm(dim=-1) - radial[0].norm()).abs().max() < 1e-12
    # psi = 0: the elbow as high as it goes; psi = pi/2 for a forward reach: to its right
    assert int(elbow[:, 2].argmax()) == 6
    q_right, _ = wam7_ik_down(torch.tensor([0.6, 0.0, -0.3], dtype=F64), torch.tensor(math.pi / 2))
    assert float(elbow_points(q_right)[0][1]) < 0


def test_q_home_swivel_and_its_mirror(kin):
    psi, branch = wam7_swivel(Q_HOME)
    assert branch == WamBranch(1, 1, 1)
    assert abs(math.degrees(float(psi)) - 60) < 1  # the recipe's elbow 60 degrees right
    m_psi, _ = wam7_swivel(wam7_mirror_posture(Q_HOME))
    assert abs(float(m_psi + psi)) < 1e-9


def test_within_limits_flags_each_joint_and_nan():
    q = Q_HOME.repeat(9, 1)
    for j in range(7):
        q[j, j] = WAM7_JOINT_LIMITS[j][1] + 0.01
    q[7, 0] = math.nan
    assert within_limits(q).tolist() == [False] * 8 + [True]
    assert not bool(within_limits(Q_HOME, margin=1.0))

"""Differential IK of plane paths: flange in the plane, tool vertical, joints in limits,
and the arm pushed clear of a bottle in the null space."""

import pytest
import torch

from torchpromp.prior import min_jerk
from torchpromp.robots import Kinematics, wam7
from torchpromp.robots.ik import lift_plane
from torchpromp.robots.wam import wam7_arm_points

F64 = torch.float64
Q_HOME = torch.tensor([0.0, 1.3, 0.0, 2.0, 0.0, 0.6, 0.0], dtype=F64)


def _paths(n_t: int = 41) -> torch.Tensor:
    t = torch.linspace(0, 8, n_t, dtype=F64)
    goals = torch.tensor([[0.7, 0.05], [0.65, -0.1]], dtype=F64)
    return torch.stack([min_jerk(torch.tensor([0.35, 0.0], dtype=F64), g, t, 8.0)
                        for g in goals])  # (2, T, 2)


def test_lift_keeps_the_flange_in_the_plane_with_a_vertical_tool():
    kin = Kinematics(wam7())
    xy = _paths()
    res = lift_plane(kin, xy, -0.3, Q_HOME)
    assert res.q.shape == (2, 41, 7)
    pose = kin.flange_pose(res.q)  # independent check by forward kinematics
    torch.testing.assert_close(pose[..., :2, 3], xy, rtol=0, atol=1e-8)
    assert float((pose[..., 2, 3] + 0.3).abs().max()) < 1e-8
    assert float((pose[..., 2, 2] + 1).abs().max()) < 1e-8  # tool axis straight down
    assert bool(((res.q >= kin.lower) & (res.q <= kin.upper)).all())
    assert float(res.plane_error.max()) < 1e-8
    # one branch: neighbouring frames stay close (the path moves ~1 cm per frame)
    assert float(res.q.diff(dim=1).abs().max()) < 0.1


def test_null_space_push_raises_the_arms_margin():
    kin = Kinematics(wam7())
    xy = _paths()
    pts, radii = wam7_arm_points()
    obs = torch.tensor([[0.5, 0.12, -0.3]], dtype=F64).expand(2, 1, 3)
    orad = torch.full((2, 1), 0.03, dtype=F64)
    kw = dict(points=pts, point_radii=radii, obstacles=obs, obstacle_radii=orad,
              shape="cylinder", bottom=-0.05, top=0.2, clearance=0.01)
    plain = lift_plane(kin, xy, -0.3, Q_HOME, push=0.0, **kw)
    pushed = lift_plane(kin, xy, -0.3, Q_HOME, **kw)
    assert float(pushed.plane_error.max()) < 1e-6  # the task still holds
    assert float(pushed.margin.min()) >= float(plain.margin.min())


def test_joints_near_their_limits_are_pulled_back_in_the_null_space():
    # a posture with the shoulder and wrist pitch inside the 0.15 rad band of their
    # upper limits (2.0 and 1.6), holding its own flange point: the band's pull moves
    # them out while the flange stays put; without it the posture pull keeps them in
    kin = Kinematics(wam7())
    home = torch.tensor([-0.57, 1.95, 0.816, 2.505, -2.314, 1.55, 0.0], dtype=F64)
    x = kin.flange_position(home)
    xy = x[:2].expand(1, 30, 2).clone()

    def depth(band: float) -> torch.Tensor:
        res = lift_plane(kin, xy, float(x[2]), home, limit_band=band)
        assert float(res.plane_error.max()) < 1e-8 and float(res.axis_error.max()) < 1e-8
        q = res.q[0, -1]
        return torch.maximum(kin.lower + 0.15 - q, q - kin.upper + 0.15).clamp_min(0)

    free, banded = depth(0.0), depth(0.15)
    assert float(free[1]) > 0.1 and float(free[5]) > 0.05
    assert float(banded[5]) == 0.0 and float(banded[1]) < 0.5 * float(free[1])
    assert float(banded.sum()) < 0.5 * float(free.sum())


def test_per_path_posture_and_buffer_equal_separate_lifts():
    # variants of one path in one call: the same joints as one call per variant
    kin = Kinematics(wam7())
    xy = _paths()[:1].expand(3, -1, -1)
    pts, radii = wam7_arm_points()
    obs = torch.tensor([[0.5, 0.12, -0.3]], dtype=F64).expand(3, 1, 3)
    kw = dict(points=pts, point_radii=radii, obstacles=obs,
              obstacle_radii=torch.full((3, 1), 0.03, dtype=F64), shape="cylinder",
              bottom=-0.05, top=0.2, clearance=0.01)
    posture = torch.tensor([0.05, 1.0, 0.3], dtype=F64)
    buffer = torch.tensor([0.05, 0.05, 0.1], dtype=F64)
    together = lift_plane(kin, xy, -0.3, Q_HOME, posture=posture, buffer=buffer, **kw)
    for i in range(3):
        one = {**kw, "obstacles": obs[i:i + 1], "obstacle_radii": kw["obstacle_radii"][i:i + 1]}
        alone = lift_plane(kin, xy[i:i + 1], -0.3, Q_HOME, posture=float(posture[i]),
                           buffer=float(buffer[i]), **one)
        torch.testing.assert_close(together.q[i], alone.q[0], rtol=0, atol=1e-10)
    assert float((together.q[1] - together.q[0]).abs().max()) > 1e-3  # the weight acts


def test_the_swing_cap_bounds_the_null_space_step_and_keeps_the_margin():
    # a strong push swings the elbow fast when the arm nears the bottle; the cap keeps
    # each frame's joint step within the task's own step plus two capped steps
    kin = Kinematics(wam7())
    xy = _paths(161)  # 20 frames/s
    pts, radii = wam7_arm_points()
    obs = torch.tensor([[0.5, 0.12, -0.3]], dtype=F64).expand(2, 1, 3)
    kw = dict(points=pts, point_radii=radii, obstacles=obs,
              obstacle_radii=torch.full((2, 1), 0.03, dtype=F64), shape="cylinder",
              bottom=-0.05, top=0.2, clearance=0.01, push=100.0)
    free = lift_plane(kin, xy, -0.3, Q_HOME, max_swing=None, **kw)
    capped = lift_plane(kin, xy, -0.3, Q_HOME, max_swing=0.02, **kw)
    task = lift_plane(kin, xy, -0.3, Q_HOME, max_swing=None,
                      **{**kw, "push": 0.0, "posture": 0.0, "limit_band": 0.0})
    step = {k: float(r.q.diff(dim=1).abs().max()) for k, r in
            (("free", free), ("capped", capped), ("task", task))}
    assert step["free"] > 0.1  # the elbow's swing: over 2 rad/s
    assert step["capped"] <= step["task"] + 2 * 0.02 + 1e-3
    assert float(capped.margin.min()) >= float(free.margin.min()) - 1e-3
    assert float(capped.plane_error.max()) <= float(free.plane_error.max()) + 1e-9


def test_bad_per_path_weights_and_swing_cap_are_refused_by_name():
    kin = Kinematics(wam7())
    xy = _paths(5)
    with pytest.raises(ValueError, match=r"posture must be a float or one value per path \(2,\)"):
        lift_plane(kin, xy, -0.3, Q_HOME, posture=torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match="buffer must be finite"):
        lift_plane(kin, xy, -0.3, Q_HOME, buffer=float("nan"))
    with pytest.raises(ValueError, match="max_swing must be a positive number"):
        lift_plane(kin, xy, -0.3, Q_HOME, max_swing=0.0)

"""The swivel lift (robots/lift.py): closed-form joints along plane paths, the swivel
chosen by dynamic programming, checked against pytorch-kinematics' FK, the
differential-IK reference and a brute-force search."""

import itertools
import math

import pytest
import torch
from conftest import WAM_Q_HOME

from torchpromp.robots import wam7, wam7_arm_points, wam7_mirror_posture
from torchpromp.robots.clearance import obstacle_distance
from torchpromp.robots.ik import lift_plane
from torchpromp.robots.kinematics import LinkPoints
from torchpromp.robots.lift import (
    _shortest_swivel_path,
    arm_skeleton,
    lift_swivel,
    skeleton_points,
    wam7_start,
)
from torchpromp.robots.wam_ik import elbow_points, flange_heading, wam7_ik_down, wam7_swivel

F64 = torch.float64
Q_HOME = WAM_Q_HOME
START = torch.tensor([0.30, 0.0, -0.30], dtype=F64)
DURATION = 8.0


@pytest.fixture(scope="module")
def kin():
    return wam7()


@pytest.fixture(scope="module")
def starts():
    return [wam7_start(START, Q_HOME), wam7_start(START, wam7_mirror_posture(Q_HOME))]


def _reaches(n: int, n_t: int = 161, seed: int = 0):
    """Minimum-jerk plane paths from the start to random goals, at rest at both ends."""
    g = torch.Generator().manual_seed(seed)
    goal = torch.tensor([0.70, 0.0], dtype=F64) + (torch.rand(n, 2, dtype=F64, generator=g)
                                                  - 0.5) * torch.tensor([0.1, 0.2], dtype=F64)
    t = torch.linspace(0, DURATION, n_t, dtype=F64)
    s = t / DURATION
    prof = 10 * s**3 - 15 * s**4 + 6 * s**5
    dprof = (30 * s**2 - 60 * s**3 + 30 * s**4) / DURATION
    delta = (goal - START[:2])[:, None, :]
    return START[:2] + delta * prof[:, None], delta * dprof[:, None], t


def test_the_lift_keeps_the_flange_on_the_path_and_the_tool_down(kin, starts):
    xy, xy_dot, _ = _reaches(20)
    res = lift_swivel(xy, xy_dot, -0.30, DURATION, starts, torch.arange(20) % 2)
    pose = kin.flange_pose(res.q.reshape(-1, 7))
    target = torch.cat([xy, torch.full_like(xy[..., :1], -0.30)], -1).reshape(-1, 3)
    assert (pose[:, :3, 3] - target).norm(dim=-1).max() < 1e-12
    assert (pose[:, :3, 2] - torch.tensor([0, 0, -1.0], dtype=F64)).norm(dim=-1).max() < 1e-12
    assert bool(res.in_limits.all()) and bool(res.found.all())
    # every path of a branch starts in that branch's posture; the heading is held
    for b, s in enumerate(starts):
        assert (res.q[b::2, 0] - s.posture).abs().max() < 1e-12
        assert (flange_heading(res.q[b::2]) - s.heading).abs().max() < 1e-10
    # no obstacles: the swivel stays at the start's
    assert (res.swivel - res.swivel[:, :1]).abs().max() < 1e-12


def test_joint_velocities_are_the_derivative_and_zero_at_both_ends(kin, starts):
    xy, xy_dot, t = _reaches(6, n_t=801)  # a fine grid: its finite difference is accurate
    pts, radii = wam7_arm_points()
    obs = torch.tensor([[[0.50, 0.09, -0.30]]], dtype=F64).expand(6, 1, 3)
    res = lift_swivel(xy, xy_dot, -0.30, DURATION, starts, torch.zeros(6, dtype=torch.long),
                      points=pts, point_radii=radii, obstacles=obs,
                      obstacle_radii=torch.full((6, 1), 0.03, dtype=F64), shape="cylinder",
                      bottom=-0.05, top=0.10, clearance=0.015)
    assert float((res.swivel.amax(-1) - res.swivel.amin(-1)).max()) > 0.05  # it moves
    fd = torch.gradient(res.q, spacing=float(t[1] - t[0]), dim=1)[0]
    assert (fd - res.qd)[:, 1:-1].abs().max() < 1e-3 * res.qd.abs().max()
    assert res.qd[:, [0, -1]].abs().max() == 0  # exactly at rest
    assert res.swivel_rate[:, [0, -1]].abs().max() < 1e-12


def test_the_margin_is_the_whole_arm_margin_by_forward_kinematics(kin, starts):
    xy, xy_dot, _ = _reaches(8)
    pts, radii = wam7_arm_points()
    g = torch.Generator().manual_seed(3)
    obs = torch.cat([torch.tensor([0.48, 0.06], dtype=F64)
                     + 0.04 * torch.rand(8, 2, 2, dtype=F64, generator=g),
                     torch.full((8, 2, 1), -0.30, dtype=F64)], -1)
    orad = torch.full((8, 2), 0.03, dtype=F64)
    for shape in ("cylinder", "sphere"):
        res = lift_swivel(xy, xy_dot, -0.30, DURATION, starts, torch.zeros(8, dtype=torch.long),
                          points=pts, point_radii=radii, obstacles=obs, obstacle_radii=orad,
                          shape=shape, bottom=-0.05, top=0.10, clearance=0.015)
        d = obstacle_distance(kin.points(res.q, pts), obs[:, None], orad[:, None], shape,
                              -0.05, 0.10)  # (8, T, P, O)
        fk = (d - radii[:, None] - 0.015).amin((-2, -1))
        assert (fk - res.margin).abs().max() < 1e-12


def test_the_skeleton_points_are_the_arm_points(kin):
    pts, _ = wam7_arm_points()
    seg, frac = arm_skeleton(pts)
    g = torch.Generator().manual_seed(1)
    p = torch.tensor([0.5, 0.0, -0.3], dtype=F64) + 0.2 * torch.rand(50, 3, dtype=F64,
                                                                      generator=g)
    q, ok = wam7_ik_down(p, torch.rand(50, dtype=F64, generator=g))
    elbow, wrist = elbow_points(q[ok])
    ours = skeleton_points(elbow, wrist, seg, frac)
    assert (ours - kin.points(q[ok], pts)).abs().max() < 1e-12
    with pytest.raises(ValueError, match="not on the WAM's skeleton"):
        arm_skeleton(LinkPoints.at(("wam_link5", (0.0, 0.0, 0.1))))
    with pytest.raises(ValueError, match="off the skeleton"):
        arm_skeleton(LinkPoints.at(("wam_link3", (0.1, 0.0, 0.0))))


def test_the_swivel_turns_the_elbow_away_from_an_obstacle_in_its_way(kin, starts):
    """A bottle under the start swivel's forearm half-way (its top 2 cm below the
    forearm's middle): the constant swivel collides, the lift turns the elbow over it."""
    xy, xy_dot, _ = _reaches(1)
    pts, radii = wam7_arm_points()
    const = lift_swivel(xy, xy_dot, -0.30, DURATION, starts, torch.zeros(1, dtype=torch.long))
    k = 90
    elbow, wrist = elbow_points(const.q[0, k])
    spot = 0.5 * (elbow + wrist)  # the forearm's middle at frame k
    obs = torch.cat([spot[:2], torch.tensor([-0.30], dtype=F64)]).reshape(1, 1, 3)
    kw = dict(points=pts, point_radii=radii, obstacles=obs,
              obstacle_radii=torch.full((1, 1), 0.03, dtype=F64), shape="cylinder",
              bottom=-0.05, top=float(spot[2]) + 0.30 - 0.02, clearance=0.01)
    blocked = lift_swivel(xy, xy_dot, -0.30, DURATION, starts, torch.zeros(1, dtype=torch.long),
                          **kw)
    d = obstacle_distance(kin.points(const.q, pts), obs[:, None], kw["obstacle_radii"][:, None],
                          "cylinder", kw["bottom"], kw["top"]) - radii[:, None] - 0.01
    assert float(d.amin()) < 0  # the start's swivel would hit it
    assert float(blocked.margin.min()) > 0
    assert float(blocked.swivel.amax() - blocked.swivel.amin()) > 0.5


def _brute_force(cost: torch.Tensor, band: int, cell: float, gaps: torch.Tensor):
    """Every grid path from the middle cell with moves of at most ``band`` (none on the
    first and last step), the cheapest one's total and offsets."""
    n_k, grid = cost.shape
    best, arg = math.inf, None
    for moves in itertools.product(range(-band, band + 1), repeat=n_k - 1):
        if moves[0] != 0 or moves[-1] != 0:
            continue
        g, total = grid // 2, float(cost[0, grid // 2])
        for k, mv in enumerate(moves, start=1):
            g = (g + mv) % grid
            total += float(cost[k, g]) + (cell * mv / float(gaps[k - 1]))**2 * float(gaps[k - 1])
        if total < best:
            best, arg = total, moves
    if arg is None:
        return best, None
    return best, [0.0, *itertools.accumulate(cell * m for m in arg)]


@pytest.mark.parametrize("seed", range(4))
def test_the_dynamic_programme_finds_the_brute_force_optimum(seed):
    g = torch.Generator().manual_seed(seed)
    n_k, grid, band = 6, 7, 1
    cell = 2 * math.pi / grid
    gaps = 0.3 + torch.rand(n_k - 1, dtype=F64, generator=g)
    cost = torch.rand(3, n_k, grid, dtype=F64, generator=g)
    cost[cost > 0.8] = math.inf  # forbidden cells
    cost[:, 0, grid // 2] = 0.0
    offset, path, found = _shortest_swivel_path(cost, band, cell, gaps)
    for i in range(3):
        total, expect = _brute_force(cost[i], band, cell, gaps)
        assert bool(found[i]) == math.isfinite(total)
        if math.isfinite(total):
            got = float(cost[i, torch.arange(n_k), path[i]].sum()) + float(
                ((offset[i].diff() / gaps).square() * gaps).sum())
            assert got == pytest.approx(total, rel=1e-12)
            assert offset[i].tolist() == pytest.approx(expect, abs=1e-12)


def test_the_closed_form_reproduces_the_differential_ik_reference(kin, starts):
    """lift_plane (differential IK, damped least squares frame by frame) keeps the tool
    down too: evaluated at the reference's own swivel and heading, the closed form gives
    the reference's joints."""
    xy, xy_dot, _ = _reaches(4)
    ref = lift_plane(kin, xy, -0.30, starts[0].posture)
    assert float(ref.plane_error.max()) < 1e-6
    psi, branch = wam7_swivel(ref.q)
    p = kin.flange_position(ref.q)
    q, ok = wam7_ik_down(p, psi, flange_heading(ref.q), branch)
    assert bool(ok.all())
    # the reference's tool tilt (axis_error) bounds the difference
    assert float((q - ref.q).abs().max()) < 1e-3 + 50 * float(ref.axis_error.max())
    ours = lift_swivel(xy, xy_dot, -0.30, DURATION, starts, torch.zeros(4, dtype=torch.long))
    assert float((kin.flange_position(ours.q) - kin.flange_position(ref.q)).norm(dim=-1).max()) \
        < 1e-6


def test_bad_input_is_refused_with_the_argument_named(starts):
    xy, xy_dot, _ = _reaches(2)
    with pytest.raises(ValueError, match="xy and xy_dot"):
        lift_swivel(xy, xy_dot[..., :1], -0.3, DURATION, starts, torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="branch must index starts"):
        lift_swivel(xy, xy_dot, -0.3, DURATION, starts, torch.full((2,), 2))
    with pytest.raises(ValueError, match="grid"):
        lift_swivel(xy, xy_dot, -0.3, DURATION, starts, torch.zeros(2, dtype=torch.long),
                    grid=4)
    with pytest.raises(ValueError, match="out of the arm's reach"):
        wam7_start(torch.tensor([2.0, 0.0, -0.3], dtype=F64), Q_HOME)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_the_lift_runs_on_cuda_and_agrees_with_cpu(starts):
    xy, xy_dot, _ = _reaches(3)
    cpu = lift_swivel(xy, xy_dot, -0.3, DURATION, starts, torch.zeros(3, dtype=torch.long))
    gpu_starts = [s._replace(posture=s.posture.cuda()) for s in starts]
    gpu = lift_swivel(xy.cuda(), xy_dot.cuda(), -0.3, DURATION, gpu_starts,
                      torch.zeros(3, dtype=torch.long, device="cuda"))
    assert gpu.q.device.type == "cuda"
    assert (gpu.q.cpu() - cpu.q).abs().max() < 1e-9


def test_raise_elbow_moves_the_swivel_towards_the_top_after_the_start(kin, starts):
    """With raise_elbow the search prefers a swivel that much nearer 0 (elbow up) on
    either branch, weighed against the swivel's rate: it starts at the start's swivel,
    turns towards 0 mid-reach (by at least a third of the preference: two grid cells of
    0.17 rad for 0.6 here) and never away from it, and is at rest at both ends."""
    xy, xy_dot, _ = _reaches(4)
    branch = torch.tensor([0, 1, 0, 1])
    plain = lift_swivel(xy, xy_dot, -0.30, DURATION, starts, branch)
    raised = lift_swivel(xy, xy_dot, -0.30, DURATION, starts, branch, raise_elbow=0.6)
    psi0 = torch.tensor([s.swivel for s in starts], dtype=F64)[branch]
    assert (plain.swivel - psi0[:, None]).abs().max() < 1e-12
    torch.testing.assert_close(raised.swivel[:, 0], psi0, rtol=0, atol=1e-12)
    towards_up = -psi0.sign()[:, None] * (raised.swivel - psi0[:, None])  # > 0: nearer 0
    assert float(towards_up.min()) > -0.02
    mid = towards_up[:, 60:100]
    assert float(mid.min()) > 0.2 and float(towards_up.max()) <= 0.6 + 2 * math.pi / 36
    assert float(raised.swivel_rate[:, [0, -1]].abs().max()) < 1e-9
    pose = kin.flange_pose(raised.q.reshape(-1, 7))
    target = torch.cat([xy, torch.full_like(xy[..., :1], -0.30)], -1).reshape(-1, 3)
    assert (pose[:, :3, 3] - target).norm(dim=-1).max() < 1e-12


def test_options_per_path_equal_one_call_per_option(starts):
    """max_rate, buffer and raise_elbow given per path (one batched search) give each
    path what a call with that path's options alone gives."""
    xy, xy_dot, _ = _reaches(3)
    pts, radii = wam7_arm_points()
    obs = torch.tensor([[0.50, 0.02, -0.30], [0.52, -0.09, -0.30]], dtype=F64).expand(3, 2, 3)
    kw = dict(points=pts, point_radii=radii, obstacles=obs,
              obstacle_radii=torch.full((3, 2), 0.03, dtype=F64), shape="cylinder",
              bottom=-0.05, top=0.10, clearance=0.01)
    branch = torch.tensor([0, 1, 0])
    rate, buffer, up = (0.5, 1.0, 2.0), (0.01, 0.025, 0.01), (0.0, 0.6, 0.3)
    batched = lift_swivel(xy, xy_dot, -0.30, DURATION, starts, branch,
                          max_rate=torch.tensor(rate, dtype=F64),
                          buffer=torch.tensor(buffer, dtype=F64),
                          raise_elbow=torch.tensor(up, dtype=F64), **kw)
    for i in range(3):
        alone = lift_swivel(xy[i:i + 1], xy_dot[i:i + 1], -0.30, DURATION, starts,
                            branch[i:i + 1], max_rate=rate[i], buffer=buffer[i],
                            raise_elbow=up[i], **kw)
        torch.testing.assert_close(batched.swivel[i:i + 1], alone.swivel, rtol=0, atol=1e-12)
        torch.testing.assert_close(batched.q[i:i + 1], alone.q, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="max_rate"):
        lift_swivel(xy, xy_dot, -0.30, DURATION, starts, branch,
                    max_rate=torch.tensor([1.0, 0.0, 1.0], dtype=F64))

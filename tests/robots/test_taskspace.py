"""Task-space views of joint-space ProMPs (torchpromp.taskspace).

Oracles: dense observation matrices and the dense joint-Gaussian conditional
(written out here), Jacobians by autograd, Monte Carlo against linearisation in
the small-variance limit.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchpromp as tp
from torchpromp.avoid import AvoidStatus
from torchpromp.robots import load_serial_chain, wam7, wam7_chain, wam7_link_points, wam7_urdf
from torchpromp.robots.kinematics import Kinematics, LinkPoints
from torchpromp.robots.taskspace import avoid_task, condition_task, task_marginals, task_mean

F64 = torch.float64
Q_START = (0.0, 0.6, 0.0, 1.6, 0.0, 0.9, 0.0)
Q_END = (0.8, 0.5, 0.1, 1.5, 0.0, 1.0, 0.0)


@pytest.fixture(scope="module")
def kin() -> Kinematics:
    return Kinematics(wam7())


def wam_prior(prior_var: float = 0.05, n_basis: int = 8, dtype=F64) -> tp.ProMP:
    basis = tp.GaussianBasis(n_basis, dtype=dtype)
    return tp.from_endpoints(Q_START, Q_END, basis, prior_var=prior_var, dtype=dtype)


def dense_phi(p: tp.ProMP, t: torch.Tensor) -> torch.Tensor:
    """Oracle ``Phi_t^T`` ``(K d, n)`` for times ``t (K,)``: block-diagonal, by placement."""
    phi = p.basis(t / p.duration)  # (K, Nf)
    d, nf = p.n_dof, p.n_basis
    out = torch.zeros(t.numel(), d, d * nf, dtype=t.dtype)
    for k in range(t.numel()):
        for j in range(d):
            out[k, j, j * nf:(j + 1) * nf] = phi[k]
    return out.reshape(-1, d * nf)


def dense_condition(mu, sigma, H, y, R=None):
    """Conditional of the dense joint Gaussian of ``(w, H w + e)``."""
    s_wy = sigma @ H.mT
    s_yy = H @ sigma @ H.mT + (0 if R is None else R)
    gain = torch.linalg.solve(s_yy, s_wy.mT).mT
    return mu + gain @ (y - H @ mu), sigma - gain @ s_wy.mT


# ------------------------------------------------------------- marginals
def test_linear_marginals_are_fk_of_the_mean_and_j_sigma_jt(kin):
    p = wam_prior()
    t = torch.linspace(0, 1, 7, dtype=F64)
    mean, cov = task_marginals(p, kin, t)
    assert mean.shape == (7, 3) and cov.shape == (7, 3, 3)
    torch.testing.assert_close(mean, task_mean(p, kin, t), atol=0, rtol=0)
    H = dense_phi(p, t).reshape(7, 7, -1)  # (T, d, n)
    for i in range(7):
        q = H[i] @ p.mean
        torch.testing.assert_close(mean[i], kin.flange_position(q), atol=1e-15, rtol=0)
        jac = torch.autograd.functional.jacobian(kin.flange_position, q)
        ref = jac @ (H[i] @ p.cov @ H[i].mT) @ jac.mT
        torch.testing.assert_close(cov[i], ref, atol=1e-14, rtol=1e-12)


def test_sampled_marginals_approach_the_linearisation_for_small_variance(kin):
    p = wam_prior(prior_var=1e-6)
    t = torch.linspace(0, 1, 5, dtype=F64)
    m_lin, c_lin = task_marginals(p, kin, t)
    gen = torch.Generator().manual_seed(0)
    m_s, c_s = task_marginals(p, kin, t, method="sample", n_samples=4000, generator=gen)
    scale = c_lin.diagonal(dim1=-2, dim2=-1).amax()
    # Monte Carlo error of a covariance ~ sqrt(2/S) of its scale; curvature ~ variance
    assert (c_s - c_lin).abs().max() < 0.1 * scale
    assert (m_s - m_lin).abs().max() < 5 * scale.sqrt() / 4000**0.5 + 1e-6


def test_marginals_of_link_points_have_a_point_axis(kin):
    p = wam_prior()
    t = torch.linspace(0, 1, 4, dtype=F64)
    pts = wam7_link_points(2, 2, 1)
    for method in ("linear", "sample"):
        m, c = task_marginals(p, kin, t, points=pts, method=method, n_samples=16)
        assert m.shape == (4, len(pts), 3) and c.shape == (4, len(pts), 3, 3)
    # the shoulder never moves: zero variance
    m, c = task_marginals(p, kin, t, points=pts)
    assert c[:, 0].abs().max() == 0


def test_marginals_broadcast_over_promp_batches(kin):
    p = wam_prior()
    pb = tp.ProMP(p.mean.expand(3, -1), p.cov, p.basis)
    t = torch.linspace(0, 1, 4, dtype=F64)
    m, c = task_marginals(pb, kin, t)
    assert m.shape == (3, 4, 3) and c.shape == (3, 4, 3, 3)
    torch.testing.assert_close(m[1], task_marginals(p, kin, t)[0], atol=1e-15, rtol=0)


# ---------------------------------------------------------- conditioning
def test_condition_task_reaches_a_cartesian_via_point(kin):
    p = wam_prior()
    t = torch.tensor(0.5, dtype=F64)
    target = task_mean(p, kin, t.reshape(1))[0] + torch.tensor([0.05, -0.08, 0.03], dtype=F64)
    res = condition_task(p, kin, t, target)
    assert bool(res.converged.all())
    assert res.error.max() < 1e-9
    reached = task_mean(res.promp, kin, t.reshape(1))[0]
    torch.testing.assert_close(reached, target, atol=1e-9, rtol=0)
    # a hard via-point leaves (to first order) no Cartesian uncertainty there
    _, c = task_marginals(res.promp, kin, t.reshape(1), noise=False)
    _, c0 = task_marginals(p, kin, t.reshape(1), noise=False)
    assert c.abs().max() < 1e-8 * c0.abs().max()


@settings(max_examples=5, deadline=None)
@given(st.floats(0.1, 0.9), st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3))
def test_condition_task_reaches_any_nearby_target_at_any_time(tc, offset):
    kin = Kinematics(wam7())
    p = wam_prior()
    t = torch.tensor([tc], dtype=F64)
    target = task_mean(p, kin, t) + torch.tensor(offset, dtype=F64)
    res = condition_task(p, kin, t, target)
    assert res.error.max() < 1e-8
    torch.testing.assert_close(task_mean(res.promp, kin, t), target, atol=1e-8, rtol=0)


def test_converged_posterior_is_the_exact_conditional_of_its_linearisation(kin):
    # fixed-point oracle: at convergence, the result equals dense Gaussian conditioning
    # of the prior on H = J(q*) Phi^T, y = x - f(q*) + J(q*) q*, for soft and hard targets
    p = wam_prior()
    t = torch.tensor([0.4, 1.0], dtype=F64)
    x0 = task_mean(p, kin, t)
    target = x0 + torch.tensor([[0.04, 0.02, -0.03], [-0.05, 0.06, 0.0]], dtype=F64)
    for s in (None, 1e-4):
        cov = None if s is None else s * torch.eye(3, dtype=F64).expand(2, 3, 3)
        res = condition_task(p, kin, t, target, cov=cov, tol=1e-13, max_iter=100)
        assert bool(res.converged)
        phi = dense_phi(p, t)  # (2 d, n)
        q_star = (phi @ res.promp.mean).reshape(2, 7)
        jac = torch.stack([torch.autograd.functional.jacobian(kin.flange_position, q)
                           for q in q_star])  # (2, 3, 7)
        jb = torch.block_diag(*jac)  # (6, 14)
        H = jb @ phi
        y = (target - kin.flange_position(q_star)).reshape(-1) + jb @ q_star.reshape(-1)
        R = None if cov is None else torch.block_diag(*cov)
        mean, sigma = dense_condition(p.mean, p.cov, H, y, R)
        torch.testing.assert_close(res.promp.mean, mean, atol=1e-9, rtol=0)
        torch.testing.assert_close(res.promp.cov, sigma, atol=1e-9, rtol=0)
        if s is not None:  # a soft target is approached, not reached
            assert res.error.max() > 1e-6


def test_condition_task_batches_queries_and_constrains_only_chosen_dims(kin):
    p = wam_prior()
    t = torch.tensor([0.5, 1.0], dtype=F64)
    x0 = task_mean(p, kin, t)[:, :2]
    gen = torch.Generator().manual_seed(3)
    offsets = 0.05 * torch.randn(5, 2, 2, generator=gen, dtype=F64)
    res = condition_task(p, kin, t, x0 + offsets, dims=(0, 1), tol=1e-11, max_iter=300)
    assert res.promp.batch_shape == (5,) and res.error.shape == (5, 2)
    assert bool(res.converged.all()) and res.error.max() < 1e-9
    reached = task_mean(res.promp, kin, t)  # (5, 2, 3)
    torch.testing.assert_close(reached[..., :2], x0 + offsets, atol=1e-9, rtol=0)
    # each query equals the same query alone
    one = condition_task(p, kin, t, x0 + offsets[3], dims=(0, 1), tol=1e-11, max_iter=300)
    assert bool(one.converged)
    torch.testing.assert_close(one.promp.mean, res.promp.mean[3], atol=1e-9, rtol=0)


def test_condition_task_on_a_link_point(kin):
    p = wam_prior()
    elbow = LinkPoints.origins("wam_link4")
    t = torch.tensor([0.5], dtype=F64)
    x0 = kin.points(p.mean_trajectory(t), elbow)[:, 0]
    # the elbow lives on a sphere about the shoulder: move it along that sphere
    c, s = torch.cos(torch.tensor(0.2, dtype=F64)), torch.sin(torch.tensor(0.2, dtype=F64))
    rot = torch.stack([torch.stack([c, -s, 0 * c]), torch.stack([s, c, 0 * c]),
                       torch.tensor([0.0, 0.0, 1.0], dtype=F64)])
    target = x0 @ rot.mT
    res = condition_task(p, kin, t, target, point=elbow)
    assert bool(res.converged) and res.error.max() < 1e-9
    torch.testing.assert_close(kin.points(res.promp.mean_trajectory(t), elbow)[:, 0], target,
                               atol=1e-9, rtol=0)


def test_unreachable_targets_are_reported_not_converged(kin):
    p = wam_prior()
    t = torch.tensor([0.5], dtype=F64)
    far = torch.tensor([[1.5, 0.0, 0.3]], dtype=F64)  # beyond the arm's ~0.91 m reach
    res = condition_task(p, kin, t, far, max_iter=20)
    assert not bool(res.converged) and res.error.item() > 0.4


def test_float32_conditioning_works(kin):
    p = wam_prior(dtype=torch.float32)
    t = torch.tensor([0.5], dtype=torch.float32)
    target = task_mean(p, kin, t) + torch.tensor([0.03, 0.02, 0.0])
    res = condition_task(p, kin, t, target, tol=1e-5)
    assert res.promp.dtype == torch.float32
    assert res.error.max() < 1e-4


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_conditioning_matches_cpu(kin):
    p = wam_prior()
    t = torch.tensor([0.5], dtype=F64)
    target = task_mean(p, kin, t) + torch.tensor([0.03, 0.02, 0.0], dtype=F64)
    cpu = condition_task(p, kin, t, target)
    gpu = condition_task(p.to("cuda"), kin, t.cuda(), target.cuda())
    torch.testing.assert_close(gpu.promp.mean.cpu(), cpu.promp.mean, atol=1e-9, rtol=0)


# -------------------------------------------------------------- bad input
def test_bad_inputs_are_clear_errors(kin):
    p = wam_prior()
    t = torch.tensor([0.5], dtype=F64)
    two_dof = tp.from_endpoints((0.0, 0.0), (1.0, 1.0), tp.GaussianBasis(5), 0.1)
    with pytest.raises(ValueError, match="the ProMP has 2 DoF but the arm has 7"):
        task_marginals(two_dof, kin, t)
    with pytest.raises(ValueError, match=r"x must have shape \(\*Q, K, 2\)"):
        condition_task(p, kin, t, torch.zeros(1, 3, dtype=F64), dims=(0, 1))
    with pytest.raises(ValueError, match="dims must be distinct"):
        condition_task(p, kin, t, torch.zeros(1, 2, dtype=F64), dims=(0, 0))
    with pytest.raises(ValueError, match="exactly one point"):
        condition_task(p, kin, t, torch.zeros(1, 3, dtype=F64), point=wam7_link_points())
    with pytest.raises(ValueError, match="method must be"):
        task_marginals(p, kin, t, method="unscented")
    with pytest.raises(TypeError, match="kin must be"):
        task_mean(p, wam7_chain(), t)  # a bare chain; wam7() is a Kinematics
    with pytest.raises(ValueError, match=r"t must lie in \[0, duration"):
        condition_task(p, kin, torch.tensor([1.5], dtype=F64), torch.zeros(1, 3, dtype=F64))


# -------------------------------------------------------------- avoidance
DURATION = 8.0


@pytest.fixture(scope="module")
def line_promp(kin) -> tp.ProMP:
    """A joint-space WAM ProMP whose flange follows a straight line in a horizontal
    plane (9 Cartesian via-points), its end then moved 10 cm sideways."""
    seed = torch.tensor([0.0, 0.9, 0.0, 1.7, 0.0, 0.55, 0.0], dtype=F64)
    prior = tp.from_endpoints(seed, seed, tp.GaussianBasis(10), prior_var=0.2,
                                    duration=DURATION)
    start = torch.tensor([0.35, -0.15, 0.05], dtype=F64)
    end = torch.tensor([0.70, -0.15, 0.05], dtype=F64)
    # the start is a joint configuration (exactly fixed), found by task-space
    # conditioning; then soft points along the line (the end stays variable)
    t0 = torch.tensor([0.0], dtype=F64)
    q_start = condition_task(prior, kin, t0, start[None]).promp.mean_trajectory(t0)
    fixed = prior.condition(q_start, t=t0)
    tv = torch.linspace(0, DURATION, 9, dtype=F64)[1:]
    s = tp.min_jerk(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64), tv, DURATION)
    cov = 1e-5 * torch.eye(3, dtype=F64).expand(8, 3, 3)
    # (the soft points' mode converges slowly along the null space; 15 linearisations
    # put the path within a millimetre of the line, which is all this set-up needs)
    nominal = condition_task(fixed, kin, tv, start + (end - start) * s, cov=cov,
                             max_iter=15).promp
    new_end = end + torch.tensor([0.0, 0.10, 0.0], dtype=F64)
    return condition_task(nominal, kin, torch.tensor([DURATION], dtype=F64), new_end[None]).promp


def _bottles(p: tp.ProMP, kin: Kinematics) -> torch.Tensor:
    """Two obstacles just beside the mean flange path, at 45 % and 70 % of the motion
    (far enough from the fixed start and end configurations to be avoidable)."""
    x = task_mean(p, kin, torch.tensor([0.45, 0.7], dtype=F64) * DURATION)
    return x + torch.tensor([[0.0, 0.03, 0.0], [0.0, -0.03, 0.0]], dtype=F64)


def test_avoid_task_keeps_every_link_point_outside_every_obstacle(kin, line_promp):
    obs = _bottles(line_promp, kin)
    pts = wam7_link_points(2, 2, 1)
    clearance = 0.08
    t = torch.linspace(0, DURATION, 25, dtype=F64)
    # the unconstrained mean collides
    before = kin.points(line_promp.mean_trajectory(t), pts)  # (T, P, 3)
    assert (before[:, :, None] - obs).norm(dim=-1).min() < 0.5 * clearance
    res = avoid_task(line_promp, kin, obs, clearance, points=pts, t=t)
    assert bool(res.feasible) and res.status_names() == ["SOLVED"]
    q = line_promp.trajectory(res.weights, t=t)
    after = kin.points(q, pts)
    dist = (after[:, :, None] - obs).norm(dim=-1)  # (T, P, O): every point, time, obstacle
    assert bool((dist >= clearance * (1 - 1e-6)).all())
    torch.testing.assert_close(res.clearance, (dist - clearance).min(), atol=1e-12, rtol=0)
    assert bool(((q >= kin.lower) & (q <= kin.upper)).all())
    # the start configuration is fixed exactly; the end is fixed in task space to
    # first order (its joint null space may move, which moves it to second order)
    q0 = line_promp.mean_trajectory(t[[0, -1]])
    torch.testing.assert_close(q[0], q0[0], atol=1e-9, rtol=0)
    assert (kin.flange_position(q[-1]) - kin.flange_position(q0[-1])).norm() < 5e-3


def test_avoid_task_respects_joint_limits_that_the_free_solution_breaks(kin, line_promp):
    obs = _bottles(line_promp, kin)
    t = torch.linspace(0, DURATION, 20, dtype=F64)
    q1 = line_promp.mean_trajectory(t)[:, 0]
    lo, hi = float(q1.min()) - 0.01, float(q1.max()) + 0.01
    urdf = wam7_urdf().replace('lower="-2.6" upper="2.6"', f'lower="{lo!r}" upper="{hi!r}"')
    tight = Kinematics(load_serial_chain(urdf, "wam_flange"))
    free = avoid_task(line_promp, tight, obs, 0.08, t=t, joint_limits=False)
    q_free = line_promp.trajectory(free.weights, t=t)
    assert bool(free.feasible) and (q_free[:, 0] > hi).any() | (q_free[:, 0] < lo).any()
    res = avoid_task(line_promp, tight, obs, 0.08, t=t)
    assert bool(res.feasible)
    q = line_promp.trajectory(res.weights, t=t)
    assert bool(((q >= tight.lower - 1e-7) & (q <= tight.upper + 1e-7)).all())
    d = (kin.flange_position(q)[:, None] - obs).norm(dim=-1)
    assert bool((d >= 0.08 * (1 - 1e-6)).all())


def test_avoid_task_solves_a_batch_of_obstacle_sets(kin, line_promp):
    obs = _bottles(line_promp, kin)
    batch = torch.stack([obs, obs + torch.tensor([0.0, 0.01, 0.0], dtype=F64)])  # (2, O, 3)
    t = torch.linspace(0, DURATION, 20, dtype=F64)
    res = avoid_task(line_promp, kin, batch, 0.06, t=t)
    assert res.weights.shape == (2, line_promp.n_weights) and bool(res.feasible.all())
    x = kin.flange_position(line_promp.trajectory(res.weights, t=t))  # (2, T, 3)
    dist = (x[:, :, None] - batch[:, None]).norm(dim=-1)  # (2, T, O)
    assert bool((dist >= 0.06 * (1 - 1e-6)).all())
    # the batch shares one (union) active set, so it matches the single problem to the
    # SCP's tolerance, not to round-off
    one = avoid_task(line_promp, kin, batch[1], 0.06, t=t)
    torch.testing.assert_close(one.objective, res.objective[1], atol=0, rtol=1e-3)


def test_avoid_task_leaves_a_clear_trajectory_alone(kin, line_promp):
    far = torch.tensor([[0.0, -0.8, 0.6]], dtype=F64)
    res = avoid_task(line_promp, kin, far, 0.05, points=wam7_link_points(2, 2, 1),
                     t=torch.linspace(0, DURATION, 20, dtype=F64))
    assert res.status_names() == [AvoidStatus.CLEAR.name] and bool(res.feasible)
    torch.testing.assert_close(res.weights, line_promp.mean, atol=0, rtol=0)
    assert res.clearance > 0


def test_avoid_task_bad_inputs_are_clear_errors(kin, line_promp):
    with pytest.raises(ValueError, match=r"obstacles must have shape \(\*B, O, 3\)"):
        avoid_task(line_promp, kin, torch.zeros(2, 2, dtype=F64), 0.1)
    with pytest.raises(ValueError, match="clearance must be a scalar"):
        avoid_task(line_promp, kin, torch.zeros(2, 3, dtype=F64), torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match="sets points_fn itself"):
        avoid_task(line_promp, kin, torch.zeros(2, 3, dtype=F64), 0.1, points_fn=None)
    with pytest.raises(ValueError, match="unknown link name"):
        avoid_task(line_promp, kin, torch.zeros(2, 3, dtype=F64), 0.1,
                   points=LinkPoints.origins("hand"))

"""Obstacle avoidance (paper Section IV): paper mode against brute force over the
reduced space and against a generic solver in weight space, trajectory mode's
guarantees, the points_fn hook, and input validation."""

from __future__ import annotations

import copy
import functools
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchpromp as tp
from torchpromp.avoid import AvoidStatus, clarabel_qp
from torchpromp.avoid import avoid as _avoid

# The oracles here are the paper's: distances in M = diag(v) / ||v|| (Section IV), which
# avoid() uses when asked by name; its default is the Euclidean M = diag(v).
avoid = functools.partial(_avoid, metric_norm="paper")

F64 = torch.float64
SOLVED, CLEAR, INFEASIBLE = (int(AvoidStatus.SOLVED), int(AvoidStatus.CLEAR),
                             int(AvoidStatus.INFEASIBLE))


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These problems are tiny; on a shared, loaded machine intra-op threads only
    spin (a 6-wide softmax takes 100x longer with 2 threads than with 1)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------ helpers
def random_promps(gen: torch.Generator, batch: int, d: int = 2, nf: int = 6,
                  dtype=F64) -> tp.ProMP:
    """A batch of ProMPs with random means and random SPD covariances."""
    basis = tp.GaussianBasis(nf, dtype=dtype)
    n = d * nf
    mean = 0.3 * torch.randn(batch, n, generator=gen, dtype=dtype)
    a = torch.randn(batch, n, n, generator=gen, dtype=dtype) / math.sqrt(n)
    scale = torch.rand(batch, 1, 1, generator=gen, dtype=dtype) * 0.02 + 0.002
    cov = scale * (a @ a.mT + 0.05 * torch.eye(n, dtype=dtype))
    return tp.ProMP(mean, cov, basis)


def random_obstacles(gen: torch.Generator, p: tp.ProMP) -> torch.Tensor:
    """One obstacle per problem, near the mean at a random time: ``(B, 1, d)``."""
    b = p.batch_shape[0]
    t = torch.rand(b, generator=gen, dtype=p.dtype) * 0.8 + 0.1
    traj = p.mean_trajectory(torch.linspace(0, 1, 201, dtype=p.dtype))  # (B, T, d)
    idx = (t * 200).round().long()
    y = traj[torch.arange(b), idx]
    off = 0.08 * torch.randn(y.shape, generator=gen, dtype=p.dtype)
    return (y + off).unsqueeze(-2)


def brute_reduced(a: torch.Tensor, m: torch.Tensor, dist: torch.Tensor, s: torch.Tensor,
                  b: float | None, n: int = 60_001) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense sampling of the reduced 2-D problem ``min ||x - a||^2`` on the
    ellipse (or the two slab lines) ``x^T M x = D^2``, inside the Mahalanobis ball
    around ``a``. a ``(B, 2)``, m ``(2,)``, dist ``(B,)``, s ``(B, 2, 2)``.
    Returns the best sampled objective ``(B,)`` (inf if none feasible) and the
    smallest sampled Mahalanobis value ``(B,)``."""
    if bool((m > 0).all()):
        th = torch.linspace(0, 2 * math.pi, n, dtype=a.dtype)
        r = dist[:, None] / m.sqrt()  # (B, 2)
        x = torch.stack([r[:, :1] * th.cos(), r[:, 1:] * th.sin()], -1)  # (B, n, 2)
    else:
        i = int(torch.nonzero(m > 0)[0])
        j = 1 - i
        c = dist / m[i].sqrt()
        reach = 20 * (s.diagonal(dim1=-2, dim2=-1).sqrt().amax(-1) * 3 + a.abs().amax(-1) + c)
        g = torch.linspace(-1, 1, n // 2, dtype=a.dtype)
        xs = []
        for sign in (1.0, -1.0):
            x = torch.zeros(a.shape[0], n // 2, 2, dtype=a.dtype)
            x[..., i] = sign * c[:, None]
            x[..., j] = a[:, j:j + 1] + reach[:, None] * g * g.abs()  # dense near a_j
            xs.append(x)
        x = torch.cat(xs, 1)
    e = x - a[:, None, :]
    f = e.square().sum(-1)
    # e^T S^-1 e by the explicit 2x2 inverse (oracle only)
    s00, s01, s11 = s[:, 0, 0, None], s[:, 0, 1, None], s[:, 1, 1, None]
    det = s00 * s11 - s01.square()
    maha = (s11 * e[..., 0].square() - 2 * s01 * e[..., 0] * e[..., 1]
            + s00 * e[..., 1].square()) / det
    ok = torch.ones_like(f, dtype=torch.bool) if b is None else maha <= b**2
    return torch.where(ok, f, torch.inf).amin(-1), maha.amin(-1)


def oracle_reduced(p: tp.ProMP, obs: torch.Tensor, t_star: torch.Tensor):
    """``z0 - y_o``, the marginal covariance and ``||phi||^2`` at each problem's ``t*``,
    through the public marginals (an independent path from the solver's)."""
    bsz = t_star.shape[0]
    z0, s, nphi = [], [], []
    for i in range(bsz):  # oracle: one problem at a time
        mi, ci = p[i].marginals(t_star[i].reshape(1), noise=False)
        z0.append(mi[0])
        s.append(ci[0])
        nphi.append(p.basis(t_star[i] / p.duration).square().sum())
    return torch.stack(z0) - obs[:, 0], torch.stack(s), torch.stack(nphi)


METRICS = [(1.0, 1.0), (8.0, 1.0), (1.0, 0.0), (0.0, 2.0), (0.3, 2.5)]


# ---------------------------------------------------------- paper mode: oracles
@settings(max_examples=12)
@given(seed=st.integers(0, 2**31 - 1), which=st.integers(0, len(METRICS) - 1),
       bound=st.sampled_from([None, 0.7, 1.5, 3.0]))
def test_paper_mode_matches_brute_force_over_the_reduced_space(seed, which, bound):
    gen = torch.Generator().manual_seed(seed)
    p = random_promps(gen, 32)
    obs = random_obstacles(gen, p)
    dist = torch.rand(32, generator=gen, dtype=F64) * 0.15 + 0.05
    v = torch.tensor(METRICS[which], dtype=F64)
    res = avoid(p, obs, dist[:, None], metric=v, mahalanobis=bound, skip_clear=False)
    m = v / v.norm()
    a, s, nphi = oracle_reduced(p, obs, res.closest_time[:, 0])
    f_b, maha_min = brute_reduced(a, m, dist, s, bound)
    f_solver = res.objective * nphi  # ||z - z0||^2 = ||phi||^2 ||w - mu||^2
    if bound is not None:
        clear_verdict = (maha_min - bound**2).abs() > 1e-3 * bound**2
        brute_feasible = torch.isfinite(f_b)
        assert torch.equal(res.feasible[clear_verdict], brute_feasible[clear_verdict])
        assert (res.status[~res.feasible] == INFEASIBLE).all()
    ok = res.feasible & torch.isfinite(f_b)
    # at least as good as every sampled feasible point, and no worse than the sampling
    assert (f_solver[ok] <= f_b[ok] + 1e-9).all()
    assert (f_b[ok] - f_solver[ok] <= 2e-4 * (1 + f_b[ok])).all()


def test_paper_mode_solution_satisfies_the_constraints():
    gen = torch.Generator().manual_seed(1)
    p = random_promps(gen, 200)
    obs = random_obstacles(gen, p)
    for v in METRICS:
        for bound in (None, 1.0, 2.0):
            res = avoid(p, obs, 0.12, metric=v, mahalanobis=bound, skip_clear=False)
            m = torch.tensor(v, dtype=F64) / torch.tensor(v, dtype=F64).norm()
            f = res.feasible
            assert f.any()
            ts = res.closest_time[f, 0]
            # position of the returned weights at t*, from the textbook basis
            phi = torch.exp(-(ts[:, None] - p.basis.centers).square() / (2 * p.basis.width))
            phi = phi / phi.sum(-1, keepdim=True)
            y = (res.weights[f].unflatten(-1, (2, -1)) * phi[:, None, :]).sum(-1)
            dist = ((y - obs[f, 0]).square() * m).sum(-1).sqrt()
            torch.testing.assert_close(dist, torch.full_like(dist, 0.12), atol=1e-8, rtol=0)
            if bound is not None:
                assert (res.mahalanobis[f] <= bound * (1 + 1e-6)).all()
            assert torch.isnan(res.weights[~f]).all()


def test_paper_mode_weights_are_the_minimum_norm_change():
    """The reduction: w - mu is the minimum-norm change for its z, i.e. it lies in
    the span of Phi_t* (phi (x) e_j); checked with a generic solver in weight space."""
    scipy_opt = pytest.importorskip("scipy.optimize")
    gen = torch.Generator().manual_seed(3)
    p = random_promps(gen, 3, nf=5)
    obs = random_obstacles(gen, p)
    v = torch.tensor([8.0, 1.0], dtype=F64)
    m = (v / v.norm()).numpy()
    res = avoid(p, obs, 0.1, metric=v, mahalanobis=2.0, skip_clear=False)
    for i in range(3):
        if not bool(res.feasible[i]):
            continue
        t_star = res.closest_time[i, 0]
        phi = p.basis(t_star / p.duration).numpy()
        mu = p.mean[i].numpy()
        big_phi = np.kron(np.eye(2), phi[:, None])  # (n, d): dense, oracle only
        s = big_phi.T @ p.cov[i].numpy() @ big_phi
        yo = obs[i, 0].numpy()

        def eq(w, big_phi=big_phi, yo=yo):
            e = yo - big_phi.T @ w
            return e @ (m * e) - 0.1**2

        def ineq(w, big_phi=big_phi, mu=mu, s=s):
            e = big_phi.T @ (w - mu)
            return 4.0 - e @ np.linalg.solve(s, e)

        best = np.inf
        for k in range(12):  # multistart: the equality has several stationary points
            ang = 2 * np.pi * k / 12
            w0 = mu + big_phi @ (0.2 * np.array([np.cos(ang), np.sin(ang)])) / (phi @ phi)
            out = scipy_opt.minimize(lambda w, mu=mu: np.sum((w - mu) ** 2), w0,
                                     method="SLSQP",
                                     constraints=[{"type": "eq", "fun": eq},
                                                  {"type": "ineq", "fun": ineq}],
                                     options={"ftol": 1e-12, "maxiter": 500})
            if out.success and abs(eq(out.x)) < 1e-8 and ineq(out.x) > -1e-8:
                best = min(best, out.fun)
        assert float(res.objective[i]) <= best + 1e-8
        dw = (res.weights[i] - p.mean[i]).numpy().reshape(2, -1)
        # each DoF's change is a multiple of phi(t*)
        coef = dw @ phi / (phi @ phi)
        np.testing.assert_allclose(dw, coef[:, None] * phi[None], atol=1e-12)


def test_paper_mode_picks_the_global_not_the_first_stationary_point():
    """Mean inside an elongated clearance ellipse, Mahalanobis ball long in the other
    direction: the Euclidean-nearest exit violates the bound and the Lagrangian
    minimiser jumps; the optimum lies where the ball meets the ellipse."""
    basis = tp.GaussianBasis(4)
    mean = torch.zeros(8, dtype=F64)
    # marginal std along DoF 0 small, along DoF 1 large
    cov = torch.block_diag(1e-4 * torch.eye(4, dtype=F64), 0.5 * torch.eye(4, dtype=F64))
    p = tp.ProMP(mean, cov, basis)
    obs = torch.tensor([[0.01, 0.0]], dtype=F64)
    v = torch.tensor([8.0, 1.0], dtype=F64)
    res = avoid(p, obs, 0.15, metric=v, mahalanobis=1.0, skip_clear=False)
    assert int(res.status) == SOLVED
    m = v / v.norm()
    a, s, nphi = oracle_reduced(p[None] if p.batch_shape == () else p, obs[None],
                                res.closest_time.reshape(1))
    f_b, _ = brute_reduced(a, m, torch.tensor([0.15], dtype=F64), s, 1.0, n=400_001)
    f_solver = res.objective * nphi
    assert float(f_solver) <= float(f_b) + 1e-9
    assert float(f_b) - float(f_solver) < 1e-5


def test_paper_mode_closest_time_is_the_closest_point_of_the_mean():
    gen = torch.Generator().manual_seed(4)
    p = random_promps(gen, 32)
    obs = random_obstacles(gen, p)
    res = avoid(p, obs, 0.1, skip_clear=False)
    t = torch.linspace(0, 1, 20001, dtype=F64)
    d = (p.mean_trajectory(t) - obs).norm(dim=-1)  # (B, T)
    t_star = res.closest_time[:, 0]
    d_star = torch.stack([(p[i].mean_trajectory(t_star[i].reshape(1))[0] - obs[i, 0]).norm()
                          for i in range(32)])
    assert (d_star <= d.amin(-1) + 1e-9).all()


@pytest.mark.parametrize("bound", [None, 1.0, 2.5])
def test_paper_mode_in_three_dimensions_beats_brute_force(bound):
    gen = torch.Generator().manual_seed(5)
    p = random_promps(gen, 16, d=3, nf=5)
    obs = random_obstacles(gen, p)
    v = torch.tensor([1.0, 3.0, 0.5], dtype=F64)
    res = avoid(p, obs, 0.1, metric=v, mahalanobis=bound, skip_clear=False)
    m = v / v.norm()
    t_star = res.closest_time[:, 0]
    # Fibonacci sphere mapped onto the ellipsoid surface
    k = 200_000
    i = torch.arange(k, dtype=F64) + 0.5
    zc = 1 - 2 * i / k
    rr = (1 - zc.square()).sqrt()
    ang = math.pi * (1 + 5**0.5) * i
    sph = torch.stack([rr * ang.cos(), rr * ang.sin(), zc], -1)
    x = sph * (0.1 / m.sqrt())
    nphi = torch.stack([p.basis(ti).square().sum() for ti in t_star])
    for j in range(16):
        mj, cj = p[j].marginals(t_star[j].reshape(1), noise=False)
        e = x - (mj[0] - obs[j, 0])
        f = e.square().sum(-1)
        maha = (e * torch.linalg.solve(cj[0], e.T).T).sum(-1)
        ok = torch.ones_like(f, dtype=torch.bool) if bound is None else maha <= bound**2
        f_b = torch.where(ok, f, torch.inf).amin()
        f_s = res.objective[j] * nphi[j]
        if int(res.status[j]) == SOLVED:
            assert float(f_s) <= float(f_b) + 1e-9
            assert float(f_b - f_s) < 5e-3 * (1 + float(f_b))
        if bound is not None and float(maha.amin()) < bound**2 * 0.99:
            assert bool(res.feasible[j])
        if bound is not None and float(maha.amin()) > bound**2 * 1.05:
            assert int(res.status[j]) == INFEASIBLE


def test_paper_mode_is_batched_consistently():
    gen = torch.Generator().manual_seed(6)
    p = random_promps(gen, 10)
    obs = random_obstacles(gen, p)
    res = avoid(p, obs, 0.1, metric=[8.0, 1.0], mahalanobis=1.5)
    for i in range(10):
        one = avoid(p[i], obs[i], 0.1, metric=[8.0, 1.0], mahalanobis=1.5)
        assert int(one.status) == int(res.status[i])
        torch.testing.assert_close(one.weights, res.weights[i], equal_nan=True)


def test_paper_mode_one_promp_against_many_obstacles_broadcasts():
    gen = torch.Generator().manual_seed(7)
    p = random_promps(gen, 1)[0]
    obs = 0.3 * torch.randn(500, 1, 2, generator=gen, dtype=F64)
    res = avoid(p, obs, 0.1, mahalanobis=2.0)
    assert res.weights.shape == (500, p.n_weights)
    assert res.status.shape == (500,)


def test_paper_mode_leaves_a_clear_mean_alone_unless_asked():
    gen = torch.Generator().manual_seed(8)
    p = random_promps(gen, 1)[0]
    far = torch.tensor([[5.0, 5.0]], dtype=F64)
    res = avoid(p, far, 0.1)
    assert int(res.status) == CLEAR and bool(res.feasible)
    torch.testing.assert_close(res.weights, p.mean)
    literal = avoid(p, far, 0.1, skip_clear=False)  # Eq. 16 as printed pulls it in
    assert int(literal.status) == SOLVED and float(literal.objective) > 1.0


def test_paper_mode_several_obstacles_hold_every_equality():
    gen = torch.Generator().manual_seed(9)
    p = random_promps(gen, 20)
    t = torch.linspace(0, 1, 201, dtype=F64)
    traj = p.mean_trajectory(t)
    obs = torch.stack([traj[:, 40], traj[:, 150]], 1) + 0.03  # (B, 2, 2)
    res = avoid(p, obs, torch.tensor([0.1, 0.05], dtype=F64), skip_clear=False)
    f = res.feasible
    assert f.sum() >= 15
    for i in torch.nonzero(f)[:, 0].tolist():
        y = p[i].trajectory(res.weights[i], t=res.closest_time[i])  # (2, d)
        dist = (y - obs[i]).norm(dim=-1) / 2**0.25  # M = I / sqrt(2)
        torch.testing.assert_close(dist, torch.tensor([0.1, 0.05], dtype=F64), atol=1e-8,
                                   rtol=0)


def test_paper_mode_float32_agrees_with_float64():
    gen = torch.Generator().manual_seed(10)
    p = random_promps(gen, 64)
    obs = random_obstacles(gen, p)
    r64 = avoid(p, obs, 0.1, metric=[8.0, 1.0], mahalanobis=2.0)
    p32 = tp.ProMP(p.mean.float(), p.cov.float(), tp.GaussianBasis(6, dtype=torch.float32))
    r32 = avoid(p32, obs.float(), 0.1, metric=[8.0, 1.0], mahalanobis=2.0)
    same = r32.status == r64.status
    assert same.float().mean() > 0.9
    both = same & r64.feasible
    torch.testing.assert_close(r32.objective[both].double(), r64.objective[both],
                               rtol=1e-3, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_paper_mode_runs_on_cuda():
    gen = torch.Generator().manual_seed(11)
    p = random_promps(gen, 32)
    obs = random_obstacles(gen, p)
    cpu = avoid(p, obs, 0.1, mahalanobis=2.0)
    pc = tp.ProMP(p.mean.cuda(), p.cov.cuda(), tp.GaussianBasis(6, device="cuda"))
    gpu = avoid(pc, obs.cuda(), 0.1, mahalanobis=2.0)
    assert torch.equal(gpu.status.cpu(), cpu.status)
    torch.testing.assert_close(gpu.weights.cpu(), cpu.weights, equal_nan=True)


# ---------------------------------------------------------- trajectory mode
@pytest.fixture(scope="module")
def fig4_like() -> tp.ProMP:
    basis = tp.GaussianBasis(12)
    return tp.from_endpoints(torch.zeros(2, dtype=F64), torch.full((2,), 0.4, dtype=F64),
                                   basis, prior_var=1e-2, fixed_t=[0.0, 0.5, 1.0])


def test_trajectory_mode_leaves_a_clear_trajectory_unchanged(fig4_like):
    res = avoid(fig4_like, [[1.0, -1.0]], 0.15, mode="trajectory")
    assert int(res.status) == CLEAR
    torch.testing.assert_close(res.weights, fig4_like.mean, rtol=0, atol=0)


def test_trajectory_mode_keeps_clearance_at_every_step(fig4_like):
    t = torch.linspace(0, 1, 100, dtype=F64)
    ym = fig4_like.mean_trajectory(t)
    obs = torch.stack([ym[30] + torch.tensor([0.02, -0.03], dtype=F64),
                       ym[75] + torch.tensor([-0.03, 0.0], dtype=F64)])
    radii = torch.tensor([0.1, 0.05], dtype=F64)
    for v in ([1.0, 1.0], [8.0, 1.0], [1.0, 0.3]):
        res = avoid(fig4_like, obs, radii, metric=v, mode="trajectory", t=t)
        assert int(res.status) == SOLVED, res.status_names()
        m = torch.tensor(v, dtype=F64) / torch.tensor(v, dtype=F64).norm()
        y = res.trajectory(t)
        dist = ((y[:, None, :] - obs).square() * m).sum(-1).sqrt()  # (T, O)
        assert (dist >= radii - 1e-9).all()
        # it moved (the mean was not clear) but not absurdly
        assert 0 < float(res.objective) < 1.0


@settings(max_examples=8)
@given(seed=st.integers(0, 2**31 - 1), n_obs=st.integers(1, 3),
       bound=st.sampled_from([None, 4.0, 15.0]))
def test_trajectory_mode_status_matches_what_it_returns(fig4_like, seed, n_obs, bound):
    """Property: SOLVED means clearance at every grid step and within the bound;
    CLEAR means the mean unchanged; anything infeasible returns NaN weights."""
    gen = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, 40, dtype=F64)
    ym = fig4_like.mean_trajectory(t)
    idx = torch.randint(5, 35, (n_obs,), generator=gen)
    obs = ym[idx] + 0.06 * torch.randn(n_obs, 2, generator=gen, dtype=F64)
    radii = 0.02 + 0.05 * torch.rand(n_obs, generator=gen, dtype=F64)
    res = avoid(fig4_like, obs, radii, mode="trajectory", t=t, mahalanobis=bound)
    st_ = int(res.status)
    if st_ == CLEAR:
        torch.testing.assert_close(res.weights, fig4_like.mean, rtol=0, atol=0)
    if bool(res.feasible):
        dist = (res.trajectory(t)[:, None, :] - obs).norm(dim=-1) / 2**0.25
        assert (dist >= radii - 1e-9).all()
        if bound is not None:
            assert float(res.mahalanobis) <= bound * (1 + 1e-6)
    else:
        assert st_ != SOLVED and torch.isnan(res.weights).all()


def test_trajectory_mode_does_not_dodge_a_coarse_grid(fig4_like):
    """With only 10 grid times a path could slip through the obstacle between them;
    the check between grid points brings those times in."""
    t = torch.linspace(0, 1, 10, dtype=F64)
    dense = torch.linspace(0, 1, 2001, dtype=F64)
    ym = fig4_like.mean_trajectory(dense)
    obs = (ym[700] + torch.tensor([0.01, -0.01], dtype=F64))[None]
    res = avoid(fig4_like, obs, 0.05, mode="trajectory", t=t)
    assert int(res.status) == SOLVED, res.status_names()
    dist = (res.trajectory(dense) - obs).norm(dim=-1) / 2**0.25
    assert float(dist.min()) >= 0.05 * 0.97


def test_trajectory_mode_is_not_worse_than_a_feasible_perturbation(fig4_like):
    """Local optimality sanity check: random feasible points inside the bound are
    never better than the SCP answer by more than the convergence tolerance."""
    t = torch.linspace(0, 1, 60, dtype=F64)
    ym = fig4_like.mean_trajectory(t)
    obs = (ym[25] + torch.tensor([0.03, -0.03], dtype=F64))[None]
    res = avoid(fig4_like, obs, 0.08, mode="trajectory", t=t, objective="mahalanobis",
                mahalanobis=10.0, tol=1e-8)
    assert int(res.status) == SOLVED
    lam, vec = torch.linalg.eigh(fig4_like.cov)
    keep = lam > 1e-10 * lam.max()
    ell = vec[:, keep] * lam[keep].sqrt()
    u_star = torch.linalg.lstsq(ell, res.weights - fig4_like.mean).solution
    gen = torch.Generator().manual_seed(0)
    dense = torch.cat([t, torch.linspace(0, 1, 601, dtype=F64)])  # covers the solver's checks
    for _ in range(200):
        u = u_star + 0.05 * torch.randn(u_star.shape, generator=gen, dtype=F64)
        y = fig4_like.trajectory(fig4_like.mean + ell @ u, t=dense)
        if (y - obs).norm(dim=-1).min() / 2**0.25 >= 0.08 and u.norm() <= 10.0:
            assert float(u.square().sum()) >= float(u_star.square().sum()) - 1e-6


def test_trajectory_mode_never_moves_a_hard_fixed_point(fig4_like):
    t_fix = torch.tensor([0.6], dtype=F64)
    y_fix = torch.tensor([[0.3, 0.25]], dtype=F64)
    post = fig4_like.condition(y_fix, t=t_fix)  # hard via-point: cov=None
    t = torch.linspace(0, 1, 80, dtype=F64)
    # an obstacle at t = 0.25, away from the prior's own (soft) fixed point at 0.5
    obs = (post.mean_trajectory(t)[20] + torch.tensor([0.01, 0.0], dtype=F64))[None]
    res = avoid(post, obs, 0.05, mode="trajectory", t=t, mahalanobis=50.0)
    assert int(res.status) == SOLVED, res.status_names()
    y = res.trajectory(t_fix)
    torch.testing.assert_close(y[0], y_fix[0], atol=1e-9, rtol=0)


def test_trajectory_mode_reports_infeasible_without_a_solution_in_the_bound(fig4_like):
    t_fix = torch.tensor([0.6], dtype=F64)
    y_fix = torch.tensor([[0.3, 0.25]], dtype=F64)
    post = fig4_like.condition(y_fix, t=t_fix)
    # an obstacle sitting on the hard via-point cannot be avoided at all
    res = avoid(post, y_fix, 0.05, mode="trajectory", mahalanobis=50.0)
    assert int(res.status) == INFEASIBLE and not bool(res.feasible)
    assert torch.isnan(res.weights).all() and torch.isnan(res.trajectory([0.5])).all()
    # and a bound too tight for the needed deviation
    t = torch.linspace(0, 1, 50, dtype=F64)
    obs = fig4_like.mean_trajectory(t)[20:21]
    tight = avoid(fig4_like, obs, 0.1, mode="trajectory", t=t, mahalanobis=0.5)
    assert int(tight.status) == INFEASIBLE


def test_trajectory_mode_respects_position_bounds(fig4_like):
    t = torch.linspace(0, 1, 60, dtype=F64)
    ym = fig4_like.mean_trajectory(t)
    obs = (ym[20] + torch.tensor([0.0, 0.02], dtype=F64))[None]
    free = avoid(fig4_like, obs, 0.08, mode="trajectory", t=t)
    lim = torch.tensor([0.4, 0.45], dtype=F64)
    q_max = torch.minimum(free.trajectory(t).amax(0) - 0.005, lim)
    res = avoid(fig4_like, obs, 0.08, mode="trajectory", t=t, q_max=q_max,
                q_min=torch.tensor([-0.2, -math.inf], dtype=F64))
    assert int(res.status) == SOLVED, res.status_names()
    y = res.trajectory(t)
    assert (y <= q_max + 1e-8).all() and (y[:, 0] >= -0.2 - 1e-8).all()
    assert ((y - obs).norm(dim=-1) / 2**0.25 >= 0.08 - 1e-9).all()


def two_link(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Planar 2-link arm: elbow and tip positions ``(T, 2, 2)`` and their Jacobians."""
    l1, l2 = 0.5, 0.4
    q1, q12 = q[:, 0], q[:, 0] + q[:, 1]
    elbow = torch.stack([l1 * q1.cos(), l1 * q1.sin()], -1)
    tip = elbow + torch.stack([l2 * q12.cos(), l2 * q12.sin()], -1)
    jac = torch.zeros(q.shape[0], 2, 2, 2, dtype=q.dtype)
    jac[:, 0, :, 0] = torch.stack([-l1 * q1.sin(), l1 * q1.cos()], -1)
    jt2 = torch.stack([-l2 * q12.sin(), l2 * q12.cos()], -1)
    jac[:, 1, :, 0] = jac[:, 0, :, 0] + jt2
    jac[:, 1, :, 1] = jt2
    return torch.stack([elbow, tip], 1), jac


def test_two_link_jacobian_matches_autograd():
    q = torch.randn(5, 2, dtype=F64)
    _, jac = two_link(q)
    ref = torch.autograd.functional.jacobian(lambda x: two_link(x)[0].sum(0), q)
    for i in range(5):
        torch.testing.assert_close(jac[i], ref[:, :, i, :])


def test_points_fn_hook_keeps_task_space_clearance(fig4_like):
    """Joint-space ProMP, obstacle in the plane of a 2-link arm: the clearance of the
    elbow and the tip (own radii) is linearised through the arm's Jacobian."""
    t = torch.linspace(0, 1, 50, dtype=F64)
    q = fig4_like.mean_trajectory(t)
    pts, _ = two_link(q)
    # near the tip at t = 0.3 (the prior pins t = 0, 0.5, 1)
    obs = (pts[15, 1] + torch.tensor([0.0, 0.02], dtype=F64))[None]
    radii = torch.tensor([[0.02], [0.06]], dtype=F64)  # (P, O): elbow, tip
    res = avoid(fig4_like, obs, radii, mode="trajectory", t=t, points_fn=two_link,
                objective="mahalanobis", mahalanobis=30.0, max_iter=60)
    assert bool(res.feasible), res.status_names()
    pts_new, _ = two_link(res.trajectory(t))
    dist = (pts_new - obs).norm(dim=-1) / 2**0.25  # (T, P)
    assert (dist >= radii[:, 0] - 1e-7).all()


def test_trajectory_mode_takes_a_promp_that_carries_an_autograd_graph(fig4_like):
    mean = fig4_like.mean.clone().requires_grad_(True)
    p = tp.ProMP(mean * 1.0, fig4_like.cov, fig4_like.basis)
    obs = fig4_like.mean_trajectory(torch.tensor([0.3], dtype=F64)) + 0.01
    res = avoid(p, obs, 0.05, mode="trajectory")
    assert int(res.status) == SOLVED and not res.weights.requires_grad


def test_points_fn_with_wrong_shapes_is_refused(fig4_like):
    def bad(q):
        return q.unsqueeze(1), torch.zeros(q.shape[0], 1, 2, 3, dtype=q.dtype)

    with pytest.raises(ValueError, match="J of shape"):
        avoid(fig4_like, [[0.1, 0.1]], 0.1, mode="trajectory", points_fn=bad)


def test_clarabel_solvers_are_reused_across_iterations_and_calls(fig4_like):
    t = torch.linspace(0, 1, 40, dtype=F64)
    obs = fig4_like.mean_trajectory(t)[10:11] + 0.01
    avoid(fig4_like, obs, 0.05, mode="trajectory", t=t, solver="clarabel")
    before = set(clarabel_qp._DEFAULT._cache)
    res = avoid(fig4_like, obs + 0.005, 0.05, mode="trajectory", t=t, solver="clarabel")
    assert set(clarabel_qp._DEFAULT._cache) == before  # updated in place, none rebuilt
    assert int(res.iterations) >= 1
    bat = avoid(fig4_like, obs + 0.005, 0.05, mode="trajectory", t=t, solver="batched")
    assert bat.status_names() == res.status_names()
    assert torch.allclose(bat.objective, res.objective, rtol=1e-5)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("mode", ["paper", "trajectory"])
def test_bad_input_is_refused_clearly(fig4_like, mode):
    p = fig4_like
    with pytest.raises(ValueError, match="obstacles must have shape"):
        avoid(p, [[0.1, 0.1, 0.1]], 0.1, mode=mode)
    with pytest.raises(ValueError, match="obstacles must have shape"):
        avoid(p, [0.1, 0.1], 0.1, mode=mode)
    with pytest.raises(ValueError, match="clearance must be positive"):
        avoid(p, [[0.1, 0.1]], 0.0, mode=mode)
    with pytest.raises(ValueError, match="clearance must be positive"):
        avoid(p, [[0.1, 0.1]], -1.0, mode=mode)
    with pytest.raises(ValueError, match="non-negative"):
        avoid(p, [[0.1, 0.1]], 0.1, metric=[1.0, -1.0], mode=mode)
    with pytest.raises(ValueError, match="all zeros"):
        avoid(p, [[0.1, 0.1]], 0.1, metric=[0.0, 0.0], mode=mode)
    with pytest.raises(ValueError, match="metric must have shape"):
        avoid(p, [[0.1, 0.1]], 0.1, metric=[1.0], mode=mode)
    with pytest.raises(ValueError, match="mahalanobis must be positive"):
        avoid(p, [[0.1, 0.1]], 0.1, mahalanobis=0.0, mode=mode)
    with pytest.raises(ValueError, match="mahalanobis must be positive"):
        avoid(p, [[0.1, 0.1]], 0.1, mahalanobis=-2.0, mode=mode)
    # float32 obstacles promote losslessly into a float64 ProMP; float64 into a float32
    # ProMP would lose precision and is refused
    res = avoid(p, torch.tensor([[0.1, 0.1]], dtype=torch.float32), 0.1, mode=mode)
    assert res.weights.dtype == F64
    with pytest.raises(TypeError, match="dtype"):
        avoid(copy.deepcopy(p).float(), torch.tensor([[0.1, 0.1]], dtype=F64), 0.1, mode=mode)


def test_bad_mode_and_options_are_refused(fig4_like):
    with pytest.raises(ValueError, match="mode must be"):
        avoid(fig4_like, [[0.1, 0.1]], 0.1, mode="fast")
    with pytest.raises(TypeError, match="ProMP"):
        avoid("promp", [[0.1, 0.1]], 0.1)
    with pytest.raises(ValueError, match="only supported with mode='trajectory'"):
        avoid(fig4_like, [[0.1, 0.1]], 0.1, points_fn=two_link)
    with pytest.raises(ValueError, match="q_min must not exceed q_max"):
        avoid(fig4_like, [[0.1, 0.1]], 0.1, mode="trajectory", q_min=[1.0, 1.0],
              q_max=[0.0, 0.0])


# ------------------------------------------------------------------ Fig. 4
def test_fig4_reproduces_the_papers_qualitative_outcomes(tmp_path):
    import argparse
    import json

    from torchpromp.jobs import fig4

    parser = argparse.ArgumentParser()
    fig4.add_parser(parser.add_subparsers(dest="command"), "fig4")
    args = parser.parse_args(["fig4", "--out", str(tmp_path)])
    assert fig4.run(args) == 0
    out = json.loads((tmp_path / "fig4.json").read_text())
    assert all(out["checks"].values()) and len(out["checks"]) == 3
    assert (tmp_path / "fig4.png").stat().st_size > 10_000
    r = out["results"]
    assert r["v=(1.0, 0.0) bound=1.0"]["status"] == "INFEASIBLE"
    assert r["v=(1.0, 0.0) bound=1.0"]["max_abs_deviation"] is None
    assert (r["v=(8.0, 1.0) bound=None"]["mahalanobis_at_t_star"]
            > 1.0 >= r["v=(8.0, 1.0) bound=1.0"]["mahalanobis_at_t_star"] - 1e-9)
    # with equal prior variances the bound can never change a feasible solution
    eq = out["scan"]["equal_prior_var"]["fraction_holding"]
    assert eq["(8,1): the bound reduces the deviation (Mahalanobis at t*)"] == 0.0


@pytest.mark.parametrize("mode", ["paper", "trajectory"])
def test_the_default_metric_is_euclidean_and_the_papers_is_asked_for_by_name(fig4_like, mode):
    """``clearance`` is a Euclidean distance unless ``metric_norm="paper"``: with
    ``v = (1, 1)`` the paper's ``M = I / sqrt(2)`` asks for ``D * 2^(1/4)`` Euclidean."""
    p, obs, d = fig4_like, torch.tensor([[0.22, 0.18]], dtype=F64), 0.1
    t = torch.linspace(0, float(p.duration), 41, dtype=F64)
    kw = dict(mode=mode, skip_clear=False) if mode == "paper" else dict(mode=mode, t=t)
    euclid = _avoid(p, obs, d, **kw)
    paper = _avoid(p, obs, d, metric_norm="paper", **kw)
    assert bool(euclid.feasible.all()) and bool(paper.feasible.all())

    def closest(res):
        grid = t if mode == "trajectory" else res.closest_time.reshape(1)
        return (res.trajectory(grid) - obs[0]).norm(dim=-1).min().item()

    assert closest(euclid) >= d * (1 - 1e-6)
    assert closest(paper) >= d * 2**0.25 * (1 - 1e-6)
    if mode == "paper":  # an equality at t*: exactly D, and D 2^(1/4)
        assert closest(euclid) == pytest.approx(d, rel=1e-6)
        assert closest(paper) == pytest.approx(d * 2**0.25, rel=1e-6)
    with pytest.raises(ValueError, match="metric_norm"):
        _avoid(p, obs, d, metric_norm="normalised", **kw)

"""Demonstration-free initialisation: min_jerk and from_endpoints (paper Algorithm 2)."""

from __future__ import annotations

import pytest
import torch
from conftest import dense_condition, dense_H, eq78, ref_phi

import torchpromp as tp

F64 = torch.float64


# -------------------------------------------------------------------- min_jerk
def test_min_jerk_hits_the_endpoints_exactly():
    y0, yT = torch.tensor([0.1, -2.0, 3.0], dtype=F64), torch.tensor([0.5, 1.0, 3.0], dtype=F64)
    t = torch.linspace(0, 2.5, 11, dtype=F64)
    y = tp.min_jerk(y0, yT, t)
    assert y.shape == (11, 3) and y.dtype == F64
    torch.testing.assert_close(y[0], y0, rtol=0, atol=0)
    torch.testing.assert_close(y[-1], yT, rtol=0, atol=1e-15)
    # constant DoF stays constant; the midpoint is halfway (the profile is symmetric)
    torch.testing.assert_close(y[:, 2], torch.full((11,), 3.0, dtype=F64), rtol=0, atol=1e-15)
    torch.testing.assert_close(y[5], 0.5 * (y0 + yT), rtol=0, atol=1e-15)


def test_min_jerk_matches_the_quintic():
    t = torch.linspace(0, 1.5, 31, dtype=F64)
    y = tp.min_jerk([0.0], [2.0], t, duration=1.5)[:, 0]
    tau = t / 1.5
    torch.testing.assert_close(y, 2.0 * (10 * tau**3 - 15 * tau**4 + 6 * tau**5), rtol=0,
                               atol=1e-14)


def test_min_jerk_has_zero_velocity_and_acceleration_at_the_ends():
    dur, h = 2.0, 1e-3
    delta = torch.tensor([1.0, -0.5], dtype=F64)

    def y(t):
        return tp.min_jerk(torch.zeros(2, dtype=F64), delta, torch.tensor(t, dtype=F64), dur)

    peak_v = 1.875 * delta.abs() / dur  # the known peak velocity, at the midpoint
    fd_mid = (y([1.0 + h]) - y([1.0 - h]))[0] / (2 * h)
    torch.testing.assert_close(fd_mid.abs(), peak_v, rtol=1e-6, atol=0)
    for t0, s in ((0.0, 1.0), (dur, -1.0)):
        pts = y([t0 + s * k * h for k in range(4)])  # one-sided stencils into the interval
        v = s * (-3 * pts[0] + 4 * pts[1] - pts[2]) / (2 * h)  # O(h^2)
        a = (2 * pts[0] - 5 * pts[1] + 4 * pts[2] - pts[3]) / h**2  # O(h^2)
        assert bool((v.abs() <= 1e-4 * peak_v).all()), v
        assert bool((a.abs() <= 1e-3 * peak_v / dur).all()), a


def test_min_jerk_follows_dtype_and_defaults_duration_to_last_time():
    t = torch.linspace(0, 3, 7, dtype=torch.float32)
    y = tp.min_jerk([0.0, 1.0], [1.0, 0.0], t)
    assert y.dtype == torch.float32
    torch.testing.assert_close(y[-1], torch.tensor([1.0, 0.0]), rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "args,kwargs,match",
    [
        (([0.0, 0.0], [1.0], torch.linspace(0, 1, 3)), {}, "same shape"),
        (([0.0], [1.0], torch.tensor([0.0, 1.5])), dict(duration=1.0), "t must lie in"),
        (([0.0], [1.0], torch.tensor([-0.5, 1.0])), {}, "t must lie in"),
        (([0.0], [1.0], torch.tensor([0.0, float("nan")])), {}, "t must be finite"),
        (([0.0], [float("inf")], torch.tensor([0.0, 1.0])), {}, "finite"),
        (([0.0], [1.0], torch.tensor([0.0, 1.0])), dict(duration=0.0), "duration"),
    ],
)
def test_min_jerk_bad_input_raises(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        tp.min_jerk(*args, **kwargs)


# -------------------------------------------------------------- from_endpoints
def _basis():
    return tp.GaussianBasis(12, margin=0.1)


Y0 = torch.tensor([0.0, 0.2], dtype=F64)
YT = torch.tensor([0.4, -0.3], dtype=F64)


def test_without_fixed_points_the_mean_fits_min_jerk_and_cov_is_prior_var():
    basis = _basis()
    p = tp.from_endpoints(Y0, YT, basis, prior_var=0.7, duration=2.0)
    assert p.n_dof == 2 and float(p.duration) == 2.0
    torch.testing.assert_close(p.cov, 0.7 * torch.eye(24, dtype=F64), rtol=0, atol=0)
    # oracle: least squares of the min-jerk path on the same 200-point grid
    t = torch.linspace(0, 2.0, 200, dtype=F64)
    phi = ref_phi(t / 2.0, basis.centers, float(basis.width))
    path = tp.min_jerk(Y0, YT, t)
    w = torch.linalg.lstsq(phi, path).solution.mT.reshape(-1)  # DoF-major
    torch.testing.assert_close(p.mean, w, rtol=0, atol=1e-6)
    # and the fitted mean is close to the path itself
    assert float((p.mean_trajectory(t) - path).abs().max()) < 5e-3


def _algorithm2_oracle(prior, fixed_t, fixed_y, lam):
    """Algorithm 2 literally: condition the initial ProMP on each point with
    S* = lam^2 Phi^T Sigma^0 Phi, blend with Eqs. 7-8 starting from the initial ProMP."""
    acc = (prior.mean, prior.cov)
    for k in range(fixed_t.numel()):
        H = dense_H(prior.basis, fixed_t[k:k + 1], float(prior.duration), prior.n_dof)
        R = lam**2 * H @ prior.cov @ H.mT
        cond = dense_condition(prior.mean, prior.cov, H, fixed_y[k], R)
        acc = eq78(*cond, *acc)
    return acc


@pytest.mark.parametrize("lam", [1e-2, 0.1])
def test_fixed_points_follow_algorithm_2(lam):
    basis = _basis()
    fixed_t = torch.tensor([0.4, 1.0, 1.6], dtype=F64)
    fixed_y = torch.tensor([[0.3, 0.0], [-0.1, 0.4], [0.2, 0.2]], dtype=F64)
    p = tp.from_endpoints(Y0, YT, basis, prior_var=0.5, fixed_t=fixed_t,
                                fixed_y=fixed_y, lam=lam, duration=2.0)
    prior = tp.from_endpoints(Y0, YT, basis, prior_var=0.5, duration=2.0)
    mean, cov = _algorithm2_oracle(prior, fixed_t, fixed_y, lam)
    torch.testing.assert_close(p.mean, mean, rtol=0, atol=1e-10)
    torch.testing.assert_close(p.cov, cov, rtol=0, atol=1e-10)
    assert p.cov_factor is None  # dense, ready to be a prior


def test_one_fixed_point_is_passed_within_the_lambda_implied_tolerance():
    # one point blended with the initial ProMP: the posterior conditions N(mu, Sigma/2)
    # with S* = lam^2 Phi^T Sigma Phi, so the miss is 2 lam^2 / (1 + 2 lam^2) of the
    # initial offset, exactly, in every DoF
    basis, lam = _basis(), 0.05
    t_p = torch.tensor([0.8], dtype=F64)
    y_p = torch.tensor([[0.5, -0.4]], dtype=F64)
    p = tp.from_endpoints(Y0, YT, basis, prior_var=1.0, fixed_t=t_p, fixed_y=y_p, lam=lam)
    prior = tp.from_endpoints(Y0, YT, basis, prior_var=1.0)
    offset = y_p - prior.mean_trajectory(t_p)
    miss = y_p - p.mean_trajectory(t_p)
    torch.testing.assert_close(miss, 2 * lam**2 / (1 + 2 * lam**2) * offset, rtol=1e-9,
                               atol=1e-14)


def test_several_fixed_points_are_passed_closely():
    basis, lam = _basis(), 1e-2
    fixed_t = torch.tensor([0.0, 0.3, 0.7, 1.0], dtype=F64)
    fixed_y = torch.tensor([[0.0, 0.2], [0.5, 0.5], [-0.2, 0.1], [0.4, -0.3]], dtype=F64)
    p = tp.from_endpoints(Y0, YT, basis, prior_var=1.0, fixed_t=fixed_t, fixed_y=fixed_y,
                                lam=lam)
    prior = tp.from_endpoints(Y0, YT, basis, prior_var=1.0)
    offset = (fixed_y - prior.mean_trajectory(fixed_t)).abs().max()
    miss = (fixed_y - p.mean_trajectory(fixed_t)).abs()
    k = fixed_t.numel()
    # (K + 1) lam^2 per point, with room for the points' mutual influence
    assert float(miss.max()) <= 2 * (k + 1) * lam**2 * float(offset)
    # the variance there shrinks to about lam^2 / (K + 1) of the initial one
    var = p.variance_trajectory(fixed_t, noise=False)
    var0 = prior.variance_trajectory(fixed_t, noise=False)
    assert bool((var <= 2 * lam**2 * var0).all())


def test_lambda_zero_gives_hard_fixed_points():
    basis = _basis()
    fixed_t = torch.tensor([0.25, 0.5], dtype=F64)
    fixed_y = torch.tensor([[0.1, 0.1], [0.3, -0.2]], dtype=F64)
    p = tp.from_endpoints(Y0, YT, basis, prior_var=1.0, fixed_t=fixed_t, fixed_y=fixed_y, lam=0.0)
    torch.testing.assert_close(p.mean_trajectory(fixed_t), fixed_y, rtol=0, atol=1e-10)


def test_default_fixed_targets_lie_on_the_min_jerk_path():
    basis = _basis()
    fixed_t = torch.tensor([0.5], dtype=F64)
    p = tp.from_endpoints(Y0, YT, basis, prior_var=1.0, fixed_t=fixed_t)
    q = tp.from_endpoints(Y0, YT, basis, prior_var=1.0, fixed_t=fixed_t,
                                fixed_y=tp.min_jerk(Y0, YT, fixed_t, 1.0))
    torch.testing.assert_close(p.mean, q.mean, rtol=0, atol=0)
    torch.testing.assert_close(p.cov, q.cov, rtol=0, atol=0)


def test_float32_works():
    basis = _basis()
    a = tp.from_endpoints(Y0, YT, basis, 0.3, fixed_t=[0.5], lam=0.1)
    c = tp.from_endpoints(Y0, YT, tp.GaussianBasis(12, margin=0.1, dtype=torch.float32), 0.3,
                          fixed_t=[0.5], lam=0.1, dtype=torch.float32)
    assert c.dtype == torch.float32
    torch.testing.assert_close(c.mean.double(), a.mean, rtol=0, atol=1e-4)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(prior_var=0.0), "prior_var"),
        (dict(prior_var=float("nan")), "prior_var"),
        (dict(prior_var=1.0, lam=-0.1), "lam"),
        (dict(prior_var=1.0, fixed_t=[1.5]), "t must lie in"),
        (dict(prior_var=1.0, fixed_t=[0.2, 0.5], fixed_y=[[0.0, 0.1, 0.2], [0, 0, 0]]),
         "fixed_y must have shape"),
        (dict(prior_var=1.0, fixed_t=[0.2, 0.5], fixed_y=[0.0, 0.1]), "fixed_y must have shape"),
        (dict(prior_var=1.0, fixed_t=[0.5], fixed_y=[[float("nan"), 0.0]]), "finite"),
    ],
)
def test_from_endpoints_bad_input_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tp.from_endpoints(Y0, YT, _basis(), **kwargs)

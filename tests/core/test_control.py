"""The ProMP feedback controller against independent computations.

Oracles: the dense block-diagonal state operator ``Psi_t`` (conftest ``dense_H``),
the cross covariance and the step covariance formed from it directly, and each
gain as the minimiser of its stated least-squares objective, solved by numpy
``lstsq`` on the vectorised problem (explicit matrix square roots and inverses
are fine here). Closed-loop rollouts are checked against the ProMP's marginals
with a stated statistical tolerance.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from conftest import dense_H
from hypothesis import given
from hypothesis import strategies as st

import torchpromp as tp
from torchpromp.contextual import ContextualProMP
from torchpromp.control import FeedbackController, double_integrator

F64 = torch.float64


def demo_promp(n_dof: int = 2, n_basis: int = 6, seed: int = 0) -> tp.ProMP:
    """A ProMP fitted to 20 noisy sinusoids of random amplitude, phase and offset."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, 60, dtype=F64)
    amp = 0.5 + 0.3 * torch.rand(20, 1, n_dof, generator=g, dtype=F64)
    phase = 0.5 * torch.randn(20, 1, n_dof, generator=g, dtype=F64)
    off = 0.2 * torch.randn(20, 1, n_dof, generator=g, dtype=F64)
    demos = amp * torch.sin(2 * math.pi * t[None, :, None] * 0.8 + phase) + off
    demos = demos + 0.01 * torch.randn(demos.shape, generator=g, dtype=F64)
    return tp.ProMP.fit(t, demos, tp.GaussianBasis(n_basis), cov_reg=1e-4)


def contextual_promp(n: int = 3) -> tp.ProMP:
    """A batch of ``n`` contextual ProMPs with a hard via-point at t = 0.4."""
    prior = tp.from_endpoints([0.0, 0.0], [0.4, 0.4], tp.GaussianBasis(8), 0.05,
                              fixed_t=[0.7])
    ctx = ContextualProMP.fit_synthetic(prior, [0.4], degree=2, n_samples=100,
                                        sigma_lambda=0.2,
                                        generator=torch.Generator().manual_seed(0))
    y = prior.mean_trajectory(torch.tensor([0.4], dtype=F64)) + torch.tensor(
        [[[0.0, 0.0]], [[0.1, -0.05]], [[-0.08, 0.12]]], dtype=F64)[:n]
    return ctx(y)


# ------------------------------------------------------------------ oracles
def oracle_step(mu_w, sig_w, basis, t, t1, dur, A, B, c, noise, metric):
    """Gains of one step ``t -> t1`` from their least-squares objectives (numpy)."""
    d = mu_w.numel() // basis.n_basis
    h0 = dense_H(basis, torch.tensor([t], dtype=F64), dur, d, "state").numpy()
    h1 = dense_H(basis, torch.tensor([t1], dtype=F64), dur, d, "state").numpy()
    # dense_H orders (row kind, DoF): positions of all DoF, then velocities
    mu, sw = mu_w.numpy(), sig_w.numpy()
    m0, m1 = h0 @ mu, h1 @ mu
    s0, s1, c01 = h0 @ sw @ h0.T, h1 @ sw @ h1.T, h0 @ sw @ h1.T
    sdim, m = B.shape
    evals, evecs = np.linalg.eigh(s1)
    w_half = evecs @ np.diag(evals ** -0.5) @ evecs.T if metric == "state" else np.eye(sdim)
    e0, v0 = np.linalg.eigh(s0)
    s0_mhalf = v0 @ np.diag(e0 ** -0.5) @ v0.T

    def lin_lstsq(resid, n_unknown):
        """argmin_x ||resid(x)||_F for resid affine in x, by columns of its Jacobian."""
        r0 = resid(np.zeros(n_unknown)).ravel()
        cols = [resid(np.eye(n_unknown)[i]).ravel() - r0 for i in range(n_unknown)]
        return np.linalg.lstsq(np.stack(cols, 1), -r0, rcond=None)[0]

    # K: the cross-covariance mismatch in correlation scale
    def cross(kvec):
        K = kvec.reshape(m, sdim)
        return w_half @ (s0 @ (A + B @ K).T - c01).T @ s0_mhalf
    K = lin_lstsq(cross, m * sdim).reshape(m, sdim)
    # k: the Mahalanobis error of the mean at t1
    def mean_err(kv):
        return w_half @ ((A + B @ K) @ m0 + B @ kv + c - m1)
    k = lin_lstsq(mean_err, m)
    # Sigma_u: B S B^T + noise = Sigma_1 - F_cl Sigma_0 F_cl^T, S symmetric
    f_cl = A + B @ K
    target = s1 - f_cl @ s0 @ f_cl.T - noise
    iu = np.triu_indices(m)

    def cov_err(x):
        S = np.zeros((m, m))
        S[iu] = x
        S = S + S.T - np.diag(np.diag(S))
        return w_half @ (B @ S @ B.T - target) @ w_half
    x = lin_lstsq(cov_err, len(iu[0]))
    S = np.zeros((m, m))
    S[iu] = x
    S = S + S.T - np.diag(np.diag(S))
    ev, evec = np.linalg.eigh(S)
    return K, k, evec @ np.diag(np.clip(ev, 0, None)) @ evec.T


@pytest.mark.parametrize("metric", ["state", "euclidean"])
def test_gains_match_per_step_least_squares_oracle(metric):
    p = demo_promp(n_dof=1, n_basis=4)
    dt = 0.25
    A = torch.tensor([[1.0, 0.3], [-0.2, 0.9]], dtype=F64)
    B = torch.tensor([[0.05], [0.4]], dtype=F64)
    c = torch.tensor([0.01, -0.02], dtype=F64)
    noise = 1e-6 * torch.eye(2, dtype=F64)
    ctl = FeedbackController(p, dt, A, B, c, noise, reg=0.0, metric=metric)
    for step in range(ctl.n_steps):
        K, k, su = oracle_step(p.mean, p.cov, p.basis, step * dt, (step + 1) * dt, 1.0,
                               A.numpy(), B.numpy(), c.numpy(), noise.numpy(), metric)
        np.testing.assert_allclose(ctl.K[step].numpy(), K, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(ctl.k[step].numpy(), k, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(ctl.Sigma_u[step].numpy(), su, rtol=1e-6, atol=1e-10)


def test_fully_actuated_closed_loop_is_exact_riccati():
    """With B invertible, K = F - A from the cross covariance (dense solve) and the
    closed-loop covariance recursion reproduces every marginal of the ProMP."""
    p = demo_promp(n_dof=2, n_basis=5)
    A, _ = double_integrator(2, 0.1)
    B = torch.eye(4, dtype=F64) + 0.1 * torch.ones(4, 4, dtype=F64)
    ctl = FeedbackController(p, 0.1, A, B, reg=0.0)
    H = [dense_H(p.basis, torch.tensor([0.1 * i], dtype=F64), 1.0, 2, "state")
         for i in range(11)]
    for i in range(10):
        s0, c01 = H[i] @ p.cov @ H[i].mT, H[i] @ p.cov @ H[i + 1].mT
        F = torch.linalg.solve(s0, c01).mT
        K = torch.linalg.solve(B, F - A)
        torch.testing.assert_close(ctl.K[i], K, rtol=1e-7, atol=1e-8)
    mean, cov = ctl.moments()
    want_m, want_c = p.marginals(ctl.t, observe="state", noise=False)
    torch.testing.assert_close(mean, want_m, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(cov, want_c, rtol=1e-7, atol=1e-9)
    assert not ctl.repaired.any()


def test_double_integrator_closed_loop_error_is_second_order_in_dt():
    p = demo_promp()
    errs = []
    for dt in (0.05, 0.025):
        ctl = FeedbackController(p, dt)
        _, cov = ctl.moments()
        var, want = cov.diagonal(dim1=-2, dim2=-1), ctl.cov.diagonal(dim1=-2, dim2=-1)
        errs.append(((var - want).abs() / want).max().item())
    assert errs[0] < 0.05
    assert errs[1] < errs[0] / 3  # O(dt^2): 4x per halving, 3x allowed


def _check_rollouts(ctl: FeedbackController, n: int, seed: int) -> None:
    """Sample mean and covariance of ``n`` rollouts vs the ProMP's, per step and entry.

    Tolerance: 5 standard errors of the Gaussian sample moments (``sqrt(S_ii / n)``
    for means, ``sqrt((S_ii S_jj + S_ij^2) / n)`` for covariances) plus the closed
    loop's own deterministic discretisation error (``ctl.moments()`` vs the ProMP,
    bounded separately to 3 % of the standard deviations)."""
    x = ctl.rollout(n, torch.Generator().manual_seed(seed)).states  # (n, *B, T+1, s)
    mean, cov = ctl.mean, ctl.cov
    cl_mean, cl_cov = ctl.moments()
    sd = cov.diagonal(dim1=-2, dim2=-1).sqrt()
    sd_outer = sd.unsqueeze(-1) * sd.unsqueeze(-2)
    assert ((cl_mean - mean).abs() <= 0.03 * sd + 1e-12).all()
    assert ((cl_cov - cov).abs() <= 0.03 * sd_outer + 1e-12).all()
    m_hat = x.mean(0)
    c = x - m_hat
    c_hat = torch.einsum("n...i,n...j->...ij", c, c) / (n - 1)
    se_m = sd / math.sqrt(n)
    se_c = ((sd_outer.square() + cov.square()) / n).sqrt()
    z_m = ((m_hat - mean).abs() - (cl_mean - mean).abs()) / se_m.clamp_min(1e-300)
    z_c = ((c_hat - cov).abs() - (cl_cov - cov).abs()) / se_c.clamp_min(1e-300)
    z_m, z_c = z_m[se_m > 1e-9], z_c[se_c > 1e-12]  # pinned entries: compared above
    assert z_m.max() < 5.0, z_m.max()
    assert z_c.max() < 5.0, z_c.max()


def test_rollouts_of_a_demonstration_fitted_promp_match_its_marginals():
    ctl = FeedbackController(demo_promp(), 0.02)
    _check_rollouts(ctl, 10_000, seed=1)


def test_rollouts_of_batched_contextual_promps_match_their_marginals():
    p = contextual_promp()
    ctl = FeedbackController(p, 0.01)
    assert ctl.K.shape == (3, 100, 2, 4) and ctl.Sigma_u.shape == (3, 100, 2, 2)
    _check_rollouts(ctl, 10_000, seed=2)
    # the rollouts pass through each context's via-point
    x = ctl.rollout(200, torch.Generator().manual_seed(3)).states[..., 40, :2]
    want = p.mean_trajectory(torch.tensor([0.4], dtype=F64))[:, 0]
    assert ((x - want).abs() < 0.01).all()


def test_rollout_from_given_states_and_without_noise_follows_the_mean_law():
    ctl = FeedbackController(demo_promp(), 0.05)
    x0 = ctl.mean[..., 0, :].expand(4, 4).clone()
    out = ctl.rollout(x0, noise=False)
    assert out.states.shape == (4, 21, 4) and out.controls.shape == (4, 20, 2)
    mean, _ = ctl.moments()
    torch.testing.assert_close(out.states, mean.expand(4, 21, 4), rtol=1e-10, atol=1e-12)
    # states obey the plant: x' = A x + B u
    A, B = double_integrator(2, 0.05)
    nxt = out.states[:, :-1] @ A.mT + out.controls @ B.mT
    torch.testing.assert_close(nxt, out.states[:, 1:])


def test_batched_time_varying_systems_equal_one_by_one():
    g = torch.Generator().manual_seed(4)
    p = contextual_promp()
    T = 10
    A = torch.eye(4, dtype=F64) + 0.05 * torch.randn(3, T, 4, 4, generator=g, dtype=F64)
    B = torch.randn(T, 4, 2, generator=g, dtype=F64)
    ctl = FeedbackController(p, 0.1, A, B)
    for i in range(3):
        one = FeedbackController(p[i], 0.1, A[i], B)
        torch.testing.assert_close(ctl.K[i], one.K)
        torch.testing.assert_close(ctl.k[i], one.k)
        torch.testing.assert_close(ctl.Sigma_u[i], one.Sigma_u)


@given(batch=st.sampled_from([(), (2,), (2, 3)]), sys_batch=st.booleans(),
       time_varying=st.booleans())
def test_shapes_broadcast_over_promp_and_system_batches(batch, sys_batch, time_varying):
    p0 = demo_promp(n_dof=1, n_basis=4)
    mean = p0.mean.expand(*batch, p0.n_weights)
    p = tp.ProMP(mean, p0.cov, p0.basis)
    A, B = double_integrator(1, 0.25)
    # a batched system needs its time dimension (size 1: constant in time)
    A = A.expand(4, 2, 2) if time_varying else A.unsqueeze(0) if sys_batch else A
    if sys_batch and batch:
        A = A.expand(*batch, *A.shape)
    ctl = FeedbackController(p, 0.25, A, B)
    assert ctl.K.shape == (*batch, 4, 1, 2)
    assert ctl.k.shape == (*batch, 4, 1)
    assert ctl.Sigma_u.shape == (*batch, 4, 1, 1)
    out = ctl.rollout(5)
    assert out.states.shape == (5, *batch, 5, 2)
    one = FeedbackController(p0, 0.25)
    torch.testing.assert_close(ctl.K, one.K.expand_as(ctl.K))


def test_system_noise_larger_than_the_promp_step_is_clipped_and_flagged():
    p = demo_promp()
    ctl = FeedbackController(p, 0.05, noise=1.0 * torch.eye(4, dtype=F64))
    assert ctl.repaired.all()
    assert (torch.linalg.eigvalsh(ctl.Sigma_u) >= -1e-12).all()
    assert not FeedbackController(p, 0.05).repaired.any()


def test_gains_are_differentiable():
    p0 = demo_promp(n_dof=1, n_basis=3)
    chol = torch.linalg.cholesky(p0.cov)

    def gains(mean, chol):
        p = tp.ProMP(mean, chol @ chol.mT, p0.basis, validate=False)
        ctl = FeedbackController(p, 0.25)
        return ctl.K, ctl.k, ctl.Sigma_u

    mean = p0.mean.clone().requires_grad_()
    chol = chol.clone().requires_grad_()
    assert torch.autograd.gradcheck(gains, (mean, chol), atol=1e-5, rtol=1e-4)


def test_bad_inputs_are_refused():
    p = demo_promp()
    with pytest.raises(ValueError, match="dt"):
        FeedbackController(p, -0.1)
    with pytest.raises(ValueError, match="duration / dt"):
        FeedbackController(p, 0.3)
    A, B = double_integrator(2, 0.1)
    with pytest.raises(ValueError, match="both A and B"):
        FeedbackController(p, 0.1, A=A)
    with pytest.raises(ValueError, match="A must have shape"):
        FeedbackController(p, 0.1, A[:3], B)
    with pytest.raises(ValueError, match="time dimension"):
        FeedbackController(p, 0.1, A.expand(3, 4, 4), B)
    with pytest.raises(ValueError, match="full column rank"):
        FeedbackController(p, 0.1, A, torch.zeros(4, 2, dtype=F64))
    with pytest.raises(ValueError, match="positive semi-definite"):
        FeedbackController(p, 0.1, noise=-torch.eye(4, dtype=F64))
    # lower precision promotes losslessly (torch's rule); float64 into float32 is refused
    assert FeedbackController(p, 0.1, A.float(), B.float()).A.dtype == F64
    with pytest.raises(TypeError, match="dtype"):
        FeedbackController(copy.deepcopy(p).float(), 0.1, A, B)  # .float() is in place
    with pytest.raises(ValueError, match="metric"):
        FeedbackController(p, 0.1, metric="l1")
    ctl = FeedbackController(p, 0.1)
    with pytest.raises(ValueError, match="x0"):
        ctl.rollout(torch.zeros(3, 5, dtype=F64))
    with pytest.raises(TypeError, match="x0"):
        ctl.rollout(2.5)


def test_edge_cases_get_a_clear_error():
    p = demo_promp()
    zero = tp.ProMP(p.mean, torch.zeros_like(p.cov), p.basis, p.duration)
    with pytest.raises(ValueError, match="zero covariance"):
        FeedbackController(zero, 0.1)
    for dt in (True, torch.tensor([0.1, 0.2], dtype=F64)):
        with pytest.raises(ValueError, match="dt must be a positive finite number"):
            FeedbackController(p, dt)
    batch = tp.ProMP(p.mean.expand(3, -1), p.cov.expand(3, -1, -1), p.basis, p.duration)
    A, B = double_integrator(2, 0.1)
    with pytest.raises(ValueError, match="A's batch shape \\(4,\\) does not broadcast"):
        FeedbackController(batch, 0.1, A.expand(4, 1, 4, 4), B)
    with pytest.raises(ValueError, match="B's batch shape"):
        FeedbackController(batch, 0.1, A, B.expand(2, 1, 4, 2))
    ctl = FeedbackController(batch, 0.1)
    assert ctl.control(torch.zeros(5, 3, 4, dtype=F64), 0).shape == (5, 3, 2)
    for x in (torch.zeros(3, 3, dtype=F64), torch.zeros(2, 4, dtype=F64)):
        with pytest.raises(ValueError, match="x"):
            ctl.control(x, 0)
    with pytest.raises(ValueError, match="step"):
        ctl.control(torch.zeros(3, 4, dtype=F64), True)


def test_float32_gains_are_computed_in_float64():
    """On the planar prior (a pinned via-point, dt = 0.01) float32 arithmetic put K 4 %
    off; the gains are computed in float64 and handed out in the ProMP's dtype, so they
    match the float64 controller (itself checked against the numpy oracle above) to
    float32 round-off, and so does the closed loop's variance at the pin."""
    prior = tp.from_endpoints([0.0, 0.0], [0.4, 0.4], tp.GaussianBasis(12), 0.2,
                              fixed_t=[0.5])
    ref = FeedbackController(prior, 0.01)
    ctl = FeedbackController(copy.deepcopy(prior).float(), 0.01)
    assert ctl.K.dtype == ctl.k.dtype == ctl.Sigma_u.dtype == ctl.cov.dtype == torch.float32
    for a, b in ((ctl.K, ref.K), (ctl.k, ref.k), (ctl.Sigma_u, ref.Sigma_u)):
        assert float((a.double() - b).norm() / b.norm()) < 1e-4  # was 3.6e-2 for K
    var = ctl.moments()[1].diagonal(dim1=-2, dim2=-1)[50].double()
    var_ref = ref.moments()[1].diagonal(dim1=-2, dim2=-1)[50]
    assert float(((var - var_ref) / var_ref).abs().max()) < 1e-3
    # and the float32 gains are still differentiable with respect to the ProMP
    mean = prior.mean.float().requires_grad_()
    p32 = tp.ProMP(mean, prior.cov.float(), copy.deepcopy(prior.basis).float(), 1.0)
    FeedbackController(p32, 0.01).k.sum().backward()
    assert mean.grad is not None and torch.isfinite(mean.grad).all()


def test_auto_metric_picks_the_closer_closed_loop_per_promp():
    """A batch of a full-rank ProMP and one with a weight covariance of exact rank 2
    (where ``W = Sigma_{t+1}^-1`` weighs round-off): ``metric="auto"`` gives each the
    gains of the metric whose closed-loop covariance error is smaller, computed here
    one by one with each metric and measured directly from the propagated moments."""
    p = demo_promp()
    low = 0.1 * torch.randn(p.n_weights, 2, generator=torch.Generator().manual_seed(1),
                            dtype=F64)
    batch = tp.ProMP(p.mean.expand(2, -1), torch.stack([p.cov, low @ low.mT]), p.basis,
                     p.duration)
    auto = FeedbackController(batch, 0.1)
    picks = []
    for i in range(2):
        one = tp.ProMP(batch.mean[i], batch.cov[i], p.basis, p.duration)
        errs = {}
        for metric in ("state", "euclidean"):
            ctl = FeedbackController(one, 0.1, metric=metric)
            cov = ctl.cov[1:]
            sd = cov.diagonal(dim1=-2, dim2=-1).sqrt()
            err = (ctl.moments()[1][1:] - cov).abs() / (sd[..., :, None] * sd[..., None, :])
            errs[metric] = (float(err.max()), ctl)
        best = min(errs, key=lambda m: errs[m][0])
        picks.append(best == "state")
        torch.testing.assert_close(auto.K[i], errs[best][1].K)
        torch.testing.assert_close(auto.Sigma_u[i], errs[best][1].Sigma_u)
        assert float(auto.moment_error()[i]) == pytest.approx(errs[best][0], rel=1e-6)
    assert auto.state_metric.tolist() == picks == [True, False]
    # on the exactly rank-deficient ProMP the state metric was 2.7x worse here
    assert float(FeedbackController(batch[1], 0.1, metric="state").moment_error()) > 2 * float(
        auto.moment_error()[1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    p = contextual_promp()
    cpu = FeedbackController(p, 0.02)
    gpu = FeedbackController(p.to("cuda"), 0.02)
    assert gpu.K.device.type == "cuda"
    torch.testing.assert_close(gpu.K.cpu(), cpu.K, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(gpu.Sigma_u.cpu(), cpu.Sigma_u, rtol=1e-6, atol=1e-10)
    out = gpu.rollout(100, torch.Generator("cuda").manual_seed(0))
    assert out.states.device.type == "cuda"

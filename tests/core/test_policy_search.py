"""Contextual REPS against independent computations.

Oracles: the REPS dual minimised by scipy (BFGS on the raw, unscaled dual), its KKT
conditions (KL at the bound, context features matched), the weighted maximum-
likelihood solution from explicit normal equations in numpy, and its stationarity
(autograd gradient of the weighted log-likelihood is zero at the update).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

import torchpromp as tp
from torchpromp.contextual import ContextualProMP, polynomial_features
from torchpromp.policy_search import (
    ContextualREPS,
    covariance_floor,
    reps_weights,
    set_covariance,
    weighted_update,
)

F64 = torch.float64


def small_model(intercept: bool = False, degree: int = 2) -> ContextualProMP:
    prior = tp.from_endpoints([0.0, 0.0], [0.4, 0.4], tp.GaussianBasis(5), 0.05,
                              fixed_t=[0.8])
    return ContextualProMP.fit_synthetic(prior, [0.4], degree=degree, n_samples=60,
                                         sigma_lambda=0.2, intercept=intercept,
                                         generator=torch.Generator().manual_seed(0))


def contexts(model: ContextualProMP, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    base = model.prior.mean_trajectory(model.explore_t)
    return base + 0.1 * torch.randn(n, *base.shape, generator=g, dtype=F64)


# ------------------------------------------------------------------- dual
def test_reps_weights_solve_the_dual_like_scipy_and_meet_its_kkt_conditions():
    g = torch.Generator().manual_seed(1)
    n, eps = 80, 0.4
    phi = torch.randn(n, 3, generator=g, dtype=F64)
    reward = 3.0 * phi[:, 0] - phi[:, 1] ** 2 + torch.randn(n, generator=g, dtype=F64) + 10
    p, eta, theta = reps_weights(reward, phi, eps)
    r, f = reward.numpy(), phi.numpy()

    def dual(x):  # the raw dual of Kupcsik et al., Eq. 6
        e, th = math.exp(x[0]), x[1:]
        a = (r - f @ th) / e
        return e * eps + th @ f.mean(0) + e * (np.logaddexp.reduce(a) - math.log(n))

    res = minimize(dual, np.r_[0.0, np.zeros(3)], method="BFGS", options={"gtol": 1e-9})
    assert dual(np.r_[math.log(eta), theta.numpy()]) <= res.fun + 1e-9
    assert eta == pytest.approx(math.exp(res.x[0]), rel=1e-4)
    np.testing.assert_allclose(theta.numpy(), res.x[1:], rtol=1e-4, atol=1e-6)
    a = (r - f @ res.x[1:]) / math.exp(res.x[0])
    np.testing.assert_allclose(p.numpy(), np.exp(a - np.logaddexp.reduce(a)), rtol=1e-4,
                               atol=1e-9)
    kl = float((p * (p * n).log()).sum())
    assert kl == pytest.approx(eps, rel=1e-5)  # the bound is active
    torch.testing.assert_close(p @ phi, phi.mean(0), rtol=0, atol=1e-7)  # contexts kept


def test_reps_weights_without_features_and_invariance_to_reward_scale():
    reward = torch.linspace(0, 1, 50, dtype=F64) ** 2
    p1, eta1, _ = reps_weights(reward, epsilon=1.0)
    p2, eta2, _ = reps_weights(100.0 * reward - 7.0, epsilon=1.0)
    torch.testing.assert_close(p1, p2, rtol=1e-6, atol=1e-10)
    assert eta2 == pytest.approx(100 * eta1, rel=1e-6)
    assert (p1.diff() > 0).all()  # better episodes weigh more


# -------------------------------------------------------- weighted ML update
def basis_matrix(model: ContextualProMP) -> np.ndarray:
    """``H (P d, n)``: the positions at the exploration times of unit weight vectors."""
    n = model.prior.n_weights
    rows = model.prior.trajectory(torch.eye(n, dtype=F64), t=model.explore_t)  # (n, P, d)
    return rows.reshape(n, -1).T.numpy()


def oracle_weighted_ml(design, w, p, unbiased, h=None, origin=None, cov=None):
    """Weighted least squares from its KKT system with an explicit solve (with the
    constraint ``H beta_0 = origin`` when given, in the metric ``cov^-1``), then the
    weighted residual covariance."""
    n_c, n = design.shape[1], w.shape[1]
    gram = design.T @ np.diag(p) @ design  # (C, C)
    rhs = design.T @ np.diag(p) @ w  # (C, n)
    if h is None:
        beta = np.linalg.solve(gram, rhs)
    else:
        # min sum_i p_i r_i^T cov^-1 r_i: stationarity G beta cov^-1 + e_0 lambda^T H = rhs
        # cov^-1, multiplied through by cov (no inverse of a nearly singular cov);
        # unknowns vec(beta) row-major (C * n), then the multipliers
        m = h.shape[0]
        kkt = np.zeros((n_c * n + m, n_c * n + m))
        kkt[:n_c * n, :n_c * n] = np.kron(gram, np.eye(n))
        kkt[:n, n_c * n:] = cov @ h.T  # the constraint acts on beta_0 = the first row
        kkt[n_c * n:, :n] = h
        sol = np.linalg.solve(kkt, np.r_[rhs.reshape(-1), origin.reshape(-1)])
        beta = sol[:n_c * n].reshape(n_c, n)
    r = w - design @ beta
    z = 1 - (p**2).sum() if unbiased else 1.0
    return beta, (r * p[:, None]).T @ r / z


@pytest.mark.parametrize("intercept", [False, True])
@pytest.mark.parametrize("unbiased", [True, False])
def test_weighted_update_is_the_origin_keeping_weighted_ml_solution(intercept, unbiased):
    model = small_model(intercept)
    y = contexts(model, 100, 2)
    g = torch.Generator().manual_seed(3)
    n_w = model.prior.n_weights
    w = torch.randn(100, n_w, generator=g, dtype=F64)
    weights = torch.rand(100, generator=g, dtype=F64)
    feats = polynomial_features(model.context(y), model.degree)
    design = torch.cat([torch.ones(100, 1, dtype=F64), feats], 1).numpy()
    p = (weights / weights.sum()).numpy()
    origin = model.prior.mean_trajectory(model.explore_t).numpy()
    h = basis_matrix(model)
    keys = {k: v.shape for k, v in model.state_dict().items()}
    xi = torch.full((1,), 0.8, dtype=F64)
    shift = weighted_update(model, y, w, weights, xi, unbiased=unbiased)
    # the maximum-likelihood mean is the generalised least-squares fit in the metric of
    # the ML covariance, and that covariance is the fit's residual covariance
    beta, cov = oracle_weighted_ml(design, w.numpy(), p, unbiased, h, origin,
                                   model.cov_of(xi).detach().numpy())
    np.testing.assert_allclose(model.prior.mean.numpy(), beta[0], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(model.K_w.detach().numpy(), beta[1:].T, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(model.cov_of(xi).detach().numpy(), cov, rtol=1e-8, atol=1e-11)
    assert shift.abs().max() < 1e-12
    # a valid ContextualProMP: same layout, PSD covariance handed out without repair
    assert {k: v.shape for k, v in model.state_dict().items()} == keys
    repairs = model.psd_repairs
    out = model(y[:3], xi)
    assert model.psd_repairs == repairs
    assert (torch.linalg.eigvalsh(out.cov) > 0).all()


def readme_model() -> ContextualProMP:
    """The README's example model: 12 basis functions, via-point at 0.5, context at 0.25."""
    prior = tp.from_endpoints([0.0, 0.0], [0.4, 0.4], tp.GaussianBasis(12), 0.2, fixed_t=[0.5])
    return ContextualProMP.fit_synthetic(prior, [0.25], degree=3, n_samples=500,
                                         generator=torch.Generator().manual_seed(0))


def readme_reward(prior, w):
    end = prior.trajectory(w, t=torch.tensor([1.0], dtype=F64))[:, 0]
    return -(end - torch.tensor([0.5, 0.3], dtype=F64)).norm(dim=-1)


def readme_contexts(prior, gen, n=100):
    y = prior.mean_trajectory(torch.tensor([0.25], dtype=F64))
    return y + 0.05 * torch.randn(n, 1, 2, generator=gen, dtype=F64)


@pytest.mark.parametrize("xi", [0.25, 0.5, 1.0])
def test_after_an_update_the_mean_map_is_the_fit_for_every_xi(xi):
    """The model's mean map, on the episodes' contexts and on new ones, equals the
    weighted least-squares fit of an independent solver (numpy KKT, features measured
    from the origin before the update), and the fit is the weighted ML estimate."""
    model = readme_model()
    reps = ContextualREPS(model, epsilon=0.5, xi=torch.full((1,), xi, dtype=F64))
    gen = torch.Generator().manual_seed(1)
    y = readme_contexts(model.prior, gen)
    w = reps.sample(y, gen)
    origin = model.prior.mean_trajectory(model.explore_t).numpy()
    y_new = readme_contexts(model.prior, gen, 50)

    def design(y):
        s = y.numpy() - origin  # (N, 1, 2)
        return np.concatenate([np.ones((len(s), 1)), np.concatenate(
            [s[:, 0] ** k for k in (1, 2, 3)], 1)], 1)

    weights = reps_weights(readme_reward(model.prior, w),
                           polynomial_features(model.context(y), 2), 0.5)[0]
    step = reps.update(y, w, readme_reward(model.prior, w))
    torch.testing.assert_close(step.weights, weights, rtol=1e-6, atol=1e-12)
    cov = model.cov_of(reps.xi).detach()
    beta, cov_oracle = oracle_weighted_ml(design(y), w.numpy(), weights.numpy(), True,
                                          basis_matrix(model), origin, cov.numpy())
    np.testing.assert_allclose(cov_oracle, cov.numpy(), rtol=1e-7, atol=1e-12)
    sd = float(cov.diagonal().sqrt().max())
    for yy in (y, y_new):
        err = np.abs(model.mean_of(yy).detach().numpy() - design(yy) @ beta).max()
        assert err < 1e-7 * sd
    np.testing.assert_allclose(model.prior.mean_trajectory(model.explore_t).numpy(), origin,
                               rtol=0, atol=1e-13)


def test_readme_loop_with_xi_half_improves_steadily_and_stays_finite():
    """20 REPS iterations of the README loop with xi = 0.5 (three seeds): the mean reward
    rises block by block (5 iterations each), every quantity stays finite, and the
    mean policy ends near the goal."""
    curves = []
    for seed in range(3):
        model = readme_model()
        reps = ContextualREPS(model, epsilon=0.5, xi=torch.full((1,), 0.5, dtype=F64))
        gen = torch.Generator().manual_seed(seed)
        curve = []
        for _ in range(20):
            y = readme_contexts(model.prior, gen)
            w = reps.sample(y, gen)
            step = reps.update(y, w, readme_reward(model.prior, w))
            curve.append(step.reward)
            assert math.isfinite(step.eta) and step.ess > 10
            assert all(torch.isfinite(x).all() for x in model.state_dict().values())
        curves.append(curve)
        mean_policy = float(readme_reward(model.prior, reps.mean(y)).mean())
        assert mean_policy > 0.05 * curve[0]  # 95 % of the initial miss removed
    blocks = torch.tensor(curves, dtype=F64).mean(0).reshape(4, 5).mean(1)
    assert (blocks.diff() > 0).all(), blocks


def test_weighted_ml_update_is_stationary_for_the_weighted_likelihood():
    """At the update the weighted log-likelihood is stationary in K_w and the covariance,
    and in mu^0 along every direction that keeps the origin (the null space of H)."""
    model = small_model()
    y = contexts(model, 200, 4)
    g = torch.Generator().manual_seed(5)
    w = torch.randn(200, model.prior.n_weights, generator=g, dtype=F64)
    weights = torch.rand(200, generator=g, dtype=F64)
    f = polynomial_features(model.context(y), model.degree)  # as the update sees them
    weighted_update(model, y, w, weights, unbiased=False)
    mu0 = model.prior.mean.clone().requires_grad_()
    k_w = model.K_w.detach().clone().requires_grad_()
    cov = model.cov_of(torch.ones(1, dtype=F64)).detach().clone().requires_grad_()
    p = weights / weights.sum()
    ll = (p * torch.distributions.MultivariateNormal(mu0 + f @ k_w.mT, cov).log_prob(w)).sum()
    g_mu, g_k, g_c = torch.autograd.grad(ll, (mu0, k_w, cov))
    h = torch.from_numpy(basis_matrix(model))
    null = torch.linalg.svd(h, full_matrices=True).Vh[h.shape[0]:]  # (n - P d, n)
    assert (null @ g_mu).abs().max() < 1e-8 and g_k.abs().max() < 1e-8
    assert g_c.abs().max() < 1e-8
    assert g_mu.abs().max() > 1e-3  # the constraint is active: the plain fit moves it


def test_update_with_pinned_via_point_keeps_the_context_origin():
    model = small_model()
    reps = ContextualREPS(model, epsilon=0.5)
    y = contexts(model, 60, 6)
    w = reps.sample(y, torch.Generator().manual_seed(7))
    reward = -(w[:, 2] - 0.3).square()
    # the policy's own spread at the via-point (the prior's is ~500x larger)
    sd = model(y[:1]).marginals(model.explore_t, noise=False)[1][0, 0].diagonal().sqrt()
    # the polynomial model itself misses the via-point by a little (Eq. 11 is a fit)
    miss = (model(y).mean_trajectory(model.explore_t) - y).abs().amax(0)
    phi = polynomial_features(model.context(y), reps.baseline_degree).numpy()
    step = reps.update(y, w, reward)
    assert (step.origin_shift.abs() < 3 * sd).all()
    assert step.kl == pytest.approx(0.5, rel=1e-4)
    # ESS = 1 / sum p^2, and the reported KL is that of the weights to the uniform
    # sampling distribution, recomputed here in numpy (the bound ESS <= N exp(-KL)
    # would follow from these two by Renyi <= Shannon, so it checks nothing more)
    assert step.ess == pytest.approx(1 / float(step.weights.square().sum()), rel=1e-9)
    p = step.weights.numpy()
    assert p.sum() == pytest.approx(1.0, rel=1e-12) and (p > 0).all()
    assert step.kl == pytest.approx(float(np.sum(p * np.log(len(p) * p))), rel=1e-9)
    # the weights are the dual's Gibbs distribution exp((R - phi theta) / eta), and at
    # the dual's optimum in theta they match the contexts' mean features (Kupcsik et
    # al. 2013, Eq. 5): both recomputed here from the reported eta and theta
    phi_c = phi - phi.mean(0)
    gibbs = np.exp((reward.numpy() - phi_c @ step.theta.numpy()) / step.eta)
    np.testing.assert_allclose(p, gibbs / gibbs.sum(), rtol=1e-8)
    np.testing.assert_allclose(p @ phi, phi.mean(0), atol=1e-6 * np.abs(phi).max())
    # the policy still passes through the context at the exploration time
    m = model(y).mean_trajectory(model.explore_t)
    assert ((m - y).abs().amax(0) < miss + 3 * sd).all()


def test_contextual_reps_improves_a_context_dependent_reward():
    """Reward: end position tracks a context-dependent goal, ``q(1) = 0.4 + 2 s``;
    the initial model ends at 0.4 whatever the context."""
    model = small_model(degree=1)
    reps = ContextualREPS(model, epsilon=0.5, baseline_degree=1)
    t_end = torch.ones(1, dtype=F64)
    gen = torch.Generator().manual_seed(8)

    def reward(y, w):
        s = (y - y0)[..., 0, :]  # the task's own context, fixed
        end = model.prior.trajectory(w, t=t_end)[:, 0]
        return -(end - (0.4 + 2 * s)).square().sum(-1)

    y0 = model.prior.mean_trajectory(model.explore_t)
    history = []
    for it in range(12):
        y = contexts(model, 60, 100 + it)
        w = reps.sample(y, gen)
        r = reward(y, w)
        history.append(float(r.mean()))
        step = reps.update(y, w, r)
        assert step.kl <= 0.5 * (1 + 1e-4)
    y = contexts(model, 500, 999)
    final = float(reward(y, reps.sample(y, gen)).mean())
    assert final > 0.2 * history[0] - 1e-12  # >= 80 % of the mean penalty removed
    assert final > -2e-3


def test_bad_inputs_are_refused():
    model = small_model()
    y = contexts(model, 10, 0)
    w = torch.zeros(10, model.prior.n_weights, dtype=F64)
    with pytest.raises(ValueError, match="reward"):
        reps_weights(torch.ones(1, dtype=F64))
    with pytest.raises(ValueError, match="epsilon"):
        reps_weights(torch.ones(5, dtype=F64), epsilon=0.0)
    with pytest.raises(ValueError, match="features"):
        reps_weights(torch.arange(5.0, dtype=F64), torch.ones(4, 2, dtype=F64))
    with pytest.raises(ValueError, match="must agree"):
        weighted_update(model, y, w[:5], torch.ones(10, dtype=F64))
    with pytest.raises(ValueError, match="non-negative"):
        weighted_update(model, y, w, -torch.ones(10, dtype=F64))
    with pytest.raises(TypeError, match="ContextualProMP"):
        ContextualREPS(model.prior)


# ------------------------------------------------------------ degenerate samples
def test_degenerate_samples_get_a_clear_error():
    g = torch.Generator().manual_seed(11)
    reward = torch.randn(30, generator=g, dtype=F64)
    phi = torch.randn(30, 4, generator=g, dtype=F64)
    # epsilon >= log N admits all the weight on one sample (ESS 1, covariance ~0)
    for eps in (10.0, math.log(30)):
        with pytest.raises(ValueError, match="epsilon must be below log N"):
            reps_weights(reward, phi, eps)
    # N = 2-4 (and up to F + 2): the baseline interpolates the rewards, eta -> 0
    for n in (2, 3, 4, 6):
        with pytest.raises(ValueError, match="needs N >= F \\+ 3"):
            reps_weights(reward[:n], phi[:n], 0.1)
    bad = phi.clone()
    bad[3, 1] = math.nan
    with pytest.raises(ValueError, match="features must be finite"):
        reps_weights(reward, bad, 0.5)
    model = small_model()  # 1 + F = 5 regression columns
    y = contexts(model, 5, 0)
    w = torch.randn(5, model.prior.n_weights, generator=g, dtype=F64)
    with pytest.raises(ValueError, match="more samples than regression columns"):
        weighted_update(model, y, w, torch.ones(5, dtype=F64))
    with pytest.raises(ValueError, match="w must be finite"):
        weighted_update(model, contexts(model, 6, 0), torch.full_like(w[:1], math.nan).expand(
            6, -1), torch.ones(6, dtype=F64))
    cov = model.cov_of(torch.ones(1, dtype=F64)).detach()
    with pytest.raises(ValueError, match="cov must be positive semi-definite"):
        set_covariance(model, -torch.eye(cov.shape[0], dtype=F64))
    torch.testing.assert_close(model.cov_of(torch.ones(1, dtype=F64)).detach(), cov)


def test_extreme_reward_scales_and_explained_rewards_give_the_right_weights():
    g = torch.Generator().manual_seed(12)
    reward = torch.randn(40, generator=g, dtype=F64)
    phi = torch.randn(40, 3, generator=g, dtype=F64)
    p, eta, theta = reps_weights(reward, phi, 0.5)
    assert float((p * (p * 40).log()).sum()) == pytest.approx(0.5, rel=1e-5)
    for scale in (1e300, 1e-300):  # reward.std() over- or underflows at these scales
        p2, eta2, theta2 = reps_weights(scale * reward, phi, 0.5)
        torch.testing.assert_close(p2, p, rtol=1e-6, atol=1e-12)
        assert eta2 == pytest.approx(scale * eta, rel=1e-6)
        torch.testing.assert_close(theta2 / scale, theta, rtol=1e-5, atol=1e-8)
    # rewards the baseline explains exactly: nothing to prefer, uniform weights
    for r in (torch.zeros(40, dtype=F64), torch.full((40,), 3.0, dtype=F64),
              2.0 - phi @ torch.tensor([1.0, -2.0, 0.5], dtype=F64)):
        p3, eta3, theta3 = reps_weights(r, phi, 0.5)
        torch.testing.assert_close(p3, torch.full_like(p3, 1 / 40))
        assert eta3 == math.inf and torch.isfinite(theta3).all()


def test_a_low_effective_sample_size_warns():
    model = small_model()
    y = contexts(model, 40, 13)
    w = torch.randn(40, model.prior.n_weights, generator=torch.Generator().manual_seed(14),
                    dtype=F64)
    weights = torch.zeros(40, dtype=F64)
    weights[:4] = 1.0  # ESS 4 <= 5 regression columns
    with pytest.warns(RuntimeWarning, match="effective sample size of 4.0"):
        weighted_update(model, y, w, weights)


# ------------------------------------------------------------------ exploration
def test_covariance_floor_is_the_loewner_lift_onto_the_floor():
    """Against its definition: the result is >= the floor and >= cov (PSD differences),
    it keeps cov where cov is above the floor, and in the floor's whitened coordinates
    its eigenvalues are max(eigenvalue of cov, 1) with cov's eigenvectors."""
    g = torch.Generator().manual_seed(15)
    a = torch.randn(6, 6, generator=g, dtype=F64)
    floor = a @ a.mT + 0.1 * torch.eye(6, dtype=F64)
    b = torch.randn(6, 3, generator=g, dtype=F64)
    cov = b @ b.mT  # rank 3: below the floor in three directions
    out = covariance_floor(cov, floor)
    assert torch.linalg.eigvalsh(out - floor).min() > -1e-10
    assert torch.linalg.eigvalsh(out - cov).min() > -1e-10
    big = cov + 10 * floor
    torch.testing.assert_close(covariance_floor(big, floor), big)
    ln = np.linalg.cholesky(floor.numpy())
    m = np.linalg.solve(ln, np.linalg.solve(ln, cov.numpy()).T)
    lam = np.linalg.eigvalsh(m)
    m_out = np.linalg.solve(ln, np.linalg.solve(ln, out.numpy()).T)
    np.testing.assert_allclose(np.linalg.eigvalsh(m_out), np.maximum(lam, 1.0), rtol=1e-9,
                               atol=1e-9)


def test_cov_floor_keeps_exploring_where_plain_reps_collapses():
    """A reward with a sharp optimum in one weight: plain REPS shrinks that weight's
    variance towards zero; with ``cov_floor`` the covariance stays above the floor in
    the Loewner order, and the mean policy improves in both."""
    out = {}
    for floor in (0.0, 0.3):
        model = small_model(degree=1)
        xi = torch.ones(1, dtype=F64)
        reps = ContextualREPS(model, epsilon=1.0, baseline_degree=1, cov_floor=floor)
        start = model.cov_of(xi).detach().clone()
        y = contexts(model, 200, 999)
        before = float((reps.mean(y)[:, 7] - 0.3).square().mean())
        gen = torch.Generator().manual_seed(16)
        for it in range(15):
            yy = contexts(model, 60, 200 + it)
            w = reps.sample(yy, gen)
            reps.update(yy, w, -(w[:, 7] - 0.3).square())
        cov = model.cov_of(xi).detach()
        out[floor] = float(cov[7, 7] / start[7, 7])
        assert float((reps.mean(y)[:, 7] - 0.3).square().mean()) < 0.1 * before
        if floor:
            lo = torch.linalg.eigvalsh(cov - floor * start).min()
            assert lo > -1e-9 * float(start.diagonal().max())
    assert out[0.0] < 0.05 and out[0.3] >= 0.3 * (1 - 1e-9), out


def test_readme_controller_and_reps_examples_run_each_on_its_own():
    """The README section on executing and improving primitives: every Python block runs
    in a fresh namespace (a reader may paste any one alone)."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = text.split("## Executing and improving primitives", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) >= 2
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})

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
from torchpromp.policy_search import ContextualREPS, reps_weights, weighted_update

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
def oracle_weighted_ml(design, w, p, unbiased):
    """Normal equations with an explicit solve, then the weighted residual covariance."""
    P = np.diag(p)
    beta = np.linalg.solve(design.T @ P @ design, design.T @ P @ w)
    r = w - design @ beta
    z = 1 - (p**2).sum() if unbiased else 1.0
    return beta, (r * p[:, None]).T @ r / z


@pytest.mark.parametrize("intercept", [False, True])
@pytest.mark.parametrize("unbiased", [True, False])
def test_weighted_update_is_the_closed_form_weighted_ml_solution(intercept, unbiased):
    model = small_model(intercept)
    y = contexts(model, 100, 2)
    g = torch.Generator().manual_seed(3)
    n_w = model.prior.n_weights
    w = torch.randn(100, n_w, generator=g, dtype=F64)
    weights = torch.rand(100, generator=g, dtype=F64)
    feats = polynomial_features(model.context(y), model.degree)
    design = torch.cat([torch.ones(100, 1, dtype=F64), feats], 1).numpy()
    p = (weights / weights.sum()).numpy()
    beta, cov = oracle_weighted_ml(design, w.numpy(), p, unbiased)
    keys = {k: v.shape for k, v in model.state_dict().items()}
    xi = torch.full((1,), 0.8, dtype=F64)
    weighted_update(model, y, w, weights, xi, unbiased=unbiased)
    np.testing.assert_allclose(model.prior.mean.numpy(), beta[0], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(model.K_w.detach().numpy(), beta[1:].T, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(model.cov_of(xi).detach().numpy(), cov, rtol=1e-8, atol=1e-11)
    # a valid ContextualProMP: same layout, PSD covariance handed out without repair
    assert {k: v.shape for k, v in model.state_dict().items()} == keys
    repairs = model.psd_repairs
    out = model(y[:3], xi)
    assert model.psd_repairs == repairs
    assert (torch.linalg.eigvalsh(out.cov) > 0).all()


def test_weighted_ml_update_is_stationary_for_the_weighted_likelihood():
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
    assert g_mu.abs().max() < 1e-8 and g_k.abs().max() < 1e-8
    assert g_c.abs().max() < 1e-8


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

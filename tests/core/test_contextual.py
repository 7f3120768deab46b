"""Contextual ProMPs (Algorithm 3, Eqs. 11-15) against independent oracles."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

import torchpromp as tp
from torchpromp.contextual import ContextualProMP, polynomial_features, synthesize

F64 = torch.float64


def _prior(d=2, nf=12, fixed_t=(0.5,)):
    basis = tp.GaussianBasis(nf)
    y0, yT = torch.zeros(d, dtype=F64), torch.full((d,), 0.4, dtype=F64)
    return tp.from_endpoints(y0, yT, basis, 1.0, fixed_t=list(fixed_t))


def _targets(prior, explore_t, n, scale, seed):
    g = torch.Generator().manual_seed(seed)
    t = torch.as_tensor(explore_t, dtype=F64)
    return prior.mean_trajectory(t) + scale * torch.randn(n, t.numel(), prior.n_dof,
                                                          generator=g, dtype=F64)


def _dense_condition(prior, t, y, lam2):
    """Oracle: joint conditioning with a dense stacked observation matrix."""
    phi = prior.basis(torch.as_tensor(t, dtype=F64) / prior.duration)  # (P, Nf)
    d = prior.n_dof
    h = torch.cat([torch.kron(torch.eye(d, dtype=F64), p[None]) for p in phi])  # (Pd, n)
    s0 = prior.cov
    m0 = h @ s0 @ h.T
    s_star = torch.block_diag(*[lam2[p] * m0[p * d:(p + 1) * d, p * d:(p + 1) * d]
                                for p in range(len(phi))])
    gain = s0 @ h.T @ torch.linalg.inv(m0 + s_star)
    mean = prior.mean + gain @ (y.reshape(-1) - h @ prior.mean)
    return mean, s0 - gain @ h @ s0


def test_one_point_no_lambda_spread_reproduces_exact_conditioning_for_unseen_contexts():
    prior = _prior()
    ctx = ContextualProMP.fit_synthetic(prior, [0.3], degree=1, n_samples=50, sigma_lambda=0.0,
                                        generator=torch.Generator().manual_seed(0))
    y = _targets(prior, [0.3], 20, 0.5, seed=1)  # unseen, some far outside the training spread
    model, exact = ctx(y), ctx.exact(y)
    assert torch.allclose(model.mean, exact.mean, atol=1e-12)
    assert torch.allclose(model.cov, exact.cov, atol=1e-12)
    oracle_mean, oracle_cov = _dense_condition(prior, [0.3], y[3], [0.0])
    assert torch.allclose(exact.mean[3], oracle_mean, atol=1e-10)
    assert torch.allclose(exact.cov[3], oracle_cov, atol=1e-10)


@pytest.mark.parametrize("combine", ["exact", "product"])
def test_several_points_with_fixed_xi_and_alpha_one_reproduce_conditioning(combine):
    prior = _prior()
    t = [0.25, 0.8]
    ctx = ContextualProMP.fit_synthetic(prior, t, degree=1, n_samples=100, sigma_lambda=0.0,
                                        generator=torch.Generator().manual_seed(2),
                                        combine=combine)
    y = _targets(prior, t, 10, 0.3, seed=3)
    model, exact = ctx(y), ctx.exact(y)
    assert torch.allclose(model.mean, exact.mean, atol=1e-11)
    assert torch.allclose(model.cov, exact.cov, atol=1e-11)


def test_exact_combination_matches_dense_joint_conditioning_with_lambda():
    prior = _prior()
    t = [0.25, 0.8]
    ctx = ContextualProMP(prior, t, degree=1, combine="exact")
    y = _targets(prior, t, 1, 0.3, seed=4)
    xi = torch.tensor([[0.9, 0.7]], dtype=F64)
    got = ctx.exact(y, xi)
    mean, cov = _dense_condition(prior, t, y[0], 1.0 / xi[0] - 1.0)
    assert torch.allclose(got.mean[0], mean, atol=1e-10)
    assert torch.allclose(got.cov[0], cov, atol=1e-10)


def test_closed_form_fit_equals_the_papers_least_squares_on_materialised_data():
    prior = _prior()
    data = synthesize(prior, [0.25, 0.8], 300, 0.2, torch.Generator().manual_seed(5))
    ctx = ContextualProMP(prior, [0.25, 0.8], degree=3).fit_closed_form(data)
    mu_k, sigma_k = data.materialise()
    s_hat = polynomial_features(data.s, 3)
    k_w = (torch.linalg.pinv(s_hat) @ (mu_k - prior.mean)).T  # Eq. 12
    c = prior.cov + k_w @ torch.cov(s_hat.T) @ k_w.T
    lam = (torch.linalg.pinv(data.xi) @ (sigma_k - c).flatten(1)).reshape(2, *prior.cov.shape)
    assert torch.allclose(ctx.K_w, k_w, rtol=1e-8, atol=1e-10 * k_w.abs().max().item())
    assert torch.allclose(ctx.Lambda, lam, atol=1e-8 * lam.abs().max().item())


def test_synthetic_samples_match_sequential_product_of_eq9_posteriors():
    """The factored synthetic ProMPs equal the paper's literal procedure: condition on
    each point with Eq. 9 / Eq. 6, then combine with Eqs. 7-8."""
    prior = _prior()
    t = [0.25, 0.8]
    data = synthesize(prior, t, 4, 0.3, torch.Generator().manual_seed(6), combine="product")
    mu_k, sigma_k = data.materialise()
    y = prior.mean_trajectory(torch.tensor(t, dtype=F64)) + data.s
    for k in range(4):
        parts = [
            _dense_condition(prior, [t[p]], y[k, p], [1.0 / data.xi[k, p] - 1.0])
            for p in range(2)
        ]
        p1 = tp.ProMP(parts[0][0], parts[0][1], prior.basis, validate=False)
        p2 = tp.ProMP(parts[1][0], parts[1][1], prior.basis, validate=False)
        both = tp.product(p1, p2)
        assert torch.allclose(mu_k[k], both.mean, atol=1e-9)
        assert torch.allclose(sigma_k[k], both.cov, atol=1e-9)


def test_streaming_fit_equals_all_at_once_fit():
    prior = _prior()
    data = synthesize(prior, [0.25, 0.8], 500, 0.2, torch.Generator().manual_seed(7))
    whole = ContextualProMP(prior, [0.25, 0.8], 3).fit_closed_form(data, chunk_size=500)
    chunked = ContextualProMP(prior, [0.25, 0.8], 3).fit_closed_form(data, chunk_size=33)
    assert torch.allclose(whole.K_w, chunked.K_w, rtol=0, atol=1e-14)
    assert torch.allclose(whole.Lambda, chunked.Lambda, rtol=0,
                          atol=1e-10 * whole.Lambda.abs().max().item())


def test_autograd_fit_agrees_with_closed_form():
    prior = _prior()
    data = synthesize(prior, [0.25, 0.8], 100, 0.2, torch.Generator().manual_seed(8))
    closed = ContextualProMP(prior, [0.25, 0.8], 2).fit_closed_form(data)
    grad = ContextualProMP(prior, [0.25, 0.8], 2)
    losses = grad.fit_autograd(data, steps=30)
    assert losses[-1] < losses[0]
    assert torch.allclose(grad.K_w, closed.K_w, atol=1e-3 * closed.K_w.abs().max().item())
    assert torch.allclose(grad.Lambda, closed.Lambda, atol=1e-3 * closed.Lambda.abs().max().item())


def test_gradients_flow_from_trajectory_loss_to_upstream_context_network():
    prior = _prior()
    ctx = ContextualProMP.fit_synthetic(prior, [0.3, 0.7], 3, 100, 0.2,
                                        generator=torch.Generator().manual_seed(9),
                                        trainable=True)  # the fit trains too, asked for
    net = nn.Linear(3, 4, dtype=F64)
    obs = torch.randn(5, 3, dtype=F64, generator=torch.Generator().manual_seed(10))
    y = prior.mean_trajectory(ctx.explore_t) + 0.1 * net(obs).reshape(5, 2, 2)
    t = torch.linspace(0, 1, 30, dtype=F64)
    p = ctx(y)
    loss = (p.mean_trajectory(t) - 0.2).square().mean() + p.variance_trajectory(t).mean()
    loss.backward()
    assert net.weight.grad is not None and net.weight.grad.abs().sum() > 0
    assert ctx.K_w.grad is not None and ctx.Lambda.grad is not None
    # and the gradient is right: finite differences through the whole chain
    def f(w):
        y = prior.mean_trajectory(ctx.explore_t) + 0.1 * (obs @ w.T + net.bias).reshape(5, 2, 2)
        return ctx(y).mean_trajectory(t).square().sum()
    w = net.weight.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (w,), atol=1e-6)


def test_higher_degree_is_no_worse_on_held_out_contexts_with_fixed_xi():
    prior = _prior()
    t = [0.25, 0.8]
    y = _targets(prior, t, 200, 0.2, seed=11)
    errs = []
    for degree in (1, 2, 3):
        ctx = ContextualProMP.fit_synthetic(prior, t, degree, 500, 0.0,
                                            generator=torch.Generator().manual_seed(12))
        errs.append((ctx(y).mean - ctx.exact(y).mean).norm(dim=-1).max().item())
    assert max(errs) < 1e-9  # linear in s when xi is fixed: every degree is exact


def test_psd_repair_is_counted_and_every_covariance_is_psd():
    prior = _prior()
    ctx = ContextualProMP.fit_synthetic(prior, [0.25, 0.8], 3, 100, 0.5,
                                        generator=torch.Generator().manual_seed(13))
    y = _targets(prior, [0.25, 0.8], 50, 0.3, seed=14)
    # xi = 1 (hard via-points) is the edge of the trained range [0.8, 1], where the exact
    # covariance is singular and the linear-in-xi model overshoots past it
    xi = torch.ones(50, 2, dtype=F64)
    raw = ctx.cov_of(xi)
    needs = (torch.linalg.eigvalsh(raw).amin(-1) < -1e-10).sum().item()
    before = ctx.psd_repairs
    p = ctx(y, xi)
    assert needs > 0, "the scenario must actually leave the PSD cone"
    assert ctx.psd_repairs - before >= needs
    assert ctx.evaluations >= 50
    assert torch.linalg.eigvalsh(p.cov).amin() > -1e-10


@settings(max_examples=20, deadline=None)
@given(q=st.integers(1, 4), degree=st.integers(1, 3), n_points=st.integers(1, 3))
def test_shapes_broadcast_over_query_batches(q, degree, n_points):
    prior = _prior(nf=8)
    t = torch.linspace(0.1, 0.9, n_points, dtype=F64)
    ctx = ContextualProMP.fit_synthetic(prior, t, degree, 20, 0.1,
                                        generator=torch.Generator().manual_seed(q))
    y = _targets(prior, t, q, 0.1, seed=0).reshape(q, 1, n_points, 2).expand(q, 3, n_points, 2)
    p = ctx(y)
    assert p.batch_shape == (q, 3)
    assert ctx.K_w.shape == (16, n_points * degree * 2)
    assert torch.linalg.eigvalsh(p.cov).amin() > -1e-10


def test_state_dict_round_trip():
    prior = _prior()
    ctx = ContextualProMP.fit_synthetic(prior, [0.3], 2, 50, 0.2,
                                        generator=torch.Generator().manual_seed(15))
    other = ContextualProMP(prior, [0.3], 2)
    other.load_state_dict(ctx.state_dict())
    y = _targets(prior, [0.3], 3, 0.2, seed=16)
    assert torch.equal(other(y).mean, ctx(y).mean)
    assert torch.equal(other(y).cov, ctx(y).cov)


def test_float32_works():
    prior = _prior().to(torch.float32)
    ctx = ContextualProMP.fit_synthetic(prior, [0.3], 1, 50, 0.0,
                                        generator=torch.Generator().manual_seed(17))
    y = _targets(prior.to(F64), [0.3], 4, 0.2, seed=18).float()
    model, exact = ctx(y), ctx.exact(y)
    assert model.mean.dtype == torch.float32
    assert torch.allclose(model.mean, exact.mean, atol=1e-4)


def test_fit_demonstrations_recovers_the_exact_model_by_maximum_likelihood():
    # demonstrations drawn from exact conditioning (sigma_lambda = 0, one point): the
    # truth is in the model family, so the fit must reach at least its likelihood and
    # predict held-out mean trajectories close to it
    basis = tp.GaussianBasis(8)
    p0 = tp.from_endpoints([0.0, 0.0], [0.4, 0.4], basis, 0.01)
    prior = tp.ProMP(p0.mean, p0.cov, basis, noise_cov=torch.eye(2, dtype=F64) * 1e-4)
    truth = ContextualProMP.fit_synthetic(prior, [0.5], 1, 100, 0.0,
                                          generator=torch.Generator().manual_seed(19))
    t = torch.linspace(0, 1, 25, dtype=F64)
    y = _targets(prior, [0.5], 300, 0.2, seed=20)
    demos = truth.exact(y).sample(t=t, generator=torch.Generator().manual_seed(21))
    ctx = ContextualProMP(prior, [0.5], degree=1)
    losses = ctx.fit_demonstrations(y, demos, t, steps=20)
    assert losses[-1] <= -truth(y).log_prob(demos, t=t).mean().item() + 1e-9
    held = _targets(prior, [0.5], 100, 0.2, seed=22)
    offset = truth.exact(held).mean_trajectory(t) - prior.mean_trajectory(t)
    err = ctx(held).mean_trajectory(t) - truth.exact(held).mean_trajectory(t)
    assert (err.norm() / offset.norm()).item() < 0.06
    with pytest.raises(ValueError, match="same N"):
        ctx.fit_demonstrations(y[:5], demos[:4], t)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"explore_t": [1.5]}, "explore_t"),
        ({"degree": 0}, "degree"),
        ({"sigma_lambda": -0.1}, "sigma_lambda"),
        ({"n_samples": 1}, "n_samples"),
        ({"combine": "sum"}, "combine"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    args = {"explore_t": [0.3], "degree": 2, "n_samples": 20, "sigma_lambda": 0.1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ContextualProMP.fit_synthetic(_prior(), **args)


def test_bad_contexts_are_named():
    prior = _prior()
    ctx = ContextualProMP.fit_synthetic(prior, [0.3, 0.6], 1, 20, 0.1)
    with pytest.raises(ValueError, match="y must have shape"):
        ctx(torch.zeros(4, 3, 2, dtype=F64))
    with pytest.raises(ValueError, match="finite"):
        ctx(torch.full((1, 2, 2), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="xi"):
        ctx(torch.zeros(1, 2, 2, dtype=F64), xi=torch.full((1, 2), 1.5, dtype=F64))
    with pytest.raises(TypeError, match=r"y has dtype torch\.complex128"):
        ctx(torch.zeros(1, 2, 2, dtype=torch.complex128))
    with pytest.raises(TypeError, match=r"y has dtype torch\.float64"):
        ctx.float()(torch.zeros(1, 2, 2, dtype=F64))


def test_float32_and_integer_contexts_are_promoted_to_the_model_dtype():
    ctx = ContextualProMP.fit_synthetic(_prior(), [0.3, 0.6], 1, 20, 0.1,
                                        generator=torch.Generator().manual_seed(5))
    y = torch.randn(3, 2, 2, dtype=F64, generator=torch.Generator().manual_seed(6))
    y32, xi = y.float(), torch.tensor([1, 1])
    out = ctx(y32, xi)
    ref = ctx(y32.double(), xi.double())
    assert out.dtype == F64
    torch.testing.assert_close(out.mean, ref.mean, rtol=0, atol=0)
    torch.testing.assert_close(out.cov, ref.cov, rtol=0, atol=0)
    torch.testing.assert_close(ctx.exact(y32).mean, ctx.exact(y32.double()).mean, rtol=0, atol=0)


# ------------------------------------------------- intercept (beyond the paper)
def test_intercept_makes_the_one_point_covariance_exact_for_every_xi():
    # P = 1: Sigma^k = Sigma^0 - xi G H Sigma^0 is affine in xi, which the paper's
    # intercept-free Eq. 13 cannot represent once xi varies and the intercept can
    prior = _prior()
    y = _targets(prior, [0.3], 40, 0.2, seed=30)
    xi = 0.7 + 0.3 * torch.rand(40, 1, dtype=F64, generator=torch.Generator().manual_seed(31))
    errs = {}
    for intercept in (False, True):
        ctx = ContextualProMP.fit_synthetic(prior, [0.3], 1, 200, 0.6, intercept=intercept,
                                            generator=torch.Generator().manual_seed(32))
        want = ctx.exact(y, xi).cov
        errs[intercept] = ((ctx.cov_of(xi) - want).abs().amax() / want.abs().amax()).item()
    assert errs[True] < 1e-10
    assert errs[False] > 1e-3  # the paper's model is not exact here: the test can tell


def test_intercept_removes_the_psd_repairs_of_the_papers_model():
    prior = _prior()
    t = [0.25, 0.8]
    y = _targets(prior, t, 100, 0.3, seed=33)
    data = synthesize(prior, t, 400, 0.2, torch.Generator().manual_seed(34))
    xi = synthesize(prior, t, 100, 0.2, torch.Generator().manual_seed(35)).xi
    repairs = {}
    for intercept in (False, True):
        ctx = ContextualProMP(prior, t, 1, intercept=intercept).fit_closed_form(data)
        ctx(y, xi)
        repairs[intercept] = ctx.psd_repairs
    assert repairs[False] > 10 and repairs[True] == 0


def test_intercept_with_sigma_lambda_zero_still_reproduces_conditioning():
    # xi = 1 everywhere: the intercept column and xi are collinear (minimum-norm split)
    prior = _prior()
    ctx = ContextualProMP.fit_synthetic(prior, [0.25, 0.8], 1, 100, 0.0, intercept=True,
                                        generator=torch.Generator().manual_seed(36))
    y = _targets(prior, [0.25, 0.8], 20, 0.2, seed=37)
    model, exact = ctx(y), ctx.exact(y)
    torch.testing.assert_close(model.mean, exact.mean, rtol=0, atol=1e-12)
    torch.testing.assert_close(model.cov, exact.cov, rtol=0, atol=1e-12)


def test_intercept_state_dict_round_trip_and_lsq_autograd_agree_with_closed_form():
    prior = _prior()
    data = synthesize(prior, [0.25, 0.8], 100, 0.3, torch.Generator().manual_seed(38))
    closed = ContextualProMP(prior, [0.25, 0.8], 2, intercept=True).fit_closed_form(data)
    assert set(closed.state_dict()) >= {"K_w", "Lambda", "Lambda_0", "feature_cov"}
    assert "Lambda_0" not in ContextualProMP(prior, [0.25, 0.8], 2).state_dict()
    grad = ContextualProMP(prior, [0.25, 0.8], 2, intercept=True)
    grad.fit_autograd(data, steps=30)
    for name in ("K_w", "Lambda", "Lambda_0"):
        want = getattr(closed, name)
        assert torch.allclose(getattr(grad, name), want, atol=1e-4 * want.abs().max().item())
    other = ContextualProMP(prior, [0.25, 0.8], 2, intercept=True)
    other.load_state_dict(closed.state_dict())
    xi = data.xi[:5]
    assert torch.equal(other.cov_of(xi), closed.cov_of(xi))


# --------------------------------------------------------------- KL objective
def test_trajectory_kl_equals_the_dense_trajectory_space_kl():
    # oracle: both ProMPs as Gaussians over the stacked (T d) trajectory with noise
    from torch.distributions import MultivariateNormal, kl_divergence

    prior = _prior(nf=6)
    data = synthesize(prior, [0.3], 8, 0.3, torch.Generator().manual_seed(39))
    ctx = ContextualProMP(prior, [0.3], 1).fit_closed_form(data)
    t, noise_std = torch.linspace(0, 1, 9, dtype=F64), 0.05
    got = ctx.trajectory_kl(data, t, noise_std)
    phi = prior.basis(t)
    h = torch.kron(torch.eye(2, dtype=F64), phi)  # (T d, n), DoF-major stacking
    r = noise_std**2 * torch.eye(h.shape[0], dtype=F64)
    mean_k, cov_k = data.materialise()
    y = prior.mean_trajectory(ctx.explore_t) + data.s
    model = ctx(y, data.xi)
    want = kl_divergence(MultivariateNormal(mean_k @ h.T, h @ cov_k @ h.T + r),
                         MultivariateNormal(model.mean @ h.T, h @ model.cov @ h.T + r))
    torch.testing.assert_close(got, want, rtol=1e-8, atol=1e-10)


def test_kl_objective_returns_to_exact_conditioning_from_a_perturbed_start():
    prior = _prior(nf=8)
    data = synthesize(prior, [0.3], 60, 0.0, torch.Generator().manual_seed(40))
    closed = ContextualProMP(prior, [0.3], 1).fit_closed_form(data)
    held = synthesize(prior, [0.3], 30, 0.0, torch.Generator().manual_seed(42))
    assert closed.trajectory_kl(held).mean().item() < 1e-9  # the optimum is the closed form
    ctx = ContextualProMP(prior, [0.3], 1)
    ctx.load_state_dict(closed.state_dict())
    with torch.no_grad():
        ctx.K_w.mul_(1 + 1e-2 * torch.randn(ctx.K_w.shape, dtype=F64,
                                            generator=torch.Generator().manual_seed(41)))
    before = ctx.trajectory_kl(held).mean().item()
    ctx.fit_autograd(data, steps=20, objective="kl")
    assert before > 0.5 and ctx.trajectory_kl(held).mean().item() < 1e-5
    assert ((ctx.K_w - closed.K_w).abs().max() / closed.K_w.abs().max()).item() < 5e-3


def test_kl_objective_improves_on_the_closed_form_where_the_model_is_approximate():
    prior = _prior(nf=8)
    data = synthesize(prior, [0.3], 60, 0.4, torch.Generator().manual_seed(43))
    ctx = ContextualProMP(prior, [0.3], 1, intercept=True).fit_closed_form(data)
    start = ctx.trajectory_kl(data).mean().item()
    losses = ctx.fit_autograd(data, steps=5, objective="kl")
    assert losses[-1] < 0.9 * start
    torch.testing.assert_close(torch.tensor(losses[-1], dtype=F64),
                               ctx.trajectory_kl(data).mean(), rtol=1e-9, atol=0)


# ------------------------------------------------------- inputs and devices
def test_duplicate_exploration_times_and_boolean_degree_are_refused():
    prior = _prior()
    with pytest.raises(ValueError, match="distinct"):
        ContextualProMP.fit_synthetic(prior, [0.3, 0.3], 1, 20, 0.1)
    with pytest.raises(ValueError, match="degree"):
        ContextualProMP(prior, [0.3], degree=True)
    with pytest.raises(ValueError, match="objective"):
        ContextualProMP(prior, [0.3], 1).fit_autograd(
            synthesize(prior, [0.3], 10, 0.1), objective="mse")


def test_too_few_samples_for_the_features_warn():
    prior = _prior()
    data = synthesize(prior, [0.25, 0.8], 10, 0.1, torch.Generator().manual_seed(44))
    with pytest.warns(UserWarning, match="underdetermined"):
        ContextualProMP(prior, [0.25, 0.8], 3).fit_closed_form(data)  # 12 features


def test_data_for_another_model_is_refused():
    prior = _prior()
    data = synthesize(prior, [0.25, 0.8], 20, 0.1, combine="exact")
    with pytest.raises(ValueError, match="combined"):
        ContextualProMP(prior, [0.25, 0.8], 1).fit_closed_form(data)
    with pytest.raises(ValueError, match="exploration times"):
        ContextualProMP(prior, [0.25, 0.7], 1, combine="exact").fit_closed_form(data)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fit_and_evaluation_on_cuda_match_cpu():
    # sigma_lambda = 0 with two points makes the xi design rank-deficient, which CUDA's
    # least-squares driver cannot take: the fit must still match the CPU's
    prior = _prior()
    cuda = tp.ProMP(prior.mean.cuda(), prior.cov.cuda(), tp.GaussianBasis(12, device="cuda"))
    kw = dict(explore_t=[0.25, 0.8], degree=2, n_samples=50, sigma_lambda=0.0)
    cpu_ctx = ContextualProMP.fit_synthetic(prior, generator=torch.Generator().manual_seed(45),
                                            **kw)
    y = _targets(prior, [0.25, 0.8], 6, 0.2, seed=46)
    gpu_ctx = ContextualProMP(cuda, [0.25, 0.8], 2)
    gpu_ctx.load_state_dict({k: v.cuda() for k, v in cpu_ctx.state_dict().items()})
    fitted = ContextualProMP.fit_synthetic(cuda, **kw)
    p = fitted(y.cuda())
    assert p.mean.device.type == "cuda"
    torch.testing.assert_close(p.mean.cpu(), cpu_ctx(y).mean, rtol=0, atol=1e-9)
    torch.testing.assert_close(gpu_ctx(y.cuda()).cov.cpu(), cpu_ctx(y).cov, rtol=0, atol=1e-9)

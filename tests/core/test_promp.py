"""ProMP distribution: marginals, log_prob, sampling, weights, serialisation, dtypes."""

from __future__ import annotations

import functools

import pytest
import torch
from conftest import dense_condition, dense_H, random_promp, random_spd
from hypothesis import given
from hypothesis import strategies as st
from torch.distributions import MultivariateNormal

import torchpromp as tp

# these tests use the documented one-query form t (K,), y (K, m) on purpose; the
# warning it raises is tested in test_torch_conventions.py
pytestmark = pytest.mark.filterwarnings("ignore::torchpromp.promp.ViaPointShapeWarning")

F64 = torch.float64
TOL = dict(rtol=0, atol=1e-10)


_prior = functools.partial(random_promp, d=3, nf=6, noise=True)


def _posterior(p, gen):
    """A posterior in factored form (``cov_factor`` set)."""
    t = torch.tensor([0.4, 1.5], dtype=p.dtype)
    y = torch.randn(2, p.n_dof, generator=gen, dtype=F64).to(p.dtype)
    post = p.condition(y, t=t, cov=1e-3 * torch.eye(p.n_dof, dtype=p.dtype).expand(2, -1, -1))
    assert post.cov_factor is not None
    return post


# ------------------------------------------------------------------ marginals
@pytest.mark.parametrize("observe", ["position", "velocity", "state"])
@pytest.mark.parametrize("dofs", [None, [2], [2, 0]])
def test_marginals_match_dense_computation(gen, observe, dofs):
    p = _prior(gen)
    t = torch.linspace(0, 2, 9, dtype=F64)
    mean, cov = p.marginals(t, observe=observe, dofs=dofs)
    sel = list(range(3)) if dofs is None else dofs
    noise = p.noise_cov[sel][:, sel]
    H_all = dense_H(p.basis, t, 2.0, 3, observe, dofs).reshape(9, -1, 18)
    for k in range(9):
        H = H_all[k]
        expected = H @ p.cov @ H.mT
        m = len(sel)
        if observe == "position":
            expected = expected + noise
        elif observe == "state":
            expected[:m, :m] += noise
        torch.testing.assert_close(mean[k], H @ p.mean, **TOL)
        torch.testing.assert_close(cov[k], expected, **TOL)
    mean_nn, cov_nn = p.marginals(t, observe=observe, dofs=dofs, noise=False)
    torch.testing.assert_close(mean_nn, mean, rtol=0, atol=0)
    if observe != "velocity":
        assert not torch.allclose(cov_nn, cov)


def test_marginals_of_factored_posterior_match_its_dense_covariance(gen):
    p = _prior(gen, batch=(2,))
    post = _posterior(p, gen)
    t = torch.linspace(0, 2, 11, dtype=F64)
    H = dense_H(p.basis, t, 2.0, 3).reshape(11, 3, -1)
    mean, cov = post.marginals(t, noise=False)
    torch.testing.assert_close(mean, (H @ post.mean[:, None, :, None]).squeeze(-1), **TOL)
    torch.testing.assert_close(cov, H @ post.cov[:, None] @ H.mT, **TOL)


def test_mean_and_variance_trajectories_agree_with_marginals(gen):
    p = _prior(gen, batch=(2, 1))
    post = _posterior(p, gen)
    t = torch.linspace(0, 2, 7, dtype=F64)
    for q in (p, post):
        mean, cov = q.marginals(t)
        torch.testing.assert_close(q.mean_trajectory(t), mean, **TOL)
        torch.testing.assert_close(q.variance_trajectory(t), cov.diagonal(dim1=-2, dim2=-1),
                                   **TOL)
        torch.testing.assert_close(q.variance_trajectory(t, noise=False),
                                   q.marginals(t, noise=False)[1].diagonal(dim1=-2, dim2=-1),
                                   **TOL)


def test_a_shared_covariance_gets_the_batch_shape_of_the_means(gen):
    basis = tp.GaussianBasis(4)
    cov = random_spd(8, gen)
    p = tp.ProMP(torch.randn(5, 8, generator=gen, dtype=F64), cov, basis,
                 noise_cov=1e-2 * torch.eye(2, dtype=F64))
    t = torch.linspace(0, 1, 3, dtype=F64)
    mean, mc = p.marginals(t)
    assert mean.shape == (5, 3, 2) and mc.shape == (5, 3, 2, 2)
    assert p.variance_trajectory(t).shape == (5, 3, 2)
    one = tp.ProMP(p.mean[2], cov, basis, noise_cov=p.noise_cov)
    torch.testing.assert_close(mc[2], one.marginals(t)[1], rtol=0, atol=0)
    torch.testing.assert_close(p.variance_trajectory(t)[2], one.variance_trajectory(t), **TOL)


def test_trajectory_of_weights_matches_dense(gen):
    p = _prior(gen)
    w = torch.randn(4, 5, 18, generator=gen, dtype=F64)
    t = torch.linspace(0, 2, 6, dtype=F64)
    for observe in ("position", "velocity", "state"):
        H = dense_H(p.basis, t, 2.0, 3, observe)
        expected = (w @ H.mT).reshape(4, 5, 6, -1)
        torch.testing.assert_close(p.trajectory(w, t=t, observe=observe), expected, **TOL)


def test_velocities_are_time_derivatives_of_positions(gen):
    p = _prior(gen)
    w = torch.randn(18, generator=gen, dtype=F64)
    t = torch.linspace(0.1, 1.9, 10, dtype=F64)
    h = 1e-6
    fd = (p.trajectory(w, t=t + h) - p.trajectory(w, t=t - h)) / (2 * h)
    torch.testing.assert_close(p.trajectory(w, t=t, observe="velocity"), fd, rtol=0, atol=1e-6)


def test_batched_marginals_equal_per_element(gen):
    p = _prior(gen, batch=(3, 2))
    t = torch.linspace(0, 2, 5, dtype=F64)
    mean, cov = p.marginals(t, observe="state")
    for i in range(3):
        for j in range(2):
            mi, ci = p[i, j].marginals(t, observe="state")
            torch.testing.assert_close(mean[i, j], mi, **TOL)
            torch.testing.assert_close(cov[i, j], ci, **TOL)


# ------------------------------------------------------------------- log_prob
def _dense_log_prob(p, y, t):
    T, d = y.shape[-2:]
    H = dense_H(p.basis, t, float(p.duration), d)  # (T d, n)
    cov = H @ p.cov @ H.mT + torch.kron(torch.eye(T, dtype=F64), p.noise_cov)
    return MultivariateNormal(p.mean @ H.mT, cov).log_prob(y.flatten(-2))


def test_log_prob_matches_dense_multivariate_normal(gen):
    p = _prior(gen)
    t = torch.linspace(0, 2, 15, dtype=F64)
    y = p.sample((4,), t=t, generator=gen)
    torch.testing.assert_close(p.log_prob(y, t=t), _dense_log_prob(p, y, t), rtol=1e-12, atol=1e-9)


def test_log_prob_of_batched_and_factored_posteriors(gen):
    p = _prior(gen, batch=(2,))
    post = p.condition(torch.randn(3, 1, 2, 3, generator=gen, dtype=F64),
                       t=torch.tensor([0.5, 1.0], dtype=F64))  # hard: singular
    assert post.batch_shape == (3, 2)
    t = torch.linspace(0, 2, 8, dtype=F64)
    y = post.sample(t=t, generator=gen)
    got = post.log_prob(y, t=t)
    assert got.shape == (3, 2)
    for i in range(3):
        for j in range(2):
            # a hard-conditioned posterior is singular: the library jitters its Cholesky
            # factor at ~1e-13 relative, hence the looser tolerance
            torch.testing.assert_close(got[i, j], _dense_log_prob(post[i, j], y[i, j], t),
                                       rtol=1e-9, atol=1e-8)


def test_log_prob_broadcasts_a_sample_batch(gen):
    p = _prior(gen, batch=(3,))
    t = torch.linspace(0, 2, 5, dtype=F64)
    y = p.sample((4,), t=t, generator=gen)  # (S, B, T, d)
    got = p.log_prob(y, t=t)
    assert got.shape == (4, 3)
    for i in range(3):
        torch.testing.assert_close(got[:, i], _dense_log_prob(p[i], y[:, i], t), rtol=1e-12,
                                   atol=1e-9)


def test_a_fully_pinned_posterior_can_be_sampled_and_scored(gen):
    # d * K = n hard constraints: the posterior covariance is pure round-off (with
    # negative eigenvalues of order -eps), which must not defeat the Cholesky jitter
    basis = tp.GaussianBasis(3)
    p = tp.ProMP(torch.randn(6, generator=gen, dtype=F64), random_spd(6, gen), basis,
                 noise_cov=1e-2 * torch.eye(2, dtype=F64))
    t_fix = torch.tensor([0.0, 0.5, 1.0], dtype=F64)
    y_fix = torch.randn(3, 2, generator=gen, dtype=F64)
    post = p.condition(y_fix, t=t_fix)
    w = post.rsample_weights((5,), generator=gen)
    torch.testing.assert_close(post.trajectory(w, t=t_fix), y_fix.expand(5, 3, 2), rtol=0,
                               atol=1e-5)
    t = torch.linspace(0, 1, 4, dtype=F64)
    y = post.sample((2,), t=t, generator=gen)
    torch.testing.assert_close(post.log_prob(y, t=t), _dense_log_prob(post, y, t), rtol=1e-10,
                               atol=1e-8)


def test_jitter_for_a_singular_batch_element_leaves_the_others_alone(gen):
    basis = tp.GaussianBasis(3)
    p = tp.ProMP(torch.randn(6, generator=gen, dtype=F64), random_spd(6, gen), basis)
    t = torch.tensor([[0.0, 0.5, 1.0], [0.2, 0.2, 0.2]], dtype=F64)
    y = torch.randn(2, 3, 2, generator=gen, dtype=F64)
    cov = torch.stack([torch.zeros(3, 2, 2, dtype=F64),  # pinned: needs jitter
                       torch.eye(2, dtype=F64).expand(3, 2, 2)])  # comfortably SPD
    post = p.condition(y, t=t, cov=cov)
    batched = post.scale_tril
    torch.testing.assert_close(batched[1], torch.linalg.cholesky(post[1].cov), rtol=0,
                               atol=1e-15)
    torch.testing.assert_close(batched[0], post[0].scale_tril, rtol=0, atol=1e-15)


def test_log_prob_is_differentiable(gen):
    basis = tp.GaussianBasis(3)
    mu = torch.randn(6, generator=gen, dtype=F64, requires_grad=True)
    sigma = random_spd(6, gen).requires_grad_(True)
    t = torch.linspace(0, 1, 4, dtype=F64)
    y = torch.randn(4, 2, generator=gen, dtype=F64)

    def f(mu, sigma):
        p = tp.ProMP(mu, 0.5 * (sigma + sigma.mT), basis, noise_cov=0.1 * torch.eye(2, dtype=F64))
        return p.log_prob(y, t=t)

    assert torch.autograd.gradcheck(f, (mu, sigma), fast_mode=True)


# -------------------------------------------------------------------- samples
def test_sample_statistics_converge(gen):
    p = _prior(gen, d=2, nf=4)
    t = torch.linspace(0, 2, 4, dtype=F64)
    n_s = 40000
    y = p.sample((n_s,), t=t, generator=gen)
    assert y.shape == (n_s, 4, 2)
    H = dense_H(p.basis, t, 2.0, 2)
    cov = H @ p.cov @ H.mT + torch.kron(torch.eye(4, dtype=F64), p.noise_cov)
    flat = y.flatten(-2)
    emp_mean = flat.mean(0)
    emp_cov = torch.cov(flat.T)
    sd = cov.diagonal().sqrt()
    # 5 standard errors: mean se = sd / sqrt(N); cov se = sqrt(s_ii s_jj + s_ij^2) / sqrt(N)
    assert bool(((emp_mean - H @ p.mean).abs() <= 5 * sd / n_s**0.5).all())
    se_cov = ((sd[:, None] * sd[None]) ** 2 + cov**2).sqrt() / n_s**0.5
    assert bool(((emp_cov - cov).abs() <= 5 * se_cov).all())


def test_weight_samples_follow_the_weight_distribution(gen):
    p = _posterior(_prior(gen, d=2, nf=3), gen)
    n_s = 40000
    w = p.rsample_weights((n_s,), generator=gen)
    assert w.shape == (n_s, 6)
    sd = p.cov.diagonal().sqrt()
    assert bool(((w.mean(0) - p.mean).abs() <= 5 * sd / n_s**0.5).all())
    se = ((sd[:, None] * sd[None]) ** 2 + p.cov**2).sqrt() / n_s**0.5
    assert bool(((torch.cov(w.T) - p.cov).abs() <= 5 * se).all())


def test_generator_makes_sampling_reproducible(gen):
    p = _prior(gen, batch=(2,))
    t = torch.linspace(0, 2, 5, dtype=F64)
    a = p.sample((3,), t=t, generator=torch.Generator().manual_seed(7))
    b = p.sample((3,), t=t, generator=torch.Generator().manual_seed(7))
    c = p.sample((3,), t=t, generator=torch.Generator().manual_seed(8))
    assert a.shape == (3, 2, 5, 3)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)


def test_rsample_is_reparametrised(gen):
    p0 = _prior(gen, noise=False)
    mu = p0.mean.clone().requires_grad_(True)
    p = tp.ProMP(mu, p0.cov, p0.basis, duration=2.0)
    t = torch.linspace(0, 2, 5, dtype=F64)
    y = p.rsample((6,), t=t, generator=gen)
    y.sum().backward()
    # y = H (mu + L eps): d sum(y) / d mu = 6 * H^T 1
    H = dense_H(p.basis, t, 2.0, 3)
    torch.testing.assert_close(mu.grad, 6 * H.sum(0), **TOL)
    assert not p.sample((2,), t=t).requires_grad


@given(batch=st.sampled_from([(), (2,), (3, 1)]), sample=st.sampled_from([(), (1,), (2, 3)]),
       n_t=st.integers(1, 5))
def test_property_sample_shapes(batch, sample, n_t):
    p = _prior(torch.Generator().manual_seed(0), d=2, nf=3, batch=batch)
    t = torch.linspace(0, 2, n_t, dtype=F64)
    assert p.sample(sample, t=t).shape == (*sample, *batch, n_t, 2)
    assert p.rsample_weights(sample).shape == (*sample, *batch, 6)
    assert p.marginals(t)[1].shape == (*batch, n_t, 2, 2)


# ------------------------------------------------------------ weights / misc
def test_weight_distribution_is_the_weight_gaussian(gen):
    p = _prior(gen, batch=(2,))
    post = _posterior(p, gen)
    for q in (p, post):
        dist = q.weight_distribution
        assert isinstance(dist, MultivariateNormal)
        assert dist.batch_shape == q.batch_shape and dist.event_shape == (18,)
        torch.testing.assert_close(dist.mean, q.mean.expand(*q.batch_shape, 18), rtol=0, atol=0)
        torch.testing.assert_close(dist.covariance_matrix, q.cov, rtol=0, atol=1e-12)
    w = torch.randn(2, 18, generator=gen, dtype=F64)
    expected = torch.stack([MultivariateNormal(p.mean[i], p.cov[i]).log_prob(w[i])
                            for i in range(2)])
    torch.testing.assert_close(p.weight_distribution.log_prob(w), expected, **TOL)


def test_indexing_selects_batch_elements(gen):
    p = _prior(gen, batch=(3,))
    post = _posterior(p, gen)
    assert post[1].batch_shape == () and post[1:].batch_shape == (2,)
    torch.testing.assert_close(post[2].cov, post.cov[2], **TOL)
    torch.testing.assert_close(post[2].mean, post.mean[2], rtol=0, atol=0)


def test_properties_report_shapes(gen):
    p = _prior(gen, d=3, nf=6, batch=(4,))
    assert (p.n_dof, p.n_basis, p.n_weights) == (3, 6, 18)
    assert p.batch_shape == (4,) and p.dtype == F64 and p.device.type == "cpu"
    assert p.cov.shape == (4, 18, 18)
    # a shared covariance broadcasts against a batch of means
    q = tp.ProMP(torch.zeros(5, 18, dtype=F64), torch.eye(18, dtype=F64), p.basis)
    assert q.batch_shape == (5,) and q.cov.shape == (5, 18, 18)


# ------------------------------------------------------ state_dict / dtype / device
@pytest.mark.parametrize("factored", [False, True])
def test_state_dict_round_trip(gen, factored):
    p = _prior(gen, batch=(2,))
    if factored:
        p = _posterior(p, gen)
    state = p.state_dict()
    q = tp.ProMP.from_state_dict(state)
    assert (q.cov_factor is None) == (not factored)
    t = torch.linspace(0, 2, 6, dtype=F64)
    for a, b in zip(q.marginals(t), p.marginals(t), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(q.cov, p.cov, rtol=0, atol=0)
    # the torch way, into a module of the same structure, works too
    r = tp.ProMP.from_state_dict({k: torch.zeros_like(v) if k in ("mean",) else v
                                  for k, v in state.items()})
    r.load_state_dict(state)
    torch.testing.assert_close(r.mean, p.mean, rtol=0, atol=0)


def test_to_dtype_converts_every_buffer(gen):
    p = _posterior(_prior(gen), gen)
    t = torch.linspace(0, 2, 5, dtype=F64)
    mean64, cov64 = p.marginals(t)
    q = tp.ProMP.from_state_dict(p.state_dict()).to(torch.float32)
    assert q.dtype == torch.float32
    for name, buf in q.named_buffers():
        assert buf.dtype == torch.float32, name
    mean32, cov32 = q.marginals(t.float())
    assert mean32.dtype == torch.float32
    torch.testing.assert_close(mean32.double(), mean64, rtol=0, atol=1e-4)
    torch.testing.assert_close(cov32.double(), cov64, rtol=0, atol=1e-4)
    y = q.sample((2,), t=t.float())
    assert y.dtype == torch.float32 and torch.isfinite(q.log_prob(y, t=t.float())).all()


def test_converting_a_posterior_leaves_its_prior_alone(gen):
    p = _prior(gen)
    t = torch.linspace(0, 2, 5, dtype=F64)
    before = p.marginals(t)
    post = _posterior(p, gen)
    post.to(torch.float32)
    assert p.basis.centers.dtype == F64
    for a, b in zip(p.marginals(t), before, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(gen):
    p = _posterior(_prior(gen, batch=(2,)), gen)
    t = torch.linspace(0, 2, 6, dtype=F64)
    q = tp.ProMP.from_state_dict(p.state_dict()).to("cuda")
    assert q.device.type == "cuda"
    for a, b in zip(q.marginals(t.cuda()), p.marginals(t), strict=True):
        torch.testing.assert_close(a.cpu(), b, **TOL)
    y = p.sample((3,), t=t, generator=gen)
    torch.testing.assert_close(q.log_prob(y.cuda(), t=t.cuda()).cpu(), p.log_prob(y, t=t),
                               rtol=1e-9, atol=1e-8)
    g = torch.Generator(device="cuda").manual_seed(0)
    assert q.sample((2,), t=t.cuda(), generator=g).device.type == "cuda"


# ------------------------------------------------------------------ bad input
def _basis():
    return tp.GaussianBasis(3)


def _eye(n=6, dtype=F64):
    return torch.eye(n, dtype=dtype)


@pytest.mark.parametrize(
    "make,exc,match",
    [
        (lambda: tp.ProMP([0.0] * 6, _eye(), _basis()), TypeError, "mean"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=torch.long), _eye(), _basis()), TypeError,
         "mean"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye(), "basis"), TypeError, "basis"),
        (lambda: tp.ProMP(torch.zeros(7, dtype=F64), _eye(7), _basis()), ValueError,
         "n_basis"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye(5), _basis()), ValueError,
         "cov must have shape"),
        (lambda: tp.ProMP(torch.zeros(2, 6, dtype=F64), _eye().expand(3, 6, 6), _basis()),
         ValueError, "broadcast"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye() + torch.triu(_eye(), 1) * 0
                          + torch.diag(torch.ones(5, dtype=F64), 1), _basis()),
         ValueError, "cov must be symmetric"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), -_eye(), _basis()), ValueError,
         "cov must be positive semi-definite"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye() * float("nan"), _basis()),
         ValueError, "cov must be finite"),
        (lambda: tp.ProMP(torch.full((6,), float("inf"), dtype=F64), _eye(), _basis()),
         ValueError, "mean must be finite"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=torch.float32), _eye(), _basis()),
         TypeError, "cov has dtype torch.float64, which does not convert losslessly"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye().to("meta"), _basis()),
         ValueError, "cov is on"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye(), _basis(), duration=0.0),
         ValueError, "duration"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye(), _basis(), duration=float("nan")),
         ValueError, "duration"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye(), _basis(), noise_cov=_eye(3)),
         ValueError, "noise_cov must have shape"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye(), _basis(), noise_cov=-_eye(2)),
         ValueError, "noise_cov must be positive semi-definite"),
        (lambda: tp.ProMP(torch.zeros(6, dtype=F64), _eye(), _basis(),
                          cov_factor=torch.zeros(5, 1, dtype=F64)), ValueError, "cov_factor"),
    ],
)
def test_bad_constructor_arguments_raise_naming_them(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


@pytest.fixture
def prior(gen):
    return _prior(gen)


@pytest.mark.parametrize(
    "call,exc,match",
    [
        (lambda p: p.marginals(torch.tensor([2.5], dtype=F64)), ValueError, "t must lie in"),
        (lambda p: p.marginals(torch.tensor([-0.5], dtype=F64)), ValueError, "t must lie in"),
        (lambda p: p.marginals(torch.tensor([float("nan")], dtype=F64)), ValueError,
         "t must be finite"),
        (lambda p: p.float().marginals(torch.tensor([0.5], dtype=F64)), TypeError,
         "t has dtype torch.float64, which does not convert losslessly"),
        (lambda p: p.marginals(torch.tensor([0.5], dtype=F64), observe="jerk"), ValueError,
         "observe"),
        (lambda p: p.marginals(torch.tensor([0.5], dtype=F64), dofs=[5]), ValueError, "dofs"),
        (lambda p: p.sample(t=torch.tensor([3.0], dtype=F64)), ValueError, "t must lie in"),
        (lambda p: p.log_prob(torch.zeros(4, 2, dtype=F64), t=torch.linspace(0, 2, 4,
                                                                           dtype=F64)),
         ValueError, "y must have shape"),
        (lambda p: p.log_prob(torch.full((4, 3), float("nan"), dtype=F64),
                              t=torch.linspace(0, 2, 4, dtype=F64)),
         ValueError, "y must be finite"),
        (lambda p: p.trajectory(torch.zeros(17, dtype=F64), t=torch.zeros(1, dtype=F64)),
         ValueError, "weights"),
        (lambda p: p.float().trajectory(torch.zeros(18, dtype=F64), t=torch.zeros(1)), TypeError,
         "weights"),
    ],
)
def test_bad_method_arguments_raise_naming_them(prior, call, exc, match):
    with pytest.raises(exc, match=match):
        call(prior)


def test_log_prob_without_noise_raises(gen):
    p = _prior(gen, noise=False)
    with pytest.raises(ValueError, match="noise_cov"):
        p.log_prob(torch.zeros(3, 3, dtype=F64), t=torch.linspace(0, 2, 3, dtype=F64))


def test_dense_condition_oracle_is_itself_right(gen):
    # the oracle used throughout: one scalar observation of a 2-d Gaussian, by hand
    mu = torch.tensor([1.0, -1.0], dtype=F64)
    s = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=F64)
    H = torch.tensor([[1.0, 0.0]], dtype=F64)
    m, c = dense_condition(mu, s, H, torch.tensor([3.0], dtype=F64),
                           torch.tensor([[2.0]], dtype=F64))
    # gain = s[:, 0] / (2 + 2) = [0.5, 0.125]; innovation 2
    torch.testing.assert_close(m, torch.tensor([2.0, -0.75], dtype=F64), **TOL)
    torch.testing.assert_close(c, s - torch.outer(s[:, 0], s[:, 0]) / 4.0, **TOL)

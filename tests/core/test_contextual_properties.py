"""Property and adversarial tests of the contextual ProMP (Algorithm 3, Eqs. 9-15).

Oracles are independent of the code under test: dense block-diagonal observation
matrices built from the textbook basis formula, Gaussian conditioning of the dense
joint Gaussian, the paper's Eqs. 7-8 with explicit solves, numpy least squares on
materialised synthetic data, and sample statistics of the synthetic contexts.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from conftest import assert_psd, dense_condition, dense_H, eq78, random_spd
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

import torchpromp as tp
from torchpromp.contextual import ContextualProMP, polynomial_features, synthesize

F64 = torch.float64
T2 = [0.25, 0.8]


# ------------------------------------------------------------------ fixtures
def _prior(d=2, nf=8, var=1.0, fixed_t=(0.5,)):
    basis = tp.GaussianBasis(nf)
    y0, yT = torch.zeros(d, dtype=F64), torch.full((d,), 0.4, dtype=F64)
    return tp.from_endpoints(y0, yT, basis, var, fixed_t=list(fixed_t))


def _random_prior(d, nf, seed, duration=1.0):
    """A prior with a full, cross-DoF-correlated covariance (not a multiple of I)."""
    g = torch.Generator().manual_seed(seed)
    basis = tp.GaussianBasis(nf)
    n = d * nf
    return tp.ProMP(torch.randn(n, generator=g, dtype=F64), random_spd(n, g), basis,
                    duration=duration)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _H(prior, t):
    """Oracle observation matrix ``(P d, n)`` at times ``t``, row order (point, DoF)."""
    return dense_H(prior.basis, torch.as_tensor(t, dtype=F64), prior.duration.item(),
                   prior.n_dof)


def _m0(prior, t):
    """Oracle ``H_p Sigma^0 H_p^T`` per point ``(P, d, d)``."""
    d = prior.n_dof
    h = _H(prior, t)
    full = h @ prior.cov @ h.T
    return torch.stack([full[p * d:(p + 1) * d, p * d:(p + 1) * d] for p in range(len(t))])


def _targets(prior, t, shape, scale, seed):
    t = torch.as_tensor(t, dtype=F64)
    noise = torch.randn(*shape, t.numel(), prior.n_dof, generator=_gen(seed), dtype=F64)
    return prior.mean_trajectory(t) + scale * noise


def _oracle_exact(prior, t, y, lam2):
    """Joint conditioning on all points, ``S*_p = lam2_p H_p Sigma^0 H_p^T``."""
    m0 = _m0(prior, t)
    r = torch.block_diag(*[lam2[p] * m0[p] for p in range(len(t))])
    return dense_condition(prior.mean, prior.cov, _H(prior, t), y.reshape(-1), r)


def _oracle_product(prior, t, y, lam2):
    """The paper's literal procedure: condition independently on each point (dense
    oracle), then combine the posteriors pairwise with Eqs. 7-8."""
    m0 = _m0(prior, t)
    parts = [dense_condition(prior.mean, prior.cov, _H(prior, [t[p]]), y[p],
                             lam2[p] * m0[p] if lam2[p] > 0 else None)
             for p in range(len(t))]
    mean, cov = parts[0]
    for m, c in parts[1:]:
        mean, cov = eq78(mean, cov, m, c)
    return mean, cov


def _close(a, b, rel):
    scale = max(b.abs().max().item(), 1e-300)
    return bool(((a - b).abs().max() <= rel * scale).item())


# ----------------------------------------------------------- synthesize()
def test_synthetic_contexts_have_the_prior_marginal_covariance_and_xi_bounds():
    prior = _prior(d=2, nf=8)
    n = 20000
    sigma = 0.4
    data = synthesize(prior, T2, n, sigma, _gen(0))
    assert data.s.shape == (n, 2, 2) and data.xi.shape == (n, 2)
    m0 = _m0(prior, T2)
    tol = 6.0 / math.sqrt(n)
    white = []
    for p in range(2):
        chol = torch.linalg.cholesky(m0[p])
        w = torch.linalg.solve_triangular(chol, data.s[:, p].T, upper=False).T  # (N, d)
        white.append(w)
        assert w.mean(0).abs().max() < tol  # zero mean: s is an offset from the prior mean
        emp = w.T @ w / n
        assert (emp - torch.eye(2, dtype=F64)).abs().max() < tol * math.sqrt(2)
    # the points are drawn independently (Algorithm 3, line 2)
    assert (white[0].T @ white[1] / n).abs().max() < tol
    # xi = 1 / (1 + lambda^2), lambda ~ U[0, sigma]
    lo = 1.0 / (1.0 + sigma**2)
    assert bool(((data.xi >= lo - 1e-15) & (data.xi <= 1.0)).all())
    lam = (1.0 / data.xi - 1.0).clamp_min(0).sqrt() / sigma
    ks = stats.kstest(lam.flatten().numpy(), "uniform")
    assert ks.pvalue > 1e-4


def test_synthesize_is_reproducible_with_a_generator():
    prior = _prior()
    a = synthesize(prior, T2, 50, 0.2, _gen(3))
    b = synthesize(prior, T2, 50, 0.2, _gen(3))
    c = synthesize(prior, T2, 50, 0.2, _gen(4))
    assert torch.equal(a.s, b.s) and torch.equal(a.xi, b.xi)
    assert not torch.equal(a.s, c.s)
    fa = ContextualProMP.fit_synthetic(prior, T2, 2, 50, 0.2, generator=_gen(3))
    fb = ContextualProMP.fit_synthetic(prior, T2, 2, 50, 0.2, generator=_gen(3))
    assert torch.equal(fa.K_w, fb.K_w) and torch.equal(fa.Lambda, fb.Lambda)


def test_sigma_lambda_zero_gives_hard_via_points():
    data = synthesize(_prior(), T2, 20, 0.0, _gen(5))
    assert torch.equal(data.xi, torch.ones_like(data.xi))


@pytest.mark.parametrize("combine", ["exact", "product"])
def test_materialise_equals_dense_per_sample_oracle(combine):
    prior = _random_prior(d=2, nf=5, seed=6)
    t = [0.2, 0.55, 0.9]
    data = synthesize(prior, t, 6, 0.5, _gen(7), combine=combine)
    mu_k, sigma_k = data.materialise()
    y = prior.mean_trajectory(torch.tensor(t, dtype=F64)) + data.s
    oracle = _oracle_exact if combine == "exact" else _oracle_product
    for k in range(data.n_samples):
        mean, cov = oracle(prior, t, y[k], 1.0 / data.xi[k] - 1.0)
        assert _close(mu_k[k], mean, 1e-9)
        assert _close(sigma_k[k], cov, 1e-9)
    # a slice of samples is the same slice of the whole
    m2, c2 = data.materialise(slice(2, 5))
    assert torch.allclose(m2, mu_k[2:5], rtol=0, atol=1e-13)
    assert torch.allclose(c2, sigma_k[2:5], rtol=0, atol=1e-13)


def test_product_samples_equal_the_library_product_of_point_conditionings():
    """Second route for "product": ProMP.condition one point at a time, tp.product."""
    prior = _prior(nf=6)
    t = [0.2, 0.55, 0.9]
    data = synthesize(prior, t, 3, 0.4, _gen(8), combine="product")
    mu_k, sigma_k = data.materialise()
    y = prior.mean_trajectory(torch.tensor(t, dtype=F64)) + data.s
    m0 = _m0(prior, t)
    for k in range(3):
        lam2 = 1.0 / data.xi[k] - 1.0
        parts = [prior.condition(y[k, p:p + 1], t=torch.tensor([t[p]], dtype=F64),
                                 cov=(lam2[p] * m0[p])[None]) for p in range(3)]
        both = tp.product(tp.product(parts[0], parts[1]), parts[2])
        assert _close(mu_k[k], both.mean, 1e-8)
        assert _close(sigma_k[k], both.cov, 1e-8)


# ------------------------------------------------------- fit_closed_form()
def test_fit_closed_form_is_invariant_to_sample_order():
    prior = _prior()
    data = synthesize(prior, T2, 200, 0.3, _gen(9))
    perm = torch.randperm(200, generator=_gen(10))
    shuffled = dataclasses.replace(data, s=data.s[perm], xi=data.xi[perm])
    a = ContextualProMP(prior, T2, 3).fit_closed_form(data)
    b = ContextualProMP(prior, T2, 3).fit_closed_form(shuffled)
    assert _close(b.K_w, a.K_w, 1e-9)
    assert _close(b.Lambda, a.Lambda, 1e-8)
    assert _close(b.feature_cov, a.feature_cov, 1e-12)


@settings(max_examples=6, deadline=None)
@given(chunk=st.integers(1, 60))
def test_fit_closed_form_is_invariant_to_chunk_size(chunk):
    prior = _prior(nf=6)
    data = synthesize(prior, T2, 60, 0.3, _gen(11))
    whole = ContextualProMP(prior, T2, 2).fit_closed_form(data, chunk_size=10**6)
    part = ContextualProMP(prior, T2, 2).fit_closed_form(data, chunk_size=chunk)
    assert _close(part.K_w, whole.K_w, 1e-12)
    assert _close(part.Lambda, whole.Lambda, 1e-10)


@pytest.mark.parametrize("combine", ["exact", "product"])
def test_closed_form_equals_numpy_least_squares_on_materialised_data(combine):
    prior = _prior(nf=6)
    degree = 3
    data = synthesize(prior, T2, 300, 0.3, _gen(12), combine=combine)
    ctx = ContextualProMP(prior, T2, degree, combine=combine).fit_closed_form(data)
    mu_k, sigma_k = (x.numpy() for x in data.materialise())
    s = data.s.numpy()
    s_hat = np.concatenate([np.stack([s[:, p] ** a for a in range(1, degree + 1)], 1)
                            .reshape(len(s), -1) for p in range(2)], 1)
    mu0, sig0 = prior.mean.numpy(), prior.cov.numpy()
    k_w = np.linalg.lstsq(s_hat, mu_k - mu0, rcond=None)[0].T  # Eq. 12
    sig_s = np.cov(s_hat.T)
    assert _close(ctx.feature_cov, torch.from_numpy(sig_s), 1e-10)
    assert _close(ctx.K_w, torch.from_numpy(k_w), 1e-7)
    # the fitted mean map, the quantity users see, to tighter precision
    assert _close(ctx.mean_of(prior.mean_trajectory(ctx.explore_t) + data.s),
                  torch.from_numpy(mu0 + s_hat @ k_w.T), 1e-9)
    # Eq. 14 with the Sigma^0 fix, no intercept: vec(Sigma^k - Sigma^0 - K Sigma_s K^T)
    n = sig0.shape[0]
    rhs = (sigma_k - sig0 - k_w @ sig_s @ k_w.T).reshape(len(s), n * n)
    lam = np.linalg.lstsq(data.xi.numpy(), rhs, rcond=None)[0].reshape(2, n, n)
    assert _close(ctx.Lambda, torch.from_numpy(0.5 * (lam + lam.transpose(0, 2, 1))), 1e-7)


@settings(max_examples=10, deadline=None)
@given(d=st.integers(1, 3), nf=st.integers(3, 6), n_points=st.integers(1, 2),
       combine=st.sampled_from(["exact", "product"]), seed=st.integers(0, 2**16))
def test_fixed_xi_degree_one_reproduces_conditioning_of_a_correlated_prior(
        d, nf, n_points, combine, seed):
    """With a full (non-isotropic) Sigma^0 the gain is the Sigma-weighted right inverse,
    not the Moore-Penrose one (DESIGN.md section 4); the model must still be exact."""
    prior = _random_prior(d, nf, seed, duration=2.0)
    t = torch.linspace(0.3, 1.7, n_points, dtype=F64).tolist()
    ctx = ContextualProMP.fit_synthetic(prior, t, 1, 30, 0.0, generator=_gen(seed),
                                        combine=combine)
    y = _targets(prior, t, (3,), 1.0, seed + 1)
    out = ctx(y)
    oracle = _oracle_exact if combine == "exact" else _oracle_product
    for q in range(3):
        mean, cov = oracle(prior, t, y[q], torch.zeros(n_points, dtype=F64))
        assert _close(out.mean[q], mean, 1e-8)
        assert _close(out.cov[q], cov, 1e-8)


@pytest.mark.parametrize("nf", [8, 12])
def test_autograd_fit_reproduces_conditioning_where_the_model_is_exact(nf):
    """One more route to the exact-model oracle: sigma_lambda = 0, degree 1."""
    prior = _prior(nf=nf)
    data = synthesize(prior, T2, 50, 0.0, _gen(41))
    ctx = ContextualProMP(prior, T2, 1)
    ctx.fit_autograd(data, steps=4)
    y = _targets(prior, T2, (3,), 0.2, 42)
    out = ctx(y)
    for q in range(3):
        mean, cov = _oracle_product(prior, T2, y[q], torch.zeros(2, dtype=F64))
        assert _close(out.mean[q], mean, 1e-4)
        assert _close(out.cov[q], cov, 1e-4)


# ----------------------------------------------------------------- forward()
@pytest.fixture(scope="module")
def fitted():
    prior = _prior()
    return prior, ContextualProMP.fit_synthetic(prior, T2, 3, 200, 0.3, generator=_gen(13))


@settings(max_examples=10, deadline=None)
@given(q=st.lists(st.integers(0, 3), min_size=0, max_size=2))
def test_forward_batch_shapes_and_default_xi(fitted, q):
    prior, ctx = fitted
    y = _targets(prior, T2, tuple(q), 0.2, 14)
    p = ctx(y)
    assert p.batch_shape == tuple(q)
    assert p.mean.shape == (*q, 16) and p.cov.shape == (*q, 16, 16)
    ones = ctx(y, torch.ones(*q, 2, dtype=F64))
    assert torch.equal(p.mean, ones.mean) and torch.equal(p.cov, ones.cov)
    # a query batch is the batch of its single queries
    if p.batch_shape.numel() > 0:
        idx = tuple(0 for _ in q)
        one = ctx(y[idx])
        assert torch.allclose(one.mean, p.mean[idx], rtol=0, atol=1e-14)
        assert torch.allclose(one.cov, p.cov[idx], rtol=0, atol=1e-14)


def test_forward_broadcasts_one_xi_over_a_query_batch(fitted):
    prior, ctx = fitted
    y = _targets(prior, T2, (4,), 0.2, 15)
    xi = torch.tensor([0.95, 0.9], dtype=F64)
    p = ctx(y, xi)
    assert p.batch_shape == (4,)
    full = ctx(y, xi.expand(4, 2))
    assert torch.allclose(p.cov, full.cov, rtol=0, atol=1e-14)


def test_forward_broadcasts_one_context_over_a_xi_batch(fitted):
    prior, ctx = fitted
    y = _targets(prior, T2, (), 0.2, 16)
    xi = torch.tensor([[1.0, 1.0], [0.95, 0.9], [0.9, 0.97]], dtype=F64)
    p = ctx(y, xi)
    assert p.batch_shape == (3,)
    for q in range(3):
        assert torch.allclose(p.cov[q], ctx(y, xi[q]).cov, rtol=0, atol=1e-14)


def test_forward_broadcasts_context_and_xi_batches_together(fitted):
    prior, ctx = fitted
    y = _targets(prior, T2, (3, 1), 0.2, 17)
    xi = torch.full((4, 2), 0.95, dtype=F64)
    assert ctx(y, xi).batch_shape == (3, 4)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16), xi_lo=st.sampled_from([1e-3, 0.5, 0.9]))
def test_every_output_covariance_is_psd_and_counters_add_up(fitted, seed, xi_lo):
    prior, ctx = fitted
    y = _targets(prior, T2, (12,), 0.5, seed)
    xi = xi_lo + (1.0 - xi_lo) * torch.rand(12, 2, generator=_gen(seed), dtype=F64)
    raw = ctx.cov_of(xi).detach()
    lo = torch.linalg.eigvalsh(raw).amin(-1)
    scale = raw.diagonal(dim1=-2, dim2=-1).amax(-1)
    surely_bad = int((lo < -1e-8 * scale).sum())
    maybe_bad = int((lo < 1e-8 * scale).sum())
    reps, evals = ctx.psd_repairs, ctx.evaluations
    p = ctx(y, xi)
    assert ctx.evaluations - evals == 12
    assert surely_bad <= ctx.psd_repairs - reps <= maybe_bad
    assert_psd(p.cov, rtol=1e-10)
    # the mean does not depend on xi (Eq. 11)
    assert torch.equal(p.mean, ctx(y).mean)


def test_psd_repair_is_invariant_to_the_scale_of_the_prior():
    counts = []
    for var in (1.0, 1e-12):
        prior = _prior(var=var)
        ctx = ContextualProMP.fit_synthetic(prior, T2, 3, 100, 0.5, generator=_gen(18))
        y = prior.mean_trajectory(torch.tensor(T2, dtype=F64)).expand(20, 2, 2)
        p = ctx(y, torch.ones(20, 2, dtype=F64))
        counts.append(ctx.psd_repairs)
        assert_psd(p.cov, rtol=1e-10)
    assert counts[0] == counts[1] > 0


def test_gradients_wrt_y_and_xi_are_correct_where_no_repair_is_needed():
    prior = _prior(d=1, nf=5)
    t = [0.3, 0.75]
    ctx = ContextualProMP.fit_synthetic(prior, t, 2, 100, 0.3, generator=_gen(19))
    y = _targets(prior, t, (2,), 0.1, 20).requires_grad_(True)
    xi = torch.tensor([[0.95, 0.93], [0.97, 0.96]], dtype=F64, requires_grad=True)
    before = ctx.psd_repairs
    ctx(y, xi)
    assert ctx.psd_repairs == before, "the scenario must stay inside the PSD cone"

    def f(y, xi):
        p = ctx(y, xi)
        return p.mean, p.cov

    assert torch.autograd.gradcheck(f, (y, xi), atol=1e-7)
    assert ctx.psd_repairs == before


def test_dtype_conversion_follows_the_module():
    prior = _prior()
    ctx = ContextualProMP.fit_synthetic(prior, T2, 2, 50, 0.2, generator=_gen(21))
    y = _targets(prior, T2, (3,), 0.2, 22)
    ref = ctx(y)
    f32 = ctx.to(torch.float32)
    assert f32.K_w.dtype == f32.Lambda.dtype == f32.explore_t.dtype == torch.float32
    out = f32(y.float())
    assert out.mean.dtype == out.cov.dtype == torch.float32
    assert torch.allclose(out.mean.double(), ref.mean, atol=1e-5)
    assert f32.exact(y.float()).mean.dtype == torch.float32
    # converting the model never converts the prior it was built from
    assert prior.mean.dtype == prior.basis.centers.dtype == F64
    with pytest.raises(TypeError, match="y"):
        f32(y)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_model_matches_cpu():
    prior = _prior()
    ctx = ContextualProMP.fit_synthetic(prior, T2, 2, 80, 0.2, generator=_gen(23))
    y = _targets(prior, T2, (3,), 0.2, 24)
    xi = torch.full((3, 2), 0.95, dtype=F64)
    ref = ctx(y, xi)
    gpu = ctx.to("cuda")
    out = gpu(y.cuda(), xi.cuda())
    assert out.mean.device.type == "cuda"
    assert torch.allclose(out.mean.cpu(), ref.mean, atol=1e-10)
    assert torch.allclose(out.cov.cpu(), ref.cov, atol=1e-10)
    fit = ContextualProMP.fit_synthetic(prior.to("cuda"), T2, 2, 80, 0.2)
    assert fit.K_w.device.type == "cuda" and torch.isfinite(fit.Lambda).all()


def test_state_dict_round_trip_into_a_module_built_from_another_prior():
    prior = _prior()
    ctx = ContextualProMP.fit_synthetic(prior, T2, 2, 50, 0.2, generator=_gen(25))
    fresh = ContextualProMP(_prior(var=3.0, fixed_t=(0.4,)), T2, 2)
    fresh.load_state_dict(ctx.state_dict())
    y = _targets(prior, T2, (3,), 0.2, 26)
    xi = torch.full((3, 2), 0.9, dtype=F64)
    assert torch.equal(fresh(y, xi).mean, ctx(y, xi).mean)
    assert torch.equal(fresh(y, xi).cov, ctx(y, xi).cov)
    assert torch.allclose(fresh.exact(y, xi).cov, ctx.exact(y, xi).cov, rtol=0, atol=1e-14)


def test_loading_a_state_dict_leaves_the_callers_prior_alone():
    src = ContextualProMP.fit_synthetic(_prior(), T2, 2, 50, 0.2, generator=_gen(27))
    other = _prior(var=3.0, fixed_t=(0.4,))
    mean, cov = other.mean.clone(), other.cov.clone()
    fresh = ContextualProMP(other, T2, 2)
    fresh.load_state_dict(src.state_dict())
    assert torch.equal(other.mean, mean)
    assert torch.equal(other.cov, cov)


# ------------------------------------------------------------------- exact()
@pytest.mark.parametrize("combine", ["exact", "product"])
def test_exact_with_unit_xi_is_hard_conditioning(combine):
    prior = _random_prior(d=2, nf=5, seed=28)
    t = [0.2, 0.7]
    ctx = ContextualProMP(prior, t, 1, combine=combine)
    y = _targets(prior, t, (3,), 0.5, 29)
    got = ctx.exact(y)
    lib = prior.condition(y, t=torch.tensor(t, dtype=F64), method=combine)
    assert torch.allclose(got.mean, lib.mean, rtol=0, atol=1e-12)
    assert torch.allclose(got.cov, lib.cov, rtol=0, atol=1e-12)
    oracle = _oracle_exact if combine == "exact" else _oracle_product
    for q in range(3):
        mean, cov = oracle(prior, t, y[q], torch.zeros(2, dtype=F64))
        assert _close(got.mean[q], mean, 1e-8)
        assert _close(got.cov[q], cov, 1e-8)
        # hard via-points are met
        assert torch.allclose(prior.trajectory(got.mean[q], t=torch.tensor(t, dtype=F64)), y[q],
                              atol=1e-8)


@settings(max_examples=10, deadline=None)
@given(xi1=st.floats(0.05, 1.0), xi2=st.floats(0.05, 1.0),
       combine=st.sampled_from(["exact", "product"]))
def test_exact_with_soft_via_points_matches_dense_conditioning(xi1, xi2, combine):
    prior = _random_prior(d=2, nf=5, seed=30)
    t = [0.2, 0.7]
    ctx = ContextualProMP(prior, t, 1, combine=combine)
    y = _targets(prior, t, (2,), 0.5, 31)
    xi = torch.tensor([xi1, xi2], dtype=F64)
    got = ctx.exact(y, xi)  # one xi broadcast over the batch
    oracle = _oracle_exact if combine == "exact" else _oracle_product
    for q in range(2):
        mean, cov = oracle(prior, t, y[q], 1.0 / xi - 1.0)
        assert _close(got.mean[q], mean, 1e-8)
        assert _close(got.cov[q], cov, 1e-8)


def test_eq9_one_point_is_the_sigma_weighted_right_inverse():
    """P = 1: mu' = mu + xi G s, Sigma' = Sigma - xi G H Sigma (DESIGN.md section 4)."""
    prior = _random_prior(d=2, nf=5, seed=32)
    ctx = ContextualProMP(prior, [0.4], 1)
    y = _targets(prior, [0.4], (), 0.5, 33)
    h = _H(prior, [0.4])
    g = prior.cov @ h.T @ torch.linalg.inv(h @ prior.cov @ h.T)
    s = y.reshape(-1) - h @ prior.mean
    for xi in (1.0, 0.7, 0.2):
        got = ctx.exact(y, torch.tensor([xi], dtype=F64))
        assert _close(got.mean, prior.mean + xi * g @ s, 1e-9)
        assert _close(got.cov, prior.cov - xi * g @ h @ prior.cov, 1e-9)


# --------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def small():
    prior = _prior(nf=6)
    return prior, ContextualProMP.fit_synthetic(prior, T2, 2, 30, 0.2, generator=_gen(34))


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(("y", "xi", "exc", "match"), [
    (torch.zeros(3, 2, dtype=F64), None, ValueError, "y must have shape"),
    (torch.zeros(2, dtype=F64), None, ValueError, "y must have shape"),
    (torch.zeros(1, 3, 2, dtype=F64), None, ValueError, "y must have shape"),
    (torch.zeros(1, 2, 3, dtype=F64), None, ValueError, "y must have shape"),
    (torch.tensor([[[0.0, NAN], [0.0, 0.0]]], dtype=F64), None, ValueError, "y must be finite"),
    (torch.tensor([[[0.0, 0.0], [INF, 0.0]]], dtype=F64), None, ValueError, "y must be finite"),
    (torch.zeros(1, 2, 2, dtype=torch.complex128), None, TypeError, "y has dtype"),
    (torch.zeros(1, 2, 2, dtype=F64), torch.tensor([[1.0, NAN]], dtype=F64), ValueError, "xi"),
    (torch.zeros(1, 2, 2, dtype=F64), torch.tensor([[1.0, INF]], dtype=F64), ValueError, "xi"),
    (torch.zeros(1, 2, 2, dtype=F64), torch.tensor([[1.0, 0.0]], dtype=F64), ValueError, "xi"),
    (torch.zeros(1, 2, 2, dtype=F64), torch.tensor([[1.0, -0.5]], dtype=F64), ValueError, "xi"),
    (torch.zeros(1, 2, 2, dtype=F64), torch.tensor([[1.0, 1.0 + 1e-9]], dtype=F64),
     ValueError, "xi"),
    (torch.zeros(1, 2, 2, dtype=F64), torch.ones(1, 3, dtype=F64), ValueError, "xi must have"),
    (torch.zeros(1, 2, 2, dtype=F64), torch.tensor(1.0, dtype=F64), ValueError, "xi must have"),
    (torch.zeros(1, 2, 2, dtype=F64), torch.ones(1, 2, dtype=torch.complex64), TypeError, "xi"),
])
@pytest.mark.parametrize("method", ["forward", "exact"])
def test_bad_queries_raise_naming_the_argument(small, y, xi, exc, match, method):
    _, ctx = small
    call = ctx if method == "forward" else ctx.exact
    reps, evals = ctx.psd_repairs, ctx.evaluations
    with pytest.raises(exc, match=match):
        call(y, xi)
    assert (ctx.psd_repairs, ctx.evaluations) == (reps, evals)


@pytest.mark.parametrize("method", ["forward", "exact"])
def test_non_broadcasting_xi_batch_is_named(small, method):
    prior, ctx = small
    y = _targets(prior, T2, (3,), 0.1, 35)
    call = ctx if method == "forward" else ctx.exact
    with pytest.raises(ValueError, match="xi"):
        call(y, torch.full((5, 2), 0.9, dtype=F64))


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"explore_t": [1.0 + 1e-3]}, "explore_t"),
    ({"explore_t": [-1e-3]}, "explore_t"),
    ({"explore_t": [0.3, NAN]}, "explore_t"),
    ({"explore_t": [INF]}, "explore_t"),
    ({"explore_t": []}, "explore_t"),
    ({"degree": 0}, "degree"),
    ({"degree": -1}, "degree"),
    ({"degree": 2.0}, "degree"),
    ({"degree": "3"}, "degree"),
    ({"n_samples": 1}, "n_samples"),
    ({"n_samples": 0}, "n_samples"),
    ({"n_samples": 10.0}, "n_samples"),
    ({"sigma_lambda": -1e-9}, "sigma_lambda"),
    ({"sigma_lambda": NAN}, "sigma_lambda"),
    ({"sigma_lambda": INF}, "sigma_lambda"),
    ({"combine": "Product"}, "combine"),
    ({"chunk_size": 0}, "chunk_size"),
])
def test_bad_fit_arguments_raise_value_error_naming_the_argument(kwargs, match):
    args = {"explore_t": [0.3], "degree": 2, "n_samples": 20, "sigma_lambda": 0.1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ContextualProMP.fit_synthetic(_prior(nf=6), generator=_gen(36), **args)


def test_explore_t_at_the_ends_of_the_duration_is_accepted():
    prior = _random_prior(d=1, nf=5, seed=37, duration=2.0)
    ctx = ContextualProMP.fit_synthetic(prior, [0.0, 2.0], 1, 20, 0.0, generator=_gen(38))
    y = _targets(prior, [0.0, 2.0], (2,), 0.3, 39)
    assert torch.allclose(ctx(y).mean, ctx.exact(y).mean, atol=1e-9)


def test_polynomial_features_rejects_degree_zero():
    with pytest.raises(ValueError, match="degree"):
        polynomial_features(torch.zeros(2, 1, 2, dtype=F64), 0)


def test_polynomial_features_layout():
    s = torch.tensor([[[2.0, 3.0], [5.0, 7.0]]], dtype=F64)  # (1, P=2, d=2)
    got = polynomial_features(s, 3)
    want = torch.tensor([[2, 3, 4, 9, 8, 27, 5, 7, 25, 49, 125, 343]], dtype=F64)
    assert torch.equal(got, want)


def test_fit_closed_form_refuses_data_of_another_prior():
    data = synthesize(_prior(var=1.0), T2, 30, 0.1, _gen(40))
    model = ContextualProMP(_prior(var=4.0), T2, 1)
    with pytest.raises(ValueError, match="prior"):
        model.fit_closed_form(data)

"""Product of ProMPs (paper Eqs. 7-8): ``tp.product`` and ``condition(method="product")``."""

from __future__ import annotations

import functools

import mpmath
import pytest
import torch
from conftest import (
    assert_psd,
    block_diag,
    dense_condition,
    dense_H,
    eq78,
    random_promp,
    random_spd,
)
from hypothesis import given
from hypothesis import strategies as st

import torchpromp as tp

# these tests use the documented one-query form t (K,), y (K, m) on purpose; the
# warning it raises is tested in test_torch_conventions.py
pytestmark = pytest.mark.filterwarnings("ignore::torchpromp.promp.ViaPointShapeWarning")

F64 = torch.float64
TOL = dict(rtol=0, atol=1e-10)
EPS = torch.finfo(F64).eps


def _pair(gen, n=8, nf=4, batch1=(), batch2=()):
    basis = tp.GaussianBasis(nf)
    p1 = tp.ProMP(torch.randn(*batch1, n, generator=gen, dtype=F64),
                  random_spd(n, gen, batch=batch1), basis)
    p2 = tp.ProMP(torch.randn(*batch2, n, generator=gen, dtype=F64),
                  random_spd(n, gen, batch=batch2, scale=0.3), basis)
    return p1, p2


_prior = functools.partial(random_promp, d=2, nf=6, duration=1.0, margin=0.1)


# ----------------------------------------------------------- high precision
def _mp(a: torch.Tensor) -> mpmath.matrix:
    a = a if a.ndim == 2 else a.unsqueeze(-1)
    return mpmath.matrix(a.tolist())  # exact: every float64 is an mpf


def _torch(a: mpmath.matrix) -> torch.Tensor:
    return torch.tensor([[float(a[i, j]) for j in range(a.cols)] for i in range(a.rows)],
                        dtype=F64)


def _mp_solve(a, b):
    cols = [mpmath.lu_solve(a, b[:, j]) for j in range(b.cols)]
    out = mpmath.matrix(a.rows, b.cols)
    for j, c in enumerate(cols):
        for i in range(a.rows):
            out[i, j] = c[i]
    return out


def _mp_eq78(m1, s1, m2, s2):
    s = s1 + s2
    return s2 * _mp_solve(s, m1) + s1 * _mp_solve(s, m2), s1 * _mp_solve(s, s2)


def _mp_condition(m, s, H, y, R):
    g = s * H.T
    a = H * s * H.T + R
    return m + g * _mp_solve(a, y - H * m), s - g * _mp_solve(a, g.T)


# ------------------------------------------------------------------ product
def test_product_matches_eqs_7_8(gen):
    p1, p2 = _pair(gen)
    r = tp.product(p1, p2)
    mean, cov = eq78(p1.mean, p1.cov, p2.mean, p2.cov)
    torch.testing.assert_close(r.mean, mean, **TOL)
    torch.testing.assert_close(r.cov, cov, **TOL)


def test_product_equals_the_normalised_density_product(gen):
    # independent of Eqs. 7-8: precisions add, information vectors add
    p1, p2 = _pair(gen)
    r = tp.product(p1, p2)
    l1, l2 = torch.linalg.inv(p1.cov), torch.linalg.inv(p2.cov)
    cov = torch.linalg.inv(l1 + l2)
    torch.testing.assert_close(r.cov, cov, **TOL)
    torch.testing.assert_close(r.mean, cov @ (l1 @ p1.mean + l2 @ p2.mean), **TOL)


def test_product_is_commutative_and_psd(gen):
    p1, p2 = _pair(gen)
    a, b = tp.product(p1, p2), tp.product(p2, p1)
    torch.testing.assert_close(a.mean, b.mean, **TOL)
    torch.testing.assert_close(a.cov, b.cov, **TOL)
    torch.testing.assert_close(a.cov, a.cov.mT, rtol=0, atol=0)
    assert_psd(a.cov)


def test_product_broadcasts_batches_like_the_per_element_loop(gen):
    p1, p2 = _pair(gen, batch1=(3, 1), batch2=(2,))
    r = tp.product(p1, p2)
    assert r.batch_shape == (3, 2)
    for i in range(3):
        for j in range(2):
            one = tp.product(p1[i, 0], p2[j])
            torch.testing.assert_close(r[i, j].mean, one.mean, **TOL)
            torch.testing.assert_close(r[i, j].cov, one.cov, **TOL)


@given(batch1=st.sampled_from([(), (2,), (3, 1)]), batch2=st.sampled_from([(), (1,), (2,)]),
       scale=st.sampled_from([1e-6, 1e-2, 1.0, 1e3]), seed=st.integers(0, 2**16))
def test_property_product_shapes_psd_and_precision_sum(batch1, batch2, scale, seed):
    gen = torch.Generator().manual_seed(seed)
    basis = tp.GaussianBasis(3)
    p1 = tp.ProMP(torch.randn(*batch1, 6, generator=gen, dtype=F64),
                  random_spd(6, gen, batch=batch1), basis)
    p2 = tp.ProMP(torch.randn(*batch2, 6, generator=gen, dtype=F64),
                  random_spd(6, gen, batch=batch2, scale=scale), basis)
    r = tp.product(p1, p2)
    assert r.batch_shape == torch.broadcast_shapes(batch1, batch2)
    assert_psd(r.cov, rtol=1e-12)
    l1, l2 = torch.linalg.inv(p1.cov), torch.linalg.inv(p2.cov)
    cov = torch.linalg.inv(l1 + l2)
    mean = (cov @ (l1 @ p1.mean.unsqueeze(-1) + l2 @ p2.mean.unsqueeze(-1))).squeeze(-1)
    big = max(1.0, scale)
    torch.testing.assert_close(r.cov, cov, rtol=1e-9, atol=1e-12 * big)
    torch.testing.assert_close(r.mean, mean, rtol=1e-9, atol=1e-10 * big)


def test_product_of_a_gaussian_with_itself_halves_the_covariance(gen):
    p = _prior(gen)
    # a hard-conditioned posterior: singular covariance, so Sigma_1 + Sigma_2 is singular
    post = p.condition(torch.randn(2, 2, generator=gen, dtype=F64),
                       t=torch.tensor([0.2, 0.8], dtype=F64))
    for q in (p, post):
        r = tp.product(q, q)
        assert bool(torch.isfinite(r.cov).all()) and bool(torch.isfinite(r.mean).all())
        torch.testing.assert_close(r.mean, q.mean, rtol=0, atol=1e-9)
        torch.testing.assert_close(r.cov, 0.5 * q.cov, rtol=0, atol=1e-9)
        assert_psd(r.cov, rtol=1e-9)


@pytest.mark.parametrize("rel_var", [1e-8, 1e-12, 0.0])
def test_product_is_stable_for_nearly_singular_covariances(gen, rel_var):
    """Two tight (or hard) via-point posteriors at different times: each covariance is
    (nearly) singular; the product must be finite, PSD, and match 60-digit arithmetic
    on the very same float64 inputs."""
    p = _prior(gen)
    mpmath.mp.dps = 60
    posts = []
    for t in (0.25, 0.7):
        tt = torch.tensor([t], dtype=F64)
        y = torch.randn(1, 2, generator=gen, dtype=F64)
        c = rel_var * p.marginals(tt, noise=False)[1]
        q = p.condition(y, t=tt, cov=c if rel_var > 0 else None)
        posts.append(tp.ProMP(q.mean, q.cov, p.basis, validate=False))  # dense inputs
    p1, p2 = posts
    assert torch.linalg.eigvalsh(p1.cov).min() < 1e-7  # nearly singular indeed
    r = tp.product(p1, p2)
    m, c = _mp_eq78(_mp(p1.mean), _mp(p1.cov), _mp(p2.mean), _mp(p2.cov))
    assert bool(torch.isfinite(r.mean).all()) and bool(torch.isfinite(r.cov).all())
    torch.testing.assert_close(r.mean, _torch(m).squeeze(-1), rtol=0, atol=1e-10)
    torch.testing.assert_close(r.cov, _torch(c), rtol=0, atol=1e-12)
    assert_psd(r.cov, rtol=1e-12, scale=1.0)


def test_product_singular_in_a_shared_direction_is_as_accurate_as_its_conditioning(gen):
    """Both posteriors tight at the same time: Sigma_1 + Sigma_2 is nearly singular.
    The covariance is still accurate; the mean can only be as accurate as
    ``eps * cond(Sigma_1 + Sigma_2)`` allows for dense float64 inputs."""
    p = _prior(gen)
    mpmath.mp.dps = 60
    tt = torch.tensor([0.4], dtype=F64)
    c = 1e-10 * p.marginals(tt, noise=False)[1]
    posts = [p.condition(torch.randn(1, 2, generator=gen, dtype=F64), t=tt, cov=c)
             for _ in range(2)]
    p1, p2 = (tp.ProMP(q.mean, q.cov, p.basis, validate=False) for q in posts)
    r = tp.product(p1, p2)
    m, cv = _mp_eq78(_mp(p1.mean), _mp(p1.cov), _mp(p2.mean), _mp(p2.cov))
    assert bool(torch.isfinite(r.mean).all()) and bool(torch.isfinite(r.cov).all())
    torch.testing.assert_close(r.cov, _torch(cv), rtol=0, atol=1e-12)
    assert_psd(r.cov, rtol=1e-12, scale=1.0)
    cond = torch.linalg.cond(p1.cov + p2.cov)
    err = (r.mean - _torch(m).squeeze(-1)).abs().max()
    assert err <= 100 * EPS * cond * p1.mean.abs().max()


# -------------------------------------------------------- method="product"
def _fold(posts, start=None):
    """Eqs. 7-8 applied pairwise, left to right (Algorithm 2 with ``start``)."""
    acc = start if start is not None else posts[0]
    for q in posts[0 if start is not None else 1:]:
        acc = eq78(*acc, *q)
    return acc


def _independent(p, t, y, cov, observe="position", dofs=None):
    out = []
    for k in range(t.shape[0]):
        H = dense_H(p.basis, t[k:k + 1], float(p.duration), p.n_dof, observe, dofs)
        R = None if cov is None else cov[k]
        out.append(dense_condition(p.mean, p.cov, H, y[k], R))
    return out


@pytest.mark.parametrize("include_prior", [False, True])
@pytest.mark.parametrize(
    "observe,dofs,noisy,k",
    [
        ("position", None, True, 2),
        ("position", None, True, 3),
        ("position", None, False, 3),
        ("velocity", None, True, 2),
        ("state", None, True, 2),
        ("position", [1], False, 3),
    ],
)
def test_product_conditioning_matches_pairwise_fold_of_eqs_7_8(gen, observe, dofs, noisy, k,
                                                               include_prior):
    p = _prior(gen)
    m = (2 if dofs is None else len(dofs)) * (2 if observe == "state" else 1)
    t = torch.tensor([0.1, 0.5, 0.9][:k], dtype=F64)
    y = torch.randn(k, m, generator=gen, dtype=F64)
    cov = random_spd(m, gen, batch=(k,), scale=1e-2) if noisy else None
    got = p.condition(y, t=t, cov=cov, method="product", observe=observe, dofs=dofs,
                      include_prior=include_prior)
    posts = _independent(p, t, y, cov, observe, dofs)
    mean, sigma = _fold(posts, (p.mean, p.cov) if include_prior else None)
    tol = TOL if noisy else dict(rtol=0, atol=1e-8)  # hard: the oracle's fold is less exact
    torch.testing.assert_close(got.mean, mean, **tol)
    torch.testing.assert_close(got.cov, sigma, **tol)


def test_single_point_product_equals_exact(gen):
    p = _prior(gen)
    t, y = torch.tensor([0.3], dtype=F64), torch.randn(1, 2, generator=gen, dtype=F64)
    a, b = p.condition(y, t=t, method="product"), p.condition(y, t=t)
    torch.testing.assert_close(a.mean, b.mean, **TOL)
    torch.testing.assert_close(a.cov, b.cov, **TOL)


def test_product_conditioning_is_overconfident_compared_with_exact(gen):
    # it counts the prior once per point: exact - product is PSD, and strictly larger
    p = _prior(gen)
    t = torch.tensor([0.2, 0.6, 0.95], dtype=F64)
    y = torch.randn(3, 2, generator=gen, dtype=F64)
    cov = random_spd(2, gen, batch=(3,), scale=1e-1)
    exact, prod = p.condition(y, t=t, cov=cov), p.condition(y, t=t, cov=cov, method="product")
    assert_psd(exact.cov - prod.cov, rtol=1e-10, scale=1.0)
    assert float(torch.linalg.eigvalsh(exact.cov - prod.cov).max()) > 1e-3


def test_product_conditioning_is_accurate_for_tight_via_points(gen):
    """Tight via-points (S* = 1e-12 Phi^T Sigma Phi): compare with the whole paper
    recipe (independent conditioning, then Eqs. 7-8) in 60-digit arithmetic."""
    p = _prior(gen)
    mpmath.mp.dps = 60
    t = torch.tensor([0.15, 0.5, 0.85], dtype=F64)
    y = torch.randn(3, 2, generator=gen, dtype=F64)
    cov = 1e-12 * p.marginals(t, noise=False)[1]
    got = p.condition(y, t=t, cov=cov, method="product")
    acc = None
    for k in range(3):
        H = _mp(dense_H(p.basis, t[k:k + 1], 1.0, 2))
        post = _mp_condition(_mp(p.mean), _mp(p.cov), H, _mp(y[k]), _mp(cov[k]))
        acc = post if acc is None else _mp_eq78(*acc, *post)
    torch.testing.assert_close(got.mean, _torch(acc[0]).squeeze(-1), rtol=0, atol=1e-10)
    torch.testing.assert_close(got.cov, _torch(acc[1]), rtol=0, atol=1e-12)
    # and the via-points are hit to the precision they were asked for
    torch.testing.assert_close(got.mean_trajectory(t), y, rtol=0, atol=1e-10)


def test_batched_product_conditioning_equals_per_element(gen):
    p = _prior(gen)
    t = torch.rand(4, 3, generator=gen, dtype=F64)
    y = torch.randn(4, 3, 2, generator=gen, dtype=F64)
    cov = random_spd(2, gen, batch=(4, 3), scale=1e-2)
    got = p.condition(y, t=t, cov=cov, method="product")
    for q in range(4):
        one = p.condition(y[q], t=t[q], cov=cov[q], method="product")
        torch.testing.assert_close(got[q].mean, one.mean, **TOL)
        torch.testing.assert_close(got[q].cov, one.cov, **TOL)
        mean, sigma = _fold(_independent(p, t[q], y[q], cov[q]))
        torch.testing.assert_close(got[q].mean, mean, **TOL)
        torch.testing.assert_close(got[q].cov, sigma, **TOL)


@given(k=st.integers(1, 4), include_prior=st.booleans(), seed=st.integers(0, 2**16))
def test_property_product_conditioning_psd_and_shrinks(k, include_prior, seed):
    gen = torch.Generator().manual_seed(seed)
    p = _prior(gen, nf=8)
    t = (torch.arange(k, dtype=F64) + torch.rand(k, generator=gen, dtype=F64)) / k
    y = torch.randn(k, 2, generator=gen, dtype=F64)
    cov = random_spd(2, gen, batch=(k,), scale=1e-2)
    got = p.condition(y, t=t, cov=cov, method="product", include_prior=include_prior)
    assert got.cov.shape == (16, 16)
    assert_psd(got.cov, rtol=1e-12, scale=1.0)
    assert bool((got.cov.diagonal() <= p.cov.diagonal() / (k + include_prior) + 1e-12).all())


# ---------------------------------------------------------------- gradients
def test_gradcheck_product(gen):
    basis = tp.GaussianBasis(3)
    m1 = torch.randn(6, generator=gen, dtype=F64, requires_grad=True)
    s1 = random_spd(6, gen).requires_grad_(True)
    s2 = random_spd(6, gen, scale=0.2).requires_grad_(True)
    m2 = torch.randn(6, generator=gen, dtype=F64)

    def f(m1, s1, s2):
        a = tp.ProMP(m1, 0.5 * (s1 + s1.mT), basis)
        b = tp.ProMP(m2, 0.5 * (s2 + s2.mT), basis)
        r = tp.product(a, b)
        return r.mean, r.cov

    assert torch.autograd.gradcheck(f, (m1, s1, s2), fast_mode=True)


def test_gradcheck_product_conditioning(gen):
    basis = tp.GaussianBasis(4)
    mu = torch.randn(8, generator=gen, dtype=F64, requires_grad=True)
    sigma = random_spd(8, gen).requires_grad_(True)
    y = torch.randn(2, 2, generator=gen, dtype=F64, requires_grad=True)
    c = random_spd(2, gen, batch=(2,), scale=1e-1).requires_grad_(True)
    t = torch.tensor([0.3, 0.8], dtype=F64)

    def f(mu, sigma, y, c):
        p = tp.ProMP(mu, 0.5 * (sigma + sigma.mT), basis)
        r = p.condition(y, t=t, cov=0.5 * (c + c.mT), method="product", include_prior=True)
        return r.mean, r.cov

    assert torch.autograd.gradcheck(f, (mu, sigma, y, c), fast_mode=True)


# ---------------------------------------------------------------- dtypes
def test_float32_product_is_finite_and_close(gen):
    p1, p2 = _pair(gen)
    r64 = tp.product(p1, p2)
    b = tp.GaussianBasis(4)
    q1 = tp.ProMP(p1.mean.float(), p1.cov.float(), b)
    q2 = tp.ProMP(p2.mean.float(), p2.cov.float(), b)
    r32 = tp.product(q1, q2)
    assert r32.dtype == torch.float32
    torch.testing.assert_close(r32.mean.double(), r64.mean, rtol=0, atol=1e-4)
    torch.testing.assert_close(r32.cov.double(), r64.cov, rtol=0, atol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_product_matches_cpu(gen):
    p1, p2 = _pair(gen, batch1=(2,))
    r = tp.product(p1, p2)
    b = tp.GaussianBasis(4, device="cuda")
    q1 = tp.ProMP(p1.mean.cuda(), p1.cov.cuda(), b)
    q2 = tp.ProMP(p2.mean.cuda(), p2.cov.cuda(), b)
    g = tp.product(q1, q2)
    torch.testing.assert_close(g.mean.cpu(), r.mean, **TOL)
    torch.testing.assert_close(g.cov.cpu(), r.cov, **TOL)


# ---------------------------------------------------------------- bad input
def test_product_rejects_incompatible_promps(gen):
    p1, p2 = _pair(gen)
    other = tp.ProMP(torch.zeros(10, dtype=F64), torch.eye(10, dtype=F64), tp.GaussianBasis(5))
    with pytest.raises(ValueError, match="basis size"):
        tp.product(p1, other)
    shifted = tp.ProMP(p2.mean, p2.cov, tp.GaussianBasis(4, margin=0.2))
    with pytest.raises(ValueError, match="share the basis"):
        tp.product(p1, shifted)
    longer = tp.ProMP(p2.mean, p2.cov, tp.GaussianBasis(4), duration=2.0)
    with pytest.raises(ValueError, match="duration"):
        tp.product(p1, longer)
    single = tp.ProMP(p2.mean.float(), p2.cov.float(), tp.GaussianBasis(4))
    with pytest.raises(TypeError, match="dtype"):
        tp.product(p1, single)
    meta = tp.ProMP(p2.mean.to("meta"), p2.cov.to("meta"), tp.GaussianBasis(4), validate=False)
    with pytest.raises(ValueError, match="meta"):
        tp.product(p1, meta)
    with pytest.raises(TypeError, match="must be ProMPs"):
        tp.product(p1, (p2.mean, p2.cov))


def test_block_diag_oracle_is_itself_right():
    blocks = torch.arange(8, dtype=F64).reshape(2, 2, 2)
    expected = torch.tensor([[0, 1, 0, 0], [2, 3, 0, 0], [0, 0, 4, 5], [0, 0, 6, 7]], dtype=F64)
    torch.testing.assert_close(block_diag(blocks), expected, rtol=0, atol=0)

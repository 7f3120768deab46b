"""ProMP.fit from demonstrations (paper Section II-A) against explicit least squares."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import dense_H, ref_phi

import torchpromp as tp

F64 = torch.float64


def _demos_from_weights(basis, w, t, duration):
    H = dense_H(basis, t, duration, w.shape[-1] // basis.n_basis)  # (T d, n)
    return (w @ H.mT).reshape(w.shape[0], t.numel(), -1)


def test_recovers_known_weights_from_noise_free_demos(gen):
    basis = tp.GaussianBasis(6, margin=0.1)
    w = torch.randn(8, 18, generator=gen, dtype=F64)
    t = torch.linspace(0, 3, 60, dtype=F64)
    demos = _demos_from_weights(basis, w, t, 3.0)
    p = tp.ProMP.fit(t, demos, basis, ridge=1e-12, cov_reg=1e-6)
    assert float(p.duration) == 3.0 and p.n_dof == 3
    torch.testing.assert_close(p.mean, w.mean(0), rtol=0, atol=1e-8)
    expected_cov = torch.cov(w.T) + 1e-6 * torch.eye(18, dtype=F64)
    torch.testing.assert_close(p.cov, expected_cov, rtol=0, atol=1e-8)
    # noise-free demos: the residual noise is at the floor
    assert float(p.noise_cov.abs().max()) < 1e-9


def test_weights_match_ridge_least_squares_oracle(gen):
    basis = tp.GaussianBasis(7)
    t = torch.linspace(0, 1, 25, dtype=F64)
    demos = torch.randn(5, 25, 2, generator=gen, dtype=F64).cumsum(1) * 0.1
    ridge = 1e-2
    p = tp.ProMP.fit(t, demos, basis, ridge=ridge, cov_reg=0.0, noise=False)
    # numpy: per demo and DoF, lstsq of the augmented system [Phi; sqrt(r) I] w = [y; 0]
    phi = ref_phi(t, basis.centers, float(basis.width)).numpy()
    aug = np.vstack([phi, np.sqrt(ridge) * np.eye(7)])
    w = np.stack([
        np.concatenate([np.linalg.lstsq(aug, np.concatenate([demos[k, :, j].numpy(),
                                                             np.zeros(7)]), rcond=None)[0]
                        for j in range(2)])
        for k in range(5)
    ])
    torch.testing.assert_close(p.mean, torch.from_numpy(w.mean(0)), rtol=0, atol=1e-10)
    torch.testing.assert_close(p.cov, torch.from_numpy(np.cov(w.T)), rtol=0, atol=1e-10)
    assert p.noise_cov is None


def test_fewer_demos_than_weights_gives_a_regularised_full_rank_covariance(gen):
    basis = tp.GaussianBasis(10)
    w = torch.randn(3, 20, generator=gen, dtype=F64)  # 3 demos, 20 weights
    t = torch.linspace(0, 1, 40, dtype=F64)
    demos = _demos_from_weights(basis, w, t, 1.0)
    p = tp.ProMP.fit(t, demos, basis, ridge=1e-12, cov_reg=1e-4)
    evals = torch.linalg.eigvalsh(p.cov)
    # the sample covariance has rank N - 1 = 2; everything else is the regulariser
    assert float(evals.min()) == pytest.approx(1e-4, rel=1e-6)
    assert int((evals > 2e-4).sum()) == 2
    # and it is a usable prior: conditioning and sampling work
    post = p.condition(demos[0, 20:21], t=torch.tensor([0.5], dtype=F64))
    assert bool(torch.isfinite(post.cov).all())
    assert p.sample((2,), t=t).shape == (2, 40, 2)


def test_single_demo_gives_the_regulariser_as_covariance(gen):
    basis = tp.GaussianBasis(5)
    t = torch.linspace(0, 1, 30, dtype=F64)
    demos = torch.sin(3 * t)[None, :, None].expand(1, 30, 2).contiguous()
    p = tp.ProMP.fit(t, demos, basis, cov_reg=0.3, noise=False)
    torch.testing.assert_close(p.cov, 0.3 * torch.eye(10, dtype=F64), rtol=0, atol=1e-14)


def test_observation_noise_is_estimated_from_residuals(gen):
    basis = tp.GaussianBasis(10)
    w = torch.randn(40, 20, generator=gen, dtype=F64)
    t = torch.linspace(0, 1, 50, dtype=F64)
    clean = _demos_from_weights(basis, w, t, 1.0)
    noise = torch.tensor([[4e-4, 1e-4], [1e-4, 1e-4]], dtype=F64)
    eps = torch.randn(40, 50, 2, generator=gen, dtype=F64) @ torch.linalg.cholesky(noise).mT
    p = tp.ProMP.fit(t, clean + eps, basis, ridge=1e-10)
    # the residuals keep T - Nf of every T degrees of freedom; an unbiased estimate
    # divides by N (T - Nf). Standard error of a covariance entry with nu degrees of
    # freedom: sqrt((s_ii s_jj + s_ij^2) / nu).
    nu = 40 * (50 - 10)
    sd = noise.diagonal().sqrt()
    se = ((sd[:, None] * sd[None]) ** 2 + noise**2).sqrt() / nu**0.5
    assert bool(((p.noise_cov - noise).abs() <= 5 * se).all()), p.noise_cov


def test_fit_follows_float32(gen):
    basis = tp.GaussianBasis(5)
    t = torch.linspace(0, 1, 30, dtype=torch.float32)
    demos = torch.randn(4, 30, 2, generator=gen).cumsum(1) * 0.1
    p = tp.ProMP.fit(t, demos, basis)
    assert p.dtype == torch.float32 and p.noise_cov.dtype == torch.float32
    q = tp.ProMP.fit(t.double(), demos.double(), basis)
    torch.testing.assert_close(p.mean.double(), q.mean, rtol=0, atol=1e-3)


@pytest.mark.parametrize(
    "args,kwargs,exc,match",
    [
        ((torch.linspace(0, 1, 5, dtype=F64), torch.zeros(5, 2, dtype=F64)), {}, ValueError,
         "demos"),
        ((torch.linspace(0, 1, 4, dtype=F64), torch.zeros(2, 5, 2, dtype=F64)), {}, ValueError,
         "t must have shape"),
        ((torch.linspace(0, 1, 5, dtype=F64), torch.full((2, 5, 2), float("nan"), dtype=F64)),
         {}, ValueError, "demos must be finite"),
        ((torch.linspace(0, 1, 5, dtype=F64), torch.zeros(2, 5, 2, dtype=torch.long)), {},
         TypeError, "demos"),
        ((torch.linspace(-1, 1, 5, dtype=F64), torch.zeros(2, 5, 2, dtype=F64)), {}, ValueError,
         "t must lie in"),
        ((torch.linspace(0, 1, 5, dtype=F64), torch.zeros(2, 5, 2, dtype=F64)),
         dict(duration=0.5), ValueError, "t must lie in"),
        ((torch.tensor([0, 0.5, float("nan")], dtype=F64), torch.zeros(2, 3, 2, dtype=F64)),
         {}, ValueError, "t must be finite"),
        ((torch.linspace(0, 1, 5, dtype=F64), torch.zeros(2, 5, 2, dtype=F64)),
         dict(ridge=-1.0), ValueError, "ridge"),
        ((torch.linspace(0, 1, 5, dtype=F64), torch.zeros(2, 5, 2, dtype=F64)),
         dict(cov_reg=-1.0), ValueError, "cov_reg"),
    ],
)
def test_bad_input_raises_naming_the_argument(args, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        tp.ProMP.fit(*args, tp.GaussianBasis(3), **kwargs)

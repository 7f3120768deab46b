"""LinearContextProMP.fit against an explicit dense computation: per-demonstration
ridge weights from the dense block design, ordinary least squares of the weights on
``[1, f(c)]`` (``torch.linalg.lstsq``) and the residual covariance."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchpromp as tp
from torchpromp.context_regression import LinearContextProMP

F64 = torch.float64


def _dense_oracle(t, demos, ctx, basis, degree, ridge, cov_reg, duration):
    n_ep, _, d = demos.shape
    phi = basis(t / duration)  # (T, Nf)
    nf = phi.shape[1]
    big = torch.kron(torch.eye(d, dtype=F64), phi)  # (d T, d Nf), DoF-major
    y = demos.transpose(1, 2).reshape(n_ep, -1)  # (E, d T)
    a = big.mT @ big + ridge * torch.eye(d * nf, dtype=F64)
    w = torch.linalg.solve(a, big.mT @ y.mT).mT  # (E, n)
    mean, scale = ctx.mean(0), ctx.std(0, correction=0)
    z = (ctx - mean) / scale
    f = torch.cat([torch.ones(n_ep, 1, dtype=F64)] + [z**k for k in range(1, degree + 1)], -1)
    coef = torch.linalg.lstsq(f, w).solution
    r = w - f @ coef
    cov = r.mT @ r / (n_ep - f.shape[1]) + cov_reg * torch.eye(d * nf, dtype=F64)
    return coef, cov, mean, scale


@settings(max_examples=15, deadline=None)
@given(n_ep=st.integers(8, 20), c=st.integers(1, 3), degree=st.integers(1, 2),
       d=st.integers(1, 2), seed=st.integers(0, 2**16))
def test_fit_equals_dense_least_squares(n_ep, c, degree, d, seed):
    g = torch.Generator().manual_seed(seed)
    basis = tp.GaussianBasis(4)
    t = torch.linspace(0, 2.0, 15, dtype=F64)
    ctx = torch.randn(n_ep, c, generator=g, dtype=F64)
    demos = torch.randn(n_ep, 15, d, generator=g, dtype=F64) + ctx[:, :1, None] * t[:, None]
    model = LinearContextProMP.fit(t, demos, ctx, basis, degree, ridge=1e-3, coef_ridge=0.0,
                                   cov_reg=1e-6)
    coef, cov, mean, scale = _dense_oracle(t, demos, ctx, basis, degree, 1e-3, 1e-6, 2.0)
    torch.testing.assert_close(model.ctx_mean, mean)
    torch.testing.assert_close(model.ctx_scale, scale)
    # the model's features are ordered [1, z, z^2, ...] per power, like the oracle's
    torch.testing.assert_close(model.coef, coef, rtol=1e-7, atol=1e-8)
    torch.testing.assert_close(model.cov, cov, rtol=1e-7, atol=1e-9)
    # noise: the library's one estimate (ProMP.fit's, unbiased)
    ref = tp.ProMP.fit(t, demos, basis, ridge=1e-3)
    torch.testing.assert_close(model.noise_cov, ref.noise_cov)
    new = torch.randn(3, c, generator=g, dtype=F64)
    out = model(new)
    assert out.batch_shape == (3,)
    z = (new - mean) / scale
    f = torch.cat([torch.ones(3, 1, dtype=F64)] + [z**k for k in range(1, degree + 1)], -1)
    torch.testing.assert_close(out.mean, f @ coef, rtol=1e-7, atol=1e-8)


def test_bad_inputs_are_refused_by_name():
    basis = tp.GaussianBasis(3)
    t = torch.linspace(0, 1, 10, dtype=F64)
    demos = torch.zeros(5, 10, 2, dtype=F64)
    with pytest.raises(ValueError, match="context must have shape"):
        LinearContextProMP.fit(t, demos, torch.zeros(4, 2, dtype=F64), basis)
    with pytest.raises(ValueError, match="degree"):
        LinearContextProMP.fit(t, demos, torch.zeros(5, 2, dtype=F64), basis, degree=0)
    with pytest.raises(ValueError, match="demos"):
        LinearContextProMP.fit(t, demos[0], torch.zeros(5, 2, dtype=F64), basis)
    model = LinearContextProMP.fit(t, demos + torch.arange(5.0, dtype=F64)[:, None, None],
                                   torch.arange(10.0, dtype=F64).reshape(5, 2), basis)
    with pytest.raises(ValueError, match="context must have shape"):
        model(torch.zeros(3))

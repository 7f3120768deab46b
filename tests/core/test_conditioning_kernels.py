"""The conditioning fast paths (``marginal_variance``, ``dense_cov``) behind
``variance_trajectory``, the demo and the benchmark, against dense oracles."""

from __future__ import annotations

import pytest
import torch
from conftest import dense_H, random_promp, random_spd

import torchpromp as tp
from torchpromp import conditioning
from torchpromp.conditioning import dense_cov, marginal_variance, observation_rows

F64 = torch.float64


def _posterior(gen, q=13, d=3, nf=7, k=2, dtype=F64):
    """A batch of ``q`` factored posteriors of one prior (``k`` via-points each)."""
    p = random_promp(gen, d, nf, margin=0.0).to(dtype)
    t = 2.0 * torch.rand(q, k, generator=gen, dtype=F64).to(dtype)
    y = torch.randn(q, k, d, generator=gen, dtype=F64).to(dtype)
    cov = 1e-2 * torch.eye(d, dtype=dtype).expand(q, k, d, d)
    return p, p.condition(y, t=t, cov=cov)


def _dense_variance(post, t):
    """Oracle: ``diag(H Sigma' H^T)`` with the dense block-diagonal ``H`` and the
    dense posterior covariance ``(*B, T, d)``."""
    H = dense_H(post.basis, t, float(post.duration), post.n_dof)  # (T d, n)
    cov = post.cov_base - post.cov_factor @ post.cov_factor.mT
    return (H @ cov @ H.mT).diagonal(dim1=-2, dim2=-1).unflatten(-1, (t.numel(), post.n_dof))


@pytest.mark.parametrize("chunk_bytes", [None, 1])
def test_marginal_variance_matches_dense_oracle(gen, monkeypatch, chunk_bytes):
    if chunk_bytes is not None:  # one posterior per chunk: exercises the chunk loop
        monkeypatch.setattr(conditioning, "_CHUNK_BYTES", chunk_bytes)
    p, post = _posterior(gen)
    t = torch.linspace(0, 2, 17, dtype=F64)
    rows = observation_rows(p.basis, t, p.duration)[:, 0]
    got = marginal_variance(post.cov_base, post.cov_factor, rows, p.n_dof)
    torch.testing.assert_close(got, _dense_variance(post, t), rtol=0, atol=1e-12)
    torch.testing.assert_close(got, post.variance_trajectory(t), rtol=0, atol=1e-12)
    # the prior alone (no factor), and a batch of dense priors
    torch.testing.assert_close(marginal_variance(p.cov_base, None, rows, p.n_dof),
                               p.variance_trajectory(t), rtol=0, atol=1e-12)
    dense = post.cov
    torch.testing.assert_close(marginal_variance(dense, None, rows, p.n_dof), got,
                               rtol=0, atol=1e-12)


def test_marginal_variance_of_velocities_matches_dense_cov(gen):
    p, post = _posterior(gen, q=4)
    t = torch.linspace(0, 2, 9, dtype=F64)
    rows = observation_rows(p.basis, t, p.duration, "velocity")[:, 0]
    got = marginal_variance(post.cov_base, post.cov_factor, rows, p.n_dof)
    want = post.marginals(t, observe="velocity")[1].diagonal(dim1=-2, dim2=-1)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-10)


@pytest.mark.parametrize("chunk_bytes", [None, 1])
def test_dense_cov_matches_the_plain_expression_and_is_symmetric(gen, monkeypatch, chunk_bytes):
    if chunk_bytes is not None:
        monkeypatch.setattr(conditioning, "_CHUNK_BYTES", chunk_bytes)
    _, post = _posterior(gen)
    got = dense_cov(post.cov_base, post.cov_factor, post.batch_shape)
    v = post.cov_factor
    want = post.cov_base - v @ v.mT
    torch.testing.assert_close(got, 0.5 * (want + want.mT), rtol=0, atol=1e-13)
    assert torch.equal(got, got.mT)
    # broadcasting against a requested batch shape, and the no-factor case
    assert dense_cov(post.cov_base, v[:1], (4, 1)).shape == (4, 1, *want.shape[-2:])
    assert dense_cov(post.cov_base, None, (5,)).shape == (5, *want.shape[-2:])
    # into a preallocated buffer
    buf = torch.full_like(got, float("nan"))
    assert dense_cov(post.cov_base, v, post.batch_shape, out=buf) is buf
    assert torch.equal(buf, got)
    with pytest.raises(ValueError, match="out must be"):
        dense_cov(post.cov_base, v, post.batch_shape, out=buf[:2])


def test_fast_paths_are_differentiable(gen):
    d, nf, q = 2, 4, 3
    base = random_spd(d * nf, gen)
    v = 0.1 * torch.randn(q, d * nf, 2, generator=gen, dtype=F64)
    rows = tp.GaussianBasis(nf)(torch.linspace(0, 1, 5, dtype=F64))
    base.requires_grad_(True)
    v.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda b, f: marginal_variance(b, f, rows, d), (base, v))
    assert torch.autograd.gradcheck(lambda b, f: dense_cov(b, f, (q,)), (base, v))


def test_fast_paths_in_float32_match_float64(gen):
    p, post = _posterior(gen)
    t = torch.linspace(0, 2, 11, dtype=F64)
    rows = observation_rows(p.basis, t, p.duration)[:, 0]
    ref = marginal_variance(post.cov_base, post.cov_factor, rows, p.n_dof)
    ref_cov = dense_cov(post.cov_base, post.cov_factor, post.batch_shape)
    f32 = [x.float() for x in (post.cov_base, post.cov_factor, rows)]
    got = marginal_variance(*f32, p.n_dof)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(dense_cov(f32[0], f32[1], post.batch_shape).double(), ref_cov,
                               rtol=0, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_fast_paths_on_cuda_match_cpu(gen):
    p, post = _posterior(gen)
    t = torch.linspace(0, 2, 11, dtype=F64)
    rows = observation_rows(p.basis, t, p.duration)[:, 0]
    args = (post.cov_base, post.cov_factor)
    ref = marginal_variance(*args, rows, p.n_dof)
    got = marginal_variance(*(x.cuda() for x in args), rows.cuda(), p.n_dof)
    torch.testing.assert_close(got.cpu(), ref, rtol=0, atol=1e-12)
    got = dense_cov(*(x.cuda() for x in args), post.batch_shape)
    torch.testing.assert_close(got.cpu(), dense_cov(*args, post.batch_shape), rtol=0,
                               atol=1e-12)

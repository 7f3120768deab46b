"""A ProMP built from a Cholesky factor (``scale_tril=``), the DoF-block marginals and
the validation that keeps its one factorisation."""

from __future__ import annotations

from unittest import mock

import pytest
import torch
from conftest import dense_H, random_promp, random_spd
from hypothesis import given
from hypothesis import strategies as st

import torchpromp as tp
from torchpromp import _linalg

F64 = torch.float64
TOL = dict(rtol=0, atol=1e-10)


def _tril_twin(p: tp.ProMP) -> tp.ProMP:
    """The same ProMP, built from the Cholesky factor of its covariance."""
    chol = torch.linalg.cholesky(p.cov)
    return tp.ProMP(p.mean, basis=p.basis, duration=p.duration, noise_cov=p.noise_cov,
                    scale_tril=chol)


# ------------------------------------------------------ DoF-block marginals
@given(d=st.integers(1, 3), nf=st.integers(2, 5), batch=st.sampled_from([(), (2,), (3, 1)]),
       observe=st.sampled_from(["position", "velocity", "state"]), seed=st.integers(0, 99))
def test_block_marginals_match_the_dense_basis_matrix(d, nf, batch, observe, seed):
    gen = torch.Generator().manual_seed(seed)
    p = random_promp(gen, d=d, nf=nf, batch=batch)
    t = torch.linspace(0, 2, 7, dtype=F64)
    H = dense_H(p.basis, t, 2.0, d, observe, None).reshape(7, -1, d * nf)  # (T, m, n)
    mean, cov = p.marginals(t, observe=observe)
    # the slow way: a dense (m, n) observation matrix per time
    expected = H @ p.cov.unsqueeze(-3) @ H.mT
    torch.testing.assert_close(cov, expected, **TOL)
    torch.testing.assert_close(mean, (H @ p.mean.unsqueeze(-2).unsqueeze(-1)).squeeze(-1),
                               **TOL)
    assert torch.equal(cov, cov.mT)  # exactly symmetric


@pytest.mark.parametrize("dofs", [None, [1], [2, 0]])
@pytest.mark.parametrize("observe", ["position", "state"])
def test_scale_tril_promp_equals_the_cov_promp(gen, dofs, observe):
    p = random_promp(gen, d=3, nf=5, batch=(2,), noise=True)
    q = _tril_twin(p)
    t = torch.linspace(0, 2, 11, dtype=F64)
    for a, b in zip(p.marginals(t, observe=observe, dofs=dofs),
                    q.marginals(t, observe=observe, dofs=dofs), strict=True):
        torch.testing.assert_close(a, b, **TOL)
    torch.testing.assert_close(p.variance_trajectory(t), q.variance_trajectory(t), **TOL)
    y = p.sample((4,), t=t, generator=gen)
    torch.testing.assert_close(p.log_prob(y, t=t), q.log_prob(y, t=t), rtol=1e-12, atol=1e-9)
    # the same draws: both sample through the same factor
    torch.testing.assert_close(p.rsample((3,), t=t, generator=torch.Generator().manual_seed(5)),
                               q.rsample((3,), t=t, generator=torch.Generator().manual_seed(5)),
                               **TOL)
    torch.testing.assert_close(q.cov, p.cov, **TOL)


def test_scale_tril_is_used_as_given_without_refactorisation(gen):
    p = random_promp(gen, d=2, nf=4, noise=True)
    chol = torch.linalg.cholesky(p.cov)
    q = tp.ProMP(p.mean, basis=p.basis, duration=p.duration, noise_cov=p.noise_cov,
                 scale_tril=chol)
    t = torch.linspace(0, 2, 6, dtype=F64)
    y = p.sample((2,), t=t, generator=gen)
    with mock.patch.object(torch.linalg, "cholesky_ex", side_effect=AssertionError), \
            mock.patch.object(torch.linalg, "eigvalsh", side_effect=AssertionError):
        assert q.scale_tril is chol
        assert q.weight_distribution._unbroadcasted_scale_tril is chol
        q.variance_trajectory(t)
        q.rsample((2,), t=t)
    # log_prob factorises only its own small matrices, not the weight covariance
    torch.testing.assert_close(q.log_prob(y, t=t), p.log_prob(y, t=t), rtol=1e-12, atol=1e-9)


def test_gradients_through_scale_tril_equal_those_through_cov(gen):
    p = random_promp(gen, d=2, nf=4, batch=(3,), noise=True)
    t = torch.linspace(0, 2, 8, dtype=F64)
    raw = torch.linalg.cholesky(p.cov).clone().requires_grad_()

    def loss(promp):
        mean, cov = promp.marginals(t)
        return promp.variance_trajectory(t).sqrt().sum() + cov.square().sum() + mean.sum()

    g_tril, = torch.autograd.grad(loss(tp.ProMP(p.mean, basis=p.basis, duration=2.0,
                                                 noise_cov=p.noise_cov, scale_tril=raw)), raw)
    g_cov, = torch.autograd.grad(loss(tp.ProMP(p.mean, raw @ raw.mT, p.basis, 2.0,
                                                p.noise_cov)), raw)
    torch.testing.assert_close(g_tril, g_cov, rtol=1e-10, atol=1e-10)


def test_scale_tril_state_dict_index_and_to_round_trip(gen):
    q = _tril_twin(random_promp(gen, d=2, nf=4, batch=(3,), noise=True))
    state = q.state_dict()
    assert "cov_tril" in state and "cov_base" not in state
    r = tp.ProMP.from_state_dict(state)
    assert torch.equal(r.scale_tril, q.scale_tril) and r.cov_tril is not None
    torch.testing.assert_close(q[1].cov, q.cov[1], rtol=0, atol=0)
    assert q[1].cov_tril is not None
    assert q.float().scale_tril.dtype == torch.float32


def test_scale_tril_is_checked_like_a_cholesky_factor(gen):
    p = random_promp(gen, d=2, nf=3)
    chol = torch.linalg.cholesky(p.cov)
    with pytest.raises(ValueError, match="lower triangular"):
        tp.ProMP(p.mean, basis=p.basis, scale_tril=chol.mT.contiguous())
    with pytest.raises(ValueError, match="positive diagonal"):
        tp.ProMP(p.mean, basis=p.basis, scale_tril=chol * torch.tensor([1.0] * 5 + [-1.0],
                                                                         dtype=F64))
    with pytest.raises(ValueError, match="shape"):
        tp.ProMP(p.mean, basis=p.basis, scale_tril=chol[:-1])
    with pytest.raises(ValueError, match="exactly one of cov"):
        tp.ProMP(p.mean, p.cov, p.basis, scale_tril=chol)
    with pytest.raises(ValueError, match="exactly one of cov"):
        tp.ProMP(p.mean, basis=p.basis)


# ------------------------------------------ validation: one Cholesky, kept
def test_validation_factor_is_kept_for_later_calls(gen):
    p = random_promp(gen, d=2, nf=4, batch=(3,), noise=True)
    q = tp.ProMP(p.mean, p.cov, p.basis, 2.0, p.noise_cov)
    with mock.patch.object(torch.linalg, "cholesky_ex", side_effect=AssertionError):
        chol = q.scale_tril  # no factorisation: the validation's factor
    torch.testing.assert_close(chol, torch.linalg.cholesky(p.cov), rtol=0, atol=1e-14)
    # a network's output (a non-leaf with a graph) keeps its factor with the graph
    cov = p.cov.clone().requires_grad_()
    r = tp.ProMP(p.mean, 2.0 * cov, p.basis, 2.0, p.noise_cov)
    with mock.patch.object(torch.linalg, "cholesky_ex", side_effect=AssertionError):
        kept = r.scale_tril
    assert kept.requires_grad
    g, = torch.autograd.grad(kept.diagonal(dim1=-2, dim2=-1).log().sum(), cov)
    g_ref, = torch.autograd.grad(torch.linalg.cholesky(2.0 * cov).diagonal(
        dim1=-2, dim2=-1).log().sum(), cov)
    torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)


def test_validation_eigen_checks_only_the_elements_cholesky_rejects(gen):
    n = 6
    good = random_spd(n, gen)
    v = torch.randn(n, 2, generator=gen, dtype=F64)
    singular = v @ v.mT  # PSD, rank 2: Cholesky fails, the eigen-check accepts it
    cov = torch.stack([good, singular, good])
    calls = []
    real = torch.linalg.eigvalsh

    def spy(a, *args, **kw):
        calls.append(tuple(a.shape))
        return real(a, *args, **kw)

    basis = tp.GaussianBasis(3)
    with mock.patch.object(_linalg.torch.linalg, "eigvalsh", side_effect=spy):
        p = tp.ProMP(torch.zeros(3, n, dtype=F64), cov, basis)
    assert calls == [(1, n, n)]  # the singular element only
    assert "chol" not in p._kept  # no complete factor to keep
    torch.testing.assert_close(p.scale_tril @ p.scale_tril.mT, cov, rtol=0, atol=1e-10)
    bad = cov.clone()
    bad[2] = good - 2.0 * real(good).amax() * torch.eye(n, dtype=F64) / 1.5
    with pytest.raises(ValueError, match="positive semi-definite"):
        tp.ProMP(torch.zeros(3, n, dtype=F64), bad, basis)


def test_check_finite_catches_nan_inf_and_passes_overflowing_sums():
    x = torch.full((4, 4), 3e38, dtype=torch.float32)  # finite, its sum overflows
    _linalg.check_finite(x, "x")
    for bad in (float("nan"), float("inf"), -float("inf")):
        y = torch.ones(3, 3)
        y[1, 2] = bad
        with pytest.raises(ValueError, match="y must be finite"):
            _linalg.check_finite(y, "y")

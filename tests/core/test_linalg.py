"""The small linear-algebra helpers, against independent computations."""

import torch
from torch.distributions import MultivariateNormal, kl_divergence

from torchpromp._linalg import gaussian_kl, psd_repair

F64 = torch.float64


def _rotated(eigenvalues, seed=0):
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(len(eigenvalues), len(eigenvalues), generator=g,
                                       dtype=F64))
    return q @ torch.diag(torch.tensor(eigenvalues, dtype=F64)) @ q.T


def test_psd_repair_clips_negative_eigenvalues_and_keeps_psd_matrices():
    a = torch.stack([_rotated([-1.0, 0.5, 2.0]), _rotated([0.1, 0.5, 2.0])])
    out, bad = psd_repair(a)
    assert bad.tolist() == [True, False]
    torch.testing.assert_close(torch.linalg.eigvalsh(out[0]),
                               torch.tensor([0.0, 0.5, 2.0], dtype=F64))
    assert torch.equal(out[1], 0.5 * (a[1] + a[1].mT))


def test_psd_repair_gradient_matches_finite_differences_with_repeated_eigenvalues():
    # a pinned prior has repeated eigenvalues; the projection is smooth there, but a
    # gradient through torch's generic eigh backward divides by the zero gaps
    a = _rotated([-1.0, 2.0, 2.0, 2.0]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: psd_repair(0.5 * (x + x.mT))[0], (a,))


def test_psd_repair_gradient_equals_plain_eigh_autograd_for_distinct_eigenvalues():
    a = _rotated([-1.0, 0.3, 2.0], seed=1)
    w = torch.randn(3, 3, dtype=F64, generator=torch.Generator().manual_seed(2))

    def plain(x):
        e, v = torch.linalg.eigh(0.5 * (x + x.mT))
        return (v * e.clamp_min(0)[None]) @ v.T

    grads = []
    for f in (lambda x: psd_repair(0.5 * (x + x.mT))[0], plain):
        x = a.clone().requires_grad_(True)
        (f(x) * w).sum().backward()
        grads.append(x.grad)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-10, atol=1e-12)


def test_gaussian_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(3)
    m0, m1 = torch.randn(2, 4, 5, dtype=F64, generator=g)
    a, b = torch.randn(2, 4, 5, 5, dtype=F64, generator=g)
    c0 = a @ a.mT + 0.1 * torch.eye(5, dtype=F64)
    c1 = b @ b.mT + 0.1 * torch.eye(5, dtype=F64)
    got = gaussian_kl(m0, torch.linalg.cholesky(c0), m1, torch.linalg.cholesky(c1))
    want = kl_divergence(MultivariateNormal(m0, c0), MultivariateNormal(m1, c1))
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)

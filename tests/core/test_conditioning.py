"""ProMP.condition (exact joint conditioning, Eqs. 4-6) against a dense joint Gaussian."""

from __future__ import annotations

import pytest
import torch
from conftest import assert_psd, block_diag, dense_condition, dense_H, random_promp, random_spd
from hypothesis import given
from hypothesis import strategies as st

import torchpromp as tp

# these tests use the documented one-query form t (K,), y (K, m) on purpose; the
# warning it raises is tested in test_torch_conventions.py
pytestmark = pytest.mark.filterwarnings("ignore::torchpromp.promp.ViaPointShapeWarning")

F64 = torch.float64
TOL = dict(rtol=0, atol=1e-10)


def _prior(gen, d=3, nf=7, duration=1.5, batch=(), noise=False, dtype=F64):
    p = random_promp(gen, d, nf, duration, batch, dtype=dtype, margin=0.1)
    if not noise:
        return p
    return tp.ProMP(p.mean, p.cov_base, p.basis, duration, 0.01 * torch.eye(d, dtype=dtype))


def _check_against_dense(p, t, y, cov, observe="position", dofs=None, method="exact"):
    post = p.condition(y, t=t, cov=cov, observe=observe, dofs=dofs, method=method)
    H = dense_H(p.basis, t, float(p.duration), p.n_dof, observe, dofs)
    R = None if cov is None else block_diag(cov)
    mean, sigma = dense_condition(p.mean, p.cov, H, y.reshape(-1), R)
    torch.testing.assert_close(post.mean, mean, **TOL)
    torch.testing.assert_close(post.cov, sigma, **TOL)
    return post


@pytest.mark.parametrize("observe", ["position", "velocity", "state"])
@pytest.mark.parametrize("noisy", [False, True])
@pytest.mark.parametrize("n_points", [1, 3])
def test_condition_matches_dense_joint_gaussian(gen, observe, noisy, n_points):
    p = _prior(gen)
    m = p.n_dof * (2 if observe == "state" else 1)
    t = torch.tensor([0.2, 0.9, 1.4][:n_points], dtype=F64)
    y = torch.randn(n_points, m, generator=gen, dtype=F64)
    cov = random_spd(m, gen, batch=(n_points,), scale=1e-2) if noisy else None
    _check_against_dense(p, t, y, cov, observe)


@pytest.mark.parametrize("observe", ["position", "velocity", "state"])
@pytest.mark.parametrize("dofs", [[1], [2, 0]])
def test_condition_on_a_subset_of_dofs_matches_dense(gen, observe, dofs):
    p = _prior(gen)
    m = len(dofs) * (2 if observe == "state" else 1)
    t = torch.tensor([0.3, 1.1], dtype=F64)
    y = torch.randn(2, m, generator=gen, dtype=F64)
    for cov in (None, random_spd(m, gen, batch=(2,), scale=1e-3)):
        post = _check_against_dense(p, t, y, cov, observe, dofs)
        # the observed quantities of the posterior mean hit (hard) / approach the targets
        if cov is None:
            got = post.marginals(t, observe=observe, dofs=dofs, noise=False)[0]
            torch.testing.assert_close(got, y, rtol=0, atol=1e-9)


def test_hard_via_points_are_hit_with_zero_variance(gen):
    p = _prior(gen)
    t = torch.tensor([0.0, 0.75, 1.5], dtype=F64)
    y = torch.randn(3, 3, generator=gen, dtype=F64)
    post = p.condition(y, t=t)
    mean, cov = post.marginals(t, noise=False)
    torch.testing.assert_close(mean, y, rtol=0, atol=1e-10)
    torch.testing.assert_close(cov, torch.zeros_like(cov), rtol=0, atol=1e-10)


def test_noise_cov_does_not_enter_conditioning(gen):
    # cov=None means a hard constraint on Phi^T w, whatever the ProMP's Sigma_y
    p = _prior(gen, noise=True)
    t = torch.tensor([0.5], dtype=F64)
    y = torch.randn(1, 3, generator=gen, dtype=F64)
    _check_against_dense(p, t, y, None)


@pytest.mark.parametrize("noisy", [False, True])
def test_sequential_exact_conditioning_equals_joint(gen, noisy):
    p = _prior(gen)
    t = torch.tensor([0.1, 0.8, 1.3], dtype=F64)
    y = torch.randn(3, 3, generator=gen, dtype=F64)
    cov = random_spd(3, gen, batch=(3,), scale=1e-2) if noisy else None
    joint = p.condition(y, t=t, cov=cov)
    seq = p
    for k in range(3):
        seq = seq.condition(y[k:k + 1], t=t[k:k + 1], cov=None if cov is None else cov[k:k + 1])
    assert seq.cov_factor is not None and seq.cov_factor.shape[-1] == 9
    torch.testing.assert_close(seq.mean, joint.mean, **TOL)
    torch.testing.assert_close(seq.cov, joint.cov, **TOL)


def test_conditioning_a_factored_posterior_again_matches_dense(gen):
    p = _prior(gen)
    post = p.condition(torch.randn(1, 3, generator=gen, dtype=F64),
                       t=torch.tensor([0.4], dtype=F64))
    assert post.cov_factor is not None
    # condition on velocities of one DoF at two other times, noisy
    t2 = torch.tensor([0.9, 1.2], dtype=F64)
    y2 = torch.randn(2, 1, generator=gen, dtype=F64)
    cov2 = torch.full((2, 1, 1), 1e-3, dtype=F64)
    post2 = post.condition(y2, t=t2, cov=cov2, observe="velocity", dofs=[1])
    H = dense_H(p.basis, t2, 1.5, 3, "velocity", [1])
    mean, sigma = dense_condition(post.mean, post.cov, H, y2.reshape(-1), block_diag(cov2))
    torch.testing.assert_close(post2.mean, mean, **TOL)
    torch.testing.assert_close(post2.cov, sigma, **TOL)
    # its marginals, computed from the factors, match the dense covariance too
    tq = torch.linspace(0, 1.5, 7, dtype=F64)
    Hq = dense_H(p.basis, tq, 1.5, 3).reshape(7, 3, -1)
    _, mc = post2.marginals(tq)
    torch.testing.assert_close(mc, Hq @ sigma @ Hq.mT, **TOL)
    torch.testing.assert_close(post2.variance_trajectory(tq), mc.diagonal(dim1=-2, dim2=-1),
                               **TOL)


def test_batch_of_priors_broadcasts_against_batch_of_queries(gen):
    # priors (4, 1), queries (3,) of K=2 points -> posterior batch (4, 3)
    p = _prior(gen, batch=(4, 1))
    t = torch.rand(3, 2, generator=gen, dtype=F64) * 1.5
    y = torch.randn(3, 2, 3, generator=gen, dtype=F64)
    cov = random_spd(3, gen, batch=(3, 2), scale=1e-2)
    post = p.condition(y, t=t, cov=cov)
    assert post.batch_shape == (4, 3)
    for i in range(4):
        for q in range(3):
            one = p[i, 0].condition(y[q], t=t[q], cov=cov[q])
            torch.testing.assert_close(post[i, q].mean, one.mean, **TOL)
            torch.testing.assert_close(post[i, q].cov, one.cov, **TOL)
            H = dense_H(p.basis, t[q], 1.5, 3)
            mean, sigma = dense_condition(p.mean[i, 0], p.cov_base[i, 0], H,
                                          y[q].reshape(-1), block_diag(cov[q]))
            torch.testing.assert_close(post[i, q].mean, mean, **TOL)
            torch.testing.assert_close(post[i, q].cov, sigma, **TOL)


def test_shared_times_broadcast_against_batched_targets(gen):
    p = _prior(gen)
    t = torch.tensor([0.3, 1.0], dtype=F64)  # (K,)
    y = torch.randn(5, 2, 3, generator=gen, dtype=F64)  # (Q, K, d)
    post = p.condition(y, t=t)
    assert post.batch_shape == (5,)
    for q in range(5):
        torch.testing.assert_close(post[q].mean, p.condition(y[q], t=t).mean, **TOL)


def test_single_via_point_shorthand(gen):
    p = _prior(gen)
    y = torch.randn(3, generator=gen, dtype=F64)
    a = p.condition(y, t=torch.tensor(0.7, dtype=F64))
    b = p.condition(y.unsqueeze(0), t=torch.tensor([0.7], dtype=F64))
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=0)
    torch.testing.assert_close(a.cov, b.cov, rtol=0, atol=0)


# ------------------------------------------------------------------ gradients
def _small(gen):
    basis = tp.GaussianBasis(4)
    n = 8
    return basis, torch.randn(n, generator=gen, dtype=F64), random_spd(n, gen)


def test_gradcheck_wrt_targets_and_their_covariance(gen):
    basis, mu, sigma = _small(gen)
    p = tp.ProMP(mu, sigma, basis)
    t = torch.tensor([0.3, 0.8], dtype=F64)
    y = torch.randn(2, 2, generator=gen, dtype=F64, requires_grad=True)
    c = random_spd(2, gen, batch=(2,), scale=1e-1).requires_grad_(True)

    def f(y, c):
        c = 0.5 * (c + c.mT)
        post = p.condition(y, t=t, cov=c)
        return post.mean, post.cov

    assert torch.autograd.gradcheck(f, (y, c), fast_mode=True)


@pytest.mark.parametrize("noisy", [False, True])
def test_gradcheck_wrt_prior_mean_and_covariance(gen, noisy):
    basis, mu, sigma = _small(gen)
    mu.requires_grad_(True)
    sigma.requires_grad_(True)
    t = torch.tensor([0.25, 0.6], dtype=F64)
    y = torch.randn(2, 2, generator=gen, dtype=F64)
    c = torch.full((2, 2, 2), 0.0, dtype=F64) + 1e-2 * torch.eye(2, dtype=F64) if noisy else None

    def f(mu, sigma):
        p = tp.ProMP(mu, 0.5 * (sigma + sigma.mT), basis)
        post = p.condition(y, t=t, cov=c)
        tq = torch.tensor([0.1, 0.5, 0.9], dtype=F64)
        return post.mean, post.cov, post.marginals(tq)[1]

    assert torch.autograd.gradcheck(f, (mu, sigma), fast_mode=True)


def test_gradcheck_wrt_via_point_times(gen):
    # the basis rows are smooth in t, so via-point timing can be optimised too
    basis, mu, sigma = _small(gen)
    p = tp.ProMP(mu, sigma, basis)
    t = torch.tensor([0.3, 0.7], dtype=F64, requires_grad=True)
    y = torch.randn(2, 2, generator=gen, dtype=F64)
    c = 1e-2 * torch.eye(2, dtype=F64).expand(2, 2, 2)

    def f(t):
        post = p.condition(y, t=t, cov=c)
        return post.mean, post.cov

    assert torch.autograd.gradcheck(f, (t,))


def test_gradients_flow_through_a_factored_posterior(gen):
    basis, mu, sigma = _small(gen)
    y1 = torch.randn(1, 2, generator=gen, dtype=F64, requires_grad=True)
    y2 = torch.randn(1, 2, generator=gen, dtype=F64, requires_grad=True)

    def f(y1, y2):
        p = tp.ProMP(mu, sigma, basis)
        post = p.condition(y1, t=torch.tensor([0.2], dtype=F64))
        post = post.condition(y2, t=torch.tensor([0.7], dtype=F64),
                              cov=1e-2 * torch.eye(2, dtype=F64).expand(1, 2, 2))
        return post.mean_trajectory(torch.linspace(0, 1, 5, dtype=F64))

    assert torch.autograd.gradcheck(f, (y1, y2))


# ------------------------------------------------------------------- property
@given(
    prior_batch=st.sampled_from([(), (3,), (2, 1), (1, 3)]),
    query_batch=st.sampled_from([(), (3,), (2, 3), (1,)]),
    slots=st.lists(st.integers(0, 3), min_size=1, max_size=3, unique=True),
    observe=st.sampled_from(["position", "velocity", "state"]),
    noisy=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_property_shapes_broadcast_and_psd(prior_batch, query_batch, slots, observe, noisy,
                                           seed):
    gen = torch.Generator().manual_seed(seed)
    p = _prior(gen, d=2, nf=7, batch=prior_batch)
    m = 2 * (2 if observe == "state" else 1)
    k = len(slots)
    # well-posed via-points: distinct times 0.5 apart, K m < n. (Nearly coincident hard
    # points make S* + Phi^T Sigma Phi ill-conditioned, and any downdate then loses
    # PSD-ness to round-off of order eps * cond, the dense oracle as much; not tested.)
    grid = torch.linspace(0, 1.5, 4, dtype=F64)[torch.tensor(slots)]
    jitter = 0.05 * torch.rand(*query_batch, k, generator=gen, dtype=F64)
    t = (grid + jitter).clamp(0, 1.5)
    y = torch.randn(*query_batch, k, m, generator=gen, dtype=F64)
    cov = random_spd(m, gen, batch=(*query_batch, k), scale=1e-2) if noisy else None
    post = p.condition(y, t=t, cov=cov, observe=observe)
    batch = torch.broadcast_shapes(prior_batch, query_batch)
    assert post.batch_shape == batch
    assert post.mean.shape == (*batch, 14) and post.cov.shape == (*batch, 14, 14)
    # hard points can pin every weight (K m = n): PSD up to round-off of the prior scale
    assert_psd(post.cov, rtol=1e-12, scale=float(p.cov.diagonal(dim1=-2, dim2=-1).max()))
    mean, var = post.marginals(torch.linspace(0, 1.5, 6, dtype=F64))
    assert mean.shape == (*batch, 6, 2) and var.shape == (*batch, 6, 2, 2)
    # conditioning never increases the variance of anything
    prior_var = p.cov.diagonal(dim1=-2, dim2=-1)
    assert bool((post.cov.diagonal(dim1=-2, dim2=-1) <= prior_var + 1e-12).all())


# ------------------------------------------------------------------- dtypes
def test_float32_matches_float64(gen):
    p64 = _prior(gen)
    t = torch.tensor([0.2, 1.0], dtype=F64)
    y = torch.randn(2, 3, generator=gen, dtype=F64)
    cov = random_spd(3, gen, batch=(2,), scale=1e-2)
    post64 = p64.condition(y, t=t, cov=cov)
    p32 = tp.ProMP(p64.mean.float(), p64.cov.float(), tp.GaussianBasis(7, margin=0.1),
                   duration=1.5)
    post32 = p32.condition(y.float(), t=t.float(), cov=cov.float())
    assert post32.mean.dtype == torch.float32 and post32.cov.dtype == torch.float32
    torch.testing.assert_close(post32.mean.double(), post64.mean, rtol=0, atol=1e-3)
    torch.testing.assert_close(post32.cov.double(), post64.cov, rtol=0, atol=1e-3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(gen):
    p = _prior(gen, batch=(2, 1))
    t = torch.tensor([0.2, 1.0], dtype=F64)
    y = torch.randn(4, 2, 3, generator=gen, dtype=F64)
    cov = random_spd(3, gen, batch=(4, 2), scale=1e-2)
    cpu = p.condition(y, t=t, cov=cov)
    q = tp.ProMP(p.mean.cuda(), p.cov.cuda(), tp.GaussianBasis(7, margin=0.1, device="cuda"),
                 duration=1.5)
    gpu = q.condition(y.cuda(), t=t.cuda(), cov=cov.cuda())
    assert gpu.device.type == "cuda" and gpu.batch_shape == (2, 4)
    torch.testing.assert_close(gpu.mean.cpu(), cpu.mean, **TOL)
    torch.testing.assert_close(gpu.cov.cpu(), cpu.cov, **TOL)
    tq = torch.linspace(0, 1.5, 5, dtype=F64)
    torch.testing.assert_close(gpu.marginals(tq.cuda())[1].cpu(), cpu.marginals(tq)[1], **TOL)


# ---------------------------------------------------------------- bad input
@pytest.fixture
def prior(gen):
    return _prior(gen)


def _t(*v):
    return torch.tensor(v, dtype=F64)


@pytest.mark.parametrize(
    "args,kwargs,exc,match",
    [
        ((_t(0.5), torch.zeros(1, 2, dtype=F64)), {}, ValueError, "y must have shape"),
        ((_t(0.5, 1.0), torch.zeros(3, 3, dtype=F64)), {}, ValueError,
         r"same number of via-points K: t \(2,\) has K = 2"),
        ((_t(0.5, 1.0)[None], torch.zeros(1, 3, 3, dtype=F64)), {}, ValueError,
         "same number of via-points"),
        ((_t(0.5, 1.0), torch.zeros(2, 3, dtype=F64), torch.eye(3, dtype=F64).expand(3, 3, 3)),
         {}, ValueError, r"cov must have shape \(\*Q, K=2, 3, 3\)"),
        ((_t(0.5, 1.0).expand(3, 2), torch.zeros(3, 2, 3, dtype=F64),
          torch.eye(3, dtype=F64).expand(4, 2, 3, 3)), {}, ValueError, "cov .* does not broadcast"),
        ((_t(-0.1), torch.zeros(1, 3, dtype=F64)), {}, ValueError, "t must lie in"),
        ((_t(1.6), torch.zeros(1, 3, dtype=F64)), {}, ValueError, "t must lie in"),
        ((_t(float("nan")), torch.zeros(1, 3, dtype=F64)), {}, ValueError, "t must be finite"),
        ((_t(0.5), torch.full((1, 3), float("inf"), dtype=F64)), {}, ValueError,
         "y must be finite"),
        ((_t(0.5), torch.zeros(1, 3, dtype=F64), torch.eye(3, dtype=F64)), {}, ValueError,
         "cov must have shape"),
        ((_t(0.5), torch.zeros(1, 3, dtype=F64),
          torch.tensor([[[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]], dtype=F64)), {}, ValueError,
         "cov must be symmetric"),
        ((_t(0.5), torch.zeros(1, 3, dtype=F64), -torch.eye(3, dtype=F64)[None]), {},
         ValueError, "cov must be positive semi-definite"),
        ((_t(0.5), torch.zeros(1, 3, dtype=F64),
          torch.full((1, 3, 3), float("nan"), dtype=F64)), {}, ValueError, "cov must be finite"),
        ((_t(0.5), torch.zeros(1, 3, dtype=torch.complex128)), {}, TypeError, "y has dtype"),
        ((_t(0.5), torch.zeros(1, 3, dtype=F64), torch.eye(3, dtype=torch.complex64)[None]), {},
         TypeError, "cov has dtype"),
        ((_t(0.5).to(torch.complex128), torch.zeros(1, 3, dtype=F64)), {}, TypeError,
         "t has dtype"),
        ((_t(0.5), torch.zeros(1, 3, dtype=F64, device="meta")), {}, ValueError, "y is on"),
        ((torch.zeros(0, dtype=F64), torch.zeros(0, 3, dtype=F64)), {}, ValueError, "K = 0"),
        ((torch.zeros(0, dtype=F64), torch.zeros(0, 3, dtype=F64)), dict(method="product"),
         ValueError, "K = 0"),
        ((_t(0.5), torch.zeros(1, 3, dtype=F64)), dict(method="joint"), ValueError, "method"),
        ((_t(0.5), torch.zeros(1, 3, dtype=F64)), dict(include_prior=True), ValueError,
         "include_prior"),
        ((_t(0.5), torch.zeros(1, 3, dtype=F64)), dict(observe="accel"), ValueError, "observe"),
        ((_t(0.5), torch.zeros(1, 1, dtype=F64)), dict(dofs=[3]), ValueError, "dofs"),
        ((_t(0.5), torch.zeros(1, 2, dtype=F64)), dict(dofs=[1, 1]), ValueError, "dofs"),
    ],
)
def test_bad_input_raises_naming_the_argument(prior, args, kwargs, exc, match):
    t, y, *cov = args  # (t, y[, cov]) in the cases above: y first, t and cov by keyword
    kwargs = dict(kwargs, t=t, **({"cov": cov[0]} if cov else {}))
    with pytest.raises(exc, match=match):
        prior.condition(y, **kwargs)


def test_query_batch_that_does_not_broadcast_with_the_prior_batch_raises(gen):
    p = _prior(gen, batch=(2,))
    with pytest.raises(ValueError, match="batch_shape"):
        p.condition(torch.zeros(3, 1, 3, dtype=F64), t=torch.rand(3, 1, dtype=F64))

"""``ProMP.at(t)`` and ``ProMP.weight_distribution`` as torch distributions, checked
against dense ``MultivariateNormal`` oracles."""

from __future__ import annotations

import pytest
import torch
from conftest import dense_H, random_promp
from torch import nn
from torch.distributions import Independent, MultivariateNormal, kl_divergence

import torchpromp as tp
from torchpromp._linalg import one_thread

F64 = torch.float64
TOL = dict(rtol=1e-10, atol=1e-10)


def _dense(p: tp.ProMP, t: torch.Tensor) -> MultivariateNormal:
    """The slow way: the joint Gaussian of the flattened trajectory from a dense H."""
    d = p.n_dof
    H = dense_H(p.basis, t, float(p.duration), d, "position", None)  # (T d, n)
    cov = H @ p.cov @ H.mT + torch.block_diag(*[p.noise_cov] * t.shape[0])
    return MultivariateNormal(p.mean @ H.mT, 0.5 * (cov + cov.mT))


def _pair(gen, batch=(3,), d=2, nf=4):
    p = random_promp(gen, d=d, nf=nf, batch=batch, noise=True)
    q = random_promp(gen, d=d, nf=nf, batch=batch)
    q = tp.ProMP(q.mean, q.cov, p.basis, p.duration, p.noise_cov)
    return p, q


def test_at_is_the_joint_trajectory_gaussian(gen):
    p, q = _pair(gen)
    t = torch.linspace(0, 2, 7, dtype=F64)
    dist, ref = p.at(t), _dense(p, t)
    assert dist.batch_shape == (3,) and dist.event_shape == (7, 2) and dist.has_rsample
    y = ref.sample((5,)).unflatten(-1, (7, 2))  # (5, 3, T, d)
    torch.testing.assert_close(dist.log_prob(y), ref.log_prob(y.flatten(-2)), **TOL)
    torch.testing.assert_close(dist.entropy(), ref.entropy(), **TOL)
    torch.testing.assert_close(dist.mean.flatten(-2), ref.mean, **TOL)
    torch.testing.assert_close(dist.variance.flatten(-2), ref.variance, **TOL)
    torch.testing.assert_close(dist.stddev, dist.variance.sqrt(), rtol=0, atol=0)
    # the KL registered for pairs dispatches through torch.distributions.kl_divergence
    kl = kl_divergence(dist, q.at(t))
    torch.testing.assert_close(kl, kl_divergence(ref, _dense(q, t)), **TOL)
    assert (kl > 0).all() and torch.allclose(kl_divergence(dist, dist), torch.zeros(3, dtype=F64),
                                              atol=1e-10)


def test_at_one_time_is_the_marginal(gen):
    p, q = _pair(gen)
    t = torch.tensor([0.8], dtype=F64)
    mean, cov = p.marginals(t)
    ref = MultivariateNormal(mean[..., 0, :], cov[..., 0, :, :])
    mq, cq = q.marginals(t)
    ref_q = MultivariateNormal(mq[..., 0, :], cq[..., 0, :, :])
    y = ref.sample((4,))
    torch.testing.assert_close(p.at(t).log_prob(y.unsqueeze(-2)), ref.log_prob(y), **TOL)
    torch.testing.assert_close(p.at(t).entropy(), ref.entropy(), **TOL)
    # T = 1 < Nf: the trajectory KL needs T >= Nf, so it is compared on the full grid
    # above; here the marginal KL of the joint at every step, against the marginals
    t2 = torch.linspace(0, 2, 9, dtype=F64)
    m2, c2 = p.marginals(t2)
    joint = _dense(p, t2)
    for k in range(9):
        sl = slice(2 * k, 2 * k + 2)
        torch.testing.assert_close(joint.covariance_matrix[..., sl, sl], c2[..., k, :, :], **TOL)
        torch.testing.assert_close(joint.mean[..., sl], m2[..., k, :], **TOL)
    with pytest.raises(ValueError, match="same times"):
        kl_divergence(p.at(t2), q.at(t2 * 0.5))
    assert ref_q.batch_shape == (3,)


def test_at_composes_with_torch_distributions(gen):
    p, _ = _pair(gen)
    t = torch.linspace(0, 2, 5, dtype=F64)
    ind = Independent(p.at(t), 1)  # the batch of 3 as one event
    y = p.at(t).sample((2,))
    assert y.shape == (2, 3, 5, 2) and ind.event_shape == (3, 5, 2)
    torch.testing.assert_close(ind.log_prob(y), p.at(t).log_prob(y).sum(-1), rtol=0, atol=0)
    mix = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(torch.tensor([0.2, 0.3, 0.5], dtype=F64)), p.at(t))
    x = y[:, 0]  # (2, T, d): one trajectory per sample, scored by every component
    ref = torch.logsumexp(p.at(t).log_prob(x[:, None]) + torch.tensor(
        [0.2, 0.3, 0.5], dtype=F64).log(), -1)
    torch.testing.assert_close(mix.log_prob(x), ref, **TOL)


def test_validate_args_follows_torch(gen):
    p, _ = _pair(gen, batch=())
    t = torch.linspace(0, 2, 5, dtype=F64)
    y = torch.zeros(5, 2, dtype=F64)
    y[2, 1] = float("nan")
    with pytest.raises(ValueError, match="support"):
        p.at(t, validate_args=True).log_prob(y)
    with pytest.raises(ValueError):  # wrong event shape
        p.at(t, validate_args=True).log_prob(torch.zeros(4, 2, dtype=F64))
    # the ProMP's own value checks follow its validate_args; with both off, unchecked
    unchecked = tp.ProMP(p.mean, p.cov, p.basis, p.duration, p.noise_cov, validate_args=False)
    assert unchecked.at(t, validate_args=False).log_prob(y).isnan()


def test_noise_free_trajectories_have_samples_but_no_density(gen):
    p = random_promp(gen, d=2, nf=4)
    t = torch.linspace(0, 2, 6, dtype=F64)
    assert p.at(t).rsample((3,)).shape == (3, 6, 2)
    for fn in (lambda d: d.log_prob(d.mean), lambda d: d.entropy(),
               lambda d: kl_divergence(d, d)):
        with pytest.raises(ValueError, match="no density"):
            fn(p.at(t))


def test_hard_via_point_posteriors_have_a_finite_trajectory_density(gen):
    p, _ = _pair(gen, batch=())
    post = p.condition(torch.zeros(1, 2, 2, dtype=F64),
                       t=torch.tensor([[0.5, 1.5]], dtype=F64))[0]  # hard: Sigma is singular
    t = torch.linspace(0, 2, 8, dtype=F64)
    dist, ref = post.at(t), _dense(post, t)
    y = ref.sample((3,)).unflatten(-1, (8, 2))
    torch.testing.assert_close(dist.log_prob(y), ref.log_prob(y.flatten(-2)), rtol=1e-8,
                               atol=1e-8)
    torch.testing.assert_close(dist.entropy(), ref.entropy(), rtol=1e-8, atol=1e-8)


def test_rsample_gradients_pass_gradcheck(gen):
    p = random_promp(gen, d=2, nf=3, noise=True)
    t = torch.linspace(0, 2, 4, dtype=F64)
    mean0 = p.mean.clone().requires_grad_()
    tril0 = torch.linalg.cholesky(p.cov).clone().requires_grad_()

    def draw(mean, tril):
        q = tp.ProMP(mean, basis=p.basis, duration=p.duration, noise_cov=p.noise_cov,
                     scale_tril=tril.tril())
        with torch.random.fork_rng():
            torch.manual_seed(0)
            return q.at(t).rsample((2,))

    assert torch.autograd.gradcheck(draw, (mean0, tril0))
    cov0 = p.cov.clone().requires_grad_()

    def draw_cov(mean, cov):
        q = tp.ProMP(mean, 0.5 * (cov + cov.mT), p.basis, p.duration, p.noise_cov,
                     validate=False)
        with torch.random.fork_rng():
            torch.manual_seed(0)
            return q.at(t).rsample((2,))

    assert torch.autograd.gradcheck(draw_cov, (mean0, cov0))


def test_weight_distribution_is_a_multivariate_normal(gen):
    p = random_promp(gen, d=2, nf=3, batch=(2,))
    wd = p.weight_distribution
    assert isinstance(wd, MultivariateNormal) and wd.batch_shape == (2,)
    torch.testing.assert_close(wd.covariance_matrix, p.cov, **TOL)
    ref = MultivariateNormal(p.mean, p.cov)
    torch.testing.assert_close(kl_divergence(wd, ref), torch.zeros(2, dtype=F64), rtol=0,
                               atol=1e-10)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_at_follows_the_device(gen):
    p, q = _pair(gen)
    p, q = p.cuda(), q.cuda()
    t = torch.linspace(0, 2, 6, dtype=F64, device="cuda")
    dist = p.at(t)
    y = dist.rsample((2,))
    assert y.device.type == "cuda" and dist.log_prob(y).device.type == "cuda"
    assert kl_divergence(dist, q.at(t)).device.type == "cuda"
    assert p.weight_distribution.mean.device.type == "cuda"


def test_a_policy_head_trains_to_the_data_entropy():
    """An MLP predicts a ProMP (mean weights and a Cholesky factor) from a context and
    is fitted by maximum likelihood with Adam. The data come from a known contextual
    ProMP, so the best reachable expected loss is the data's entropy per trajectory
    (-39.6 nats): on held-out contexts the trained head must get within 1 nat of it
    (it starts 13 nats above)."""
    torch.manual_seed(0)
    d, nf, n_t = 2, 4, 12
    n = d * nf
    basis = tp.GaussianBasis(nf)
    t = torch.linspace(0, 1, n_t, dtype=F64)
    noise = 1e-3 * torch.eye(d, dtype=F64)
    a_true = 0.5 * torch.randn(n, 2, dtype=F64)
    l_true = 0.1 * torch.eye(n, dtype=F64) + 0.02 * torch.randn(n, n, dtype=F64).tril()

    def truth(c):
        return tp.ProMP(c @ a_true.mT, basis=basis, noise_cov=noise,
                        scale_tril=l_true.expand(c.shape[0], n, n))

    ctx, ctx_test = torch.rand(2, 256, 2, dtype=F64) * 2 - 1
    y, y_test = truth(ctx).at(t).sample(), truth(ctx_test).at(t).sample()
    floor = truth(ctx_test).at(t).entropy().mean().item()  # -39.6 nats

    class Head(nn.Module):
        """Context -> mean weights (an MLP); a learnt Cholesky factor, shared."""

        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(2, 64), nn.Tanh(), nn.Linear(64, n))
            self.raw = nn.Parameter(torch.zeros(n, n))

        def forward(self, c):
            diag = nn.functional.softplus(self.raw.diagonal()) + 1e-4
            tril = self.raw.tril(-1) + torch.diag(diag)
            return tp.ProMP(self.net(c), basis=basis, noise_cov=noise,
                            scale_tril=tril.expand(c.shape[0], n, n))

    head = Head().double()
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    losses = []
    with one_thread():  # small ops: threads only contend on a shared machine
        for _ in range(400):
            opt.zero_grad()
            loss = -head(ctx).at(t).log_prob(y).mean()
            loss.backward()
            opt.step()
            losses.append(loss.item())
    with torch.no_grad():
        held_out = -head(ctx_test).at(t).log_prob(y_test).mean().item()
    assert losses[0] > floor + 10
    assert held_out < floor + 1.0, (held_out, floor)

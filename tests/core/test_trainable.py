"""What trains: fitted models hold their fitted tensors as buffers unless asked; the
dtype of ``ProMP.fit``."""

from __future__ import annotations

import pytest
import torch
from conftest import random_promp
from torch import nn

import torchpromp as tp

F64 = torch.float64


@pytest.fixture(scope="module")
def prior():
    basis = tp.GaussianBasis(5)
    return tp.from_endpoints([0.0, 0.0], [0.4, 0.3], basis, prior_var=0.5, fixed_t=[0.5],
                             noise_cov=1e-4)


def test_fitted_contextual_promp_has_no_parameters_unless_asked(prior):
    gen = torch.Generator().manual_seed(0)
    ctx = tp.ContextualProMP.fit_synthetic(prior, [0.25], degree=2, n_samples=60,
                                           generator=gen, intercept=True)
    assert list(ctx.parameters()) == [] and not ctx.trainable
    assert {"K_w", "Lambda", "Lambda_0"} <= set(dict(ctx.named_buffers()))

    class Policy(nn.Module):  # a network that predicts the context, holding the fit
        def __init__(self):
            super().__init__()
            self.net = nn.Linear(3, 2).double()
            self.ctx = ctx

    policy = Policy()
    assert {n for n, _ in policy.named_parameters()} == {"net.weight", "net.bias"}
    # still differentiable in its input
    y = torch.full((1, 1, 2), 0.2, dtype=F64, requires_grad=True)
    ctx(y).mean.sum().backward()
    assert y.grad is not None and y.grad.abs().sum() > 0
    # asked for: the same values as parameters, an optimiser moves them
    trained = tp.ContextualProMP.fit_synthetic(prior, [0.25], degree=2, n_samples=60,
                                               generator=torch.Generator().manual_seed(0),
                                               intercept=True, trainable=True)
    names = {n for n, _ in trained.named_parameters()}
    assert names == {"K_w", "Lambda", "Lambda_0"}
    assert torch.equal(trained.K_w, ctx.K_w) and torch.equal(trained.Lambda, ctx.Lambda)
    before = trained.K_w.detach().clone()
    opt = torch.optim.SGD(trained.parameters(), lr=0.1)
    trained(y.detach()).mean.square().sum().backward()
    opt.step()
    assert not torch.equal(trained.K_w, before)
    # and back
    assert list(trained.set_trainable(False).parameters()) == []


def test_contextual_state_dict_round_trips_between_buffers_and_parameters(prior):
    gen = torch.Generator().manual_seed(1)
    ctx = tp.ContextualProMP.fit_synthetic(prior, [0.25], degree=2, n_samples=60,
                                           generator=gen)
    other = tp.ContextualProMP(prior, [0.25], degree=2, trainable=True)
    other.load_state_dict(ctx.state_dict())
    assert other.trainable and torch.equal(other.K_w, ctx.K_w)
    back = tp.ContextualProMP(prior, [0.25], degree=2)
    back.load_state_dict(other.state_dict())
    assert not back.trainable and torch.equal(back.Lambda, ctx.Lambda)
    y = torch.full((2, 1, 2), 0.1, dtype=F64)
    torch.testing.assert_close(back(y).cov, ctx(y).cov, rtol=0, atol=0)


def test_gradient_fits_leave_the_model_trainable(prior):
    gen = torch.Generator().manual_seed(2)
    ctx = tp.ContextualProMP.fit_synthetic(prior, [0.25], degree=1, n_samples=40,
                                           generator=gen)
    data = tp.synthesize(ctx.prior, ctx.explore_t, 40, 0.2, gen, "product")
    ctx.fit_autograd(data, steps=2)
    assert ctx.trainable and {n for n, _ in ctx.named_parameters()} == {"K_w", "Lambda"}


def test_fitted_promp_has_no_parameters_unless_asked(gen):
    p = random_promp(gen, d=2, nf=4, noise=True)
    t = torch.linspace(0, 2, 30, dtype=F64)
    demos = p.sample((12,), t=t, generator=gen)
    basis = tp.GaussianBasis(4)
    fit = tp.ProMP.fit(t, demos, basis)
    assert list(fit.parameters()) == []
    trainable = tp.ProMP.fit(t, demos, basis, trainable=True)
    assert {n for n, _ in trainable.named_parameters()} == {"mean", "cov_base"}
    torch.testing.assert_close(trainable.cov, fit.cov, rtol=0, atol=0)
    again = tp.ProMP.from_state_dict(trainable.state_dict())
    torch.testing.assert_close(again.mean, fit.mean, rtol=0, atol=0)


def test_fit_follows_the_demonstrations_dtype_unless_given(gen):
    p = random_promp(gen, d=2, nf=4, noise=True)
    t = torch.linspace(0, 2, 30, dtype=F64)
    demos = p.sample((12,), t=t, generator=gen).float()
    basis = tp.GaussianBasis(4)
    f32 = tp.ProMP.fit(t.float(), demos, basis)
    assert f32.dtype == torch.float32
    y64 = torch.zeros(30, 2, dtype=F64)
    with pytest.raises(TypeError, match=r"dtype=torch.float64"):  # the error names the fix
        f32.log_prob(y64, t=t.float())
    f64 = tp.ProMP.fit(t, demos, basis, dtype=F64)
    assert f64.dtype == F64 and f64.log_prob(y64, t=t).dtype == F64
    ref = tp.ProMP.fit(t, demos.double(), basis)
    torch.testing.assert_close(f64.mean, ref.mean, rtol=0, atol=0)
    ragged = tp.ProMP.fit([t, t[:20]], [demos[0], demos[1, :20]], basis, dtype=F64)
    assert ragged.dtype == F64
    with pytest.raises(TypeError, match="dtype must be a floating"):
        tp.ProMP.fit(t, demos, basis, dtype=torch.int64)

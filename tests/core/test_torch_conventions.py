"""torch conventions of the maths layer (issue 16, issue 11): dtype promotion, demos of
different lengths, validation switch (vmap, torch.compile), parameters, the cached
Cholesky factor, shapes of condition, indexing, log_prob of velocities and states."""

from __future__ import annotations

import ast
import copy
import functools
import inspect
import itertools
import warnings

import pytest
import torch
from conftest import dense_H, random_promp, random_spd
from hypothesis import given
from hypothesis import strategies as st
from torch.distributions import MultivariateNormal

import torchpromp as tp
from torchpromp import promp as tp_promp
from torchpromp._linalg import as_tensor_like, get_validate_args, set_validate_args
from torchpromp.promp import ViaPointShapeWarning

F64 = torch.float64


_prior = functools.partial(random_promp, d=2, nf=5, noise=True)


# ------------------------------------------------------------ 1. dtype promotion
def test_lower_precision_and_integer_inputs_are_promoted_to_the_model_dtype(gen):
    p = _prior(gen)
    t64 = torch.linspace(0, 2, 7, dtype=F64)
    t32 = torch.linspace(0, 2, 7)  # float32, exactly representable grid? no: compare on it
    m32, c32 = p.marginals(t32)
    m64, c64 = p.marginals(t32.double())
    assert m32.dtype == F64 and c32.dtype == F64
    assert torch.equal(m32, m64) and torch.equal(c32, c64)
    assert torch.equal(p.mean_trajectory(torch.tensor([0, 1, 2])), p.mean_trajectory(
        torch.tensor([0.0, 1.0, 2.0], dtype=F64)))
    assert torch.equal(p.mean_trajectory([0, 1, 2]), p.mean_trajectory(t64[[0, 3, 6]]))
    y = torch.randn(2, 2, generator=gen, dtype=F64)
    cov = 1e-3 * torch.eye(2).expand(2, 2, 2)  # float32
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ViaPointShapeWarning)
        a = p.condition(y.float(), t=torch.tensor([0.5, 1.5]), cov=cov)
        b = p.condition(y.float().double(), t=torch.tensor([0.5, 1.5], dtype=F64), cov=cov.double())
    assert a.dtype == F64 and torch.equal(a.mean, b.mean) and torch.equal(a.cov, b.cov)
    traj = p.sample((3,), t=t64, generator=gen)
    assert torch.equal(p.log_prob(traj.float(), t=t32), p.log_prob(traj.float().double(),
                                                                  t=t32.double()))
    # constructor: a float32 noise (the default torch.eye) promotes into a float64 model
    q = tp.ProMP(p.mean, p.cov, p.basis, noise_cov=torch.eye(2) * 1e-2)
    assert q.noise_cov.dtype == F64


def test_lossy_inputs_are_refused_consistently(gen):
    p = _prior(gen).float()
    t = torch.tensor([0.5], dtype=F64)
    for call in (lambda: p.marginals(t), lambda: p.mean_trajectory(t),
                 lambda: p.condition(torch.zeros(1, 2), t=t),
                 lambda: p.condition(torch.zeros(1, 2, dtype=F64), t=torch.tensor([0.5])),
                 lambda: p.log_prob(torch.zeros(1, 2, dtype=F64), t=torch.tensor([0.5]))):
        with pytest.raises(TypeError, match="does not convert losslessly"):
            call()
    with pytest.raises(TypeError, match=r"noise_cov has dtype torch\.float64"):
        tp.ProMP(p.mean, p.cov, p.basis, noise_cov=torch.eye(2, dtype=F64))


def test_as_tensor_like_follows_torch_promotion():
    ref = torch.zeros(1, dtype=F64)
    assert as_tensor_like(1, ref, "x").dtype == F64
    assert as_tensor_like(torch.tensor([1], dtype=torch.int32), ref, "x").dtype == F64
    assert as_tensor_like(torch.tensor([1.5], dtype=torch.bfloat16), ref, "x").dtype == F64
    # a 0-dim float64 tensor converts into float32 like a Python number (torch's rule)
    f32 = torch.zeros(3)
    assert (f32 + torch.tensor(0.5, dtype=F64)).dtype == torch.float32
    assert as_tensor_like(torch.tensor(0.5, dtype=F64), f32, "x").dtype == torch.float32
    with pytest.raises(TypeError, match="does not convert losslessly"):
        as_tensor_like(torch.tensor([0.5], dtype=F64), f32, "x")
    half = torch.zeros(1, dtype=torch.float16)
    with pytest.raises(TypeError, match=r"x has dtype torch\.bfloat16"):
        as_tensor_like(torch.zeros(1, dtype=torch.bfloat16), half, "x")
    with pytest.raises(ValueError, match="x must be finite"):
        as_tensor_like([float("nan")], ref, "x")
    assert as_tensor_like([float("nan")], ref, "x", validate=False).isnan().all()
    with pytest.raises(ValueError, match="x is on meta"):
        as_tensor_like(torch.zeros(1, device="meta"), ref, "x")


# ---------------------------------------------- 2. demonstrations of different lengths
def _ragged(gen, lengths, d=2, nf=6, noise=0.05):
    basis = tp.GaussianBasis(nf)
    w_true = torch.randn(len(lengths), nf, d, generator=gen, dtype=F64)
    ts, ys = [], []
    for i, n_t in enumerate(lengths):
        end = 1.0 + 0.5 * i  # each demo its own duration and sampling
        t = torch.sort(torch.rand(n_t, generator=gen, dtype=F64)).values * end
        t[0], t[-1] = 0.0, end
        clean = basis(t / end) @ w_true[i]
        ys.append(clean + noise * torch.randn(n_t, d, generator=gen, dtype=F64))
        ts.append(t)
    return basis, ts, ys


def test_fit_on_demos_of_different_lengths_matches_per_demo_least_squares(gen):
    basis, ts, ys = _ragged(gen, [30, 55, 41])
    ridge = 1e-4
    p = tp.ProMP.fit(ts, ys, basis, ridge=ridge, cov_reg=1e-6)
    ws, sq, dof = [], 0.0, 0.0
    for t, y in zip(ts, ys, strict=True):  # the slow, obvious way: one solve per demo
        phi = basis(t / t[-1])
        a = phi.T @ phi + ridge * torch.eye(6, dtype=F64)
        w = torch.linalg.solve(a, phi.T @ y)  # (Nf, d)
        ws.append(w.T.reshape(-1))
        r = y - phi @ w
        sq = sq + r.T @ r
        dof += t.numel() - torch.trace(torch.linalg.solve(a, phi.T @ phi))
    w = torch.stack(ws)
    torch.testing.assert_close(p.mean, w.mean(0), rtol=0, atol=1e-10)
    torch.testing.assert_close(p.cov, torch.cov(w.T) + 1e-6 * torch.eye(12, dtype=F64),
                               rtol=0, atol=1e-10)
    torch.testing.assert_close(p.noise_cov, sq / dof + 1e-10 * torch.eye(2, dtype=F64),
                               rtol=1e-10, atol=0)
    assert p.duration.item() == pytest.approx((1.0 + 1.5 + 2.0) / 3)
    assert tp.ProMP.fit(ts, ys, basis, duration=4.0).duration.item() == 4.0


def test_fit_with_equal_length_lists_equals_the_stacked_fit(gen):
    basis = tp.GaussianBasis(5)
    t = torch.linspace(0, 1.5, 20, dtype=F64)
    demos = torch.randn(4, 20, 3, generator=gen, dtype=F64)
    a = tp.ProMP.fit(t, demos, basis)
    b = tp.ProMP.fit([t] * 4, list(demos), basis)
    for x, y in ((a.mean, b.mean), (a.cov, b.cov), (a.noise_cov, b.noise_cov),
                 (a.duration, b.duration)):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-14)


def test_ragged_noise_estimate_is_unbiased(gen):
    # many short demonstrations: a biased (divide by sum T) estimate would be ~25 % low
    basis, ts, ys = _ragged(gen, [8, 10, 12, 9] * 50, d=1, nf=5, noise=0.1)
    p = tp.ProMP.fit(ts, ys, basis, ridge=1e-10)
    assert p.noise_cov.item() == pytest.approx(0.01, rel=0.08)


@pytest.mark.parametrize("t,demos,exc,match", [
    (torch.zeros(3), [torch.zeros(3, 1)], ValueError, "list of 1 time vectors"),
    ([torch.linspace(0, 1, 3)], [torch.zeros(4, 1)], ValueError, r"demos\[0\] must have shape"),
    ([torch.linspace(0, 1, 3)] * 2, [torch.zeros(3, 1), torch.zeros(3, 2)], ValueError,
     r"demos\[1\]"),
    ([torch.tensor([0.0, 2.0, 1.0])], [torch.zeros(3, 1)], ValueError, r"t\[0\] must lie"),
    ([], [], ValueError, "at least one"),
    ([torch.linspace(0, 1, 3)], [torch.zeros(3, 1, dtype=torch.long)], TypeError,
     "floating-point"),
])
def test_ragged_fit_refuses_bad_input_naming_it(t, demos, exc, match):
    with pytest.raises(exc, match=match):
        tp.ProMP.fit(t, demos, tp.GaussianBasis(3))


# ---------------------------------------------------- 3. trajectory-space KL
def _dense_traj(p, t, noise):
    """The trajectory distribution N(H mu, H Sigma H^T + I kron R), built densely."""
    d = p.n_dof
    h = dense_H(p.basis, t, p.duration.item(), d)  # (T d, n)
    cov = h @ p.cov @ h.mT + torch.kron(torch.eye(t.numel(), dtype=F64), noise)
    return MultivariateNormal(p.mean @ h.mT, covariance_matrix=cov)


def test_kl_divergence_equals_the_dense_trajectory_kl(gen):
    p, q = _prior(gen, batch=(2,)), _prior(gen)
    t = torch.linspace(0, 2, 9, dtype=F64)
    noise = random_spd(2, gen, F64, scale=1e-2)
    got = tp_kl(p, q, t, noise)
    want = torch.distributions.kl_divergence(_dense_traj(p, t, noise), _dense_traj(q, t, noise))
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)
    # default noise: the ProMPs' noise_cov when they agree
    q2 = tp.ProMP(q.mean, q.cov, q.basis, q.duration, p.noise_cov)
    want = torch.distributions.kl_divergence(_dense_traj(p, t, p.noise_cov),
                                             _dense_traj(q2, t, p.noise_cov))
    torch.testing.assert_close(tp_kl(p, q2, t), want, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="different noise_cov"):
        tp_kl(p, q, t)


def tp_kl(*args, **kwargs):
    from torchpromp.divergence import kl_divergence
    return kl_divergence(*args, **kwargs)


def test_kl_divergence_in_weight_space_equals_torch_distributions(gen):
    p, q = _prior(gen, batch=(3,)), _prior(gen)
    want = torch.distributions.kl_divergence(p.weight_distribution, q.weight_distribution)
    torch.testing.assert_close(tp_kl(p, q, space="weights"), want, rtol=1e-10, atol=1e-10)
    pinned = p.condition(torch.zeros(1, 5, 2, dtype=F64),
                         t=torch.linspace(0, 2, 5, dtype=F64)[None])  # 10 hard constraints, n = 10
    with pytest.raises(ValueError, match="not full rank"):
        tp_kl(pinned, q, space="weights")


def test_kl_divergence_is_stable_for_hard_conditioned_contextual_promps():
    basis = tp.GaussianBasis(8)
    prior = tp.from_endpoints([0.0, 0.0], [1.0, 1.0], basis, prior_var=0.1)
    ctx = tp.ContextualProMP.fit_synthetic(prior, [0.3, 0.7], 2, 100, 0.0,
                                           generator=torch.Generator().manual_seed(0))
    y = prior.mean_trajectory(ctx.explore_t) + 0.05
    with torch.no_grad():
        model, exact = ctx(y[None]), ctx.exact(y[None])
    # the model is exact here: its weight-space KL is all jitter (thousands one way,
    # ~10 the other), the trajectory-space KL is round-off both ways
    kd = torch.distributions.kl_divergence
    assert kd(model.weight_distribution, exact.weight_distribution).item() > 1.0
    assert tp_kl(model, exact).item() < 1e-8 and tp_kl(exact, model).item() < 1e-8
    assert tp_kl(exact, exact).item() == 0.0 and tp_kl(model, copy.deepcopy(model)).item() == 0.0
    # nearly equal ProMPs: nearly 0 both ways (the weight-space KL gave 3.67 and 100.6)
    near = tp.ProMP(exact.mean + 1e-9, exact.cov, basis, exact.duration)
    assert tp_kl(near, exact).item() < 1e-6 and tp_kl(exact, near).item() < 1e-6


@given(bp=st.lists(st.integers(1, 3), max_size=2), keep=st.lists(st.booleans(), min_size=2,
                                                                  max_size=2),
       drop=st.integers(0, 2), seed=st.integers(0, 2**16))
def test_kl_divergence_broadcasts_like_per_element_calls(bp, keep, drop, seed):
    gen = torch.Generator().manual_seed(seed)
    # q's batch: p's with some dims set to 1 and some leading dims dropped (broadcastable)
    bq = [b if k else 1 for b, k in zip(bp, keep, strict=False)][drop:]
    p, q = _prior(gen, batch=tuple(bp)), _prior(gen, batch=tuple(bq))
    t = torch.linspace(0, 2, 6, dtype=F64)
    got = tp_kl(p, q, t, 1e-2)
    shape = torch.broadcast_shapes(p.batch_shape, q.batch_shape)
    assert got.shape == shape
    pm, qm = p.mean.expand(*shape, 10), q.mean.expand(*shape, 10)
    pc, qc = p.cov.expand(*shape, 10, 10), q.cov.expand(*shape, 10, 10)
    for i in itertools.product(*(range(n) for n in shape)):
        one = tp_kl(tp.ProMP(pm[i], pc[i], p.basis, p.duration),
                    tp.ProMP(qm[i], qc[i], q.basis, q.duration), t, 1e-2)
        torch.testing.assert_close(got[i], one, rtol=1e-10, atol=1e-12)


def test_kl_divergence_is_differentiable(gen):
    p, q = _prior(gen), _prior(gen)
    t = torch.linspace(0, 2, 6, dtype=F64)
    mean = p.mean.clone().requires_grad_(True)

    def f(m):
        return tp_kl(tp.ProMP(m, p.cov, p.basis, p.duration), q, t, 1e-2)

    assert torch.autograd.gradcheck(f, (mean,))


# ------------------------------------------------ 4 / issue 15. condition shapes
def test_one_dimensional_t_with_two_dimensional_y_warns_with_both_readings(gen):
    p = _prior(gen)
    y = torch.zeros(3, 2, dtype=F64)
    t = torch.tensor([0.5, 1.0, 1.5], dtype=F64)
    with pytest.warns(ViaPointShapeWarning, match=r"ONE query with K = 3.*t \(3, 1\)"):
        post = p.condition(y, t=t)
    assert post.batch_shape == ()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one = p.condition(y[None], t=t[None])  # unambiguous spellings: no warning
        many = p.condition(y[:, None], t=t[:, None])
        p.condition(y[:1], t=t[:1])
    assert one.batch_shape == (1,) and many.batch_shape == (3,)
    torch.testing.assert_close(one.mean[0], post.mean, rtol=0, atol=1e-14)


def test_condition_on_an_empty_batch_returns_an_empty_result(gen):
    p = _prior(gen)
    post = p.condition(torch.zeros(0, 2, 2, dtype=F64), t=torch.zeros(0, 2, dtype=F64),
                       cov=1e-2 * torch.eye(2, dtype=F64).expand(0, 2, 2, 2))
    assert post.batch_shape == (0,) and post.mean.shape == (0, 10)
    assert post.marginals(torch.linspace(0, 2, 3, dtype=F64))[1].shape == (0, 3, 2, 2)


# ---------------------------------------------------------------- 5. indexing
def test_indexing_an_unbatched_promp_raises_index_error(gen):
    with pytest.raises(IndexError, match="unbatched"):
        _prior(gen)[5]
    with pytest.raises(IndexError, match="unbatched"):
        _prior(gen)[:, None]
    assert _prior(gen, batch=(3,))[1].batch_shape == ()
    p = _prior(gen)
    assert p[None].batch_shape == (1,) and torch.equal(p[None].mean[0], p.mean)


# ------------------------------------------ 6. log_prob of velocities and states
@pytest.mark.parametrize("observe", ["position", "velocity", "state"])
def test_log_prob_of_velocities_and_states_matches_the_dense_gaussian(gen, observe):
    p = _prior(gen, batch=(2,))
    t = torch.linspace(0, 2, 6, dtype=F64)
    m = 2 if observe != "state" else 4
    noise = random_spd(m, gen, F64, scale=1e-2)
    h = dense_H(p.basis, t, 2.0, 2, observe)  # (T m, n)
    dense = MultivariateNormal(p.mean @ h.mT, h @ p.cov @ h.mT
                               + torch.kron(torch.eye(6, dtype=F64), noise))
    y = dense.sample((3,)).reshape(3, 2, 6, m)
    torch.testing.assert_close(p.log_prob(y, t=t, observe=observe, noise=noise),
                               dense.log_prob(y.flatten(-2)), rtol=1e-10, atol=1e-9)
    if observe != "position":
        with pytest.raises(ValueError, match="needs noise"):
            p.log_prob(y, t=t, observe=observe)


# --------------------------------------------------- 7. from_endpoints noise_cov
def test_from_endpoints_takes_a_noise_cov_for_log_prob():
    basis = tp.GaussianBasis(6)
    p = tp.from_endpoints([0.0, 0.0], [1.0, 0.5], basis, 0.3, fixed_t=[0.5], noise_cov=1e-3)
    ref = tp.from_endpoints([0.0, 0.0], [1.0, 0.5], basis, 0.3, fixed_t=[0.5])
    torch.testing.assert_close(p.noise_cov, 1e-3 * torch.eye(2, dtype=F64), rtol=0, atol=0)
    assert torch.equal(p.mean, ref.mean) and torch.equal(p.cov, ref.cov)
    t = torch.linspace(0, 1, 5, dtype=F64)
    want = tp.ProMP(ref.mean, ref.cov, basis, noise_cov=1e-3 * torch.eye(2, dtype=F64))
    y = p.mean_trajectory(t)
    torch.testing.assert_close(p.log_prob(y, t=t), want.log_prob(y, t=t), rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"noise_cov must be a number or have shape \(2, 2\)"):
        tp.from_endpoints([0.0, 0.0], [1.0, 0.5], basis, 0.3, noise_cov=torch.eye(3))


def test_promp_and_init_do_not_import_each_other():
    tree = ast.parse(inspect.getsource(tp_promp))
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "init" not in imported and "prior" not in imported
    assert not hasattr(tp.ProMP, "from_endpoints")  # one signature: tp.from_endpoints


# -------------------------------------------------------------- 8. parameters
def test_parameters_given_as_nn_parameters_are_optimised(gen):
    base = _prior(gen)
    t = torch.linspace(0, 2, 10, dtype=F64)
    demos = base.sample((20,), t=t, generator=gen) + 0.7
    p = tp.ProMP(torch.nn.Parameter(torch.zeros(10, dtype=F64)), base.cov, base.basis,
                 base.duration, base.noise_cov)
    names = [n for n, _ in p.named_parameters()]
    assert names == ["mean"] and "cov_base" in dict(p.named_buffers())
    opt = torch.optim.Adam(p.parameters(), lr=0.05)
    losses = []
    for _ in range(30):
        opt.zero_grad()
        loss = -p.log_prob(demos, t=t).mean()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    q = tp.ProMP(torch.nn.Parameter(torch.zeros(10, dtype=F64)), base.cov, base.basis,
                 base.duration, base.noise_cov)
    q.load_state_dict(p.state_dict())
    assert torch.equal(q.mean, p.mean) and isinstance(q.mean, torch.nn.Parameter)
    assert torch.equal(tp.ProMP.from_state_dict(p.state_dict()).mean, p.mean)


# ------------------------------------------------ (a) the cached Cholesky factor
def test_scale_tril_is_cached_and_invalidated_by_every_change(gen):
    p = _prior(gen)
    chol = p.scale_tril
    assert p.scale_tril is chol  # kept
    torch.testing.assert_close(chol, torch.linalg.cholesky(p.cov), rtol=0, atol=1e-14)
    # in place (version counter)
    p.cov_base.mul_(2.0)
    torch.testing.assert_close(p.scale_tril, torch.linalg.cholesky(p.cov), rtol=0, atol=1e-14)
    # load_state_dict copies in place
    other = _prior(gen)
    p.load_state_dict(other.state_dict())
    torch.testing.assert_close(p.scale_tril, other.scale_tril, rtol=0, atol=0)
    # replacing the buffer
    p.cov_base = 3.0 * other.cov_base
    torch.testing.assert_close(p.scale_tril, 3.0**0.5 * other.scale_tril, rtol=1e-14, atol=0)
    # .to() converts it
    assert p.float().scale_tril.dtype == torch.float32
    # rsample and weight_distribution use the kept factor
    q = _prior(gen)
    chol = q.scale_tril
    assert q.weight_distribution._unbroadcasted_scale_tril is chol


def test_scale_tril_keeps_no_stale_graph(gen):
    p = _prior(gen)
    cov = torch.nn.Parameter(p.cov.clone())
    q = tp.ProMP(p.mean, cov, p.basis, p.duration, p.noise_cov)
    with torch.no_grad():
        assert not q.scale_tril.requires_grad  # cached without a graph
    chol = q.scale_tril
    assert chol.requires_grad  # recomputed with a graph, not cached
    assert q.scale_tril is not chol
    chol.sum().backward()
    g_ref = torch.autograd.grad(torch.linalg.cholesky(cov).sum(), cov)[0]
    torch.testing.assert_close(cov.grad, g_ref, rtol=1e-10, atol=1e-12)
    # an optimiser step changes cov in place: the no-grad cache is invalidated
    with torch.no_grad():
        before = q.scale_tril
        cov.mul_(4.0)
        torch.testing.assert_close(q.scale_tril, 2.0 * before, rtol=1e-14, atol=0)


# ---------------------------------------------------- 9. validation switch
def test_set_validate_args_is_global_and_a_context_manager(gen):
    p = _prior(gen)
    bad = torch.tensor([5.0], dtype=F64)  # outside the duration
    assert get_validate_args()
    with set_validate_args(False):
        assert not get_validate_args()
        p.marginals(bad)  # not checked
        with pytest.raises(ValueError, match="t must lie in"):
            tp.ProMP(p.mean, p.cov, p.basis, p.duration, validate_args=True).marginals(bad)
    assert get_validate_args()
    with pytest.raises(ValueError, match="t must lie in"):
        p.marginals(bad)
    q = tp.ProMP(p.mean, p.cov, p.basis, p.duration, validate_args=False)
    q.marginals(bad)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ViaPointShapeWarning)
        post = q.condition(torch.zeros(2, 2, dtype=F64), t=torch.tensor([0.5, 1.0], dtype=F64))
    assert post.validate_args is False
    post.marginals(bad)  # inherited


def test_vmap_over_via_points_works_with_validation_off(gen):
    p = _prior(gen)
    t = torch.tensor([[0.5, 1.5]], dtype=F64)
    tq = torch.linspace(0, 2, 7, dtype=F64)
    ys = torch.randn(4, 1, 2, 2, generator=gen, dtype=F64)

    def f(y):
        post = p.condition(y, t=t)
        return post.mean_trajectory(tq), post.variance_trajectory(tq)

    with pytest.raises(RuntimeError, match="data-dependent control flow"):
        torch.func.vmap(f)(ys)
    with set_validate_args(False):
        mean, var = torch.func.vmap(f)(ys)
    ref = p.condition(ys, t=t)
    torch.testing.assert_close(mean, ref.mean_trajectory(tq), rtol=0, atol=1e-12)
    torch.testing.assert_close(var, ref.variance_trajectory(tq), rtol=0, atol=1e-12)


@pytest.mark.skipif(not hasattr(torch, "compile"), reason="torch.compile unavailable")
def test_condition_and_mean_trajectory_compile_without_graph_breaks(gen):
    p = _prior(gen)
    t = torch.tensor([[0.5, 1.5]], dtype=F64)
    tq = torch.linspace(0, 2, 7, dtype=F64)
    y = torch.randn(1, 2, 2, generator=gen, dtype=F64)

    def f(t, y):
        return p.condition(y, t=t).mean_trajectory(tq)

    torch._dynamo.reset()
    # fullgraph=True raises on any graph break; the "eager" backend keeps the test fast
    # (what is checked is the capture, not the code generation)
    with set_validate_args(False):
        out = torch.compile(f, fullgraph=True, backend="eager")(t, y)
    torch.testing.assert_close(out, f(t, y), rtol=0, atol=1e-12)


# ------------------------------------------------- one argument order (issue 27)
def test_values_come_first_and_times_are_keywords(gen):
    p = _prior(gen)
    t = torch.linspace(0, 2, 6, dtype=F64)
    g = torch.Generator().manual_seed(3)
    y = p.sample((3,), t=t, generator=g)  # sample_shape first, as torch has it
    assert y.shape == (3, 6, 2)
    torch.testing.assert_close(p.log_prob(y, t=t), p.at(t).log_prob(y), rtol=0, atol=0)
    post = p.condition(y[0, :2][None], t=t[:2][None])  # what is conditioned on first
    assert post.batch_shape == (1,)
    assert p.trajectory(p.mean, t=t).shape == (6, 2)
    with pytest.raises(TypeError, match="'t'"):
        p.sample((3,))  # the habit of torch.distributions now says what is missing
    with pytest.raises(TypeError, match="'t'"):
        p.sample(t)  # the old order: t is missing
    with pytest.raises(TypeError, match="times go in t="):
        p.sample(t, t=t)  # times as sample_shape are refused with the fix in the message
    with pytest.raises(TypeError):
        p.condition(t[:2][None], y[0, :2][None])  # t is keyword-only

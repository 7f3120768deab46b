"""Degenerate geometry thrown at every avoidance mode: obstacles on hard via-points,
on the mean, duplicated, far away; tiny and huge clearances; slab metrics; tight and
loose bounds. Nothing may crash (no NaN reaching LAPACK), statuses must be honest,
and the batched SCP must agree with its Clarabel reference."""

from __future__ import annotations

import functools
import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import torchpromp as tp
from torchpromp.avoid import AvoidStatus
from torchpromp.avoid import avoid as _avoid

# The oracles here are the paper's: distances in M = diag(v) / ||v|| (Section IV), which
# avoid() uses when asked by name; its default is the Euclidean M = diag(v).
avoid = functools.partial(_avoid, metric_norm="paper")

F64 = torch.float64


@pytest.fixture(scope="module")
def models():
    basis = tp.GaussianBasis(8)
    p = tp.from_endpoints(torch.zeros(2, dtype=F64), torch.full((2,), 0.4, dtype=F64),
                          basis, prior_var=1e-2, fixed_t=[0.0, 0.5, 1.0])
    post = p.condition(torch.tensor([[0.1, 0.2]], dtype=F64), t=torch.tensor([0.3], dtype=F64))
    return p, post


PLACES = ["via", "mean0", "mean_mid", "far", "dup", "start"]


@settings(max_examples=20, deadline=None, suppress_health_check=[
    HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(mode=st.sampled_from(["paper", "trajectory"]), hard=st.booleans(),
       places=st.lists(st.sampled_from(PLACES), min_size=1, max_size=3),
       radius=st.sampled_from([1e-9, 0.05, 0.3, 10.0]),
       metric=st.sampled_from([None, (1.0, 0.0), (8.0, 1.0)]),
       bound=st.sampled_from([None, 1e-3, 1.0, 50.0]))
def test_degenerate_geometry_never_crashes_and_reports_honestly(models, mode, hard, places,
                                                               radius, metric, bound):
    prior, post = models
    p = post if hard else prior
    t = torch.linspace(0, 1, 21, dtype=F64)
    ym = p.mean_trajectory(t)
    where = {"via": torch.tensor([0.1, 0.2], dtype=F64), "mean0": ym[0], "mean_mid": ym[10],
             "far": torch.tensor([5.0, -5.0], dtype=F64), "dup": ym[10], "start": ym[0]}
    obs = torch.stack([where[k] for k in places])
    kw = dict(metric=metric, mahalanobis=bound, mode=mode)
    if mode == "trajectory":
        kw.update(t=t, max_iter=10)
    res = avoid(p, obs, radius, **kw)
    st_ = int(res.status)
    assert st_ in {int(s) for s in AvoidStatus}
    if bool(res.feasible):
        assert torch.isfinite(res.weights).all()
        if mode == "trajectory":
            v = torch.ones(2, dtype=F64) if metric is None else torch.tensor(metric, dtype=F64)
            v = v / v.norm()
            y = res.trajectory(t)
            dist = ((y[:, None, :] - obs).square() * v).sum(-1).sqrt()
            assert float((radius - dist).max()) <= 1e-6 * max(radius, 1.0)
    else:
        assert torch.isnan(res.weights).all()
        assert st_ != int(AvoidStatus.SOLVED)
    if st_ == int(AvoidStatus.INFEASIBLE) and "reason" in res.info:
        # a proven verdict says why (subproblem infeasibility aside)
        assert isinstance(res.info["reason"][0], str)
    if mode == "trajectory":
        ref = avoid(p, obs, radius, solver="clarabel", **kw)
        assert bool(ref.feasible) == bool(res.feasible)
        if bool(ref.feasible) and bool(res.feasible):
            assert math.isclose(float(ref.objective), float(res.objective), rel_tol=1e-3,
                                abs_tol=1e-8)


def test_paper_mode_obstacle_on_a_hard_via_point_is_infeasible_with_a_reason(models):
    _, post = models
    via = torch.tensor([[0.1, 0.2]], dtype=F64)
    for bound in (None, 2.0):
        res = avoid(post, via, 0.05, mode="paper", mahalanobis=bound)
        assert int(res.status) == AvoidStatus.INFEASIBLE
        assert "fixes" in res.info["reason"][0]
        assert torch.isnan(res.weights).all()


def test_trajectory_mode_proves_infeasibility_of_a_pinned_obstacle(models):
    _, post = models
    t = torch.linspace(0, 1, 11, dtype=F64)  # contains t = 0.3, the hard via-point
    res = avoid(post, torch.tensor([[0.1, 0.2]], dtype=F64), 0.05, mode="trajectory", t=t,
                mahalanobis=3.0)
    assert int(res.status) == AvoidStatus.INFEASIBLE and res.info["reason"][0]


def test_zero_obstacles_and_empty_batch(models):
    prior, _ = models
    res = avoid(prior, torch.zeros(0, 2, dtype=F64), 0.1, mode="trajectory")
    assert res.status_names() == ["CLEAR"]
    torch.testing.assert_close(res.weights, prior.mean)
    empty = avoid(prior, torch.zeros(0, 1, 2, dtype=F64), 0.1, mode="trajectory")
    assert empty.weights.shape == (0, prior.n_weights) and empty.status.shape == (0,)


def test_batch_equals_problems_one_by_one_and_shares_the_factor(models, monkeypatch):
    """A ProMP shared by the batch: its covariance is factored once (one eigh of one
    matrix), and each problem's answer is the one it gets alone."""
    prior, _ = models
    t = torch.linspace(0, 1, 30, dtype=F64)
    ym = prior.mean_trajectory(t)
    obs = torch.stack([ym[i] + torch.tensor([0.02, 0.0], dtype=F64)
                       for i in (18, 20, 23)])[:, None]  # two solvable, one not
    calls = []
    real = torch.linalg.eigh

    def counting(a, *args, **kw):
        calls.append(tuple(a.shape))
        return real(a, *args, **kw)

    monkeypatch.setattr(torch.linalg, "eigh", counting)
    batch = avoid(prior, obs, 0.05, mode="trajectory", t=t, mahalanobis=5.0)
    assert calls == [(1, prior.n_weights, prior.n_weights)]
    monkeypatch.setattr(torch.linalg, "eigh", real)
    for i in range(3):
        one = avoid(prior, obs[i], 0.05, mode="trajectory", t=t, mahalanobis=5.0)
        assert int(one.status) == int(batch.status[i])
        torch.testing.assert_close(one.objective, batch.objective[i], rtol=1e-6, atol=1e-12,
                                   equal_nan=True)
    assert int(batch.feasible.sum()) >= 2

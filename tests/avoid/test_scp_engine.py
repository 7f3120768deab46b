"""The trajectory-mode SCP's own bookkeeping (torchpromp.avoid.scp and its
scp_iterates, scp_rows): its metric distances against the offsets' (paper._mdist),
its warm-start lookup against each problem's own, and a batch against its problems
solved one at a time (the compact per-run state must keep every problem's own
iterate, rows and thresholds)."""

from __future__ import annotations

import importlib
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_avoid import fig4_like  # noqa: F401  (a fixture)

from torchpromp.avoid import AvoidStatus, avoid
from torchpromp.avoid.paper import _mdist

scp_iterates = importlib.import_module("torchpromp.avoid.scp_iterates")
scp_rows = importlib.import_module("torchpromp.avoid.scp_rows")
F64 = torch.float64


@settings(max_examples=40, deadline=None)
@given(r=st.integers(1, 5), n_o=st.integers(1, 3), k=st.integers(1, 3),
       ta=st.integers(1, 9), n_p=st.integers(1, 4), seed=st.integers(0, 2**31 - 1))
def test_metric_distances_plane_by_plane_equal_those_of_the_offsets(r, n_o, k, ta, n_p,
                                                                    seed):
    gen = torch.Generator().manual_seed(seed)
    pts = torch.randn(r, ta, n_p, k, generator=gen, dtype=F64)  # (R, Ta, P, k)
    obs = torch.randn(r, n_o, k, generator=gen, dtype=F64)
    m = torch.rand(k, generator=gen, dtype=F64) * 3
    m[0] = 0.0 if k > 1 else m[0]  # a zero weight, as a slab metric has
    want = _mdist(pts.unsqueeze(-2) - obs[:, None, None], m)  # (R, Ta, P, O)
    got = scp_iterates._metric_distances(pts.permute(0, 3, 1, 2).contiguous(), obs, m)
    assert torch.equal(got.permute(0, 2, 3, 1), want)  # the same operations: bit for bit


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), r=st.integers(1, 6))
def test_warm_rows_are_each_problems_own_multipliers_of_the_same_rows(seed, r):
    rng = np.random.default_rng(seed)
    width = 30
    loc = sorted(rng.choice(50, size=r, replace=False).tolist())
    warm, own = {}, {}
    for key in loc:
        if rng.random() < 0.3:  # no last solve: cold
            continue
        idx = np.sort(rng.choice(width, size=rng.integers(0, 12), replace=False))
        lam = rng.standard_normal(idx.shape[0])
        warm[key] = (key * width + idx, SimpleNamespace(lam_rows=lam))
        own[key] = dict(zip(idx.tolist(), lam.tolist(), strict=True))
    rows = [np.sort(rng.choice(width, size=rng.integers(0, 12), replace=False)) for _ in loc]
    pairs = list(zip(loc, rows, strict=True))
    keys = np.concatenate([key * width + ci for key, ci in pairs]).astype(np.int64)
    got = scp_rows._warm_rows(warm, loc, keys)
    want = [own.get(key, {}).get(int(c), 0.0) for key, ci in pairs for c in ci]
    np.testing.assert_array_equal(got, np.asarray(want, dtype=float))


@pytest.mark.parametrize("per_problem", [False, True])
@pytest.mark.parametrize("seed, noise, size, shared, bound", [(7, 0.02, 0.06, 0.06, None),
                                                              (8, 0.05, 0.08, 0.056, 3.0)])
def test_a_batch_answers_each_problem_as_it_is_answered_alone(fig4_like, per_problem,  # noqa: F811
                                                              seed, noise, size, shared, bound):
    """Problems finish at different steps, some restart from other starts, some end
    infeasible or at max_iter; clearances shared or each problem's own. Each answer
    (status, weights, iterations, starts) is the one it gets alone."""
    p = fig4_like
    gen = torch.Generator().manual_seed(seed)
    n = 8
    ts = torch.rand(n, 2, generator=gen, dtype=F64) * 0.6 + 0.2
    ym = p.mean_trajectory(ts.reshape(-1)).reshape(n, 2, 2)
    obs = ym + noise * torch.randn(n, 2, 2, generator=gen, dtype=F64)
    obs[0] = torch.tensor([[5.0, 5.0], [6.0, 6.0]], dtype=F64)  # far away: CLEAR
    clear = size * (1 + 0.5 * torch.rand(n, 1, 2, generator=gen, dtype=F64))
    if not per_problem:
        clear = torch.full((2,), shared, dtype=F64)  # (O,)
    t = torch.linspace(0, 1, 40, dtype=F64)
    batch = avoid(p, obs, clear, mode="trajectory", t=t, mahalanobis=bound)
    assert int(batch.status[0]) == int(AvoidStatus.CLEAR)
    assert len(set(batch.status.tolist())) >= 2 and int(batch.info["starts"].max()) > 1
    for i in range(n):
        one = avoid(p, obs[i:i + 1], clear[i:i + 1] if per_problem else clear,
                    mode="trajectory", t=t, mahalanobis=bound)
        assert int(one.status[0]) == int(batch.status[i])
        assert int(one.iterations[0]) == int(batch.iterations[i])
        assert int(one.info["starts"][0]) == int(batch.info["starts"][i])
        torch.testing.assert_close(one.weights[0], batch.weights[i], rtol=0, atol=1e-9,
                                   equal_nan=True)

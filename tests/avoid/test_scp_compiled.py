"""The compiled SCP (torchpromp.avoid.scp_compiled) against the engine's torch code on
the same problems: the same verdicts, iterations, starts and merit histories, answers
equal to rounding (with and without the ball, shared or own covariances and
clearances); and it serves exactly the problems it is made for."""

from __future__ import annotations

import copy
import importlib

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_avoid import fig4_like  # noqa: F401  (a fixture)

import torchpromp as tp
from torchpromp.avoid import AvoidStatus, avoid, scp_compiled

F64 = torch.float64


def both_ways(monkeypatch, run):
    """``run()`` by the compiled SCP and by the torch code, and whether the compiled
    one ran."""
    ran = []
    orig = scp_compiled.run

    def spy(*args, **kw):
        ran.append(True)
        return orig(*args, **kw)
    monkeypatch.setattr(scp_compiled, "run", spy)
    fast = run()
    monkeypatch.setattr(scp_compiled, "ENABLED", False)
    slow = run()
    monkeypatch.setattr(scp_compiled, "ENABLED", True)
    return fast, slow, bool(ran)


def assert_same(fast, slow, atol=1e-8):
    assert fast.status.tolist() == slow.status.tolist()
    assert fast.feasible.tolist() == slow.feasible.tolist()
    assert fast.iterations.tolist() == slow.iterations.tolist()
    assert fast.info["starts"].tolist() == slow.info["starts"].tolist()
    assert fast.info["reason"] == slow.info["reason"]
    f = fast.feasible
    torch.testing.assert_close(fast.weights[f], slow.weights[f], atol=atol, rtol=0)
    torch.testing.assert_close(fast.objective[f], slow.objective[f], atol=atol, rtol=1e-9)
    h1, h2 = fast.info["merit_history"], slow.info["merit_history"]
    assert torch.equal(h1.isnan(), h2.isnan())
    torch.testing.assert_close(h1.nan_to_num(), h2.nan_to_num(), atol=atol, rtol=1e-9)


def problems(p: tp.ProMP, n: int, n_obs: int, spread: float, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    ts = torch.rand(n, n_obs, generator=gen, dtype=F64) * 0.6 + 0.2
    ym = p.mean_trajectory(ts.reshape(-1)).reshape(n, n_obs, p.n_dof)
    return ym + spread * torch.randn(n, n_obs, p.n_dof, generator=gen, dtype=F64)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), n_obs=st.integers(1, 3),
       b=st.sampled_from([None, 0.5, 1.0, 3.0, 10.0]),
       spread=st.sampled_from([0.0, 0.03, 0.1]), metric=st.sampled_from([None, [8.0, 1.0]]),
       objective=st.sampled_from(["euclidean", "mahalanobis"]),
       max_iter=st.sampled_from([2, 30]), n_t=st.sampled_from([20, 60]),
       own_cov=st.booleans(), own_clearance=st.booleans())
def test_the_compiled_scp_equals_the_torch_scp(fig4_like, monkeypatch, seed, n_obs, b,  # noqa: F811
                                               spread, metric, objective, max_iter, n_t,
                                               own_cov, own_clearance):
    """Random batches: every verdict (CLEAR, SOLVED, NOT_CONVERGED at a small
    ``max_iter``, INFEASIBLE with and without a proof, LOCALLY_INFEASIBLE after the
    multi-start), iteration count, start count and merit history equal; with or
    without the ball, one covariance or one per problem, one clearance or one per
    problem."""
    n = 6
    obs = problems(fig4_like, n, n_obs, spread, seed)
    radii = torch.linspace(0.03, 0.07, n_obs, dtype=F64)
    if own_clearance:
        radii = radii * torch.linspace(0.5, 1.5, n, dtype=F64)[:, None, None]  # (n, 1, O)
    t = torch.linspace(0, 1, n_t, dtype=F64)
    p = own_covariances(fig4_like, n) if own_cov else fig4_like

    def run():
        return avoid(p, obs, radii, metric=metric, mode="trajectory", t=t, mahalanobis=b,
                     objective=objective, max_iter=max_iter)
    fast, slow, ran = both_ways(monkeypatch, run)
    assert ran
    assert_same(fast, slow)


def own_covariances(p: tp.ProMP, n: int) -> tp.ProMP:
    """``p`` with a covariance of its own per problem (scaled, so no two are equal)."""
    scale = torch.linspace(0.5, 2.0, n, dtype=F64)[:, None, None]
    return tp.ProMP(p.mean.expand(n, -1), p.cov * scale, p.basis)


def test_the_compiled_scp_meets_every_verdict(fig4_like, monkeypatch):  # noqa: F811
    """One batch with all of them (so the comparison above is not vacuous for any)."""
    obs = problems(fig4_like, 40, 2, 0.03, 3)
    obs[0] = torch.tensor([[5.0, 5.0], [6.0, 6.0]], dtype=F64)  # far away: CLEAR
    obs[1, 0] = fig4_like.mean_trajectory(torch.tensor([0.5], dtype=F64))[0]  # on a via-point
    radii = torch.tensor([0.06, 0.04], dtype=F64)
    t = torch.linspace(0, 1, 100, dtype=F64)
    fast, slow, ran = both_ways(monkeypatch, lambda: avoid(
        fig4_like, obs, radii, mode="trajectory", t=t, mahalanobis=3.0))
    assert ran
    assert_same(fast, slow)
    seen = set(fast.status.tolist())
    for s in (AvoidStatus.CLEAR, AvoidStatus.SOLVED, AvoidStatus.INFEASIBLE,
              AvoidStatus.LOCALLY_INFEASIBLE):
        assert int(s) in seen, fast.status_names()
    assert fast.info["reason"][1]  # proved before the SCP, in both
    assert (fast.info["starts"] > 1).any()


def test_float32_problems_take_the_compiled_scp(fig4_like, monkeypatch):  # noqa: F811
    """A float32 ProMP: the compiled SCP works in float64 and answers in float32, as
    close to the float64 answer as the torch code's float32 one is."""
    p32 = copy.deepcopy(fig4_like).to(torch.float32)  # (Module.to is in place)
    obs = problems(fig4_like, 8, 2, 0.03, 5)
    radii = torch.tensor([0.06, 0.04])
    fast, slow, ran = both_ways(monkeypatch, lambda: avoid(
        p32, obs.float(), radii, mode="trajectory", mahalanobis=3.0))
    assert ran and fast.weights.dtype == torch.float32
    ref = avoid(fig4_like, obs, radii.double(), mode="trajectory", mahalanobis=3.0)
    assert fast.status.tolist() == ref.status.tolist()
    f = fast.feasible & ref.feasible
    err_fast = (fast.weights[f].double() - ref.weights[f]).abs().max()
    err_slow = (slow.weights[f & slow.feasible].double() - ref.weights[f & slow.feasible]) \
        .abs().max()
    assert err_fast <= 10 * err_slow + 1e-6


@pytest.mark.parametrize("case", ["points_fn", "limits", "clarabel", "batched"])
def test_the_compiled_scp_serves_only_its_problems(fig4_like, monkeypatch, case):  # noqa: F811
    """With a points map, joint limits or another solver, the torch code runs."""
    from test_avoid import two_link

    obs = problems(fig4_like, 3, 2, 0.03, 7)
    kw = {"mode": "trajectory", "mahalanobis": 3.0}
    if case == "points_fn":
        kw["points_fn"] = two_link
    elif case == "limits":
        kw["q_max"] = torch.full((2,), 0.5, dtype=F64)
    else:
        kw["solver"] = case
    called = []
    monkeypatch.setattr(scp_compiled, "run", lambda *a, **k: called.append(1))
    avoid(fig4_like, obs, torch.tensor([0.06, 0.04], dtype=F64), **kw)
    assert not called


def test_warm_up_compiles_every_loop():
    """``make setup``'s warm-up leaves the SCP's loops and the subproblem loop compiled
    (loaded from numba's cache where one was written)."""
    from torchpromp.avoid import active_set, precompile, scp_compiled_rows

    precompile.warm_up()

    for fn in (scp_compiled._start, scp_compiled_rows.rows, scp_compiled._advance,
               scp_compiled._retire_all, active_set._newton_on_sets):
        assert fn.signatures, fn


@pytest.mark.parametrize("metric", [None, [8.0, 1.0], [1.0, 0.0]])
@pytest.mark.parametrize("b", [None, 3.0])
def test_the_compiled_scp_takes_the_overlap_rows(fig4_like, monkeypatch, metric, b):  # noqa: F811
    """Two overlapping clearances across the mean (the rows between them share one
    normal, scp_overlap), and a slab metric (whose rows stay radial): the compiled SCP
    equals the torch code, with the overlap rows and without, and without the ball
    they change its steps (they are taken)."""
    scp = importlib.import_module("torchpromp.avoid.scp")
    gen = torch.Generator().manual_seed(11)
    n = 8
    tc = torch.rand(n, generator=gen, dtype=F64) * 0.5 + 0.25
    centre = fig4_like.mean_trajectory(tc)  # (n, 2)
    side = 0.03 * torch.randn(n, 2, generator=gen, dtype=F64)
    obs = torch.stack([centre + side, centre - side], 1)  # (n, 2, 2): either side of it
    radii = torch.tensor([0.06, 0.05], dtype=F64)

    def run():
        return avoid(fig4_like, obs, radii, metric=metric, mode="trajectory", mahalanobis=b)
    fast, slow, ran = both_ways(monkeypatch, run)
    assert ran
    assert_same(fast, slow)
    monkeypatch.setattr(scp, "_OVERLAP_ROWS", False)
    radial, radial_slow, _ = both_ways(monkeypatch, run)
    assert_same(radial, radial_slow)
    # (a slab: no side has a length in its metric, its rows stay radial; with the ball
    # these first steps are infeasible with either rows, and the starts after them
    # meet no such point)
    if metric != [1.0, 0.0] and b is None:
        h, h_radial = fast.info["merit_history"], radial.info["merit_history"]
        assert not torch.allclose(h.nan_to_num(), h_radial.nan_to_num(), rtol=1e-6)


def test_the_compiled_loops_stay_in_bounds(tmp_path):
    """The compiled loops with numba's bounds checks on (their own compile, in a cache
    of their own), on problems of every path they serve: Fig. 4's with the ball and
    the multi-start, own covariances without it, and the WAM's elastic rows with the
    box (the subproblem loop). An index out of bounds raises there instead of writing
    past an array (which corrupted the heap once: a work array's size shared a name
    with the step's cap)."""
    import os
    import subprocess
    import sys

    code = """
import sys, torch
sys.path.insert(0, "tests/avoid"); sys.path.insert(0, "scripts")
import bench_avoid as B
from test_scp_compiled import own_covariances, problems
p, obs = B.fig4_problems(24, seed=3)
radii = torch.tensor([0.06, 0.04], dtype=torch.float64)
B.avoid(p, obs, radii, mode="trajectory", mahalanobis=3.0)
B.avoid(own_covariances(p, 24), obs, radii, mode="trajectory")
B.bench_wam(3, 1)
print("in bounds")
"""
    env = {**os.environ, "NUMBA_BOUNDSCHECK": "1", "NUMBA_CACHE_DIR": str(tmp_path),
           "OMP_NUM_THREADS": "1"}
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0 and "in bounds" in out.stdout, out.stderr[-3000:]

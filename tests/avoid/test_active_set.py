"""The batched plain subproblems on known active sets (torchpromp.avoid.active_set)
against Clarabel per problem, on random problems with random warm starts and on the
subproblems the SCP hands over; the fallbacks (DAQP, the one-problem search) give the
same answers; infeasible balls are reported."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_daqp import assert_feasible, clarabel_one, fig4_like, objective, two_obstacles

from torchpromp.avoid import active_set as AS
from torchpromp.avoid import avoid, scp_compiled, scp_rows
from torchpromp.avoid import daqp_qp as D
from torchpromp.avoid.compiled import compiled
from torchpromp.avoid.qp import QPStatus

F64 = torch.float64
__all__ = ["fig4_like"]  # a fixture, imported for its use here


def plain_batch(seed: int, r: int, n: int, m: int, b: float | None, warm: bool):
    """``r`` plain problems (unit rows, a planted point inside them, ``D`` over seven
    decades like the SCP's) in the batched layout, with a random warm start."""
    rng = np.random.default_rng(seed)
    diag = 10.0 ** rng.uniform(-7, 0.3, (r, n))
    cnt = rng.integers(0, m + 1, r)
    off = np.concatenate([[0], np.cumsum(cnt)])
    g = rng.standard_normal((int(off[-1]), n))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    u0 = rng.standard_normal((r, n))
    u0 *= (rng.uniform(0.2, 2.5, r) / np.linalg.norm(u0, axis=1))[:, None]
    ri = np.repeat(np.arange(r), cnt)
    h = np.einsum("qn,qn->q", g, u0[ri]) - rng.uniform(0, 0.5, g.shape[0])
    lam0 = np.where(rng.random(g.shape[0]) < 0.2, -rng.uniform(0.01, 2, g.shape[0]), 0.0) \
        if warm else np.zeros(g.shape[0])
    nu0 = rng.uniform(0, 1e-2, r) * (rng.random(r) < 0.5) if warm else np.zeros(r)
    return diag, g, h, off, b, lam0, nu0


def check_against_clarabel(diag, g, h, off, b, out, ex=None) -> set:
    """Each problem of a batch solved again by Clarabel: the same status; where solved,
    the answer feasible and as good (with elastic rows, DAQP may only be better, by
    Clarabel's tolerance times the penalty)."""
    statuses = set()
    for i, got in enumerate(out):
        e0, e1 = off[i], off[i + 1]
        args = (diag[i], np.zeros(diag.shape[1]), g[e0:e1], h[e0:e1])
        kw = {"ball": b}
        if ex is not None and ex.lb is not None:
            kw.update(lb=ex.lb[i], ub=ex.ub[i])
        if ex is not None and ex.A is not None:
            kw.update(A=ex.A, lo=ex.lo[i], hi=ex.hi[i])
        pen = None if ex is None or ex.penalty is None or e1 == e0 else ex.penalty[e0:e1]
        if pen is not None:
            kw["penalty"] = pen
        ref_st, ref_u = clarabel_one(*args, **kw)
        statuses.add(got.status)
        assert got.status == ref_st, (i, got.status, ref_st)
        if ref_st != QPStatus.SOLVED:
            continue
        assert_feasible(got.u, args[2], args[3], kw, tol=1e-8)
        o, o_ref = objective(*args, got.u, pen), objective(*args, ref_u, pen)
        if pen is None:
            assert abs(o - o_ref) <= 1e-7 * (1 + abs(o_ref)), (i, o, o_ref)
        else:  # the slacks' curvature (daqp_qp's) costs at most eps |e|^2 / 2
            eps = D._EPS_SLACK * pen.max()
            e_ref = np.maximum(args[3] - args[2] @ ref_u, 0)
            assert o <= o_ref + 1e-7 * (1 + abs(o_ref)) + eps * e_ref @ e_ref, (i, o, o_ref)
    return statuses


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), r=st.integers(1, 12), n=st.integers(1, 24),
       m=st.integers(0, 30), b=st.sampled_from([None, 0.3, 1.0, 3.0]), warm=st.booleans())
def test_batch_matches_clarabel_per_problem(seed, r, n, m, b, warm):
    """Status, objective and feasibility of every problem equal Clarabel's, for any
    warm start (a wrong one costs work, not answers); the ball at 0.3 is often
    disjoint from the rows (INFEASIBLE)."""
    diag, g, h, off, b, lam0, nu0 = plain_batch(seed, r, n, m, b, warm)
    out = AS.solve_batch(diag, g, h, off, b, lam0, nu0)
    assert len(out) == r
    check_against_clarabel(diag, g, h, off, b, out)


def test_warm_start_and_fallbacks_change_nothing_but_the_work(monkeypatch):
    """Cold, warm, every active-set change left to DAQP, and everything left to the
    one-problem search: the same answers to the tolerances; the warm start from the
    answer itself needs no QP at all."""
    diag, g, h, off, b, lam0, nu0 = plain_batch(7, 40, 16, 25, 1.5, warm=True)
    ref = AS.solve_batch(diag, g, h, off, b, lam0, nu0)
    statuses = check_against_clarabel(diag, g, h, off, b, ref)
    assert QPStatus.SOLVED in statuses
    cold = AS.solve_batch(diag, g, h, off, b, np.zeros_like(lam0), np.zeros_like(nu0))
    again = AS.solve_batch(diag, g, h, off, b,
                                 np.concatenate([x.lam_rows for x in ref]),
                                 np.array([x.nu for x in ref]))
    monkeypatch.setattr(AS, "MAX_UPDATES", 0)
    by_daqp = AS.solve_batch(diag, g, h, off, b, lam0, nu0)
    monkeypatch.setattr(AS, "MAX_ROUNDS", 0)
    by_search = AS.solve_batch(diag, g, h, off, b, lam0, nu0)
    for i, x in enumerate(ref):
        args = (diag[i], np.zeros(diag.shape[1]), g[off[i]:off[i + 1]], h[off[i]:off[i + 1]])
        for other in (cold[i], again[i], by_daqp[i], by_search[i]):
            assert other.status == x.status
            if x.status == QPStatus.SOLVED:
                o, o2 = objective(*args, x.u), objective(*args, other.u)
                assert abs(o - o2) <= 1e-8 * (1 + abs(o))
        if x.status == QPStatus.SOLVED:
            assert again[i].qps == 0
    assert sum(x.qps for x in by_daqp) > sum(x.qps for x in ref)


def test_infeasible_cases():
    """Rows that exclude each other (DAQP says so), a row beyond the ball's reach
    (proved before any solve), rows whose min-norm point lies outside the ball though
    each row alone meets it (the compiled loop's emptiness test says so), and their
    feasible twins."""
    diag = np.ones((4, 2))
    g = np.array([[1.0, 0.0], [-1.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    h = np.array([1.0, 0.0, 2.0 + 1e-6, 1.5, 1.5])
    off = np.array([0, 2, 3, 5])
    out = AS.solve_batch(diag[:3], g, h, off, 2.0, np.zeros(5), np.zeros(3))
    assert [x.status for x in out] == [QPStatus.INFEASIBLE] * 3
    assert out[1].qps == 0  # the one row alone proves it
    ok = AS.solve_batch(diag[1:3], g[2:], np.array([2.0 - 1e-6, 1.5, 1.5]), off[1:] - 2,
                        2.2, np.zeros(3), np.zeros(2))
    for x, want in zip(ok, ([(2 - 1e-6) / np.sqrt(2)] * 2, [1.5, 1.5]), strict=True):
        assert x.status == QPStatus.SOLVED
        np.testing.assert_allclose(x.u, want, atol=1e-9)
    for i, got in enumerate(out):  # the one-problem search agrees
        e0, e1 = off[i], off[i + 1]
        ref = D.solve_unit_rows(diag[i], np.zeros(2), g[e0:e1], h[e0:e1], ball=2.0)
        assert ref.status == got.status
        assert (ref.qps == 0) == (i == 1)


@pytest.mark.parametrize("bound", [3.0, 0.8])
def test_scp_hands_its_plain_subproblems_to_the_batch(fig4_like, bound, monkeypatch):
    """Every plain subproblem with the ball the SCP hands over (identity map, no
    bounds), solved again by Clarabel: the same status and objective; and the SCP's
    verdicts and answers equal those of the one-problem path and of the same SCP on
    Clarabel."""
    obs = two_obstacles(fig4_like, 12, seed=3)
    t = torch.linspace(0, 1, 60, dtype=F64)
    radii = torch.tensor([0.06, 0.04], dtype=F64)
    calls = []
    orig = AS.solve_arrays

    def spy(*args, **kw):
        ans = orig(*args, **kw)
        calls.append((args, [ans.result(i) for i in range(ans.status.shape[0])]))
        return ans
    monkeypatch.setattr(AS, "solve_arrays", spy)

    def run(solver="daqp"):
        return avoid(fig4_like, obs, radii, mode="trajectory", t=t, mahalanobis=bound,
                     solver=solver)
    res = run()
    assert len(calls) >= 3
    statuses = set()
    for (diag, g, h, off, b, *_), out in calls:
        statuses |= check_against_clarabel(diag, g, h, off, b, out)
    if bound == 0.8:
        assert QPStatus.INFEASIBLE in statuses
    # the compiled SCP (the default here), the torch SCP on the same batched
    # subproblems, and on the one-problem path: the same verdicts and answers
    monkeypatch.setattr(scp_compiled, "ENABLED", False)
    n_calls = len(calls)
    torch_scp = run()
    assert len(calls) > n_calls  # (the torch SCP hands them to the same batch)
    monkeypatch.setattr(scp_rows, "_BATCHED", False)
    one = run()
    for other in (torch_scp, one):
        assert res.status.tolist() == other.status.tolist()
        assert res.iterations.tolist() == other.iterations.tolist()
        both = res.feasible & other.feasible
        assert bool(both.any())
        torch.testing.assert_close(res.weights[both], other.weights[both], atol=1e-7,
                                   rtol=0)
    assert res.status.tolist() == run("clarabel").status.tolist()


def test_daqp_path_is_the_reference_for_one_problem():
    """The compiled loop and the one-problem search agree on a problem with many
    active rows near a vertex (the ball active, D over seven decades)."""
    diag, g, h, off, b, lam0, nu0 = plain_batch(11, 1, 24, 60, 3.0, warm=False)
    got = AS.solve_batch(diag, g, h, off, b, lam0, nu0)[0]
    ref = D.solve_unit_rows(diag[0], np.zeros(24), g, h, ball=b)
    assert got.status == ref.status
    if ref.status == QPStatus.SOLVED:
        np.testing.assert_allclose(got.u, ref.u, atol=1e-6 * (1 + np.abs(ref.u).max()))


def extras(seed: int, diag, g, h, off, kind: str):
    """A box around a point near the planted one, bound rows (two-sided, some sides
    open), and penalties, in :class:`~torchpromp.avoid.active_set.Extra`."""
    rng = np.random.default_rng(seed)
    r_n, n = diag.shape
    ex = AS.Extra()
    centre = rng.standard_normal((r_n, n)) * 0.2
    if "box" in kind:
        ex.lb = centre - rng.uniform(0.3, 2, (r_n, n))
        ex.ub = centre + rng.uniform(0.3, 2, (r_n, n))
    if "bounds" in kind:
        ex.A = rng.standard_normal((5, n)) * 0.5
        au = centre @ ex.A.T
        ex.lo = au - rng.uniform(0.1, 1, (r_n, 5))
        ex.hi = au + rng.uniform(0.1, 1, (r_n, 5))
        ex.hi[:, 0] = np.inf
    if "elastic" in kind:
        ex.penalty = rng.uniform(0.5, 50, g.shape[0])
    return ex


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), r=st.integers(1, 8), n=st.integers(1, 16),
       m=st.integers(0, 20), b=st.sampled_from([None, 0.5, 3.0]),
       kind=st.sampled_from(["box", "bounds", "box bounds", "box elastic",
                             "box bounds elastic"]), warm=st.booleans())
def test_batch_with_box_bounds_and_penalties_matches_clarabel(seed, r, n, m, b, kind, warm):
    """The box (the SCP's trust region), two-sided bound rows and elastic rows (hard
    first, the slacks only where a row is worth its shortfall): Clarabel's statuses
    and objectives, for any warm start."""
    diag, g, h, off, b, lam0, nu0 = plain_batch(seed, r, n, m, b, warm)
    ex = extras(seed, diag, g, h, off, kind)
    rng = np.random.default_rng(seed + 1)
    box0 = np.where(rng.random((r, n)) < 0.2, rng.choice([-1.0, 1.0], (r, n)), 0.0) \
        if warm and ex.lb is not None else None
    out = AS.solve_batch(diag, g, h, off, b, lam0, nu0, ex, box0=box0)
    check_against_clarabel(diag, g, h, off, b, out, ex)


def test_scp_hands_its_elastic_subproblems_with_a_box_to_the_batch(fig4_like, monkeypatch):
    """Task-space clearance through a 2-link arm (elastic rows, the box trust region,
    the ball): every batch the SCP hands over matches Clarabel per problem, and the
    SCP's verdicts equal the one-problem path's."""
    from test_avoid import two_link

    t = torch.linspace(0, 1, 50, dtype=F64)
    pts, _ = two_link(fig4_like.mean_trajectory(t))
    obs = (pts[15, 1] + torch.tensor([0.0, 0.02], dtype=F64))[None]
    radii = torch.tensor([[0.02], [0.06]], dtype=F64)
    calls = []
    orig = AS.solve_batch

    def spy(*args, **kw):
        res = orig(*args, **kw)
        calls.append((args, kw, res))
        return res
    monkeypatch.setattr(AS, "solve_batch", spy)

    def run():
        return avoid(fig4_like, obs, radii, mode="trajectory", t=t, points_fn=two_link,
                     objective="mahalanobis", mahalanobis=30.0, max_iter=60, solver="daqp")
    res = run()
    assert bool(res.feasible), res.status_names()
    assert any(args[7].penalty is not None and args[7].lb is not None for args, _, _ in calls)
    for (diag, g, h, off, b, _, _, ex), _, out in calls:
        check_against_clarabel(diag, g, h, off, b, out, ex)
    monkeypatch.setattr(scp_rows, "_BATCHED", False)
    one = run()
    assert res.status.tolist() == one.status.tolist()


def test_the_compiled_loop_runs_where_its_cache_cannot_be_written():
    """numba refuses ``cache=True`` where it has nowhere to write (here: code with no
    source file): the loop is then compiled without a cache instead of failing."""
    from numba import njit

    ns: dict = {}
    exec("def f(x):\n    return x + 1\n", ns)
    with pytest.raises(RuntimeError, match="cannot cache"):
        njit(cache=True)(ns["f"])
    assert compiled(ns["f"])(2) == 3

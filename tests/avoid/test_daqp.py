"""The DAQP subproblem path (torchpromp.avoid.daqp_qp) against Clarabel, on random
problems and on subproblems captured from the SCP: the pure QP, the ball-bounded
sequence of QPs, elastic rows with a box trust region, and infeasible ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_avoid import two_link
from test_qp import make_batch

import torchpromp as tp
from torchpromp.avoid import avoid, scp_compiled, scp_rows
from torchpromp.avoid import daqp_qp as D
from torchpromp.avoid.clarabel_qp import solve_qp_clarabel
from torchpromp.avoid.qp import QPStatus

F64 = torch.float64


def clarabel_one(diag, c, g, h, *, A=None, lo=None, hi=None, lb=None, ub=None, ball=None,
                 penalty=None, **_):
    """The same problem for Clarabel: the box becomes two-sided bound rows ``I u``; a
    penalty per row (the SCP's unit rows) is a scalar one on rows scaled by it."""
    if penalty is not None and np.ndim(penalty):
        top = float(penalty.max())
        g, h, penalty = g * (penalty / top)[:, None], h * (penalty / top), top
    if lb is not None:
        eye = np.eye(c.shape[0])
        A = eye if A is None else np.concatenate([A, eye])
        lo = lb if lo is None else np.concatenate([lo, lb])
        hi = ub if hi is None else np.concatenate([hi, ub])

    def t(x):
        return None if x is None else torch.as_tensor(x)[None]
    sol = solve_qp_clarabel(t(diag), t(c), t(g), t(h), A=t(A), lo=t(lo), hi=t(hi), ball=ball,
                            penalty=penalty)
    return int(sol.status[0]), sol.u[0].numpy()


def objective(diag, c, g, h, u, penalty=None):
    """The subproblem's objective at ``u``, the L1 penalty from ``u`` itself."""
    o = 0.5 * u @ (diag * u) + c @ u
    if penalty is not None:
        o += (penalty * np.maximum(h - g @ u, 0)).sum()
    return o


def assert_feasible(u, g, h, kw, tol=1e-9):
    """``u`` keeps the hard constraints (the rows unless elastic, bounds, box, ball)."""
    if kw.get("penalty") is None and g.shape[0]:
        assert (g @ u >= h - tol * (1 + np.abs(h))).all()
    if kw.get("A") is not None:
        au = kw["A"] @ u
        assert (au >= kw["lo"] - tol).all() and (au <= kw["hi"] + tol).all()
    if kw.get("lb") is not None:
        assert (u >= kw["lb"] - tol).all() and (u <= kw["ub"] + tol).all()
    if kw.get("ball") is not None:
        assert np.linalg.norm(u) <= kw["ball"] * (1 + 1e-9)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(1, 30), m=st.integers(0, 40),
       ball=st.booleans(), bounds=st.integers(0, 4), box=st.booleans(), elastic=st.booleans())
def test_daqp_matches_clarabel_on_random_problems(seed, n, m, ball, bounds, box, elastic):
    diag, c, g, h, _, kw = make_batch(seed, 4, n, m, ball=ball, box=bounds, elastic=elastic)
    gen = np.random.default_rng(seed)
    for i in range(4):
        one = {"ball": kw.get("ball"), "penalty": kw.get("penalty")}
        if bounds:
            one.update(A=kw["A"].numpy(), lo=kw["lo"][i].numpy(), hi=kw["hi"][i].numpy())
        if box:  # a box around a point near the planted feasible one
            ctr = gen.standard_normal(n) * 0.2
            one.update(lb=ctr - 2.0, ub=ctr + 2.0)
        args = (diag[i].numpy(), c[i].numpy(), g[i].numpy(), h[i].numpy())
        res = D.solve_one(*args, **one)
        ref_st, ref_u = clarabel_one(*args, **one)
        assert res.status == ref_st
        if ref_st != QPStatus.SOLVED:
            continue
        assert_feasible(res.u, args[2], args[3], one)
        o, o_ref = objective(*args, res.u, one["penalty"]), objective(*args, ref_u, one["penalty"])
        assert abs(o - o_ref) <= 1e-7 * (1 + abs(o_ref))


def capture(fn):
    """Run ``fn`` with the SCP's calls of DAQP (:func:`daqp_qp.solve_unit_rows`)
    recorded: its result and the calls."""
    calls = []
    orig = D.solve_unit_rows

    def spy(*args, **kw):
        res = orig(*args, **kw)
        calls.append((args, kw, res))
        return res
    D.solve_unit_rows = spy
    try:
        return fn(), calls
    finally:
        D.solve_unit_rows = orig


@pytest.fixture(scope="module")
def fig4_like() -> tp.ProMP:
    basis = tp.GaussianBasis(12)
    return tp.from_endpoints(torch.zeros(2, dtype=F64), torch.full((2,), 0.4, dtype=F64),
                             basis, prior_var=1e-2, fixed_t=[0.0, 0.5, 1.0])


def two_obstacles(p: tp.ProMP, n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    ts = torch.rand(n, 2, generator=gen, dtype=F64) * 0.6 + 0.2
    ym = p.mean_trajectory(ts.reshape(-1)).reshape(n, 2, 2)
    return ym + 0.03 * torch.randn(n, 2, 2, generator=gen, dtype=F64)


@pytest.mark.parametrize("bound", [None, 3.0, 0.8])
def test_captured_scp_subproblems_match_clarabel(fig4_like, bound, monkeypatch):
    """Every subproblem the SCP hands DAQP one at a time (the pure QP, and with the
    ball the sequence of QPs; with b = 0.8 some are infeasible), solved again by
    Clarabel: the same status, the same objective, DAQP's answer feasible; and warm
    starts change nothing but the work. (The SCP hands these plain subproblems to
    the batched path by default: test_active_set.py; here the one-problem path.)"""
    monkeypatch.setattr(scp_rows, "_BATCHED", False)
    monkeypatch.setattr(scp_compiled, "ENABLED", False)
    obs = two_obstacles(fig4_like, 12, seed=3)
    t = torch.linspace(0, 1, 60, dtype=F64)
    radii = torch.tensor([0.06, 0.04], dtype=F64)
    res, calls = capture(lambda: avoid(fig4_like, obs, radii, mode="trajectory", t=t,
                                       mahalanobis=bound, solver="daqp"))
    assert len(calls) >= 10
    statuses = set()
    warm = 0
    for args, kw, got in calls:
        ref_st, ref_u = clarabel_one(*args, **kw)
        statuses.add(got.status)
        assert got.status == ref_st
        if ref_st != QPStatus.SOLVED:
            continue
        assert_feasible(got.u, args[2], args[3], kw)
        o, o_ref = objective(*args, got.u), objective(*args, ref_u)
        assert abs(o - o_ref) <= 1e-7 * (1 + abs(o_ref))
        if kw.get("lam0") is not None:
            warm += 1
            cold = D.solve_unit_rows(*args, **{k: v for k, v in kw.items()
                                               if k not in ("lam0", "nu0")})
            assert abs(objective(*args, cold.u) - o) <= 1e-9 * (1 + abs(o))
    assert warm > 0
    if bound == 0.8:
        assert QPStatus.INFEASIBLE in statuses
    # and the SCP's verdicts equal those of the same SCP on Clarabel
    ref = avoid(fig4_like, obs, radii, mode="trajectory", t=t, mahalanobis=bound,
                solver="clarabel")
    assert res.status.tolist() == ref.status.tolist()


def test_captured_elastic_subproblems_with_a_box_match_clarabel(fig4_like, monkeypatch):
    """Task-space clearance through a 2-link arm: elastic rows, the box trust region
    and the ball; penalties are huge (1e7), so objectives are compared from ``u``
    (DAQP may only be better, by Clarabel's own tolerance times the penalty)."""
    monkeypatch.setattr(scp_rows, "_BATCHED", False)  # the batched path: test_active_set
    t = torch.linspace(0, 1, 50, dtype=F64)
    pts, _ = two_link(fig4_like.mean_trajectory(t))
    obs = (pts[15, 1] + torch.tensor([0.0, 0.02], dtype=F64))[None]
    radii = torch.tensor([[0.02], [0.06]], dtype=F64)
    res, calls = capture(lambda: avoid(fig4_like, obs, radii, mode="trajectory", t=t,
                                       points_fn=two_link, objective="mahalanobis",
                                       mahalanobis=30.0, max_iter=60, solver="daqp"))
    assert bool(res.feasible), res.status_names()
    assert any(kw.get("lb") is not None and kw.get("penalty") is not None
               for _, kw, _ in calls)
    for args, kw, got in calls:
        ref_st, ref_u = clarabel_one(*args, **kw)
        assert got.status == ref_st == QPStatus.SOLVED
        assert_feasible(got.u, args[2], args[3], kw, tol=1e-8)
        o = objective(*args, got.u, kw["penalty"])
        o_ref = objective(*args, ref_u, kw["penalty"])
        assert o <= o_ref + 1e-7 * abs(o_ref)


def test_infeasible_subproblems_are_reported_by_both():
    """Rows that exclude each other; rows whose min-norm point lies outside the ball;
    a box disjoint from the ball; the same with elastic rows (then only the box and
    the ball can conflict)."""
    diag, c = np.ones(2), np.zeros(2)
    cases = [
        (np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([1.0, 0.0]), {}),
        (np.array([[1.0, 1.0]]), np.array([3.0]), {"ball": 2.0}),
        (np.zeros((0, 2)), np.zeros(0), {"ball": 1.0, "lb": np.array([1.5, -1.0]),
                                         "ub": np.array([2.0, 1.0])}),
        (np.array([[1.0, 0.0]]), np.array([5.0]), {"ball": 1.0, "penalty": 10.0,
                                                   "lb": np.array([1.5, -1.0]),
                                                   "ub": np.array([2.0, 1.0])}),
    ]
    for g, h, kw in cases:
        got = D.solve_one(diag, c, g, h, **kw)
        ref_st, _ = clarabel_one(diag, c, g, h, **kw)
        assert got.status == ref_st == QPStatus.INFEASIBLE, kw
    # feasible twins: the ball just large enough, the elastic rows alone
    got = D.solve_one(diag, c, np.array([[1.0, 1.0]]), np.array([3.0]), ball=2.2)
    assert got.status == QPStatus.SOLVED
    np.testing.assert_allclose(got.u, [1.5, 1.5], atol=1e-9)
    got = D.solve_one(diag, c, np.array([[1.0, 0.0]]), np.array([5.0]), penalty=10.0)
    assert got.status == QPStatus.SOLVED
    np.testing.assert_allclose(got.u, [5.0, 0.0], atol=1e-6)  # penalty 10 > 5: met


def test_padded_batch_wrapper_drops_masked_rows():
    """``solve_qp_daqp`` on a padded batch equals ``solve_one`` on the real rows, and
    its multipliers are Clarabel's sign convention (z >= 0 on active rows)."""
    diag, c, g, h, mask, kw = make_batch(7, 5, 6, 9, ball=True, pad=0.3)
    sol = D.solve_qp_daqp(diag, c, g, h, mask, **kw)
    ref = solve_qp_clarabel(diag, c, g, h, mask, **kw)
    assert sol.status.tolist() == ref.status.tolist()
    torch.testing.assert_close(sol.u, ref.u, atol=1e-6, rtol=0)
    assert (sol.z_clear >= -1e-12).all() and (sol.z_clear[~mask] == 0).all()
    for i in range(5):
        keep = mask[i].numpy()
        one = D.solve_one(diag[i].numpy(), c[i].numpy(), g[i].numpy()[keep],
                          h[i].numpy()[keep], ball=3.0)
        np.testing.assert_array_equal(one.u, sol.u[i].numpy())


def test_bad_rows_are_refused():
    with pytest.raises(ValueError, match="G must have shape"):
        D.solve_one(np.ones(3), np.zeros(3), np.ones((2, 4)), np.zeros(2))


def test_hard_via_points_stay_exactly_where_they_are(fig4_like):
    """Hard-conditioned (zero noise) on the start's position and zero velocity at
    both ends, and on a via-point's position and velocity: Sigma is exactly singular
    (rank n - 10 here, plus the prior's pinned points), and avoidance must not move
    any of it: positions and velocities there are kept to round-off."""
    t_hard = torch.tensor([[0.0, 0.35, 1.0]], dtype=F64)
    state = torch.tensor([[[0.0, 0.0, 0.0, 0.0], [0.15, 0.12, 0.3, 0.2],
                           [0.4, 0.4, 0.0, 0.0]]], dtype=F64)  # (x, y, vx, vy)
    post = fig4_like.condition(state, t=t_hard, observe="state")
    lam = torch.linalg.eigvalsh(post.cov[0])
    assert int((lam < 1e-10 * lam.max()).sum()) >= 10  # exactly singular
    t = torch.linspace(0, 1, 80, dtype=F64)
    ym = post.mean_trajectory(t)[0]
    # obstacles next to the via-point and mid-way elsewhere, with their own radii
    obs = torch.stack([ym[26] + torch.tensor([0.012, -0.01], dtype=F64),
                       ym[60] + torch.tensor([-0.01, 0.01], dtype=F64)])[None]
    for solver in ("daqp", "clarabel"):
        for objective_ in ("euclidean", "mahalanobis"):
            res = avoid(post, obs, torch.tensor([0.03, 0.04], dtype=F64), mode="trajectory",
                        t=t, objective=objective_, solver=solver, max_iter=60)
            assert bool(res.feasible[0]), res.status_names()
            assert float((res.weights - post.mean).abs().max()) > 1e-3  # it did move
            got = res.trajectory(t_hard[0], observe="state")[0]
            torch.testing.assert_close(got, state[0], atol=1e-10, rtol=0)

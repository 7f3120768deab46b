"""Rows at points between two overlapping clearances (torchpromp.avoid.scp_overlap): every
row stays an inner half-space of its own clearance (checked against the metric distance
at random points), the two rows of such a point share one normal across the line of
centres, other rows are untouched; and on the default recipe's problems whose mean runs
between two overlapping obstacles the SCP's first step stays near the mean where the
radial rows' wedge sent it to a far loop, with answers that an independent local solver
(scipy's SLSQP on the clearance constraints themselves) cannot improve."""

from __future__ import annotations

import importlib
import math

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_wild_starts import _plane_speed, shard  # noqa: F401  (a fixture)

from torchpromp.avoid.paper import _mdist
from torchpromp.avoid.scp_overlap import overlap_rows

scp = importlib.import_module("torchpromp.avoid.scp")
scp_compiled = importlib.import_module("torchpromp.avoid.scp_compiled")
F64 = torch.float64


def _radial_rows(pts, obs, m):
    """Every (problem, time, point, obstacle) as a row with its radial normal
    ``M (p - c) / ||p - c||_M`` and offset ``||p - c||_M`` (the SCP's own rows)."""
    r, ta, n_p, _ = pts.shape
    n_o = obs.shape[1]
    ri, ti, pi, oi = (x.reshape(-1) for x in torch.meshgrid(
        torch.arange(r), torch.arange(ta), torch.arange(n_p), torch.arange(n_o),
        indexing="ij"))
    dv = pts[ri, ti, pi] - obs[ri, oi]
    fr = _mdist(dv, m)
    return ri, ti, pi, oi, fr, m * dv / fr[:, None]


@settings(max_examples=60, deadline=None)
@given(r=st.integers(1, 4), n_o=st.integers(2, 3), k=st.integers(2, 3),
       ta=st.integers(1, 8), slab=st.booleans(), seed=st.integers(0, 2**31 - 1))
def test_overlap_rows_are_inner_half_spaces_with_one_normal_between_the_centres(
        r, n_o, k, ta, slab, seed):
    gen = torch.Generator().manual_seed(seed)
    n_p = 2
    m = 0.5 + torch.rand(k, generator=gen, dtype=F64) * 2
    if slab:  # a zero weight, as a slab metric has
        m[0] = 0.0
    obs = torch.randn(r, n_o, k, generator=gen, dtype=F64) * 0.3
    # points near the centres' middle: many lie between two of them
    pts = obs.mean(1)[:, None, None] + torch.randn(r, ta, n_p, k, generator=gen,
                                                   dtype=F64) * 0.3
    dd = 0.3 + torch.rand(r, n_p, n_o, generator=gen, dtype=F64)
    f = _mdist(pts.unsqueeze(-2) - obs[:, None, None], m)  # (R, Ta, P, O)
    ri, ti, pi, oi, fr, nrm = _radial_rows(pts, obs, m)
    fr0, nrm0 = fr.clone(), nrm.clone()
    fr_n, nrm_n = overlap_rows(pts, obs, f, dd, m, ri, ti, pi, oi, fr, nrm)
    assert torch.equal(fr, fr0) and torch.equal(nrm, nrm0)  # inputs untouched
    # an inner half-space: n^T x <= ||x||_M for every x, tight at the row's own offset
    x = torch.randn(64, ri.numel(), k, generator=gen, dtype=F64)
    assert bool(((nrm_n * x).sum(-1) <= _mdist(x, m) * (1 + 1e-12) + 1e-12).all())
    dv = pts[ri, ti, pi] - obs[ri, oi]
    torch.testing.assert_close(fr_n, (nrm_n * dv).sum(-1), rtol=1e-12, atol=1e-12)
    # which rows changed: those of a point inside both clearances of a pair whose
    # offsets make an obtuse angle in the metric (p between the centres)
    d_a = pts[ri, ti, pi, None] - obs[ri]  # (Q, O, k) the point's offsets
    inside = f[ri, ti, pi] < dd[ri, pi]  # (Q, O)
    obtuse = ((d_a[:, :, None] * m) * d_a[:, None]).sum(-1) < 0  # (Q, O, O)
    mine = torch.nn.functional.one_hot(oi, n_o).bool()  # (Q, O)
    between = (obtuse & inside[:, :, None] & inside[:, None, :] &
               (mine[:, :, None] | mine[:, None, :])).flatten(1).any(-1)
    changed = (nrm_n != nrm).any(-1) | (fr_n != fr)
    assert torch.isfinite(nrm_n).all() and torch.isfinite(fr_n).all()
    assert not bool((changed & ~between).any())
    if not slab:  # every such row has a side (with a zero weight it may have none)
        assert torch.equal(changed, between)
    between = changed
    if n_o == 2:  # one pair: both rows of a point take the same normal, across the line
        line = obs[ri, 1] - obs[ri, 0]
        across = (nrm_n[between] * line[between]).sum(-1)
        assert float(across.abs().sum()) < 1e-12 * (1 + across.numel())
        key = (ri * ta + ti) * n_p + pi
        for q in between.nonzero().squeeze(-1).tolist():
            twin = (key == key[q]) & (oi != oi[q])
            torch.testing.assert_close(nrm_n[twin], nrm_n[q].expand(1, k))


def test_a_path_along_the_line_of_centres_goes_round_one_side():
    # two overlapping discs on the x axis, a path along that axis through both: the
    # offsets from the line sum to zero, the common normal is still across the line
    m = torch.tensor([1.0, 4.0], dtype=F64)
    obs = torch.tensor([[[-0.1, 0.0], [0.1, 0.0]]], dtype=F64)  # (1, 2, 2)
    x = torch.linspace(-0.3, 0.3, 12, dtype=F64)  # no point on a centre
    pts = torch.stack([x, torch.zeros_like(x)], -1)[None, :, None]  # (1, 12, 1, 2)
    dd = torch.full((1, 1, 2), 0.25, dtype=F64)
    f = _mdist(pts.unsqueeze(-2) - obs[:, None, None], m)
    ri, ti, pi, oi, fr, nrm = _radial_rows(pts, obs, m)
    fr_n, nrm_n = overlap_rows(pts, obs, f, dd, m, ri, ti, pi, oi, fr, nrm)
    between = (x.abs() < 0.1 - 1e-12)[ti]  # strictly between the centres
    assert bool(between.any())
    # radial: the two rows of such a point face exactly opposite ways (no point meets both
    # within any distance); common: one unit normal across the line, offset 0
    torch.testing.assert_close(nrm_n[between, 0], torch.zeros_like(nrm_n[between, 0]))
    torch.testing.assert_close((nrm_n[between].square() / m).sum(-1),
                               torch.ones_like(fr_n[between]))
    torch.testing.assert_close(fr_n[between], torch.zeros_like(fr_n[between]))
    assert torch.equal(nrm_n[~between], nrm[~between]) and torch.equal(fr_n[~between],
                                                                     fr[~between])


def _first_steps(monkeypatch):
    """Record the largest ``|u|`` of each problem's first subproblem answer of the first
    start (the first call of the engine's ``_subproblems``)."""
    seen = []
    orig = scp._Engine._subproblems

    def record(self, s, common, warm):
        st_, u, lu = orig(self, s, common, warm)
        if not seen:
            seen.append(u.abs().amax(-1).clone())
        return st_, u, lu

    monkeypatch.setattr(scp._Engine, "_subproblems", record)
    advance = scp_compiled._advance  # the compiled SCP: its first step's answers

    def record_compiled(open_idx, pidx, qp_status, u_new, *rest):
        if not seen:
            seen.append(torch.from_numpy(np.abs(u_new).max(-1)))
        return advance(open_idx, pidx, qp_status, u_new, *rest)

    monkeypatch.setattr(scp_compiled, "_advance", record_compiled)
    return seen


def _objective(dist, w):
    return (w - dist.mean).square().sum(-1)


def test_the_first_step_stays_near_the_mean_where_the_radial_rows_wedge(shard,  # noqa: F811
                                                                         monkeypatch):
    shard_mod, model, dist, obs, radii, t = shard
    monkeypatch.setattr(scp, "_WILD_U", math.inf)  # the first start's own answers
    with torch.no_grad():
        # the radial rows (before this change): the first step runs off, and the first
        # start ends in far loops
        monkeypatch.setattr(scp, "_OVERLAP_ROWS", False)
        seen = _first_steps(monkeypatch)
        w_radial, _ = shard_mod._avoid(model, dist, obs, radii, t)
        step_radial = seen[0]
        monkeypatch.undo()
        monkeypatch.setattr(scp, "_WILD_U", 30.0)
        w_retried, _ = shard_mod._avoid(model, dist, obs, radii, t)  # with the retries
        monkeypatch.setattr(scp, "_WILD_U", math.inf)
        seen = _first_steps(monkeypatch)
        w, status = shard_mod._avoid(model, dist, obs, radii, t)
        step = seen[0]
    far = _plane_speed(dist, w_radial, t) > 1.0
    assert int(far.sum()) >= 1 and float(step_radial.max()) > 1e4  # the case exists here
    assert float(step.max()) < 1e3
    assert all(s == "SOLVED" for s in status)
    assert float(_plane_speed(dist, w, t).max()) < 0.5  # no far loop, without any retry
    # never worse than the radial rows with their retries
    obj, obj_retried = _objective(dist, w), _objective(dist, w_retried)
    assert bool((obj <= obj_retried * (1 + 1e-3)).all())
    # an independent local solver started at the answers of the problems that ran off
    # finds nothing better nearby
    recipe = model.recipe
    extra = model.hand_radius + shard_mod.LIFT_MARGIN if recipe.lifted else 0.0
    assert recipe.obstacles.metric in (None, (1.0, 1.0))  # the reference's Euclidean metric
    clear = shard_mod.CLEARANCE_SAFETY * (radii + recipe.obstacles.clearance + extra)
    tg = t[::max(1, (t.numel() - 1) // shard_mod.AVOID_INTERVALS)]
    for i in far.nonzero().squeeze(-1).tolist()[:3]:
        ref = _slsqp(dist[i], obs[i], clear[i], tg, w[i])
        assert float(obj[i]) <= ref * (1 + 1e-4) + 1e-9
    # the padded rows of the other solvers take the same rows: the same answers
    idx = far.nonzero().squeeze(-1)
    for solver in ("clarabel", "batched"):
        monkeypatch.setattr(shard_mod, "AVOID_SOLVER", solver)
        with torch.no_grad():
            w_s, status_s = shard_mod._avoid(model, dist[idx], obs[idx], radii[idx], t)
        assert all(s == "SOLVED" for s in status_s)
        torch.testing.assert_close(_objective(dist[idx], w_s), obj[idx], rtol=1e-5, atol=0)


def _slsqp(dist, obs, clear, t, w0) -> float:
    """``min ||w - mu||^2`` over the directions of ``dist``'s covariance, subject to the
    clearance at the grid ``t`` (``||q(t) - c|| >= D``) and between its points
    (``>= 0.99 D``, the SCP's contract), from ``w0``: the objective SLSQP reaches."""
    from scipy.optimize import minimize

    lam, vec = torch.linalg.eigh(dist.cov)
    vk = vec[:, lam > 1e-10 * lam.max()]  # the directions that may move
    frac = torch.tensor([0.25, 0.5, 0.75], dtype=F64)
    t_fine = (t[:-1, None] + (t[1:] - t[:-1])[:, None] * frac).reshape(-1)
    need = torch.cat([clear.expand(t.numel(), -1), 0.99 * clear.expand(t_fine.numel(), -1)])
    t_all = torch.cat([t, t_fine])
    mu = dist.mean

    def cons(z):
        w = mu + vk @ torch.as_tensor(z)
        q = dist.trajectory(w, t=t_all)  # (Ta, 2)
        return ((q[:, None] - obs[None]).norm(dim=-1) - need).reshape(-1).numpy()

    z0 = (vk.T @ (w0 - mu)).numpy()
    assert float(cons(z0).min()) > -1e-7  # the answer itself is clear
    res = minimize(lambda z: float(np.dot(z, z)), z0, jac=lambda z: 2 * z,
                   constraints=[{"type": "ineq", "fun": cons}], method="SLSQP",
                   options={"maxiter": 200, "ftol": 1e-12})
    z = res.x if float(cons(res.x).min()) > -1e-7 else z0
    return float(np.dot(z, z))

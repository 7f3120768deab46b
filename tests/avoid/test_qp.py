"""The batched SCP-subproblem solver against Clarabel, brute force and its own
algebra (torchpromp.avoid.qp, torchpromp.avoid.clarabel_qp)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from torchpromp.avoid import cones as Q
from torchpromp.avoid.clarabel_qp import solve_qp_clarabel
from torchpromp.avoid.qp import QPStatus, solve_qp

F64 = torch.float64


def make_batch(seed: int, bsz: int, n: int, m: int, *, ball=True, box=0, trust=False,
               elastic=False, lowrank=0, shared_a=True, pad=0.0):
    """A batch of feasible problems: a point ``u0`` inside every constraint is planted."""
    gen = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=gen, dtype=F64)

    b = 3.0
    u0 = rnd(bsz, n)
    u0 = u0 / u0.norm(dim=-1, keepdim=True).clamp_min(1e-12) * (0.6 * b) * torch.rand(
        bsz, 1, generator=gen, dtype=F64)
    kw: dict = {}
    diag = torch.rand(bsz, n, generator=gen, dtype=F64) + 0.05
    c = 2 * rnd(bsz, n)
    g = rnd(bsz, m, n)
    h = (g @ u0[..., None]).squeeze(-1) - torch.rand(bsz, m, generator=gen, dtype=F64)
    # some rows pushed to cut off the unconstrained optimum
    mask = torch.rand(bsz, m, generator=gen) >= pad
    if ball:
        kw["ball"] = b
    if box:
        a = rnd(box, n) * 0.5 if shared_a else rnd(bsz, box, n) * 0.5
        au = (u0 @ a.T) if shared_a else (a @ u0[..., None]).squeeze(-1)
        kw["A"] = a
        kw["lo"] = au - torch.rand(bsz, box, generator=gen, dtype=F64) * 0.5
        kw["hi"] = au + torch.rand(bsz, box, generator=gen, dtype=F64) * 0.5
        kw["hi"][:, :1] = torch.inf  # one unbounded side
    if trust:
        uk = u0 + 0.5 * rnd(bsz, n)
        kw["trust_center"] = uk
        kw["trust_radius"] = (u0 - uk).norm(dim=-1) + 0.3
    if elastic:
        kw["penalty"] = 50.0
    if lowrank:
        kw["lowrank"] = 0.5 * rnd(bsz, n, lowrank)
    return diag, c, g, h, mask, kw


def clear_cut_active(sol, g, h, mask, tol=1e-4):
    """(active, decided): rows with a clearly positive multiplier, and rows where the
    reference is clear-cut (clearly active, or clearly slack)."""
    slack = (g @ sol.u[..., None]).squeeze(-1) + sol.slack - h
    if g.shape[1] == 0:
        return mask, mask
    scale = 1 + sol.z_clear.abs().amax(-1, keepdim=True)
    act = sol.z_clear > tol * scale
    decided = mask & (act | (slack > tol))
    return act, decided


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(1, 10), m=st.integers(0, 7),
       ball=st.booleans(), box=st.integers(0, 4), trust=st.booleans(), elastic=st.booleans(),
       lowrank=st.integers(0, 2), shared=st.booleans(), pad=st.sampled_from([0.0, 0.3]))
def test_matches_clarabel(seed, n, m, ball, box, trust, elastic, lowrank, shared, pad):
    diag, c, g, h, mask, kw = make_batch(seed, 6, n, m, ball=ball, box=box, trust=trust,
                                         elastic=elastic, lowrank=lowrank, shared_a=shared,
                                         pad=pad)
    ours = solve_qp(diag, c, g, h, mask, **kw)
    ref = solve_qp_clarabel(diag, c, g, h, mask, **kw)
    assert (ref.status == QPStatus.SOLVED).all()
    assert (ours.status == QPStatus.SOLVED).all(), ours.status
    rel = (ours.objective - ref.objective).abs() / (1 + ref.objective.abs())
    assert float(rel.max()) <= 1e-6
    act_o, _ = clear_cut_active(ours, g, h, mask)
    act_r, decided = clear_cut_active(ref, g, h, mask)
    assert bool((act_o == act_r)[decided].all())
    assert torch.allclose(ours.u, ref.u, atol=1e-4 * (1 + float(ref.u.abs().max())))


def test_wam_sized_batch_matches_clarabel():
    """n = 140, tens of clearance rows, elastic + trust region, and joint-limit rows."""
    diag, c, g, h, mask, kw = make_batch(3, 8, 140, 30, box=70, trust=True, elastic=True,
                                         pad=0.2)
    ours = solve_qp(diag, c, g, h, mask, **kw)
    ref = solve_qp_clarabel(diag, c, g, h, mask, **kw)
    assert (ours.status == 0).all() and (ref.status == 0).all()
    rel = (ours.objective - ref.objective).abs() / (1 + ref.objective.abs())
    assert float(rel.max()) <= 1e-6


def test_infeasible_detected_by_both():
    n, bsz = 4, 4
    diag, c = torch.ones(bsz, n, dtype=F64), torch.zeros(bsz, n, dtype=F64)
    g = torch.zeros(bsz, 2, n, dtype=F64)
    g[:, 0, 0] = 1.0
    h = torch.tensor([[4.0, -1.0]] * bsz, dtype=F64)  # u_0 >= 4 ...
    kw = dict(ball=torch.tensor([3.0, 3.0, 5.0, 5.0], dtype=F64))  # ... with ||u|| <= 3
    # problem 2: feasible (b = 5); problem 3: a bound row u_1 + u_0 <= -2 makes it not
    a = torch.zeros(1, n, dtype=F64)
    a[0, 0] = a[0, 1] = 1.0
    kw.update(A=a, lo=torch.full((bsz, 1), -torch.inf, dtype=F64),
              hi=torch.tensor([[10.0], [10.0], [10.0], [-6.0]], dtype=F64))
    ours = solve_qp(diag, c, g, h, **kw)
    ref = solve_qp_clarabel(diag, c, g, h, **kw)
    want = [QPStatus.INFEASIBLE, QPStatus.INFEASIBLE, QPStatus.SOLVED, QPStatus.INFEASIBLE]
    assert ref.status.tolist() == want
    assert ours.status.tolist() == want
    assert ours.certificate[0] > 0 and torch.isnan(ours.certificate[2])
    assert ours.iterations.max() < 200  # detected, not iterated forever


def test_trust_region_disjoint_from_ball_infeasible():
    n = 3
    diag, c = torch.ones(1, n, dtype=F64), torch.zeros(1, n, dtype=F64)
    ctr = torch.tensor([[5.0, 0.0, 0.0]], dtype=F64)
    ours = solve_qp(diag, c, ball=1.0, trust_center=ctr, trust_radius=1.0)
    ref = solve_qp_clarabel(diag, c, ball=1.0, trust_center=ctr, trust_radius=1.0)
    assert int(ref.status[0]) == int(ours.status[0]) == QPStatus.INFEASIBLE
    # touching balls: feasible, the single point u = (1, 0, 0)
    ctr2 = torch.tensor([[2.5, 0.0, 0.0]], dtype=F64)
    ok = solve_qp(diag, c, ball=1.0, trust_center=ctr2, trust_radius=1.5 + 1e-3)
    assert int(ok.status[0]) == QPStatus.SOLVED and abs(float(ok.u[0, 0]) - 1.0) < 2e-3


@pytest.mark.parametrize("seed", range(4))
def test_brute_force_2d(seed):
    """Tiny 2-D problems: SLSQP from a grid of starts, keep the best feasible."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.2, 2.0, 2)
    c = rng.normal(size=2) * 2
    g = rng.normal(size=(3, 2))
    h = g @ np.array([0.3, -0.2]) - rng.uniform(0, 0.5, 3)
    b = 1.5
    cons = [{"type": "ineq", "fun": lambda u: g @ u - h},
            {"type": "ineq", "fun": lambda u: b**2 - u @ u}]
    best = np.inf
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 5), np.linspace(-1, 1, 5)), -1)
    for u0 in grid.reshape(-1, 2):
        r = minimize(lambda u: 0.5 * u @ (d * u) + c @ u, u0, method="SLSQP",
                     constraints=cons, options={"ftol": 1e-14, "maxiter": 500})
        if r.success and (g @ r.x - h).min() > -1e-9 and r.x @ r.x <= b**2 + 1e-9:
            best = min(best, r.fun)
    t = lambda a: torch.as_tensor(a, dtype=F64)[None]  # noqa: E731
    ours = solve_qp(t(d), t(c), t(g), t(h), ball=b)
    assert int(ours.status[0]) == QPStatus.SOLVED
    assert abs(float(ours.objective[0]) - best) <= 1e-6 * (1 + abs(best))


def test_padding_rows_change_nothing():
    diag, c, g, h, mask, kw = make_batch(7, 5, 6, 4, trust=True, elastic=True)
    ref = solve_qp(diag, c, g, h, mask, **kw)
    # pad with 3 rows of garbage, masked out
    gp = torch.cat([g, 100 * torch.randn(5, 3, 6, dtype=F64)], 1)
    hp = torch.cat([h, 1e3 * torch.ones(5, 3, dtype=F64)], 1)
    mp = torch.cat([mask, torch.zeros(5, 3, dtype=torch.bool)], 1)
    out = solve_qp(diag, c, gp, hp, mp, **kw)
    assert (out.status == 0).all()
    assert torch.allclose(out.objective, ref.objective, rtol=1e-7)
    assert torch.allclose(out.u, ref.u, atol=1e-4)
    assert (out.z_clear[:, 4:] == 0).all() and (out.slack[:, 4:].abs() < 1e-6).all()


def test_empty_batch_and_no_rows():
    n = 5
    e = solve_qp(torch.ones(0, n, dtype=F64), torch.zeros(0, n, dtype=F64),
                 torch.zeros(0, 3, n, dtype=F64), torch.zeros(0, 3, dtype=F64), ball=2.0)
    assert e.u.shape == (0, n) and e.status.shape == (0,)
    # no rows, no cones: u = -c / D exactly
    c = torch.tensor([[1.0, -2.0, 0.5, 0.0, 3.0]], dtype=F64)
    d = torch.tensor([[1.0, 2.0, 0.5, 1.0, 3.0]], dtype=F64)
    r = solve_qp(d, c)
    assert torch.allclose(r.u, -c / d) and int(r.status[0]) == QPStatus.SOLVED
    # ball only: the projection of -c/D scaled onto ||u|| <= b (D = I)
    r = solve_qp(torch.ones_like(c), c, ball=1.0)
    assert torch.allclose(r.u, -c / c.norm(), atol=1e-7)


def test_degenerate_inputs():
    n = 3
    d, c = torch.ones(2, n, dtype=F64), torch.zeros(2, n, dtype=F64)
    g = torch.zeros(2, 2, n, dtype=F64)
    h = torch.tensor([[-1.0, 0.0], [1.0, -1.0]], dtype=F64)  # 0 >= -1, 0 >= 0 | 0 >= 1
    r = solve_qp(d, c, g, h, ball=1.0)
    assert r.status.tolist() == [QPStatus.SOLVED, QPStatus.INFEASIBLE]
    assert torch.isfinite(r.u).all()
    # duplicated active rows
    g2 = torch.tensor([[[1.0, 0, 0], [1.0, 0, 0]]], dtype=F64)
    r = solve_qp(d[:1], c[:1], g2, torch.tensor([[0.5, 0.5]], dtype=F64), ball=1.0)
    assert int(r.status[0]) == 0 and abs(float(r.u[0, 0]) - 0.5) < 1e-7
    with pytest.raises(ValueError, match="G must be finite"):
        solve_qp(d, c, g.clone().fill_(float("nan")), h)
    with pytest.raises(ValueError, match="diag must be positive"):
        solve_qp(torch.zeros_like(d), c)
    with pytest.raises(ValueError, match="G must have shape"):
        solve_qp(d, c, g[:, :, :2], h)
    with pytest.raises(ValueError, match="ball must be positive"):
        solve_qp(d, c, ball=0.0)


def test_nt_scaling_identity():
    """``W z = W^-1 s`` (= lam), and the ``u``-block formula of ``W^-2`` used by the
    structured solver, against dense matrices."""
    gen = torch.Generator().manual_seed(0)
    s = torch.randn(4, 5, generator=gen, dtype=F64)
    z = torch.randn(4, 5, generator=gen, dtype=F64)
    s[:, 0] = s[:, 1:].norm(dim=-1) + 0.3
    z[:, 0] = z[:, 1:].norm(dim=-1) + 0.1
    beta, v = Q._nt(s, z)
    lam1 = Q._w_apply(beta, v, z)
    lam2 = Q._w_apply(beta, v, s, inverse=True)
    assert torch.allclose(lam1, lam2, atol=1e-12)
    eye = torch.eye(5, dtype=F64)
    w = torch.stack([Q._w_apply(beta, v, eye[i].expand(4, 5)) for i in range(5)], -1)
    winv2 = torch.linalg.inv(w @ w)  # test oracle only
    v1 = v[:, 1:]
    blk = beta.pow(-2)[:, None, None] * (torch.eye(4, dtype=F64) + 8 * (
        1 + v1.square().sum(-1))[:, None, None] * v1[:, :, None] * v1[:, None, :])
    assert torch.allclose(winv2[:, 1:, 1:], blk, atol=1e-10)


def test_float32_and_dtype_follow_inputs():
    diag, c, g, h, mask, kw = make_batch(1, 3, 4, 3, trust=True)
    r64 = solve_qp(diag, c, g, h, mask, **kw)
    f = {k: (v.float() if isinstance(v, torch.Tensor) else v) for k, v in kw.items()}
    r32 = solve_qp(diag.float(), c.float(), g.float(), h.float(), mask, tol=1e-5, **f)
    assert r32.u.dtype == torch.float32
    assert (r32.status == 0).all()
    assert torch.allclose(r32.u.double(), r64.u, atol=5e-3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    diag, c, g, h, mask, kw = make_batch(2, 64, 40, 12, box=10, trust=True, elastic=True)
    cpu = solve_qp(diag, c, g, h, mask, **kw)
    dev = {k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in kw.items()}
    gpu = solve_qp(diag.cuda(), c.cuda(), g.cuda(), h.cuda(), mask.cuda(), **dev)
    assert gpu.u.is_cuda
    assert (gpu.status.cpu() == cpu.status).all()
    assert torch.allclose(gpu.objective.cpu(), cpu.objective, rtol=1e-6)


def test_clarabel_in_place_update_matches_fresh_solver():
    from torchpromp.avoid.clarabel_qp import ClarabelQP

    diag, c, g, h, mask, kw = make_batch(5, 4, 5, 3, box=2, trust=True, elastic=True, pad=0.3)
    shared = ClarabelQP()
    reused = solve_qp_clarabel(diag, c, g, h, mask, **kw, solver=shared)
    assert len(shared._cache) == 1  # one solver for the shape, updated in place
    for i in range(4):
        one = {k: (v[i:i + 1] if isinstance(v, torch.Tensor) and k != "A" else v)
               for k, v in kw.items()}
        fresh = solve_qp_clarabel(diag[i:i + 1], c[i:i + 1], g[i:i + 1], h[i:i + 1],
                                  mask[i:i + 1], **one, solver=ClarabelQP())
        assert torch.allclose(fresh.u, reused.u[i:i + 1], atol=1e-7)

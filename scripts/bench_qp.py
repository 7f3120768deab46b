"""Benchmark the batched SCP-subproblem solver (torchpromp.avoid.qp) against Clarabel.

Random subproblems of the two sizes the SCP produces (feasible by construction:
a point inside every constraint is planted; the Hessian diagonal log-uniform in
[1e-5, 1] like a covariance's eigenvalues under the Euclidean objective):

* ``fig4``: 2 DoF x 20 basis functions, ``n = 40``, 20 clearance rows (a quarter
  of them padding), ``||u|| <= 3``; the identity-map SCP's subproblem.
* ``fig4-trust``: the same with elastic clearance rows and a trust region.
* ``wam``: 7 DoF x 20, ``n = 140``, 40 elastic clearance rows, ball, trust region.
* ``wam-limits``: ``wam`` plus 140 joint-limit rows (7 joints at 20 times; ``A``
  shared by the batch).
* ``qp``: ``fig4`` without the cones (clearance rows plus 20 box rows), where the
  batched QP packages apply: qpth (batched IPM in torch) and ProxQP's
  ``solve_in_parallel`` are timed too when importable.

Clarabel (direct API, one persistent solver per shape updated in place) runs on
the first ``--ref`` problems of each batch; throughput is per problem. Agreement:
same status, objective relative error, same clear-cut active set.

Usage: python scripts/bench_qp.py [--quick] [--json PATH] [--threads N] [--device cuda]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch

from torchpromp.avoid.clarabel_qp import ClarabelQP, solve_qp_clarabel
from torchpromp.avoid.qp import QPStatus, solve_qp

F64 = torch.float64


def problems(kind: str, bsz: int, seed: int, device: str = "cpu"):
    gen = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=gen, dtype=F64)

    n, m = (140, 40) if kind.startswith("wam") else (40, 20)
    u0 = rnd(bsz, n)
    u0 = u0 / u0.norm(dim=-1, keepdim=True) * 2.0 * torch.rand(bsz, 1, generator=gen,
                                                               dtype=F64)
    diag = 10 ** (-5 * torch.rand(bsz, n, generator=gen, dtype=F64))
    # the objective pulls towards a target beyond some rows (so that they are active)
    target = u0 + 1.5 * rnd(bsz, n) / math.sqrt(n)
    c = -diag * target
    g = rnd(bsz, m, n)
    # rows cut through the neighbourhood of the origin (the mean) so that many are active
    h = (g @ u0[..., None]).squeeze(-1) - 0.3 * torch.rand(bsz, m, generator=gen, dtype=F64)
    mask = torch.rand(bsz, m, generator=gen) >= 0.25
    kw: dict = {}
    if kind != "qp":
        kw["ball"] = 3.0
    if kind in ("fig4-trust", "wam", "wam-limits"):
        uk = u0 + 0.3 * rnd(bsz, n)
        kw.update(trust_center=uk, trust_radius=(u0 - uk).norm(dim=-1) + 0.5, penalty=1e3)
    if kind in ("wam-limits", "qp"):
        r = 140 if kind == "wam-limits" else 20
        a = 0.2 * rnd(r, n)
        au = u0 @ a.T
        kw.update(A=a, lo=au - torch.rand(bsz, r, generator=gen, dtype=F64),
                  hi=au + torch.rand(bsz, r, generator=gen, dtype=F64))
    out = [diag, c, g, h, mask]
    out = [x.to(device) for x in out]
    kw = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in kw.items()}
    return out, kw


def take(args, kw, k):
    sub = [x[:k] for x in args]
    skw = {key: (v[:k] if isinstance(v, torch.Tensor) and v.ndim >= 1 and key != "A"
                 else v) for key, v in kw.items()}
    return sub, skw


def active(sol, g, h, mask, tol=1e-4):
    slack = (g @ sol.u[..., None]).squeeze(-1) + sol.slack - h
    scale = 1 + sol.z_clear.abs().amax(-1, keepdim=True)
    act = sol.z_clear > tol * scale
    return act, mask & (act | (slack > tol))


def bench_kind(kind: str, sizes: list[int], n_ref: int, device: str, peers: bool) -> dict:
    row: dict = {"kind": kind}
    args, kw = problems(kind, max(sizes), seed=1, device=device)
    solve_qp(*take(args, kw, 8)[0], **take(args, kw, 8)[1])  # warm-up
    for bsz in sizes:
        a, k = take(args, kw, bsz)
        t0, c0 = time.perf_counter(), time.process_time()
        sol = solve_qp(*a, **k)
        if device == "cuda":
            torch.cuda.synchronize()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        row[f"batched_{bsz}_per_s"] = bsz / wall
        row[f"batched_{bsz}_cpu_per_s"] = bsz / max(cpu, 1e-9)
        row[f"batched_{bsz}_iters"] = float(sol.iterations.float().mean())
        row[f"batched_{bsz}_solved"] = float((sol.status == QPStatus.SOLVED).float().mean())
    # reference on the first n_ref problems (CPU)
    a, k = take(args, kw, n_ref)
    a = [x.cpu() for x in a]
    k = {key: (v.cpu() if isinstance(v, torch.Tensor) else v) for key, v in k.items()}
    ref_solver = ClarabelQP()
    solve_qp_clarabel(*take(a, k, 2)[0], **take(a, k, 2)[1], solver=ref_solver)  # set-up
    t0, c0 = time.perf_counter(), time.process_time()
    ref = solve_qp_clarabel(*a, **k, solver=ref_solver)
    row["clarabel_per_s"] = n_ref / (time.perf_counter() - t0)
    row["clarabel_cpu_per_s"] = n_ref / max(time.process_time() - c0, 1e-9)
    ours = solve_qp(*a, **k)
    both = (ours.status == 0) & (ref.status == 0)
    rel = ((ours.objective - ref.objective).abs() / (1 + ref.objective.abs()))[both]
    ao, _ = active(ours, a[2], a[3], a[4])
    ar, dec = active(ref, a[2], a[3], a[4])
    row["status_agree"] = float((ours.status == ref.status).float().mean())
    row["obj_rel_max"] = float(rel.max()) if rel.numel() else math.nan
    row["active_agree"] = float(((ao == ar) | ~dec).all(-1)[both].float().mean())
    row["rows_active_mean"] = float(ar.sum(-1).float().mean())
    if kind == "qp" and peers:
        row.update(bench_peers(a, k, ref))
    return row


def bench_peers(a, k, ref) -> dict:
    """qpth and ProxQP on the cone-free problems (optional packages)."""
    out: dict = {}
    diag, c, g, h, mask = a
    bsz, n = c.shape
    # G u >= h  ->  -G u <= -h (masked rows dropped by zeroing: 0 <= 1)
    gg = torch.where(mask[..., None], -g, torch.zeros_like(g))
    hh = torch.where(mask, -h, torch.ones_like(h))
    aa = k["A"].expand(bsz, *k["A"].shape)
    gin = torch.cat([gg, aa, -aa], 1)
    hin = torch.cat([hh, k["hi"], -k["lo"]], 1)
    qmat = torch.diag_embed(diag)
    try:
        from qpth.qp import QPFunction, QPSolvers

        e = torch.empty(0, dtype=F64)
        t0 = time.perf_counter()
        x = QPFunction(verbose=-1, eps=1e-10, maxIter=50, solver=QPSolvers.PDIPM_BATCHED)(
            qmat, c, gin, hin, e, e)
        out["qpth_per_s"] = bsz / (time.perf_counter() - t0)
        obj = 0.5 * (x * diag * x).sum(-1) + (c * x).sum(-1)
        out["qpth_obj_rel_max"] = float(((obj - ref.objective).abs()
                                         / (1 + ref.objective.abs())).max())
    except Exception as exc:  # optional peer: report why it did not run
        out["qpth"] = f"not run: {type(exc).__name__}: {exc}"[:120]
    try:
        import numpy as np
        from proxsuite import proxqp

        qps = proxqp.dense.BatchQP()
        r = gin.shape[1]
        for i in range(bsz):  # building the batch is the peer's API, not timed
            qp = qps.init_qp_in_place(n, 0, r)
            qp.settings.eps_abs = 1e-9
            qp.settings.eps_rel = 0.0
            qp.init(np.diag(diag[i].numpy()), c[i].numpy(), None, None, gin[i].numpy(),
                    np.full(r, -1e20), hin[i].numpy())
        t0 = time.perf_counter()
        proxqp.dense.solve_in_parallel(num_threads=1, qps=qps)
        out["proxqp_per_s"] = bsz / (time.perf_counter() - t0)
        obj = torch.tensor([qps.get(i).results.info.objValue for i in range(bsz)], dtype=F64)
        out["proxqp_obj_rel_max"] = float(((obj - ref.objective).abs()
                                           / (1 + ref.objective.abs())).max())
    except Exception as exc:
        out["proxqp"] = f"not run: {type(exc).__name__}: {exc}"[:120]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-peers", action="store_true")
    opt = ap.parse_args()
    torch.set_num_threads(opt.threads)
    sizes = [64, 256] if opt.quick else [256, 1024]
    n_ref = 32 if opt.quick else 128
    if opt.smoke:
        sizes, n_ref = [2, 4], 2
    kinds = ["fig4", "fig4-trust", "wam", "wam-limits", "qp"]
    rows = [bench_kind(kd, sizes, n_ref, opt.device, not opt.no_peers) for kd in kinds]
    big = sizes[-1]
    print(f"device={opt.device} threads={opt.threads}; problems/s (wall; CPU time in brackets)")
    print(f"{'kind':<11} {'batched B=' + str(big):>22} {'clarabel':>18} {'speed-up':>8} "
          f"{'iters':>5} {'status=':>7} {'obj rel':>8} {'active=':>7} {'act rows':>8}")
    for r in rows:
        print(f"{r['kind']:<11} {r[f'batched_{big}_per_s']:>10.0f} "
              f"({r[f'batched_{big}_cpu_per_s']:>8.0f}) {r['clarabel_per_s']:>7.0f} "
              f"({r['clarabel_cpu_per_s']:>7.0f}) "
              f"{r[f'batched_{big}_per_s'] / r['clarabel_per_s']:>8.1f} "
              f"{r[f'batched_{big}_iters']:>5.1f} {r['status_agree']:>7.3f} "
              f"{r['obj_rel_max']:>8.1e} {r['active_agree']:>7.3f} {r['rows_active_mean']:>8.1f}")
    for r in rows:
        extra = {k: v for k, v in r.items() if k.startswith(("qpth", "proxqp"))}
        if extra:
            print(f"peers on '{r['kind']}' (B={n_ref}):", json.dumps(extra))
    if opt.json:
        with open(opt.json, "w") as f:
            json.dump({"device": opt.device, "threads": opt.threads, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()

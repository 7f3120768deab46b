"""Benchmark obstacle avoidance (torchpromp.avoid).

1. Paper mode (Eq. 16): N problems (the Fig. 4 ProMP, random obstacles near its
   mean, metric 8:1, Mahalanobis bound 2) in one vectorised call, against a
   generic solver on the same reduced problems one by one in this process:
   scipy SLSQP on ``min ||z - z0||^2`` s.t. the clearance equality and the
   Mahalanobis inequality, started at the mean (a local method: the table also
   says how often it ends at a worse stationary point or disagrees on
   feasibility). The peer runs on a subset; throughput is per problem.
2. Trajectory mode (SCP) with its default solver (on CPU: DAQP, one subproblem at
   a time with its real rows) against solver="clarabel" (the same SCP, Clarabel
   on one subproblem at a time, the reference), in the same process: 256 Fig. 4
   problems (two obstacles each, b = 3, 100 time steps), and a 7-DoF x 20 WAM
   joint-space ProMP with whole-arm link points (avoid_task). Problems/s by wall
   clock and by process CPU time (the machine may be shared), verdicts and
   objectives compared; ``--batched`` times solver="batched" too.
   WAM: 40 time steps, clearance 5 cm around bottles 7 cm from a random link
   point of the mean.

Usage: python scripts/bench_avoid.py [--quick | --smoke] [--batched] [--json PATH] [--threads N]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize

import torchpromp as tp
from torchpromp.avoid import AvoidStatus, avoid
from torchpromp.jobs import fig4

F64 = torch.float64


def paper_problems(n: int, seed: int):
    """Fig. 4's conditioned ProMP and ``n`` obstacles ``(n, 1, 2)`` near its mean."""
    _, p, _ = fig4.build((0.005, 0.2), 0)
    gen = torch.Generator().manual_seed(seed)
    t = torch.rand(n, generator=gen, dtype=F64) * 0.8 + 0.1
    centre = p.mean_trajectory(t)  # (n, 2): the mean at one random time each
    obs = centre + 0.12 * torch.randn(n, 2, generator=gen, dtype=F64)
    return p, obs.unsqueeze(1)


def slsqp_reduced(p: tp.ProMP, res, obs: torch.Tensor, metric, b: float, idx) -> dict:
    """The same reduced problems (same t*) solved one at a time by SLSQP."""
    m = np.asarray(metric, dtype=float)
    m = m / np.linalg.norm(m)
    objs, feas, times = [], [], []
    for i in idx:
        t_star = res.closest_time[i, 0].reshape(1)
        z0, s = p.marginals(t_star, noise=False)
        z0, s = z0[0].numpy(), s[0].numpy()
        yo = obs[i, 0].numpy()
        s_inv = np.linalg.inv(s)  # the peer's way
        t0 = time.perf_counter()
        out = minimize(lambda z, z0=z0: np.sum((z - z0) ** 2), z0 + 1e-6, method="SLSQP",
                       jac=lambda z, z0=z0: 2 * (z - z0),
                       constraints=[
                           {"type": "eq", "fun": lambda z, yo=yo: (yo - z) @ (m * (yo - z))
                            - 0.15**2},
                           {"type": "ineq", "fun": lambda z, z0=z0, si=s_inv: b**2
                            - (z - z0) @ si @ (z - z0)}],
                       options={"ftol": 1e-12, "maxiter": 200})
        times.append(time.perf_counter() - t0)
        z = out.x
        ok = (out.success and abs((yo - z) @ (m * (yo - z)) - 0.15**2) < 1e-8
              and (z - z0) @ s_inv @ (z - z0) <= b**2 * (1 + 1e-6))
        nphi = float(p.basis(t_star / p.duration).square().sum())
        objs.append(float(np.sum((z - z0) ** 2)) / nphi if ok else math.nan)
        feas.append(ok)
    return {"objective": np.array(objs), "feasible": np.array(feas), "seconds": sum(times)}


def bench_paper(n: int, n_peer: int, reps: int) -> dict:
    p, obs = paper_problems(n, seed=1)
    v, b = (8.0, 1.0), 2.0
    avoid(p, obs[:16], 0.15, metric=v, mahalanobis=b, skip_clear=False)  # warm-up
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        res = avoid(p, obs, 0.15, metric=v, mahalanobis=b, skip_clear=False)
        times.append(time.perf_counter() - t0)
    ours = min(times)
    c0 = time.process_time()
    avoid(p, obs, 0.15, metric=v, mahalanobis=b, skip_clear=False)
    ours_cpu = time.process_time() - c0
    idx = list(range(n_peer))
    peer = slsqp_reduced(p, res, obs, v, b, idx)
    ours_obj = res.objective[:n_peer].numpy()
    ours_feas = res.feasible[:n_peer].numpy()
    both = ours_feas & peer["feasible"]
    worse = np.sum(peer["objective"][both] > ours_obj[both] + 1e-9 * (1 + ours_obj[both]))
    better = np.sum(peer["objective"][both] < ours_obj[both] - 1e-9 * (1 + ours_obj[both]))
    status = {s.name: int((res.status == int(s)).sum()) for s in AvoidStatus}
    return {
        "problems": n, "peer_problems": n_peer,
        "torchpromp_seconds": ours, "torchpromp_per_s": n / ours,
        "torchpromp_cpu_seconds": ours_cpu,
        "slsqp_seconds": peer["seconds"], "slsqp_per_s": n_peer / peer["seconds"],
        "ratio": (n / ours) / (n_peer / peer["seconds"]),
        "status_counts": status,
        "slsqp_worse_local_optimum": int(worse), "slsqp_better": int(better),
        "feasibility_disagreements": int(np.sum(ours_feas != peer["feasible"])),
        "slsqp_misses_feasible": int(np.sum(ours_feas & ~peer["feasible"])),
        "slsqp_feasible_we_call_infeasible": int(np.sum(~ours_feas & peer["feasible"])),
    }


def seven_dof() -> tp.ProMP:
    basis = tp.GaussianBasis(20)
    y0 = torch.tensor([0.0, -0.5, 0.2, 1.2, 0.0, 0.4, 0.0], dtype=F64)
    y_t = torch.tensor([0.8, 0.3, -0.2, 1.8, 0.5, -0.3, 0.6], dtype=F64)
    return tp.from_endpoints(y0, y_t, basis, prior_var=0.05, fixed_t=[0.0, 1.0])


@contextlib.contextmanager
def _solver_clock():
    """CPU seconds spent inside the per-subproblem solvers while in the block (DAQP's
    ``solve_unit_rows``, the ball search included; the batched subproblems'
    ``solve_arrays``; Clarabel's ``ClarabelQP.solve``; a solver inside another counts
    once): ``clock["solver"]``. The rest of a call is the SCP's own work."""
    from torchpromp.avoid import active_set, clarabel_qp, daqp_qp

    clock = {"solver": 0.0, "depth": 0}

    def timed(fn):
        def inner(*a, **kw):
            clock["depth"] += 1
            c0 = time.process_time()
            try:
                return fn(*a, **kw)
            finally:
                clock["depth"] -= 1
                if not clock["depth"]:
                    clock["solver"] += time.process_time() - c0
        return inner

    saved = daqp_qp.solve_unit_rows, clarabel_qp.ClarabelQP.solve, active_set.solve_arrays
    daqp_qp.solve_unit_rows = timed(saved[0])
    clarabel_qp.ClarabelQP.solve = timed(saved[1])
    active_set.solve_arrays = timed(saved[2])
    try:
        yield clock
    finally:
        daqp_qp.solve_unit_rows, clarabel_qp.ClarabelQP.solve, \
            active_set.solve_arrays = saved


def _timed(run, solver, k):
    """``(result, wall s, CPU s, CPU s inside the subproblem solver)``."""
    with _solver_clock() as clock:
        t0, c0 = time.perf_counter(), time.process_time()
        res = run(solver, k)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return res, wall, cpu, clock["solver"]


def _compare(name: str, run, n: int, n_ref: int, batched: bool = False) -> dict:
    """``run(solver, k)`` solves the first ``k`` problems; the default solver
    (``solver=None``: DAQP on CPU) on all ``n``, the Clarabel reference on the first
    ``n_ref``; verdicts and objectives compared there. ``batched``: the batched IPM
    too."""
    run(None, min(n, 4))  # warm-up (imports, caches)
    run("clarabel", min(n_ref, 2))
    ours, wall_o, cpu_o, sol_o = _timed(run, None, n)
    ref, wall_r, cpu_r, sol_r = _timed(run, "clarabel", n_ref)
    so, sr = ours.status.reshape(-1)[:n_ref], ref.status.reshape(-1)
    fo, fr = ours.feasible.reshape(-1)[:n_ref], ref.feasible.reshape(-1)
    both = fo & fr
    oo, orf = ours.objective.reshape(-1)[:n_ref][both], ref.objective.reshape(-1)[both]
    rel = ((oo - orf).abs() / orf.abs().clamp_min(1e-12))
    counts = {s.name: int((ours.status == int(s)).sum()) for s in AvoidStatus
              if int((ours.status == int(s)).sum())}
    row = {"case": name, "problems": n, "ref_problems": n_ref,
           "default_per_s": n / wall_o, "default_cpu_per_s": n / max(cpu_o, 1e-9),
           "clarabel_per_s": n_ref / wall_r, "clarabel_cpu_per_s": n_ref / max(cpu_r, 1e-9),
           "speedup_wall": (n / wall_o) / (n_ref / wall_r),
           "speedup_cpu": (n / max(cpu_o, 1e-9)) / (n_ref / max(cpu_r, 1e-9)),
           # CPU ms per problem inside the subproblem solver, and the speed-up the
           # default path would have if its SCP cost nothing (Clarabel's whole path per
           # problem over the default's solver time alone)
           "default_solver_ms": 1e3 * sol_o / n, "default_scp_ms": 1e3 * (cpu_o - sol_o) / n,
           "clarabel_solver_ms": 1e3 * sol_r / n_ref,
           "clarabel_scp_ms": 1e3 * (cpu_r - sol_r) / n_ref,
           "solver_only_ceiling": (cpu_r / n_ref) / max(sol_o / n, 1e-12),
           "status_identical": float((so == sr).float().mean()),
           "feasible_identical": float((fo == fr).float().mean()),
           "objective_rel_max": float(rel.max()) if rel.numel() else math.nan,
           "objective_within_1e-3": float((rel <= 1e-3).float().mean()) if rel.numel()
           else math.nan,
           "status_counts": counts,
           "iterations_mean": float(ours.iterations.float().mean())}
    if batched:
        bat, wall_b, cpu_b, _ = _timed(run, "batched", n)
        row.update(batched_per_s=n / wall_b, batched_cpu_per_s=n / max(cpu_b, 1e-9),
                   batched_status_identical=float((bat.status.reshape(-1)[:n_ref] == sr)
                                                  .float().mean()))
    return row


def fig4_problems(n: int, seed: int):
    """The Fig. 4 ProMP and ``n`` problems of two obstacles each near its mean."""
    _, p, _ = fig4.build((0.005, 0.2), 0)
    gen = torch.Generator().manual_seed(seed)
    ts = torch.rand(n, 2, generator=gen, dtype=F64) * 0.6 + 0.2
    ym = p.mean_trajectory(ts.reshape(-1)).reshape(n, 2, 2)
    obs = ym + 0.03 * torch.randn(n, 2, 2, generator=gen, dtype=F64)
    return p, obs


def bench_fig4(n: int, n_ref: int, batched: bool = False) -> dict:
    p, obs = fig4_problems(n, seed=3)
    t = torch.linspace(0, 1, 100, dtype=F64)
    radii = torch.tensor([0.06, 0.04], dtype=F64)

    def run(solver, k):
        return avoid(p, obs[:k], radii, mode="trajectory", t=t, mahalanobis=3.0, solver=solver)
    return _compare("Fig. 4 ProMP, 2 obstacles, b=3", run, n, n_ref, batched)


def bench_wam(n: int, n_ref: int, batched: bool = False) -> dict:
    """7-DoF x 20 joint-space ProMP, whole-arm link points, Cartesian obstacles."""
    from torchpromp.robots import wam7, wam7_link_points
    from torchpromp.robots.taskspace import avoid_task

    kin = wam7()
    p = seven_dof()
    pts = wam7_link_points()
    gen = torch.Generator().manual_seed(5)
    ts = torch.rand(n, 2, generator=gen, dtype=F64) * 0.5 + 0.25
    x = kin.points(p.mean_trajectory(ts.reshape(-1)), pts)  # (2n, P, 3)
    pick = torch.randint(x.shape[1], (2 * n,), generator=gen)
    # bottles 7 cm from a random link point of the mean, in a random direction
    dirs = torch.randn(2 * n, 3, generator=gen, dtype=F64)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    obs = (x[torch.arange(2 * n), pick] + 0.07 * dirs).reshape(n, 2, 3)
    t = torch.linspace(0, 1, 40, dtype=F64)

    def run(solver, k):
        return avoid_task(p, kin, obs[:k], 0.05, points=pts, t=t, mahalanobis=3.0,
                          solver=solver)
    row = _compare(f"WAM 7x20, {len(pts)} link points, 2 obst.", run, n, n_ref, batched)
    row["link_points"] = len(pts)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small smoke run")
    ap.add_argument("--json", type=str, default=None, help="write results as JSON")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (default 1: these are small problems)")
    ap.add_argument("--trajectory-only", action="store_true", help="skip paper mode")
    ap.add_argument("--smoke", action="store_true",
                    help="a few seconds: a handful of problems, trajectory mode only")
    ap.add_argument("--batched", action="store_true",
                    help="also time solver='batched' (the batched IPM) on every problem")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    # run from another checkout, this script still imports the installed torchpromp
    print(f"measuring torchpromp from {Path(tp.__file__).parents[1]}")
    n, n_peer, reps = (1000, 100, 2) if args.quick else (10_000, 1000, 3)

    paper = None
    if not (args.trajectory_only or args.smoke):
        paper = bench_paper(n, n_peer, reps)
        print(f"\nPaper mode (Eq. 16, Fig. 4 ProMP, v=(8,1), b=2), threads={args.threads}")
        print(f"{'solver':<36}{'problems':>10}{'seconds':>10}{'problems/s':>14}")
        print(f"{'torchpromp (one batched call)':<36}{n:>10}{paper['torchpromp_seconds']:>10.3f}"
              f"{paper['torchpromp_per_s']:>14.0f}")
        print(f"{'scipy SLSQP, one by one':<36}{n_peer:>10}{paper['slsqp_seconds']:>10.3f}"
              f"{paper['slsqp_per_s']:>14.0f}")
        print(f"throughput ratio: {paper['ratio']:.0f}x  (torchpromp CPU time for the batch: "
              f"{paper['torchpromp_cpu_seconds']:.3f} s)")
        print(f"status counts: {paper['status_counts']}")
        print(f"SLSQP vs global optimum on the {n_peer} shared problems: worse local optimum "
              f"{paper['slsqp_worse_local_optimum']}, better {paper['slsqp_better']}, "
              f"misses a feasible problem {paper['slsqp_misses_feasible']}, feasible where we say "
              f"infeasible {paper['slsqp_feasible_we_call_infeasible']}")

    # Clarabel takes tens of CPU seconds on some WAM problems: few of them as reference
    sizes = ((256, 256), (16, 4)) if not args.quick else ((64, 16), (4, 2))
    rows = [bench_fig4(*((8, 4) if args.smoke else sizes[0]), args.batched)]
    if not args.smoke:
        rows.append(bench_wam(*sizes[1], args.batched))
    print(f"\nTrajectory mode (SCP), threads={args.threads}: the default solver (on CPU: DAQP) "
          "vs solver='clarabel' (problems/s, wall; CPU-time rate in brackets)")
    print(f"{'case':<40}{'default':>16}{'clarabel':>16}{'x wall':>7}{'x cpu':>7}"
          f"{'status=':>8}{'feas=':>7}{'obj<=1e-3':>10}")
    for r in rows:
        print(f"{r['case']:<40}{r['default_per_s']:>7.1f} ({r['default_cpu_per_s']:>6.1f})"
              f"{r['clarabel_per_s']:>7.1f} ({r['clarabel_cpu_per_s']:>6.1f})"
              f"{r['speedup_wall']:>7.1f}{r['speedup_cpu']:>7.1f}{r['status_identical']:>8.3f}"
              f"{r['feasible_identical']:>7.3f}{r['objective_within_1e-3']:>10.3f}")
        if "batched_per_s" in r:
            print(f"    solver='batched': {r['batched_per_s']:.1f} ({r['batched_cpu_per_s']:.1f}) "
                  f"problems/s, statuses identical to 'clarabel' on "
                  f"{r['batched_status_identical']:.3f}")
        print(f"    default statuses {r['status_counts']}, mean SCP iterations "
              f"{r['iterations_mean']:.1f}, max objective rel. diff "
              f"{r['objective_rel_max']:.1e} ({r['problems']} default, {r['ref_problems']} ref)")
        print(f"    CPU ms per problem, solver + SCP: default {r['default_solver_ms']:.2f} + "
              f"{r['default_scp_ms']:.2f}, clarabel {r['clarabel_solver_ms']:.1f} + "
              f"{r['clarabel_scp_ms']:.1f}; ceiling with a free SCP: "
              f"{r['solver_only_ceiling']:.0f}x")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"paper": paper, "trajectory": rows, "threads": args.threads,
                       "quick": args.quick}, fh, indent=2)


if __name__ == "__main__":
    main()

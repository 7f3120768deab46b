"""Benchmark obstacle avoidance (torchpromp.avoid).

1. Paper mode (Eq. 16): N problems (the Fig. 4 ProMP, random obstacles near its
   mean, metric 8:1, Mahalanobis bound 2) in one vectorised call, against a
   generic solver on the same reduced problems one by one in this process:
   scipy SLSQP on ``min ||z - z0||^2`` s.t. the clearance equality and the
   Mahalanobis inequality, started at the mean (a local method: the table also
   says how often it ends at a worse stationary point or disagrees on
   feasibility). The peer runs on a subset; throughput is per problem.
2. Trajectory mode (SCP + cvxpy/Clarabel): the Fig. 4 ProMP with two obstacles
   and a 7-DoF, 20-basis ProMP, 100 time steps each: median latency per solve
   with the cached DPP problem, and with a fresh cvxpy problem per call (what
   the cache saves).

Usage: python scripts/bench_avoid.py [--quick] [--json PATH] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np
import torch
from scipy.optimize import minimize

import torchpromp as tp
from torchpromp.avoid import AvoidStatus, avoid
from torchpromp.avoid import scp as avoidance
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
    return tp.ProMP.from_endpoints(y0, y_t, basis, prior_var=0.05, fixed_t=[0.0, 1.0])


def bench_trajectory(name: str, p: tp.ProMP, obs: torch.Tensor, radii, runs: int,
                     b: float | None) -> dict:
    t = torch.linspace(0, 1, 100, dtype=F64)
    avoidance._subproblem.cache_clear()
    t0 = time.perf_counter()
    first = avoid(p, obs, radii, mode="trajectory", t=t, mahalanobis=b)
    first_s = time.perf_counter() - t0
    cached, cpu, fresh, iters = [], [], [], []
    gen = torch.Generator().manual_seed(0)
    jitters = [0.01 * torch.randn(obs.shape, generator=gen, dtype=F64) for _ in range(runs)]
    for jitter in jitters:
        t0, c0 = time.perf_counter(), time.process_time()
        r = avoid(p, obs + jitter, radii, mode="trajectory", t=t, mahalanobis=b)
        cached.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        iters.append(int(r.iterations))
    cached_fn = avoidance._subproblem
    try:  # the same solves with a fresh cvxpy problem (compiled) per call
        avoidance._subproblem = cached_fn.__wrapped__
        for jitter in jitters[:max(2, runs // 5)]:
            t0 = time.perf_counter()
            avoid(p, obs + jitter, radii, mode="trajectory", t=t, mahalanobis=b)
            fresh.append(time.perf_counter() - t0)
    finally:
        avoidance._subproblem = cached_fn
    fresh_ref = statistics.median(cached[:len(fresh)])
    return {"case": name, "n_weights": p.n_weights, "time_steps": 100,
            "obstacles": int(obs.shape[-2]), "status": first.status_names()[0],
            "first_call_s": first_s, "median_s": statistics.median(cached),
            "median_cpu_s": statistics.median(cpu),
            "median_iterations": statistics.median(iters),
            "median_fresh_problem_s": statistics.median(fresh),
            "median_cached_same_problems_s": fresh_ref}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small smoke run")
    ap.add_argument("--json", type=str, default=None, help="write results as JSON")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (default 1: these are small problems)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    n, n_peer, reps, runs = (1000, 100, 2, 5) if args.quick else (10_000, 1000, 3, 30)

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

    _, p2, _ = fig4.build((0.005, 0.2), 0)
    tt = torch.tensor([0.35, 0.7], dtype=F64)
    ym = p2.mean_trajectory(tt)
    obs2 = ym + torch.tensor([[0.03, -0.02], [-0.02, 0.03]], dtype=F64)
    p7 = seven_dof()
    ym7 = p7.mean_trajectory(tt)
    obs7 = ym7 + 0.02
    rows = [bench_trajectory("Fig. 4 ProMP, 2 obstacles", p2, obs2,
                             torch.tensor([0.06, 0.04], dtype=F64), runs, None),
            bench_trajectory("Fig. 4 ProMP, 2 obstacles, b=3", p2, obs2,
                             torch.tensor([0.06, 0.04], dtype=F64), runs, 3.0),
            bench_trajectory("7-DoF x 20 basis, 2 obstacles", p7, obs7,
                             torch.tensor([0.1, 0.1], dtype=F64), runs, None)]
    print("\nTrajectory mode (SCP, cvxpy + Clarabel, 100 time steps)")
    print(f"{'case':<32}{'n':>5}{'status':>12}{'iters':>6}{'first':>9}{'median':>9}"
          f"{'cpu':>9}{'fresh':>9}")
    for r in rows:
        print(f"{r['case']:<32}{r['n_weights']:>5}{r['status']:>12}"
              f"{r['median_iterations']:>6.0f}{r['first_call_s'] * 1e3:>7.0f}ms"
              f"{r['median_s'] * 1e3:>7.1f}ms{r['median_cpu_s'] * 1e3:>7.1f}ms"
              f"{r['median_fresh_problem_s'] * 1e3:>7.0f}ms")
    print("first: first call (compiles the DPP problem); median: wall time of later calls "
          "(cached problem); cpu: their process CPU time (the machine may be shared); "
          "fresh: a new cvxpy problem per call")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"paper": paper, "trajectory": rows, "threads": args.threads,
                       "quick": args.quick}, fh, indent=2)


if __name__ == "__main__":
    main()

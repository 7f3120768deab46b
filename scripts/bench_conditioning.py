"""Benchmark: batched via-point conditioning, torchpromp against movement_primitives.

Setting (from the foundation issue): a 7-DoF ProMP with 20 basis functions per
DoF, float64, CPU, 10,000 single via-point queries.

- W1: per query, the posterior mean trajectory and the per-step marginal
  variances over 100 time steps.
- W2: per query, the full posterior weight mean and covariance (materialised:
  10,000 x 140 x 140 doubles, 1.6 GB).

torchpromp answers all queries with one batched ``condition`` call (then
``mean_trajectory``/``variance_trajectory``, or ``.mean``/``.cov``);
``movement_primitives`` (``ProMP.condition_position`` + ``mean_trajectory`` /
``var_trajectory``) is called in a loop, as its API requires, on the same queries
in the same process. Both use the same basis (centres ``linspace(0, 1, 20)``,
width ``-1 / (8 Nf^2 ln 0.7)``, which is movement_primitives' fixed choice), so
the results are compared numerically as well. ``mp_pytorch`` has no via-point
conditioning and is reported as not applicable.

The peer's throughput is measured on a subset of the queries (``--peer-queries``)
because its loop is slow; the timings are per query, so the subset size does not
bias them. The workloads are repeated (``--repeats``) in turn, torchpromp and
the peer alternating, and the best run and the median of the paired ratios are
reported: the CPU may be shared with other jobs.

    python scripts/bench_conditioning.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time


def _parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--queries", type=int, default=10_000, help="via-point queries")
    ap.add_argument("--steps", type=int, default=100, help="time steps of W1's trajectories")
    ap.add_argument("--peer-queries", type=int, default=1000,
                    help="queries the looped peer is timed on (W2 uses max(this, 5x))")
    ap.add_argument("--repeats", type=int, default=3, help="repetitions of every workload")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    ap.add_argument("--thp", action="store_true",
                    help="set THP_MEM_ALLOC_ENABLE=1 (transparent huge pages for large "
                         "torch allocations; W2's 1.6 GB output is page-fault bound without)")
    ap.add_argument("--quick", action="store_true", help="small smoke run")
    ap.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    ap.add_argument("--json", type=str, default=None, help="write the results here")
    args = ap.parse_args()
    if args.quick:
        args.queries, args.peer_queries, args.repeats = 500, 50, 2
    if args.smoke:
        args.queries, args.peer_queries, args.repeats, args.steps = 20, 5, 1, 10
    return args


ARGS = _parse()
if ARGS.thp:  # must be set before torch allocates anything
    os.environ["THP_MEM_ALLOC_ENABLE"] = "1"

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torchpromp as tp  # noqa: E402
from torchpromp.conditioning import dense_cov  # noqa: E402

D, NF = 7, 20
F64 = torch.float64


def _timed(fn, repeats: int) -> tuple[list[float], object]:
    """Wall times of ``repeats`` calls and the last result."""
    times, out = [], None
    for _ in range(repeats):
        out = None  # release the previous result before the next run allocates
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return times, out


def build_problem(n_queries: int, n_steps: int, seed: int = 0):
    """The prior (a demonstration-free WAM-sized ProMP), queries and time grid."""
    h = -1.0 / (8.0 * NF**2 * math.log(0.7))  # movement_primitives' basis width
    basis = tp.GaussianBasis(NF, width=h, centers=torch.linspace(0.0, 1.0, NF, dtype=F64))
    y0 = torch.tensor([0.0, -1.2, 0.0, 1.8, 0.0, 0.6, 0.0], dtype=F64)
    y_goal = torch.tensor([0.9, 0.3, -0.4, 1.1, 0.5, -0.2, 0.8], dtype=F64)
    prior = tp.from_endpoints(y0, y_goal, basis, prior_var=0.05, fixed_t=[0.0, 1.0])
    gen = torch.Generator().manual_seed(seed)
    t_q = 0.05 + 0.9 * torch.rand(n_queries, 1, generator=gen, dtype=F64)  # (Q, 1)
    mean, cov = prior.marginals(t_q[:, 0], noise=False)  # (Q, d), (Q, d, d)
    eps = torch.randn(n_queries, D, 1, generator=gen, dtype=F64)
    y_q = (mean + (torch.linalg.cholesky(cov) @ eps).squeeze(-1)).unsqueeze(1)  # (Q, 1, d)
    t_grid = torch.linspace(0.0, 1.0, n_steps, dtype=F64)
    return prior, t_q, y_q, t_grid


# ----------------------------------------------------------------- torchpromp
def tp_w1(prior, t_q, y_q, t_grid):
    post = prior.condition(y_q, t=t_q)
    return post.mean_trajectory(t_grid), post.variance_trajectory(t_grid)


def tp_w2(prior, t_q, y_q):
    post = prior.condition(y_q, t=t_q)
    return post.mean, post.cov


def tp_w2_reused(prior, t_q, y_q, out):
    post = prior.condition(y_q, t=t_q)
    return post.mean, dense_cov(post.cov_base, post.cov_factor, post.batch_shape, out=out)


# ---------------------------------------------------------- movement_primitives
def peer_prior(prior):
    from movement_primitives.promp import ProMP as MPProMP

    p = MPProMP(n_dims=D, n_weights_per_dim=NF)
    # same DoF-major weight layout as torchpromp
    p.from_weight_distribution(prior.mean.numpy().copy(), prior.cov.numpy().copy())
    return p


def peer_w1(p, t_q, y_q, t_grid):
    # mean_trajectory normalises its time array in place (T /= max(T)); the grid
    # ends at 1.0, so that leaves it unchanged.
    out = []
    for t, y in zip(t_q, y_q, strict=True):
        c = p.condition_position(y, t=float(t), t_max=1.0)
        out.append((c.mean_trajectory(t_grid), c.var_trajectory(t_grid)))
    return out


def peer_w2(p, t_q, y_q):
    out = []
    for t, y in zip(t_q, y_q, strict=True):
        c = p.condition_position(y, t=float(t), t_max=1.0)
        out.append((c.weight_mean, c.weight_cov))
    return out


def agreement(prior, peer, t_q, y_q, t_grid, n: int = 5) -> dict[str, float]:
    """Max |torchpromp - movement_primitives| over the first ``n`` queries."""
    post = prior.condition(y_q[:n], t=t_q[:n])
    mt, vt = post.mean_trajectory(t_grid).numpy(), post.variance_trajectory(t_grid).numpy()
    wm, wc = post.mean.numpy(), post.cov.numpy()
    res = peer_w1(peer, t_q[:n, 0].numpy(), y_q[:n, 0].numpy(), t_grid.numpy())
    ws = peer_w2(peer, t_q[:n, 0].numpy(), y_q[:n, 0].numpy())
    return {
        "mean_trajectory": float(max(np.abs(a - mt[i]).max() for i, (a, _) in enumerate(res))),
        "var_trajectory": float(max(np.abs(b - vt[i]).max() for i, (_, b) in enumerate(res))),
        "weight_mean": float(max(np.abs(a - wm[i]).max() for i, (a, _) in enumerate(ws))),
        "weight_cov": float(max(np.abs(b - wc[i]).max() for i, (_, b) in enumerate(ws))),
        "var_trajectory_scale": float(np.abs(vt).max()),
        "weight_cov_scale": float(np.abs(wc).max()),
    }


def _row(name: str, n: int, times: list[float]) -> dict:
    best, med = min(times), statistics.median(times)
    return {"name": name, "queries": n, "times_s": times,
            "qps_best": n / best, "qps_median": n / med}


def main() -> int:
    if ARGS.threads:
        torch.set_num_threads(ARGS.threads)
    q, steps, rep = ARGS.queries, ARGS.steps, ARGS.repeats
    nq_peer = min(q, ARGS.peer_queries)
    nq_peer2 = min(q, 5 * ARGS.peer_queries)
    prior, t_q, y_q, t_grid = build_problem(q, steps)
    load0 = os.getloadavg()

    peer = peer_prior(prior)
    tq_np, yq_np, tg_np = t_q[:, 0].numpy(), y_q[:, 0].numpy(), t_grid.numpy()
    # W2 into one reused output buffer: what a loop that streams batches of
    # posteriors to disk would do; it skips the page faults of a fresh 1.6 GB.
    buf = torch.empty(q, prior.n_weights, prior.n_weights, dtype=F64)
    buf.fill_(0.0)
    cases = {
        ("W1", "torchpromp", q): lambda: tp_w1(prior, t_q, y_q, t_grid),
        ("W1", "movement_primitives", nq_peer):
            lambda: peer_w1(peer, tq_np[:nq_peer], yq_np[:nq_peer], tg_np),
        ("W2", "torchpromp", q): lambda: tp_w2(prior, t_q, y_q),
        ("W2", "torchpromp (reused out buffer)", q): lambda: tp_w2_reused(prior, t_q, y_q, buf),
        ("W2", "movement_primitives", nq_peer2):
            lambda: peer_w2(peer, tq_np[:nq_peer2], yq_np[:nq_peer2]),
    }
    tp_w1(prior, t_q[:100], y_q[:100], t_grid)  # warm-up (allocator, MKL)
    times: dict[tuple, list[float]] = {k: [] for k in cases}
    # Interleaved repeats: each ratio compares runs made under the same CPU load.
    for _ in range(rep):
        for k, fn in cases.items():
            times[k].append(_timed(fn, 1)[0][0])
    buf = None
    rows: dict[str, list[dict]] = {"W1": [], "W2": []}
    for (wl, name, n), ts in times.items():
        rows[wl].append(_row(name, n, ts))
    agree = agreement(prior, peer, t_q, y_q, t_grid)
    load1 = os.getloadavg()

    print(f"bench_conditioning: d={D}, Nf={NF}, float64, CPU, {q} queries, {steps} steps; "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"{os.cpu_count()} CPUs, load average {load0[0]:.1f} -> {load1[0]:.1f}")
    print(f"{'workload':8s} {'implementation':36s} {'queries':>8s} {'best q/s':>12s} "
          f"{'median q/s':>12s} {'x peer (best)':>14s} {'x peer (paired median)':>23s}")
    for wl, rs in rows.items():
        peer_row = rs[-1]
        for r in rs:
            r["ratio_best"] = r["qps_best"] / peer_row["qps_best"]
            # median over repeats of the ratio within each repeat
            r["ratio_median"] = statistics.median(
                (r["queries"] / t) / (peer_row["queries"] / tp_)
                for t, tp_ in zip(r["times_s"], peer_row["times_s"], strict=True))
            print(f"{wl:8s} {r['name']:36s} {r['queries']:8d} {r['qps_best']:12.0f} "
                  f"{r['qps_median']:12.0f} {r['ratio_best']:14.1f} {r['ratio_median']:23.1f}")
    print(f"{'':8s} {'mp_pytorch':36s} {'n/a: no via-point conditioning API':>40s}")
    print("agreement with movement_primitives (same basis, first 5 queries, max abs diff): "
          + ", ".join(f"{k} {v:.2e}" for k, v in agree.items()))

    if ARGS.json:
        out = {
            "config": {"n_dof": D, "n_basis": NF, "queries": q, "steps": steps,
                       "repeats": rep, "peer_queries_w1": nq_peer, "peer_queries_w2": nq_peer2,
                       "thp": ARGS.thp, "dtype": "float64", "device": "cpu"},
            "env": {"torch": torch.__version__, "numpy": np.__version__,
                    "python": sys.version.split()[0], "platform": platform.platform(),
                    "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                    "loadavg_start": load0, "loadavg_end": load1},
            "results": rows,
            "agreement": agree,
            "mp_pytorch": "not applicable: it has no via-point conditioning",
        }
        os.makedirs(os.path.dirname(os.path.abspath(ARGS.json)), exist_ok=True)
        with open(ARGS.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"wrote {ARGS.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

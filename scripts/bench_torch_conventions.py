"""Benchmark the torch conventions of the maths layer.

1. The kept Cholesky factor: repeated ``rsample`` / ``log_prob`` on one ProMP, with the
   factor kept (default) and with the cache cleared before every call (the old
   behaviour: one factorisation per call).
2. ``condition`` + ``mean_trajectory`` with validation off: eager, ``torch.func.vmap``
   over the queries and ``torch.compile(fullgraph=True)`` (inductor).

Prints a table; ``--json PATH`` writes the numbers.

    python scripts/bench_torch_conventions.py [--n-dof 7] [--n-basis 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

import torchpromp as tp
from torchpromp._linalg import set_validate_args


def _time(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` in milliseconds (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[len(times) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-dof", type=int, default=7)
    ap.add_argument("--n-basis", type=int, default=20)
    ap.add_argument("--queries", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile")
    ap.add_argument("--json", default=None)
    ap.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    args = ap.parse_args()
    if args.smoke:
        args.queries, args.repeats, args.no_compile = 8, 2, True
    torch.set_num_threads(1)
    d, nf = args.n_dof, args.n_basis
    basis = tp.GaussianBasis(nf)
    prior = tp.from_endpoints(torch.zeros(d), torch.full((d,), 0.5), basis, prior_var=0.05,
                              fixed_t=[0.5], noise_cov=1e-4)
    t = torch.linspace(0, 1, 100)
    gen = torch.Generator().manual_seed(0)
    demos = prior.sample((16,), t=t, generator=gen)
    rows = []

    def uncached(fn):
        def run():
            prior._kept.clear()
            return fn()
        return run

    for name, fn in (("rsample (16 samples)", lambda: prior.rsample((16,), t=t, generator=gen)),
                     ("log_prob (16 demos)", lambda: prior.log_prob(demos, t=t))):
        rows.append((name, "factor kept", _time(fn, args.repeats)))
        rows.append((name, "refactorised", _time(uncached(fn), args.repeats)))

    tv = torch.tensor([[0.3, 0.7]], dtype=prior.dtype)
    ys = 0.5 * torch.rand(args.queries, 1, 2, d, generator=gen, dtype=prior.dtype)

    def eager_one(y):
        return prior.condition(y, t=tv).mean_trajectory(t)

    with set_validate_args(False):
        rows.append((f"condition+mean, {args.queries} queries", "eager batched",
                     _time(lambda: prior.condition(ys, t=tv.expand(args.queries, 1, 2))
                           .mean_trajectory(t), args.repeats)))
        rows.append((f"condition+mean, {args.queries} queries", "vmap",
                     _time(lambda: torch.func.vmap(eager_one)(ys), args.repeats)))
        if not args.no_compile:
            compiled = torch.compile(eager_one, fullgraph=True)
            t0 = time.perf_counter()
            compiled(ys[0])
            first = time.perf_counter() - t0
            rows.append(("condition+mean, 1 query", "eager", _time(lambda: eager_one(ys[0]),
                                                                   args.repeats)))
            rows.append(("condition+mean, 1 query", f"compiled (first call {first:.1f} s)",
                         _time(lambda: compiled(ys[0]), args.repeats)))

    print(f"n_dof={d}, n_basis={nf}, torch {torch.__version__}, 1 thread")
    print(f"{'operation':<36} {'variant':<32} {'ms':>9}")
    for op, variant, ms in rows:
        print(f"{op:<36} {variant:<32} {ms:>9.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump([dict(operation=o, variant=v, ms=m) for o, v, m in rows], f, indent=1)


if __name__ == "__main__":
    main()

"""Scale of the contextual fit: a 7-DoF, 20-basis WAM-sized ProMP with two exploration
points, fitted from many synthetic samples (Algorithm 3 in closed form).

The paper's Eq. 14 as printed needs an ``N_data x n^2`` right-hand side (for
n = 140 and N_data = 100,000: 15.7 GB in float64); the streaming fit never forms
it. Reports wall time per stage and the peak resident memory of this process
(torch's own import included, printed separately).

    python scripts/bench_contextual_fit.py [--n 100000] [--json PATH] [--quick]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import torch

import torchpromp as tp
from torchpromp.contextual import ContextualProMP, synthesize


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--degree", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=8192)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    args = ap.parse_args(argv)
    n = 300 if args.smoke else 5_000 if args.quick else args.n

    f64 = torch.float64
    basis = tp.GaussianBasis(20)
    prior = tp.from_endpoints(torch.zeros(7, dtype=f64), torch.full((7,), 0.5, dtype=f64),
                                    basis, 1.0, fixed_t=[0.0])
    rss_before = peak_rss_mb()
    t0 = time.perf_counter()
    data = synthesize(prior, [0.5, 1.0], n, 0.2, torch.Generator().manual_seed(0))
    t1 = time.perf_counter()
    ctx = ContextualProMP(prior, [0.5, 1.0], args.degree).fit_closed_form(data, args.chunk)
    t2 = time.perf_counter()
    rss_peak = peak_rss_mb()
    nw = prior.n_weights
    dense_gb = n * nw * nw * 8 / 1e9
    result = {
        "n_samples": n, "n_weights": nw, "n_explore": 2, "degree": args.degree,
        "threads": torch.get_num_threads(), "sample_s": t1 - t0, "fit_s": t2 - t1,
        "total_s": t2 - t0, "rss_before_mb": rss_before, "peak_rss_mb": rss_peak,
        "materialised_rhs_gb": dense_gb,
        "K_w_shape": list(ctx.K_w.shape), "Lambda_shape": list(ctx.Lambda.shape),
    }
    print(f"{'stage':<28} {'value':>12}")
    print("-" * 41)
    print(f"{'synthetic samples':<28} {n:>12,d}")
    print(f"{'sampling (s)':<28} {t1 - t0:>12.3f}")
    print(f"{'closed-form fit (s)':<28} {t2 - t1:>12.3f}")
    print(f"{'total (s)':<28} {t2 - t0:>12.3f}")
    print(f"{'RSS after imports (MB)':<28} {rss_before:>12.0f}")
    print(f"{'peak RSS (MB)':<28} {rss_peak:>12.0f}")
    print(f"{'materialised RHS (GB)':<28} {dense_gb:>12.1f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

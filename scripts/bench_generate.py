"""Throughput and memory of the main job, ``torchpromp generate``, split by stage.

Each run is a fresh process (so peak RSS is that run's own) generating ``n``
trajectories from a recipe (default: the WAM reach recipe) into a temporary
directory. Memory should stay flat as ``n`` grows: shards stream to disk and
nothing accumulates across them.

    python scripts/bench_generate.py                      # n = 1,000 and 10,000
    python scripts/bench_generate.py --n 50 200 --json runs/bench_generate.json
    python scripts/bench_generate.py --quick              # n = 20 and 60
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

DEFAULT_RECIPE = Path(__file__).resolve().parents[1] / "datasets" / "wam_reach.toml"

CHILD = """
import json, resource, sys
from torchpromp.jobs.generate import generate
summary = generate(sys.argv[1], sys.argv[2], n=int(sys.argv[3]), progress=False, plots=False)
summary["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(summary))
"""

STAGES = ("contextual_fit", "context", "conditioning", "avoidance", "kinematics", "recording",
          "lerobot", "merge")


def run_one(recipe: Path, n: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", CHILD, str(recipe), str(Path(tmp) / "run"),
                              str(n)], check=True, capture_output=True, text=True,
                             env={**os.environ, "HF_HUB_OFFLINE": "1"})
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("recipe", nargs="?", type=Path, default=DEFAULT_RECIPE)
    ap.add_argument("--n", type=int, nargs="+", default=[1_000, 10_000])
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    sizes = [20, 60] if args.quick else args.n

    rows = []
    for n in sizes:
        s = run_one(args.recipe, n)
        total = s["seconds"]["total"]
        rows.append({"n": n, "trajectories_per_s": n / total, "total_s": total,
                     "peak_rss_mb": s["peak_rss_mb"], "n_infeasible": s["n_infeasible"],
                     "seconds": s["seconds"]})

    head = f"{'n':>7} {'traj/s':>8} {'total s':>8} {'peak MB':>8} {'unsolved':>8} " + " ".join(
        f"{k[:9]:>9}" for k in STAGES)
    print(f"recipe: {args.recipe.name}   (seconds per stage; peak RSS of the run's process)")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['n']:>7d} {r['trajectories_per_s']:>8.2f} {r['total_s']:>8.1f} "
              f"{r['peak_rss_mb']:>8.0f} {r['n_infeasible']:>8d} "
              + " ".join(f"{r['seconds'].get(k, 0.0):>9.2f}" for k in STAGES))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"recipe": str(args.recipe), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

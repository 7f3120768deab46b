"""Throughput and memory of the main job, ``torchpromp generate``, by executor and stage.

Each configuration is a fresh process (so peak RSS is that run's own) generating
``n`` trajectories from a recipe (default: the WAM reach recipe) into a temporary
directory: in-process (``--workers 1``), in local worker processes (``--workers
2``, ...), and on a local Ray instance (``--ray local``). Memory should stay flat
as ``n`` grows: shards stream to disk and nothing accumulates across them, so
``--big`` runs one large ``n`` to compare its peak RSS with the small runs'.

Columns: trajectories/s over the whole run (fit, shards, merge, LeRobot export)
and over the shard phase alone; the speed-up over ``--workers 1`` at the same n;
CPU seconds (the driver's plus every worker's shards; Ray's own daemons are not
counted); peak RSS of the driver and of the largest worker; seconds per stage
(the shard stages are summed over the workers).

    python scripts/bench_generate.py                         # n = 1,000: 1 and 2 workers, Ray
    python scripts/bench_generate.py --n 200 --workers 1 2 --no-ray --json runs/bench.json
    python scripts/bench_generate.py --n 1000 --big 100000   # + one n = 100,000 run (hours)
    python scripts/bench_generate.py --quick                 # n = 40 in 2-trajectory shards
    python scripts/bench_generate.py --workers 1 --merge-ceiling 40   # + the driver's ceiling

``--merge-ceiling K`` measures what bounds a cluster: the driver merges every shard the
workers send (the MCAP recording, then the LeRobot dataset, in one process), so the whole
job cannot go faster than the driver merges, however many workers run the shards. It
generates two shards once, merges them K times over (K shards) in a fresh process, and
prints the driver's CPU milliseconds per trajectory in each merge and the ceiling in
trajectories/s.

``--baseline CHECKOUT`` also runs another torchpromp checkout (e.g. the commit before
the avoidance engine: ``git worktree add ../base 6e2ded6``) on its own default recipe
in a fresh process, one worker, at the first n, and prints the per-trajectory stage
times of both side by side with their ratios (the model build excluded); with
``--plot PNG`` it also draws them as stacked bars, one bar per checkout.

    python scripts/bench_generate.py --n 250 --workers 1 --no-ray --baseline ../base \
        --plot runs/stages.png
    python scripts/bench_generate.py --smoke                # a few trajectories, one worker
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

DEFAULT_RECIPE = Path(__file__).resolve().parents[1] / "datasets" / "wam_reach.toml"

CHILD = """
import json, sys
from torchpromp.jobs.generate import generate
from torchpromp.jobs.recipe import load_recipe
from torchpromp.jobs.shard import peak_rss_mb
recipe, out, n, workers, ray, shard_size = sys.argv[1:7]
r = load_recipe(recipe).with_overrides(n_trajectories=int(n))
if int(shard_size):
    r = r.with_overrides(shard_size=int(shard_size))
summary = generate(r, out, workers=int(workers), ray=ray or None, progress=False, plots=False)
summary["peak_rss_mb_driver"] = peak_rss_mb()
print(json.dumps(summary))
"""

BASELINE_CHILD = """
import json, resource, sys
try:
    from torchpromp.jobs.generate import generate
except ImportError:  # before the package was split into wings
    from torchpromp.generate import generate
summary = generate(sys.argv[1], sys.argv[2], n=int(sys.argv[3]), progress=False, plots=False)
summary["peak_rss_mb_driver"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(summary))
"""

MERGE_CHILD = """
import json, sys, time
from pathlib import Path
from torchpromp.jobs.export import OrderedMerge
from torchpromp.jobs.generate import generate
from torchpromp.jobs.model import build_model
from torchpromp.jobs.parallel import one_thread
from torchpromp.jobs.recipe import load_recipe
from torchpromp.jobs.shard import _recorder_options, peak_rss_mb
recipe, tmp, copies = load_recipe(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
recipe = recipe.with_overrides(n_trajectories=2 * recipe.shard_size)
generate(recipe, tmp / "run", progress=False, plots=False)
shards = sorted((tmp / "run" / "shards").iterdir())
model = build_model(recipe)
try:  # the shards at the places of a K-shard run (the merge copies their chunks)
    from torchpromp.io import Recorder
    dirs = []
    for i in range(copies):
        src, d = shards[i % len(shards)], tmp / "copies" / f"shard_{i:05d}"
        d.mkdir(parents=True)
        with Recorder(d / "trajectories.mcap", {}, first_index=i * recipe.shard_size,
                      **_recorder_options(model)) as rec:
            rec.append_recording(src / "trajectories.mcap")
        (d / "lerobot").symlink_to(src / "lerobot")
        for f in src.glob("*.json"):
            (d / f.name).write_bytes(f.read_bytes())
        dirs.append(d)
except TypeError:  # a version whose Recorder has no first_index: repeat the shards
    dirs = [shards[i % len(shards)] for i in range(copies)]
with one_thread():  # both merges in this thread, one after the other: CPU time each
    merge = OrderedMerge(model, dirs, tmp / "merged.mcap", tmp / "merged_lerobot", {},
                         _recorder_options(model))
    for i in range(copies):
        merge.shard_done(i)
    wall = time.perf_counter()
    merge.finish()
    wall = time.perf_counter() - wall
print(json.dumps({"shards": copies, "trajectories": merge.n_trajectories,
                  "episodes": merge.n_episodes, "wall_s": wall, **merge.seconds,
                  "peak_rss_mb": peak_rss_mb()}))
"""

STAGES = ("contextual_fit", "context", "conditioning", "avoidance", "lift", "checks", "recording",
          "export", "merge", "lerobot")


def run_one(recipe: Path, n: int, workers: int, ray: str | None, shard_size: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", CHILD, str(recipe), str(Path(tmp) / "run"),
                              str(n), str(workers), ray or "", str(shard_size)],
                             check=True, capture_output=True, text=True,
                             env={**os.environ, "HF_HUB_OFFLINE": "1"})
    s = json.loads(out.stdout.strip().splitlines()[-1])
    sec, ws = s["seconds"], s["workers"].values()
    return {"config": ("ray local" if ray else "workers") + f" {workers}", "n": n,
            "workers": workers, "executor": s["parallel"]["executor"],
            "trajectories_per_s": n / sec["total"], "total_s": sec["total"],
            "shard_trajectories_per_s": n / sec["shards_wall"], "shards_s": sec["shards_wall"],
            # in-process, the one "worker" is the driver itself: not counted twice
            "cpu_s": s["parallel"]["driver_cpu_s"] + sum(
                w["cpu_s"] for w in ws if s["parallel"]["executor"] != "in-process"),
            "peak_rss_mb_driver": s["peak_rss_mb_driver"],
            "peak_rss_mb_worker": max((w["peak_rss_mb"] for w in ws), default=0.0),
            "driver_stage_peak_rss_mb": s["peak_rss_mb"],
            "n_infeasible": s["n_infeasible"], "status": s["status"], "seconds": sec,
            "per_worker": s["workers"]}


def merge_ceiling(recipe: Path, copies: int) -> dict:
    """The driver's merges alone over ``copies`` shards: CPU ms per trajectory, ceiling."""
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", MERGE_CHILD, str(recipe), tmp, str(copies)],
                             check=True, capture_output=True, text=True,
                             env={**os.environ, "HF_HUB_OFFLINE": "1"})
    m = json.loads(out.stdout.strip().splitlines()[-1])
    n = m["trajectories"]
    m.update(mcap_ms_per_trajectory=1e3 * m["merge"] / n,
             lerobot_ms_per_trajectory=1e3 * m["lerobot"] / n,
             ceiling_trajectories_per_s=n / m["wall_s"])
    print(f"\ndriver merge alone, {copies} shards ({n} trajectories, {m['episodes']} episodes): "
          f"MCAP {m['mcap_ms_per_trajectory']:.2f} ms + LeRobot "
          f"{m['lerobot_ms_per_trajectory']:.2f} ms CPU per trajectory; ceiling "
          f"{m['ceiling_trajectories_per_s']:.0f} traj/s, whatever the workers; peak RSS "
          f"{m['peak_rss_mb']:.0f} MB")
    return m


def run_baseline(checkout: Path, n: int) -> dict:
    """The other checkout's job on its own default recipe: its summary."""
    recipe = checkout / "datasets" / "wam_reach.toml"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(checkout),
           "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", BASELINE_CHILD, str(recipe),
                              str(Path(tmp) / "run"), str(n)], check=True,
                             capture_output=True, text=True, env=env, cwd=checkout)
    return json.loads(out.stdout.strip().splitlines()[-1])


def per_trajectory(summary: dict) -> dict[str, float]:
    """Seconds per trajectory by stage, and of the whole run less the model build."""
    n, sec = summary["n_trajectories"], summary["seconds"]
    out = {k: v / n for k, v in sec.items()
           if k not in ("total", "shards_wall", "contextual_fit") and isinstance(v, float)}
    out["per_trajectory_total"] = (sec["total"] - sec.get("contextual_fit", 0.0)) / n
    return out


def compare(base: dict, new: dict) -> dict:
    b, w = per_trajectory(base), per_trajectory(new)
    keys = sorted(set(b) | set(w), key=lambda k: (k == "per_trajectory_total", k))
    print(f"\nper-trajectory seconds, baseline checkout vs this one (n = {new['n_trajectories']}, "
          "model build excluded)")
    print(f"{'stage':>22} {'baseline ms':>12} {'this ms':>10} {'speed-up':>9}")
    rows = {}
    for k in keys:
        x, y = b.get(k), w.get(k)
        ratio = x / y if x and y else None
        rows[k] = {"baseline_s": x, "this_s": y, "speedup": ratio}
        print(f"{k:>22} {1e3 * x if x is not None else float('nan'):>12.2f} "
              f"{1e3 * y if y is not None else float('nan'):>10.2f} "
              f"{f'{ratio:.1f}x' if ratio else '-':>9}")
    for name, s in (("baseline", base), ("this", new)):
        print(f"{name:>10}: {s['n_feasible']} of {s['n_trajectories']} solved, status "
              f"{s['status']}")
    return {"stages": rows, "baseline_status": base["status"], "this_status": new["status"],
            "baseline_solved": base["n_feasible"], "this_solved": new["n_feasible"]}


#: Stage groups of the stacked bars: a checkout's stage names (old and new) -> one bar
#: segment each; what the stages do not cover of the whole run is "other".
BAR_GROUPS = (
    ("contexts and conditioning", ("context", "conditioning")),
    ("avoidance", ("avoidance",)),
    ("lift to the joints and checks", ("lift", "checks", "kinematics")),
    ("recording", ("recording",)),
    ("LeRobot export and merges", ("export", "merge", "lerobot")),
)


def _revision(checkout: Path) -> str:
    """The checkout's short commit (its folder name where git cannot tell)."""
    out = subprocess.run(["git", "-C", str(checkout), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True)
    return out.stdout.strip() or checkout.name


def _stage_groups(per: dict[str, float]) -> list[tuple[str, float]]:
    """A run's per-trajectory milliseconds by stage group (:data:`BAR_GROUPS`, then the
    rest of the run as "other")."""
    groups = [(name, 1e3 * sum(per.get(k, 0.0) for k in keys)) for name, keys in BAR_GROUPS]
    rest = 1e3 * per["per_trajectory_total"] - sum(ms for _, ms in groups)
    return [(name, max(ms, 0.0)) for name, ms in (*groups, ("other", rest))]


def plot_stages(base: dict, new: dict, path: Path, labels: tuple[str, str]) -> None:
    """Stacked bars of the per-trajectory milliseconds by stage group: both runs on one
    scale (left), and this checkout's alone on its own scale (right), every stage
    labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(10, 4.8), width_ratios=(2, 1))
    colours = plt.get_cmap("tab10").colors
    runs = [_stage_groups(per_trajectory(s)) for s in (base, new)]
    totals = [sum(ms for _, ms in run) for run in runs]
    # (panel, run, where its bar stands, the smallest segment labelled)
    for panel, x, pos, label_min in ((ax, 0, 0, 0.03 * totals[0]),
                                     (ax, 1, 1, 0.03 * totals[0]),
                                     (zoom, 1, 0, 0.02 * totals[1])):
        bottom = 0.0
        for i, (name, ms) in enumerate(runs[x]):
            panel.bar(pos, ms, bottom=bottom, color=colours[i], width=0.55,
                      label=name if panel is ax and x == 0 else None)
            if ms > label_min:
                panel.text(pos, bottom + ms / 2, f"{ms:.1f}", ha="center", va="center",
                           fontsize=8)
            bottom += ms
        panel.text(pos, bottom, f"{bottom:.1f} ms", ha="center", va="bottom", fontsize=9)
    ax.set_xticks([0, 1], labels)
    ax.set_ylabel("ms per trajectory (one worker, model build excluded)")
    ax.set_title(f"torchpromp generate, default recipe, n = {new['n_trajectories']}")
    ax.legend(fontsize=8, loc="upper right")
    zoom.set_xticks([0], [labels[1]])
    zoom.set_xlim(-0.6, 0.6)
    zoom.set_ylim(0, 1.12 * totals[1])
    zoom.set_title("the same, its own scale", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"stacked bars: {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("recipe", nargs="?", type=Path, default=DEFAULT_RECIPE)
    ap.add_argument("--n", type=int, nargs="+", default=[1_000])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                    help="local worker counts to run at every n")
    ap.add_argument("--ray-workers", type=int, default=2, help="CPUs of the local Ray run")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray run")
    ap.add_argument("--big", type=int, default=None, help="one more run at this n")
    ap.add_argument("--big-workers", type=int, default=2)
    ap.add_argument("--shard-size", type=int, default=0, help="override the recipe's")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--merge-ceiling", type=int, default=None, metavar="K",
                    help="also merge two shards K times over: the driver's ceiling")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another torchpromp checkout to compare with (its own default recipe)")
    ap.add_argument("--plot", type=Path, default=None,
                    help="with --baseline: stacked bars of the stage times (PNG)")
    ap.add_argument("--smoke", action="store_true", help="4 trajectories, one worker, no Ray")
    args = ap.parse_args(argv)
    if args.smoke:
        args.n, args.workers, args.no_ray, args.quick = [4], [1], True, False
        args.shard_size = 2
    sizes, shard = ([40], 2) if args.quick else (args.n, args.shard_size)
    ray = not args.no_ray and importlib.util.find_spec("ray") is not None
    if not args.no_ray and not ray:
        print("ray is not installed: skipping the Ray run (pip install 'torchpromp[ray]')")

    configs = [(n, w, None) for n in sizes for w in args.workers]
    configs += [(n, args.ray_workers, "local") for n in sizes] if ray else []
    configs += [(args.big, args.big_workers, None)] if args.big else []
    rows = []
    for n, w, r in configs:
        rows.append(run_one(args.recipe, n, w, r, shard))
        print(f"  done: {rows[-1]['config']}, n = {n}: {rows[-1]['total_s']:.1f} s", flush=True)
    base = {r["n"]: r["trajectories_per_s"] for r in rows if r["executor"] == "in-process"}
    for r in rows:
        r["speedup"] = r["trajectories_per_s"] / base[r["n"]] if r["n"] in base else None

    head = (f"{'config':>11} {'n':>7} {'traj/s':>7} {'shard/s':>7} {'speedup':>7} {'total s':>8} "
            f"{'CPU s':>7} {'drv MB':>7} {'wrk MB':>7} {'unsolv':>6} "
            + " ".join(f"{k[:9]:>9}" for k in STAGES))
    print(f"recipe: {args.recipe.name}   (cpu {os.cpu_count()}; seconds per stage, "
          "shard stages summed over workers; peak RSS of the driver / largest worker)")
    print(head)
    print("-" * len(head))
    for r in rows:
        sp = f"{r['speedup']:.2f}x" if r["speedup"] else "-"
        print(f"{r['config']:>11} {r['n']:>7d} {r['trajectories_per_s']:>7.2f} "
              f"{r['shard_trajectories_per_s']:>7.2f} {sp:>7} {r['total_s']:>8.1f} "
              f"{r['cpu_s']:>7.1f} {r['peak_rss_mb_driver']:>7.0f} {r['peak_rss_mb_worker']:>7.0f} "
              f"{r['n_infeasible']:>6d} "
              + " ".join(f"{r['seconds'].get(k, 0.0):>9.2f}" for k in STAGES))
        if r["executor"] == "ray":
            for name, w in r["per_worker"].items():
                print(f"{'':>11} {name}: {w['trajectories']} traj, "
                      f"{w['trajectories_per_s']:.2f} traj/s, peak {w['peak_rss_mb']:.0f} MB")
    comparison = None
    if args.baseline is not None:
        mine = next(r for r in rows if r["executor"] == "in-process")
        summary = {"n_trajectories": mine["n"], "seconds": mine["seconds"],
                   "n_feasible": mine["n"] - mine["n_infeasible"], "status": mine["status"]}
        base_summary = run_baseline(args.baseline.resolve(), mine["n"])
        comparison = compare(base_summary, summary)
        if args.plot is not None:
            plot_stages(base_summary, summary, args.plot,
                        (f"baseline ({_revision(args.baseline)})", "this checkout"))
    ceiling = merge_ceiling(args.recipe, args.merge_ceiling) if args.merge_ceiling else None
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"recipe": str(args.recipe), "cpu_count": os.cpu_count(),
                                         "rows": rows, "baseline": comparison,
                                         "merge_ceiling": ceiling}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

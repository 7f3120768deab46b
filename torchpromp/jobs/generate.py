"""The main job: recipe-driven generation of contextual, obstacle-avoiding trajectories.

``torchpromp generate RECIPE --out DIR`` builds the demonstration-free ProMP of the
recipe (Algorithm 2), fits the contextual model on synthetic data (Algorithm 3,
Eqs. 11-15), then, shard by shard, samples contexts and obstacles, evaluates the
contextual ProMP for every context in one batched call, avoids the obstacles
(Section IV; in Cartesian space through the WAM's kinematics for a joint-space
WAM recipe) and writes

- ``DIR/trajectories.mcap``: every trajectory with its context, obstacles, status,
  flange path and uncertainty tube (see :mod:`torchpromp.io`);
- ``DIR/lerobot/``: a LeRobot dataset, one episode per feasible trajectory;
- ``DIR/summary.json``: counts, infeasible cases, timings, versions, seed;
- ``DIR/plots/*.png``.

Shards are independent: shard ``i`` draws everything from its own seed
(:meth:`Recipe.shard_seeds`), writes its recording ``DIR/shards/shard_iiii/
trajectories.mcap`` and marks itself done; the merge step concatenates the finished
shards' recordings in order and streams their solved trajectories into the LeRobot
dataset (memory bounded by one shard; lerobot's own dataset aggregation holds every
episode's data in memory). An interrupted run keeps its finished shards and is
continued with ``--resume``.

The shards run in ``--workers N`` local processes or on Ray (``--ray local`` or
``--ray ADDRESS``, see :mod:`torchpromp.jobs.parallel`); the model fit and every
shard use one torch thread, so the outputs are byte-identical whatever ran them
and whatever OMP_NUM_THREADS says.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections import Counter
from pathlib import Path

from tqdm import tqdm

from .export import export_lerobot_from_shards, merge_recordings
from .model import build_model
from .parallel import (
    RAY_INSTALL,
    ShardRun,
    ShardTask,
    check_executor,
    default_workers,
    make_executor,
    one_thread,
    ray_available,
    worker_stats,
)
from .plots import plot_run
from .recipe import Recipe, RecipeError, load_recipe
from .shard import ShardResult, _load_done, _recorder_options, peak_rss_mb

__all__ = ["generate"]

DEFAULT_RECIPE = Path(__file__).resolve().parents[2] / "datasets" / "wam_reach.toml"


# ------------------------------------------------------------------------ the job
def generate(recipe: Recipe | str | Path, out: str | Path, n: int | None = None,
             seed: int | None = None, overwrite: bool = False, resume: bool = False,
             progress: bool = True, plots: bool = True, workers: int = 1,
             ray: str | None = None) -> dict:
    """Run a recipe into ``out``; returns the summary (also written to summary.json).

    ``workers``: shards in that many local processes (1: in this process); ``ray``:
    ``"local"`` (a local Ray instance with ``workers`` CPUs) or a Ray cluster's
    address. The outputs are the same bytes either way. Everything runs with one
    torch thread (this process's setting is restored on return)."""
    check_executor(workers, ray)
    with one_thread():
        return _generate(recipe, out, n, seed, overwrite, resume, progress, plots, workers, ray)


def _generate(recipe, out, n, seed, overwrite, resume, progress, plots, workers, ray) -> dict:
    if not isinstance(recipe, Recipe):
        recipe = load_recipe(recipe)
    recipe = recipe.with_overrides(n_trajectories=n, seed=seed)
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not resume:
        if not overwrite:
            raise FileExistsError(f"{out} is not empty: pass --overwrite to replace it or "
                                  "--resume to continue an interrupted run")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start, cpu_start = time.perf_counter(), time.process_time()
    model = build_model(recipe)
    rss = {"contextual_fit": peak_rss_mb()}
    seeds, sizes = recipe.shard_seeds(), recipe.shard_sizes()
    shards_dir = out / "shards"
    results: list[ShardResult] = []
    runs: list[ShardRun] = []
    bar = tqdm(total=recipe.n_trajectories, desc="trajectories", unit="traj",
               disable=not progress)
    t_shards = time.perf_counter()
    try:
        tasks = []
        for i, (s, k) in enumerate(zip(seeds, sizes, strict=True)):
            shard_dir = shards_dir / f"shard_{i:04d}"
            done = _load_done(shard_dir)
            if done is not None:
                results.append(done)
                bar.update(done.n)
                continue
            if shard_dir.exists():  # an interrupted shard: redo it from its seed
                shutil.rmtree(shard_dir)
            tasks.append(ShardTask(i, k, s, shard_dir))
        _show_counts(bar, results)
        if not tasks:  # every shard done already (--resume): start no workers
            workers, ray = 1, None
        # seam: a per-worker LeRobot export goes in as shard_export (see jobs.parallel)
        executor = make_executor(model, workers if ray else min(workers, len(tasks)), ray,
                                 shard_export=None)
        with executor:
            for run in executor.imap(tasks, bar):
                results.append(run.result)
                runs.append(run)
                _show_counts(bar, results)
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: {len(results)} of {len(seeds)} shards are complete in "
              f"{shards_dir}; continue with: torchpromp generate RECIPE --out {out} --resume",
              file=sys.stderr)
        raise
    bar.close()
    shards_s = time.perf_counter() - t_shards
    rss["shards"] = peak_rss_mb()

    t_merge = time.perf_counter()
    shard_dirs = [shards_dir / f"shard_{i:04d}" for i in range(len(seeds))]
    meta = {"recipe": recipe.source, "seed": str(recipe.seed), "name": recipe.name,
            "shards": str(len(seeds))}
    for stale in (out / "trajectories.mcap", out / "lerobot"):
        if stale.is_dir():
            shutil.rmtree(stale)
        elif stale.exists():
            stale.unlink()
    n_mcap = merge_recordings([d / "trajectories.mcap" for d in shard_dirs],
                              out / "trajectories.mcap", meta, **_recorder_options(model))
    rss["merge"] = peak_rss_mb()
    t_lerobot = time.perf_counter()
    n_episodes = export_lerobot_from_shards([d / "trajectories.mcap" for d in shard_dirs],
                                            out / "lerobot", model)
    lerobot_s = time.perf_counter() - t_lerobot
    rss["lerobot"] = peak_rss_mb()
    merge_s = time.perf_counter() - t_merge - lerobot_s

    status = sum((r.status for r in results), Counter())
    stages = sum((Counter(r.seconds) for r in results), Counter())
    summary = {
        "recipe": recipe.name,
        "seed": recipe.seed,
        "n_trajectories": n_mcap,
        "n_feasible": sum(r.feasible for r in results),
        "n_infeasible": n_mcap - sum(r.feasible for r in results),
        "lerobot_episodes": n_episodes,
        "status": dict(sorted(status.items())),
        "shards": len(seeds),
        "contextual_psd_repaired": model.info["psd_repaired"],
        "seconds": {"contextual_fit": model.fit_seconds, **dict(stages), "merge": merge_s,
                    "lerobot": lerobot_s,
                    "shards_wall": shards_s,  # the stages above sum over the shards
                    "total": time.perf_counter() - t_start},
        # the driver's peak RSS at the end of each stage; the workers' own below
        "peak_rss_mb": rss,
        "parallel": {"executor": executor.name, "workers": executor.workers,
                     "driver_cpu_s": time.process_time() - cpu_start},
        "workers": worker_stats(runs),
        "versions": _versions(),
        "outputs": {"mcap": "trajectories.mcap", "lerobot": "lerobot", "plots": "plots"},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if plots:
        plot_run(out / "trajectories.mcap", recipe, out / "plots")
    return summary


def _show_counts(bar: tqdm, results: list[ShardResult]) -> None:
    solved = sum(r.feasible for r in results)
    bar.set_postfix(solved=solved, unsolved=sum(r.n for r in results) - solved)


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("torchpromp", "torch", "cvxpy", "mcap", "lerobot", "pytorch-kinematics"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


# --------------------------------------------------------------------------- CLI
def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="generate a trajectory dataset from a recipe",
                       description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("recipe", nargs="?", default=str(DEFAULT_RECIPE),
                   help="recipe TOML (default: the WAM reach recipe)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--n", type=int, default=None, help="number of trajectories")
    p.add_argument("--seed", type=int, default=None, help="seed (overrides the recipe)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=_positive_int, default=default_workers(),
                   help="worker processes (default: the number of cores, here %(default)s); "
                        "with --ray local, the local instance's CPUs")
    p.add_argument("--ray", metavar="local|ADDRESS", default=None,
                   help="run the shards on Ray: 'local' starts a local instance with "
                        "--workers CPUs, an ADDRESS (HEAD:6379) joins a running cluster; "
                        "needs pip install 'torchpromp[ray]'")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def run(args) -> int:
    if args.ray is not None and not ray_available():
        print(f"torchpromp generate: error: {RAY_INSTALL}", file=sys.stderr)
        return 2
    try:
        summary = generate(args.recipe, args.out, args.n, args.seed, args.overwrite,
                           args.resume, progress=not args.quiet, plots=not args.no_plots,
                           workers=args.workers, ray=args.ray)
    except (RecipeError, FileExistsError, FileNotFoundError) as exc:
        print(f"torchpromp generate: error: {exc}", file=sys.stderr)
        return 2
    s = summary
    print(f"{s['n_trajectories']} trajectories ({s['n_infeasible']} infeasible), "
          f"{s['lerobot_episodes']} LeRobot episodes, {s['seconds']['total']:.1f} s")
    print(f"  {args.out / 'trajectories.mcap'}\n  {args.out / 'lerobot'}\n"
          f"  {args.out / 'summary.json'}\n  {args.out / 'plots'}")
    if len(s["workers"]) > 1:
        print(f"  {s['parallel']['executor']}, {len(s['workers'])} workers:")
        for name, w in s["workers"].items():
            print(f"    {name}: {w['shards']} shards, {w['trajectories']} trajectories, "
                  f"{w['trajectories_per_s']:.2f} traj/s, peak {w['peak_rss_mb']:.0f} MB")
    return 0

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
from .plots import plot_run
from .recipe import Recipe, RecipeError, load_recipe
from .shard import ShardResult, _load_done, _recorder_options, run_shard

__all__ = ["generate"]

DEFAULT_RECIPE = Path(__file__).resolve().parents[2] / "datasets" / "wam_reach.toml"


# ------------------------------------------------------------------------ the job
def generate(recipe: Recipe | str | Path, out: str | Path, n: int | None = None,
             seed: int | None = None, overwrite: bool = False, resume: bool = False,
             progress: bool = True, plots: bool = True) -> dict:
    """Run a recipe into ``out``; returns the summary (also written to summary.json)."""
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
    t_start = time.perf_counter()
    model = build_model(recipe)
    seeds, sizes = recipe.shard_seeds(), recipe.shard_sizes()
    shards_dir = out / "shards"
    results: list[ShardResult] = []
    bar = tqdm(total=recipe.n_trajectories, desc="trajectories", unit="traj",
               disable=not progress)
    try:
        for i, (s, k) in enumerate(zip(seeds, sizes, strict=True)):
            shard_dir = shards_dir / f"shard_{i:04d}"
            done = _load_done(shard_dir)
            if done is not None:
                results.append(done)
                bar.update(done.n)
                continue
            if shard_dir.exists():  # an interrupted shard: redo it from its seed
                shutil.rmtree(shard_dir)
            results.append(run_shard(model, i, k, s, shard_dir, bar))
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: {len(results)} of {len(seeds)} shards are complete in "
              f"{shards_dir}; continue with: torchpromp generate RECIPE --out {out} --resume",
              file=sys.stderr)
        raise
    bar.close()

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
    t_lerobot = time.perf_counter()
    n_episodes = export_lerobot_from_shards([d / "trajectories.mcap" for d in shard_dirs],
                                            out / "lerobot", model)
    lerobot_s = time.perf_counter() - t_lerobot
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
                    "total": time.perf_counter() - t_start},
        "versions": _versions(),
        "outputs": {"mcap": "trajectories.mcap", "lerobot": "lerobot", "plots": "plots"},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if plots:
        plot_run(out / "trajectories.mcap", recipe, out / "plots")
    return summary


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


def run(args) -> int:
    try:
        summary = generate(args.recipe, args.out, args.n, args.seed, args.overwrite,
                           args.resume, progress=not args.quiet, plots=not args.no_plots)
    except (RecipeError, FileExistsError, FileNotFoundError) as exc:
        print(f"torchpromp generate: error: {exc}", file=sys.stderr)
        return 2
    s = summary
    print(f"{s['n_trajectories']} trajectories ({s['n_infeasible']} infeasible), "
          f"{s['lerobot_episodes']} LeRobot episodes, {s['seconds']['total']:.1f} s")
    print(f"  {args.out / 'trajectories.mcap'}\n  {args.out / 'lerobot'}\n"
          f"  {args.out / 'summary.json'}\n  {args.out / 'plots'}")
    return 0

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

The folder is claimed, locked and written as :mod:`torchpromp.jobs.outdir` describes
(a manifest of what the run writes, a lock naming its PID, atomic markers); the merged
recording and the LeRobot dataset are written under ``.partial`` names and renamed
when complete, and no LeRobot dataset is written when no trajectory was solved.

The shards run in ``--workers N`` local processes or on Ray (``--ray local`` or
``--ray ADDRESS``, see :mod:`torchpromp.jobs.parallel`); the model fit and every
shard use one torch thread, so the outputs are byte-identical whatever ran them
and whatever OMP_NUM_THREADS says.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import shutil
import signal
import sys
import threading
import time
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from ..io import RecordingError
from .export import OrderedMerge, export_shard_lerobot
from .model import Model, build_model
from .outdir import (
    API_NAMES,
    CLI_NAMES,
    MANIFEST,
    Names,
    OutDirError,
    RunFolder,
    atomic_write_json,
    check_out,
    completed_shards,
    remove_path,
    verify_checksums,
)
from .parallel import (
    RAY_INSTALL,
    ShardRun,
    ShardTask,
    check_executor,
    default_workers,
    make_executor,
    one_thread,
    prestart_workers,
    ray_available,
    worker_stats,
)
from .plots import plot_run
from .recipe import Recipe, RecipeError, load_recipe
from .shard import PROGRESS_DESC, ShardResult, _load_done, _recorder_options, peak_rss_mb

__all__ = ["SUMMARY_RUN_FIELDS", "JobInterrupted", "ShardRedone", "generate"]

#: The summary's fields that say how and where the run went (timings, memory, the
#: executor and its workers); every other field, and the order of the fields, is the
#: same whatever ran the shards (one process, N workers, Ray) and in whatever order
#: they finished.
SUMMARY_RUN_FIELDS = ("seconds", "peak_rss_mb", "parallel", "workers")

DEFAULT_RECIPE = Path(__file__).resolve().parents[2] / "datasets" / "wam_reach.toml"


# ------------------------------------------------------------------------ the job
class JobInterrupted(KeyboardInterrupt):
    """Ctrl-C (or, from the CLI, SIGTERM) during a run; the message says in which stage
    and how to continue. ``signal``: ``"SIGINT"`` or ``"SIGTERM"``."""

    def __init__(self, message: str, stage: str, out: Path, resumable: bool,
                 signal: str = "SIGINT") -> None:
        super().__init__(message)
        self.stage, self.out, self.resumable, self.signal = stage, out, resumable, signal


class ShardRedone(UserWarning):
    """A finished shard found damaged (a file changed, missing or added since it
    finished, see :func:`~torchpromp.jobs.outdir.verify_checksums`) is run again."""


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the main thread is (see :func:`_sigterm_as_interrupt`)."""


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """Inside the block, SIGTERM stops the job as Ctrl-C does (the workers are stopped,
    one line, the resume hint); a second SIGTERM ends the process at once."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise _Terminated

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if old is None else old)


@dataclass
class _Stage:
    name: str = "building the model"


def generate(recipe: Recipe | str | Path, out: str | Path, n: int | None = None,
             seed: int | None = None, overwrite: bool = False, resume: bool = False,
             progress: bool = True, plots: bool = True, workers: int = 1,
             ray: str | None = None) -> dict:
    """Run a recipe into the folder ``out``; returns the summary (also written to
    ``out/summary.json``).

    ``recipe`` is a :class:`Recipe`, a path or TOML text; ``n`` and ``seed`` override
    the recipe's ``output.n_trajectories`` and ``output.seed``. ``out`` must be new or
    empty, unless ``overwrite`` (replace the torchpromp run it holds: only that run's
    files are removed) or ``resume`` (continue the interrupted run it holds, which must
    have the same recipe content, seed, count and shard size). When no trajectory is
    solved, no LeRobot dataset is written (``summary["outputs"]["lerobot"]`` is None).

    ``workers``: shards in that many local processes (1: in this process); ``ray``:
    ``"local"`` (a local Ray instance with ``workers`` CPUs) or a Ray cluster's address.
    The outputs are the same bytes either way. Everything runs with one torch thread
    (this process's setting is restored on return); a script that calls this with
    ``workers > 1`` needs an ``if __name__ == "__main__":`` guard (workers re-import it).

    Raises :class:`RecipeError` for a recipe whose model cannot be built (nothing is
    written), :class:`~torchpromp.jobs.outdir.OutDirError` for a folder that cannot be
    used as asked (``FileExistsError``, ``BlockingIOError`` for a folder another run
    holds, ``ValueError`` for a resume mismatch), ``OSError`` from the file system (the
    stage is in its notes; the run can be resumed once fixed), and
    :class:`JobInterrupted` (a ``KeyboardInterrupt``) on Ctrl-C.
    """
    return _run_job(recipe, out, n, seed, overwrite, resume, progress, plots, API_NAMES,
                    workers, ray)


def _run_job(recipe, out, n, seed, overwrite: bool, resume: bool, progress: bool,
             plots: bool, names: Names, workers: int = 1, ray: str | None = None) -> dict:
    """:func:`generate`, with messages naming the arguments as ``names`` spells them."""
    check_executor(workers, ray)
    with one_thread():
        return _run_job_one_thread(recipe, out, n, seed, overwrite, resume, progress, plots,
                                   names, workers, ray)


def _run_job_one_thread(recipe, out, n, seed, overwrite, resume, progress, plots, names,
                        workers, ray) -> dict:
    t_start = time.perf_counter()
    if not isinstance(recipe, Recipe):
        recipe = load_recipe(recipe)
    try:
        recipe = recipe.with_overrides(n_trajectories=n, seed=seed)
    except RecipeError as exc:  # name the argument that was wrong, not the recipe key
        msg = str(exc)
        for value, key, name in ((n, "output.n_trajectories", names.n),
                                 (seed, "output.seed", names.seed)):
            if value is not None and msg.startswith(f"{key}:"):
                raise RecipeError(name + msg.removeprefix(key)) from None
        raise
    out = Path(out)
    # refusals that need no model come first, and nothing is written before the model
    # is built: a recipe it cannot be built from leaves no folder behind
    held = check_out(out, recipe, overwrite, resume, names)
    if resume and held is not None:  # the output keeps the recipe text it started with
        recipe = dataclasses.replace(recipe, source=held.get("recipe_source", recipe.source))
    stage = _Stage()
    ours = resume  # the folder's manifest describes this run
    if workers > 1 and ray is None:  # the workers' fork server starts while the model is built
        prestart_workers()
    try:
        model, seeds, sizes = _prepare(recipe)
        with RunFolder(out, recipe, overwrite, resume, names) as folder:
            ours = True
            summary = _generate(model, seeds, sizes, out, progress, plots, stage, t_start,
                                workers, ray)
            folder.finish()
        return summary
    except KeyboardInterrupt as exc:
        resumable = ours and (out / MANIFEST).is_file()
        term = isinstance(exc, _Terminated)
        msg = f"{'terminated (SIGTERM)' if term else 'interrupted'} while {stage.name}"
        if resumable:
            msg += (f": {completed_shards(out)} of {recipe.n_shards} shards are complete in "
                    f"{out}; continue with {names.resume}")
        else:
            msg += "; nothing was written"
        raise JobInterrupted(msg, stage.name, out, resumable,
                             "SIGTERM" if term else "SIGINT") from None
    except OSError as exc:
        if ours and (out / MANIFEST).is_file():
            exc.add_note(f"while {stage.name} in {out}")
        raise


def _prepare(recipe: Recipe) -> tuple[Model, list[int], list[int]]:
    """The model and the shards' seeds and sizes, before anything is written. A recipe
    they cannot be made from is a :class:`RecipeError`. (The model's limits belong in
    the recipe's validation; this keeps whatever slips through to one line.)"""
    try:
        model = build_model(recipe)
    except RecipeError:
        raise
    except (ValueError, RuntimeError, MemoryError, OverflowError) as exc:
        raise RecipeError(f"recipe {recipe.name!r}: the model cannot be built: "
                          f"{_first_line(exc)}") from exc
    try:
        return model, recipe.shard_seeds(), recipe.shard_sizes()
    except (TypeError, RuntimeError, MemoryError, OverflowError) as exc:
        raise RecipeError(f"output.n_trajectories: {recipe.n_trajectories} trajectories in "
                          f"{recipe.n_shards} shards cannot be planned: "
                          f"{_first_line(exc)}") from exc


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]


def _generate(model: Model, seeds: list[int], sizes: list[int], out: Path, progress: bool,
              plots: bool, stage: _Stage, t_start: float, workers: int = 1,
              ray: str | None = None) -> dict:
    """The run proper, in a folder :class:`RunFolder` holds."""
    recipe = model.recipe
    cpu_start = time.process_time()
    rss = {"contextual_fit": peak_rss_mb()}
    stage.name = "generating the shards"
    shards_dir = out / "shards"
    shard_dirs = [shards_dir / f"shard_{i:04d}" for i in range(len(seeds))]
    mcap, lerobot = out / "trajectories.mcap", out / "lerobot"
    partial_mcap, partial_lerobot = out / "trajectories.mcap.partial", out / "lerobot.partial"
    for stale in (out / "summary.json", mcap, partial_mcap, lerobot, partial_lerobot):
        remove_path(stale)
    # outputs are written under a .partial name and renamed when complete: a folder
    # never holds a half-written trajectories.mcap or lerobot/
    meta = {"recipe": recipe.source, "seed": str(recipe.seed), "name": recipe.name,
            "shards": str(len(seeds))}
    merge = OrderedMerge(model, shard_dirs, partial_mcap, partial_lerobot, meta,
                         _recorder_options(model))
    results: list[ShardResult] = []
    runs: list[ShardRun] = []
    bar = tqdm(total=recipe.n_trajectories, desc=PROGRESS_DESC, unit="traj",
               disable=not progress)
    t_shards = time.perf_counter()
    try:
        tasks = []
        for i, (s, k) in enumerate(zip(seeds, sizes, strict=True)):
            shard_dir = shard_dirs[i]
            done = _load_done(shard_dir)
            if done is not None:
                damaged = verify_checksums(shard_dir)
                if damaged is None:
                    results.append(done)
                    merge.shard_done(i)
                    bar.update(done.n)
                    continue
                warnings.warn(ShardRedone(f"shard {i} in {shard_dir} is damaged ({damaged}): "
                                          "running it again"), stacklevel=1)
            if shard_dir.exists():  # an interrupted or damaged shard: redo it from its seed
                shutil.rmtree(shard_dir)
            tasks.append(ShardTask(i, k, s, shard_dir))
        _show_counts(bar, results)
        if not tasks:  # every shard done already (--resume): start no workers
            workers, ray = 1, None
        # each worker exports its shard's LeRobot episodes too; the driver only merges
        executor = make_executor(model, workers if ray else max(1, min(workers, len(tasks))), ray,
                                 shard_export=export_shard_lerobot)
        if executor.name != "in-process":  # the driver merges while the workers work
            merge.start()
        with executor:
            for run in executor.imap(tasks, bar):
                results.append(run.result)
                runs.append(run)
                merge.shard_done(run.result.index)
                _show_counts(bar, results)
    except BaseException:
        bar.close()
        merge.abort()
        raise
    bar.close()
    shards_s = time.perf_counter() - t_shards
    results.sort(key=lambda r: r.index)  # shard order, not the order they finished in
    rss["shards"] = peak_rss_mb()

    stage.name = "merging the shards"
    t_merge = time.perf_counter()
    try:
        merge.finish()
    except BaseException:
        if merge.failed == "lerobot":
            stage.name = "exporting the LeRobot dataset"
        merge.abort()
        raise
    n_mcap, n_episodes = merge.n_trajectories, merge.n_episodes
    os.replace(partial_mcap, mcap)
    if n_episodes:
        os.replace(partial_lerobot, lerobot)
    merge_wait_s = time.perf_counter() - t_merge
    rss["merge"] = rss["lerobot"] = peak_rss_mb()
    n_feasible = sum(r.feasible for r in results)

    stage.name = "writing the summary"
    status = sum((r.status for r in results), Counter())
    stages = sum((Counter(r.seconds) for r in results), Counter())
    summary = {
        "recipe": recipe.name,
        "seed": recipe.seed,
        "n_trajectories": n_mcap,
        "n_feasible": n_feasible,
        "n_infeasible": n_mcap - n_feasible,
        "lerobot_episodes": n_episodes,
        "status": dict(sorted(status.items())),
        "shards": len(seeds),
        "contextual_psd_repaired": model.info["psd_repaired"],
        # whole-arm (or flange / point) clearance margin of every trajectory, metres
        "min_margin": [m for r in results for m in r.min_margin],
        # merge / lerobot: the driver's CPU seconds in each merge (with workers they run
        # while the shards do); merge_wait: what the run waited for them after the shards
        "seconds": {"contextual_fit": model.fit_seconds, **dict(stages),
                    "merge": merge.seconds["merge"], "lerobot": merge.seconds["lerobot"],
                    "merge_wait": merge_wait_s,
                    "shards_wall": shards_s,  # the stages above sum over the shards
                    "total": time.perf_counter() - t_start},
        # the driver's peak RSS at the end of each stage; the workers' own below
        "peak_rss_mb": rss,
        "parallel": {"executor": executor.name, "workers": executor.workers,
                     "driver_cpu_s": time.process_time() - cpu_start},
        "workers": worker_stats(runs),
        "versions": _versions(),
        "outputs": {"mcap": "trajectories.mcap", "lerobot": "lerobot" if n_episodes else None,
                    "plots": "plots" if plots else None},
    }
    atomic_write_json(out / "summary.json", summary)
    if plots:
        stage.name = "plotting"
        plot_run(mcap, recipe, out / "plots")
    return summary


def _show_counts(bar: tqdm, results: list[ShardResult]) -> None:
    solved = sum(r.feasible for r in results)
    bar.set_postfix(solved=solved, unsolved=sum(r.n for r in results) - solved)


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("torchpromp", "torch", "clarabel", "mcap", "lerobot", "pytorch-kinematics"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


# --------------------------------------------------------------------------- CLI
DESCRIPTION = """\
Generate a dataset of contextual, obstacle-avoiding trajectories from a recipe.

The job builds the recipe's demonstration-free ProMP, fits the contextual model,
then, shard by shard, samples contexts and obstacles, avoids the obstacles and
records every trajectory. It writes into --out:
  trajectories.mcap   every trajectory with its context, obstacles and status
  lerobot/            a LeRobot dataset, one episode per solved trajectory
  summary.json        counts, unsolved cases, timings, versions, seed
  plots/              a picture of the run
  shards/             the finished shards (kept, so an interrupted run can resume)
  torchpromp-run.json what this run is and what it writes (--overwrite removes
                      only those files; other files in --out are never touched)"""

EXIT_CODES = """\
exit status:
  0    done
  2    bad input or environment (recipe, arguments, --out, disk): one line on stderr
  3    finished, but no trajectory was solved: trajectories.mcap and summary.json
       are written, no LeRobot dataset
  130  interrupted (Ctrl-C); continue with --resume
  143  terminated (SIGTERM); continue with --resume"""


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="generate a trajectory dataset from a recipe",
                       description=DESCRIPTION, epilog=EXIT_CODES,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recipe", nargs="?", default=str(DEFAULT_RECIPE),
                   help="recipe TOML (default: the WAM reach recipe)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--n", type=_positive_int, default=None, help="number of trajectories")
    p.add_argument("--seed", type=int, default=None, help="seed (overrides the recipe)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the torchpromp run in --out (only its own files)")
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted run in --out (same recipe, seed, --n)")
    p.add_argument("--no-plots", action="store_true", help="do not write plots/")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=_positive_int, default=default_workers(),
                   help="worker processes (default: the number of cores, here %(default)s); "
                        "with --ray local, the local instance's CPUs")
    p.add_argument("--ray", metavar="local|ADDRESS", default=None, type=_ray_address,
                   help="run the shards on Ray: 'local' starts a local instance with "
                        "--workers CPUs, an ADDRESS (HEAD:6379) joins a running cluster; "
                        "needs pip install 'torchpromp[ray]'")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _ray_address(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("expected 'local' or a cluster address (HEAD:6379), "
                                         "got ''")
    return text


def _error(message: str) -> int:
    print(f"torchpromp generate: error: {message}", file=sys.stderr)
    return 2


def run(args) -> int:
    if args.ray is not None and not ray_available():
        print(f"torchpromp generate: error: {RAY_INSTALL}", file=sys.stderr)
        return 2
    try:
        with _sigterm_as_interrupt(), warnings.catch_warnings():
            warnings.showwarning = _show_warning  # one line each (a shard run again)
            s = _run_job(args.recipe, args.out, args.n, args.seed, args.overwrite,
                         args.resume, progress=not args.quiet, plots=not args.no_plots,
                         names=CLI_NAMES, workers=args.workers, ray=args.ray)
    except (RecipeError, OutDirError) as exc:
        return _error(str(exc))
    except RecordingError as exc:  # a finished shard's recording damaged since
        return _error(f"{exc}; remove that shard's folder and continue with --resume")
    except JobInterrupted as exc:
        again = f": torchpromp generate {args.recipe} --out {args.out} --resume" \
            if exc.resumable else ""
        print(f"\ntorchpromp generate: {exc}{again}", file=sys.stderr)
        return 143 if exc.signal == "SIGTERM" else 130
    except OSError as exc:
        return _error(_describe_os_error(exc, args))
    print(f"{s['n_trajectories']} trajectories ({s['n_infeasible']} infeasible), "
          f"{s['lerobot_episodes']} LeRobot episodes, {s['seconds']['total']:.1f} s")
    outputs = [args.out / "trajectories.mcap", args.out / "summary.json"]
    outputs += [args.out / v for k, v in s["outputs"].items() if v and k != "mcap"]
    print("".join(f"  {p}\n" for p in outputs), end="")
    if len(s["workers"]) > 1:
        print(f"  {s['parallel']['executor']}, {len(s['workers'])} workers:")
        for name, w in s["workers"].items():
            print(f"    {name}: {w['shards']} shards, {w['trajectories']} trajectories, "
                  f"{w['trajectories_per_s']:.2f} traj/s, peak {w['peak_rss_mb']:.0f} MB")
    if not s["lerobot_episodes"]:
        print(f"torchpromp generate: no trajectory was solved ({s['n_infeasible']} of "
              f"{s['n_trajectories']} unsolved, see {args.out / 'summary.json'}): no LeRobot "
              "dataset was written", file=sys.stderr)
        return 3
    return 0


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"torchpromp generate: warning: {message}", file=sys.stderr)


def _describe_os_error(exc: OSError, args) -> str:
    """One line: the path, the cause, the stage and what to do."""
    if exc.strerror is None:  # our own messages (NotADirectoryError of --out)
        return str(exc)
    path = exc.filename or args.out
    stage = next((n for n in getattr(exc, "__notes__", ()) if n.startswith("while ")), "")
    line = f"{path}: {exc.strerror}"
    if stage:
        line += f" ({stage}); once fixed, continue with --resume"
    return line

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

import contextlib
import dataclasses
import os
import shutil
import signal
import threading
import time
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from .arguments import DEFAULT_RECIPE, with_overrides
from .export import LEROBOT_DONE, OrderedMerge, export_shard_lerobot
from .model import Model, build_model
from .outdir import (
    API_NAMES,
    CHECKSUMS,
    MANIFEST,
    Names,
    RunFolder,
    atomic_write_json,
    check_out,
    completed_shards,
    remove_path,
    verify_checksums,
)
from .parallel import (
    ShardRun,
    ShardTask,
    auto_workers,
    check_executor,
    make_executor,
    one_thread,
    prestart_workers,
    worker_stats,
)
from .plots import plot_run
from .recipe import Recipe, RecipeError, load_recipe
from .shard import PROGRESS_DESC, ShardResult, _load_done, _recorder_options, peak_rss_mb

__all__ = ["DEFAULT_RECIPE", "SUMMARY_RUN_FIELDS", "JobInterrupted", "ShardRedone", "generate"]

#: The summary's fields that say how and where the run went (timings, memory, the
#: executor and its workers); every other field, and the order of the fields, is the
#: same whatever ran the shards (one process, N workers, Ray) and in whatever order
#: they finished.
SUMMARY_RUN_FIELDS = ("seconds", "peak_rss_mb", "parallel", "workers")



# ------------------------------------------------------------------------ the job
class JobInterrupted(KeyboardInterrupt):
    """Ctrl-C (or, from the CLI, SIGTERM) during a run; the message says in which stage
    and how to continue. ``signal``: ``"SIGINT"`` or ``"SIGTERM"``."""

    def __init__(self, message: str, stage: str, out: Path, resumable: bool,
                 signal: str = "SIGINT") -> None:
        super().__init__(message)
        self.stage, self.out, self.resumable, self.signal = stage, out, resumable, signal


class ShardRedone(UserWarning):
    """A shard with a ``done.json`` is run again: it was interrupted before its last
    write (the checksums: e.g. during its LeRobot export, or while a Ray shard's files
    were copied), or it is damaged (a file changed, missing or added since it
    finished, see :func:`~torchpromp.jobs.outdir.verify_checksums`)."""


def _why_redo(shard_dir: Path) -> str | None:
    """None for a finished, intact shard; else what the :class:`ShardRedone` warning
    says happened to it."""
    if not (shard_dir / CHECKSUMS).exists():  # its last write never happened
        where = "" if (shard_dir / LEROBOT_DONE).exists() else " during its LeRobot export"
        return f"was interrupted{where} before it finished (it has no {CHECKSUMS})"
    damaged = verify_checksums(shard_dir)
    return None if damaged is None else f"is damaged ({damaged})"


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

    ``workers``: shards in that many local processes (1: in this process; None: one per
    core where the job is big enough to pay for starting them, see
    :func:`~torchpromp.jobs.parallel.auto_workers`); ``ray``:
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
    recipe = with_overrides(recipe, n, seed, names)
    out = Path(out)
    # refusals that need no model come first, and nothing is written before the model
    # is built: a recipe it cannot be built from leaves no folder behind
    held = check_out(out, recipe, overwrite, resume, names)
    if resume and held is not None:  # the output keeps the recipe text it started with
        recipe = dataclasses.replace(recipe, source=held.get("recipe_source", recipe.source))
    stage = _Stage()
    ours = resume  # the folder's manifest describes this run
    if workers is None and ray is None:  # as many as pay for themselves
        workers = auto_workers(_pending(out, recipe) if resume else recipe.n_trajectories,
                               recipe.n_shards)
    if ray is None and workers > 1:  # the workers' fork server starts while the model is built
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


def _pending(out: Path, recipe: Recipe) -> int:
    """Trajectories of the shards of ``out`` without a done marker (an estimate for
    :func:`auto_workers`: the markers are checked properly when the run starts)."""
    sizes = recipe.shard_sizes()
    return sum(k for i, k in enumerate(sizes)
               if not (out / "shards" / f"shard_{i:04d}" / "done.json").is_file())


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
                why = _why_redo(shard_dir)
                if why is None:
                    results.append(done)
                    merge.shard_done(i)
                    bar.update(done.n)
                    continue
                warnings.warn(ShardRedone(f"shard {i} in {shard_dir} {why}: running it again"),
                              stacklevel=1)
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
        # robots: the largest joint speed and acceleration of the solved trajectories, and
        # of all, as a fraction of the robot's limits (robots.WAM7_VELOCITY_LIMITS, ...)
        "joint_rates": _joint_rates(results),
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


def _joint_rates(results: list[ShardResult]) -> dict[str, float] | None:
    """The largest of each shard's joint-rate figures (None without a robot)."""
    rates = [r.joint_rates for r in results if r.joint_rates]
    return {k: max(r[k] for r in rates) for k in rates[0]} if rates else None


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

"""The command line of the main job, ``torchpromp generate`` (the job itself:
:mod:`torchpromp.jobs.generate`). This module loads nothing heavy: ``--help`` and a bad
recipe or folder are answered before torch, the kinematics or lerobot load."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from .arguments import DEFAULT_RECIPE, with_overrides
from .outdir import CLI_NAMES, OutDirError, check_out
from .recipe import RecipeError, load_recipe

__all__ = ["DEFAULT_RECIPE", "add_parser", "run", "with_overrides"]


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
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="worker processes (default: one per core where the job is big enough "
                        "to pay for starting them, else the shards run in this process); with "
                        "--ray local, the local instance's CPUs")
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
    # the recipe and the folder are checked before the job's modules (torch, the
    # kinematics, lerobot) load: a bad recipe is answered at once
    try:
        recipe = with_overrides(load_recipe(Path(args.recipe)), args.n, args.seed, CLI_NAMES)
        check_out(args.out, recipe, args.overwrite, args.resume, CLI_NAMES)
    except (RecipeError, OutDirError, NotADirectoryError) as exc:
        return _error(str(exc))
    from ..io import RecordingError
    from .generate import JobInterrupted, _run_job, _sigterm_as_interrupt
    from .parallel import RAY_INSTALL, ray_available

    if args.ray is not None and not ray_available():
        print(f"torchpromp generate: error: {RAY_INSTALL}", file=sys.stderr)
        return 2
    try:
        with _sigterm_as_interrupt(), warnings.catch_warnings():
            warnings.showwarning = _show_warning  # one line each (a shard run again)
            s = _run_job(Path(args.recipe), args.out, args.n, args.seed, args.overwrite,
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

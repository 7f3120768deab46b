"""``torchpromp replay FILE.mcap [--recover [--out FIXED.mcap]] [--plot PNG]``.

Reads a recording back (:func:`torchpromp.io.read_recording`), prints a summary
table and optionally plots the joint positions of every trajectory, with the mean
+/- 2 sigma band of each recorded primitive. ``--recover`` reads an unfinished or
truncated file in file order instead (:func:`torchpromp.io.recover_recording`)
and ``--out`` rewrites what it recovered as a valid, indexed file. Errors are one line
on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from ..io import Recording, RecordingError, read_recording, recover_recording, summarize
from .outdir import existing_ancestor

__all__ = ["add_parser", "plot_recording", "run"]


DESCRIPTION = """\
Read an MCAP recording back, print a summary table and optionally plot the joint
positions of every trajectory with the mean +/- 2 sigma band of each recorded
primitive. --recover reads an unfinished or truncated file in file order instead
(keeping every trajectory that was complete) and --out rewrites what it recovered
as a valid, indexed file.

exit status: 0 done; 2 the file cannot be read or an output cannot be written
(one line on stderr)."""

_MAGIC = b"\x89MCAP0\r\n"


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def add_parser(subparsers, name: str = "replay") -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help="summarise (and plot, or recover) an MCAP recording",
                              description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", type=Path, help="the .mcap recording")
    p.add_argument("--recover", action="store_true",
                   help="scan an unfinished/truncated file in file order")
    p.add_argument("--out", type=Path, default=None,
                   help="with --recover: rewrite the recovered content as a valid indexed file")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="save a plot of the joint positions of all trajectories")
    p.add_argument("--max-lines", type=_positive, default=200,
                   help="plot at most this many trajectories (default 200)")
    return p


def _error(message: str) -> int:
    print(f"torchpromp replay: error: {message}", file=sys.stderr)
    return 2


def _os_error(e: OSError) -> str:
    return f"{e.filename}: {e.strerror}" if e.filename and e.strerror else str(e)


def _ends_finished(path: Path) -> bool:
    """The file ends with the closing MCAP magic: whatever is wrong, it is not cut."""
    try:
        with open(path, "rb") as f:
            f.seek(-len(_MAGIC), 2)
            return f.read() == _MAGIC
    except OSError:
        return False


def run(args: argparse.Namespace) -> int:
    if args.out is not None and not args.recover:
        return _error("--out needs --recover")
    try:
        if args.recover:
            rec = recover_recording(args.file, args.out)
        else:
            rec = read_recording(args.file)
    except RecordingError as e:
        if args.recover and "truncated" in str(e) and _ends_finished(args.file):
            return _error(f"{args.file} cannot be recovered: it is damaged near its start "
                          "(it ends with a complete footer, so it is not truncated)")
        return _error(str(e))
    except OSError as e:
        return _error(_os_error(e))
    rows = [("file", str(args.file)), *summarize(rec)]
    if args.recover and args.out is not None:
        rows.append(("rewritten to", str(args.out)))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    if args.plot is not None:
        if not rec.trajectories:
            return _error("nothing to plot (no trajectories)")
        base = existing_ancestor(args.plot.parent)
        if not base.is_dir():
            return _error(f"cannot write the plot {args.plot}: {base} is a file, not a folder")
        try:
            args.plot.parent.mkdir(parents=True, exist_ok=True)
            plot_recording(rec, args.plot, max_lines=args.max_lines)
        except OSError as e:  # e.g. a parent of --plot is a file
            return _error(f"cannot write the plot {args.plot}: {_os_error(e)}")
        print(f"{'plot':<{width}}  {args.plot}")
    return 0


def plot_recording(rec: Recording, path: str | Path, max_lines: int = 200) -> None:
    """Save a PNG: one panel per DoF, positions of (up to ``max_lines``) trajectories
    against time, and each primitive's mean +/- 2 sigma band over its duration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trajs = rec.trajectories
    d = max(r.q.shape[1] for r in trajs)
    cols = min(d, 4)
    rows = (d + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.8 * rows), squeeze=False,
                             sharex=True)
    if isinstance(max_lines, bool) or not isinstance(max_lines, int) or max_lines < 1:
        raise ValueError(f"max_lines must be an int >= 1, got {max_lines!r}")
    step = max(1, len(trajs) // max_lines)
    shown = trajs[::step]
    bands = []
    colors = {pid: f"C{(k + 1) % 10}" for k, pid in enumerate(rec.primitives)}
    for pid, prim in rec.primitives.items():
        promp = prim.promp()
        t = torch.linspace(0.0, float(promp.duration), 200, dtype=promp.dtype)
        mean = promp.mean_trajectory(t)
        std = promp.variance_trajectory(t).clamp_min(0).sqrt()
        bands.append((prim.name or pid[:8], colors[pid], t, mean, std))
    for j in range(rows * cols):
        ax = axes[j // cols][j % cols]
        if j >= d:
            ax.axis("off")
            continue
        for r in shown:
            if j < r.q.shape[1]:
                ax.plot((r.t - r.t[0]).double(), r.q[:, j].double(), lw=0.6, alpha=0.35,
                        color=colors.get(r.primitive, "C0"))
        for label, color, t, mean, std in bands:
            if j >= mean.shape[-1]:
                continue
            ax.fill_between(t, mean[:, j] - 2 * std[:, j], mean[:, j] + 2 * std[:, j],
                            color=color, alpha=0.2, label=f"{label}: mean ± 2σ")
            ax.plot(t, mean[:, j], color=color, lw=1.8)
        ax.set_title(f"DoF {j + 1}", fontsize=9)
        ax.tick_params(labelsize=7)
        if j % cols == 0:
            ax.set_ylabel("q", fontsize=8)
        if j // cols == rows - 1:
            ax.set_xlabel("t [s]", fontsize=8)
    if bands:
        axes[0][0].legend(fontsize=6, loc="best")
    status = "complete" if rec.complete else "recovered"
    fig.suptitle(f"{len(shown)} of {len(trajs)} trajectories ({status}), "
                 f"{len(rec.primitives)} primitive(s)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

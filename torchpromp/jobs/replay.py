"""``torchpromp replay FILE.mcap [--recover [--out FIXED.mcap]] [--plot PNG]``.

Reads a recording back (:func:`torchpromp.io.read_recording`), prints a summary
table and optionally plots every trajectory with each recorded primitive's mean
+/- 2 sigma band on the axes of the primitive's own space (the joints, or the plane
of a lifted recipe). ``--recover`` reads an unfinished or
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

__all__ = ["add_parser", "plot_recording", "recording_figure", "run"]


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
    if args.recover and not rec.trajectories and (rec.skipped or rec.dropped):
        # a damaged file that gave nothing back is a failure, not an empty recording
        return _error(f"nothing could be recovered from {args.file} (damaged parts "
                      f"skipped: {rec.skipped}, dropped messages: {rec.dropped})")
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


def _spaces(rec: Recording) -> dict[str, str]:
    """Each primitive's space: ``"plane"`` when its trajectories carry the plane path it
    was lifted from (``context["plane_path"]``, a lifted recipe's 2-D primitive, in
    metres), ``"joints"`` when it has the trajectories' ``q`` width, else ``"other"``
    (its band is then drawn nowhere)."""
    out = {}
    for pid, prim in rec.primitives.items():
        mine = [r for r in rec.trajectories if r.primitive == pid]
        if any("plane_path" in r.context and r.context["plane_path"].shape[-1] == prim.n_dof
               for r in mine):
            out[pid] = "plane"
        elif mine and all(r.q.shape[1] == prim.n_dof for r in mine):
            out[pid] = "joints"
        else:
            out[pid] = "other"
    return out


def _band(prim) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``t (200,)``, mean and std ``(200, d)`` of a recorded primitive."""
    promp = prim.promp()
    t = torch.linspace(0.0, float(promp.duration), 200, dtype=promp.dtype)
    return t, promp.mean_trajectory(t), promp.variance_trajectory(t).clamp_min(0).sqrt()


def plot_recording(rec: Recording, path: str | Path, max_lines: int = 200) -> None:
    """Save a PNG that plots each primitive in its own space: one panel per joint
    (positions of up to ``max_lines`` trajectories against time, radians for a robot)
    with the band (mean +/- 2 sigma) of each joint-space primitive; and, for a lifted
    recipe, one panel per axis of its plane (the plane paths the joints were lifted
    from, metres) with the plane primitive's band, and the plane seen from above with
    the obstacles. A band is never drawn on axes of another space."""
    import matplotlib.pyplot as plt

    fig = recording_figure(rec, max_lines)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def recording_figure(rec: Recording, max_lines: int = 200):
    """The figure :func:`plot_recording` saves (a matplotlib ``Figure``; close it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    if isinstance(max_lines, bool) or not isinstance(max_lines, int) or max_lines < 1:
        raise ValueError(f"max_lines must be an int >= 1, got {max_lines!r}")
    trajs = rec.trajectories
    step = max(1, len(trajs) // max_lines)
    shown = trajs[::step]
    spaces = _spaces(rec)
    colors = {pid: f"C{(k + 1) % 10}" for k, pid in enumerate(rec.primitives)}
    planes = [pid for pid, s in spaces.items() if s == "plane"]
    d = max(r.q.shape[1] for r in trajs)
    m = max((rec.primitives[p].n_dof for p in planes), default=0)
    cols = max(min(d, 4), m + 1 if m else 0)
    joint_rows = (d + cols - 1) // cols
    rows = joint_rows + (1 if m else 0)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), squeeze=False)
    robot = bool(planes) or d == 7  # lifted recipes and the WAM: q are joint angles
    bands = {pid: (rec.primitives[pid].name or pid[:8], _band(rec.primitives[pid]))
             for pid in rec.primitives}

    def draw_band(ax, pid, j):
        label, (t, mean, std) = bands[pid]
        ax.fill_between(t, mean[:, j] - 2 * std[:, j], mean[:, j] + 2 * std[:, j],
                        color=colors[pid], alpha=0.2, label=f"{label}: mean ± 2σ")
        ax.plot(t, mean[:, j], color=colors[pid], lw=1.8)

    for j in range(joint_rows * cols):
        ax = axes[j // cols][j % cols]
        if j >= d:
            ax.axis("off")
            continue
        for r in shown:
            if j < r.q.shape[1]:
                ax.plot((r.t - r.t[0]).double(), r.q[:, j].double(), lw=0.6, alpha=0.35,
                        color=colors.get(r.primitive, "C0"))
        for pid, space in spaces.items():
            if space == "joints" and j < rec.primitives[pid].n_dof:
                draw_band(ax, pid, j)
        ax.set_title(f"joint {j + 1}" if robot else f"DoF {j + 1}", fontsize=9)
        ax.tick_params(labelsize=7)
        if j % cols == 0:
            ax.set_ylabel("q [rad]" if robot else "q", fontsize=8)
        ax.set_xlabel("t [s]", fontsize=8)
    if m:
        plane_axes = axes[joint_rows]
        names = "xyz"
        for k in range(m):
            ax = plane_axes[k]
            for r in shown:
                pp = r.context.get("plane_path")
                if pp is not None and k < pp.shape[1]:
                    ax.plot((r.t - r.t[0]).double(), pp[:, k].double(), lw=0.6, alpha=0.35,
                            color=colors.get(r.primitive, "C0"))
            for pid in planes:
                if k < rec.primitives[pid].n_dof:
                    draw_band(ax, pid, k)
            ax.set_title(f"plane primitive, axis {names[k] if k < 3 else k + 1}", fontsize=9)
            ax.set_ylabel(f"{names[k] if k < 3 else 'y'} [m]", fontsize=8)
            ax.set_xlabel("t [s]", fontsize=8)
            ax.tick_params(labelsize=7)
        top = plane_axes[m]
        if m >= 2:  # the plane from above: paths, the primitive's mean, the obstacles
            for i, r in enumerate(shown):
                pp = r.context.get("plane_path")
                if pp is not None:
                    top.plot(pp[:, 0], pp[:, 1], lw=0.6, alpha=0.35,
                             color=colors.get(r.primitive, "C0"))
                if r.obstacles is not None and r.obstacles.shape[1] == 2 and i < 8:
                    for c, rad in zip(r.obstacles.tolist(), r.obstacle_radii.tolist(),
                                      strict=True):
                        top.add_patch(Circle(c, rad, color="C3", alpha=0.15))
            for pid in planes:
                _, (_, mean, _) = bands[pid]
                top.plot(mean[:, 0], mean[:, 1], color=colors[pid], lw=1.8)
            top.set_aspect("equal", adjustable="datalim")
            top.set_title("plane from above (obstacles of the first 8)", fontsize=9)
            top.set_xlabel("x [m]", fontsize=8)
            top.set_ylabel("y [m]", fontsize=8)
            top.tick_params(labelsize=7)
        for ax in plane_axes[m + (1 if m >= 2 else 0):]:
            ax.axis("off")
    handles = {}
    for row in axes:
        for ax in row:
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                handles.setdefault(lab, h)
    if handles:
        fig.legend(list(handles.values()), list(handles), loc="lower center",
                   ncols=min(4, len(handles)), fontsize=7)
    status = "complete" if rec.complete else "recovered"
    fig.suptitle(f"{len(shown)} of {len(trajs)} trajectories ({status}), "
                 f"{len(rec.primitives)} primitive(s); each band on the axes of its own "
                 "space", fontsize=10)
    fig.tight_layout(rect=(0, 0.05 if handles else 0, 1, 1))
    return fig

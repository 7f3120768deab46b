"""Matplotlib helpers for ProMP figures: mean +/- n sigma bands, samples, via-points.

Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas, never
through ``pyplot``: nothing here touches global backend state, so the helpers work
headless (CI, the command line) and inside a user's own pyplot session alike.
Every helper takes a sequence of axes, one per plotted DoF, so the same calls
draw a 1-DoF paper figure or a 7-joint WAM grid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from torch import Tensor

from .promp import ProMP

__all__ = [
    "dof_grid",
    "plot_band",
    "plot_promp",
    "plot_samples",
    "plot_via_points",
    "save_figure",
]

ArrayLike = Tensor | np.ndarray | Sequence[float]


def _np(x: ArrayLike) -> np.ndarray:
    if isinstance(x, Tensor):
        return x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def dof_grid(n_dof: int, ncols: int | None = None, width: float = 3.2, height: float = 2.3,
             names: Sequence[str] | None = None, xlabel: str = "t [s]",
             ylabel: str = "position") -> tuple[Figure, list[Axes]]:
    """A figure with one subplot per DoF (unused grid cells hidden).

    Returns the figure and the ``n_dof`` axes in DoF order, titled by ``names``
    (default ``q1 .. qd``).
    """
    if not isinstance(n_dof, int) or n_dof < 1:
        raise ValueError(f"n_dof must be a positive int, got {n_dof!r}")
    ncols = ncols or min(n_dof, 4)
    nrows = math.ceil(n_dof / ncols)
    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(nrows, ncols, squeeze=False, sharex=True)
    axes = list(grid.ravel())
    for ax in axes[n_dof:]:
        ax.set_visible(False)
    axes = axes[:n_dof]
    names = list(names) if names is not None else [f"q{j + 1}" for j in range(n_dof)]
    if len(names) != n_dof:
        raise ValueError(f"names must have {n_dof} entries, got {len(names)}")
    for j, ax in enumerate(axes):
        ax.set_title(names[j], fontsize=10)
        ax.grid(True, alpha=0.3)
        if j % ncols == 0:
            ax.set_ylabel(ylabel)
        if j >= n_dof - ncols:
            ax.set_xlabel(xlabel)
    return fig, axes


def plot_band(ax: Axes, t: ArrayLike, mean: ArrayLike, std: ArrayLike, *, n_std: float = 2.0,
              color: str = "k", label: str | None = None, alpha: float = 0.2,
              linewidth: float = 1.8, linestyle: str = "-", fill: bool = True) -> None:
    """Mean line and a ``mean +/- n_std * std`` band: t, mean, std ``(T,)``.

    ``fill=False`` draws the band's edges as thin lines instead of shading it
    (for a second distribution on top of a shaded one).
    """
    t, mean, std = _np(t), _np(mean), _np(std)
    if not (t.shape == mean.shape == std.shape and t.ndim == 1):
        raise ValueError(f"t, mean and std must all have shape (T,), got {t.shape}, "
                         f"{mean.shape}, {std.shape}")
    lo, hi = mean - n_std * std, mean + n_std * std
    if fill:
        ax.fill_between(t, lo, hi, color=color, alpha=alpha, linewidth=0)
    else:
        ax.plot(t, lo, t, hi, color=color, linewidth=0.8, linestyle=linestyle)
    ax.plot(t, mean, color=color, linewidth=linewidth, linestyle=linestyle, label=label)


def plot_samples(axes: Sequence[Axes], t: ArrayLike, y: ArrayLike, *, color: str = "C0",
                 alpha: float = 0.6, linewidth: float = 0.8, label: str | None = None) -> None:
    """Sample (or demonstration) trajectories ``y (S, T, d)`` at ``t (T,)``, one axis per DoF."""
    t, y = _np(t), _np(y)
    if y.ndim != 3 or y.shape[1] != t.shape[0] or y.shape[2] != len(axes):
        raise ValueError(f"y must have shape (S, {t.shape[0]}, {len(axes)}), got {y.shape}")
    for j, ax in enumerate(axes):
        lines = ax.plot(t, y[:, :, j].T, color=color, alpha=alpha, linewidth=linewidth)
        if label is not None and lines:
            lines[0].set_label(label)


def plot_promp(axes: Sequence[Axes], p: ProMP, t: ArrayLike, *, n_std: float = 2.0,
               color: str = "k", label: str | None = None, samples: int = 0,
               generator: torch.Generator | None = None, alpha: float = 0.2,
               linestyle: str = "-", fill: bool = True,
               noise: bool = True) -> Tensor | None:
    """Draw an unbatched ProMP: per DoF its mean, a ``+/- n_std`` sigma band of the
    position marginals (Eq. 3; with the observation noise when ``noise``), and
    ``samples`` trajectories drawn with ``generator``. ``fill=False``: band edges only.

    Returns the samples ``(S, T, d)`` (None when ``samples == 0``).
    """
    if p.batch_shape != ():
        raise ValueError(f"plot_promp needs an unbatched ProMP, got batch_shape "
                         f"{tuple(p.batch_shape)}; index it first (p[i])")
    if len(axes) != p.n_dof:
        raise ValueError(f"axes must hold one Axes per DoF ({p.n_dof}), got {len(axes)}")
    t = torch.as_tensor(_np(t), dtype=p.dtype, device=p.device)
    with torch.no_grad():
        mean = p.mean_trajectory(t)  # (T, d)
        std = p.variance_trajectory(t, noise=noise).clamp_min(0.0).sqrt()  # (T, d)
    for j, ax in enumerate(axes):
        plot_band(ax, t, mean[:, j], std[:, j], n_std=n_std, color=color,
                  label=label if j == 0 else None, alpha=alpha, linestyle=linestyle,
                  fill=fill)
    if samples <= 0:
        return None
    ys = p.sample((samples,), t=t, generator=generator)
    plot_samples(axes, t, ys, color=color, alpha=0.5, linewidth=0.7)
    return ys


def plot_via_points(axes: Sequence[Axes], t: ArrayLike, y: ArrayLike,
                    std: ArrayLike | None = None, *, color: str = "tab:red",
                    marker: str = "o", label: str | None = "via-points",
                    n_std: float = 2.0) -> None:
    """Via-points ``y (K, d)`` at times ``t (K,)`` (NaN: that DoF is not observed), with
    ``+/- n_std * std`` error bars when ``std (K, d)`` is given."""
    t, y = _np(t).reshape(-1), _np(y)
    if y.ndim == 1:
        y = y.reshape(t.shape[0], -1)
    if y.shape != (t.shape[0], len(axes)):
        raise ValueError(f"y must have shape ({t.shape[0]}, {len(axes)}), got {y.shape}")
    s = None if std is None else _np(std).reshape(y.shape) * n_std
    for j, ax in enumerate(axes):
        keep = ~np.isnan(y[:, j])
        ax.errorbar(t[keep], y[keep, j], yerr=None if s is None else s[keep, j], fmt=marker,
                    color=color, markersize=6, markeredgecolor="k", capsize=3, zorder=5,
                    label=label if j == 0 else None)


def save_figure(fig: Figure, path: str | Path, dpi: int = 120) -> Path:
    """Save ``fig`` as ``path`` (parent folders created) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path

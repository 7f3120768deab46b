"""The plotting helpers (``torchpromp.plotting``)."""

from __future__ import annotations

import pytest
import torch
from conftest import random_promp

from torchpromp import plotting

F64 = torch.float64


def test_plot_promp_draws_mean_band_and_samples(gen):
    p = random_promp(gen, 2, 6, margin=0.0)
    _, axes = plotting.dof_grid(p.n_dof)
    t = torch.linspace(0, 2, 50, dtype=F64)
    ys = plotting.plot_promp(axes, p, t, samples=3, generator=gen, label="p")
    assert ys.shape == (3, 50, 2)
    for j, ax in enumerate(axes):
        assert len(ax.collections) == 1  # the band
        lines = ax.get_lines()
        assert len(lines) == 1 + 3  # mean + samples
        torch.testing.assert_close(torch.as_tensor(lines[0].get_ydata()),
                                   p.mean_trajectory(t)[:, j])
        band = ax.collections[0].get_paths()[0].vertices[:, 1]
        std = p.variance_trajectory(t)[:, j].sqrt()
        lo, hi = p.mean_trajectory(t)[:, j] - 2 * std, p.mean_trajectory(t)[:, j] + 2 * std
        assert band.min() == pytest.approx(lo.min().item())
        assert band.max() == pytest.approx(hi.max().item())


def test_plot_promp_refuses_a_batched_promp(gen):
    p = random_promp(gen, 2, 6, batch=(3,), margin=0.0)
    _, axes = plotting.dof_grid(p.n_dof)
    with pytest.raises(ValueError, match="unbatched"):
        plotting.plot_promp(axes, p, torch.linspace(0, 2, 5, dtype=F64))
    plotting.plot_promp(axes, p[1], torch.linspace(0, 2, 5, dtype=F64))


def test_plot_via_points_skips_unobserved_dofs(gen):
    _, axes = plotting.dof_grid(2)
    y = torch.tensor([[0.1, float("nan")], [0.3, 0.4]], dtype=F64)
    plotting.plot_via_points(axes, [0.5, 1.0], y)
    assert len(axes[0].get_lines()[0].get_xdata()) == 2
    assert len(axes[1].get_lines()[0].get_xdata()) == 1


def test_plot_helpers_reject_mismatched_shapes():
    fig, axes = plotting.dof_grid(3)
    assert len(axes) == 3 and sum(ax.get_visible() for ax in fig.axes) == 3
    with pytest.raises(ValueError, match="shape"):
        plotting.plot_band(axes[0], [0, 1], [0, 1, 2], [1, 1])
    with pytest.raises(ValueError, match="y must have shape"):
        plotting.plot_samples(axes, [0, 1], torch.zeros(2, 2, 2))
    with pytest.raises(ValueError, match="n_dof"):
        plotting.dof_grid(0)


def test_save_figure_creates_folders(tmp_path):
    fig, axes = plotting.dof_grid(1)
    axes[0].plot([0, 1], [0, 1])
    path = plotting.save_figure(fig, tmp_path / "a" / "b.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"



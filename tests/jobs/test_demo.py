"""The ``demo`` command, the plotting helpers it uses, and the conditioning fast
paths (``marginal_variance``, ``dense_cov``) behind it and the benchmark."""

from __future__ import annotations

import contextlib
import io
import json

import matplotlib.image
import pytest
import torch
from conftest import dense_H, random_spd

import torchpromp as tp
from torchpromp import conditioning, plotting
from torchpromp.conditioning import dense_cov, marginal_variance, observation_rows
from torchpromp.jobs.cli import build_parser, main

F64 = torch.float64


# ------------------------------------------------------------------ the demo
@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = main(["demo", "--out", str(out), "--seed", "3"])
    return rc, out, printed.getvalue()


def test_demo_writes_pngs_and_summary_into_out(demo_run):
    rc, out, _ = demo_run
    assert rc == 0
    for name in ("prior.png", "conditioned.png"):
        img = matplotlib.image.imread(out / name)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
        assert img[..., :3].std() > 0.05  # not a blank canvas
    summary = json.loads((out / "summary.json").read_text())
    assert summary["files"] == ["prior.png", "conditioned.png", "summary.json"]
    assert (summary["n_dof"], summary["n_basis"], summary["seed"]) == (7, 20, 3)


def test_demo_posterior_passes_through_its_via_points(demo_run):
    summary = json.loads((demo_run[1] / "summary.json").read_text())
    assert summary["via_point_max_abs_error"] < 1e-9
    assert summary["via_point_max_posterior_std"] < 1e-6
    assert summary["batch"]["via_point_max_abs_error"] < 1e-9
    assert summary["batch"]["min_variance"] > -1e-12
    # the product counts the prior once per point: same mean for hard points,
    # narrower band than exact conditioning
    assert summary["product_vs_exact_max_mean_diff"] < 1e-9
    assert summary["product_max_std"] < summary["exact_max_std"] <= summary["prior_max_std"]


def test_demo_is_reproducible_from_its_seed(demo_run, tmp_path):
    first = json.loads((demo_run[1] / "summary.json").read_text())
    assert main(["demo", "--out", str(tmp_path / "a"), "--seed", "3"]) == 0
    again = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert again["via_points"] == first["via_points"]
    assert main(["demo", "--out", str(tmp_path / "b"), "--seed", "4"]) == 0
    other = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert other["via_points"]["y"] != first["via_points"]["y"]


def test_demo_prints_where_the_files_went(demo_run):
    _, out, printed = demo_run
    for name in ("prior.png", "conditioned.png", "summary.json"):
        assert f"wrote {out / name}" in printed


def test_demo_parser_defaults():
    args = build_parser().parse_args(["demo"])
    assert str(args.out) == "runs/demo" and args.seed == 0


# ---------------------------------------------------------------- plotting
def _prior(gen, d=2, nf=6, batch=()):
    basis = tp.GaussianBasis(nf)
    mean = torch.randn(*batch, d * nf, generator=gen, dtype=F64)
    return tp.ProMP(mean, random_spd(d * nf, gen), basis, duration=2.0)


def test_plot_promp_draws_mean_band_and_samples(gen):
    p = _prior(gen)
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
    p = _prior(gen, batch=(3,))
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


# -------------------------------------------------------------- fast paths
def _posterior(gen, q=13, d=3, nf=7, k=2, dtype=F64):
    """A batch of ``q`` factored posteriors of one prior (``k`` via-points each)."""
    p = _prior(gen, d, nf).to(dtype)
    t = 2.0 * torch.rand(q, k, generator=gen, dtype=F64).to(dtype)
    y = torch.randn(q, k, d, generator=gen, dtype=F64).to(dtype)
    cov = 1e-2 * torch.eye(d, dtype=dtype).expand(q, k, d, d)
    return p, p.condition(t, y, cov)


def _dense_variance(post, t):
    """Oracle: ``diag(H Sigma' H^T)`` with the dense block-diagonal ``H`` and the
    dense posterior covariance ``(*B, T, d)``."""
    H = dense_H(post.basis, t, float(post.duration), post.n_dof)  # (T d, n)
    cov = post.cov_base - post.cov_factor @ post.cov_factor.mT
    return (H @ cov @ H.mT).diagonal(dim1=-2, dim2=-1).unflatten(-1, (t.numel(), post.n_dof))


@pytest.mark.parametrize("chunk_bytes", [None, 1])
def test_marginal_variance_matches_dense_oracle(gen, monkeypatch, chunk_bytes):
    if chunk_bytes is not None:  # one posterior per chunk: exercises the chunk loop
        monkeypatch.setattr(conditioning, "_CHUNK_BYTES", chunk_bytes)
    p, post = _posterior(gen)
    t = torch.linspace(0, 2, 17, dtype=F64)
    rows = observation_rows(p.basis, t, p.duration)[:, 0]
    got = marginal_variance(post.cov_base, post.cov_factor, rows, p.n_dof)
    torch.testing.assert_close(got, _dense_variance(post, t), rtol=0, atol=1e-12)
    torch.testing.assert_close(got, post.variance_trajectory(t), rtol=0, atol=1e-12)
    # the prior alone (no factor), and a batch of dense priors
    torch.testing.assert_close(marginal_variance(p.cov_base, None, rows, p.n_dof),
                               p.variance_trajectory(t), rtol=0, atol=1e-12)
    dense = post.cov
    torch.testing.assert_close(marginal_variance(dense, None, rows, p.n_dof), got,
                               rtol=0, atol=1e-12)


def test_marginal_variance_of_velocities_matches_dense_cov(gen):
    p, post = _posterior(gen, q=4)
    t = torch.linspace(0, 2, 9, dtype=F64)
    rows = observation_rows(p.basis, t, p.duration, "velocity")[:, 0]
    got = marginal_variance(post.cov_base, post.cov_factor, rows, p.n_dof)
    want = post.marginals(t, observe="velocity")[1].diagonal(dim1=-2, dim2=-1)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-10)


@pytest.mark.parametrize("chunk_bytes", [None, 1])
def test_dense_cov_matches_the_plain_expression_and_is_symmetric(gen, monkeypatch, chunk_bytes):
    if chunk_bytes is not None:
        monkeypatch.setattr(conditioning, "_CHUNK_BYTES", chunk_bytes)
    _, post = _posterior(gen)
    got = dense_cov(post.cov_base, post.cov_factor, post.batch_shape)
    v = post.cov_factor
    want = post.cov_base - v @ v.mT
    torch.testing.assert_close(got, 0.5 * (want + want.mT), rtol=0, atol=1e-13)
    assert torch.equal(got, got.mT)
    # broadcasting against a requested batch shape, and the no-factor case
    assert dense_cov(post.cov_base, v[:1], (4, 1)).shape == (4, 1, *want.shape[-2:])
    assert dense_cov(post.cov_base, None, (5,)).shape == (5, *want.shape[-2:])
    # into a preallocated buffer
    buf = torch.full_like(got, float("nan"))
    assert dense_cov(post.cov_base, v, post.batch_shape, out=buf) is buf
    assert torch.equal(buf, got)
    with pytest.raises(ValueError, match="out must be"):
        dense_cov(post.cov_base, v, post.batch_shape, out=buf[:2])


def test_fast_paths_are_differentiable(gen):
    d, nf, q = 2, 4, 3
    base = random_spd(d * nf, gen)
    v = 0.1 * torch.randn(q, d * nf, 2, generator=gen, dtype=F64)
    rows = tp.GaussianBasis(nf)(torch.linspace(0, 1, 5, dtype=F64))
    base.requires_grad_(True)
    v.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda b, f: marginal_variance(b, f, rows, d), (base, v))
    assert torch.autograd.gradcheck(lambda b, f: dense_cov(b, f, (q,)), (base, v))


def test_fast_paths_in_float32_match_float64(gen):
    p, post = _posterior(gen)
    t = torch.linspace(0, 2, 11, dtype=F64)
    rows = observation_rows(p.basis, t, p.duration)[:, 0]
    ref = marginal_variance(post.cov_base, post.cov_factor, rows, p.n_dof)
    ref_cov = dense_cov(post.cov_base, post.cov_factor, post.batch_shape)
    f32 = [x.float() for x in (post.cov_base, post.cov_factor, rows)]
    got = marginal_variance(*f32, p.n_dof)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(dense_cov(f32[0], f32[1], post.batch_shape).double(), ref_cov,
                               rtol=0, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_fast_paths_on_cuda_match_cpu(gen):
    p, post = _posterior(gen)
    t = torch.linspace(0, 2, 11, dtype=F64)
    rows = observation_rows(p.basis, t, p.duration)[:, 0]
    args = (post.cov_base, post.cov_factor)
    ref = marginal_variance(*args, rows, p.n_dof)
    got = marginal_variance(*(x.cuda() for x in args), rows.cuda(), p.n_dof)
    torch.testing.assert_close(got.cpu(), ref, rtol=0, atol=1e-12)
    got = dense_cov(*(x.cuda() for x in args), post.batch_shape)
    torch.testing.assert_close(got.cpu(), dense_cov(*args, post.batch_shape), rtol=0,
                               atol=1e-12)

"""The ``demo`` command (a fast smoke run of the core: prior, conditioning, plots)."""

from __future__ import annotations

import contextlib
import io
import json

import matplotlib.image
import pytest
import torch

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

"""The ``demo`` command (a fast smoke run of the core: prior, conditioning, plots)."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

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
    # its own folder: runs/demo is where `make demo` generates its dataset
    assert str(args.out) == "runs/torchpromp-demo" and args.seed == 0 and not args.overwrite
    assert args.out != Path("runs/demo")


def _run_demo(out, *extra):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["demo", "--out", str(out), *extra])
    return rc, err.getvalue()


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_demo_never_writes_into_a_generate_run(tmp_path):
    """A generate run's folder is refused with and without --overwrite, untouched."""
    from torchpromp.jobs.generate import generate
    from torchpromp.jobs.recipe import load_recipe

    recipe = load_recipe("datasets/planar_2dof.toml").with_overrides(n_trajectories=4,
                                                                      shard_size=4)
    run = tmp_path / "run"
    generate(recipe, run, progress=False, plots=False)
    before = _snapshot(run)
    for extra in ((), ("--overwrite",)):
        rc, err = _run_demo(run, *extra)
        assert rc == 2 and "generate run" in err and "--overwrite" in err
        assert err.count("\n") == 1  # one line, no traceback
        assert _snapshot(run) == before


def test_demo_refuses_a_foreign_folder_and_needs_overwrite_for_its_own(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    for extra in ((), ("--overwrite",)):
        rc, err = _run_demo(foreign, *extra)
        assert rc == 2 and "not a torchpromp demo folder" in err
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]

    own = tmp_path / "own"
    assert _run_demo(own, "--seed", "1")[0] == 0
    first = json.loads((own / "summary.json").read_text())
    (own / "keep.txt").write_text("not the demo's")
    rc, err = _run_demo(own, "--seed", "2")
    assert rc == 2 and "--overwrite" in err
    assert json.loads((own / "summary.json").read_text()) == first  # untouched
    assert _run_demo(own, "--seed", "2", "--overwrite")[0] == 0
    again = json.loads((own / "summary.json").read_text())
    assert again["seed"] == 2 and again["via_points"] != first["via_points"]
    assert (own / "keep.txt").read_text() == "not the demo's"  # only its own files replaced
    assert json.loads((own / "torchpromp-demo.json").read_text())["writes"] == [
        "prior.png", "conditioned.png", "summary.json"]


def test_demo_takes_an_empty_folder_and_refuses_a_file(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _run_demo(empty)[0] == 0
    (tmp_path / "file").write_text("x")
    rc, err = _run_demo(tmp_path / "file" / "sub")
    assert rc == 2 and "not a folder" in err

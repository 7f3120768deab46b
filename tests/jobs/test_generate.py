"""The main job end to end: a small planar generation, its MCAP and LeRobot outputs."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import load_run

from torchpromp.io import read_recording
from torchpromp.jobs.cli import main
from torchpromp.jobs.generate import generate
from torchpromp.jobs.recipe import load_recipe

DATASETS = Path(__file__).resolve().parents[2] / "datasets"


@pytest.fixture(scope="module")
def recipe():
    return load_recipe(DATASETS / "planar_2dof.toml").with_overrides(
        n_trajectories=8, shard_size=4, n_samples=200)


@pytest.fixture(scope="module")
def run(recipe, tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "run"
    summary = generate(recipe, out, progress=False)
    return out, summary


def test_outputs_exist_and_summary_counts_add_up(run):
    out, summary = run
    assert (out / "trajectories.mcap").is_file()
    assert (out / "plots" / "trajectories.png").is_file()
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["n_trajectories"] == 8 == summary["n_trajectories"]
    assert on_disk["n_feasible"] + on_disk["n_infeasible"] == 8
    assert sum(on_disk["status"].values()) == 8
    assert on_disk["lerobot_episodes"] == on_disk["n_feasible"]
    assert on_disk["seed"] == 0 and "torch" in on_disk["versions"]


def test_every_trajectory_keeps_its_clearance_or_is_marked_infeasible(run, recipe):
    rec = read_recording(run[0] / "trajectories.mcap")
    o = recipe.obstacles
    v = torch.tensor(o.metric, dtype=torch.float64)
    v = v / v.norm()
    n_feasible = 0
    for r in rec.trajectories:
        feasible = r.info["feasible"]
        if not feasible:
            assert r.status not in ("solved", "clear")
            continue
        n_feasible += 1
        diff = r.q[:, None, :] - r.obstacles[None]  # (T, O, d), planar: q is the point
        dist = (diff.square() * v).sum(-1).sqrt()  # metric of Eq. 16
        assert (dist >= r.obstacle_radii + o.clearance - 1e-6).all(), r.status
    assert n_feasible > 0


def test_lerobot_dataset_loads_offline_and_matches_the_mcap(run, recipe):
    out, summary = run
    ds, cols, feasible = load_run(out)
    assert ds.meta.total_episodes == summary["n_feasible"] > 0
    assert ds.fps == recipe.fps
    ep_index, ts, frame = cols["episode_index"], cols["timestamp"], cols["frame_index"]
    state = cols["observation.state"]
    for e, r in enumerate(feasible):
        rows = ep_index == e
        assert rows.sum() == recipe.n_frames
        np.testing.assert_array_equal(ts[rows], (frame[rows] / recipe.fps).astype(np.float32))
        q_qd = torch.cat([r.q, r.qd], dim=1).numpy().astype(np.float32)
        np.testing.assert_array_equal(state[rows], q_qd)


def test_promp_fitted_back_from_lerobot_reproduces_the_generating_mean(run, recipe):
    from torchpromp.io.lerobot import fit_promp_from_lerobot

    out, _ = run
    rec = read_recording(out / "trajectories.mcap")
    feasible = [r for r in rec.trajectories if r.info["feasible"]]
    p = fit_promp_from_lerobot(out / "lerobot", basis=recipe.basis(), key="observation.state",
                               dofs=slice(0, recipe.n_dof))
    t = torch.linspace(0, float(p.duration), recipe.n_frames, dtype=torch.float64)
    fitted = p.mean_trajectory(t)
    empirical = torch.stack([r.q for r in feasible]).mean(0)
    # the fit is ridge least squares on float32 states: close to the empirical mean
    assert (fitted - empirical).abs().max() < 5e-3


def test_same_seed_gives_byte_identical_mcap(run, tmp_path):
    """A fresh process (as a user reruns the command) writes the same bytes."""
    again = tmp_path / "again"
    code = (
        "from torchpromp.jobs.generate import generate; "
        "from torchpromp.jobs.recipe import load_recipe; "
        f"r = load_recipe({str(DATASETS / 'planar_2dof.toml')!r}).with_overrides("
        "n_trajectories=8, shard_size=4, n_samples=200); "
        f"generate(r, {str(again)!r}, progress=False, plots=False)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                   env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert (again / "trajectories.mcap").read_bytes() == (run[0] / "trajectories.mcap").read_bytes()


def test_refuses_non_empty_out_and_resumes_an_interrupted_run(run, recipe, tmp_path):
    out = tmp_path / "resume"
    generate(recipe, out, progress=False, plots=False)
    reference = tmp_path / "reference.mcap"
    reference.write_bytes((out / "trajectories.mcap").read_bytes())
    with pytest.raises(FileExistsError, match="resume=True"):
        generate(recipe, out, progress=False, plots=False)
    # an interrupted run: the last shard never finished, the merge never happened
    (out / "shards" / "shard_0001" / "done.json").unlink()
    (out / "trajectories.mcap").unlink()
    generate(recipe, out, resume=True, progress=False, plots=False)
    # shard 0 is reused from disk, shard 1 redone from its own seed
    assert (out / "trajectories.mcap").read_bytes() == reference.read_bytes()


def test_bad_recipe_gets_a_clear_cli_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    text = (DATASETS / "planar_2dof.toml").read_text().replace("n_basis = 12", "n_basis = -3")
    bad.write_text(text)
    code = main(["generate", str(bad), "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2
    assert "n_basis" in capsys.readouterr().err


def test_the_bar_names_each_shard_stage_while_its_trajectories_are_not_done(recipe,
                                                                             tmp_path):
    # a shard's trajectories finish together (the stages are batched): until they do,
    # the in-process bar's description says which stage runs, then it is reset
    from torchpromp.jobs.export import export_shard_lerobot
    from torchpromp.jobs.model import build_model
    from torchpromp.jobs.parallel import ShardTask, run_task
    from torchpromp.jobs.shard import PROGRESS_DESC

    class Bar:
        def __init__(self):
            self.seen, self.n, self.at, self.postfix = [], 0, [], ""

        def set_description_str(self, text):
            if not self.seen or self.seen[-1] != text:
                self.seen.append(text)
                self.at.append(self.n)

        def update(self, k):
            assert k >= 0
            self.n += k

        def set_postfix(self, **counts):
            self.postfix = ", ".join(f"{k}={v}" for k, v in counts.items())
            self.counted_at = self.n

    small = recipe.with_overrides(n_trajectories=3, shard_size=3)
    bar = Bar()
    run_task(build_model(small), ShardTask(0, 3, 5, tmp_path / "s"), progress=bar,
             shard_export=export_shard_lerobot)
    stages = ["sampling the contexts", "conditioning", "avoiding the obstacles",
              "checking the frames", "recording"]
    assert bar.seen == [f"shard 0: {s}" for s in stages] + [PROGRESS_DESC, "shard 0: exporting",
                                                          PROGRESS_DESC]
    assert bar.n == 3
    # the bar moves with the stages (before any trajectory is recorded), and the
    # shard's solved and unsolved counts are shown once its checks are done
    assert bar.at[:5] == sorted(bar.at[:5]) and bar.at[4] >= 2
    solved, unsolved = (int(x.split("=")[1]) for x in bar.postfix.split(", "))
    assert solved + unsolved == 3 and bar.seen.index("shard 0: recording") == 4


def _data_fields(summary_path: Path) -> str:
    """summary.json without the fields that say how the run went, as text."""
    from torchpromp.jobs.generate import SUMMARY_RUN_FIELDS

    data = json.loads(summary_path.read_text())
    assert set(SUMMARY_RUN_FIELDS) <= data.keys()
    return json.dumps({k: v for k, v in data.items() if k not in SUMMARY_RUN_FIELDS}, indent=2)


def test_the_summary_is_in_trajectory_order_whatever_order_the_shards_finish_in(
        run, recipe, tmp_path, monkeypatch):
    """Shards that finish last-first (as workers may) give the same summary, its margins
    in the recording's trajectory order."""
    from torchpromp.jobs import generate as gen_mod

    make = gen_mod.make_executor

    class LastFirst:  # runs every shard in this process, reports them last first
        def __init__(self, executor):
            self.executor, self.name, self.workers = executor, "processes", 2

        def __enter__(self):
            self.executor.__enter__()
            return self

        def __exit__(self, *exc):
            return self.executor.__exit__(*exc)

        def imap(self, tasks, progress=None):
            return reversed(list(self.executor.imap(tasks, progress)))

    monkeypatch.setattr(gen_mod, "make_executor", lambda *a, **k: LastFirst(make(*a, **k)))
    out = tmp_path / "run"
    generate(recipe, out, progress=False)
    assert _data_fields(out / "summary.json") == _data_fields(run[0] / "summary.json")
    margins = [r.info["min_margin"] for r in read_recording(out / "trajectories.mcap").trajectories]
    assert json.loads((out / "summary.json").read_text())["min_margin"] == margins
    assert len(set(margins)) == len(margins) == 8  # so that the order is visible

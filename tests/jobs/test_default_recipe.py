"""The default recipe end to end at small n: the plane primitive lifted to the WAM; every
solved trajectory's whole arm clear of the bottles at every frame and its flange in the
plane (recomputed here by forward kinematics); LeRobot states equal the MCAP joints."""

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import load_run

from torchpromp.io import read_recording
from torchpromp.jobs.generate import DEFAULT_RECIPE, generate
from torchpromp.jobs.model import build_model
from torchpromp.jobs.recipe import load_recipe
from torchpromp.robots.clearance import obstacle_distance


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("default") / "run"
    recipe = load_recipe(DEFAULT_RECIPE).with_overrides(n_trajectories=6, seed=11,
                                                        shard_size=6)
    summary = generate(recipe, out, progress=False, plots=True)
    return out, summary, recipe


def test_recording_keeps_plane_primitive_joints_and_context(run):
    out, summary, recipe = run
    rec = read_recording(out / "trajectories.mcap")
    assert len(rec) == 6 == len(summary["min_margin"])
    for r in rec.trajectories:
        assert r.q.shape == (recipe.n_frames, 7)
        assert r.context["plane_path"].shape == (recipe.n_frames, 2)
        assert r.weights.shape == (2 * recipe.n_basis,)  # the plane primitive's weights
        assert recipe.xi[0] <= float(r.context["xi"][0]) <= recipe.xi[1]
        if not r.info["feasible"]:
            assert r.status not in ("solved", "clear")
    assert (out / "plots" / "trajectories.png").is_file()


def test_solved_trajectories_are_clear_and_in_the_plane(run):
    out, summary, recipe = run
    model = build_model(recipe)
    o, h = recipe.obstacles, recipe.task_space.height
    rec = read_recording(out / "trajectories.mcap")
    for r, m in zip(rec.trajectories, summary["min_margin"], strict=True):
        pts = model.kin.points(r.q, model.arm_points)
        obs3 = torch.cat([r.obstacles, torch.full_like(r.obstacles[:, :1], h)], -1)
        d = obstacle_distance(pts, obs3, r.obstacle_radii, o.shape, o.bottom, o.top)
        margin = float((d - model.arm_radii[:, None] - o.clearance).min())
        assert margin == pytest.approx(m, abs=1e-9)  # summary.json reports this geometry
        if r.info["feasible"]:
            assert margin >= -1e-6
            flange = model.kin.flange_position(r.q)
            assert float((flange[:, 2] - h).abs().max()) <= 0.01
            torch.testing.assert_close(flange[:, :2], r.context["plane_path"], rtol=0,
                                       atol=1e-3)


def test_lerobot_states_equal_the_mcap_joint_states(run):
    out, summary, recipe = run
    ds, cols, solved = load_run(Path(out))
    assert ds.meta.total_episodes == summary["n_feasible"]
    ep, state = cols["episode_index"], cols["observation.state"]
    env = cols["observation.environment_state"]
    for e, r in enumerate(solved):
        np.testing.assert_array_equal(state[ep == e][:, :7], r.q.numpy().astype(np.float32))
        assert env.shape[1] == recipe.env_dim  # targets, bottles, radii, xi


@pytest.mark.parametrize("retries", ["all", "other side only"])
def test_the_issue_check_seed_11_solves_every_reach(tmp_path, monkeypatch, retries):
    # `torchpromp generate --n 40 --seed 11` is one shard of 40. Its reach 23, lifted with
    # the default posture weight and then from the elbow's other side, keeps the forearm
    # about 1 mm inside a bottle's clearance near t = 7 s; the stiff-posture retry clears it
    from torchpromp.jobs import shard as shard_mod
    from torchpromp.jobs.generate import _prepare

    if retries != "all":
        monkeypatch.setattr(shard_mod, "RETRIES", shard_mod.RETRIES[:1])
    recipe = load_recipe(DEFAULT_RECIPE).with_overrides(n_trajectories=40, seed=11)
    model, seeds, sizes = _prepare(recipe)
    assert sizes == [40]
    res = shard_mod.run_shard(model, 0, 40, seeds[0], tmp_path)
    if retries == "all":
        assert res.status == {"solved": 40} and min(res.min_margin) >= -1e-6
        # no joint swings faster than 1.5 rad/s (lift_plane's max_swing; without it
        # three of these reaches pass 2 rad/s)
        for r in read_recording(tmp_path / "trajectories.mcap").trajectories:
            assert float(r.q.diff(dim=0).abs().max()) * recipe.fps < 1.5
    else:
        assert res.status == {"solved": 39, "clearance_violated": 1}
        assert -5e-3 < res.min_margin[23] < -1e-6

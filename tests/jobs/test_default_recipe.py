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


def test_the_data_is_what_a_user_checks_first(run):
    """Issue checks, recomputed from the recording by forward kinematics: two distinct
    bottles, the start exact and one start posture per branch, rest at both ends, the
    joints within the WAM's speed and acceleration limits, the branch and swivel
    recorded."""
    from torchpromp.robots import WAM7_ACCELERATION_LIMITS, WAM7_VELOCITY_LIMITS
    from torchpromp.robots.wam_ik import wam7_swivel

    out, _, recipe = run
    model = build_model(recipe)
    start = torch.tensor([*recipe.start.centre, recipe.task_space.height], dtype=torch.float64)
    rec = read_recording(out / "trajectories.mcap")
    first = {}
    for r in rec.trajectories:
        c, rad = r.obstacles, r.obstacle_radii
        gap = float((c[0] - c[1]).norm() - rad[0] - rad[1])
        assert gap >= recipe.obstacles.min_gap
        if not r.info["feasible"]:
            continue
        assert float((model.kin.flange_position(r.q[0]) - start).norm()) < 1e-9
        b = int(r.context["branch"])
        first.setdefault(b, r.q[0])
        torch.testing.assert_close(r.q[0], first[b], rtol=0, atol=1e-12)
        assert float(r.qd[[0, -1]].abs().max()) <= 0.01
        qdd = torch.gradient(r.qd, spacing=1.0 / recipe.fps, dim=0, edge_order=2)[0]
        assert bool((r.qd.abs() <= torch.tensor(WAM7_VELOCITY_LIMITS)).all())
        assert bool((qdd.abs() <= torch.tensor(WAM7_ACCELERATION_LIMITS)).all())
        # the recorded swivel is the joints' own
        psi, _ = wam7_swivel(r.q)
        torch.testing.assert_close(psi, r.context["swivel"], rtol=0, atol=1e-9)
        assert r.info["max_joint_speed"] == pytest.approx(float(r.qd.abs().max()))


def test_a_recipe_whose_bottles_cannot_keep_their_gap_is_refused(tmp_path):
    from torchpromp.jobs.recipe import RecipeError

    text = Path(DEFAULT_RECIPE).read_text(encoding="utf-8").replace(
        "min_gap = 0.02", "min_gap = 0.5")
    path = tmp_path / "tight.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(RecipeError, match=r"obstacles\.min_gap"):
        load_recipe(path)


def test_scenes_keep_the_gap_and_depend_on_the_seed_alone():
    recipe = load_recipe(DEFAULT_RECIPE)
    o = recipe.obstacles
    c1, r1 = o.sample(500, torch.Generator().manual_seed(5))
    c2, r2 = o.sample(500, torch.Generator().manual_seed(5))
    assert torch.equal(c1, c2) and torch.equal(r1, r2)
    gap = (c1[:, 0] - c1[:, 1]).norm(dim=-1) - r1.sum(-1)
    assert float(gap.min()) >= o.min_gap
    lo, hi = torch.tensor(o.centre.low), torch.tensor(o.centre.high)
    assert bool(((c1 >= lo) & (c1 <= hi)).all())

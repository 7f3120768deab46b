"""Recipes: the shipped ones load and make sense; every kind of bad recipe fails
with a RecipeError that names the key; sampling helpers stay in their ranges."""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from torchpromp.jobs.model import recipe_prior, sample_targets
from torchpromp.jobs.recipe import Box, Recipe, RecipeError, load_recipe
from torchpromp.prior import min_jerk

F64 = torch.float64
DATASETS = Path(__file__).resolve().parents[2] / "datasets"
WAM = DATASETS / "wam_reach_joint.toml"  # the joint-space WAM recipe
WAM_PLANE = DATASETS / "wam_reach.toml"  # the default: the plane, lifted to the arm
PLANAR = DATASETS / "planar_2dof.toml"


# ---------------------------------------------------------- a tiny TOML writer
def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return repr(v)


def to_toml(data: dict) -> str:
    """Scalars, tables and arrays of tables: enough for recipes (tests only)."""
    lines = [f"{k} = {_value(v)}" for k, v in data.items()
             if not isinstance(v, dict) and not (isinstance(v, list) and v and
                                                 isinstance(v[0], dict))]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += [f"[{k}]", *(f"{kk} = {_value(vv)}" for kk, vv in v.items())]
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines += [f"[[{k}]]", *(f"{kk} = {_value(vv)}" for kk, vv in item.items())]
    return "\n".join(lines) + "\n"


def _raw(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def _set(data: dict, dotted: str, value) -> dict:
    """A copy of ``data`` with ``a.b`` (or ``a[0].b``) set; value ``...`` deletes."""
    out = copy.deepcopy(data)
    *parents, leaf = dotted.split(".")
    node = out
    for p in parents:
        if p.endswith("]"):
            name, idx = p[:-1].split("[")
            node = node[name][int(idx)]
        else:
            node = node.setdefault(p, {})
    if value is ...:
        del node[leaf]
    else:
        node[leaf] = value
    return out


# ------------------------------------------------------------ shipped recipes
def test_shipped_wam_recipe_is_the_papers_horizontal_reach():
    r = load_recipe(WAM)
    assert isinstance(r, Recipe) and r.name == "wam_reach_joint"
    assert (r.robot, r.space, r.targets) == ("wam7", "joint", "task")
    assert r.n_dof == 7 and r.point_dim == 2 and r.n_dof * r.n_basis == 140
    assert r.start.is_fixed and not r.goal.is_fixed
    # the variable end point is the context, at the end of the movement
    assert r.explore_t == (r.duration,) and r.explore[0].box == r.goal
    assert r.obstacles.count == 2 and r.obstacle_dim == 3
    assert r.obstacles.metric == (1.0, 1.0, 0.0)  # horizontal distance: cylinders
    lo, hi = r.obstacles.radius
    assert 0.02 <= lo <= hi <= 0.05  # bottle-sized
    assert r.task_space is not None and len(r.task_space.q_home) == 7
    assert r.n_frames == round(r.duration * r.fps) + 1
    assert r.env_dim == len(r.env_names()) == 2 + 2 * 3 + 2
    assert r.obstacles.shape == "cylinder" and r.obstacles.whole_arm


def test_default_recipe_is_the_papers_planar_reach_with_bottles():
    r = load_recipe(WAM_PLANE)
    assert (r.robot, r.space, r.n_dof, r.state_dim, r.lifted) == ("wam7", "task", 2, 7, True)
    assert r.explore_t == (r.duration,) and r.explore[0].box == r.goal
    o = r.obstacles
    assert (o.count, o.shape, o.bottom, o.top) == (2, "cylinder", -0.05, 0.10)
    assert o.metric_norm == "euclidean" and o.whole_arm and r.obstacle_dim == 2
    assert r.prior == "min_jerk" and r.prior_goal_std == r.goal.std
    assert r.xi[0] < r.xi[1] <= 1.0  # xi is part of every trajectory's context
    assert r.env_names()[-1] == "xi0"


def test_shipped_planar_recipe_is_the_fig4_setting():
    r = load_recipe(str(PLANAR))
    assert (r.robot, r.n_dof, r.n_basis) == ("planar2", 2, 12)
    assert r.start.low == (0.0, 0.0) and r.goal.low == (0.4, 0.4)
    assert [p.t for p in r.fixed_points] == [0.5] and r.fixed_points[0].y is None
    assert (r.n_samples, r.sigma_lambda, r.degree, r.combine) == (500, 0.2, 3, "product")
    assert r.obstacles.clearance == 0.15 and r.obstacles.mahalanobis == 1.0
    assert r.obstacles.metric == (1.0, 1.0)


def test_recipe_loads_the_same_from_path_string_and_text():
    text = PLANAR.read_text()
    a, b, c = load_recipe(PLANAR), load_recipe(str(PLANAR)), load_recipe(text)
    assert a == b == c and a.source == text
    json.dumps(a.to_dict())  # plain data, for summary.json


def test_planar_prior_is_algorithm_2_through_the_fixed_point():
    r = load_recipe(PLANAR)
    prior = recipe_prior(r)
    t = torch.tensor([0.0, 0.5, 1.0], dtype=F64)
    path = min_jerk(r.start.low, r.goal.low, t, r.duration)
    mean, cov = prior.marginals(t, noise=False)
    torch.testing.assert_close(mean[1], path[1], rtol=0, atol=1e-3)
    # the fixed point is tight (lam = 1e-2), the free end is not
    assert float(cov[1].diagonal().max()) < 1e-2 * float(cov[2].diagonal().min())


def test_wam_prior_needs_joint_space_endpoints():
    r = load_recipe(WAM)
    with pytest.raises(ValueError, match="y0 and yT"):
        recipe_prior(r)
    q0 = torch.tensor(r.task_space.q_home, dtype=F64)
    prior = recipe_prior(r, y0=q0, yT=q0 + 0.1)
    assert prior.n_dof == 7 and prior.n_weights == 140
    start = prior.mean_trajectory(torch.zeros(1, dtype=F64))[0]
    torch.testing.assert_close(start, q0, rtol=0, atol=1e-3)


def test_frame_times_are_exactly_k_over_fps():
    r = load_recipe(WAM)
    t = r.times()
    assert t.shape == (r.n_frames,) and float(t[-1]) == r.duration
    assert torch.equal(t, torch.arange(r.n_frames, dtype=F64) / r.fps)


# ---------------------------------------------------------------- bad recipes
BAD = [
    # (recipe, dotted key, value or ... to delete, text the message must contain)
    (PLANAR, "colour", "red", "colour: unknown key"),
    (PLANAR, "obstacles.radious", 0.1, "obstacles.radious: unknown key"),
    (PLANAR, "primitive.fps", 20.5, "primitive.fps: expected an integer"),
    (PLANAR, "primitive.fps", "20", "primitive.fps: expected an integer"),
    (PLANAR, "primitive.n_basis", True, "primitive.n_basis: expected an integer"),
    (PLANAR, "primitive.n_basis", 1, "primitive.n_basis: expected an integer >= 2"),
    (PLANAR, "primitive.duration", -1.0, "primitive.duration: expected a number > 0"),
    (PLANAR, "primitive.duration", 1.005, "primitive.duration: duration * fps must be a whole"),
    (PLANAR, "primitive.prior_var", ..., "primitive.prior_var: required key is missing"),
    (PLANAR, "primitive.space", "joint", "primitive.space: 'joint' needs robot = 'wam7'"),
    (PLANAR, "robot", "ur5", "robot: expected one of"),
    (PLANAR, "name", 3, "name: expected a non-empty string"),
    (PLANAR, "start", ..., "start: required table [start] is missing"),
    (PLANAR, "start.value", [0.0, 0.0, 0.0], "start: robot 'planar2'"),
    (PLANAR, "goal.value", [0.4], "goal: expected 2 values like start"),
    (PLANAR, "goal.value", ["a", "b"], "goal.value: expected a non-empty list of numbers"),
    (PLANAR, "goal.low", [0.5, 0.5], "goal: give either value or low/high"),
    (PLANAR, "fixed_points[0].t", 2.0, "fixed_points[0].t: expected a time in [0, duration"),
    (PLANAR, "fixed_points[0].y", "straight", "fixed_points[0].y: expected 'min_jerk'"),
    (PLANAR, "exploration[0].context", "uniform", "exploration[0].context: expected one of"),
    (PLANAR, "exploration[0].context", "box", "exploration[0]: context = 'box' needs low"),
    (PLANAR, "exploration[0].low", [0.0, 0.0], "exploration[0]: low/high are only for"),
    (PLANAR, "exploration", ..., "exploration: expected at least one"),
    (PLANAR, "contextual.combine", "sum", "contextual.combine: expected one of"),
    (PLANAR, "contextual.sigma_lambda", -0.1, "contextual.sigma_lambda: expected a number >= 0"),
    (PLANAR, "contextual.degree", 0, "contextual.degree: expected an integer >= 1"),
    (PLANAR, "contextual.intercept", "yes", "contextual.intercept: expected true or false"),
    (PLANAR, "obstacles.metric", [1.0], "obstacles.metric: expected 2 numbers"),
    (PLANAR, "obstacles.metric", [0.0, 0.0], "obstacles.metric: expected 2 numbers >= 0, not"),
    (PLANAR, "obstacles.mahalanobis", 0.0, "obstacles.mahalanobis: expected a number > 0"),
    (PLANAR, "obstacles.mahalanobis", "off", "or 'none', got 'off'"),
    (PLANAR, "obstacles.mode", "magic", "obstacles.mode: expected one of"),
    (PLANAR, "obstacles.radius", [0.04, 0.03], "obstacles.radius: expected a number >= 0 or"),
    (PLANAR, "obstacles.clearance", ..., "obstacles.clearance: required key is missing"),
    (PLANAR, "obstacles.high", [0.1, 0.3], "obstacles.low: expected low <= high"),
    (PLANAR, "output.n_trajectories", 0, "output.n_trajectories: expected an integer >= 1"),
    (PLANAR, "output.seed", -1, "output.seed: expected an integer >= 0"),
    (PLANAR, "task_space.height", 0.2, "task_space: only for robot = 'wam7'"),
    (WAM, "task_space", ..., "task_space: required for robot = 'wam7'"),
    (WAM, "task_space.q_home", [0.0] * 6, "task_space.q_home: expected 7 numbers"),
    (WAM, "task_space.plane", "xz", "task_space.plane: expected one of"),
    (WAM, "obstacles.low", [0.45, -0.06], "obstacles.low: expected 3 numbers"),
    (WAM, "primitive.targets", "elsewhere", "primitive.targets: expected one of"),
]


@pytest.mark.parametrize("path,key,value,message", BAD,
                         ids=[f"{p.stem}:{k}={v!r}" for p, k, v, _ in BAD])
def test_bad_recipe_fails_naming_the_key(path, key, value, message):
    text = to_toml(_set(_raw(path), key, value))
    with pytest.raises(RecipeError) as info:
        load_recipe(text)
    assert message in str(info.value)
    assert isinstance(info.value, ValueError)


def test_a_range_end_and_an_exploration_point_at_the_same_time_conflict():
    data = _set(_raw(WAM), "exploration", [{"t": 8.0, "context": "box",
                                            "low": [0.6, 0.0], "high": [0.7, 0.1]}])
    with pytest.raises(RecipeError, match=r"goal: a range makes the goal a context"):
        load_recipe(to_toml(data))


def test_prior_contexts_need_points_in_the_primitives_space():
    data = _set(_raw(WAM), "exploration", [{"t": 4.0, "context": "prior"}])
    with pytest.raises(RecipeError, match=r"exploration\[0\]\.context: the prior's targets"):
        load_recipe(to_toml(data))


def test_unknown_key_message_lists_the_allowed_keys():
    with pytest.raises(RecipeError, match=r"allowed keys are \[.*'mahalanobis'"):
        load_recipe(to_toml(_set(_raw(PLANAR), "obstacles.mahalonobis", 1.0)))


def test_invalid_toml_and_missing_file_are_recipe_errors(tmp_path):
    with pytest.raises(RecipeError, match="not valid TOML"):
        load_recipe("name = \n[primitive")
    with pytest.raises(RecipeError, match="cannot read recipe"):
        load_recipe(tmp_path / "missing.toml")


def test_overrides_are_checked_again():
    r = load_recipe(PLANAR)
    r2 = r.with_overrides(n_trajectories=7, seed=3)
    assert (r2.n_trajectories, r2.seed, r2.n_basis) == (7, 3, r.n_basis)
    with pytest.raises(RecipeError, match=r"output\.n_trajectories"):
        r.with_overrides(n_trajectories=0)
    with pytest.raises(RecipeError, match=r"output\.seed"):
        r.with_overrides(seed=-5)


# ----------------------------------------------------------- derived helpers
@given(n=st.integers(1, 5000), shard=st.integers(1, 700), seed=st.integers(0, 2**40))
def test_shards_cover_the_trajectories_with_independent_seeds(n, shard, seed):
    r = load_recipe(PLANAR).with_overrides(n_trajectories=n, seed=seed, shard_size=shard)
    sizes = r.shard_sizes()
    assert sum(sizes) == n and len(sizes) == r.n_shards == math.ceil(n / shard)
    assert all(1 <= s <= shard for s in sizes)
    seeds = r.shard_seeds()
    assert len(seeds) == len(sizes) and len(set(seeds)) == len(seeds)
    assert seeds == r.shard_seeds()  # a function of the seed only
    if n > shard:  # the first shard's seed does not depend on n
        assert seeds[0] == r.with_overrides(n_trajectories=shard).shard_seeds()[0]


@given(low=st.lists(st.floats(-5, 5), min_size=1, max_size=4),
       width=st.lists(st.floats(0, 3), min_size=4, max_size=4), seed=st.integers(0, 2**30))
def test_box_samples_stay_in_the_box(low, width, seed):
    high = tuple(a + w for a, w in zip(low, width, strict=False))
    box = Box(tuple(low), high)
    x = box.sample(257, torch.Generator().manual_seed(seed))
    assert x.shape == (257, len(low)) and x.dtype == F64
    lo, hi = torch.tensor(box.low, dtype=F64), torch.tensor(box.high, dtype=F64)
    assert bool(((x >= lo) & (x <= hi)).all())


def test_obstacle_and_target_samples_follow_the_recipe():
    r = load_recipe(WAM)
    g = torch.Generator().manual_seed(0)
    centres, radii = r.obstacles.sample(500, g)
    assert centres.shape == (500, 2, 3) and radii.shape == (500, 2)
    lo = torch.tensor(r.obstacles.centre.low, dtype=F64)
    hi = torch.tensor(r.obstacles.centre.high, dtype=F64)
    assert bool(((centres >= lo) & (centres <= hi)).all())
    assert bool(((radii >= r.obstacles.radius[0]) & (radii <= r.obstacles.radius[1])).all())
    targets = sample_targets(r, 500, generator=g)
    assert targets.shape == (500, 1, 2)
    glo, ghi = torch.tensor(r.goal.low, dtype=F64), torch.tensor(r.goal.high, dtype=F64)
    assert bool(((targets >= glo) & (targets <= ghi)).all())


def test_prior_targets_follow_the_prior_marginal():
    """Algorithm 3's context distribution: N(Phi^T mu0, Phi^T Sigma0 Phi) at t_p."""
    r = load_recipe(PLANAR)
    prior = recipe_prior(r)
    y = sample_targets(r, 20000, prior, torch.Generator().manual_seed(1))
    assert y.shape == (20000, 1, 2)
    mean, cov = prior.marginals(torch.tensor(r.explore_t, dtype=F64), noise=False)
    se = (cov[0].diagonal() / y.shape[0]).sqrt()
    assert bool(((y[:, 0].mean(0) - mean[0]).abs() <= 5 * se).all())
    # sample covariance entries have standard error <= var * sqrt(2 / N)
    tol = 5 * float(cov[0].diagonal().max()) * math.sqrt(2 / y.shape[0])
    torch.testing.assert_close(torch.cov(y[:, 0].mT), cov[0], rtol=0, atol=tol)
    with pytest.raises(ValueError, match="needs the prior"):
        sample_targets(r, 3)

"""The declarative schema: documented in datasets/README.md, errors name the recipe file,
the model's limits are checked at load time; the min-jerk prior moves the whole reach."""

from pathlib import Path

import pytest
import torch

from torchpromp.jobs.model import min_jerk_shapes, recipe_prior
from torchpromp.jobs.recipe import SCHEMA, RecipeError, load_recipe, schema_markdown
from torchpromp.prior import min_jerk

F64 = torch.float64
DATASETS = Path(__file__).resolve().parents[2] / "datasets"


def test_readme_holds_the_generated_schema_table():
    readme = (DATASETS / "README.md").read_text()
    table = schema_markdown()
    assert table in readme, "regenerate: python -c 'from torchpromp.jobs.recipe import " \
                            "schema_markdown; print(schema_markdown())'"
    for keys in SCHEMA.values():
        for k in keys:
            assert k.doc, f"{k.name} has no doc"


def test_errors_name_the_recipe_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((DATASETS / "planar_2dof.toml").read_text().replace("fps = 100",
                                                                       "fps = 0"))
    with pytest.raises(RecipeError, match=r"primitive\.fps: expected an integer >= 1, got 0 "
                                          r"\(recipe file .*bad\.toml\)"):
        load_recipe(bad)


def test_model_limits_are_checked_when_loading():
    r = load_recipe(DATASETS / "planar_2dof.toml")
    with pytest.raises(RecipeError, match=r"contextual\.n_samples: expected an integer >= 6"):
        r.with_overrides(n_samples=5)  # P * degree * d = 1 * 3 * 2 features
    text = (DATASETS / "planar_2dof.toml").read_text()
    with pytest.raises(RecipeError, match=r"primitive\.n_basis: expected an integer <= 100"):
        load_recipe(text.replace("n_basis = 12", "n_basis = 500"))
    with pytest.raises(RecipeError, match=r"obstacles\.top: a cylinder needs bottom < top"):
        load_recipe(text.replace('mode = "trajectory"', 'mode = "trajectory"\nshape = '
                                 '"cylinder"'))
    with pytest.raises(RecipeError, match=r"contextual\.xi: expected a number > 0 and <= 1"):
        load_recipe(text.replace('combine = "product"', 'combine = "product"\nxi = [0.0, 1.0]'))


def test_min_jerk_shapes_goal_row_and_via_point():
    t = torch.linspace(0, 2.0, 201, dtype=F64)
    h = min_jerk_shapes(t, 2.0, (1.0,))
    torch.testing.assert_close(h[0], min_jerk(torch.zeros(1, dtype=F64),
                                              torch.ones(1, dtype=F64), t, 2.0)[:, 0])
    assert float(h[1, 100]) == pytest.approx(1.0) and float(h[1, [0, -1]].abs().max()) < 1e-12
    assert float(h[1].max()) == pytest.approx(1.0, abs=1e-9)  # a bump peaking at the via-point


def test_min_jerk_prior_conditioned_on_a_new_goal_is_the_min_jerk_reach_to_it():
    r = load_recipe(DATASETS / "wam_reach.toml")
    t = r.times()
    new_goal = torch.tensor([0.74, 0.09], dtype=F64)
    reach = min_jerk(torch.tensor(r.start.centre, dtype=F64), new_goal, t, r.duration)
    err = {}
    for kind in ("min_jerk", "isotropic"):
        prior = recipe_prior(r.with_overrides(prior=kind))
        post = prior.condition(new_goal[None], t=torch.tensor([r.duration], dtype=F64))
        err[kind] = float((post.mean_trajectory(t) - reach).norm(dim=-1).max())
    assert err["min_jerk"] < 0.015  # the whole reach follows the new end point (K I blurs it)
    assert err["isotropic"] > 3 * err["min_jerk"]  # K I alone bends only the end

"""The SCP's first start can run off along the covariance's near-null directions where a
mean runs through an obstacle: a feasible but absurd answer (a loop of metres round
the bottles at several m/s). Such an answer is retried from the other starts. The rows
between two overlapping clearances (scp_overlap) removed the cases of this shard, so
the test makes them with the SCP's plain radial rows."""

import importlib

import pytest
import torch

from torchpromp.jobs.generate import DEFAULT_RECIPE, _prepare
from torchpromp.jobs.model import F64, _targets_to_primitive, pin_ends, sample_targets
from torchpromp.jobs.recipe import load_recipe
from torchpromp.promp import ProMP

scp = importlib.import_module("torchpromp.avoid.scp")


@pytest.fixture(scope="module")
def shard():
    """The default recipe's first 40 problems of `generate --n 40 --seed 11`."""
    from torchpromp.jobs import shard as shard_mod

    recipe = load_recipe(DEFAULT_RECIPE).with_overrides(n_trajectories=40, seed=11)
    model, seeds, _ = _prepare(recipe)
    gen = torch.Generator().manual_seed(seeds[0])
    targets = sample_targets(recipe, 40, prior=model.prior, generator=gen)
    obs, radii = recipe.obstacles.sample(40, gen)
    lo, hi = recipe.xi
    xi = lo + (hi - lo) * torch.rand(40, len(recipe.explore), dtype=F64, generator=gen)
    y = _targets_to_primitive(model, targets)
    with torch.no_grad():
        dist = pin_ends(model, ProMP(model.ctx.mean_of(y), model.ctx(y, xi).cov,
                                     model.prior.basis, model.prior.duration, validate=False))
    return shard_mod, model, dist, obs, radii, recipe.times(F64)


def _plane_speed(dist, weights, t):
    path = dist.trajectory(weights, t=t)
    return ((path.diff(dim=1).norm(dim=-1)) / (t[1] - t[0])).amax(-1)  # (n,) m/s


def test_wild_first_answers_are_retried_into_sane_reaches(shard, monkeypatch):
    shard_mod, model, dist, obs, radii, t = shard
    monkeypatch.setattr(scp, "_OVERLAP_ROWS", False)
    with torch.no_grad():
        monkeypatch.setattr(scp, "_WILD_U", float("inf"))  # the first start's answers
        w_first, _ = shard_mod._avoid(model, dist, obs, radii, t)
        monkeypatch.setattr(scp, "_WILD_U", 30.0)
        w, status = shard_mod._avoid(model, dist, obs, radii, t)
    wild = _plane_speed(dist, w_first, t) > 1.0
    assert int(wild.sum()) >= 1  # the case exists in this shard
    speed = _plane_speed(dist, w, t)
    assert float(speed.max()) < 0.5  # an 8 s reach of 40 cm: well under 0.5 m/s
    assert all(s == "SOLVED" for s in status)
    # sane answers are the same with or without the retry
    torch.testing.assert_close(w[~wild], w_first[~wild], rtol=0, atol=0)

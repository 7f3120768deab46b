"""The job's arguments as its callers give them: the default recipe, and ``--n`` /
``--seed`` (or ``n=`` / ``seed=``) applied to a recipe with errors in the caller's
spelling. Shared by the command line and :func:`~torchpromp.jobs.generate.generate`."""

from __future__ import annotations

from pathlib import Path

from .outdir import Names
from .recipe import Recipe, RecipeError

#: The main job's built-in default: the WAM reach recipe.
DEFAULT_RECIPE = Path(__file__).resolve().parents[2] / "datasets" / "wam_reach.toml"


def with_overrides(recipe: Recipe, n: int | None, seed: int | None, names: Names) -> Recipe:
    """``recipe`` with the job's ``n`` and ``seed``; a bad one is a :class:`RecipeError`
    naming the argument as the caller spells it (``--n``, ``n``), not the recipe key."""
    try:
        return recipe.with_overrides(n_trajectories=n, seed=seed)
    except RecipeError as exc:
        msg = str(exc)
        for value, key, name in ((n, "output.n_trajectories", names.n),
                                 (seed, "output.seed", names.seed)):
            if value is not None and msg.startswith(f"{key}:"):
                raise RecipeError(name + msg.removeprefix(key)) from None
        raise

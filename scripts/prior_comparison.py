"""The two priors of the default recipe side by side: how far a new end point reaches
back into the motion.

    python scripts/prior_comparison.py [--out prior_comparison.png] [--json FILE]

For the default recipe (datasets/wam_reach.toml) with ``prior = "isotropic"`` (the
paper's ``Sigma^0 = K I``) and ``prior = "min_jerk"`` (K I plus the covariance of
minimum-jerk reaches to perturbed end points), the prior is conditioned on 25 end
points spread over the goal range (hard, at t = duration), as Algorithm 3 and the job
do. The figure shows the conditioned mean paths in the plane and, per time, the
spread of the paths across end points (the goal's effect); the table prints it at
t = 2, 4, 6, 8 s with the distance to the minimum-jerk reach to each end point.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("prior_comparison.png"))
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--smoke", action="store_true",
                   help="for CI (tests/test_scripts.py); the default run takes seconds already")
    args = p.parse_args()
    torch.set_num_threads(1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchpromp.jobs.generate import DEFAULT_RECIPE
    from torchpromp.jobs.model import recipe_prior
    from torchpromp.jobs.recipe import load_recipe
    from torchpromp.prior import min_jerk

    recipe = load_recipe(DEFAULT_RECIPE)
    t = recipe.times()
    g = recipe.goal
    u = torch.linspace(0, 1, 5, dtype=torch.float64)
    lo, hi = torch.tensor(g.low, dtype=torch.float64), torch.tensor(g.high, dtype=torch.float64)
    goals = torch.stack(torch.meshgrid(lo[0] + (hi[0] - lo[0]) * u, lo[1] + (hi[1] - lo[1]) * u,
                                       indexing="ij"), -1).reshape(-1, 2)  # (25, 2)
    start = torch.tensor(recipe.start.centre, dtype=torch.float64)
    reach = torch.stack([min_jerk(start, gg, t, recipe.duration) for gg in goals])
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    rows, result = [], {}
    for k, (kind, color) in enumerate((("isotropic", "C3"), ("min_jerk", "C0"))):
        prior = recipe_prior(recipe.with_overrides(prior=kind))
        t_goal = torch.tensor([recipe.duration], dtype=torch.float64)
        post = prior.condition(goals[:, None, :], t=t_goal)  # batch of 25
        paths = post.mean_trajectory(t)  # (25, T, 2)
        spread = paths.std(0).norm(dim=-1)  # (T,) spread across end points
        err = (paths - reach).norm(dim=-1).amax(0)  # (T,) worst distance to min-jerk
        ax = axes[k]
        for path in paths:
            ax.plot(path[:, 0], path[:, 1], color=color, lw=0.8)
        ax.plot(goals[:, 0], goals[:, 1], "k.", ms=4)
        ax.set_title(f"prior = {kind!r}: mean paths to 25 end points", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        axes[2].plot(t, spread * 100, color=color, label=f"{kind}: spread across end points")
        axes[2].plot(t, err * 100, color=color, ls="--", label=f"{kind}: max distance to the "
                     "min-jerk reach")
        result[kind] = {f"t={s:g}": {"spread_cm": float(spread[round(s * recipe.fps)] * 100),
                                     "to_min_jerk_cm": float(err[round(s * recipe.fps)] * 100)}
                        for s in (2.0, 4.0, 6.0, 8.0)}
        rows.append((kind, result[kind]))
    ref = reach.std(0).norm(dim=-1)
    axes[2].plot(t, ref * 100, "k:", label="min-jerk reaches themselves")
    axes[2].set_xlabel("t (s)")
    axes[2].set_ylabel("cm")
    axes[2].set_title("the goal's effect over time", fontsize=9)
    axes[2].legend(fontsize=7)
    fig.suptitle("Conditioning the end point: Sigma^0 = K I against the min-jerk prior "
                 f"(K = {recipe.prior_var:g})")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"{'prior':10s} {'t (s)':>6s} {'spread (cm)':>12s} {'to min-jerk (cm)':>17s}")
    for kind, res in rows:
        for key, v in res.items():
            print(f"{kind:10s} {key[2:]:>6s} {v['spread_cm']:12.2f} {v['to_min_jerk_cm']:17.2f}")
    print(f"figure: {args.out}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

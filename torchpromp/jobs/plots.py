"""Plots of a generated run."""

from __future__ import annotations

from pathlib import Path

from ..io import read_recording
from .recipe import Recipe


def plot_run(mcap_path: Path, recipe: Recipe, out_dir: Path, max_lines: int = 40) -> list[Path]:
    """Top view of the paths with obstacles, and the primitive's DoF over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    out_dir.mkdir(parents=True, exist_ok=True)
    rec = read_recording(mcap_path)
    trajs = rec.trajectories[:max_lines]
    # dist_M <= D is an ellipse with semi-axes D / sqrt(v_i / ||v||) in the top view
    v = recipe.obstacles.metric or (1.0,) * max(recipe.obstacle_dim, 2)
    norm = sum(x * x for x in v) ** 0.5
    semi = None if min(v[:2]) <= 0 else [(x / norm) ** -0.5 for x in v[:2]]
    fig, (ax_top, ax_q) = plt.subplots(1, 2, figsize=(13, 5.5))
    for i, r in enumerate(trajs):
        path = r.ee_path if r.ee_path is not None else r.q
        ok = bool(r.info.get("feasible", True))
        color = f"C{i % 10}"
        ax_top.plot(path[:, 0], path[:, 1], color=color, lw=1.2 if ok else 0.8,
                    ls="-" if ok else ":")
        if r.obstacles is not None and i < 8:
            for c, rad in zip(r.obstacles, r.obstacle_radii, strict=True):
                ax_top.plot(float(c[0]), float(c[1]), "x", color=color, ms=7)
                if semi is not None:  # the required distance, in the recipe's metric
                    reach = float(rad) + recipe.obstacles.clearance
                    ax_top.add_patch(Ellipse((float(c[0]), float(c[1])), 2 * reach * semi[0],
                                             2 * reach * semi[1], fill=False, ls="--",
                                             color=color, alpha=0.6))
        ax_q.plot(r.t, r.q, color=color, lw=0.6, alpha=0.7)
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.set_xlabel("x (m)" if recipe.robot == "wam7" else "y_1")
    ax_top.set_ylabel("y (m)" if recipe.robot == "wam7" else "y_2")
    ax_top.set_title(f"{'flange paths' if recipe.robot == 'wam7' else 'paths'} "
                     f"(first {len(trajs)}; obstacles x and their required distance for "
                     "the first 8; dotted = infeasible)", fontsize=9)
    ax_q.set_xlabel("t (s)")
    ax_q.set_ylabel("q (rad)" if recipe.robot == "wam7" else "y")
    ax_q.set_title("primitive DoF over time", fontsize=9)
    fig.suptitle(f"torchpromp generate: {recipe.name} ({len(rec)} trajectories)")
    fig.tight_layout()
    path = out_dir / "trajectories.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]



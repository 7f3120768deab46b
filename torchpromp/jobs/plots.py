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
    from matplotlib.patches import Circle, Ellipse

    out_dir.mkdir(parents=True, exist_ok=True)
    rec = read_recording(mcap_path)
    trajs = rec.trajectories[:max_lines]
    # dist_M <= D is an ellipse with semi-axes D / sqrt(v_i / ||v||) in the top view
    v = recipe.obstacles.metric_weights() or (1.0,) * max(recipe.obstacle_dim, 2)
    semi = None if min(v[:2]) <= 0 else [x ** -0.5 for x in v[:2]]
    arm = _arm_skeleton(recipe) if recipe.robot == "wam7" else None
    fig, (ax_top, ax_q) = plt.subplots(1, 2, figsize=(13, 5.5))
    for i, r in enumerate(trajs):
        path = r.ee_path if r.ee_path is not None else r.q
        ok = bool(r.info.get("feasible", True))
        color = f"C{i % 10}"
        ax_top.plot(path[:, 0], path[:, 1], color=color if ok else "red", lw=1.2 if ok else 0.8,
                    ls="-" if ok else ":")
        if not ok:  # unsolved: marked at the end, with its status
            ax_top.plot(float(path[-1, 0]), float(path[-1, 1]), "rx", ms=9)
            ax_top.annotate(r.status, (float(path[-1, 0]), float(path[-1, 1])), fontsize=6,
                            color="red")
        if arm is not None and i < 3:  # a few arm poses along the trajectory, top view
            for k in range(0, r.q.shape[0], max(1, r.q.shape[0] // 4)):
                xyz = arm(r.q[k])
                ax_top.plot(xyz[:, 0], xyz[:, 1], "-o", color=color, lw=2.5, ms=3,
                            alpha=0.45)
        if r.obstacles is not None and i < 8:
            for c, rad in zip(r.obstacles, r.obstacle_radii, strict=True):
                ax_top.plot(float(c[0]), float(c[1]), "x", color=color, ms=7)
                if recipe.obstacles.shape == "cylinder":  # the bottle itself
                    ax_top.add_patch(Circle((float(c[0]), float(c[1])), float(rad),
                                            color=color, alpha=0.25))
                if semi is not None:  # the required distance, in the recipe's metric
                    reach = float(rad) + recipe.obstacles.clearance
                    ax_top.add_patch(Ellipse((float(c[0]), float(c[1])), 2 * reach * semi[0],
                                             2 * reach * semi[1], fill=False, ls="--",
                                             color=color, alpha=0.6))
        ax_q.plot(r.t, r.q, color=color, lw=0.6, alpha=0.7)
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.set_xlabel("x (m)" if recipe.robot == "wam7" else "y_1")
    ax_top.set_ylabel("y (m)" if recipe.robot == "wam7" else "y_2")
    what = "flange paths, arm poses of the first 3" if recipe.robot == "wam7" else "paths"
    ax_top.set_title(f"{what} (first {len(trajs)}); bottles x, discs, required distance "
                     "(first 8);\nred dotted = unsolved, with its status", fontsize=9)
    ax_q.set_xlabel("t (s)")
    ax_q.set_ylabel("q (rad)" if recipe.robot == "wam7" else "y")
    ax_q.set_title("joint trajectories (the plane primitive lifted by IK)" if recipe.lifted
                   else "primitive DoF over time", fontsize=9)
    fig.suptitle(f"torchpromp generate: {recipe.name} ({len(rec)} trajectories)")
    fig.tight_layout()
    path = out_dir / "trajectories.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]




def _arm_skeleton(recipe: Recipe):
    """``q (7,)`` -> shoulder, elbow, wrist, flange positions ``(4, 3)`` (top views)."""
    from ..robots import Kinematics, LinkPoints, wam7
    from ..robots.wam import WAM7_DH

    ts = recipe.task_space
    kin = Kinematics(wam7(base_offset=None if ts is None else list(ts.base_offset)))
    a3, d3, a4, d5 = WAM7_DH[2][0], WAM7_DH[2][2], WAM7_DH[3][0], WAM7_DH[4][2]
    pts = LinkPoints.at(("wam_link3", (0.0, 0.0, 0.0)), ("wam_link3", (a3, 0.0, d3)),
                        ("wam_link4", (a4, -d5, 0.0)), ("wam_flange", (0.0, 0.0, 0.0)))
    return lambda q: kin.points(q, pts).numpy()

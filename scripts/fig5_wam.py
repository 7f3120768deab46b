"""The paper's real-robot experiment (Colomé & Torras, Fig. 5), redone in simulation.

The Barrett WAM's flange follows a nominal straight line in a horizontal plane
with a fixed start and a variable end point; the end point is conditioned 10 cm
away; two bottle-sized obstacles next to the conditioned path are avoided. Done
twice:

1. as the paper did it: a 2-D (X, Y) task-space ProMP initialised without
   demonstrations (Algorithm 2, fixed point at t = 0), its end conditioned with
   the contextual model (Algorithm 3, exploration point at t = 8 s), and the
   obstacles avoided with Eq. 18 (paper mode) giving all priority to Y
   (metric ``v = (0, 1)``);
2. as a joint-space 7-DoF ProMP of the WAM: the nominal line is imposed on the
   flange by task-space conditioning, the start is a fixed joint configuration,
   the end is conditioned in task space, and the bottles (spheres) are kept at a
   clearance from the flange and from points along the links at every time step,
   with the joint limits respected (trajectory mode through forward kinematics).

Writes ``fig5_xy.png`` (X and Y components, like the paper's Fig. 5),
``fig5_3d.png`` (the arm's path and the obstacles) and ``fig5.json``.

    python scripts/fig5_wam.py --out OUTDIR [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

import torchpromp as tp
from torchpromp.avoid import AvoidResult, avoid
from torchpromp.contextual import ContextualProMP
from torchpromp.robots import wam7, wam7_link_points
from torchpromp.robots.kinematics import Kinematics
from torchpromp.robots.taskspace import avoid_task, condition_task, task_marginals

F64 = torch.float64

DURATION = 8.0  # s; the paper's exploration point is at t = 8
PLANE_Z = 0.05  # height of the horizontal plane above the shoulder, m
START = (0.35, -0.15)  # flange start (x, y), m
END = (0.70, -0.15)  # nominal end
END_SHIFT = 0.10  # the conditioned end point is 10 cm away (in +Y)
OBSTACLE_AT = (0.45, 0.70)  # obstacles beside the conditioned path at these fractions of T
OBSTACLE_SIDE = (0.03, -0.03)  # ... and this far off it in Y
CLEARANCE = 0.08  # bottle radius 3.5 cm + hand radius 4.5 cm, m
SEED_Q = (0.0, 0.9, 0.0, 1.7, 0.0, 0.55, 0.0)  # a comfortable configuration in front


@dataclass
class Scenario:
    """Everything both versions share, and the two conditioned ProMPs."""

    kin: Kinematics
    t: torch.Tensor  # (T,) plotting / constraint grid
    obstacles: torch.Tensor  # (2, 3) bottle centres (flange height)
    prior2: tp.ProMP  # 2-D task-space ProMP (Algorithm 2)
    cond2: tp.ProMP  # ... conditioned at t = 8 with the contextual model
    nominal7: tp.ProMP  # joint-space ProMP following the line
    cond7: tp.ProMP  # ... its end conditioned in task space
    timings: dict


def build_scenario(n_samples: int = 500, n_t: int = 40, seed: int = 0) -> Scenario:
    """The Fig. 5 set-up; ``n_samples`` synthetic samples for the contextual model."""
    timings = {}
    kin = Kinematics(wam7())
    t = torch.linspace(0, DURATION, n_t, dtype=F64)
    start = torch.tensor(START, dtype=F64)
    end = torch.tensor(END, dtype=F64)
    new_end = end + torch.tensor([0.0, END_SHIFT], dtype=F64)

    # 1. the paper's 2-D task-space ProMP: Algorithm 2, then Algorithm 3
    basis2 = tp.GaussianBasis(12)
    prior2 = tp.from_endpoints(start, end, basis2, prior_var=0.01,
                                     fixed_t=[0.0], fixed_y=start[None], duration=DURATION)
    gen = torch.Generator().manual_seed(seed)
    tic = time.perf_counter()
    ctx = ContextualProMP.fit_synthetic(prior2, torch.tensor([DURATION], dtype=F64), degree=3,
                                        n_samples=n_samples, sigma_lambda=0.2, generator=gen)
    timings["contextual_fit_s"] = time.perf_counter() - tic
    tic = time.perf_counter()
    with torch.no_grad():  # K_w and Lambda are parameters; nothing is trained here
        cond2 = ctx(new_end.reshape(1, 2))
    timings["contextual_condition_s"] = time.perf_counter() - tic

    # obstacles beside the conditioned path
    x_obs = cond2.mean_trajectory(torch.tensor(OBSTACLE_AT, dtype=F64) * DURATION)  # (2, 2)
    x_obs = x_obs + torch.tensor([[0.0, OBSTACLE_SIDE[0]], [0.0, OBSTACLE_SIDE[1]]], dtype=F64)
    obstacles = torch.cat([x_obs, torch.full((2, 1), PLANE_Z, dtype=F64)], -1)

    # 2. the joint-space ProMP: a fixed start configuration (found by task-space
    # conditioning), the nominal 2-D mean imposed on the flange at 8 times, then the
    # end conditioned 10 cm away in task space
    tic = time.perf_counter()
    prior7 = tp.from_endpoints(torch.tensor(SEED_Q, dtype=F64),
                                     torch.tensor(SEED_Q, dtype=F64), tp.GaussianBasis(10),
                                     prior_var=0.2, duration=DURATION)
    t0 = torch.tensor([0.0], dtype=F64)
    start3 = torch.tensor([*START, PLANE_Z], dtype=F64)
    q_start = condition_task(prior7, kin, t0, start3[None]).promp.mean_trajectory(t0)
    fixed7 = prior7.condition(q_start, t=t0)
    tv = torch.linspace(0, DURATION, 9, dtype=F64)[1:]
    line = torch.cat([prior2.mean_trajectory(tv), torch.full((8, 1), PLANE_Z, dtype=F64)], -1)
    nominal7 = condition_task(fixed7, kin, tv, line,
                              cov=0.005**2 * torch.eye(3, dtype=F64).expand(8, 3, 3)).promp
    end3 = torch.tensor([*new_end.tolist(), PLANE_Z], dtype=F64)
    res = condition_task(nominal7, kin, torch.tensor([DURATION], dtype=F64), end3[None])
    timings["task_condition_end_s"] = time.perf_counter() - tic
    timings["task_condition_end_error_m"] = float(res.error.max())
    return Scenario(kin, t, obstacles, prior2, cond2, nominal7, res.promp, timings)


def avoid_paper_2d(sc: Scenario) -> AvoidResult:
    """The paper's way: Eq. 18 at the closest times, all priority on Y."""
    return avoid(sc.cond2, sc.obstacles[:, :2], CLEARANCE, metric=torch.tensor([0.0, 1.0],
                 dtype=F64), mode="paper")


def avoid_joint_space(sc: Scenario, tol: float = 1e-2) -> AvoidResult:
    """Joint-space WAM ProMP, bottles kept clear of the flange and the links.

    ``tol`` is the SCP's relative convergence tolerance: 1e-2 stops once the
    objective (the weight change) improves by less than 1 %; the clearance and the
    joint limits hold either way (the result's full-grid check)."""
    return avoid_task(sc.cond7, sc.kin, sc.obstacles, CLEARANCE, points=wam7_link_points(),
                      t=sc.t, tol=tol)


def _band(ax, t, mean, var, color, label, style="-"):
    sd = var.clamp_min(0).sqrt().numpy()
    ax.plot(t, mean, style, color=color, label=label, lw=1.6)
    ax.fill_between(t, mean - 2 * sd, mean + 2 * sd, color=color, alpha=0.15, lw=0)


def plot_xy(sc: Scenario, res2: AvoidResult, res7: AvoidResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = torch.linspace(0, DURATION, 200, dtype=F64)
    tn = t.numpy()
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    m0, v0 = sc.prior2.mean_trajectory(t), sc.prior2.variance_trajectory(t)
    m1, v1 = sc.cond2.mean_trajectory(t), sc.cond2.variance_trajectory(t)
    y2 = res2.trajectory(t)
    m7, c7 = task_marginals(sc.cond7, sc.kin, t)
    y7 = sc.kin.flange_position(sc.cond7.trajectory(torch.nan_to_num(res7.weights), t=t))
    t_star = res2.closest_time.reshape(-1).numpy() if res2.closest_time is not None else None
    for j, name in enumerate("XY"):
        ax = axes[j, 0]
        _band(ax, tn, m0[:, j].numpy(), v0[:, j], "black", "initial (fixed point t = 0)")
        _band(ax, tn, m1[:, j].numpy(), v1[:, j], "tab:blue", "conditioned at t = 8")
        ax.set_ylabel(f"{name} [m]")
        ax = axes[j, 1]
        _band(ax, tn, m1[:, j].numpy(), v1[:, j], "tab:blue", "2-D ProMP, conditioned")
        ax.plot(tn, y2[:, j].numpy(), "--", color="tab:green", lw=2,
                label=f"2-D, avoided (paper, v = (0, 1)): {res2.status_names()[0]}")
        _band(ax, tn, m7[:, j].numpy(), c7[:, j, j], "tab:purple",
              "7-DoF joint ProMP, conditioned (flange)", style=":")
        ax.plot(tn, y7[:, j].numpy(), "-.", color="tab:orange", lw=1.8,
                label=f"7-DoF, avoided (links + joint limits): {res7.status_names()[0]}")
        if j == 1 and t_star is not None:
            ax.plot(t_star, sc.obstacles[:, 1].numpy(), "o", color="red", ms=8,
                    label="obstacles (at the closest times)")
        ax.set_ylabel(f"{name} [m]")
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].set_title("Initial and conditioned trajectory (2-D task-space ProMP)")
    axes[0, 1].set_title("Conditioned and obstacle-avoiding trajectories")
    axes[0, 0].legend(fontsize=8, loc="best")
    axes[1, 1].legend(fontsize=7, loc="best")
    fig.suptitle("Fig. 5 in simulation: Barrett WAM, straight line with the end point "
                 "conditioned 10 cm away and two bottles")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_3d(sc: Scenario, res7: AvoidResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t = torch.linspace(0, DURATION, 200, dtype=F64)
    pts = wam7_link_points(1, 1, 1)  # shoulder, elbow, wrist, flange: the skeleton
    q_c = sc.cond7.mean_trajectory(t)
    q_a = sc.cond7.trajectory(torch.nan_to_num(res7.weights), t=t)
    x_c = sc.kin.flange_position(q_c).numpy()
    x_a = sc.kin.flange_position(q_a).numpy()
    fig = plt.figure(figsize=(10, 8))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*x_c.T, ":", color="tab:purple", lw=2, label="flange, conditioned mean")
    ax.plot(*x_a.T, "-", color="tab:orange", lw=2.5, label="flange, avoiding")
    for i in np.linspace(0, len(t) - 1, 9).round().astype(int):
        sk = sc.kin.points(q_a[i], pts).numpy()
        ax.plot(*sk.T, "-o", color="0.35", lw=1.2, ms=2.5, alpha=0.35 + 0.65 * i / len(t))
    # bottles: cylinders of radius 3.5 cm standing on a table 15 cm below the plane,
    # and the clearance spheres that were enforced
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
    th, zz = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(-0.15, 0.08, 2))
    for k, c in enumerate(sc.obstacles.numpy()):
        ax.plot_surface(c[0] + 0.035 * np.cos(th), c[1] + 0.035 * np.sin(th), c[2] + zz,
                        color="red", alpha=0.6, lw=0)
        ax.plot_wireframe(c[0] + CLEARANCE * np.cos(u) * np.sin(v),
                          c[1] + CLEARANCE * np.sin(u) * np.sin(v),
                          c[2] + CLEARANCE * np.cos(v), color="red", lw=0.3, alpha=0.35,
                          label="clearance sphere" if k == 0 else None)
    ax.scatter([0], [0], [0], color="black", s=30, label="shoulder (base frame)")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.set_zlabel("Z [m]")
    ax.set_xlim(-0.05, 0.85)
    ax.set_ylim(-0.45, 0.45)
    ax.set_zlim(-0.2, 0.7)
    ax.set_box_aspect((0.9, 0.9, 0.9))
    ax.view_init(elev=28, azim=-125)
    ax.set_title("Joint-space 7-DoF WAM ProMP avoiding two bottles (flange + links)\n"
                 "arm skeleton at 9 instants of the avoiding mean")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def summarise(sc: Scenario, res2: AvoidResult, res7: AvoidResult, lat2: float,
              lat7: float) -> dict:
    t = torch.linspace(0, DURATION, 400, dtype=F64)
    pts = wam7_link_points()
    q_a = sc.cond7.trajectory(torch.nan_to_num(res7.weights), t=t)
    dist = (sc.kin.points(q_a, pts)[:, :, None] - sc.obstacles).norm(dim=-1)
    q_m = sc.cond7.mean_trajectory(t)
    dist_m = (sc.kin.points(q_m, pts)[:, :, None] - sc.obstacles).norm(dim=-1)
    y2 = res2.trajectory(sc.t)
    return {
        "paper_2d": {
            "status": res2.status_names()[0], "feasible": bool(res2.feasible),
            "closest_time_s": res2.closest_time.reshape(-1).tolist(),
            "clearance_slack": float(res2.clearance),
            "max_y_change_m": float((y2[:, 1] - sc.cond2.mean_trajectory(sc.t)[:, 1])
                                    .abs().max()),
            "latency_s": lat2,
        },
        "joint_7dof": {
            "status": res7.status_names()[0], "feasible": bool(res7.feasible),
            "iterations": int(res7.iterations),
            "min_link_distance_mean_m": float(dist_m.min()),
            "min_link_distance_avoiding_m_400_steps": float(dist.min()),
            "clearance_m": CLEARANCE,
            "joint_limits_ok": bool(((q_a >= sc.kin.lower) & (q_a <= sc.kin.upper)).all()),
            "latency_s": lat7,
        },
        "obstacles": sc.obstacles.tolist(),
        "timings": sc.timings,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("fig5_out"))
    parser.add_argument("--quick", action="store_true", help="fewer synthetic samples")
    parser.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    parser.add_argument("--json", type=Path, default=None, help="also write the summary here")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    sc = build_scenario(n_samples=40 if args.smoke else 100 if args.quick else 500)
    tic = time.perf_counter()
    res2 = avoid_paper_2d(sc)
    lat2 = time.perf_counter() - tic
    tic = time.perf_counter()
    res7 = avoid_joint_space(sc)
    lat7 = time.perf_counter() - tic
    plot_xy(sc, res2, res7, args.out / "fig5_xy.png")
    plot_3d(sc, res7, args.out / "fig5_3d.png")
    summary = summarise(sc, res2, res7, lat2, lat7)
    text = json.dumps(summary, indent=2)
    (args.out / "fig5.json").write_text(text)
    if args.json is not None:
        args.json.write_text(text)
    print(text)
    print(f"wrote {args.out / 'fig5_xy.png'} and {args.out / 'fig5_3d.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

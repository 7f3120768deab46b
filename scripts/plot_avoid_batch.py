"""Figure: one batch of trajectory-mode problems (Fig. 4 ProMP, two obstacles each,
b = 3) solved by the batched SCP: the trajectories before (mean) and after
avoidance with their statuses, and the SCP's merit against iteration for solved
and for stalled problems.

Usage: python scripts/plot_avoid_batch.py [--out avoid_batch.png] [--n 24]
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from torchpromp.avoid import AvoidStatus, avoid
from torchpromp.jobs import fig4

F64 = torch.float64
COLORS = {"SOLVED": "tab:green", "CLEAR": "tab:blue", "INFEASIBLE": "tab:red",
          "LOCALLY_INFEASIBLE": "tab:orange", "NOT_CONVERGED": "tab:purple",
          "SOLVER_FAILED": "black"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="avoid_batch.png")
    ap.add_argument("--n", type=int, default=24)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--spread", type=float, default=0.05,
                    help="std of the obstacles' offsets from the mean path")
    ap.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    opt = ap.parse_args()
    if opt.smoke:
        opt.n = 4
    torch.set_num_threads(1)
    _, p, _ = fig4.build((0.005, 0.2), 0)
    gen = torch.Generator().manual_seed(opt.seed)
    ts = torch.rand(opt.n, 2, generator=gen, dtype=F64) * 0.6 + 0.2
    obs = p.mean_trajectory(ts.reshape(-1)).reshape(opt.n, 2, 2)
    obs = obs + opt.spread * torch.randn(opt.n, 2, 2, generator=gen, dtype=F64)
    radii = torch.tensor([0.06, 0.04], dtype=F64)
    t = torch.linspace(0, 1, 100, dtype=F64)
    res = avoid(p, obs, radii, mode="trajectory", t=t, mahalanobis=3.0)
    names = res.status_names()
    hist = res.info["merit_history"]  # (n, max_iter + 1), first start
    ym = p.mean_trajectory(t)
    ya = res.trajectory(t)

    fig, axes = plt.subplots(1, 3, figsize=(16, 5))
    for ax_i, (ax, title) in enumerate(zip(axes[:2], ["solved / clear", "not solved"],
                                           strict=True)):
        for i in range(opt.n):
            good = names[i] in ("SOLVED", "CLEAR")
            if good != (ax_i == 0):
                continue
            c = COLORS[names[i]]
            ax.plot(ym[:, 0], ym[:, 1], color="0.6", lw=0.8, zorder=1)
            if bool(res.feasible[i]):
                ax.plot(ya[i, :, 0], ya[i, :, 1], color=c, lw=1.2, zorder=2)
            for o in range(2):
                ax.add_patch(plt.Circle(obs[i, o].tolist(), float(radii[o]) * 2**0.25,
                                        fill=False, color=c, alpha=0.5, lw=0.8))
        ax.set_aspect("equal")
        ax.set_title(f"{title} (grey: the mean; circles: clearance)")
        ax.set_xlabel("y1")
        ax.set_ylabel("y2")
    for name, c in COLORS.items():
        k = names.count(name)
        if k:
            axes[0].plot([], [], color=c, label=f"{name} ({k})")
    axes[0].legend(loc="upper left", fontsize=8)
    ax = axes[2]
    for i in range(opt.n):
        h = hist[i][torch.isfinite(hist[i])]
        if h.numel() < 2:
            continue
        solved = int(res.status[i]) == AvoidStatus.SOLVED
        ax.semilogy(range(h.numel()), (h - h.min() + 1e-12).clamp_min(1e-12) if solved
                    else h, color=COLORS[names[i]], alpha=0.8, lw=1)
    ax.set_xlabel("SCP iteration (first start, from the mean)")
    ax.set_ylabel("merit (solved: minus its final value)")
    ax.set_title("merit vs iteration (first start; an unsolved start that ends\n"
                 "at an infeasible first subproblem has no curve)", fontsize=10)
    fig.suptitle(f"Batched SCP, {opt.n} Fig. 4 problems, 2 obstacles each, b = 3: "
                 + ", ".join(f"{k} {names.count(k)}" for k in COLORS if names.count(k)))
    fig.tight_layout()
    fig.savefig(opt.out, dpi=110)
    print(f"wrote {opt.out}")


if __name__ == "__main__":
    main()

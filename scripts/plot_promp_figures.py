"""The paper's Figures 2 and 3, reproduced with torchpromp.

- ``fig2_fit.png``: a ProMP fitted to demonstrations (Section II-A) -- the
  demonstrations, the mean, the +/- 2 sigma band of the position marginals and
  samples from the distribution.
- ``fig3_conditioning.png``: a demonstration-free ProMP (Algorithm 2 without
  fixed points) and three via-points. Top row: the prior conditioned on each
  point independently (Eqs. 4-6), then the exact joint conditioning on all three.
  Bottom row: the independent posteriors combined with Eqs. 7-8, one after the
  other (the paper's procedure), then that product against the exact joint
  conditioning, and the standard deviations of all of them: the product counts
  the prior once per via-point and is over-confident.
- ``figures.json``: the numbers behind the figures.

    python scripts/plot_promp_figures.py [--out DIR] [--seed S]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

import torchpromp as tp
from torchpromp import plotting

F64 = torch.float64


def fig2(out: Path, gen: torch.Generator) -> dict:
    """A 1-DoF ProMP fitted to 12 noisy demonstrations."""
    n_demo, n_t = 12, 100
    t = torch.linspace(0.0, 1.0, n_t, dtype=F64)
    base = tp.min_jerk([0.0], [1.0], t)[:, 0]  # (T,)
    a = 0.15 * torch.randn(n_demo, 1, generator=gen, dtype=F64)
    b = 0.08 * torch.randn(n_demo, 1, generator=gen, dtype=F64)
    goal = 0.05 * torch.randn(n_demo, 1, generator=gen, dtype=F64)
    demos = (base + a * torch.sin(torch.pi * t) + b * torch.sin(2 * torch.pi * t)
             + goal * t**2 + 0.005 * torch.randn(n_demo, n_t, generator=gen, dtype=F64))
    demos = demos.unsqueeze(-1)  # (N, T, 1)
    p = tp.ProMP.fit(t, demos, tp.GaussianBasis(15))

    fig, axes = plotting.dof_grid(1, width=6.5, height=4.0, names=["Fig. 2: ProMP fit"],
                                  xlabel="t", ylabel="y")
    plotting.plot_samples(axes, t, demos, color="0.55", alpha=0.8, linewidth=0.8,
                          label="demonstrations")
    plotting.plot_promp(axes, p, t, color="k", label="ProMP mean ± 2σ", alpha=0.2)
    ys = p.sample((5,), t=t, generator=gen)
    plotting.plot_samples(axes, t, ys, color="tab:blue", alpha=0.9, linewidth=1.2,
                          label="samples")
    axes[0].legend(loc="upper left", fontsize=9)
    path = plotting.save_figure(fig, out / "fig2_fit.png")
    std = p.variance_trajectory(t).sqrt()[:, 0]
    demo_std = demos[..., 0].std(0)
    return {"file": path.name, "n_demos": n_demo, "n_basis": 15,
            "max_abs_mean_vs_demo_mean": (p.mean_trajectory(t)[:, 0] - demos[..., 0].mean(0))
            .abs().max().item(),
            "max_std": std.max().item(), "max_demo_std": demo_std.max().item(),
            "noise_std": p.noise_cov.sqrt().item()}


def fig3(out: Path, gen: torch.Generator) -> dict:
    """Three via-points: independent conditionings, their product, exact joint."""
    t = torch.linspace(0.0, 1.0, 200, dtype=F64)
    prior = tp.from_endpoints([0.0], [1.0], tp.GaussianBasis(15), prior_var=0.02)
    t_via = torch.tensor([0.2, 0.5, 0.8], dtype=F64)
    m, c = prior.marginals(t_via, noise=False)
    # up, down, up: 1.5 to 2 prior standard deviations away from the mean
    sign = torch.tensor([1.0, -1.0, 1.0], dtype=F64).unsqueeze(-1)
    offset = 1.5 + 0.5 * torch.rand(3, 1, generator=gen, dtype=F64)
    y_via = m + sign * offset * c[..., 0].sqrt()  # (3, 1)
    via_std = 0.02
    cov = torch.full((3, 1, 1), via_std**2, dtype=F64)

    # each point on its own, from the prior: batch of 3 posteriors (Eqs. 4-6)
    single = prior.condition(y_via.unsqueeze(-2), t=t_via.unsqueeze(-1), cov=cov.unsqueeze(-3))
    c1, c2, c3 = single[0], single[1], single[2]
    c12 = tp.product(c1, c2)  # Eqs. 7-8, sequentially
    c123 = tp.product(c12, c3)
    batched_product = prior.condition(y_via, t=t_via, cov=cov, method="product")
    exact = prior.condition(y_via, t=t_via, cov=cov)

    fig = Figure(figsize=(15, 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(2, 4, sharex=True, sharey=True)
    for ax in grid.ravel():
        ax.grid(True, alpha=0.3)
        plotting.plot_promp([ax], prior, t, color="k", alpha=0.12, noise=False)
    red, blue, green = "tab:red", "tab:blue", "tab:green"
    for i, post in enumerate((c1, c2, c3)):
        ax = grid[0, i]
        plotting.plot_promp([ax], post, t, color=red, alpha=0.3, noise=False)
        plotting.plot_via_points([ax], t_via[i:i + 1], y_via[i:i + 1], [[via_std]], color=red,
                                 label=None)
        ax.set_title(f"prior conditioned on point {i + 1} (Eqs. 4-6)", fontsize=10)
    ax = grid[0, 3]
    plotting.plot_promp([ax], exact, t, color=green, alpha=0.3, noise=False)
    plotting.plot_via_points([ax], t_via, y_via, [[via_std]] * 3, color=green, label=None)
    ax.set_title("exact joint conditioning on 1, 2, 3", fontsize=10)
    for j, (post, k, name) in enumerate(((c12, 2, "1 × 2"), (c123, 3, "(1 × 2) × 3"))):
        ax = grid[1, j]
        plotting.plot_promp([ax], post, t, color=blue, alpha=0.3, noise=False)
        plotting.plot_via_points([ax], t_via[:k], y_via[:k], [[via_std]] * k, color=blue,
                                 label=None)
        ax.set_title(f"product {name} (Eqs. 7-8)", fontsize=10)
    ax = grid[1, 2]
    plotting.plot_promp([ax], exact, t, color=green, alpha=0.3, noise=False,
                        label="exact joint")
    plotting.plot_promp([ax], c123, t, color=blue, linestyle="--", fill=False, noise=False,
                        label="product (Eqs. 7-8)")
    plotting.plot_via_points([ax], t_via, y_via, [[via_std]] * 3, label="via-points ± 2σ")
    ax.set_title("product vs exact joint conditioning", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)

    ax = grid[1, 3]
    ax.remove()
    ax = fig.add_subplot(2, 4, 8)
    ax.grid(True, alpha=0.3)
    for p, color, name in ((prior, "k", "prior"), (exact, green, "exact joint"),
                           (c123, blue, "product (Eqs. 7-8)")):
        ax.plot(t, p.variance_trajectory(t, noise=False).clamp_min(0).sqrt()[:, 0],
                color=color, label=name)
    ax.vlines(t_via, 0, via_std, color="tab:red", linewidth=3, label="via-point σ")
    ax.set_title("standard deviation", fontsize=10)
    ax.set_xlabel("t")
    ax.set_ylim(0.0, 1.45 * prior.variance_trajectory(t, noise=False).sqrt().max().item())
    ax.legend(loc="upper center", ncols=2, fontsize=8)
    for ax in grid[1, :3]:
        ax.set_xlabel("t")
    for ax in grid[:, 0]:
        ax.set_ylabel("y")
    fig.suptitle("Fig. 3: a demonstration-free ProMP (black) and three via-points")
    path = plotting.save_figure(fig, out / "fig3_conditioning.png")

    std = {name: p.variance_trajectory(t_via, noise=False).clamp_min(0).sqrt()[:, 0].tolist()
           for name, p in (("prior", prior), ("exact", exact), ("product", c123))}
    return {
        "file": path.name,
        "via_t": t_via.tolist(), "via_y": y_via[:, 0].tolist(), "via_std": via_std,
        "sequential_vs_batched_product_max_abs_mean": (c123.mean - batched_product.mean)
        .abs().max().item(),
        "sequential_vs_batched_product_max_abs_cov": (c123.cov - batched_product.cov)
        .abs().max().item(),
        "product_vs_exact_max_abs_mean_at_via": (c123.mean_trajectory(t_via)
                                                 - exact.mean_trajectory(t_via))
        .abs().max().item(),
        "std_at_via": std,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/figures"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--smoke", action="store_true",
                    help="for CI (tests/test_scripts.py); the default run takes seconds already")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(args.seed)
    summary = {"fig2": fig2(args.out, gen), "fig3": fig3(args.out, gen)}
    (args.out / "figures.json").write_text(json.dumps(summary, indent=2) + "\n")
    for f in (summary["fig2"]["file"], summary["fig3"]["file"], "figures.json"):
        print(f"wrote {args.out / f}")
    f3 = summary["fig3"]
    print(f"fig3: sequential Eqs. 7-8 vs method='product': mean "
          f"{f3['sequential_vs_batched_product_max_abs_mean']:.1e}, cov "
          f"{f3['sequential_vs_batched_product_max_abs_cov']:.1e}; std at the via-points: "
          + ", ".join(f"{k} {max(v):.4f}" for k, v in f3["std_at_via"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``torchpromp demo``: a demonstration-free WAM-sized ProMP, conditioned on via-points.

What it does, in seconds:

1. builds a 7-DoF, 20-basis ProMP for a Barrett WAM from a start and a goal
   posture (paper Algorithm 2: minimum-jerk mean, ``Sigma^0 = K I``, start and
   goal as fixed points);
2. conditions it on two via-points drawn from its own marginals (Eqs. 4-6, exact
   joint conditioning; the paper's product of independent conditionings,
   Eqs. 7-8, is reported beside it);
3. conditions it on a batch of random single via-points in one call;
4. writes ``prior.png``, ``conditioned.png`` and ``summary.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from ..basis import GaussianBasis
from ..conditioning import apply_observation, observation_rows
from ..prior import from_endpoints
from ..promp import ProMP

__all__ = ["add_parser", "build_prior", "run"]

F64 = torch.float64
# Start and goal postures (rad), inside the WAM's joint limits.
WAM_START = (0.0, -1.0, 0.0, 2.0, 0.0, 0.5, 0.0)
WAM_GOAL = (0.8, 0.4, -0.5, 1.2, 0.6, -0.3, 1.0)
DURATION = 2.0  # s
N_BASIS = 20
PRIOR_VAR = 0.05  # rad^2 per weight
LAM = 1e-2  # fixed points conditioned at lam^2 Phi^T Sigma Phi (Algorithm 2)
VIA_T = (0.6, 1.4)  # s
N_BATCH = 1000  # random single via-point queries conditioned in one call
N_SAMPLES = 5


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
    """Register the ``demo`` subcommand."""
    p = subparsers.add_parser(
        name, help="build, condition and plot a demonstration-free WAM ProMP",
        description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/demo"),
                   help="output folder (default: runs/demo)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    return p


def build_prior() -> ProMP:
    """The demonstration-free 7-DoF WAM prior (Algorithm 2), start and goal fixed."""
    basis = GaussianBasis(N_BASIS, dtype=F64)
    return from_endpoints(torch.tensor(WAM_START, dtype=F64),
                                torch.tensor(WAM_GOAL, dtype=F64), basis,
                                prior_var=PRIOR_VAR, fixed_t=[0.0, DURATION], lam=LAM,
                                duration=DURATION)


def _draw_targets(p: ProMP, t: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """One target per time ``t (K,)`` from the prior marginals -> ``(K, d)``."""
    mean, cov = p.marginals(t, noise=False)
    eps = torch.randn(*mean.shape, 1, generator=gen, dtype=mean.dtype)
    return mean + (torch.linalg.cholesky(cov) @ eps).squeeze(-1)


def run(args: argparse.Namespace) -> int:
    from .. import plotting  # matplotlib only when plotting

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(int(args.seed))
    t0 = time.perf_counter()

    prior = build_prior()
    t_via = torch.tensor(VIA_T, dtype=F64)
    y_via = _draw_targets(prior, t_via, gen)  # (K, d)
    # one query of K via-points, spelled (1, K): hard via-points, joint (Eqs. 4-6)
    exact = prior.condition(y_via[None], t=t_via[None])[0]
    product = prior.condition(y_via[None], t=t_via[None], method="product")[0]  # Eqs. 7-8

    # Many queries at once: one random via-point each, one call.
    t_batch = DURATION * (0.05 + 0.9 * torch.rand(N_BATCH, 1, generator=gen, dtype=F64))
    y_batch = _draw_targets(prior, t_batch[:, 0], gen).unsqueeze(1)  # (Q, 1, d)
    t_grid = torch.linspace(0.0, DURATION, 200, dtype=F64)
    tb = time.perf_counter()
    batch = prior.condition(y_batch, t=t_batch)
    batch_mean = batch.mean_trajectory(t_grid)  # (Q, T, d)
    batch_var = batch.variance_trajectory(t_grid)  # (Q, T, d), from the low-rank factors
    batch_s = time.perf_counter() - tb
    # each posterior mean at its own via-point time: (Q, n), (Q, 1, 1, Nf) -> (Q, d)
    own_rows = observation_rows(prior.basis, t_batch, prior.duration)
    hit = apply_observation(batch.mean, own_rows, prior.n_dof)
    batch_err = (hit - y_batch[:, 0]).abs().max().item()

    names = [f"joint {j + 1}" for j in range(prior.n_dof)]
    fig, axes = plotting.dof_grid(prior.n_dof, names=names, ylabel="q [rad]")
    plotting.plot_promp(axes, prior, t_grid, color="k", label="prior mean ± 2σ",
                        samples=N_SAMPLES, generator=gen)
    fixed = torch.stack([prior.mean_trajectory(t_grid[:1])[0],
                         prior.mean_trajectory(t_grid[-1:])[0]])
    plotting.plot_via_points(axes, t_grid[[0, -1]], fixed, color="k", marker="s",
                             label="fixed start / goal")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center",
               ncols=4, fontsize=9)
    fig.suptitle("Demonstration-free WAM ProMP (Algorithm 2): mean ± 2σ and samples")
    files = [plotting.save_figure(fig, out / "prior.png")]

    fig, axes = plotting.dof_grid(prior.n_dof, names=names, ylabel="q [rad]")
    plotting.plot_promp(axes, prior, t_grid, color="0.5", label="prior", alpha=0.15)
    plotting.plot_promp(axes, exact, t_grid, color="tab:blue", alpha=0.3,
                        label="exact joint conditioning (Eqs. 4-6) ± 2σ, samples",
                        samples=N_SAMPLES, generator=gen)
    # Same mean for hard via-points; the product counts the prior once per point,
    # so its band is narrower (over-confident).
    plotting.plot_promp(axes, product, t_grid, color="tab:orange", linestyle="--", fill=False,
                        label="product of independent conditionings (Eqs. 7-8) ± 2σ")
    plotting.plot_via_points(axes, t_via, y_via)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center",
               ncols=4, fontsize=9)
    fig.suptitle("Conditioned on two via-points: mean ± 2σ and samples")
    files.append(plotting.save_figure(fig, out / "conditioned.png"))

    via_mean = exact.mean_trajectory(t_via)
    summary = {
        "n_dof": prior.n_dof,
        "n_basis": prior.n_basis,
        "duration_s": DURATION,
        "prior_var": PRIOR_VAR,
        "lam": LAM,
        "seed": int(args.seed),
        "start": list(WAM_START),
        "goal": list(WAM_GOAL),
        "via_points": {"t": t_via.tolist(), "y": y_via.tolist()},
        "via_point_max_abs_error": (via_mean - y_via).abs().max().item(),
        "via_point_max_posterior_std": exact.variance_trajectory(t_via).clamp_min(0)
        .sqrt().max().item(),
        "prior_max_std": prior.variance_trajectory(t_grid).sqrt().max().item(),
        "exact_max_std": exact.variance_trajectory(t_grid).clamp_min(0).sqrt().max().item(),
        "product_max_std": product.variance_trajectory(t_grid).clamp_min(0)
        .sqrt().max().item(),
        "product_vs_exact_max_mean_diff": (product.mean_trajectory(t_grid)
                                           - exact.mean_trajectory(t_grid)).abs().max().item(),
        "batch": {
            "queries": N_BATCH,
            "steps": t_grid.numel(),
            "seconds": batch_s,
            "via_point_max_abs_error": batch_err,
            "mean_shape": list(batch_mean.shape),
            "variance_shape": list(batch_var.shape),
            "min_variance": batch_var.min().item(),
        },
        "files": [f.name for f in files] + ["summary.json"],
        "seconds": time.perf_counter() - t0,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    for f in [*files, out / "summary.json"]:
        print(f"wrote {f}")
    print(f"demo: 7-DoF WAM ProMP conditioned on {len(VIA_T)} via-points "
          f"(max error {summary['via_point_max_abs_error']:.1e} rad); "
          f"{N_BATCH} single-via-point queries in {batch_s * 1e3:.0f} ms; "
          f"total {summary['seconds']:.1f} s")
    return 0

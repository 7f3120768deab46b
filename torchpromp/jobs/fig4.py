"""``torchpromp fig4 --out DIR``: the paper's Figure 4 (obstacle avoidance, Eq. 16)
reproduced, as ``DIR/fig4.png`` and ``DIR/fig4.json``.

Setting (paper Section IV): 2 DoF, 12 basis functions,
``y0 = 0``, ``yT = 0.4`` per DoF, one fixed point at ``t = 0.5`` (Algorithm 2),
a contextual model fitted on 500 synthetic samples with ``sigma_lambda = 0.2``
and ``alpha = 3`` (Algorithm 3), conditioned to a new point at the exploration
time; then Eq. 16 with ``D = 0.15``, ``b = 1`` and the metrics ``v = (1,1),
(8,1), (1,0)``, each with and without the Mahalanobis bound.

Two choices the paper leaves open, made explicit here:

* The prior variance ``K`` of Algorithm 2 (``Sigma^0 = K I``). With one ``K``
  for both DoF the whole pipeline is separable and symmetric across DoF, the
  marginal covariance at the closest time is a multiple of the identity, and the
  Mahalanobis bound then coincides with a Euclidean ball around the mean: it can
  never change a feasible solution of Eq. 16, so the paper's 8:1 outcome is
  impossible (the JSON reports the scan that shows it). The default uses
  ``K = (0.005, 0.2)`` per DoF (Algorithm 2 run per DoF; the DoF stay
  independent): the first component is the better known one.
* The obstacle. Positions ``mean(t_o) + r (cos a, sin a)`` are scanned on a grid
  (``t_o`` in [0.55, 0.95], ``r`` in [0.02, 0.17], 24 angles) with all six
  problems solved in one batched call each. Among the positions where the three
  qualitative outcomes hold, the one where the 8:1 unbounded solution is
  furthest outside the bound (largest Mahalanobis distance) is drawn; the JSON
  gives the fraction of scanned positions for which each outcome holds. Only
  positions whose closest time lies inside (0.05, 0.95) are drawn (an obstacle
  beyond the goal is not what the figure shows).

"Deviates more" is measured in Mahalanobis distance at ``t*``: the unbounded
solution is the global Euclidean optimum, so a bound can only increase the
Euclidean change; what it reduces is how far (in standard deviations) the
solution leaves the distribution.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from ..avoid import AvoidResult, AvoidStatus, avoid
from ..basis import GaussianBasis
from ..contextual import ContextualProMP
from ..prior import from_endpoints
from ..promp import ProMP

__all__ = ["add_parser", "reproduce", "run"]

METRICS = ((1.0, 1.0), (8.0, 1.0), (1.0, 0.0))
CLEARANCE = 0.15
BOUND = 1.0
EXPLORE_T = 0.25
NEW_POINT_OFFSET = (0.1, -0.05)  # the new point, relative to the prior mean at EXPLORE_T


def add_parser(subparsers, name: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help="reproduce the paper's Figure 4 (PNG + JSON)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic data")
    p.add_argument("--prior-var", type=float, nargs=2, default=(0.005, 0.2),
                   metavar=("K1", "K2"), help="Algorithm 2 prior variance per DoF")
    return p


def run(args) -> int:
    outcome = reproduce(args.out, seed=args.seed, prior_var=tuple(args.prior_var))
    for key, ok in outcome["checks"].items():
        print(f"{'ok  ' if ok else 'FAIL'} {key}")
    print(f"wrote {outcome['files']['png']} and {outcome['files']['json']}")
    return 0 if all(outcome["checks"].values()) else 1


# ------------------------------------------------------------------- model
def build(prior_var: tuple[float, float], seed: int) -> tuple[ProMP, ProMP, torch.Tensor]:
    """Algorithm 2 per DoF, Algorithm 3, conditioned to the new point.

    Returns the initial ProMP, the conditioned (contextual) ProMP and the new point
    ``(1, 2)``."""
    f64 = torch.float64
    basis = GaussianBasis(12)
    parts = [from_endpoints(torch.zeros(1, dtype=f64), torch.full((1,), 0.4, dtype=f64),
                                  basis, prior_var=k, fixed_t=[0.5]) for k in prior_var]
    # DoF-major weights: the 2-DoF prior is the two 1-DoF priors side by side
    prior = ProMP(torch.cat([p.mean for p in parts]), torch.block_diag(*[p.cov for p in parts]),
                  basis)
    ctx = ContextualProMP.fit_synthetic(prior, [EXPLORE_T], degree=3, n_samples=500,
                                        sigma_lambda=0.2,
                                        generator=torch.Generator().manual_seed(seed))
    y_new = (prior.mean_trajectory(torch.tensor([EXPLORE_T], dtype=f64))
             + torch.tensor([NEW_POINT_OFFSET], dtype=f64))
    with torch.no_grad():
        cond = ctx(y_new.unsqueeze(0))[0]
    cond = ProMP(cond.mean.detach(), cond.cov.detach(), basis)
    return prior, cond, y_new


def solve_all(p: ProMP, obstacles: torch.Tensor) -> dict[tuple, AvoidResult]:
    """Eq. 16 for every metric, with and without the bound, each one batched call
    over all ``obstacles (N, 1, 2)``."""
    return {(v, b): avoid(p, obstacles, CLEARANCE, metric=v, metric_norm="paper", mahalanobis=b,
                          mode="paper")
            for v in METRICS for b in (None, BOUND)}


def outcomes(res: dict[tuple, AvoidResult]) -> dict[str, torch.Tensor]:
    """The paper's three qualitative claims, per problem ``(N,)``."""
    solved = int(AvoidStatus.SOLVED)
    eq, wide, slab = METRICS
    same = (res[eq, None].weights - res[eq, BOUND].weights).abs().amax(-1) <= 1e-9
    return {
        "(1,1): same solution with and without the bound":
            (res[eq, None].status == solved) & (res[eq, BOUND].status == solved) & same,
        "(8,1): the bound reduces the deviation (Mahalanobis at t*)":
            (res[wide, None].status == solved) & (res[wide, BOUND].status == solved)
            & (res[wide, None].mahalanobis > BOUND * (1 + 1e-6))
            & (res[wide, BOUND].mahalanobis < res[wide, None].mahalanobis),
        "(1,0): infeasible with the bound, solved without":
            (res[slab, None].status == solved)
            & (res[slab, BOUND].status == int(AvoidStatus.INFEASIBLE)),
    }


def scan_grid(p: ProMP) -> torch.Tensor:
    """Candidate obstacle positions ``(N, 1, 2)`` around the mean (see module doc)."""
    f64 = torch.float64
    t_o = torch.linspace(0.55, 0.95, 9, dtype=f64)
    r = torch.linspace(0.02, 0.17, 16, dtype=f64)
    ang = torch.arange(24, dtype=f64) * (2 * math.pi / 24)
    off = torch.stack([r[:, None] * ang.cos(), r[:, None] * ang.sin()], -1)  # (R, A, 2)
    centre = p.mean_trajectory(t_o)  # (T, 2)
    return (centre[:, None, None, :] + off).reshape(-1, 1, 2)


# --------------------------------------------------------------- reproduce
def reproduce(out_dir: Path | str, seed: int = 0,
              prior_var: tuple[float, float] = (0.005, 0.2)) -> dict:
    """Build the model, choose the obstacle, solve, plot and write the JSON."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    prior, p, y_new = build(prior_var, seed)
    grid = scan_grid(p)
    flags = outcomes(solve_all(p, grid))
    wide_res = avoid(p, grid, CLEARANCE, metric=METRICS[1], metric_norm="paper", mode="paper")
    all_ok = flags[next(iter(flags))].clone()
    for f in flags.values():
        all_ok &= f
    # drawn: an obstacle met inside the movement, not beyond its start or goal
    t_star = wide_res.closest_time[:, 0]
    inside = all_ok & (t_star > 0.05) & (t_star < 0.95)
    if not bool(inside.any()):
        raise RuntimeError("no scanned obstacle position reproduces the paper's outcomes; "
                           "try another --prior-var")
    score = torch.where(inside, wide_res.mahalanobis, -torch.inf)
    pick = int(score.argmax())
    obstacle = grid[pick:pick + 1]  # (1, 1, 2): a batch of one problem

    # the same scan with equal prior variances: the 8:1 outcome never holds there
    k_eq = (prior_var[0], prior_var[0])
    _, p_eq, _ = build(k_eq, seed)
    flags_eq = outcomes(solve_all(p_eq, scan_grid(p_eq)))

    res = solve_all(p, obstacle)
    checks = {k: bool(v[pick]) for k, v in flags.items()}
    t = torch.linspace(0, 1, 201, dtype=torch.float64)
    png = out_dir / "fig4.png"
    _plot(png, prior, p, res, obstacle[0, 0], t)

    def summary(r: AvoidResult) -> dict:
        y = r.trajectory(t)[0]
        dev = (y - p.mean_trajectory(t)).abs().amax().item()
        return {"status": r.status_names()[0], "feasible": bool(r.feasible[0]),
                "objective_w": _num(r.objective[0]), "mahalanobis_at_t_star":
                _num(r.mahalanobis[0]), "max_abs_deviation": _num(dev),
                "closest_time": _num(r.closest_time[0, 0])}

    outcome = {
        "setting": {"n_dof": 2, "n_basis": 12, "y0": 0.0, "yT": 0.4, "fixed_t": [0.5],
                    "prior_var_per_dof": list(prior_var), "explore_t": [EXPLORE_T],
                    "new_point": y_new[0].tolist(), "n_samples": 500, "sigma_lambda": 0.2,
                    "degree": 3, "seed": seed, "clearance": CLEARANCE, "mahalanobis": BOUND,
                    "metrics": [list(v) for v in METRICS]},
        "obstacle": obstacle[0, 0].tolist(),
        "obstacle_choice": ("scan of mean(t_o) + r(cos a, sin a), t_o in [0.55, 0.95] (9), "
                            "r in [0.02, 0.17] (16), 24 angles; among positions where all three "
                            "outcomes hold and t* lies in (0.05, 0.95), the one with the "
                            "largest 8:1 unbounded Mahalanobis distance"),
        "scan": {"positions": int(grid.shape[0]),
                 "fraction_holding": {k: _num(v.double().mean()) for k, v in flags.items()},
                 "fraction_all_three": _num(all_ok.double().mean()),
                 "fraction_all_three_inside": _num(inside.double().mean()),
                 "equal_prior_var": {"prior_var_per_dof": list(k_eq),
                                     "fraction_holding": {k: _num(v.double().mean())
                                                          for k, v in flags_eq.items()}}},
        "results": {f"v={v} bound={b}": summary(r) for (v, b), r in res.items()},
        "checks": checks,
        "files": {"png": str(png), "json": str(out_dir / "fig4.json")},
    }
    (out_dir / "fig4.json").write_text(json.dumps(outcome, indent=2))
    return outcome


def _num(x) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def _plot(path: Path, prior: ProMP, p: ProMP, res: dict, obstacle: torch.Tensor,
          t: torch.Tensor) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mean0, sd0 = prior.mean_trajectory(t), prior.variance_trajectory(t).sqrt()
    mean, sd = p.mean_trajectory(t), p.variance_trajectory(t).sqrt()
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True, sharey="row")
    tn = t.numpy()
    for col, v in enumerate(METRICS):
        free, bounded = res[v, None], res[v, BOUND]
        t_star = float(free.closest_time[0, 0])
        m = torch.tensor(v) / torch.tensor(v).norm()
        for row in range(2):
            ax = axes[row, col]
            ax.fill_between(tn, (mean0 - 2 * sd0)[:, row], (mean0 + 2 * sd0)[:, row],
                            color="gold", alpha=0.25, lw=0, label="initial ProMP (±2σ)")
            ax.plot(tn, mean0[:, row], color="goldenrod", lw=1)
            ax.fill_between(tn, (mean - sd)[:, row], (mean + sd)[:, row], color="0.3",
                            alpha=0.3, lw=0, label="conditioned ProMP (±1σ)")
            ax.plot(tn, mean[:, row], color="k", lw=1.5, label="conditioned mean")
            if bool(free.feasible[0]):
                ax.plot(tn, free.trajectory(t)[0, :, row], color="tab:green", lw=1.8,
                        label="Eq. 16 without bound")
            if bool(bounded.feasible[0]):
                ax.plot(tn, bounded.trajectory(t)[0, :, row], color="tab:blue", lw=1.8,
                        ls="--", label=f"Eq. 16 with bound b={BOUND:g}")
            else:
                ax.text(0.03, 0.06, f"with bound b={BOUND:g}: infeasible",
                        transform=ax.transAxes, color="tab:blue", fontsize=9,
                        bbox={"fc": "w", "ec": "tab:blue", "alpha": 0.8})
            reach = CLEARANCE / math.sqrt(float(m[row])) if float(m[row]) > 0 else None
            y_o = float(obstacle[row])
            if reach is not None:
                ax.plot([t_star, t_star], [y_o - reach, y_o + reach], color="tab:red",
                        lw=1, alpha=0.6)
            ax.plot([t_star], [y_o], "o", color="tab:red", ms=7, label="obstacle")
            ax.grid(alpha=0.3)
            if row == 0:
                ax.set_title(f"v = ({v[0]:g}, {v[1]:g})")
            if col == 0:
                ax.set_ylabel(f"component {row + 1}")
            if row == 1:
                ax.set_xlabel("t")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    extra = [(h, lab) for h, lab in zip(*axes[0, 2].get_legend_handles_labels(), strict=True)
             if lab not in labels]
    for h, lab in extra:
        handles.append(h)
        labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=8, frameon=False)
    fig.suptitle(f"Obstacle avoidance (paper Eq. 16), D = {CLEARANCE:g}; red bar: the "
                 "clearance's reach along the component", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    fig.savefig(path, dpi=130)
    plt.close(fig)

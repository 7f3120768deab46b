"""How accurate is the contextual model? (the paper's "the parametrizations obtained
show to be accurate", measured)

For each setting, polynomial degree alpha, number of synthetic samples N_data and
precision spread sigma_lambda, fit ``ContextualProMP.fit_synthetic`` and compare
it on held-out contexts (drawn like the training ones) with the exact
conditioned distribution it approximates (``ctx.exact``):

- mean error: ``||m_model - m_exact|| / ||m_exact - m_prior||`` of the mean
  trajectories over T time steps (the relative error of the mean offset);
- KL: mean over time steps of ``KL(N_exact(t) || N_model(t))`` between the
  per-step marginals, each with an observation noise of ``--noise-std`` (1 mm by
  default; the exact marginal at a hard via-point is singular without it);
- PSD repair rate: fraction of held-out covariances the model had to project
  back onto the PSD cone.

Every configuration is fitted twice: the paper's Eq. 13 and the same model with a
constant term (``intercept=True``, not in the paper). For the Fig. 4 settings at
N_data = 500 the closed form is also refined by ``fit_autograd(objective="kl")``.

Prints a table, writes JSON (``--json``) and a PNG of the errors against N_data.

    python scripts/context_accuracy.py --out runs/context_accuracy
    python scripts/context_accuracy.py --quick
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from tqdm import tqdm

import torchpromp as tp
from torchpromp._linalg import gaussian_kl
from torchpromp.contextual import ContextualProMP, synthesize

F64 = torch.float64


def settings() -> dict[str, dict]:
    """The Fig. 4 setting with one and two exploration points, and a WAM-sized one."""
    return {
        "fig4-1pt": dict(d=2, nf=12, y_t=0.4, fixed_t=[0.5], explore_t=[0.25]),
        "fig4-2pt": dict(d=2, nf=12, y_t=0.4, fixed_t=[0.5], explore_t=[0.25, 0.75]),
        "wam7-2pt": dict(d=7, nf=20, y_t=0.5, fixed_t=[0.0], explore_t=[0.5, 1.0]),
    }


def build_prior(cfg: dict) -> tp.ProMP:
    basis = tp.GaussianBasis(cfg["nf"])
    d = cfg["d"]
    y0, y_t = torch.zeros(d, dtype=F64), torch.full((d,), cfg["y_t"], dtype=F64)
    return tp.from_endpoints(y0, y_t, basis, prior_var=1.0, fixed_t=cfg["fixed_t"])


def evaluate(ctx: ContextualProMP, held_out, t: torch.Tensor, noise_var: float,
             chunk: int = 250) -> dict[str, float]:
    """Mean-offset error, per-step KL and PSD repair rate on held-out (y, xi)."""
    y_all, xi_all = held_out
    prior_traj = ctx.prior.mean_trajectory(t)
    noise = noise_var * torch.eye(ctx.n_dof, dtype=F64)
    errs, kls = [], []
    before = (ctx.psd_repairs, ctx.evaluations)
    for start in range(0, y_all.shape[0], chunk):
        y, xi = y_all[start:start + chunk], xi_all[start:start + chunk]
        model, exact = ctx(y, xi), ctx.exact(y, xi)
        m_model, c_model = model.marginals(t)
        m_exact, c_exact = exact.marginals(t)
        offset = (m_exact - prior_traj).flatten(-2).norm(dim=-1)
        errs.append((m_model - m_exact).flatten(-2).norm(dim=-1) / offset)
        kls.append(gaussian_kl(m_exact, torch.linalg.cholesky(c_exact + noise), m_model,
                               torch.linalg.cholesky(c_model + noise)).mean(-1))
    repairs = ctx.psd_repairs - before[0]
    n_eval = ctx.evaluations - before[1]
    err, kl = torch.cat(errs), torch.cat(kls)
    return {
        "mean_rel_error_median": err.median().item(),
        "mean_rel_error_p95": err.quantile(0.95).item(),
        "kl_per_step_mean": kl.mean().item(),
        "kl_per_step_median": kl.median().item(),
        "psd_repair_rate": repairs / max(n_eval, 1),
    }


def held_out_contexts(prior, explore_t, n, sigma_lambda, seed):
    data = synthesize(prior, explore_t, n, sigma_lambda, torch.Generator().manual_seed(seed))
    y = prior.mean_trajectory(data.explore_t) + data.s
    return y, data.xi


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/context_accuracy"))
    ap.add_argument("--json", type=Path, default=None, help="default: OUT/context_accuracy.json")
    ap.add_argument("--quick", action="store_true", help="small grid for a smoke run")
    ap.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    ap.add_argument("--held-out", type=int, default=1000)
    ap.add_argument("--noise-std", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kl-steps", type=int, default=10, help="L-BFGS steps of the KL refinement")
    args = ap.parse_args(argv)

    n_data = [50] if args.smoke else [50, 500] if args.quick else [50, 500, 5_000, 50_000]
    degrees = [1] if args.smoke else [1, 3] if args.quick else [1, 2, 3]
    n_held = 20 if args.smoke else 100 if args.quick else args.held_out
    if args.smoke:
        args.kl_steps = 1
    sigmas = [0.0, 0.2]
    t = torch.linspace(0, 1, 100, dtype=F64)
    rows = []
    grid = [(name, cfg, s, a, n, icpt) for name, cfg in settings().items() for s in sigmas
            for a in degrees for n in n_data for icpt in (False, True)]
    priors = {name: build_prior(cfg) for name, cfg in settings().items()}
    held = {
        (name, s): held_out_contexts(priors[name], cfg["explore_t"], n_held, s, 10_000 + args.seed)
        for name, cfg in settings().items() for s in sigmas
    }
    for name, cfg, sigma, degree, n, icpt in tqdm(grid, desc="fits"):
        t0 = time.perf_counter()
        data = synthesize(priors[name], cfg["explore_t"], n, sigma,
                          torch.Generator().manual_seed(args.seed))
        ctx = ContextualProMP(priors[name], cfg["explore_t"], degree, sigma_lambda=sigma,
                              intercept=icpt).fit_closed_form(data)
        fit_s = time.perf_counter() - t0
        res = evaluate(ctx, held[(name, sigma)], t, args.noise_std**2)
        row = dict(setting=name, sigma_lambda=sigma, degree=degree, n_data=n, intercept=icpt)
        rows.append(dict(row, fit="closed", fit_seconds=fit_s, **res))
        if name.startswith("fig4") and sigma > 0 and degree == 1 and n == 500:
            t0 = time.perf_counter()
            ctx.fit_autograd(data, steps=args.kl_steps, objective="kl")
            fit_s += time.perf_counter() - t0
            res = evaluate(ctx, held[(name, sigma)], t, args.noise_std**2)
            rows.append(dict(row, fit="closed+kl", fit_seconds=fit_s, **res))

    header = (f"{'setting':<9} {'σλ':>4} {'α':>2} {'N_data':>7} {'model':<9} {'fit':<9} "
              f"{'rel.err(med)':>12} {'rel.err(p95)':>12} {'KL/step':>10} {'PSD rep.':>8} "
              f"{'fit s':>6}")
    print(header)
    print("-" * len(header))
    for r in rows:
        model = "intercept" if r["intercept"] else "paper"
        print(f"{r['setting']:<9} {r['sigma_lambda']:>4.1f} {r['degree']:>2d} {r['n_data']:>7d} "
              f"{model:<9} {r['fit']:<9} "
              f"{r['mean_rel_error_median']:>12.3e} {r['mean_rel_error_p95']:>12.3e} "
              f"{r['kl_per_step_mean']:>10.3e} {r['psd_repair_rate']:>8.1%} "
              f"{r['fit_seconds']:>6.2f}")

    args.out.mkdir(parents=True, exist_ok=True)
    json_path = args.json or args.out / "context_accuracy.json"
    json_path.write_text(json.dumps({"held_out": n_held, "noise_std": args.noise_std,
                                     "rows": rows}, indent=2))
    png = args.out / "context_accuracy.png"
    plot(rows, png)
    print(f"\nwrote {json_path} and {png}")
    return 0


def plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    names = list(dict.fromkeys(r["setting"] for r in rows))
    metrics = (("mean_rel_error_median", "median rel. error of the mean offset", 1e-17),
               ("kl_per_step_mean", "mean per-step KL(exact || model)", 1e-17),
               ("psd_repair_rate", "PSD repair rate", None))
    variants = ((0.0, False, "--", "σλ=0"), (0.2, False, "-", "σλ=0.2, paper"),
                (0.2, True, ":", "σλ=0.2, intercept"))
    fig, axes = plt.subplots(len(metrics), len(names), figsize=(4.4 * len(names), 10),
                             squeeze=False)
    for col, name in enumerate(names):
        for sigma, icpt, style, label in variants:
            for degree, color in zip((1, 2, 3), ("C0", "C1", "C2"), strict=True):
                sel = [r for r in rows if r["setting"] == name and r["fit"] == "closed"
                       and r["sigma_lambda"] == sigma and r["intercept"] == icpt
                       and r["degree"] == degree]
                if not sel:
                    continue
                n = [r["n_data"] for r in sel]
                for row, (key, _, floor) in enumerate(metrics):
                    ax = axes[row, col]
                    vals = [r[key] if floor is None else max(r[key], floor) for r in sel]
                    (ax.loglog if floor is not None else ax.semilogx)(
                        n, vals, style, color=color, marker="o",
                        label=f"α={degree}, {label}")
        axes[0, col].set_title(name)
        axes[-1, col].set_xlabel("N_data (synthetic samples)")
        for row, (_, ylabel, _) in enumerate(metrics):
            axes[row, col].set_ylabel(ylabel)
            axes[row, col].grid(True, which="both", alpha=0.3)
            axes[row, col].xaxis.set_minor_formatter(NullFormatter())
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Contextual ProMP vs exact conditioning on held-out contexts")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())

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

The folder is kept as safe as ``generate`` keeps its own (:mod:`torchpromp.jobs.outdir`):
the demo claims it with its own manifest, ``torchpromp-demo.json``, before writing; it
refuses a non-empty folder that is not a demo's (without touching it), replaces a demo's
files only with ``--overwrite``, and never writes into a ``generate`` run, whatever the
flags.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from ..basis import GaussianBasis
from ..conditioning import apply_observation, observation_rows
from ..prior import from_endpoints
from ..promp import ProMP
from .outdir import CLI_NAMES as _NAMES
from .outdir import (
    LOCK,
    MANIFEST,
    OutDirError,
    OutDirNotEmpty,
    _locked,
    atomic_write_text,
    existing_ancestor,
    read_json,
    remove_path,
)

__all__ = ["DEFAULT_OUT", "add_parser", "build_prior", "check_demo_out", "run"]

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
DEFAULT_OUT = Path("runs/torchpromp-demo")  # not runs/demo: `make demo`'s generate run
DEMO_MANIFEST = "torchpromp-demo.json"
DEMO_FORMAT = "torchpromp-demo/1"
#: What a demo writes; --overwrite removes these and nothing else.
DEMO_ENTRIES = ("prior.png", "conditioned.png", "summary.json")


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
    """Register the ``demo`` subcommand."""
    p = subparsers.add_parser(
        name, help="build, condition and plot a demonstration-free WAM ProMP",
        description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=DEFAULT_OUT,
                   help=f"output folder (default: {DEFAULT_OUT}); a new or empty folder, or "
                        "an earlier demo's with --overwrite; never a generate run")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the files of an earlier demo in --out (only those)")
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


def check_demo_out(out: Path, overwrite: bool) -> bool:
    """Whether the demo may write into ``out`` (True: it holds an earlier demo, which
    ``overwrite`` replaces); raises :class:`~torchpromp.jobs.outdir.OutDirError` in one
    line, without changing anything, for a generate run (always), a non-empty folder
    that is not a demo's, or an earlier demo without ``overwrite``."""
    base = existing_ancestor(out)
    if not base.is_dir():
        raise NotADirectoryError(f"--out {out}: not a folder ({base} is a file)")
    if base != out:
        return False
    entries = sorted(p.name for p in out.iterdir()
                     if p.name != LOCK and not (p.name.startswith(".") and p.name.endswith(".tmp")))
    if not entries:
        return False
    if MANIFEST in entries:
        raise OutDirNotEmpty(f"--out {out} holds a torchpromp generate run ({MANIFEST}); the "
                             "demo never writes into one, even with --overwrite: choose "
                             f"another folder (default: {DEFAULT_OUT})")
    manifest = read_json(out / DEMO_MANIFEST)
    if manifest is None or manifest.get("format") != DEMO_FORMAT:
        raise OutDirNotEmpty(f"--out {out} is not empty and is not a torchpromp demo folder "
                             f"(it has no valid {DEMO_MANIFEST}); nothing in it was changed: "
                             "choose a new or empty folder")
    if not overwrite:
        raise OutDirNotEmpty(f"--out {out} holds an earlier torchpromp demo: pass --overwrite "
                             "to replace its files")
    return True


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    overwrite = bool(getattr(args, "overwrite", False))
    try:
        check_demo_out(out, overwrite)  # before creating anything
        out.mkdir(parents=True, exist_ok=True)
        with _locked(out, _NAMES):  # a generate run (or demo) working here holds it
            if check_demo_out(out, overwrite):  # again, under the lock
                for name in DEMO_ENTRIES:
                    remove_path(out / name)
            atomic_write_text(out / DEMO_MANIFEST, json.dumps(
                {"format": DEMO_FORMAT, "writes": list(DEMO_ENTRIES)}, indent=1))
            return _run(args, out)
    except (OutDirError, NotADirectoryError) as exc:
        print(f"torchpromp demo: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace, out: Path) -> int:
    from .. import plotting  # matplotlib only when plotting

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

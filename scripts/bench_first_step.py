"""The trajectory-mode SCP's first step on the default recipe's problems: how far it
runs off, what that costs, with the plain radial rows and with the rows between
overlapping clearances (torchpromp.avoid.scp_overlap), in the same process.

For each seed, the avoidance problems of one ``generate --n N --seed S`` shard (the
contexts, obstacles and conditioned ProMPs exactly as the job makes them) are solved
as the job solves them (``jobs.shard._avoid``), once per row kind and subproblem
solver. Printed per row kind and solver: the first SCP step's answers (``|u|_inf``
above 30, the largest, the largest objective, MAX_ITER), the problems sent to
multi-start, subproblems and avoidance ms per trajectory (one thread; timings are
noisy on a shared machine, compare rows of the same run), the statuses, and the
answers against the radial rows' with the same solver (objectives more than 1e-3
relative better or worse).

Usage: python scripts/bench_first_step.py [--n 250] [--seeds 11 21]
       [--solvers daqp batched] [--json PATH] [--smoke]
"""

from __future__ import annotations

import argparse
import collections
import importlib
import json
import time

import numpy as np
import torch

from torchpromp.avoid.qp import QPStatus

scp = importlib.import_module("torchpromp.avoid.scp")
scp_compiled = importlib.import_module("torchpromp.avoid.scp_compiled")
F64 = torch.float64


def shard_problems(n: int, seed: int):
    """The avoidance inputs of the first shard of ``generate --n n --seed seed`` (the
    sampling of :func:`torchpromp.jobs.shard.run_shard`, in its order)."""
    from torchpromp.jobs.generate import DEFAULT_RECIPE, _prepare
    from torchpromp.jobs.model import _targets_to_primitive, pin_ends, sample_targets
    from torchpromp.jobs.recipe import load_recipe
    from torchpromp.promp import ProMP

    recipe = load_recipe(DEFAULT_RECIPE).with_overrides(n_trajectories=n, seed=seed)
    model, seeds, _ = _prepare(recipe)
    n0 = recipe.shard_sizes()[0]
    gen = torch.Generator().manual_seed(seeds[0])
    targets = sample_targets(recipe, n0, prior=model.prior, generator=gen)
    obs, radii = recipe.obstacles.sample(n0, gen)
    lo, hi = recipe.xi
    xi = lo + (hi - lo) * torch.rand(n0, len(recipe.explore), dtype=F64, generator=gen)
    y = _targets_to_primitive(model, targets)
    with torch.no_grad():
        dist = pin_ends(model, ProMP(model.ctx.mean_of(y), model.ctx(y, xi).cov,
                                     model.prior.basis, model.prior.duration,
                                     validate=False))
    return model, dist, obs, radii, recipe.times(F64)


class _Probe:
    """Counts the engine's subproblems and records its first step's answers (the
    first ``_subproblems`` call of the first start, or the compiled SCP's first
    ``_advance``) and the last avoid() result."""

    def __init__(self, shard_mod):
        self.orig_sub, self.orig_avoid = scp._Engine._subproblems, shard_mod.avoid
        self.orig_advance = scp_compiled._advance
        self.shard_mod = shard_mod
        self.reset()

    def reset(self):
        self.n_sub, self.first, self.result = 0, None, None

    def __enter__(self):
        probe = self

        def sub(eng, s, common, warm):
            st, u, lu = probe.orig_sub(eng, s, common, warm)
            probe.n_sub += st.numel()
            if probe.first is None:
                obj = 0.5 * (s["d2"] * u.square()).sum(-1)
                probe.first = (st.clone(), u.abs().amax(-1), obj)
            return st, u, lu

        def advance(open_idx, pidx, st, u, *rest):
            probe.n_sub += open_idx.size
            if probe.first is None:
                wv = rest[11]  # the objective's weights (E, n): 1/2 u^T diag(2 wv^2) u
                w = wv[pidx[open_idx]] if wv.shape[0] > 1 else wv
                probe.first = (torch.from_numpy(st.copy()), torch.from_numpy(
                    np.abs(u).max(-1)), torch.from_numpy(((w * u) ** 2).sum(-1)))
            return probe.orig_advance(open_idx, pidx, st, u, *rest)

        def avoid(*a, **k):
            probe.result = probe.orig_avoid(*a, **k)
            return probe.result

        scp._Engine._subproblems = sub
        scp_compiled._advance = advance
        self.shard_mod.avoid = avoid
        return self

    def __exit__(self, *exc):
        scp._Engine._subproblems = self.orig_sub
        scp_compiled._advance = self.orig_advance
        self.shard_mod.avoid = self.orig_avoid
        return False


def measure(problems, rows: str, solver: str) -> tuple[dict, list]:
    from torchpromp.jobs import shard as shard_mod

    agg: collections.Counter = collections.Counter()
    top = {"first_u_max": 0.0, "first_obj_max": 0.0}
    objs, n_all, secs = [], 0, 0.0
    old = scp._OVERLAP_ROWS, shard_mod.AVOID_SOLVER
    scp._OVERLAP_ROWS, shard_mod.AVOID_SOLVER = rows == "overlap", solver
    try:
        with _Probe(shard_mod) as probe, torch.no_grad():
            for model, dist, obs, radii, t in problems:
                probe.reset()
                t0 = time.perf_counter()
                _, status = shard_mod._avoid(model, dist, obs, radii, t)
                secs += time.perf_counter() - t0
                st, ui, obj = probe.first
                ok = st == int(QPStatus.SOLVED)
                agg["first_wild"] += int((ok & (ui > 30)).sum())
                agg["first_max_iter"] += int((st == int(QPStatus.MAX_ITER)).sum())
                if bool(ok.any()):
                    top["first_u_max"] = max(top["first_u_max"], float(ui[ok].max()))
                    top["first_obj_max"] = max(top["first_obj_max"], float(obj[ok].max()))
                agg["multi_start"] += int((probe.result.info["starts"] > 1).sum())
                agg["subproblems"] += probe.n_sub
                agg.update(status)
                objs.append(probe.result.objective)
                n_all += len(status)
    finally:
        scp._OVERLAP_ROWS, shard_mod.AVOID_SOLVER = old
    row = {"rows": rows, "solver": solver, **top, **dict(agg), "trajectories": n_all,
           "subproblems_per_traj": agg["subproblems"] / n_all,
           "avoid_ms_per_traj": 1e3 * secs / n_all}
    return row, objs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=250, help="trajectories per seed (one shard)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 21])
    ap.add_argument("--solvers", nargs="+", default=["daqp", "batched"])
    ap.add_argument("--json", type=str, default=None)
    ap.add_argument("--smoke", action="store_true", help="8 problems, one seed, DAQP")
    args = ap.parse_args()
    if args.smoke:
        args.n, args.seeds, args.solvers = 8, [11], ["daqp"]
    torch.set_num_threads(1)
    problems = [shard_problems(args.n, s) for s in args.seeds]
    # warm-up (numba loads its compiled loops once per process): not in the first timing
    model, dist, obs, radii, t = problems[0]
    measure([(model, dist[:2], obs[:2], radii[:2], t)], "radial", args.solvers[0])
    out = []
    for solver in args.solvers:
        ref = None
        for rows in ("radial", "overlap"):
            row, objs = measure(problems, rows, solver)
            if ref is None:
                ref = objs
            rel = torch.cat([(b - a) / a for a, b in zip(ref, objs, strict=True)])
            rel = rel[torch.isfinite(rel)]
            row.update(better_1e3=int((rel < -1e-3).sum()), worse_1e3=int((rel > 1e-3).sum()),
                       worst_rel=float(rel.max()) if rel.numel() else 0.0)
            out.append(row)
    print(f"default recipe, {args.n} problems per seed, seeds {args.seeds}")
    cols = [("rows", "rows", "s"), ("solver", "solver", "s"),
            ("1st |u|>30", "first_wild", "d"), ("1st max|u|", "first_u_max", ".3g"),
            ("1st max obj", "first_obj_max", ".3g"), ("1st MAX_ITER", "first_max_iter", "d"),
            ("multi-start", "multi_start", "d"), ("subpr./traj", "subproblems_per_traj", ".2f"),
            ("ms/traj", "avoid_ms_per_traj", ".2f"), ("SOLVED", "SOLVED", "d"),
            ("better", "better_1e3", "d"), ("worse", "worse_1e3", "d"),
            ("worst rel", "worst_rel", ".2g")]
    print("  ".join(f"{c[0]:>12s}" for c in cols))
    for row in out:
        print("  ".join(f"{format(row.get(key, 0), fmt):>12s}" for _, key, fmt in cols))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()

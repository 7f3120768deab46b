"""Benchmark a training step through a ProMP layer: torchpromp, MP_PyTorch, hand-written.

The workload: ``B`` ProMPs predicted with gradients (mean weights ``(B, n)`` and a
Cholesky factor ``(B, n, n)``, as a network head would output them; here leaf
tensors passed through the usual ``tril + softplus(diag)`` transform), ``d`` DoF,
``Nf`` basis functions, ``T`` steps; the mean trajectory and the per-step std, a
loss, backward. One thread, float32 and float64, every method in the same run:

- ``torchpromp``: ``tp.ProMP(mean, basis=basis, scale_tril=L)``, ``mean_trajectory``
  and ``variance_trajectory(...).sqrt()`` (the factor is used as it is);
- ``torchpromp, validate_args=False``: the same without value checks (their cost is
  the difference, reported as "validation");
- ``torchpromp cov=L L^T + marginals``: the dense path, with its Cholesky validation
  (kept as the ProMP's factor), full ``(d, d)`` marginals;
- ``hand-written``: the structured einsum written directly (mean ``W phi_t``,
  variances ``phi_t^T L_j L_j^T phi_t`` from the DoF-diagonal blocks only), and its
  full-marginals form (``phi_t^T Sigma_ij phi_t`` over ``Sigma = L L^T``), the peer of
  the dense path;
- ``MP_PyTorch``: ``get_traj_pos`` and ``get_traj_pos_std`` (0.1.4; its dense ``(d T,
  d T)`` covariance is run in chunks of ``--mp-chunk`` ProMPs within one step, the
  gradients accumulated: the same work, bounded memory).

The methods run round-robin (one step of each in turn) and the ratios are medians of
same-round ratios, so that a shared machine's load cancels. Prints steps/s and the
ratios the targets are stated in (torchpromp >= 10x
MP_PyTorch, within 1.3x of the hand-written einsum, validation <= 10 % of a step);
``--json PATH`` writes them. ``--smoke`` runs a tiny workload in a few seconds.

    OMP_NUM_THREADS=1 python scripts/bench_training.py [--batch 512] [--json out.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time

import torch
import torch.nn.functional as F

import torchpromp as tp


def _time_interleaved(steps: dict, repeats: dict) -> dict:
    """Wall times in seconds of each ``steps[name]()``, ``repeats[name]`` calls each
    (after one warm-up call), run round-robin so that every method sees the same load
    of a shared machine. Returns name -> list of times."""
    for step in steps.values():
        step()
    times = {k: [] for k in steps}
    for i in range(max(repeats.values())):
        for k, step in steps.items():
            if i < repeats[k]:
                t0 = time.perf_counter()
                step()
                times[k].append(time.perf_counter() - t0)
    return times


def _median(x: list) -> float:
    return sorted(x)[len(x) // 2]


def _ratio(a: list, b: list) -> float:
    """Median over rounds of ``a[i] / b[i]`` (same-round ratios cancel the load)."""
    k = min(len(a), len(b))
    return _median([x / y for x, y in zip(a[:k], b[:k], strict=True)])


def _head(mean_p: torch.Tensor, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A network head's outputs: mean weights and a Cholesky factor with a positive
    diagonal."""
    diag = F.softplus(raw.diagonal(dim1=-2, dim2=-1)) + 1e-3
    return mean_p, raw.tril(-1) + torch.diag_embed(diag)


def _loss(mean: torch.Tensor, std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (mean - target).square().mean() + std.mean()


def _params(b: int, n: int, dtype, gen) -> tuple[torch.Tensor, torch.Tensor]:
    mean = (0.3 * torch.randn(b, n, generator=gen, dtype=dtype)).requires_grad_()
    raw = (0.05 * torch.randn(b, n, n, generator=gen, dtype=dtype)).requires_grad_()
    return mean, raw


def torchpromp_step(mean_p, raw, basis, t, target, validate: bool) -> None:
    mean_w, chol = _head(mean_p, raw)
    p = tp.ProMP(mean_w, basis=basis, scale_tril=chol, validate_args=validate)
    std = p.variance_trajectory(t, noise=False).sqrt()
    _loss(p.mean_trajectory(t), std, target).backward()


def torchpromp_dense_step(mean_p, raw, basis, t, target) -> None:
    mean_w, chol = _head(mean_p, raw)
    p = tp.ProMP(mean_w, chol @ chol.mT, basis)  # validated: one cholesky_ex, kept
    mean, cov = p.marginals(t)
    std = cov.diagonal(dim1=-2, dim2=-1).sqrt()
    _loss(mean, std, target).backward()


def handwritten_step(mean_p, raw, phi, d: int, target) -> None:
    mean_w, chol = _head(mean_p, raw)
    b, n = mean_w.shape
    nf = n // d
    # (B, d, Nf), (T, Nf) -> (B, T, d)
    mean = torch.einsum("bjf,tf->btj", mean_w.view(b, d, nf), phi)
    lj = chol.view(b, d, nf, n)  # DoF j's rows of L
    blocks = lj @ lj.mT  # (B, d, Nf, Nf): the diagonal DoF blocks of L L^T
    # (T, Nf), (B, d, Nf, Nf), (T, Nf) -> (B, T, d)
    var = torch.einsum("tf,bjfg,tg->btj", phi, blocks, phi)
    _loss(mean, var.sqrt(), target).backward()


def handwritten_full_step(mean_p, raw, phi, d: int, target) -> None:
    mean_w, chol = _head(mean_p, raw)
    b, n = mean_w.shape
    nf = n // d
    mean = torch.einsum("bjf,tf->btj", mean_w.view(b, d, nf), phi)
    cov = (chol @ chol.mT).view(b, d, nf, d, nf)
    # (T, Nf), (B, d, Nf, d, Nf), (T, Nf) -> (B, T, d, d): phi_t^T Sigma_ij phi_t
    marg = torch.einsum("tf,bifjg,tg->btij", phi, cov, phi)
    _loss(mean, marg.diagonal(dim1=-2, dim2=-1).sqrt(), target).backward()


def mp_pytorch_model(d: int, nf: int, dtype):
    from mp_pytorch.mp import MPFactory
    # a normalised RBF basis over the phase t/tau, no basis outside [0, 1]
    return MPFactory.init_mp("promp", {"num_basis": nf, "basis_bandwidth_factor": 2,
                                       "num_basis_outside": 0}, num_dof=d, tau=1.0,
                             dtype=dtype)


def mp_pytorch_step(mp, mean_p, raw, t, target, chunk: int) -> None:
    b = mean_p.shape[0]
    for s in range(0, b, chunk):
        e = min(b, s + chunk)
        mean_w, chol = _head(mean_p[s:e], raw[s:e])
        mp.update_inputs(times=t.expand(e - s, -1), params=mean_w, params_L=chol)
        pos, std = mp.get_traj_pos(), mp.get_traj_pos_std()
        # the loss of the chunk, weighted so the chunks sum to the whole batch's loss
        (_loss(pos, std, target[s:e]) * (e - s) / b).backward()


def run(args, dtype) -> dict:
    gen = torch.Generator().manual_seed(0)
    d, nf, b, steps = args.n_dof, args.n_basis, args.batch, args.steps
    n = d * nf
    basis = tp.GaussianBasis(nf, dtype=dtype)
    t = torch.linspace(0, 1, steps, dtype=dtype)
    phi = basis(t)  # (T, Nf), what the hand-written step is given
    target = 0.1 * torch.randn(b, steps, d, generator=gen, dtype=dtype)
    mean_p, raw = _params(b, n, dtype, gen)
    r = args.repeats
    steps = {
        "torchpromp": lambda: torchpromp_step(mean_p, raw, basis, t, target, True),
        "torchpromp, validate_args=False":
            lambda: torchpromp_step(mean_p, raw, basis, t, target, False),
        "hand-written einsum": lambda: handwritten_step(mean_p, raw, phi, d, target),
        "torchpromp cov=L L^T + marginals":
            lambda: torchpromp_dense_step(mean_p, raw, basis, t, target),
        "hand-written einsum, full marginals":
            lambda: handwritten_full_step(mean_p, raw, phi, d, target),
    }
    reps = {k: r for k in steps}
    for k in ("torchpromp cov=L L^T + marginals", "hand-written einsum, full marginals"):
        reps[k] = max(1, r // 3)
    if not args.no_mp and importlib.util.find_spec("mp_pytorch") is None:
        print("MP_PyTorch is not installed (pip install torchpromp[bench]): skipped")
        args.no_mp = True
    if not args.no_mp:
        mp = mp_pytorch_model(d, nf, dtype)
        steps["MP_PyTorch 0.1.4"] = lambda: mp_pytorch_step(mp, mean_p, raw, t, target,
                                                             args.mp_chunk)
        reps["MP_PyTorch 0.1.4"] = max(1, r // 5)
    runs = _time_interleaved(steps, reps)
    times = {k: _median(v) for k, v in runs.items()}
    tp_runs = runs["torchpromp"]
    ratios = {
        "torchpromp / hand-written (time)": _ratio(tp_runs, runs["hand-written einsum"]),
        "torchpromp marginals / hand-written full (time)":
            _ratio(runs["torchpromp cov=L L^T + marginals"],
                   runs["hand-written einsum, full marginals"]),
        "validation share of a step":
            max(0.0, 1.0 - _ratio(runs["torchpromp, validate_args=False"], tp_runs)),
    }
    if "MP_PyTorch 0.1.4" in runs:
        ratios["torchpromp speed-up over MP_PyTorch"] = _ratio(runs["MP_PyTorch 0.1.4"],
                                                               tp_runs)
    return {"step_s": times, "steps_per_s": {k: 1.0 / v for k, v in times.items()},
            "ratios": ratios}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--n-dof", type=int, default=7)
    ap.add_argument("--n-basis", type=int, default=10)
    ap.add_argument("--steps", type=int, default=100, help="time steps T")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--mp-chunk", type=int, default=128)
    ap.add_argument("--no-mp", action="store_true", help="skip MP_PyTorch")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--smoke", action="store_true", help="a tiny workload, a few seconds")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.smoke:
        args.batch, args.steps, args.repeats, args.mp_chunk = 8, 20, 2, 8
    torch.set_num_threads(1)
    out = {"workload": {"batch": args.batch, "n_dof": args.n_dof, "n_basis": args.n_basis,
                        "steps": args.steps, "threads": 1}, "results": {}}
    for name in args.dtypes.split(","):
        res = run(args, getattr(torch, name))
        out["results"][name] = res
        print(f"\n{name}: B = {args.batch}, d = {args.n_dof}, Nf = {args.n_basis}, "
              f"T = {args.steps}, forward + backward, one thread")
        print(f"{'method':36s} {'ms/step':>10s} {'steps/s':>10s}")
        for k, v in res["step_s"].items():
            print(f"{k:36s} {1e3 * v:10.2f} {1.0 / v:10.2f}")
        for k, v in res["ratios"].items():
            print(f"  {k}: {v:.3g}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()

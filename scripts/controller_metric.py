"""How closely the feedback controller's closed loop reproduces a ProMP, by metric.

For each case the exact closed-loop state covariance (``FeedbackController.moments``)
is compared with the ProMP's over the steps ``t_1 .. t_T``: the largest and the median
relative variance error, and the largest covariance error in correlation units
(``|P - Sigma|_ij / (sd_i sd_j)``), for the papers' ``metric="euclidean"``, the
``Sigma_{t+1}^-1`` weighted ``"state"`` (the default before) and ``"auto"`` (the default:
per ProMP the better of the two by that last number).

Cases: the planar recipe's prior (via-point pinned at t = 0.5, dt = 0.01); ProMPs fitted
to 20 and to 3 noisy sinusoid demonstrations (2 DoF, 6 basis functions, dt = 0.05; 3
demonstrations give a nearly rank-2 weight covariance); a weight covariance of exact
rank 2 (dt = 0.1).

    python scripts/controller_metric.py [--json PATH] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

import torchpromp as tp
from torchpromp.control import FeedbackController

F64 = torch.float64


def sinusoid_promp(n_demos: int, seed: int) -> tp.ProMP:
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, 60, dtype=F64)
    amp = 0.5 + 0.3 * torch.rand(n_demos, 1, 2, generator=g, dtype=F64)
    phase = 0.5 * torch.randn(n_demos, 1, 2, generator=g, dtype=F64)
    off = 0.2 * torch.randn(n_demos, 1, 2, generator=g, dtype=F64)
    demos = amp * torch.sin(2 * math.pi * t[None, :, None] * 0.8 + phase) + off
    demos = demos + 0.01 * torch.randn(demos.shape, generator=g, dtype=F64)
    return tp.ProMP.fit(t, demos, tp.GaussianBasis(6))


def cases(smoke: bool) -> dict[str, tuple[tp.ProMP, float]]:
    prior = tp.from_endpoints([0.0, 0.0], [0.4, 0.4], tp.GaussianBasis(12), 0.2,
                              fixed_t=[0.5])
    out = {"planar prior, pin, dt 0.01": (prior, 0.01)}
    p20 = sinusoid_promp(20, 0)
    out["20 demos, dt 0.05"] = (p20, 0.05)
    for seed in range(1 if smoke else 3):
        out[f"3 demos (seed {seed}), dt 0.05"] = (sinusoid_promp(3, seed), 0.05)
    low = 0.1 * torch.randn(p20.n_weights, 2, generator=torch.Generator().manual_seed(1),
                            dtype=F64)
    out["exact rank-2 cov, dt 0.1"] = (tp.ProMP(p20.mean, low @ low.mT, p20.basis,
                                                p20.duration), 0.1)
    return out


def errors(ctl: FeedbackController) -> dict[str, float]:
    p, s = ctl.moments()[1][1:], ctl.cov[1:]
    var_p, var_s = p.diagonal(dim1=-2, dim2=-1), s.diagonal(dim1=-2, dim2=-1)
    rel = (var_p - var_s).abs() / var_s.clamp_min(1e-300)  # (T, 2d)
    step = rel.amax(-1)  # (T,), step k + 1
    return {"var_max": float(step.max()), "var_median": float(step.median()),
            "cov_corr_max": float(ctl.moment_error()), "per_step": step.tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--smoke", action="store_true", help="a few seconds (CI)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = {}
    print(f"{'case':30s} {'metric':10s} {'var max %':>9s} {'var med %':>9s} "
          f"{'cov/(sd sd)':>11s}")
    for name, (promp, dt) in cases(args.smoke).items():
        rows[name] = {}
        for metric in ("euclidean", "state", "auto"):
            ctl = FeedbackController(promp, dt, metric=metric)
            e = errors(ctl)
            if metric == "auto":
                e["picked"] = "state" if bool(ctl.state_metric.all()) else "euclidean"
            rows[name][metric] = e
            picked = f"  ({e['picked']})" if metric == "auto" else ""
            print(f"{name:30s} {metric:10s} {100 * e['var_max']:9.2f} "
                  f"{100 * e['var_median']:9.2f} {e['cov_corr_max']:11.3f}{picked}")
    pin = rows["planar prior, pin, dt 0.01"]["auto"]["per_step"]  # index k: step k + 1
    print(f"planar prior, default metric: relative variance error at the pinned step "
          f"(t = 0.5) {100 * pin[49]:.2f} %, at steps 49 / 51 {100 * pin[48]:.2f} / "
          f"{100 * pin[50]:.2f} %, median over steps {100 * sorted(pin)[len(pin) // 2]:.2f} %")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()

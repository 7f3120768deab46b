"""One shard of the main job: sample contexts and obstacles, evaluate the contextual
ProMP, avoid the obstacles, check every recorded frame, and record the shard."""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor
from tqdm import tqdm

from ..avoid import avoid
from ..io import Recorder
from ..promp import ProMP
from .model import F64, Model, _targets_to_primitive, sample_targets
from .recipe import Recipe

SHARD_DONE = "done.json"


@dataclass
class ShardResult:
    index: int
    n: int
    status: Counter
    seconds: dict[str, float]
    feasible: int


# The convex solver enforces clearance on a grid of at most this many intervals,
# with the required distance inflated by CLEARANCE_SAFETY; every recorded frame is
# then checked against the true distance (see clearance_margin).
AVOID_INTERVALS = 40
CLEARANCE_SAFETY = 1.02


def _avoid(model: Model, dist: ProMP, obs: Tensor, radii: Tensor, t: Tensor):
    """Avoid the obstacles for every trajectory: weights ``(n, nw)``, status names."""
    o = model.recipe.obstacles
    clearance = CLEARANCE_SAFETY * (radii + o.clearance)  # (n, O)
    t = t[::max(1, (t.numel() - 1) // AVOID_INTERVALS)]
    if model.kin is None and o.mode == "paper":  # Eq. 16/18, all problems in one call
        res = avoid(dist, obs, clearance, metric=o.metric, mahalanobis=o.mahalanobis,
                    mode="paper")
        return res.weights, res.status_names()
    if model.kin is not None:  # Cartesian clearance of the flange through the kinematics
        from ..robots.taskspace import avoid_task

        def solve(i: int):
            return avoid_task(dist[i], model.kin, obs[i], clearance[i], t=t, metric=o.metric,
                              mahalanobis=o.mahalanobis)
    else:
        def solve(i: int):
            return avoid(dist[i], obs[i], clearance[i], metric=o.metric,
                         mahalanobis=o.mahalanobis, mode="trajectory", t=t)
    results = [solve(i) for i in range(dist.batch_shape[0])]  # cvxpy: one problem at a time
    return (torch.stack([r.weights for r in results]),
            [name for r in results for name in r.status_names()])


@torch.no_grad()
def clearance_margin(points: Tensor, obs: Tensor, radii: Tensor, recipe: Recipe) -> Tensor:
    """Smallest ``dist_M(point, obstacle) - (radius + clearance)`` over frames and
    obstacles, per trajectory: points ``(n, T, k)``, obs ``(n, O, k)`` -> ``(n,)``.
    ``dist_M`` uses the recipe's metric ``M = diag(v) / ||v||`` (paper Section IV)."""
    o = recipe.obstacles
    v = torch.ones(obs.shape[-1], dtype=obs.dtype) if o.metric is None else \
        torch.tensor(o.metric, dtype=obs.dtype)
    v = v / v.norm()
    diff = points[:, :, None, :] - obs[:, None, :, :]  # (n, T, O, k)
    dist = (diff.square() * v).sum(-1).sqrt()
    return (dist - (radii + o.clearance)[:, None, :]).amin((1, 2))


@torch.no_grad()
def run_shard(model: Model, index: int, n: int, seed: int, shard_dir: Path,
              progress: tqdm | None = None) -> ShardResult:
    """Generate shard ``index`` (``n`` trajectories from ``seed``) into ``shard_dir``."""
    recipe = model.recipe
    secs: Counter = Counter()
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        secs[stage] += now - clock
        clock = now

    gen = torch.Generator().manual_seed(seed)
    t = recipe.times(F64)
    targets = sample_targets(recipe, n, prior=model.prior, generator=gen)  # (n, P, k)
    obs, radii = recipe.obstacles.sample(n, gen)
    y = _targets_to_primitive(model, targets)
    lap("context")
    # the contextual ProMP of every context in one call (Eq. 11); xi = 1 shares Eq. 13's
    # covariance, which the model computed once
    means = model.ctx.mean_of(y)
    dist = ProMP(means, model.primitive.cov, model.prior.basis, model.prior.duration,
                 validate=False)
    lap("conditioning")
    if recipe.obstacles.count:
        weights, status = _avoid(model, dist, obs, radii, t)
    else:
        weights, status = means, ["NO_OBSTACLES"] * n
    lap("avoidance")
    feasible = torch.isfinite(weights).all(-1)
    # an infeasible problem keeps the unavoided mean, marked as such
    weights = torch.where(feasible[:, None], weights, means)
    q = dist.trajectory(weights, t)
    qd = dist.trajectory(weights, t, observe="velocity")
    ee = tube = None
    if model.kin is not None:
        from ..robots.taskspace import task_marginals

        ee = model.kin.flange_position(q)
        tube_mean, tube_cov = task_marginals(dist, model.kin, t)
        tube = (tube_mean, tube_cov.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt())
    elif recipe.n_dof in (2, 3):
        ee = q
        m, c = dist.marginals(t)
        tube = (m, c.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt())
    if recipe.obstacles.count:
        # every recorded frame is checked, whatever the solver promised (paper mode
        # holds the clearance at one time only)
        margin = clearance_margin(ee if model.kin is not None else q, obs, radii, recipe)
        violated = feasible & (margin < -1e-6)
        status = ["CLEARANCE_VIOLATED" if v else s for s, v in zip(status, violated.tolist(),
                                                                   strict=True)]
        feasible = feasible & ~violated
    lap("kinematics")

    shard_dir.mkdir(parents=True, exist_ok=True)
    meta = {"recipe": recipe.source, "seed": str(recipe.seed), "shard": str(index),
            "shard_seed": str(seed)}
    mcap_path = shard_dir / "trajectories.mcap"
    with Recorder(mcap_path, meta, **_recorder_options(model)) as rec:
        pid = rec.add_primitive(model.primitive, name=recipe.name)
        for i in range(n):
            rec.write_trajectory(
                t, q[i], qd[i], primitive=pid,
                context={"targets": targets[i], "y": y[i]},
                obstacles=obs[i] if recipe.obstacles.count else None,
                obstacle_radii=radii[i] if recipe.obstacles.count else None,
                status=status[i].lower(), ee_path=None if ee is None else ee[i],
                tube=None if tube is None else (tube[0][i], tube[1][i]),
                weights=weights[i], mean=means[i],
                info={"shard": index, "feasible": bool(feasible[i])})
            if progress is not None:
                progress.update(1)
    lap("recording")
    result = ShardResult(index, n, Counter(s.lower() for s in status), dict(secs),
                         int(feasible.sum()))
    (shard_dir / SHARD_DONE).write_text(json.dumps(
        {"index": index, "n": n, "seed": seed, "feasible": result.feasible,
         "status": dict(result.status), "seconds": result.seconds}, indent=1))
    return result


def _recorder_options(model: Model) -> dict:
    """Joint names and URDF for Foxglove's URDF layer (WAM recipes)."""
    if model.kin is None:
        return {}
    from ..robots import wam7_urdf

    return {"robot_joint_names": model.kin.joint_names, "robot_description": wam7_urdf()}


def _load_done(shard_dir: Path) -> ShardResult | None:
    done = shard_dir / SHARD_DONE
    if not done.is_file():
        return None
    d = json.loads(done.read_text())
    return ShardResult(d["index"], d["n"], Counter(d["status"]), d["seconds"], d["feasible"])


"""One shard of the main job: sample contexts and obstacles, evaluate the contextual
ProMP, avoid the obstacles, check every recorded frame, and record the shard."""

from __future__ import annotations

import json
import math
import sys
import time
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor
from tqdm import tqdm

from ..avoid import avoid
from ..io import Recorder
from ..promp import ProMP
from .model import F64, Model, _targets_to_primitive, sample_targets
from .outdir import atomic_write_text, read_json
from .recipe import Recipe

SHARD_DONE = "done.json"
#: the progress bar's description between shards
PROGRESS_DESC = "trajectories"


@dataclass
class ShardResult:
    index: int
    n: int
    status: Counter
    seconds: dict[str, float]
    feasible: int
    # whole-arm margin per trajectory: 8 B each (as Python floats in a list, 32 B)
    min_margin: array = field(default_factory=lambda: array("d"))
    peak_rss_mb: dict[str, float] = field(default_factory=dict)  # at each stage's end


# The convex solver enforces clearance on a grid of at most this many intervals,
# with the required distance inflated by CLEARANCE_SAFETY; every recorded frame is
# then checked against the true distance (see clearance_margin).
AVOID_INTERVALS = 40
CLEARANCE_SAFETY = 1.02
# SCP iterations per start: twice avoid()'s default, the long tail of the default
# recipe's reaches (5 of 400 NOT_CONVERGED at 30, none at 60, for 5 % more time).
SCP_MAX_ITER = 60
# A lifted recipe's flange keeps this much more than the hand's radius in the plane:
# the lower forearm leans a few centimetres from the flange's vertical (3 cm: 95.2 % of
# 520 reaches solved over five seeds; 4.5 cm: 96.7 %; 6 cm starts to miss targets).
LIFT_MARGIN = 0.045
# A lifted reach must pass its exploration targets (its end point) within this (m).
TARGET_TOL = 0.01
# Joint steps above this per frame (rad) mean the lift changed branch: not solved.
MAX_JOINT_STEP = 0.25
# Upward push over standing obstacles (lift_plane's rise) for the upper arm: at full
# reach its elbow hangs low, and rising (the elbow's swivel up) is its way out.
RISE = 1.0
RISERS = ("wam_link3",)


def _metric_clearance(o, required: Tensor, k: int) -> tuple[Tensor, tuple | None]:
    """The recipe's clearance and metric ``v`` as :func:`torchpromp.avoid.avoid` takes
    them, with ``metric_norm=o.metric_norm`` (Euclidean ``M = diag(v)`` or the paper's
    ``diag(v) / ||v||``): the same convention, so nothing to convert."""
    return required, tuple(o.metric or (1.0,) * k)


def _avoid(model: Model, dist: ProMP, obs: Tensor, radii: Tensor, t: Tensor):
    """Avoid the obstacles for every trajectory: weights ``(n, nw)``, status names.

    Planar and lifted (WAM in the plane) recipes avoid in the primitive's space; for
    a lifted recipe the flange's required distance adds the hand's (and tool's)
    radius, the rest of the arm is kept clear by the lift. A joint-space WAM recipe
    avoids through the kinematics, with every arm point when ``whole_arm``."""
    recipe, o = model.recipe, model.recipe.obstacles
    extra = model.hand_radius + LIFT_MARGIN if recipe.lifted else 0.0
    required = CLEARANCE_SAFETY * (radii + o.clearance + extra)  # (n, O)
    t = t[::max(1, (t.numel() - 1) // AVOID_INTERVALS)]
    if model.kin is not None and not recipe.lifted:
        from ..robots.taskspace import avoid_task

        points, clear = model.arm_points, required[:, None, :]  # (n, 1, O)
        if points is not None:  # each arm point's own radius
            clear = clear + CLEARANCE_SAFETY * model.arm_radii[None, :, None]
            if o.shape == "cylinder":
                # the horizontal distance is exact for points inside the height band;
                # points that stay above it on the mean keep only a token clearance
                # (the every-frame check uses the true geometry)
                z = model.kin.points(dist.mean_trajectory(t), points)[..., 2]  # (n, T, P)
                top = obs[:, None, None, :, 2] + o.top + model.arm_radii[None, None, :, None]
                above = (z[..., None] > top).all(1)  # (n, P, O)
                clear = torch.where(above, torch.full_like(clear, 1e-6), clear)
        clear, v = _metric_clearance(o, clear, 3)

        def solve(i: int):
            return avoid_task(dist[i], model.kin, obs[i], clear[i], points=points, t=t,
                              metric=v, metric_norm=o.metric_norm, mahalanobis=o.mahalanobis)
    else:
        clear, v = _metric_clearance(o, required, obs.shape[-1])
        if o.mode == "paper":  # Eq. 16/18, all problems in one call
            res = avoid(dist, obs, clear, metric=v, metric_norm=o.metric_norm,
                        mahalanobis=o.mahalanobis, mode="paper")
            return res.weights, res.status_names()

        # the whole shard in one batched SCP, each problem with its own clearance; the
        # batched subproblem solver by name (not "auto", whose choice depends on the
        # batch's size), so that a shard's answer never depends on where it ran
        res = avoid(dist, obs, clear[:, None, :], metric=v, metric_norm=o.metric_norm,
                    mahalanobis=o.mahalanobis, mode="trajectory", t=t, objective=o.objective,
                    solver="batched", max_iter=SCP_MAX_ITER)
        return res.weights, res.status_names()
    # avoid_task takes one clearance for the batch: one call per trajectory
    results = [solve(i) for i in range(dist.batch_shape[0])]
    return (torch.stack([r.weights for r in results]),
            [name for r in results for name in r.status_names()])


@torch.no_grad()
def clearance_margin(points: Tensor, obs: Tensor, radii: Tensor, recipe: Recipe) -> Tensor:
    """Smallest ``dist(point, obstacle) - (radius + clearance)`` over frames and
    obstacles, per trajectory, in the recipe's metric: points ``(n, T, k)``, obs
    ``(n, O, k)`` -> ``(n,)`` (planar recipes; the arm uses :func:`arm_margin`)."""
    o = recipe.obstacles
    w = o.metric_weights() or (1.0,) * obs.shape[-1]
    if o.metric is None and o.metric_norm == "paper":
        w = tuple(x / math.sqrt(len(w)) for x in w)
    w = torch.tensor(w, dtype=obs.dtype)
    diff = points[:, :, None, :] - obs[:, None, :, :]  # (n, T, O, k)
    dist = (diff.square() * w).sum(-1).sqrt()
    return (dist - (radii + o.clearance)[:, None, :]).amin((1, 2))


@torch.no_grad()
def arm_margin(model: Model, q: Tensor, obs3: Tensor, radii: Tensor) -> Tensor:
    """Whole-arm margin per frame ``(n, T)``: the smallest true distance of every arm
    point to every obstacle (sphere or vertical cylinder) minus its link radius and
    the recipe's clearance. q ``(n, T, 7)``, obs3 ``(n, O, 3)``, radii ``(n, O)``."""
    from ..robots.clearance import obstacle_distance

    o = model.recipe.obstacles
    pts = model.kin.points(q, model.arm_points)  # (n, T, P, 3)
    d = obstacle_distance(pts, obs3[:, None], radii[:, None], o.shape, o.bottom, o.top)
    return (d - model.arm_radii[:, None] - o.clearance).amin((-2, -1))


# A lift that fails (IK lost, or a link inside a clearance) is tried again from each of
# these variants of its null-space goals, all in one batched lift, and keeps the best:
# the elbow started on the obstacles' other side, or held to its start posture's swivel
# 20 times harder (lift_plane's posture). Over 1,100 default-recipe reaches: 98.6 %
# solved with the first alone, 98.9 % with the stiff posture for every reach, 99.5 %
# with it as a retry (it clears 10 of the 15 that the default posture leaves inside).
RETRIES = ({"other_side": True}, {"posture": 1.0})


def _lift(model: Model, xy: Tensor, obs3: Tensor, radii: Tensor,
          other_side: bool | Tensor = False, posture: float | Tensor | None = None):
    """Plane paths ``(n, T, 2)`` -> joints ``(n, T, 7)`` by differential IK, the arm kept
    clear in the null space; returns the :class:`~torchpromp.robots.ik.PlaneLift`.
    ``other_side`` (a bool or one per path ``(n,)``): start from the posture with the
    elbow on the other side; ``posture``: lift_plane's posture weight (or one per path)."""
    from ..robots.ik import lift_plane
    from ..robots.wam import wam7_mirror_posture

    o, ts = model.recipe.obstacles, model.recipe.task_space
    kw = {} if posture is None else {"posture": posture}
    home = model.q_home.expand(xy.shape[0], -1)
    if model.arm_points is not None and o.count:
        kw.update(points=model.arm_points, point_radii=model.arm_radii, obstacles=obs3,
                  obstacle_radii=radii, shape=o.shape, bottom=o.bottom, top=o.top,
                  clearance=o.clearance)
        if o.shape == "cylinder":  # the upper arm can rise over a bottle's top
            kw["rise"] = torch.tensor([RISE * (n in RISERS) for n in model.arm_points.links],
                                      dtype=xy.dtype, device=xy.device)
        # the elbow swings away from the obstacles: q_home's side (its elbow's y) where
        # the flange passes the nearest obstacle on that side, the mirror image else
        d = (xy[:, :, None, :] - obs3[:, None, :, :2]).norm(dim=-1) - radii[:, None]  # (n,T,O)
        k = d.flatten(1).argmin(1)
        frame, which = k // d.shape[2], k % d.shape[2]
        rows = torch.arange(xy.shape[0], device=xy.device)
        side = xy[rows, frame, 1] - obs3[rows, which, 1]  # > 0: flange passes at +y
        elbow_y = float(model.kin.points(model.q_home, model.arm_points)[
            model.arm_points.links.index("wam_link4"), 1])
        flip = ((side * elbow_y) < 0) != torch.as_tensor(other_side, device=xy.device)
        home = torch.where(flip[:, None], wam7_mirror_posture(home), home)
    return lift_plane(model.kin, xy, ts.height, home, **kw)


def _retry_lift(model: Model, plane: Tensor, obs3: Tensor, radii: Tensor, q: Tensor,
                lost: Tensor, feasible: Tensor) -> tuple[Tensor, Tensor]:
    """A lift that failed (IK lost) or leaves a link inside a clearance is lifted again
    from every variant in :data:`RETRIES` (one batched call); it keeps the variant with
    the largest whole-arm margin where that is better than its own."""
    margin = arm_margin(model, q, obs3, radii).amin(-1)  # (n,) the true geometry
    redo = (feasible & (lost | (margin < -1e-6))).nonzero().squeeze(-1)
    if redo.numel() == 0:
        return q, lost
    from ..robots.ik import POSTURE

    k, r = len(RETRIES), redo.numel()
    rows = redo.repeat(k)  # variant-major: (k * r,)
    sides = torch.tensor([bool(v.get("other_side", False)) for v in RETRIES],
                         device=plane.device)
    postures = torch.tensor([float(v.get("posture", POSTURE)) for v in RETRIES],
                            dtype=plane.dtype, device=plane.device)
    again = _lift(model, plane[rows], obs3[rows], radii[rows],
                  other_side=sides.repeat_interleave(r), posture=postures.repeat_interleave(r))
    score = torch.where(_lift_lost(again), -math.inf,
                        arm_margin(model, again.q, obs3[rows], radii[rows]).amin(-1))
    best_score, best = score.view(k, r).max(0)  # per failed lift, over the variants
    own = torch.where(lost[redo], -math.inf, margin[redo])
    better = best_score > own
    pick = (best * r + torch.arange(r, device=plane.device))[better]
    q, lost = q.clone(), lost.clone()
    q[redo[better]] = again.q[pick]
    lost[redo[better]] = False
    return q, lost


def _lift_lost(lifted) -> Tensor:
    """``(n,)``: the flange left the plane, or the arm jumped between IK branches."""
    return (lifted.plane_error.amax(-1) > 1e-3) | \
        (lifted.q.diff(dim=1).abs().amax((1, 2)) > MAX_JOINT_STEP)


@torch.no_grad()
def run_shard(model: Model, index: int, n: int, seed: int, shard_dir: Path,
              progress: tqdm | None = None) -> ShardResult:
    """Generate shard ``index`` (``n`` trajectories from ``seed``) into ``shard_dir``."""
    recipe = model.recipe
    secs: Counter = Counter()
    rss: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str, next_stage: str | None = None) -> None:
        nonlocal clock
        now = time.perf_counter()
        secs[stage] += now - clock
        rss[stage] = peak_rss_mb()
        clock = now
        if progress is not None:  # a shard's trajectories finish together: say what runs
            progress.set_description_str(f"shard {index}: {next_stage}" if next_stage
                                         else PROGRESS_DESC)

    if progress is not None:
        progress.set_description_str(f"shard {index}: sampling the contexts")
    gen = torch.Generator().manual_seed(seed)
    t = recipe.times(F64)
    targets = sample_targets(recipe, n, prior=model.prior, generator=gen)  # (n, P, k)
    obs, radii = recipe.obstacles.sample(n, gen)
    lo, hi = recipe.xi
    xi = None
    if lo != hi:  # each trajectory's confidence in its exploration points (Eq. 13)
        xi = lo + (hi - lo) * torch.rand(n, len(recipe.explore), dtype=F64, generator=gen)
    y = _targets_to_primitive(model, targets)
    lap("context", "conditioning")
    # the contextual ProMP of every context in one call (Eq. 11); a shared xi shares
    # Eq. 13's covariance, which the model computed once
    means = model.ctx.mean_of(y)
    if xi is None and lo == 1.0:
        cov = model.primitive.cov
    else:
        cov = model.ctx(y, xi if xi is not None else torch.full(
            (n, len(recipe.explore)), lo, dtype=F64)).cov
    dist = ProMP(means, cov, model.prior.basis, model.prior.duration, validate=False)
    lap("conditioning", "avoiding the obstacles")
    if recipe.obstacles.count:
        weights, status = _avoid(model, dist, obs, radii, t)
    else:
        weights, status = means, ["NO_OBSTACLES"] * n
    lap("avoidance", "lifting to the joints" if recipe.lifted else "checking the frames")
    feasible = torch.isfinite(weights).all(-1)
    # an infeasible problem keeps the unavoided mean, marked as such
    weights = torch.where(feasible[:, None], weights, means)
    y_path = dist.trajectory(weights, t=t)
    ee = tube = plane = None
    margin = torch.full((n,), math.inf, dtype=F64)
    if recipe.lifted:
        plane = y_path
        h = recipe.task_space.height
        obs3 = torch.cat([obs, torch.full_like(obs[..., :1], h)], -1) if recipe.obstacles.count \
            else obs
        lifted = _lift(model, plane, obs3, radii)
        q, lost = lifted.q, _lift_lost(lifted)
        if recipe.obstacles.count and model.arm_points is not None:
            q, lost = _retry_lift(model, plane, obs3, radii, q, lost, feasible)
        qd = torch.gradient(q, spacing=1.0 / recipe.fps, dim=1, edge_order=2)[0]
        status = ["IK_FAILED" if b and f else s for s, b, f in
                  zip(status, lost.tolist(), feasible.tolist(), strict=True)]
        feasible = feasible & ~lost
        # the reach must go where its context says: the plane path at the exploration
        # times within TARGET_TOL of the targets (the avoidance may not move them)
        tp_ = torch.tensor(recipe.explore_t, dtype=F64)
        miss = (dist.trajectory(weights, t=tp_) - targets).norm(dim=-1).amax(-1)  # (n,)
        missed = feasible & (miss > TARGET_TOL)
        status = ["TARGET_MISSED" if b else s for s, b in zip(status, missed.tolist(),
                                                              strict=True)]
        feasible = feasible & ~missed
        ee = model.kin.flange_position(q)
        m, c = dist.marginals(t)
        std = c.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
        tube = (torch.cat([m, torch.full_like(m[..., :1], h)], -1),
                torch.cat([std, torch.zeros_like(std[..., :1])], -1))
    else:
        q = y_path
        qd = dist.trajectory(weights, t=t, observe="velocity")
        obs3 = obs
    if model.kin is not None and not recipe.lifted:
        from ..robots.taskspace import task_marginals

        ee = model.kin.flange_position(q)
        tube_mean, tube_cov = task_marginals(dist, model.kin, t)
        tube = (tube_mean, tube_cov.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt())
    elif recipe.n_dof in (2, 3) and model.kin is None:
        ee = q
        m, c = dist.marginals(t)
        tube = (m, c.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt())
    if recipe.obstacles.count:
        # every recorded frame is checked with the true geometry, whatever the solver
        # promised (paper mode holds the clearance at one time only)
        if model.arm_points is not None:
            margin = arm_margin(model, q, obs3, radii).amin(-1)
        elif model.kin is not None:
            margin = clearance_margin(ee, obs, radii, recipe)
        else:
            margin = clearance_margin(q, obs, radii, recipe)
        violated = feasible & (margin < -1e-6)
        status = ["CLEARANCE_VIOLATED" if v else s for s, v in zip(status, violated.tolist(),
                                                                   strict=True)]
        feasible = feasible & ~violated
    lap("kinematics", "recording")

    shard_dir.mkdir(parents=True, exist_ok=True)
    meta = {"recipe": recipe.source, "seed": str(recipe.seed), "shard": str(index),
            "shard_seed": str(seed)}
    mcap_path = shard_dir / "trajectories.mcap"
    with Recorder(mcap_path, meta, **_recorder_options(model)) as rec:
        pid = rec.add_primitive(model.primitive, name=recipe.name)
        for i in range(n):
            context = {"targets": targets[i], "y": y[i]}
            if xi is not None:
                context["xi"] = xi[i]
            if plane is not None:  # the plane primitive's path; q is its lift
                context["plane_path"] = plane[i]
            info = {"shard": index, "feasible": bool(feasible[i])}
            if recipe.obstacles.count:
                info["min_margin"] = float(margin[i])
            if plane is not None:
                info["target_error"] = float(miss[i])
            rec.write_trajectory(
                t, q[i], qd[i], primitive=pid, context=context,
                obstacles=obs[i] if recipe.obstacles.count else None,
                obstacle_radii=radii[i] if recipe.obstacles.count else None,
                status=status[i].lower(), ee_path=None if ee is None else ee[i],
                tube=None if tube is None else (tube[0][i], tube[1][i]),
                weights=weights[i], mean=means[i], info=info)
            if progress is not None:
                progress.update(1)
    lap("recording")
    margins = margin.tolist() if recipe.obstacles.count else []
    result = ShardResult(index, n, Counter(s.lower() for s in status), dict(secs),
                         int(feasible.sum()), array("d", margins), rss)
    atomic_write_text(shard_dir / SHARD_DONE, json.dumps(
        {"index": index, "n": n, "seed": seed, "feasible": result.feasible,
         "status": dict(result.status), "seconds": result.seconds,
         "min_margin": margins, "peak_rss_mb": rss}, indent=1))
    return result


def _recorder_options(model: Model) -> dict:
    """Joint names and URDF for Foxglove's URDF layer (WAM recipes)."""
    if model.kin is None:
        return {}
    from ..robots import wam7_urdf

    return {"robot_joint_names": model.kin.joint_names, "robot_description": wam7_urdf()}


def _load_done(shard_dir: Path) -> ShardResult | None:
    """The finished shard in ``shard_dir``; None (redo it) when its marker is missing or
    damaged, or its recording is gone."""
    d = read_json(shard_dir / SHARD_DONE)
    if d is None or not (shard_dir / "trajectories.mcap").is_file():
        return None
    try:
        return ShardResult(int(d["index"]), int(d["n"]), Counter(d["status"]),
                           dict(d["seconds"]), int(d["feasible"]),
                           array("d", map(float, d.get("min_margin", []))),
                           dict(d.get("peak_rss_mb", {})))
    except (KeyError, TypeError, ValueError):
        return None


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, in MB (0 where the OS does not say)."""
    try:
        import resource
    except ImportError:  # Windows
        return 0.0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KiB else


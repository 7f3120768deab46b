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
from .model import F64, Model, _targets_to_primitive, pin_ends, sample_targets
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
    # the largest |qdot| (rad/s) and |qddot| (rad/s^2) of the solved trajectories, and
    # the largest over all of them as a fraction of the robot's limits (None: no robot)
    joint_rates: dict[str, float] | None = None


# The convex solver enforces clearance on a grid of at most this many intervals,
# with the required distance inflated by CLEARANCE_SAFETY; every recorded frame is
# then checked against the true distance (see clearance_margin).
AVOID_INTERVALS = 40
CLEARANCE_SAFETY = 1.02
# SCP iterations per start: twice avoid()'s default, the long tail of the default
# recipe's reaches (5 of 400 NOT_CONVERGED at 30, none at 60, for 5 % more time).
SCP_MAX_ITER = 60
# The trajectory-mode SCP's subproblem solver, by name (not "auto", whose choice
# depends on the device): a shard's answer never depends on where it ran.
AVOID_SOLVER = "daqp"
# A lifted recipe's flange keeps this much more than the hand's radius in the plane:
# the lower forearm leans a few centimetres from the flange's vertical, which the plane
# cannot see (with the swivel lift, 3 cm solved 93.3 % and 4.5 cm 96.0 % of 300 reaches
# over three seeds, on a wider scene than the default's; re-avoiding the failures with
# 8 cm changed none of them).
LIFT_MARGIN = 0.045
# A lifted reach must pass its exploration targets (its end point) within this (m).
TARGET_TOL = 0.01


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

        # the whole shard in one SCP call, each problem with its own clearance, and the
        # subproblem solver by name (AVOID_SOLVER)
        res = avoid(dist, obs, clear[:, None, :], metric=v, metric_norm=o.metric_norm,
                    mahalanobis=o.mahalanobis, mode="trajectory", t=t, objective=o.objective,
                    solver=AVOID_SOLVER, max_iter=SCP_MAX_ITER)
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


# A lift whose swivel search finds no clear path (or whose smoothed swivel cuts into a
# clearance, or whose joints move faster than the robot's limits) is lifted again from
# each of these variants and keeps the one with the best score (:func:`_lift_score`):
# the elbow's other side (the mirrored start), a swivel that may turn twice as fast (the
# joint speed check then says whether the arm can), the same side with a wider search
# buffer (room for the smoothing, and a wider elbow path that often turns joint 1 more
# gently), half the swivel rate, the other side with the wider buffer, and the elbow
# raised 0.6 rad towards the top after the start (where the path swings round the
# shoulder, joint 1 then turns less: on the default recipe, every reach left over
# joint 1's acceleration limit by the others, 0.66-0.82 of it with the same margins).
RETRIES = ({"other_side": True}, {"max_rate": 2.0}, {"buffer": 0.025}, {"max_rate": 0.5},
           {"other_side": True, "buffer": 0.025}, {"raise_elbow": 0.6})
#: A retry's score counts a joint RATE_SCORE metres of clearance short for each limit's
#: worth it moves too fast (10 % over a speed or acceleration limit ranks as 1 mm
#: into a clearance): a lift that is clear and within the limits always wins.
RATE_SCORE = 0.01
# The swivel search's clearance buffer (m) on its first try, and its largest swivel rate.
LIFT_BUFFER = 0.01
LIFT_MAX_RATE = 1.0


def _preferred_branch(model: Model, xy: Tensor, obs3: Tensor, radii: Tensor) -> Tensor:
    """``(n,)`` start branch per path: the elbow swings away from the obstacles, on
    ``q_home``'s side (branch 0) where the flange passes the nearest obstacle on that
    side, the mirrored start (1) else."""
    if not model.recipe.obstacles.count:
        return torch.zeros(xy.shape[0], dtype=torch.long, device=xy.device)
    d = (xy[:, :, None, :] - obs3[:, None, :, :2]).norm(dim=-1) - radii[:, None]  # (n,T,O)
    k = d.flatten(1).argmin(1)
    frame, which = k // d.shape[2], k % d.shape[2]
    rows = torch.arange(xy.shape[0], device=xy.device)
    side = xy[rows, frame, 1] - obs3[rows, which, 1]  # > 0: the flange passes at +y
    from ..robots.wam_ik import elbow_points

    elbow_y = float(elbow_points(model.starts[0].posture)[0][1])
    return ((side * elbow_y) < 0).long()


def _lift(model: Model, xy: Tensor, xy_dot: Tensor, obs3: Tensor, radii: Tensor,
          branch: Tensor, buffer: float | Tensor = LIFT_BUFFER,
          max_rate: float | Tensor = LIFT_MAX_RATE, raise_elbow: float | Tensor = 0.0):
    """Plane paths and their velocities ``(n, T, 2)`` -> the
    :class:`~torchpromp.robots.lift.SwivelLift` of the closed-form WAM IK, each path
    from the start of its ``branch (n,)``; the search's options a float or one per path
    (:func:`~torchpromp.robots.lift.lift_swivel`)."""
    from ..robots.lift import lift_swivel

    o, recipe = model.recipe.obstacles, model.recipe
    kw = {}
    if model.arm_points is not None and o.count:
        kw = dict(points=model.arm_points, point_radii=model.arm_radii, obstacles=obs3,
                  obstacle_radii=radii, shape=o.shape, bottom=o.bottom, top=o.top,
                  clearance=o.clearance)
    return lift_swivel(xy, xy_dot, recipe.task_space.height, recipe.duration,
                       model.starts, branch, buffer=buffer, max_rate=max_rate,
                       raise_elbow=raise_elbow,
                       base_offset=torch.tensor(recipe.task_space.base_offset, dtype=xy.dtype),
                       **kw)


def _lift_score(model: Model, lifted) -> Tensor:
    """``(n,)``: the smallest whole-arm margin over the frames where the joints keep
    their speed and acceleration limits; where they do not, the margin's shortfall (if
    any) and :data:`RATE_SCORE` per limit's worth over (< 0); ``-inf`` where the lift
    left the joint limits or the arm's reach (``inf`` margins: no obstacles)."""
    ok = lifted.in_limits.all(-1) & torch.isfinite(lifted.q).all((-2, -1))
    speed, accel = _rate_ratios(model, torch.where(torch.isfinite(lifted.qd), lifted.qd, 0.0))
    over = (torch.maximum(speed, accel) - 1).clamp_min(0)
    margin = lifted.margin.amin(-1)
    score = torch.where(over > 0, margin.clamp_max(0) - RATE_SCORE * over, margin)
    return torch.where(ok, score, -math.inf)


def _lift_all(model: Model, plane: Tensor, plane_dot: Tensor, obs3: Tensor, radii: Tensor,
              feasible: Tensor) -> dict[str, Tensor]:
    """Lift every path (:func:`_lift`), retry the failures with each of :data:`RETRIES`
    (all in one batched call) and keep each one's best. Returns q, qd, swivel ``(n, T)``,
    branch ``(n,)``, the score of :func:`_lift_score` and the whole-arm margin ``(n,)``
    (the smallest over the frames, from the closed form's skeleton: the same points and
    distances as :func:`arm_margin`'s forward kinematics, to 1e-12). Without arm points
    (nothing to keep clear) nothing is retried."""
    branch = _preferred_branch(model, plane, obs3, radii)
    first = _lift(model, plane, plane_dot, obs3, radii, branch)
    out = {"q": first.q, "qd": first.qd, "swivel": first.swivel, "branch": branch,
           "score": _lift_score(model, first), "margin": first.margin.amin(-1)}
    redo = (feasible & (out["score"] < -1e-6)).nonzero().squeeze(-1)
    if redo.numel() == 0 or model.arm_points is None:
        return out
    # every variant of every failure in one batched lift (variant-major), each path's
    # search with its own branch, buffer, swivel rate and raised elbow
    n_v, n_r, dev = len(RETRIES), redo.numel(), plane.device
    rows = redo.repeat(n_v)

    def per_row(key: str, default, dtype: torch.dtype = plane.dtype) -> Tensor:
        return torch.tensor([v.get(key, default) for v in RETRIES], dtype=dtype,
                            device=dev).repeat_interleave(n_r)

    other = per_row("other_side", False, torch.bool)
    again_branch = torch.where(other, 1 - branch[rows], branch[rows])
    again = _lift(model, plane[rows], plane_dot[rows], obs3[rows], radii[rows], again_branch,
                  per_row("buffer", LIFT_BUFFER), per_row("max_rate", LIFT_MAX_RATE),
                  per_row("raise_elbow", 0.0))
    score = _lift_score(model, again).reshape(n_v, n_r)
    # each failure keeps the first variant of the best score, if it beats its first lift
    best, pick = score.max(0)
    better = best > out["score"][redo]
    src = (pick * n_r + torch.arange(n_r, device=dev))[better]  # rows of the batched lift
    dst = redo[better]
    out = {key: v.clone() for key, v in out.items()}
    out["q"][dst], out["qd"][dst], out["swivel"][dst] = again.q[src], again.qd[src], \
        again.swivel[src]
    out["branch"][dst], out["score"][dst] = again_branch[src], best[better]
    out["margin"][dst] = again.margin.amin(-1)[src]
    return out


@torch.no_grad()
def run_shard(model: Model, index: int, n: int, seed: int, shard_dir: Path,
              progress: tqdm | None = None) -> ShardResult:
    """Generate shard ``index`` (``n`` trajectories from ``seed``) into ``shard_dir``."""
    recipe = model.recipe
    secs: Counter = Counter()
    rss: dict[str, float] = {}
    clock = time.perf_counter()

    shown = 0  # trajectories' worth of this shard's work the bar has shown

    def advance(fraction: float) -> None:
        """Move the bar to ``fraction`` of this shard's work (whole trajectories)."""
        nonlocal shown
        if progress is not None:
            now = round(fraction * n)
            progress.update(now - shown)
            shown = now

    def lap(stage: str, next_stage: str | None = None) -> None:
        nonlocal clock
        now = time.perf_counter()
        secs[stage] += now - clock
        rss[stage] = peak_rss_mb()
        clock = now
        if progress is not None:  # a shard's trajectories finish together: say what runs
            advance(_WORK_DONE_AFTER.get(stage, shown / max(n, 1)))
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
    dist = pin_ends(model, ProMP(means, cov, model.prior.basis, model.prior.duration,
                                 validate=False))
    means = dist.mean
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
    ee = tube = plane = swivel = branch = None
    margin = torch.full((n,), math.inf, dtype=F64)
    if recipe.lifted:
        plane = y_path
        h = recipe.task_space.height
        obs3 = torch.cat([obs, torch.full_like(obs[..., :1], h)], -1) if recipe.obstacles.count \
            else obs
        lifted = _lift_all(model, plane, dist.trajectory(weights, t=t, observe="velocity"), obs3,
                           radii, feasible)
        q, qd, swivel, branch = lifted["q"], lifted["qd"], lifted["swivel"], lifted["branch"]
        lap("lift", "checking the frames")
        lost = lifted["score"] == -math.inf  # out of reach or of the joint limits
        status = ["IK_FAILED" if b and f else s for s, b, f in
                  zip(status, lost.tolist(), feasible.tolist(), strict=True)]
        feasible = feasible & ~lost
        q = torch.where(torch.isfinite(q), q, 0.0)  # recorded, marked IK_FAILED
        qd = torch.where(torch.isfinite(qd), qd, 0.0)
        # the reach must go where its context says: the plane path at the exploration
        # times within TARGET_TOL of the targets (the avoidance may not move them)
        tp_ = torch.tensor(recipe.explore_t, dtype=F64)
        miss = (dist.trajectory(weights, t=tp_) - targets).norm(dim=-1).amax(-1)  # (n,)
        missed = feasible & (miss > TARGET_TOL)
        status = ["TARGET_MISSED" if b else s for s, b in zip(status, missed.tolist(),
                                                              strict=True)]
        feasible = feasible & ~missed
        # the closed form puts the flange on the plane path exactly (tests: FK to 1e-12)
        ee = torch.cat([plane, torch.full_like(plane[..., :1], h)], -1)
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
        if recipe.lifted and model.arm_points is not None:  # the lift's every-frame margin
            margin = lifted["margin"].clone()
            lost_q = ~torch.isfinite(margin)  # out of reach: the recorded (zeroed) joints'
            if bool(lost_q.any()):
                margin[lost_q] = arm_margin(model, q[lost_q], obs3[lost_q],
                                            radii[lost_q]).amin(-1)
        elif model.arm_points is not None:
            margin = arm_margin(model, q, obs3, radii).amin(-1)
        elif model.kin is not None:
            margin = clearance_margin(ee, obs, radii, recipe)
        else:
            margin = clearance_margin(q, obs, radii, recipe)
        violated = feasible & (margin < -1e-6)
        status = ["CLEARANCE_VIOLATED" if v else s for s, v in zip(status, violated.tolist(),
                                                                   strict=True)]
        feasible = feasible & ~violated
    speed = accel = None
    if model.kin is not None:  # the robot's rate limits (robots.WAM7_VELOCITY_LIMITS, ...)
        speed, accel, speed_ratio, accel_ratio, status, feasible = _rate_checks(
            model, qd, status, feasible)
    lap("checks", "recording")
    if progress is not None:  # the shard's statuses are known now, before it is recorded
        _show_shard_counts(progress, int(feasible.sum()), n - int(feasible.sum()))

    shard_dir.mkdir(parents=True, exist_ok=True)
    meta = {"recipe": recipe.source, "seed": str(recipe.seed), "shard": str(index),
            "shard_seed": str(seed)}
    mcap_path = shard_dir / "trajectories.mcap"
    # the shard's trajectories at their places in the run (index, timeline), so that the
    # driver's merge copies their chunks
    first = index * recipe.shard_size
    lerobot = []
    with Recorder(mcap_path, meta, first_index=first, **_recorder_options(model)) as rec:
        pid = rec.add_primitive(model.primitive, name=recipe.name)
        for i in range(n):
            context = {"targets": targets[i], "y": y[i]}
            if xi is not None:
                context["xi"] = xi[i]
            if plane is not None:  # the plane primitive's path; q is its lift
                context["plane_path"] = plane[i]
            if swivel is not None:  # the elbow's branch (its start) and swivel angle
                context["branch"] = branch[i]
                context["swivel"] = swivel[i]
            info = {"shard": index, "feasible": bool(feasible[i])}
            if recipe.obstacles.count:
                info["min_margin"] = float(margin[i])
            if plane is not None:
                info["target_error"] = float(miss[i])
            if speed is not None:
                info["max_joint_speed"] = float(speed[i])
                info["max_joint_acceleration"] = float(accel[i])
            kw = {"obstacles": obs[i], "obstacle_radii": radii[i]} if recipe.obstacles.count \
                else {}
            rec.write_trajectory(
                t, q[i], qd[i], primitive=pid, context=context, status=status[i].lower(),
                ee_path=None if ee is None else ee[i],
                tube=None if tube is None else (tube[0][i], tube[1][i]),
                weights=weights[i], mean=means[i], info=info, **kw)
            if feasible[i]:
                lerobot.append((q[i], qd[i], context, kw))
            advance(_WORK_DONE_AFTER["checks"] + (1 - _WORK_DONE_AFTER["checks"]) * (i + 1) / n)
    lap("recording")
    # the shard's LeRobot episodes from the same tensors (no second pass over the MCAP)
    from .export import export_shard_episodes

    export_shard_episodes(model, shard_dir, t, lerobot)
    lap("export")
    margins = margin.tolist() if recipe.obstacles.count else []
    rates = None
    if speed is not None:
        rates = {"max_joint_speed": float(speed[feasible].max()) if feasible.any() else 0.0,
                 "max_joint_acceleration": float(accel[feasible].max()) if feasible.any()
                 else 0.0, "max_speed_over_limit": float(speed_ratio.max()),
                 "max_acceleration_over_limit": float(accel_ratio.max())}
    result = ShardResult(index, n, Counter(s.lower() for s in status), dict(secs),
                         int(feasible.sum()), array("d", margins), rss, rates)
    atomic_write_text(shard_dir / SHARD_DONE, json.dumps(
        {"index": index, "n": n, "seed": seed, "feasible": result.feasible,
         "status": dict(result.status), "seconds": result.seconds,
         "min_margin": margins, "peak_rss_mb": rss, "joint_rates": rates}, indent=1))
    return result


#: The fraction of a shard's work done after each stage (its share of the default
#: recipe's time per trajectory): the progress bar moves with each stage, not only
#: while the shard's trajectories are recorded.
_WORK_DONE_AFTER = {"context": 0.02, "conditioning": 0.05, "avoidance": 0.45, "lift": 0.75,
                    "checks": 0.85}


def _show_shard_counts(progress: tqdm, solved: int, unsolved: int) -> None:
    """Add a shard's counts to the bar's ``solved=..., unsolved=...`` (the finished
    shards' totals, which the driver writes)."""
    import re

    shown = getattr(progress, "postfix", None) or ""
    before = dict(re.findall(r"\b(solved|unsolved)=(\d+)", shown))
    progress.set_postfix(solved=int(before.get("solved", 0)) + solved,
                         unsolved=int(before.get("unsolved", 0)) + unsolved)


def _rate_checks(model: Model, qd: Tensor, status: list[str], feasible: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor, Tensor, list[str], Tensor]:
    """Joint speed and acceleration against the robot's limits: the largest ``|qd|``
    (rad/s) and ``|qdd|`` (rad/s^2) per trajectory ``(n,)`` over joints and frames, and
    the largest ratio to a joint's limit of each; a solved trajectory with a joint above
    its limit is marked ``SPEED_LIMIT_EXCEEDED`` or ``ACCELERATION_LIMIT_EXCEEDED``."""
    qdd = _joint_acceleration(model, qd)
    speed_ratio, accel_ratio = _rate_ratios(model, qd, qdd)
    fast, jerky = feasible & (speed_ratio > 1), feasible & (accel_ratio > 1)
    status = ["SPEED_LIMIT_EXCEEDED" if f else "ACCELERATION_LIMIT_EXCEEDED" if j else s
              for s, f, j in zip(status, fast.tolist(), jerky.tolist(), strict=True)]
    return (qd.abs().amax((1, 2)), qdd.abs().amax((1, 2)), speed_ratio, accel_ratio, status,
            feasible & ~fast & ~jerky)


def _joint_acceleration(model: Model, qd: Tensor) -> Tensor:
    """``(n, T, 7)`` joint accelerations from the recorded velocities at the recipe's
    fps (second-order differences, as a reader of the data would take them)."""
    return torch.gradient(qd, spacing=1.0 / model.recipe.fps, dim=1, edge_order=2)[0]


def _rate_ratios(model: Model, qd: Tensor, qdd: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The largest ``|qd|`` and ``|qdd|`` per trajectory ``(n,)`` as a fraction of the
    joint's limit (``robots.WAM7_VELOCITY_LIMITS``, ``WAM7_ACCELERATION_LIMITS``)."""
    from ..robots.wam import WAM7_ACCELERATION_LIMITS, WAM7_VELOCITY_LIMITS

    qdd = _joint_acceleration(model, qd) if qdd is None else qdd
    vmax = torch.tensor(WAM7_VELOCITY_LIMITS, dtype=qd.dtype, device=qd.device)
    amax = torch.tensor(WAM7_ACCELERATION_LIMITS, dtype=qd.dtype, device=qd.device)
    return (qd.abs() / vmax).amax((1, 2)), (qdd.abs() / amax).amax((1, 2))


def _recorder_options(model: Model) -> dict:
    """The Recorder options of the run's recordings (shards and merged file alike)."""
    from .export import recorder_options

    return recorder_options(model)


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
                           dict(d.get("peak_rss_mb", {})), d.get("joint_rates"))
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


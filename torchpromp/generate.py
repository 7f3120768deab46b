"""The main job: recipe-driven generation of contextual, obstacle-avoiding trajectories.

``torchpromp generate RECIPE --out DIR`` builds the demonstration-free ProMP of the
recipe (Algorithm 2), fits the contextual model on synthetic data (Algorithm 3,
Eqs. 11-15), then, shard by shard, samples contexts and obstacles, evaluates the
contextual ProMP for every context in one batched call, avoids the obstacles
(Section IV; in Cartesian space through the WAM's kinematics for a joint-space
WAM recipe) and writes

- ``DIR/trajectories.mcap``: every trajectory with its context, obstacles, status,
  flange path and uncertainty tube (see :mod:`torchpromp.recording`);
- ``DIR/lerobot/``: a LeRobot dataset, one episode per feasible trajectory;
- ``DIR/summary.json``: counts, infeasible cases, timings, versions, seed;
- ``DIR/plots/*.png``.

Shards are independent: shard ``i`` draws everything from its own seed
(:meth:`Recipe.shard_seeds`), writes its recording ``DIR/shards/shard_iiii/
trajectories.mcap`` and marks itself done; the merge step concatenates the finished
shards' recordings in order and streams their solved trajectories into the LeRobot
dataset (memory bounded by one shard; lerobot's own dataset aggregation holds every
episode's data in memory). An interrupted run keeps its finished shards and is
continued with ``--resume``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor
from tqdm import tqdm

from .avoidance import avoid
from .contextual import ContextualProMP
from .promp import ProMP
from .recipe import Recipe, RecipeError, load_recipe
from .recording import Recorder, read_recording

__all__ = ["Model", "build_model", "generate", "solve_ik"]

F64 = torch.float64
DEFAULT_RECIPE = Path(__file__).resolve().parents[1] / "datasets" / "wam_reach.toml"
SHARD_DONE = "done.json"


# ---------------------------------------------------------------------------- model
@dataclass
class Model:
    """What every shard shares: the recipe's contextual ProMP and the robot."""

    recipe: Recipe
    prior: ProMP
    ctx: ContextualProMP
    primitive: ProMP  # N(mu^0, Sigma(xi = 1)): the covariance every trajectory shares
    kin: object | None = None
    q_home: Tensor | None = None
    fit_seconds: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def mapped(self) -> bool:
        """Recipe points live in the plane, the primitive in joint space (IK needed)."""
        return self.recipe.point_dim != self.recipe.n_dof


def solve_ik(kin, x: Tensor, q_home: Tensor, iters: int = 200, damping: float = 1e-2,
             posture: float = 0.1, tol: float = 1e-10) -> tuple[Tensor, Tensor]:
    """Flange inverse kinematics by damped least squares, batched over targets.

    x ``(N, 3)`` Cartesian flange positions -> q ``(N, 7)`` and the residual
    ``||f(q) - x||`` ``(N,)``. Starts at ``q_home``; the redundancy (7 joints, 3
    constraints) is resolved towards ``q_home`` in the Jacobian's null space, and
    every iterate is clamped to the joint limits.
    """
    q = q_home.expand(x.shape[0], -1).clone()
    lo, hi = kin.lower.to(x), kin.upper.to(x)
    eye3 = torch.eye(3, dtype=x.dtype, device=x.device)
    eye7 = torch.eye(q.shape[-1], dtype=x.dtype, device=x.device)
    for it in range(iters):
        p = kin.flange_position(q)
        err = x - p
        if bool((err.norm(dim=-1) < tol).all()):
            break
        if it == iters // 2:  # settle the task exactly: no posture pull, light damping
            posture, damping = 0.0, 1e-4
        jac = kin.jacobian(q)[..., :3, :]  # (N, 3, 7) linear part
        jjt = jac @ jac.mT + damping**2 * eye3
        step = jac.mT @ torch.linalg.solve(jjt, err.unsqueeze(-1))  # (N, 7, 1)
        null = eye7 - jac.mT @ torch.linalg.solve(jjt, jac)
        step = step.squeeze(-1) + posture * (null @ (q_home - q).unsqueeze(-1)).squeeze(-1)
        q = torch.minimum(torch.maximum(q + step, lo), hi)
    return q, (kin.flange_position(q) - x).norm(dim=-1)


def _plane_to_3d(recipe: Recipe, xy: Tensor) -> Tensor:
    """Points in the recipe's plane ``(..., 2)`` -> Cartesian ``(..., 3)``."""
    h = torch.full((*xy.shape[:-1], 1), recipe.task_space.height, dtype=xy.dtype,
                   device=xy.device)
    return torch.cat([xy, h], dim=-1)


def _to_joint(model_kin, recipe: Recipe, q_home: Tensor, xy: Tensor) -> Tensor:
    """IK of plane points ``(..., 2)`` -> joints ``(..., 7)``; refuses unreachable ones."""
    shape = xy.shape[:-1]
    q, err = solve_ik(model_kin, _plane_to_3d(recipe, xy.reshape(-1, 2)), q_home)
    if bool((err > 1e-6).any()):
        worst = int(err.argmax())
        raise ValueError(f"recipe point {xy.reshape(-1, 2)[worst].tolist()} is not reachable "
                         f"from task_space.q_home (IK residual {err.max().item():.3g} m)")
    return q.reshape(*shape, 7)


@torch.no_grad()
def build_model(recipe: Recipe) -> Model:
    """Algorithm 2 (prior) and Algorithm 3 (contextual fit) for a recipe."""
    t0 = time.perf_counter()
    kin = q_home = None
    y0 = yT = fixed_y = None
    if recipe.robot == "wam7":
        from .kinematics import Kinematics
        from .robots import wam7

        ts = recipe.task_space
        kin = Kinematics(wam7(base_offset=None if ts is None else list(ts.base_offset)))
        if ts is not None:
            q_home = torch.tensor(ts.q_home, dtype=F64)
    if recipe.space == "task" and recipe.robot == "wam7":
        raise RecipeError("primitive.space = 'task' for wam7 is not generated yet: use "
                          "space = 'joint' with targets = 'task'")
    if recipe.point_dim != recipe.n_dof:
        # plane points -> joints by IK
        y0 = _to_joint(kin, recipe, q_home, torch.tensor(recipe.start.centre, dtype=F64))
        yT = _to_joint(kin, recipe, q_home, torch.tensor(recipe.goal.centre, dtype=F64))
        if any(p.y is not None for p in recipe.fixed_points):
            pts = torch.tensor([p.y if p.y is not None else recipe.start.centre
                                for p in recipe.fixed_points], dtype=F64)
            fixed_y = _to_joint(kin, recipe, q_home, pts)
    prior = recipe.prior(F64, y0=y0, yT=yT, fixed_y=fixed_y)
    ctx = ContextualProMP.fit_synthetic(
        prior, list(recipe.explore_t), recipe.degree, recipe.n_samples, recipe.sigma_lambda,
        generator=torch.Generator().manual_seed(recipe.seed), combine=recipe.combine,
        intercept=recipe.intercept)
    # Generation conditions on hard via-points (xi = 1): one covariance for all.
    shared = ctx(prior.mean_trajectory(ctx.explore_t).unsqueeze(0))
    primitive = ProMP(prior.mean, shared.cov[0], prior.basis, prior.duration, validate=False)
    return Model(recipe, prior, ctx, primitive, kin, q_home, time.perf_counter() - t0,
                 {"psd_repaired": ctx.psd_repairs > 0})


# ---------------------------------------------------------------------------- shards
@dataclass
class ShardResult:
    index: int
    n: int
    status: Counter
    seconds: dict[str, float]
    feasible: int


def _targets_to_primitive(model: Model, targets: Tensor) -> Tensor:
    """Exploration targets as the contextual model wants them ``(n, P, d)``."""
    if not model.mapped:
        return targets
    return _to_joint(model.kin, model.recipe, model.q_home, targets)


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
        from .taskspace import avoid_task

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
    targets = recipe.sample_targets(n, prior=model.prior, generator=gen)  # (n, P, k)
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
        from .taskspace import task_marginals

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
    from .robots import wam7_urdf

    return {"robot_joint_names": model.kin.joint_names, "robot_description": wam7_urdf()}


def export_lerobot_from_shards(paths: list[Path], root: Path, model: Model) -> int:
    """Stream the solved trajectories of the shard recordings, in order, into one LeRobot
    dataset at ``root`` (one episode each); memory is bounded by one shard.

    ``observation.environment_state`` is the exploration targets, the obstacle centres
    and their radii, flattened (``Recipe.env_names``)."""
    from .lerobot_io import LeRobotWriter

    recipe = model.recipe
    names = model.kin.joint_names if model.kin is not None else None
    with LeRobotWriter(root, recipe.fps, recipe.n_dof, recipe.env_dim, task=recipe.task,
                       robot_type=recipe.robot, dof_names=names,
                       env_names=recipe.env_names()) as writer:
        for path in paths:
            for r in read_recording(path).trajectories:
                if not r.info.get("feasible", False):
                    continue
                parts = [r.context["targets"].reshape(-1)]
                if r.obstacles is not None:
                    parts += [r.obstacles.reshape(-1), r.obstacle_radii.reshape(-1)]
                writer.add_episode(r.t, r.q, r.qd, torch.cat(parts))
        return writer.num_episodes


def _load_done(shard_dir: Path) -> ShardResult | None:
    done = shard_dir / SHARD_DONE
    if not done.is_file():
        return None
    d = json.loads(done.read_text())
    return ShardResult(d["index"], d["n"], Counter(d["status"]), d["seconds"], d["feasible"])


def merge_recordings(paths: list[Path], out: Path, metadata: dict[str, str],
                     **recorder_options) -> int:
    """Concatenate shard recordings into one MCAP file, bit-exact; returns the count.
    ``recorder_options`` go to :class:`Recorder` (joint names, robot description)."""
    n = 0
    with Recorder(out, metadata, **recorder_options) as rec:
        for path in paths:
            shard = read_recording(path)
            ids = {pid: rec.add_primitive(p.promp(), p.name) for pid, p in shard.primitives.items()}
            for r in shard.trajectories:
                rec.write_trajectory(
                    r.t, r.q, r.qd, primitive=ids.get(r.primitive), context=r.context,
                    obstacles=r.obstacles, obstacle_radii=r.obstacle_radii, status=r.status,
                    ee_path=r.ee_path, tube=r.tube, weights=r.weights, mean=r.mean,
                    cov_factor=r.cov_factor, info=r.info)
                n += 1
    return n


# ------------------------------------------------------------------------ the job
def generate(recipe: Recipe | str | Path, out: str | Path, n: int | None = None,
             seed: int | None = None, overwrite: bool = False, resume: bool = False,
             progress: bool = True, plots: bool = True) -> dict:
    """Run a recipe into ``out``; returns the summary (also written to summary.json)."""
    if not isinstance(recipe, Recipe):
        recipe = load_recipe(recipe)
    recipe = recipe.with_overrides(n_trajectories=n, seed=seed)
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not resume:
        if not overwrite:
            raise FileExistsError(f"{out} is not empty: pass --overwrite to replace it or "
                                  "--resume to continue an interrupted run")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    model = build_model(recipe)
    seeds, sizes = recipe.shard_seeds(), recipe.shard_sizes()
    shards_dir = out / "shards"
    results: list[ShardResult] = []
    bar = tqdm(total=recipe.n_trajectories, desc="trajectories", unit="traj",
               disable=not progress)
    try:
        for i, (s, k) in enumerate(zip(seeds, sizes, strict=True)):
            shard_dir = shards_dir / f"shard_{i:04d}"
            done = _load_done(shard_dir)
            if done is not None:
                results.append(done)
                bar.update(done.n)
                continue
            if shard_dir.exists():  # an interrupted shard: redo it from its seed
                shutil.rmtree(shard_dir)
            results.append(run_shard(model, i, k, s, shard_dir, bar))
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: {len(results)} of {len(seeds)} shards are complete in "
              f"{shards_dir}; continue with: torchpromp generate RECIPE --out {out} --resume",
              file=sys.stderr)
        raise
    bar.close()

    t_merge = time.perf_counter()
    shard_dirs = [shards_dir / f"shard_{i:04d}" for i in range(len(seeds))]
    meta = {"recipe": recipe.source, "seed": str(recipe.seed), "name": recipe.name,
            "shards": str(len(seeds))}
    for stale in (out / "trajectories.mcap", out / "lerobot"):
        if stale.is_dir():
            shutil.rmtree(stale)
        elif stale.exists():
            stale.unlink()
    n_mcap = merge_recordings([d / "trajectories.mcap" for d in shard_dirs],
                              out / "trajectories.mcap", meta, **_recorder_options(model))
    t_lerobot = time.perf_counter()
    n_episodes = export_lerobot_from_shards([d / "trajectories.mcap" for d in shard_dirs],
                                            out / "lerobot", model)
    lerobot_s = time.perf_counter() - t_lerobot
    merge_s = time.perf_counter() - t_merge - lerobot_s

    status = sum((r.status for r in results), Counter())
    stages = sum((Counter(r.seconds) for r in results), Counter())
    summary = {
        "recipe": recipe.name,
        "seed": recipe.seed,
        "n_trajectories": n_mcap,
        "n_feasible": sum(r.feasible for r in results),
        "n_infeasible": n_mcap - sum(r.feasible for r in results),
        "lerobot_episodes": n_episodes,
        "status": dict(sorted(status.items())),
        "shards": len(seeds),
        "contextual_psd_repaired": model.info["psd_repaired"],
        "seconds": {"contextual_fit": model.fit_seconds, **dict(stages), "merge": merge_s,
                    "lerobot": lerobot_s,
                    "total": time.perf_counter() - t_start},
        "versions": _versions(),
        "outputs": {"mcap": "trajectories.mcap", "lerobot": "lerobot", "plots": "plots"},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if plots:
        plot_run(out / "trajectories.mcap", recipe, out / "plots")
    return summary


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("torchpromp", "torch", "cvxpy", "mcap", "lerobot", "pytorch-kinematics"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def plot_run(mcap_path: Path, recipe: Recipe, out_dir: Path, max_lines: int = 40) -> list[Path]:
    """Top view of the paths with obstacles, and the primitive's DoF over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    out_dir.mkdir(parents=True, exist_ok=True)
    rec = read_recording(mcap_path)
    trajs = rec.trajectories[:max_lines]
    # dist_M <= D is an ellipse with semi-axes D / sqrt(v_i / ||v||) in the top view
    v = recipe.obstacles.metric or (1.0,) * max(recipe.obstacle_dim, 2)
    norm = sum(x * x for x in v) ** 0.5
    semi = None if min(v[:2]) <= 0 else [(x / norm) ** -0.5 for x in v[:2]]
    fig, (ax_top, ax_q) = plt.subplots(1, 2, figsize=(13, 5.5))
    for i, r in enumerate(trajs):
        path = r.ee_path if r.ee_path is not None else r.q
        ok = bool(r.info.get("feasible", True))
        color = f"C{i % 10}"
        ax_top.plot(path[:, 0], path[:, 1], color=color, lw=1.2 if ok else 0.8,
                    ls="-" if ok else ":")
        if r.obstacles is not None and i < 8:
            for c, rad in zip(r.obstacles, r.obstacle_radii, strict=True):
                ax_top.plot(float(c[0]), float(c[1]), "x", color=color, ms=7)
                if semi is not None:  # the required distance, in the recipe's metric
                    reach = float(rad) + recipe.obstacles.clearance
                    ax_top.add_patch(Ellipse((float(c[0]), float(c[1])), 2 * reach * semi[0],
                                             2 * reach * semi[1], fill=False, ls="--",
                                             color=color, alpha=0.6))
        ax_q.plot(r.t, r.q, color=color, lw=0.6, alpha=0.7)
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.set_xlabel("x (m)" if recipe.robot == "wam7" else "y_1")
    ax_top.set_ylabel("y (m)" if recipe.robot == "wam7" else "y_2")
    ax_top.set_title(f"{'flange paths' if recipe.robot == 'wam7' else 'paths'} "
                     f"(first {len(trajs)}; obstacles x and their required distance for "
                     "the first 8; dotted = infeasible)", fontsize=9)
    ax_q.set_xlabel("t (s)")
    ax_q.set_ylabel("q (rad)" if recipe.robot == "wam7" else "y")
    ax_q.set_title("primitive DoF over time", fontsize=9)
    fig.suptitle(f"torchpromp generate: {recipe.name} ({len(rec)} trajectories)")
    fig.tight_layout()
    path = out_dir / "trajectories.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


# --------------------------------------------------------------------------- CLI
def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="generate a trajectory dataset from a recipe",
                       description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("recipe", nargs="?", default=str(DEFAULT_RECIPE),
                   help="recipe TOML (default: the WAM reach recipe)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--n", type=int, default=None, help="number of trajectories")
    p.add_argument("--seed", type=int, default=None, help="seed (overrides the recipe)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    try:
        summary = generate(args.recipe, args.out, args.n, args.seed, args.overwrite,
                           args.resume, progress=not args.quiet, plots=not args.no_plots)
    except (RecipeError, FileExistsError, FileNotFoundError) as exc:
        print(f"torchpromp generate: error: {exc}", file=sys.stderr)
        return 2
    s = summary
    print(f"{s['n_trajectories']} trajectories ({s['n_infeasible']} infeasible), "
          f"{s['lerobot_episodes']} LeRobot episodes, {s['seconds']['total']:.1f} s")
    print(f"  {args.out / 'trajectories.mcap'}\n  {args.out / 'lerobot'}\n"
          f"  {args.out / 'summary.json'}\n  {args.out / 'plots'}")
    return 0

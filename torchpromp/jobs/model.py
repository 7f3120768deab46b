"""The model every shard shares, built from a recipe: the demonstration-free prior
(Algorithm 2), the contextual ProMP (Algorithm 3), the robot, and the recipe's
context distribution."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..contextual import ContextualProMP
from ..prior import from_endpoints, min_jerk
from ..promp import ProMP
from ..robots.ik import solve_ik
from .recipe import Recipe, RecipeError

F64 = torch.float64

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
    arm_points: object | None = None  # LinkPoints along the whole arm (wam7, whole_arm)
    arm_radii: Tensor | None = None  # (P,) each point's link radius
    hand_radius: float = 0.0  # the largest radius at the flange's (x, y): hand and tool
    start_y: Tensor | None = None  # (d,) the fixed start in the primitive's space
    starts: list | None = None  # lifted recipes: the WamStart of each elbow branch

    @property
    def mapped(self) -> bool:
        """Recipe points live in the plane, the primitive in joint space (IK needed)."""
        return self.recipe.point_dim != self.recipe.n_dof



def recipe_prior(recipe: Recipe, dtype: torch.dtype = torch.float64, device=None, y0=None, yT=None,
          fixed_y=None):
    """The demonstration-free initial ProMP (Algorithm 2): min-jerk mean from the
    nominal start to the nominal goal (range centres), ``Sigma^0 = prior_var I``,
    conditioned on the fixed points with precision ``lam``.

    When the points are not in the primitive's space (a joint-space WAM with
    ``targets = "task"``), pass their joint-space images: ``y0``, ``yT`` ``(d,)``
    and ``fixed_y`` ``(F, d)`` for the fixed points with explicit ``y`` (rows for
    ``min_jerk`` points are ignored).
    """
    mapped = recipe.point_dim != recipe.n_dof
    if mapped and (y0 is None or yT is None):
        raise ValueError(f"the recipe's points are in task space ({recipe.point_dim}-D) "
                         f"but the primitive has {recipe.n_dof} DoF: pass y0 and yT in "
                         "joint space (e.g. by inverse kinematics)")
    y0 = torch.as_tensor(recipe.start.centre if y0 is None else y0, dtype=dtype,
                         device=device)
    yT = torch.as_tensor(recipe.goal.centre if yT is None else yT, dtype=dtype,
                         device=device)
    fixed_t = [p.t for p in recipe.fixed_points] or None
    fixed = None
    if recipe.fixed_points:
        ts = torch.tensor(fixed_t, dtype=dtype, device=device)
        fixed = min_jerk(y0, yT, ts, recipe.duration)
        if mapped and fixed_y is None and any(p.y is not None for p in recipe.fixed_points):
            raise ValueError("fixed points with explicit y are in task space: pass "
                             "fixed_y in joint space")
        for i, p in enumerate(recipe.fixed_points):  # a handful of points
            if p.y is not None:
                fixed[i] = (torch.as_tensor(fixed_y, dtype=dtype, device=device)[i]
                            if mapped else torch.tensor(p.y, dtype=dtype, device=device))
    basis = recipe.basis(dtype, device)
    if recipe.prior == "isotropic":
        return from_endpoints(y0, yT, basis, recipe.prior_var, fixed_t, fixed, recipe.lam,
                              recipe.duration, dtype=dtype, device=device)
    # min_jerk: the mean as Algorithm 2's, Sigma^0 = K I + the min-jerk reaches' covariance
    mean = from_endpoints(y0, yT, basis, recipe.prior_var, duration=recipe.duration,
                          dtype=dtype, device=device).mean
    cov = recipe.prior_var * torch.eye(mean.numel(), dtype=dtype, device=device) \
        + min_jerk_covariance(basis, recipe.duration, recipe.prior_goal_std,
                              recipe.prior_via_t, recipe.prior_via_std, dtype, device)
    prior = ProMP(mean, cov, basis, recipe.duration)
    if not recipe.fixed_points:
        return prior
    ts = torch.tensor(fixed_t, dtype=dtype, device=device)
    obs_cov = recipe.lam**2 * prior.marginals(ts, noise=False)[1] if recipe.lam > 0 else None
    post = prior.condition(fixed, t=ts, cov=obs_cov, method="product", include_prior=True)
    return ProMP(post.mean, post.cov, basis, recipe.duration, validate=False)


def min_jerk_shapes(t: Tensor, duration: float, via_t: tuple[float, ...] = ()) -> Tensor:
    """Minimum-jerk displacement profiles on the grid ``t (T,)`` -> ``(1 + V, T)``.

    Row 0 moves the end point by 1: ``10 s^3 - 15 s^4 + 6 s^5`` (rest to rest,
    ``s = t / duration``). Row ``1 + v`` moves a via-point at ``via_t[v]`` by 1 with
    both ends at rest where they were: the minimum of the discrete jerk
    ``sum (third difference)^2`` on ``t`` under those constraints (a KKT solve).
    """
    s = t / duration
    rows = [10 * s**3 - 15 * s**4 + 6 * s**5]
    n = t.numel()
    if via_t:
        d3 = torch.diff(torch.eye(n, dtype=t.dtype, device=t.device), n=3, dim=0)  # (n-3, n)
        h = d3.mT @ d3
        for tv in via_t:
            k = int(torch.argmin((t - tv).abs()))
            c = torch.zeros(7, n, dtype=t.dtype, device=t.device)
            for i, j in enumerate((0, 1, 2, n - 3, n - 2, n - 1)):  # rest at both ends
                c[i, j] = 1.0
            c[6, k] = 1.0
            kkt = torch.cat([torch.cat([h, c.mT], 1),
                             torch.cat([c, torch.zeros(7, 7, dtype=t.dtype, device=t.device)],
                                       1)])
            rhs = torch.zeros(n + 7, dtype=t.dtype, device=t.device)
            rhs[-1] = 1.0
            rows.append(torch.linalg.solve(kkt, rhs)[:n])
    return torch.stack(rows)


def min_jerk_covariance(basis, duration: float, goal_std, via_t=(), via_std=None,
                        dtype: torch.dtype = torch.float64, device=None, n_fit: int = 200
                        ) -> Tensor:
    """Weight covariance ``(d Nf, d Nf)`` of minimum-jerk reaches whose end point (and
    via-points) are perturbed independently per DoF with standard deviations
    ``goal_std (d,)`` (and ``via_std (d,)`` at every ``via_t``).

    A reach's displacement is linear in its perturbations, ``delta_y(t) = sum_c
    h_c(t) e_c`` (:func:`min_jerk_shapes`), so its weights are ``sum_c a_c e_c`` with
    ``a_c`` the least-squares fit of ``h_c`` by the basis, and the covariance is
    ``sum_c std_c^2 a_c a_c^T`` in each DoF's block (DoF-major), exact, no sampling.
    Conditioning a prior with this covariance on a new end point shifts the whole
    mean by ``h_0(t)`` times the offset, as a minimum-jerk reach to it would.
    """
    goal_std = torch.as_tensor(goal_std, dtype=dtype, device=device)
    d = goal_std.numel()
    t = torch.linspace(0.0, duration, n_fit, dtype=dtype, device=device)
    shapes = min_jerk_shapes(t, duration, tuple(via_t))  # (C, T)
    phi = basis(t / duration)  # (T, Nf)
    a = torch.linalg.lstsq(phi, shapes.mT).solution.mT  # (C, Nf)
    std = [goal_std]
    if via_t:
        std += [torch.as_tensor(via_std, dtype=dtype, device=device)] * len(via_t)
    var = torch.stack(std).square()  # (C, d)
    blocks = torch.einsum("cj,ca,cb->jab", var, a, a)  # (d, Nf, Nf)
    return torch.block_diag(*blocks.unbind(0)).reshape(d * a.shape[1], d * a.shape[1])

def sample_targets(recipe: Recipe, n: int, prior=None, generator: torch.Generator | None = None,
                   dtype: torch.dtype = torch.float64, device=None) -> Tensor:
    """Draw ``n`` target sets at the exploration points ``(n, P, d)``: ``box`` points
    uniformly, ``prior`` points from ``prior``'s marginal at their time (needs the
    prior ProMP). Points are drawn in order, one after another."""
    out = []
    for p in recipe.explore:  # P is small (a few points); each draw is batched over n
        if p.context == "box":
            out.append(p.box.sample(n, generator, dtype, device))
        else:
            if prior is None:
                raise ValueError("sample_targets needs the prior for 'prior' contexts")
            mean, cov = prior.marginals(torch.tensor([p.t], dtype=dtype, device=device),
                                        noise=False)
            chol = torch.linalg.cholesky(cov[0])
            eps = torch.randn(n, recipe.n_dof, dtype=dtype, device=device, generator=generator)
            out.append(mean[0] + eps @ chol.mT)
    return torch.stack(out, dim=1)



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
        from ..robots import wam7
        from ..robots.kinematics import Kinematics

        ts = recipe.task_space
        kin = Kinematics(wam7(base_offset=None if ts is None else list(ts.base_offset)))
        if ts is not None:
            q_home = torch.tensor(ts.q_home, dtype=F64)
    arm_points = arm_radii = None
    hand_radius = 0.0
    if kin is not None and recipe.obstacles.whole_arm:
        from ..robots.wam import WAM7_LINK_RADII, wam7_arm_points

        radii = ts.link_radii if ts is not None and ts.link_radii else WAM7_LINK_RADII
        arm_points, arm_radii = wam7_arm_points(radii, 0.0 if ts is None else ts.tool_length)
        hand = [r for n, r in zip(arm_points.links, arm_radii.tolist(), strict=True)
                if n == "wam_link7"]
        hand_radius = max(hand)
    starts = _lift_starts(recipe, q_home) if recipe.lifted else None
    if recipe.point_dim != recipe.n_dof:
        # plane points -> joints by IK
        y0 = _to_joint(kin, recipe, q_home, torch.tensor(recipe.start.centre, dtype=F64))
        yT = _to_joint(kin, recipe, q_home, torch.tensor(recipe.goal.centre, dtype=F64))
        if any(p.y is not None for p in recipe.fixed_points):
            pts = torch.tensor([p.y if p.y is not None else recipe.start.centre
                                for p in recipe.fixed_points], dtype=F64)
            fixed_y = _to_joint(kin, recipe, q_home, pts)
    prior = recipe_prior(recipe, F64, y0=y0, yT=yT, fixed_y=fixed_y)
    ctx = ContextualProMP.fit_synthetic(
        prior, list(recipe.explore_t), recipe.degree, recipe.n_samples, recipe.sigma_lambda,
        generator=torch.Generator().manual_seed(recipe.seed), combine=recipe.combine,
        intercept=recipe.intercept)
    # Generation conditions on hard via-points (xi = 1): one covariance for all.
    shared = ctx(prior.mean_trajectory(ctx.explore_t).unsqueeze(0))
    primitive = ProMP(prior.mean, shared.cov[0], prior.basis, prior.duration, validate=False)
    start_y = None
    if recipe.start.is_fixed:
        start_y = y0 if y0 is not None else torch.tensor(recipe.start.centre, dtype=F64)
    return Model(recipe, prior, ctx, primitive, kin, q_home, time.perf_counter() - t0,
                 {"psd_repaired": ctx.psd_repairs > 0}, arm_points, arm_radii, hand_radius,
                 start_y, starts)


def pin_ends(model: Model, dist: ProMP) -> ProMP:
    """The recipe's hard constraints on every trajectory of ``dist`` (batch ``(n,)``): the
    fixed start (``primitive.pin_start``) and zero velocity at both ends
    (``primitive.rest``), by exact conditioning with zero noise (Eq. 6 with ``S* = 0``):
    the posterior has no variance left along them, so no avoidance step can move them.
    """
    r = model.recipe
    d = dist.n_dof
    like = dist.mean
    zero = torch.zeros(d, dtype=like.dtype, device=like.device)
    if r.pin_start and model.start_y is not None:
        y0 = model.start_y.to(like)
        obs, y = ("state", torch.cat([y0, zero])) if r.rest else ("position", y0)
        dist = dist.condition(y.reshape(1, 1, -1), t=torch.zeros(1, 1, dtype=like.dtype),
                              observe=obs)
    elif r.rest:
        dist = dist.condition(zero.reshape(1, 1, -1), t=torch.zeros(1, 1, dtype=like.dtype),
                              observe="velocity")
    if r.rest:
        dist = dist.condition(zero.reshape(1, 1, -1),
                              t=torch.full((1, 1), r.duration, dtype=like.dtype),
                              observe="velocity")
    return dist


def _lift_starts(recipe: Recipe, q_home: Tensor) -> list:
    """The two start postures of a lifted recipe, tool down at its start: ``q_home``'s
    elbow side (branch 0) and its mirror image (branch 1), each with ``q_home``'s swivel
    (mirrored) and flange heading. The start and the goal range's corners must be in
    the arm's reach (else the recipe cannot be generated)."""
    from ..robots.lift import wam7_start
    from ..robots.wam import wam7_mirror_posture
    from ..robots.wam_ik import wam7_ik_down, within_limits

    ts = recipe.task_space
    base = torch.tensor(ts.base_offset, dtype=F64)
    g = recipe.goal
    pts = torch.tensor([recipe.start.centre, g.low, g.high, (g.low[0], g.high[1]),
                        (g.high[0], g.low[1])], dtype=F64)
    flange = torch.cat([pts, torch.full_like(pts[:, :1], ts.height)], -1) - base
    starts = []
    for ref in (q_home, wam7_mirror_posture(q_home)):
        try:
            s = wam7_start(flange[0], ref)
        except ValueError as err:
            raise RecipeError(f"start: the plane point {pts[0].tolist()} at height "
                              f"{ts.height} is out of the arm's reach") from err
        if not starts:  # q_home's own side must start within the limits
            if not bool(within_limits(s.posture)):
                raise RecipeError(f"task_space.q_home: the start posture with q_home's "
                                  f"swivel leaves the joint limits ({s.posture.tolist()})")
            _, ok = wam7_ik_down(flange, torch.full((5,), s.swivel, dtype=F64), s.heading,
                                 s.branch)
            if not bool(ok[1:].all()):
                i = int((~ok[1:]).nonzero()[0]) + 1
                raise RecipeError(f"goal: the plane point {pts[i].tolist()} at height "
                                  f"{ts.height} is not reachable with a vertical tool "
                                  "(out of the arm's reach)")
        starts.append(s)
    return starts


# ---------------------------------------------------------------------------- shards

def _targets_to_primitive(model: Model, targets: Tensor) -> Tensor:
    """Exploration targets as the contextual model wants them ``(n, P, d)``."""
    if not model.mapped:
        return targets
    return _to_joint(model.kin, model.recipe, model.q_home, targets)


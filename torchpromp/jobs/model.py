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
    return from_endpoints(y0, yT, recipe.basis(dtype, device), recipe.prior_var, fixed_t,
                          fixed, recipe.lam, recipe.duration, dtype=dtype, device=device)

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
    prior = recipe_prior(recipe, F64, y0=y0, yT=yT, fixed_y=fixed_y)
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

def _targets_to_primitive(model: Model, targets: Tensor) -> Tensor:
    """Exploration targets as the contextual model wants them ``(n, P, d)``."""
    if not model.mapped:
        return targets
    return _to_joint(model.kin, model.recipe, model.q_home, targets)


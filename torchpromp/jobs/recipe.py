"""Task recipes: a TOML description of a trajectory-generation task.

A recipe says everything a generation run needs, and nothing about how it runs:
the robot and the space the primitive lives in, the demonstration-free ProMP
(start, goal, fixed interest points; paper Algorithm 2), the exploration points
and their context distributions with the contextual fit's settings (Algorithm 3,
Eqs. 11-15), the obstacle distribution with clearance, metric ``v`` and
Mahalanobis bound ``b`` (Eqs. 16-18), and the output (count, shards, seed,
sampling rate). :func:`load_recipe` parses and checks it; every error is a
:class:`RecipeError` naming the key, what was expected and what was found, and
unknown keys are rejected (a typo never silently falls back to a default).

Schema (see ``datasets/README.md`` for the annotated version)::

    name = "..."                      # required
    description = "..."               # optional
    robot = "wam7" | "planar2" | "none"

    [primitive]
    space = "joint" | "task"          # the primitive's DoF: wam7 joints, or the plane
    targets = "task" | "joint"        # wam7 joint space: where start/goal/points live
    duration = 8.0                    # s; duration * fps must be an integer
    fps = 25                          # int, frames at exactly k / fps
    n_basis = 15                      # Nf, basis functions per DoF
    prior_var = 0.01                  # K of Sigma^0 = K I
    lam = 0.01                        # lambda of the fixed points (Algorithm 2)
    basis_margin = 0.0                # centres spread over [-margin, 1 + margin]

    [start]                           # value = [...]  or  low = [...], high = [...]
    [goal]                            # a range makes the endpoint a context (see below)

    [[fixed_points]]                  # any number
    t = 0.0
    y = "min_jerk" | [...]

    [[exploration]]                   # any number (at least one in total)
    t = 4.0
    context = "prior" | "box"         # box: targets ~ U[low, high]
    low = [...]
    high = [...]

    [contextual]
    sigma_lambda = 0.2
    degree = 3
    n_samples = 500
    combine = "product" | "exact"
    intercept = false                 # optional; true adds a constant covariance term

    [obstacles]                       # optional table; count = 0 means none
    count = 2
    low = [...]                       # centre range, in the obstacle space
    high = [...]
    radius = 0.035 | [0.03, 0.04]     # fixed or uniform range
    clearance = 0.05                  # required distance = radius + clearance (D)
    metric = [0.0, 1.0]               # v of M = diag(v) / ||v||
    mahalanobis = 2.0 | "none"        # b of Eq. 16, or no bound
    mode = "paper" | "trajectory"     # see AVOIDANCE_MODES

    [task_space]                      # wam7 with space = "task" only
    plane = "xy"
    height = 0.3                      # z of the plane in the shoulder frame (m)
    q_home = [...7]                   # posture: IK seed and redundancy resolution
    base_offset = [0.0, 0.0, 0.0]     # shoulder in the world frame (m)

    [output]
    n_trajectories = 1000
    shard_size = 250
    seed = 0
    task = "..."                      # the LeRobot task string

Spaces. ``planar2`` and ``none`` recipes live in one space: the primitive's DoF
are the task coordinates. A ``wam7`` recipe's primitive is over the 7 joints
(``space = "joint"``, default) or over the horizontal plane (``space = "task"``,
the paper's Fig. 5 setting, lifted to the arm by inverse kinematics). With
``space = "joint"`` the start, goal, fixed and exploration points are given in the
plane (``targets = "task"``, default: ``(x, y)`` at ``task_space.height``, to be
mapped to joints by inverse kinematics / task-space conditioning from
``task_space.q_home``) or directly as joint vectors (``targets = "joint"``).
Obstacles of a joint-space WAM recipe are Cartesian points ``(x, y, z)`` in the
shoulder frame (a metric with ``v_z = 0`` makes them vertical cylinders, like
bottles on a table); otherwise they live in the primitive's space.

A ``start`` or ``goal`` given as a range is a
context variable. The initial ProMP is built from the range's centre, and the
range becomes an exploration point at ``t = 0`` (start) or ``t = duration``
(goal) with a ``box`` context; :attr:`Recipe.explore` lists all exploration
points, these included, in time order.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

__all__ = [
    "AVOIDANCE_MODES",
    "ROBOTS",
    "Box",
    "Exploration",
    "FixedPoint",
    "Obstacles",
    "Recipe",
    "RecipeError",
    "TaskSpace",
    "load_recipe",
]

#: Robots a recipe can name. ``wam7``: the 7-DoF Barrett WAM; ``planar2``: a point in
#: the plane (the paper's Fig. 4 setting); ``none``: any number of DoF, no kinematics.
ROBOTS = ("wam7", "planar2", "none")
#: Avoidance modes, as ``torchpromp.avoid`` names them: ``paper`` is Eq. 16/18 at the
#: closest time (equality, b as a ball); ``trajectory`` keeps the clearance as an
#: inequality over the whole trajectory (sequential convex programming).
AVOIDANCE_MODES = ("paper", "trajectory")
CONTEXTS = ("prior", "box")
COMBINE = ("product", "exact")


class RecipeError(ValueError):
    """A recipe that does not parse or does not make sense; the message names the key."""


# ----------------------------------------------------------------- dataclasses
@dataclass(frozen=True)
class Box:
    """A fixed point (``low == high``) or a uniform box ``U[low, high]`` of dimension k."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    @property
    def dim(self) -> int:
        return len(self.low)

    @property
    def is_fixed(self) -> bool:
        return self.low == self.high

    @property
    def centre(self) -> tuple[float, ...]:
        return tuple(0.5 * (a + b) for a, b in zip(self.low, self.high, strict=True))

    def sample(self, n: int, generator: torch.Generator | None = None,
               dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``n`` uniform draws ``(n, k)`` (a fixed box repeats its value)."""
        lo = torch.tensor(self.low, dtype=dtype, device=device)
        hi = torch.tensor(self.high, dtype=dtype, device=device)
        u = torch.rand(n, self.dim, dtype=dtype, device=device, generator=generator)
        return lo + (hi - lo) * u


@dataclass(frozen=True)
class FixedPoint:
    """A fixed interest point of Algorithm 2; ``y = None`` means on the min-jerk path."""

    t: float
    y: tuple[float, ...] | None = None


@dataclass(frozen=True)
class Exploration:
    """An exploration point of Algorithm 3 and where its targets come from when
    generating: ``prior`` = the initial ProMP's marginal at ``t`` (as Algorithm 3
    draws them), ``box`` = uniform in ``box``."""

    t: float
    context: str = "prior"
    box: Box | None = None


@dataclass(frozen=True)
class Obstacles:
    """Obstacle distribution: ``count`` centres uniform in ``centre`` (obstacle space:
    the plane for task-space and planar recipes, Cartesian 3-D for a joint-space
    WAM), radii uniform in ``radius``; required distance ``radius + clearance``."""

    count: int = 0
    centre: Box | None = None
    radius: tuple[float, float] = (0.0, 0.0)
    clearance: float = 0.0
    metric: tuple[float, ...] | None = None
    mahalanobis: float | None = None
    mode: str = "paper"

    def sample(self, n: int, generator: torch.Generator | None = None,
               dtype: torch.dtype = torch.float64, device=None) -> tuple[Tensor, Tensor]:
        """Draw ``n`` obstacle sets: centres ``(n, count, k)``, radii ``(n, count)``."""
        if self.count == 0 or self.centre is None:
            return (torch.zeros(n, 0, 0, dtype=dtype, device=device),
                    torch.zeros(n, 0, dtype=dtype, device=device))
        c = self.centre.sample(n * self.count, generator, dtype, device)
        r = Box((self.radius[0],), (self.radius[1],)).sample(n * self.count, generator,
                                                             dtype, device)
        return c.reshape(n, self.count, -1), r.reshape(n, self.count)


@dataclass(frozen=True)
class TaskSpace:
    """How a WAM task-space primitive maps to the arm: the horizontal plane
    ``z = height`` (shoulder frame), the posture ``q_home`` (IK seed, redundancy)."""

    plane: str = "xy"
    height: float = 0.0
    q_home: tuple[float, ...] = (0.0,) * 7
    base_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Recipe:
    """A parsed, checked recipe (see the module docstring for the schema)."""

    name: str
    robot: str
    space: str
    targets: str
    duration: float
    fps: int
    n_basis: int
    prior_var: float
    lam: float
    basis_margin: float
    start: Box
    goal: Box
    fixed_points: tuple[FixedPoint, ...]
    explore: tuple[Exploration, ...]
    sigma_lambda: float
    degree: int
    n_samples: int
    combine: str
    intercept: bool
    obstacles: Obstacles
    task_space: TaskSpace | None
    n_trajectories: int
    shard_size: int
    seed: int
    task: str
    description: str = ""
    source: str = field(default="", compare=False, repr=False)

    # ------------------------------------------------------------- derived
    @property
    def n_dof(self) -> int:
        """DoF of the primitive (7 for a joint-space WAM, else the point dimension)."""
        return 7 if (self.robot == "wam7" and self.space == "joint") else self.start.dim

    @property
    def point_dim(self) -> int:
        """Dimension of start, goal, fixed and exploration points (2 in the plane)."""
        return self.start.dim

    @property
    def n_frames(self) -> int:
        """Frames per trajectory: ``duration * fps + 1`` (both ends included)."""
        return round(self.duration * self.fps) + 1

    @property
    def obstacle_dim(self) -> int:
        return 3 if (self.robot == "wam7" and self.space == "joint") else self.n_dof

    @property
    def n_shards(self) -> int:
        return math.ceil(self.n_trajectories / self.shard_size)

    @property
    def explore_t(self) -> tuple[float, ...]:
        return tuple(p.t for p in self.explore)

    def times(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """Frame times ``k / fps``, ``k = 0 .. n_frames - 1`` ``(T,)``."""
        return torch.arange(self.n_frames, dtype=dtype, device=device) / self.fps

    def shard_seeds(self) -> list[int]:
        """One independent seed per shard, derived from ``seed`` only (shards can run
        anywhere, in any order, and merge to the same result)."""
        ss = torch.Generator().manual_seed(self.seed)
        return [int(x) for x in torch.randint(0, 2**62, (self.n_shards,), generator=ss)]

    def shard_sizes(self) -> list[int]:
        full, rest = divmod(self.n_trajectories, self.shard_size)
        return [self.shard_size] * full + ([rest] if rest else [])

    def env_names(self) -> list[str]:
        """Column names of the flattened environment state: the exploration targets
        (``P * point_dim``), then obstacle centres (``O * obstacle_dim``) and radii
        (``O``)."""
        axes = _axis_names(self.point_dim, self.targets == "joint")
        names = [f"target{p}_{a}" for p in range(len(self.explore)) for a in axes]
        obs_axes = _axis_names(self.obstacle_dim, False)
        for o in range(self.obstacles.count):
            names += [f"obstacle{o}_{a}" for a in obs_axes]
        names += [f"obstacle{o}_radius" for o in range(self.obstacles.count)]
        return names

    @property
    def env_dim(self) -> int:
        return len(self.env_names())

    def basis(self, dtype: torch.dtype = torch.float64, device=None):
        """The recipe's :class:`GaussianBasis`."""
        from ..basis import GaussianBasis

        return GaussianBasis(self.n_basis, margin=self.basis_margin, dtype=dtype, device=device)

    def with_overrides(self, n_trajectories: int | None = None, seed: int | None = None,
                       **changes: Any) -> Recipe:
        """A copy with some fields changed (``--n``, ``--seed``), checked again."""
        if n_trajectories is not None:
            changes["n_trajectories"] = n_trajectories
        if seed is not None:
            changes["seed"] = seed
        new = dataclasses.replace(self, **changes)
        _check_recipe(new)
        return new

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (for ``summary.json``)."""
        d = dataclasses.asdict(self)
        d.pop("source")
        return d


def _axis_names(dim: int, joint: bool) -> list[str]:
    if joint:
        return [f"q{j}" for j in range(dim)]
    if dim <= 3:
        return ["x", "y", "z"][:dim]
    return [f"y{j}" for j in range(dim)]


# --------------------------------------------------------------------- parsing
_TOP = {"name", "description", "robot", "primitive", "start", "goal", "fixed_points",
        "exploration", "contextual", "obstacles", "task_space", "output"}
_PRIMITIVE = {"space", "targets", "duration", "fps", "n_basis", "prior_var", "lam", "basis_margin"}
_BOX = {"value", "low", "high"}
_FIXED = {"t", "y"}
_EXPLORE = {"t", "context", "low", "high"}
_CONTEXTUAL = {"sigma_lambda", "degree", "n_samples", "combine", "intercept"}
_OBSTACLES = {"count", "low", "high", "radius", "clearance", "metric", "mahalanobis", "mode"}
_TASK_SPACE = {"plane", "height", "q_home", "base_offset"}
_OUTPUT = {"n_trajectories", "shard_size", "seed", "task"}


def load_recipe(source: str | Path) -> Recipe:
    """Parse and check a recipe from a path (``str`` ending in ``.toml`` or a
    :class:`~pathlib.Path`) or from TOML text. Raises :class:`RecipeError`."""
    if isinstance(source, Path) or (isinstance(source, str) and "\n" not in source and (
            source.endswith(".toml") or Path(source).is_file())):
        path = Path(source)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise RecipeError(f"cannot read recipe {path}: {exc.strerror}") from None
    elif isinstance(source, str):
        text = source
    else:
        raise TypeError(f"source must be a path or TOML text, got {type(source).__name__}")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"recipe is not valid TOML: {exc}") from None
    recipe = _parse(data)
    return dataclasses.replace(recipe, source=text)


def _parse(data: dict) -> Recipe:
    _known(data, _TOP, "")
    name = _str(data, "name", "")
    description = _str(data, "description", "", default="")
    robot = _choice(data, "robot", "", ROBOTS, default="none")

    prim = _table(data, "primitive", required=True)
    _known(prim, _PRIMITIVE, "primitive")
    wam = robot == "wam7"
    space = _choice(prim, "space", "primitive", ("task", "joint"),
                    default="joint" if wam else "task")
    if space == "joint" and not wam:
        raise RecipeError("primitive.space: 'joint' needs robot = 'wam7' (other robots "
                          f"have no joint space distinct from the task), got robot = {robot!r}")
    targets = _choice(prim, "targets", "primitive", ("task", "joint"), default="task")
    if targets == "joint" and space != "joint":
        raise RecipeError("primitive.targets: 'joint' needs space = 'joint' (robot = 'wam7'), "
                          f"got space = {space!r}")
    duration = _num(prim, "duration", "primitive", positive=True)
    fps = _int(prim, "fps", "primitive", low=1)
    n_frames = duration * fps
    if abs(n_frames - round(n_frames)) > 1e-9 * max(1.0, n_frames):
        raise RecipeError(f"primitive.duration: duration * fps must be a whole number of "
                          f"frames (frames are at k / fps), got {duration} * {fps} = {n_frames}")
    n_basis = _int(prim, "n_basis", "primitive", low=2)
    prior_var = _num(prim, "prior_var", "primitive", positive=True)
    lam = _num(prim, "lam", "primitive", low=0.0, default=1e-2)
    margin = _num(prim, "basis_margin", "primitive", low=0.0, default=0.0)

    start = _box(_table(data, "start", required=True), "start")
    goal = _box(_table(data, "goal", required=True), "goal")
    d = start.dim
    expected_d = {"planar2": 2, "wam7": 7 if targets == "joint" else 2}.get(robot)
    if expected_d is not None and d != expected_d:
        what = "7 joint angles" if targets == "joint" else "a point (x, y) in the plane"
        raise RecipeError(f"start: robot {robot!r} with targets {targets!r} takes {what}, "
                          f"got {d} values")
    if goal.dim != d:
        raise RecipeError(f"goal: expected {d} values like start, got {goal.dim}")

    fixed = tuple(_fixed_point(p, i, d, duration)
                  for i, p in enumerate(_array(data, "fixed_points")))
    explore = [_exploration(p, i, d, duration) for i, p in enumerate(_array(data, "exploration"))]
    for box, key, t in ((start, "start", 0.0), (goal, "goal", duration)):
        if not box.is_fixed:
            if any(abs(p.t - t) < 1e-12 for p in explore):
                raise RecipeError(f"{key}: a range makes the {key} a context at t = {t:g}, "
                                  "but an [[exploration]] point is already there")
            explore.append(Exploration(t, "box", box))
    if targets == "task" and space == "joint":
        for i, p in enumerate(explore):
            if p.context == "prior":
                raise RecipeError(f"exploration[{i}].context: the prior's targets are joint "
                                  "vectors but this recipe's points are in the plane; use "
                                  "context = 'box' (or targets = 'joint')")
    if not explore:
        raise RecipeError("exploration: expected at least one [[exploration]] point (or a "
                          "start/goal range), got none")
    explore.sort(key=lambda p: p.t)

    ctx = _table(data, "contextual", required=True)
    _known(ctx, _CONTEXTUAL, "contextual")
    sigma_lambda = _num(ctx, "sigma_lambda", "contextual", low=0.0)
    degree = _int(ctx, "degree", "contextual", low=1)
    n_samples = _int(ctx, "n_samples", "contextual", low=1)
    combine = _choice(ctx, "combine", "contextual", COMBINE, default="product")
    intercept = _get(ctx, "intercept", "contextual", False)
    if not isinstance(intercept, bool):
        raise RecipeError(f"{_where('contextual', 'intercept')}: expected true or false, "
                          f"got {intercept!r}")

    obstacle_dim = 3 if (wam and space == "joint") else d
    obstacles = _obstacles(_table(data, "obstacles"), obstacle_dim)

    ts_table = _table(data, "task_space")
    if wam and targets == "task":
        if ts_table is None:
            raise RecipeError("task_space: required for robot = 'wam7' with points in the "
                              "plane (the plane height and the arm's posture)")
        task_space = _task_space(ts_table)
    elif ts_table is not None and not wam:
        raise RecipeError(f"task_space: only for robot = 'wam7', got robot = {robot!r}")
    else:
        task_space = _task_space(ts_table) if ts_table is not None else None

    out = _table(data, "output", required=True)
    _known(out, _OUTPUT, "output")
    n_traj = _int(out, "n_trajectories", "output", low=1)
    shard_size = _int(out, "shard_size", "output", low=1, default=min(n_traj, 1000))
    seed = _int(out, "seed", "output", low=0, default=0)
    task = _str(out, "task", "output", default=description or name)

    recipe = Recipe(
        name=name, robot=robot, space=space, targets=targets, duration=duration, fps=fps,
        n_basis=n_basis, prior_var=prior_var, lam=lam, basis_margin=margin, start=start, goal=goal,
        fixed_points=fixed, explore=tuple(explore), sigma_lambda=sigma_lambda, degree=degree,
        n_samples=n_samples, combine=combine, intercept=intercept, obstacles=obstacles,
        task_space=task_space, n_trajectories=n_traj, shard_size=shard_size, seed=seed, task=task,
        description=description,
    )
    _check_recipe(recipe)
    return recipe


def _check_recipe(r: Recipe) -> None:
    """Invariants that also hold after :meth:`Recipe.with_overrides`."""
    for key, value in (("output.n_trajectories", r.n_trajectories),
                       ("output.shard_size", r.shard_size)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise RecipeError(f"{key}: expected an integer >= 1, got {value!r}")
    if isinstance(r.seed, bool) or not isinstance(r.seed, int) or not 0 <= r.seed < 2**63:
        raise RecipeError(f"output.seed: expected an integer in [0, 2^63), got {r.seed!r}")
    if not r.task:
        raise RecipeError("output.task: expected a non-empty string")


# ------------------------------------------------------------------- sections
def _box(table: dict, key: str) -> Box:
    _known(table, _BOX, key)
    if "value" in table:
        if "low" in table or "high" in table:
            raise RecipeError(f"{key}: give either value or low/high, not both")
        v = _vec(table, "value", key)
        return Box(v, v)
    if "low" not in table or "high" not in table:
        raise RecipeError(f"{key}: expected value = [...] or both low = [...] and high = [...]")
    return _range(table, key)


def _range(table: dict, key: str, dim: int | None = None) -> Box:
    low = _vec(table, "low", key, dim)
    high = _vec(table, "high", key, len(low))
    for j, (a, b) in enumerate(zip(low, high, strict=True)):
        if a > b:
            raise RecipeError(f"{key}.low: expected low <= high in every entry, got "
                              f"low[{j}] = {a} > high[{j}] = {b}")
    return Box(low, high)


def _fixed_point(p: Any, i: int, d: int, duration: float) -> FixedPoint:
    key = f"fixed_points[{i}]"
    if not isinstance(p, dict):
        raise RecipeError(f"{key}: expected a table with t and y, got {type(p).__name__}")
    _known(p, _FIXED, key)
    t = _time(p, key, duration)
    y = p.get("y", "min_jerk")
    if y == "min_jerk":
        return FixedPoint(t, None)
    if isinstance(y, str):
        raise RecipeError(f"{key}.y: expected 'min_jerk' or a list of {d} numbers, got {y!r}")
    return FixedPoint(t, _vec(p, "y", key, d))


def _exploration(p: Any, i: int, d: int, duration: float) -> Exploration:
    key = f"exploration[{i}]"
    if not isinstance(p, dict):
        raise RecipeError(f"{key}: expected a table with t and context, got {type(p).__name__}")
    _known(p, _EXPLORE, key)
    t = _time(p, key, duration)
    context = _choice(p, "context", key, CONTEXTS, default="prior")
    if context == "box":
        if "low" not in p or "high" not in p:
            raise RecipeError(f"{key}: context = 'box' needs low = [...] and high = [...] "
                              f"({d} numbers each)")
        return Exploration(t, "box", _range(p, key, d))
    if "low" in p or "high" in p:
        raise RecipeError(f"{key}: low/high are only for context = 'box', got context = "
                          f"{context!r}")
    return Exploration(t, "prior", None)


def _obstacles(table: dict | None, k: int) -> Obstacles:
    if table is None:
        return Obstacles()
    _known(table, _OBSTACLES, "obstacles")
    count = _int(table, "count", "obstacles", low=0)
    if count == 0:
        return Obstacles()
    if "low" not in table or "high" not in table:
        raise RecipeError(f"obstacles: expected low = [...] and high = [...] ({k} numbers "
                          "each: the range of obstacle centres)")
    centre = _range(table, "obstacles", k)
    r = table.get("radius")
    if isinstance(r, list):
        if len(r) != 2 or not all(_is_num(x) for x in r) or not 0 <= r[0] <= r[1]:
            raise RecipeError(f"obstacles.radius: expected a number >= 0 or [low, high] with "
                              f"0 <= low <= high, got {r!r}")
        radius = (float(r[0]), float(r[1]))
    else:
        rr = _num(table, "radius", "obstacles", low=0.0)
        radius = (rr, rr)
    clearance = _num(table, "clearance", "obstacles", low=0.0)
    if radius[0] + clearance <= 0:
        raise RecipeError("obstacles.clearance: radius + clearance must be positive "
                          "(the required distance D of Eq. 16), got 0")
    metric = _vec(table, "metric", "obstacles", k) if "metric" in table else (1.0,) * k
    if any(v < 0 for v in metric) or not any(v > 0 for v in metric):
        raise RecipeError(f"obstacles.metric: expected {k} numbers >= 0, not all zero "
                          f"(v of M = diag(v)/||v||), got {list(metric)}")
    b = table.get("mahalanobis", "none")
    if b == "none":
        maha = None
    elif not _is_num(b) or not b > 0:
        raise RecipeError(f"obstacles.mahalanobis: expected a number > 0 (the bound b of "
                          f"Eq. 16) or 'none', got {b!r}")
    else:
        maha = float(b)
    mode = _choice(table, "mode", "obstacles", AVOIDANCE_MODES, default="paper")
    return Obstacles(count, centre, radius, clearance, metric, maha, mode)


def _task_space(table: dict) -> TaskSpace:
    _known(table, _TASK_SPACE, "task_space")
    plane = _choice(table, "plane", "task_space", ("xy",), default="xy")
    height = _num(table, "height", "task_space", default=0.0)
    q_home = _vec(table, "q_home", "task_space", 7) if "q_home" in table else (0.0,) * 7
    base = _vec(table, "base_offset", "task_space", 3) if "base_offset" in table else (0.0,) * 3
    return TaskSpace(plane, height, q_home, base)


# --------------------------------------------------------------------- scalars
def _where(parent: str, key: str) -> str:
    return f"{parent}.{key}" if parent else key


def _known(table: Mapping, allowed: set[str], parent: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        where = f"[{parent}]" if parent else "the top level"
        raise RecipeError(f"{_where(parent, unknown[0])}: unknown key in {where}; allowed "
                          f"keys are {sorted(allowed)}")


_MISSING = object()


def _get(table: Mapping, key: str, parent: str, default: Any) -> Any:
    if key in table:
        return table[key]
    if default is _MISSING:
        raise RecipeError(f"{_where(parent, key)}: required key is missing")
    return default


def _table(data: Mapping, key: str, required: bool = False) -> dict | None:
    if key not in data:
        if required:
            raise RecipeError(f"{key}: required table [{key}] is missing")
        return None
    value = data[key]
    if not isinstance(value, dict):
        raise RecipeError(f"{key}: expected a table [{key}], got {type(value).__name__}")
    return value


def _array(data: Mapping, key: str) -> list:
    value = data.get(key, [])
    if not isinstance(value, list):
        raise RecipeError(f"{key}: expected an array of tables [[{key}]], got "
                          f"{type(value).__name__}")
    return value


def _is_num(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _num(table: Mapping, key: str, parent: str, *, low: float | None = None,
         positive: bool = False, default: Any = _MISSING) -> float:
    value = _get(table, key, parent, default)
    where = _where(parent, key)
    if not _is_num(value):
        raise RecipeError(f"{where}: expected a finite number, got {value!r}")
    value = float(value)
    if positive and not value > 0:
        raise RecipeError(f"{where}: expected a number > 0, got {value}")
    if low is not None and value < low:
        raise RecipeError(f"{where}: expected a number >= {low}, got {value}")
    return value


def _int(table: Mapping, key: str, parent: str, *, low: int | None = None,
         default: Any = _MISSING) -> int:
    value = _get(table, key, parent, default)
    where = _where(parent, key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise RecipeError(f"{where}: expected an integer, got {value!r}")
    if low is not None and value < low:
        raise RecipeError(f"{where}: expected an integer >= {low}, got {value}")
    return value


def _str(table: Mapping, key: str, parent: str, default: Any = _MISSING) -> str:
    value = _get(table, key, parent, default)
    if not isinstance(value, str) or (default is _MISSING and not value):
        raise RecipeError(f"{_where(parent, key)}: expected a non-empty string, got {value!r}")
    return value


def _choice(table: Mapping, key: str, parent: str, options: Sequence[str],
            default: Any = _MISSING) -> str:
    value = _get(table, key, parent, default)
    if value not in options:
        raise RecipeError(f"{_where(parent, key)}: expected one of {list(options)}, "
                          f"got {value!r}")
    return value


def _vec(table: Mapping, key: str, parent: str, dim: int | None = None) -> tuple[float, ...]:
    value = _get(table, key, parent, _MISSING)
    where = _where(parent, key)
    if not isinstance(value, list) or not value or not all(_is_num(x) for x in value):
        want = f"a list of {dim} numbers" if dim else "a non-empty list of numbers"
        raise RecipeError(f"{where}: expected {want}, got {value!r}")
    if dim is not None and len(value) != dim:
        raise RecipeError(f"{where}: expected {dim} numbers, got {len(value)}")
    return tuple(float(x) for x in value)


def _time(p: Mapping, key: str, duration: float) -> float:
    t = _num(p, "t", key)
    if not 0.0 <= t <= duration:
        raise RecipeError(f"{key}.t: expected a time in [0, duration = {duration:g}], got {t}")
    return t

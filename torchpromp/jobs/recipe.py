"""Task recipes: a TOML description of a trajectory-generation task.

A recipe says everything a generation run needs, and nothing about how it runs:
the robot and the space the primitive lives in, the demonstration-free ProMP
(start, goal, fixed interest points, the prior covariance; paper Algorithm 2), the
exploration points and their context distributions with the contextual fit's
settings (Algorithm 3, Eqs. 11-15), the obstacle distribution with its shapes,
clearance, metric ``v`` and Mahalanobis bound ``b`` (Eqs. 16-18), the arm's task
plane and link radii, and the output (count, shards, seed, sampling rate).

The schema is declarative: :data:`SCHEMA` lists every key of every section with its
type, range or choices, default and meaning, and one reader checks a recipe against
it (:func:`load_recipe`); ``datasets/README.md``'s schema table is generated from it
(:func:`schema_markdown`). Every error is a :class:`RecipeError` naming the key,
what was expected and what was found, and the recipe file; unknown keys are
rejected (a typo never silently falls back to a default). Limits of the model
(e.g. ``contextual.n_samples`` against the contextual fit's features) are checked
here too, so a recipe that loads is one the job can run.

Spaces. ``planar2`` and ``none`` recipes live in one space: the primitive's DoF
are the task coordinates. A ``wam7`` recipe's primitive is over the horizontal
plane (``space = "task"``, the paper's Fig. 5 setting: a 2-D primitive lifted to
the 7 joints by differential inverse kinematics that keeps the flange in the plane
``z = task_space.height`` with a vertical tool) or over the 7 joints
(``space = "joint"``; its points are flange positions in the plane mapped to
joints by inverse kinematics, ``targets = "task"``, or joint vectors,
``targets = "joint"``). Obstacles of a joint-space WAM recipe have Cartesian
centres ``(x, y, z)``; otherwise they live in the primitive's space (for the WAM
in task space: ``(x, y)`` in the plane, at the plane's height).

A ``start`` or ``goal`` given as a range is a context variable. The initial ProMP
is built from the range's centre, and the range becomes an exploration point at
``t = 0`` (start) or ``t = duration`` (goal) with a ``box`` context;
:attr:`Recipe.explore` lists all exploration points, these included, in time order.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .recipe_schema import (
    AVOIDANCE_MODES,
    MAX_FRAMES,
    MAX_SHARD_FRAMES,
    PRIORS,
    ROBOTS,
    SCHEMA,
    SHAPES,
    Key,
    RecipeError,
    _check,
    _read,
    schema_markdown,
)
from .scene import Box, Obstacles, check_scene

if TYPE_CHECKING:  # torch is loaded where a recipe makes tensors: reading one needs none
    import torch
    from torch import Tensor

__all__ = [
    "AVOIDANCE_MODES",
    "PRIORS",
    "ROBOTS",
    "SCHEMA",
    "SHAPES",
    "Box",
    "Exploration",
    "FixedPoint",
    "Key",
    "Obstacles",
    "Recipe",
    "RecipeError",
    "TaskSpace",
    "load_recipe",
    "schema_markdown",
]


# ----------------------------------------------------------------- dataclasses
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
class TaskSpace:
    """How a WAM recipe's plane maps to the arm: the horizontal plane ``z = height``
    (shoulder frame), the posture ``q_home`` (IK seed, redundancy), a tool of
    ``tool_length`` below the flange, and the link radii (None: the robot's)."""

    plane: str = "xy"
    height: float = 0.0
    q_home: tuple[float, ...] = (0.0,) * 7
    base_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tool_length: float = 0.0
    link_radii: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Recipe:
    """A parsed, checked recipe (see :data:`SCHEMA` for every key)."""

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
    prior: str = "isotropic"
    prior_goal_std: tuple[float, ...] | None = None
    prior_via_t: tuple[float, ...] = ()
    prior_via_std: tuple[float, ...] | None = None
    xi: tuple[float, float] = (1.0, 1.0)
    pin_start: bool = True
    rest: bool = True
    path: str = field(default="", compare=False, repr=False)

    # ------------------------------------------------------------- derived
    @property
    def n_dof(self) -> int:
        """DoF of the primitive (7 for a joint-space WAM, else the point dimension)."""
        return 7 if (self.robot == "wam7" and self.space == "joint") else self.start.dim

    @property
    def state_dim(self) -> int:
        """DoF of the recorded trajectories (LeRobot state): the 7 joints of any WAM
        recipe (a task-space one is lifted), else the primitive's."""
        return 7 if self.robot == "wam7" else self.n_dof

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
    def lifted(self) -> bool:
        """A WAM task-space recipe: a plane primitive lifted to the joints."""
        return self.robot == "wam7" and self.space == "task"

    @property
    def n_shards(self) -> int:
        return math.ceil(self.n_trajectories / self.shard_size)

    @property
    def explore_t(self) -> tuple[float, ...]:
        return tuple(p.t for p in self.explore)

    @property
    def n_features(self) -> int:
        """Polynomial context features of the contextual fit (``P * degree * d``)."""
        return len(self.explore) * self.degree * self.n_dof

    def times(self, dtype: torch.dtype | None = None, device=None) -> Tensor:
        """Frame times ``k / fps``, ``k = 0 .. n_frames - 1`` ``(T,)`` (float64 unless
        ``dtype``)."""
        import torch

        dtype = torch.float64 if dtype is None else dtype
        return torch.arange(self.n_frames, dtype=dtype, device=device) / self.fps

    def shard_seeds(self) -> list[int]:
        """One independent seed per shard, derived from ``seed`` only (shards can run
        anywhere, in any order, and merge to the same result)."""
        import torch

        ss = torch.Generator().manual_seed(self.seed)
        return [int(x) for x in torch.randint(0, 2**62, (self.n_shards,), generator=ss)]

    def shard_sizes(self) -> list[int]:
        full, rest = divmod(self.n_trajectories, self.shard_size)
        return [self.shard_size] * full + ([rest] if rest else [])

    def env_names(self) -> list[str]:
        """Column names of the flattened environment state: the exploration targets
        (``P * point_dim``), then obstacle centres (``O * obstacle_dim``) and radii
        (``O``), then the exploration points' confidences ``xi`` when they vary."""
        axes = _axis_names(self.point_dim, self.targets == "joint")
        names = [f"target{p}_{a}" for p in range(len(self.explore)) for a in axes]
        obs_axes = _axis_names(self.obstacle_dim, False)
        for o in range(self.obstacles.count):
            names += [f"obstacle{o}_{a}" for a in obs_axes]
        names += [f"obstacle{o}_radius" for o in range(self.obstacles.count)]
        if self.xi[0] != self.xi[1]:
            names += [f"xi{p}" for p in range(len(self.explore))]
        return names

    @property
    def env_dim(self) -> int:
        return len(self.env_names())

    def basis(self, dtype: torch.dtype | None = None, device=None):
        """The recipe's :class:`GaussianBasis`."""
        import torch

        from ..basis import GaussianBasis

        dtype = torch.float64 if dtype is None else dtype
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
        d.pop("path")
        return d


def _axis_names(dim: int, joint: bool) -> list[str]:
    if joint:
        return [f"q{j}" for j in range(dim)]
    if dim <= 3:
        return ["x", "y", "z"][:dim]
    return [f"y{j}" for j in range(dim)]


# --------------------------------------------------------------------- parsing
def load_recipe(source: str | Path) -> Recipe:
    """Parse and check a recipe from a path (a :class:`~pathlib.Path`, or a ``str`` of
    one line that names an existing file, ends in ``.toml`` or has no ``=``: TOML text
    always has one) or from TOML text. Raises :class:`RecipeError`, whose message ends
    with the recipe file when there is one."""
    path = None
    if isinstance(source, Path) or (isinstance(source, str) and "\n" not in source and (
            source.endswith(".toml") or "=" not in source or Path(source).is_file())):
        path = Path(source)
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise RecipeError(f"cannot read recipe {path}: {exc.strerror}") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise RecipeError(f"recipe {path} is not UTF-8 text (TOML is): byte "
                              f"0x{raw[exc.start]:02x} at offset {exc.start}") from None
    elif isinstance(source, str):
        text = source
    else:
        raise TypeError(f"source must be a path or TOML text, got {type(source).__name__}")
    try:
        data = tomllib.loads(text)
        recipe = _parse(data)
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"recipe is not valid TOML: {exc}"
                          + (f" (recipe file {path})" if path else "")) from None
    except RecipeError as exc:
        if path is None:
            raise
        raise RecipeError(f"{exc} (recipe file {path})") from None
    return dataclasses.replace(recipe, source=text, path="" if path is None else str(path))


def _table(data: Mapping, key: str, required: bool = False) -> dict:
    if key not in data:
        if required:
            raise RecipeError(f"{key}: required table [{key}] is missing")
        return {}
    value = data[key]
    if not isinstance(value, dict):
        raise RecipeError(f"{key}: expected a table [{key}], got {type(value).__name__}")
    return value


def _array(data: Mapping, key: str, what: str) -> list[dict]:
    value = data.get(key, [])
    if not isinstance(value, list):
        raise RecipeError(f"{key}: expected an array of tables [[{key}]], got "
                          f"{type(value).__name__}")
    for i, p in enumerate(value):
        if not isinstance(p, dict):
            raise RecipeError(f"{key}[{i}]: expected a table with {what}, got "
                              f"{type(p).__name__}")
    return value


def _box(v: dict, key: str) -> Box:
    if v["value"] is not None:
        if v["low"] is not None or v["high"] is not None:
            raise RecipeError(f"{key}: give either value or low/high, not both")
        return Box(v["value"], v["value"])
    if v["low"] is None or v["high"] is None:
        raise RecipeError(f"{key}: expected value = [...] or both low = [...] and high = [...]")
    return _ordered(v["low"], v["high"], key)


def _ordered(low: tuple, high: tuple, key: str) -> Box:
    if len(high) != len(low):
        raise RecipeError(f"{key}.high: expected {len(low)} numbers like low, got {len(high)}")
    for j, (a, b) in enumerate(zip(low, high, strict=True)):
        if a > b:
            raise RecipeError(f"{key}.low: expected low <= high in every entry, got "
                              f"low[{j}] = {a} > high[{j}] = {b}")
    return Box(low, high)


def _parse(data: dict) -> Recipe:
    top = _read(data, "", "", {})
    robot = top["robot"]
    wam = robot == "wam7"
    pr = _read(_table(data, "primitive", required=True), "primitive", "primitive",
               {"outer": {"robot": robot}, "d": None, "duration": math.inf},
               skip=("prior_goal_std", "prior_via_std", "prior_via_t"))
    space, targets, duration, fps = pr["space"], pr["targets"], pr["duration"], pr["fps"]
    if space == "joint" and not wam:
        raise RecipeError("primitive.space: 'joint' needs robot = 'wam7' (other robots "
                          f"have no joint space distinct from the task), got robot = {robot!r}")
    if targets == "joint" and space != "joint":
        raise RecipeError("primitive.targets: 'joint' needs space = 'joint' (robot = 'wam7'), "
                          f"got space = {space!r}")
    n_frames = duration * fps
    if not n_frames + 1 <= MAX_FRAMES:  # inf too
        raise RecipeError(f"primitive.duration: expected duration * fps + 1 <= {MAX_FRAMES} "
                          f"frames per trajectory, got {duration:g} * {fps} + 1 = "
                          f"{n_frames + 1:g}")
    if abs(n_frames - round(n_frames)) > 1e-9 * max(1.0, n_frames):
        raise RecipeError(f"primitive.duration: duration * fps must be a whole number of "
                          f"frames (frames are at k / fps), got {duration} * {fps} = {n_frames}")

    start = _box(_read(_table(data, "start", required=True), "start", "start", {}), "start")
    goal = _box(_read(_table(data, "goal", required=True), "goal", "goal", {}), "goal")
    d = start.dim
    expected_d = {"planar2": 2, "wam7": 7 if targets == "joint" else 2}.get(robot)
    if expected_d is not None and d != expected_d:
        what = "7 joint angles" if targets == "joint" else "a point (x, y) in the plane"
        raise RecipeError(f"start: robot {robot!r} with targets {targets!r} takes {what}, "
                          f"got {d} values")
    if goal.dim != d:
        raise RecipeError(f"goal: expected {d} values like start, got {goal.dim}")
    dims = {"d": d, "duration": duration}
    prior_extra = _read({k: v for k, v in data["primitive"].items()
                         if k.startswith("prior_")}, "primitive", "primitive", dims,
                        skip=tuple(k.name for k in SCHEMA["primitive"]
                                   if not k.name.startswith("prior_") or k.name == "prior_var"))
    goal_std, via_t, via_std = (prior_extra["prior_goal_std"], prior_extra["prior_via_t"],
                                prior_extra["prior_via_std"])
    if pr["prior"] == "min_jerk":
        if goal_std is None:
            goal_std = goal.std
        if via_t and via_std is None:
            raise RecipeError("primitive.prior_via_std: required with prior_via_t (the std of "
                              f"the via-point perturbations, {d} numbers)")
    elif any(k in data["primitive"] for k in ("prior_goal_std", "prior_via_t", "prior_via_std")):
        raise RecipeError("primitive.prior_goal_std: prior_goal_std/prior_via_t/prior_via_std "
                          "are only for prior = 'min_jerk'")

    fixed = []
    for i, p in enumerate(_array(data, "fixed_points", "t and y")):
        v = _read(p, "fixed_points[]", f"fixed_points[{i}]", dims)
        fixed.append(FixedPoint(v["t"], v["y"]))
    explore = []
    for i, p in enumerate(_array(data, "exploration", "t and context")):
        key = f"exploration[{i}]"
        v = _read(p, "exploration[]", key, dims)
        if v["context"] == "box":
            if v["low"] is None or v["high"] is None:
                raise RecipeError(f"{key}: context = 'box' needs low = [...] and high = [...] "
                                  f"({d} numbers each)")
            explore.append(Exploration(v["t"], "box", _ordered(v["low"], v["high"], key)))
        elif v["low"] is not None or v["high"] is not None:
            raise RecipeError(f"{key}: low/high are only for context = 'box', got context = "
                              f"{v['context']!r}")
        else:
            explore.append(Exploration(v["t"], "prior", None))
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

    ctx = _read(_table(data, "contextual", required=True), "contextual", "contextual", dims)
    obstacle_dim = 3 if (wam and space == "joint") else d
    obstacles = _obstacles(_table(data, "obstacles"), obstacle_dim)
    ts_table = _table(data, "task_space") if "task_space" in data else None
    if ts_table is not None and not wam:
        raise RecipeError(f"task_space: only for robot = 'wam7', got robot = {robot!r}")
    if wam and targets == "task" and ts_table is None:
        raise RecipeError("task_space: required for robot = 'wam7' with points in the "
                          "plane (the plane height and the arm's posture)")
    task_space = None
    if ts_table is not None:
        v = _read(ts_table, "task_space", "task_space", dims)
        task_space = TaskSpace(v["plane"], v["height"], v["q_home"], v["base_offset"],
                               v["tool_length"], v["link_radii"])
    out = _read(_table(data, "output", required=True), "output", "output", dims)
    recipe = Recipe(
        name=top["name"], robot=robot, space=space, targets=targets, duration=duration,
        fps=fps, n_basis=pr["n_basis"], prior_var=pr["prior_var"], lam=pr["lam"],
        basis_margin=pr["basis_margin"], start=start, goal=goal, fixed_points=tuple(fixed),
        explore=tuple(explore), sigma_lambda=ctx["sigma_lambda"], degree=ctx["degree"],
        n_samples=ctx["n_samples"], combine=ctx["combine"], intercept=ctx["intercept"],
        obstacles=obstacles, task_space=task_space, n_trajectories=out["n_trajectories"],
        shard_size=out["shard_size"], seed=out["seed"],
        task=out["task"] or top["description"] or top["name"], description=top["description"],
        prior=pr["prior"], prior_goal_std=goal_std, prior_via_t=via_t, prior_via_std=via_std,
        xi=ctx["xi"], pin_start=pr["pin_start"], rest=pr["rest"])
    if recipe.prior == "min_jerk" and not any(s > 0 for s in (goal_std or ())) \
            and not via_t:
        raise RecipeError("primitive.prior_goal_std: the min_jerk prior needs a perturbation: "
                          "a goal range, prior_goal_std > 0 or via-points")
    _check_recipe(recipe)
    check_scene(recipe.obstacles)
    return recipe


def _obstacles(table: dict, k: int) -> Obstacles:
    count = _read({"count": table["count"]} if "count" in table else {}, "obstacles",
                  "obstacles", {}, skip=tuple(x.name for x in SCHEMA["obstacles"]
                                              if x.name != "count"))["count"]
    if count == 0:
        _read(table, "obstacles", "obstacles", {"k": k}, skip=tuple(
            x.name for x in SCHEMA["obstacles"]))  # unknown keys only
        return Obstacles()
    v = _read(table, "obstacles", "obstacles", {"k": k})
    centre = _ordered(v["low"], v["high"], "obstacles")
    radius, clearance = v["radius"], v["clearance"]
    if radius[0] + clearance <= 0:
        raise RecipeError("obstacles.clearance: radius + clearance must be positive "
                          "(the required distance D of Eq. 16), got 0")
    metric = v["metric"] if v["metric"] is not None else (1.0,) * k
    if any(x < 0 for x in metric) or not any(x > 0 for x in metric):
        raise RecipeError(f"obstacles.metric: expected {k} numbers >= 0, not all zero "
                          f"(v of M = diag(v)/||v||), got {list(metric)}")
    if v["shape"] == "cylinder" and not v["bottom"] < v["top"]:
        raise RecipeError(f"obstacles.top: a cylinder needs bottom < top, got bottom = "
                          f"{v['bottom']}, top = {v['top']}")
    obstacles = Obstacles(count, centre, radius, clearance, metric, v["mahalanobis"],
                          v["mode"], v["shape"], v["bottom"], v["top"], v["whole_arm"],
                          v["metric_norm"], v["objective"], v["min_gap"])
    return obstacles


def _check_recipe(r: Recipe) -> None:
    """Invariants that also hold after :meth:`Recipe.with_overrides`, the model's limits
    among them."""
    for sec, name in (("output", "n_trajectories"), ("output", "shard_size"),
                      ("output", "seed"), ("output", "task"), ("contextual", "n_samples"),
                      ("primitive", "prior_var"), ("primitive", "n_basis")):
        key = next(k for k in SCHEMA[sec] if k.name == name)
        _check(key, getattr(r, name), f"{sec}.{name}", {})
    if r.n_frames * r.shard_size > MAX_SHARD_FRAMES:
        raise RecipeError(
            f"output.shard_size: expected shard_size * frames <= {MAX_SHARD_FRAMES} (a shard's "
            f"arrays are held in memory at once), got {r.shard_size} * {r.n_frames} = "
            f"{r.shard_size * r.n_frames}: lower shard_size to "
            f"{max(1, MAX_SHARD_FRAMES // r.n_frames)} or less")
    if r.n_samples < r.n_features:
        raise RecipeError(
            f"contextual.n_samples: expected an integer >= {r.n_features} (the contextual fit "
            f"has P * degree * d = {len(r.explore)} * {r.degree} * {r.n_dof} polynomial "
            f"features; fewer samples leave K_w underdetermined), got {r.n_samples}")

"""The recipe schema, declared: every key of every section with its type, range or
choices, default and meaning (:data:`SCHEMA`), the one checker that reads a section
against it (:func:`read_section`), and the Markdown table ``datasets/README.md`` holds
(:func:`schema_markdown`). :mod:`torchpromp.jobs.recipe` builds the recipe from it."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["AVOIDANCE_MODES", "PRIORS", "REQUIRED", "ROBOTS", "SCHEMA", "SHAPES", "Key",
           "RecipeError", "schema_markdown"]

#: Robots a recipe can name. ``wam7``: the 7-DoF Barrett WAM; ``planar2``: a point in
#: the plane (the paper's Fig. 4 setting); ``none``: any number of DoF, no kinematics.
ROBOTS = ("wam7", "planar2", "none")
#: Avoidance modes, as ``torchpromp.avoid`` names them: ``paper`` is Eq. 16/18 at the
#: closest time (equality, b as a ball); ``trajectory`` keeps the clearance as an
#: inequality over the whole trajectory (sequential convex programming).
AVOIDANCE_MODES = ("paper", "trajectory")
#: Obstacle shapes: ``sphere`` (metric distance to the centre, the paper's model) or
#: ``cylinder`` (vertical, from ``bottom`` to ``top`` relative to the centre's height).
SHAPES = ("sphere", "cylinder")
#: Prior covariances: ``isotropic`` is the paper's ``Sigma^0 = K I``; ``min_jerk`` adds
#: the covariance of minimum-jerk reaches to perturbed end points (and via-points).
PRIORS = ("isotropic", "min_jerk")
CONTEXTS = ("prior", "box")
COMBINE = ("product", "exact")

# Limits of the model, checked when a recipe loads (one place for both).
MAX_BASIS = 100  # basis functions per DoF: the weight covariance is (d Nf)^2 dense
PRIOR_VAR_RANGE = (1e-8, 1e3)  # K: below, Cholesky of Sigma^0 loses precision
MAX_DEGREE = 9  # context powers s^alpha: higher overflow the least squares' conditioning
MAX_SAMPLES = 10**6
MAX_TRAJECTORIES = 10**8  # seeds per shard and counters stay exact
MAX_OBSTACLES = 16
MAX_FRAMES = 10**5  # frames per trajectory (duration * fps + 1)
# frames in one shard (shard_size * frames): a WAM shard holds ~10 KB per trajectory
# and frame while it runs (its joints, flange path, tube, distances), ~10 GB here
MAX_SHARD_FRAMES = 10**6
# |coordinate| of start, goal, exploration and obstacle boxes (m or rad): values far
# beyond a robot's reach overflow the squared distances and the recorded margins
MAX_COORDINATE = 1e6
_COORD_WHY = "positions this large overflow the squared distances"


class RecipeError(ValueError):
    """A recipe that does not parse or does not make sense; the message names the key."""

REQUIRED = object()


@dataclass(frozen=True)
class Key:
    """One recipe key: its ``kind`` (``str``, ``bool``, ``num``, ``int``, ``choice``,
    ``vec``, ``range`` = a number or ``[low, high]``, ``bound`` = a number or
    ``"none"``, ``time``, ``times``, ``point`` = ``"min_jerk"`` or a vector), bounds
    ``low``/``high`` (``open_low``: strictly above ``low``), ``choices``, the length
    ``dim`` of vectors (a number or a name the parser resolves: ``d`` the point
    dimension, ``k`` the obstacles'), the ``default`` (a value, a function of the
    section's values read so far, or :data:`REQUIRED`), its meaning ``doc`` and the
    model limit ``why`` a bound stands for."""

    name: str
    kind: str
    default: Any = REQUIRED
    doc: str = ""
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    choices: tuple = ()
    dim: int | str | None = None
    why: str = ""


K = Key
_C = {"low": -MAX_COORDINATE, "high": MAX_COORDINATE, "why": _COORD_WHY}
_BOX_KEYS = (
    K("value", "vec", None, "a fixed point (d numbers)", **_C),
    K("low", "vec", None, "with high: a uniform range, which makes the point a context", **_C),
    K("high", "vec", None, "upper corner of the range", **_C),
)
#: Every section's keys, in reading order. ``""`` is the top level; ``name[]`` an array
#: of tables ``[[name]]``.
SCHEMA: dict[str, tuple[Key, ...]] = {
    "": (
        K("name", "str", doc="the recipe's name"),
        K("description", "str", "", "one line"),
        K("robot", "choice", "none", "the robot: the WAM, a point in the plane, or none",
          choices=ROBOTS),
    ),
    "primitive": (
        K("space", "choice", lambda v: "joint" if v["robot"] == "wam7" else "task",
          "the primitive's DoF: wam7 joints, or the task (the plane for wam7)",
          choices=("task", "joint")),
        K("targets", "choice", "task", "wam7 joint space: start/goal/points as plane (x, y) "
          "or joint vectors", choices=("task", "joint")),
        K("duration", "num", doc="seconds; duration * fps must be whole", low=0,
          open_low=True),
        K("fps", "int", doc="frames at exactly k / fps", low=1, high=1000),
        K("n_basis", "int", doc="Gaussian basis functions per DoF (Nf)", low=2,
          high=MAX_BASIS, why="the weight covariance is dense (d Nf)^2"),
        K("prior_var", "num", doc="K of Sigma^0 = K I (isotropic), or the floor added to "
          "the min-jerk covariance", low=PRIOR_VAR_RANGE[0], high=PRIOR_VAR_RANGE[1],
          why="the prior's Cholesky factor must stay accurate"),
        K("prior", "choice", "isotropic", "the prior covariance: the paper's K I, or min-jerk "
          "reaches to perturbed end points (and via-points) plus K I", choices=PRIORS),
        K("prior_goal_std", "vec", None, "min_jerk: std of the end point perturbation per "
          "DoF (default: the goal range's std)", low=0, dim="d"),
        K("prior_via_t", "times", (), "min_jerk: times of perturbed via-points"),
        K("prior_via_std", "vec", None, "min_jerk: std of the via-point perturbations per DoF",
          low=0, dim="d"),
        K("lam", "num", 1e-2, "lambda of the fixed points, S* = lambda^2 Phi^T Sigma^0 Phi",
          low=0, high=1e6, why="lambda^2 scales a covariance: far larger overflows"),
        K("basis_margin", "num", 0.0, "basis centres spread over [-margin, 1 + margin]", low=0,
          high=10, why="the basis must cover [0, 1]: far larger overflows its features"),
        K("pin_start", "bool", True, "a fixed start is a hard constraint on every trajectory "
          "(the robot's start: no avoidance moves it)"),
        K("rest", "bool", True, "zero velocity at t = 0 and t = duration, hard (at rest at "
          "both ends)"),
    ),
    "start": _BOX_KEYS,
    "goal": _BOX_KEYS,
    "fixed_points[]": (
        K("t", "time", doc="time of the fixed point, in [0, duration]"),
        K("y", "point", "min_jerk", "'min_jerk' (on the min-jerk path) or d numbers", dim="d"),
    ),
    "exploration[]": (
        K("t", "time", doc="time of the exploration point, in [0, duration]"),
        K("context", "choice", "prior", "targets from the prior's marginal at t, or uniform "
          "in [low, high]", choices=CONTEXTS),
        K("low", "vec", None, "box: lower corner (d numbers)", dim="d", **_C),
        K("high", "vec", None, "box: upper corner (d numbers)", dim="d", **_C),
    ),
    "contextual": (
        K("sigma_lambda", "num", doc="lambda_p ~ U[0, sigma_lambda] of the synthetic data",
          low=0, high=1e6, why="lambda_p scales the synthetic covariances: far larger overflows"),
        K("degree", "int", doc="order alpha of the context features", low=1, high=MAX_DEGREE,
          why="higher powers make the least squares ill-conditioned"),
        K("n_samples", "int", doc="N_data synthetic conditionings (>= P * degree * d)",
          low=1, high=MAX_SAMPLES),
        K("combine", "choice", "product", "the paper's product (Eqs. 7-8) or exact joint "
          "conditioning", choices=COMBINE),
        K("intercept", "bool", False, "a constant covariance term Lambda_0 (not in the paper)"),
        K("xi", "range", 1.0, "confidence xi of every exploration point, fixed or drawn "
          "uniform per trajectory (Eq. 13)", low=0, high=1, open_low=True),
    ),
    "obstacles": (
        K("count", "int", 0, "obstacles per trajectory (0: none)", low=0, high=MAX_OBSTACLES),
        K("low", "vec", REQUIRED, "range of centres, obstacle space (k numbers)", dim="k", **_C),
        K("high", "vec", REQUIRED, "upper corner of the centres' range", dim="k", **_C),
        K("radius", "range", doc="radius, fixed or uniform [low, high] (m)", low=0),
        K("clearance", "num", doc="required distance = radius + clearance (+ link radius)",
          low=0),
        K("min_gap", "num", 0.01, "least gap between two obstacles' surfaces (m): scenes are "
          "drawn again until every pair keeps it", low=0),
        K("metric", "vec", None, "v of the distance sqrt(sum v_i d_i^2) (default all ones)",
          dim="k"),
        K("metric_norm", "choice", "euclidean", "euclidean: v as given (metres); paper: "
          "M = diag(v) / ||v||", choices=("euclidean", "paper")),
        K("mahalanobis", "bound", None, "b of Eq. 16, or 'none'", low=0, open_low=True),
        K("mode", "choice", "paper", "Eq. 16/18 at the closest time, or clearance at every "
          "time", choices=AVOIDANCE_MODES),
        K("objective", "choice", "euclidean", "trajectory mode: the closest weights "
          "(euclidean) or the most likely ones (mahalanobis, ||u||^2 for w = mu + L u)",
          choices=("euclidean", "mahalanobis")),
        K("shape", "choice", "sphere", "sphere (metric distance to the centre) or vertical "
          "cylinder", choices=SHAPES),
        K("bottom", "num", 0.0, "cylinder: bottom relative to the centre's height (m)"),
        K("top", "num", 0.0, "cylinder: top relative to the centre's height (m)"),
        K("whole_arm", "bool", True, "wam7: every link keeps clearance, not the flange only"),
    ),
    "task_space": (
        K("plane", "choice", "xy", "the task plane", choices=("xy",)),
        K("height", "num", 0.0, "z of the plane in the shoulder frame (m)"),
        K("q_home", "vec", (0.0,) * 7, "posture: IK seed and redundancy resolution", dim=7),
        K("base_offset", "vec", (0.0,) * 3, "shoulder in the world frame (m)", dim=3),
        K("tool_length", "num", 0.0, "a vertical tool below the flange (m)", low=0, high=0.5),
        K("link_radii", "vec", None, "radii of upper arm, forearm, hand (m; default: "
          "robots.WAM7_LINK_RADII)", low=0, dim=3),
    ),
    "output": (
        K("n_trajectories", "int", doc="trajectories to generate", low=1,
          high=MAX_TRAJECTORIES),
        K("shard_size", "int", lambda v: min(v["n_trajectories"], 1000),
          "trajectories per shard (default min(n, 1000))", low=1),
        K("seed", "int", 0, "seed of everything", low=0, high=2**63 - 1),
        K("task", "str", None, "the LeRobot task string (default: description or name)"),
    ),
}
_TABLES = [s.removesuffix("[]") for s in SCHEMA if s]


def _fmt(x: Any) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _where(parent: str, key: str) -> str:
    return f"{parent}.{key}" if parent else key


def _is_num(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _bounded(k: Key, v: float, where: str, what: str) -> None:
    if k.low is not None and (v <= k.low if k.open_low else v < k.low):
        raise RecipeError(f"{where}: expected {what} {'>' if k.open_low else '>='} "
                          f"{_fmt(k.low)}, got {_fmt(v)}" + (f" ({k.why})" if k.why else ""))
    if k.high is not None and v > k.high:
        raise RecipeError(f"{where}: expected {what} <= {_fmt(k.high)}, got {_fmt(v)}"
                          + (f" ({k.why})" if k.why else ""))


def _range_text(k: Key, what: str = "a number") -> str:
    lo = "" if k.low is None else f" {'>' if k.open_low else '>='} {_fmt(k.low)}"
    hi = "" if k.high is None else f"{' and' if lo else ''} <= {_fmt(k.high)}"
    return f"{what}{lo}{hi}"


def _check(k: Key, value: Any, where: str, dims: Mapping[str, Any]) -> Any:
    """One value against its key; returns it converted (tuples for lists)."""
    kind = k.kind
    if kind == "str":
        if not isinstance(value, str) or (k.default is REQUIRED and not value):
            raise RecipeError(f"{where}: expected a non-empty string, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise RecipeError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind == "choice":
        if value not in k.choices:
            raise RecipeError(f"{where}: expected one of {list(k.choices)}, got {value!r}")
        return value
    if kind in ("num", "time"):
        if not _is_num(value):
            raise RecipeError(f"{where}: expected a finite number, got {value!r}")
        value = float(value)
        if kind == "time" and not 0.0 <= value <= dims["duration"]:
            raise RecipeError(f"{where}: expected a time in [0, duration = "
                              f"{dims['duration']:g}], got {value}")
        _bounded(k, value, where, "a number")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise RecipeError(f"{where}: expected an integer, got {value!r}")
        _bounded(k, value, where, "an integer")
        return value
    if kind == "bound":
        if value == "none":
            return None
        if not _is_num(value) or (k.low is not None and not value > k.low):
            raise RecipeError(f"{where}: expected {_range_text(k)} or 'none', got {value!r}")
        return float(value)
    if kind == "range":
        pair = value if isinstance(value, list) else [value, value]
        if not (len(pair) == 2 and all(_is_num(x) for x in pair) and pair[0] <= pair[1]
                and all((x > k.low if k.open_low else x >= k.low) if k.low is not None
                        else True for x in pair)
                and (k.high is None or pair[1] <= k.high)):
            raise RecipeError(f"{where}: expected {_range_text(k)} or [low, high] with "
                              f"low <= high in that range, got {value!r}")
        return (float(pair[0]), float(pair[1]))
    if kind == "point" and value == "min_jerk":
        return None
    if kind == "times":
        if not isinstance(value, list) or not all(_is_num(x) for x in value):
            raise RecipeError(f"{where}: expected a list of times, got {value!r}")
        for x in value:
            _check(Key(k.name, "time"), x, where, dims)
        return tuple(float(x) for x in value)
    # vec / point
    dim = dims.get(k.dim) if isinstance(k.dim, str) else k.dim
    if not isinstance(value, list) or not value or not all(_is_num(x) for x in value):
        want = f"a list of {dim} numbers" if dim else "a non-empty list of numbers"
        if kind == "point":
            want = f"'min_jerk' or {want}"
        raise RecipeError(f"{where}: expected {want}, got {value!r}")
    if dim is not None and len(value) != dim:
        raise RecipeError(f"{where}: expected {dim} numbers, got {len(value)}")
    for x in value:
        _bounded(k, float(x), where, "numbers")
    return tuple(float(x) for x in value)


def _read(table: Mapping, section: str, where: str, dims: Mapping[str, Any],
          skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """Check ``table`` against ``SCHEMA[section]`` (unknown keys, required keys, each
    value); returns every key's value, defaults filled in."""
    keys = SCHEMA[section]
    allowed = {k.name for k in keys} | (set(_TABLES) if section == "" else set())
    unknown = sorted(set(table) - allowed)
    if unknown:
        place = f"[{where}]" if where else "the top level"
        raise RecipeError(f"{_where(where, unknown[0])}: unknown key in {place}; allowed "
                          f"keys are {sorted(allowed)}")
    out: dict[str, Any] = dict(dims.get("outer", {}))
    for k in keys:
        if k.name in skip:
            continue
        if k.name in table:
            out[k.name] = _check(k, table[k.name], _where(where, k.name), dims)
        elif k.default is REQUIRED:
            raise RecipeError(f"{_where(where, k.name)}: required key is missing")
        else:
            val = k.default(out) if callable(k.default) else k.default
            if k.kind == "range" and _is_num(val):  # a fixed default is the range [v, v]
                val = (float(val), float(val))
            out[k.name] = val
    return out


def _toml(v: Any) -> str:
    """A default as it is written in TOML."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return _fmt(v)


def schema_markdown() -> str:
    """The schema as a Markdown table (``datasets/README.md`` holds this text)."""
    rows = ["| section | key | type | range / choices | default | meaning |",
            "|---|---|---|---|---|---|"]
    for section, keys in SCHEMA.items():
        sec = "(top)" if not section else (f"[[{section[:-2]}]]" if section.endswith("[]")
                                           else f"[{section}]")
        for k in keys:
            if k.choices:
                rng = " / ".join(f"`{c!r}`".replace("'", '"') for c in k.choices)
            elif k.kind in ("num", "int", "range", "bound") or k.low is not None:
                rng = _range_text(k, "").strip() or "any"
            else:
                rng = f"{k.dim} numbers" if k.dim else ""
            if k.default is REQUIRED:
                default = "required"
            elif callable(k.default) or k.default is None:
                default = "see meaning"
            else:
                default = f"`{_toml(k.default)}`"
            rows.append(f"| {sec} | `{k.name}` | {k.kind} | {rng} | {default} | {k.doc} |")
    return "\n".join(rows) + "\n"

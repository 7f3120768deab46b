"""The recipe's scene: uniform boxes (fixed points, ranges of start, goal and obstacle
centres) and the obstacle distribution, whose draws keep ``min_gap`` between every pair
of obstacles. Reading a recipe needs no torch; drawing from it does."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .recipe_schema import RecipeError

if TYPE_CHECKING:
    import torch
    from torch import Tensor

__all__ = ["MAX_SCENE_DRAWS", "PROBE_SCENES", "Box", "Obstacles", "check_scene"]

#: Rounds of redrawing a shard's scenes that break obstacles.min_gap before giving up.
MAX_SCENE_DRAWS = 1000
#: Scenes a recipe's obstacle ranges are probed with when it is read.
PROBE_SCENES = 2000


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

    @property
    def std(self) -> tuple[float, ...]:
        """Standard deviation of ``U[low, high]`` per entry, ``(high - low) / sqrt(12)``."""
        return tuple((b - a) / math.sqrt(12.0) for a, b in zip(self.low, self.high, strict=True))

    def sample(self, n: int, generator: torch.Generator | None = None,
               dtype: torch.dtype | None = None, device=None) -> Tensor:
        """``n`` uniform draws ``(n, k)`` (a fixed box repeats its value; float64 unless
        ``dtype``)."""
        import torch

        dtype = torch.float64 if dtype is None else dtype
        lo = torch.tensor(self.low, dtype=dtype, device=device)
        hi = torch.tensor(self.high, dtype=dtype, device=device)
        u = torch.rand(n, self.dim, dtype=dtype, device=device, generator=generator)
        return lo + (hi - lo) * u


@dataclass(frozen=True)
class Obstacles:
    """Obstacle distribution: ``count`` centres uniform in ``centre`` (obstacle space:
    the plane for task-space and planar recipes, Cartesian 3-D for a joint-space
    WAM), radii uniform in ``radius``; required distance ``radius + clearance``
    (plus the link radius for the arm's points). ``shape = "cylinder"``: vertical,
    from ``bottom`` to ``top`` metres relative to the centre's height."""

    count: int = 0
    centre: Box | None = None
    radius: tuple[float, float] = (0.0, 0.0)
    clearance: float = 0.0
    metric: tuple[float, ...] | None = None
    mahalanobis: float | None = None
    mode: str = "paper"
    shape: str = "sphere"
    bottom: float = 0.0
    top: float = 0.0
    whole_arm: bool = True
    metric_norm: str = "euclidean"
    objective: str = "euclidean"
    min_gap: float = 0.0

    def metric_weights(self) -> tuple[float, ...] | None:
        """``w`` of the clearance distance ``sqrt(sum_i w_i d_i^2)``: ``v`` itself
        (``euclidean``) or ``v / ||v||`` (``paper``, the paper's ``M``)."""
        if self.metric is None:
            return None
        if self.metric_norm == "euclidean":
            return self.metric
        norm = math.sqrt(sum(x * x for x in self.metric))
        return tuple(x / norm for x in self.metric)

    def sample(self, n: int, generator: torch.Generator | None = None,
               dtype: torch.dtype | None = None, device=None) -> tuple[Tensor, Tensor]:
        """Draw ``n`` obstacle sets: centres ``(n, count, k)``, radii ``(n, count)``, every
        pair at least ``min_gap`` apart (surface to surface, in the plane of the first two
        coordinates: standing cylinders, or spheres of a planar task). A set that breaks
        it is drawn again, all of them in one batch per round, so the scenes depend on the
        generator alone."""
        import torch

        dtype = torch.float64 if dtype is None else dtype
        if self.count == 0 or self.centre is None:
            return (torch.zeros(n, 0, 0, dtype=dtype, device=device),
                    torch.zeros(n, 0, dtype=dtype, device=device))
        radius = Box((self.radius[0],), (self.radius[1],))
        c = torch.empty(n, self.count, self.centre.dim, dtype=dtype, device=device)
        r = torch.empty(n, self.count, dtype=dtype, device=device)
        todo = torch.arange(n, device=device)
        for _ in range(MAX_SCENE_DRAWS):
            m = todo.numel()
            cc = self.centre.sample(m * self.count, generator, dtype, device)
            rr = radius.sample(m * self.count, generator, dtype, device)
            c[todo], r[todo] = cc.reshape(m, self.count, -1), rr.reshape(m, self.count)
            todo = todo[~self.keeps_gap(c[todo], r[todo])]
            if todo.numel() == 0:
                return c, r
        raise RecipeError(f"obstacles.min_gap: after {MAX_SCENE_DRAWS} draws, {todo.numel()} "
                          f"of {n} scenes still have two obstacles closer than "
                          f"{self.min_gap} m: widen obstacles.low/high or lower min_gap")

    def keeps_gap(self, centres: Tensor, radii: Tensor) -> Tensor:
        """``(n,)``: every pair of obstacles ``(n, O, k)``, ``(n, O)`` keeps ``min_gap``."""
        import torch

        if self.count < 2:
            return torch.ones(centres.shape[0], dtype=torch.bool, device=centres.device)
        xy = centres[..., :2]
        gap = (xy[:, :, None] - xy[:, None]).norm(dim=-1) - radii[:, :, None] - radii[:, None]
        off = ~torch.eye(self.count, dtype=torch.bool, device=centres.device)
        return (gap[:, off] >= self.min_gap).all(-1)


def check_scene(obstacles: Obstacles) -> None:
    """A recipe whose obstacle ranges cannot keep ``min_gap`` is refused when it is read,
    not in a shard: a fixed probe of scenes (plain Python: reading a recipe needs no
    torch) must hold at least one that keeps it."""
    count = obstacles.count
    if count < 2:
        return
    rng = random.Random(0)
    lo, hi = obstacles.centre.low[:2], obstacles.centre.high[:2]
    for _ in range(PROBE_SCENES):
        c = [[rng.uniform(a, b) for a, b in zip(lo, hi, strict=True)] for _ in range(count)]
        r = [rng.uniform(*obstacles.radius) for _ in range(count)]
        if all(math.dist(c[i], c[j]) - r[i] - r[j] >= obstacles.min_gap
               for i in range(count) for j in range(i + 1, count)):
            return
    raise RecipeError(f"obstacles.min_gap: none of {PROBE_SCENES} scenes drawn from "
                      f"obstacles.low/high and radius keeps {obstacles.min_gap} m between "
                      f"{count} obstacles: widen the range or lower min_gap")

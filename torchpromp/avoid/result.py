"""What :func:`~torchpromp.avoid.avoid` returns: per-problem weights and statuses.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import torch
from torch import Tensor

from ..promp import ProMP

PointsFn = Callable[[Tensor], tuple[Tensor, Tensor]]


class AvoidStatus(IntEnum):
    """Why a problem ended where it did (``AvoidResult.status`` holds these codes)."""

    #: Solved: the constraints hold at the returned weights (paper mode, one
    #: obstacle: the global optimum; several: a blockwise-optimal point;
    #: trajectory mode: the SCP converged).
    SOLVED = 0
    #: Nothing to avoid: the mean already has the clearance; returned unchanged.
    CLEAR = 1
    #: No point at the clearance lies inside the Mahalanobis bound (trajectory
    #: mode: proven, ``info["reason"]`` says how: a fixed point inside a clearance,
    #: or the ball's image inside one; or the convex subproblem at an iterate has no
    #: solution, see :func:`avoid`).
    INFEASIBLE = 2
    #: The numerical solver failed (a subproblem not solved within its iteration
    #: limit and not proven infeasible, or a root finder that did not bracket).
    SOLVER_FAILED = 3
    #: Feasible but not certified: trajectory mode, the SCP stopped at ``max_iter``
    #: with an iterate that keeps the clearance (returned) but has not met the
    #: convergence test; paper mode, the block descent over several obstacles did not
    #: settle, or (``d >= 3``) no duality certificate of global optimality exists.
    #: The weights are always feasible with this status.
    NOT_CONVERGED = 4
    #: Trajectory mode: no start of the SCP (the mean, then each obstacle's own
    #: solution) reached a point with the clearance, and infeasibility is not proven
    #: (a solution may exist that the local method does not find). Weights are NaN.
    LOCALLY_INFEASIBLE = 5


@dataclass
class AvoidResult:
    """Outcome of :func:`avoid` for a batch of problems ``(*B,)``.

    Attributes
    ----------
    weights:
        ``(*B, n)`` avoiding weights; NaN where ``feasible`` is False, so that an
        infeasible problem cannot be executed by accident.
    feasible:
        ``(*B,)`` bool: the weights satisfy the constraints.
    status:
        ``(*B,)`` long, :class:`AvoidStatus` codes; :meth:`status_names` spells them.
    objective:
        ``(*B,)`` ``||w - mu||^2`` (NaN where infeasible).
    mahalanobis:
        ``(*B,)`` Mahalanobis distance of the solution: paper mode, the largest over
        obstacles of the marginal one at ``t*`` (Eq. 17, square-rooted); trajectory
        mode ``||u||``, the weight-space one (it bounds every marginal one). NaN
        where infeasible.
    clearance:
        ``(*B,)`` the smallest metric distance to an obstacle minus its clearance
        ``D`` at the solution, over the closest times (paper) or the grid
        (trajectory); ``>= 0`` up to round-off when feasible. Where infeasible:
        NaN (paper) or the last SCP iterate's shortfall (trajectory, negative).
    closest_time:
        Paper mode: ``(*B, O)`` times ``t*`` at which each obstacle is handled.
    iterations:
        ``(*B,)`` SCP iterations (trajectory) or block sweeps (paper).
    """

    weights: Tensor
    feasible: Tensor
    status: Tensor
    promp: ProMP
    objective: Tensor
    mahalanobis: Tensor
    clearance: Tensor
    closest_time: Tensor | None = None
    iterations: Tensor | None = None
    info: dict = field(default_factory=dict)

    def trajectory(self, t, observe: str = "position") -> Tensor:
        """Positions of the avoiding weights at ``t (T,)`` -> ``(*B, T, m)``; NaN
        rows for infeasible problems."""
        w = torch.nan_to_num(self.weights)
        y = self.promp.trajectory(w, t=t, observe=observe)
        bad = ~self.feasible
        return y.masked_fill(bad[..., None, None], float("nan"))

    def status_names(self) -> list[str]:
        """The status of every problem, flattened in batch order, as names."""
        return [AvoidStatus(int(s)).name for s in self.status.reshape(-1).tolist()]


# ======================================================================== API

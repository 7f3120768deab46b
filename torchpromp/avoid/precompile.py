"""numba's loops of the avoidance engine (:mod:`~torchpromp.avoid.scp_compiled`,
:mod:`~torchpromp.avoid.active_set`), compiled for this machine ahead of the first job
or test: ``make setup`` runs :func:`warm_up`."""

from __future__ import annotations

import torch

__all__ = ["warm_up"]


def warm_up() -> None:
    """Compile the compiled SCP and its subproblem loop for this machine (numba caches
    the machine code next to the modules: about 25 s once, then about 0.5 s to load
    per process), by solving two small problems with and without the ball."""
    from ..basis import GaussianBasis
    from ..prior import from_endpoints
    from .api import avoid

    f64 = torch.float64
    p = from_endpoints(torch.zeros(2, dtype=f64), torch.ones(2, dtype=f64), GaussianBasis(8),
                       prior_var=1e-2, fixed_t=[0.0, 1.0])
    obs = p.mean_trajectory(torch.tensor([0.3, 0.6], dtype=f64))[None]  # on the mean
    for b in (3.0, None):
        avoid(p, obs, 0.05, mode="trajectory", mahalanobis=b)

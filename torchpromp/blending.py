"""Products of ProMPs (paper Eqs. 7-8): blending two primitives over the same basis."""

from __future__ import annotations

import torch

from ._linalg import robust_cholesky, symmetrize
from .promp import ProMP

__all__ = ["product"]


def product(p1: ProMP, p2: ProMP) -> ProMP:
    """Product of two ProMPs over the same basis (paper Eqs. 7-8).

    ``mu = Sigma_2 S^-1 mu_1 + Sigma_1 S^-1 mu_2``, ``Sigma = Sigma_1 S^-1 Sigma_2``
    with ``S = Sigma_1 + Sigma_2``, evaluated as ``X_i = L^-1 Sigma_i`` from the
    Cholesky factor of ``S`` (jittered where ``S`` is singular): no inverse, and
    finite when both covariances are nearly singular (tight via-points). The mean
    is computed in the equivalent form
    ``(mu_1 + mu_2)/2 + (Sigma_1 - Sigma_2) S^-1 (mu_2 - mu_1)/2``, which keeps
    directions in which both factors are certain. Batch shapes broadcast.
    """
    _check_same_space(p1, p2, ("p1", "p2"))
    s1, s2 = p1.cov, p2.cov
    chol = robust_cholesky(s1 + s2, "Sigma_1 + Sigma_2")
    x1 = torch.linalg.solve_triangular(chol, s1, upper=False)
    x2 = torch.linalg.solve_triangular(chol, s2, upper=False)
    # Eq. 7 rewritten with Sigma_2 S^-1 = I - Sigma_1 S^-1 (and symmetrised):
    # mu = (mu_1 + mu_2)/2 + (Sigma_1 - Sigma_2) S^-1 (mu_2 - mu_1) / 2. As printed,
    # Eq. 7 multiplies both means by a covariance, so where S is singular (both
    # factors certain in a shared direction, e.g. one hard posterior with itself)
    # the jittered solve would zero the mean there; this form keeps it.
    diff = (p2.mean - p1.mean).unsqueeze(-1).expand(*chol.shape[:-1], 1)
    z = torch.linalg.solve_triangular(chol, diff, upper=False)
    mean = 0.5 * (p1.mean + p2.mean) + 0.5 * ((x1 - x2).mT @ z).squeeze(-1)
    cov = symmetrize(x1.mT @ x2)
    return p1._derived(mean, cov, None)


def _check_same_space(p1: ProMP, p2: ProMP, names: tuple[str, str]) -> None:
    """Refuse two ProMPs whose weights are not the same coordinates."""
    a, b = names
    if not isinstance(p1, ProMP) or not isinstance(p2, ProMP):
        raise TypeError(f"{a} and {b} must be ProMPs")
    if p1.dtype != p2.dtype:
        raise TypeError(f"{a} has dtype {p1.dtype} but {b} has {p2.dtype}")
    if p1.device != p2.device:
        raise ValueError(f"{a} is on {p1.device} but {b} is on {p2.device}")
    if p1.n_weights != p2.n_weights or p1.n_basis != p2.n_basis:
        raise ValueError(f"{a} and {b} need the same basis size and DoF count, got "
                         f"{p1.n_dof}x{p1.n_basis} and {p2.n_dof}x{p2.n_basis}")
    # Weights of different bases or durations are different coordinates: combining
    # them would be meaningless.
    b1, b2 = p1.basis, p2.basis
    if not (torch.equal(b1.centers, b2.centers.to(b1.centers)) and torch.equal(
            b1.width, b2.width.to(b1.width)) and torch.equal(p1.duration, p2.duration)):
        raise ValueError(f"{a} and {b} must share the basis (centres, width) and duration")

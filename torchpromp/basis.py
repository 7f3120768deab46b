"""Normalised Gaussian basis functions over phase (paper Section II-A)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["GaussianBasis"]


class GaussianBasis(nn.Module):
    r"""Normalised Gaussian basis over the phase ``z in [0, 1]``.

    ``b_i(z) = exp(-(z - c_i)^2 / (2 h))`` and ``phi_i = b_i / sum_j b_j``.
    The derivative is analytic: ``dphi_i/dz = phi_i (g_i - sum_j phi_j g_j)`` with
    ``g_i = -(z - c_i) / h``.

    Parameters
    ----------
    n_basis:
        Number of basis functions per DoF (``Nf``).
    width:
        The variance ``h`` of each kernel. Default: ``(spacing)^2 / 2``, which makes
        neighbouring kernels cross at ``exp(-1/4) ~ 0.78`` of their peak, smooth
        enough for min-jerk paths with 10-30 kernels.
    centers:
        Explicit centres ``(Nf,)``; default ``Nf`` points spread uniformly over
        ``[-margin, 1 + margin]``.
    margin:
        How far outside ``[0, 1]`` the default centres reach (``0`` by default).
    dtype, device:
        Of the stored centres and width (float64 by default). Evaluation follows
        the dtype and device of the phase it is given.
    """

    centers: Tensor
    width: Tensor

    def __init__(
        self,
        n_basis: int,
        width: float | None = None,
        centers: Tensor | None = None,
        margin: float = 0.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if centers is None:
            if not isinstance(n_basis, int) or n_basis < 2:
                raise ValueError(f"n_basis must be an int >= 2, got {n_basis!r}")
            centers = torch.linspace(-margin, 1.0 + margin, n_basis, dtype=dtype, device=device)
        else:
            centers = torch.as_tensor(centers, dtype=dtype, device=device)
            if centers.ndim != 1 or centers.numel() != n_basis:
                raise ValueError(
                    f"centers must have shape ({n_basis},), got {tuple(centers.shape)}"
                )
            if not torch.isfinite(centers).all():
                raise ValueError("centers must be finite")
        if width is None:
            spacing = (centers.max() - centers.min()).item() / max(n_basis - 1, 1)
            width = 0.5 * spacing**2
        if not (isinstance(width, int | float) and math.isfinite(width) and width > 0):
            raise ValueError(f"width must be a positive finite number, got {width!r}")
        self.register_buffer("centers", centers)
        self.register_buffer("width", torch.tensor(float(width), dtype=dtype, device=device))

    @property
    def n_basis(self) -> int:
        return self.centers.numel()

    def _log_kernels(self, z: Tensor) -> tuple[Tensor, Tensor]:
        diff = z.unsqueeze(-1) - self.centers.to(z)  # (*z, Nf)
        g = -diff / self.width.to(z)  # d log b_i / dz
        return 0.5 * g * diff, g  # log b_i = -diff^2 / (2h)

    def forward(self, z: Tensor) -> Tensor:
        """Basis values: ``z (*shape)`` -> ``(*shape, Nf)``, rows summing to one."""
        log_b, _ = self._log_kernels(z)
        # softmax of the log-kernels is the normalised basis, and stays finite far
        # outside the centres where every b_i underflows.
        return torch.softmax(log_b, dim=-1)

    def derivative(self, z: Tensor) -> Tensor:
        """Analytic ``dphi/dz``: ``z (*shape)`` -> ``(*shape, Nf)`` (rows sum to zero)."""
        log_b, g = self._log_kernels(z)
        phi = torch.softmax(log_b, dim=-1)
        return phi * (g - (phi * g).sum(-1, keepdim=True))

    def rows(self, z: Tensor, derivatives: tuple[int, ...] = (0,)) -> Tensor:
        """Stacked basis rows ``(*shape, R, Nf)`` for the requested derivative orders
        (0: values, 1: ``d/dz``), in the order given."""
        out = []
        for k in derivatives:
            if k == 0:
                out.append(self.forward(z))
            elif k == 1:
                out.append(self.derivative(z))
            else:
                raise ValueError(f"derivatives must be 0 or 1, got {k}")
        return torch.stack(out, dim=-2)

    def extra_repr(self) -> str:
        return f"n_basis={self.n_basis}, width={self.width.item():.4g}"

"""Signed distances from arm points to obstacles: spheres and vertical cylinders.

Obstacles are given by centres ``(*B, O, 3)`` and radii ``(*B, O)``. A ``sphere``
is the ball around the centre; a ``cylinder`` is vertical, its axis through the
centre, from ``z_c + bottom`` to ``z_c + top`` (bottles on a table). The distance
of a point outside is the Euclidean distance to the solid; inside it is minus the
depth (the distance to the nearest face), so ``distance >= radius_p + clearance``
means a sphere of radius ``radius_p`` around the point keeps ``clearance`` from it.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["obstacle_distance"]


def obstacle_distance(points: Tensor, centres: Tensor, radii: Tensor, shape: str = "sphere",
                      bottom: float = 0.0, top: float = 0.0) -> Tensor:
    """Signed distance of points to every obstacle's surface.

    points ``(*B, P, 3)``, centres ``(*B, O, 3)``, radii ``(*B, O)`` -> ``(*B, P, O)``
    (batch dimensions broadcast). ``shape``: ``"sphere"`` or ``"cylinder"`` (vertical,
    ``z`` from ``centre_z + bottom`` to ``centre_z + top``).
    """
    if shape not in ("sphere", "cylinder"):
        raise ValueError(f"shape must be 'sphere' or 'cylinder', got {shape!r}")
    if points.shape[-1] != 3 or centres.shape[-1] != 3:
        raise ValueError(f"points (*B, P, 3) and centres (*B, O, 3) must be 3-D, got "
                         f"{tuple(points.shape)} and {tuple(centres.shape)}")
    if radii.shape[-1:] != centres.shape[-2:-1]:
        raise ValueError(f"radii must have shape (*B, O) = (*B, {centres.shape[-2]}), got "
                         f"{tuple(radii.shape)}")
    diff = points.unsqueeze(-2) - centres.unsqueeze(-3)  # (*B, P, O, 3)
    r = radii.unsqueeze(-2)
    if shape == "sphere":
        return diff.norm(dim=-1) - r
    if not bottom < top:
        raise ValueError(f"a cylinder needs bottom < top, got {bottom} and {top}")
    dh = diff[..., :2].norm(dim=-1) - r  # > 0 outside the mantle
    dz = torch.maximum(bottom - diff[..., 2], diff[..., 2] - top)  # > 0 outside the band
    outside = torch.hypot(dh.clamp_min(0), dz.clamp_min(0))
    return torch.where((dh > 0) | (dz > 0), outside, torch.maximum(dh, dz))

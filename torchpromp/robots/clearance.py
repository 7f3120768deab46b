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

__all__ = ["obstacle_distance", "obstacle_distance_grad"]


def obstacle_distance(points: Tensor, centres: Tensor, radii: Tensor, shape: str = "sphere",
                      bottom: float = 0.0, top: float = 0.0) -> Tensor:
    """Signed distance of points to every obstacle's surface.

    points ``(*B, P, 3)``, centres ``(*B, O, 3)``, radii ``(*B, O)`` -> ``(*B, P, O)``
    (batch dimensions broadcast). ``shape``: ``"sphere"`` or ``"cylinder"`` (vertical,
    ``z`` from ``centre_z + bottom`` to ``centre_z + top``).
    """
    return _distance(points, centres, radii, shape, bottom, top, grad=False)[0]


def obstacle_distance_grad(points: Tensor, centres: Tensor, radii: Tensor,
                           shape: str = "sphere", bottom: float = 0.0, top: float = 0.0
                           ) -> tuple[Tensor, Tensor]:
    """:func:`obstacle_distance` ``(*B, P, O)`` and its gradient in the points,
    ``(*B, P, O, 3)``, in closed form (a unit vector: the distance is 1-Lipschitz).
    Where the distance has a kink (on a cylinder's rim, or inside where two faces are
    equally near) the gradient is that of one of the faces."""
    return _distance(points, centres, radii, shape, bottom, top, grad=True)


def _distance(points: Tensor, centres: Tensor, radii: Tensor, shape: str, bottom: float,
              top: float, grad: bool) -> tuple[Tensor, Tensor | None]:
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
        norm = diff.norm(dim=-1)
        return norm - r, (diff / norm.clamp_min(1e-300).unsqueeze(-1) if grad else None)
    if not bottom < top:
        raise ValueError(f"a cylinder needs bottom < top, got {bottom} and {top}")
    h = diff[..., :2].norm(dim=-1)
    dh = h - r  # > 0 outside the mantle
    below, above = bottom - diff[..., 2], diff[..., 2] - top
    dz = torch.maximum(below, above)  # > 0 outside the band
    out_h, out_z = dh.clamp_min(0), dz.clamp_min(0)
    outside = torch.hypot(out_h, out_z)
    is_out = (dh > 0) | (dz > 0)
    dist = torch.where(is_out, outside, torch.maximum(dh, dz))
    if not grad:
        return dist, None
    u_h = torch.cat([diff[..., :2] / h.clamp_min(1e-300).unsqueeze(-1),
                     torch.zeros_like(h).unsqueeze(-1)], -1)  # the mantle's normal
    u_z = torch.zeros_like(diff)
    u_z[..., 2] = torch.where(below > above, -1.0, 1.0)  # the nearer end's normal
    g_out = (out_h.unsqueeze(-1) * u_h + out_z.unsqueeze(-1) * u_z) \
        / outside.clamp_min(1e-300).unsqueeze(-1)
    g_in = torch.where((dh >= dz).unsqueeze(-1), u_h, u_z)
    return dist, torch.where(is_out.unsqueeze(-1), g_out, g_in)

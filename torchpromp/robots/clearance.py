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

__all__ = ["nearest_obstacle_distance_xyz", "obstacle_distance", "obstacle_distance_grad",
           "obstacle_distance_xyz"]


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
    if points.shape[-1] != 3 or centres.shape[-1] != 3:
        raise ValueError(f"points (*B, P, 3) and centres (*B, O, 3) must be 3-D, got "
                         f"{tuple(points.shape)} and {tuple(centres.shape)}")
    if radii.shape[-1:] != centres.shape[-2:-1]:
        raise ValueError(f"radii must have shape (*B, O) = (*B, {centres.shape[-2]}), got "
                         f"{tuple(radii.shape)}")
    dist = obstacle_distance_xyz(*points.unbind(-1), centres, radii, shape, bottom, top)
    if not grad:
        return dist, None
    # the gradient from the (*B, P, O, 3) differences; the distance is the one above
    diff = points.unsqueeze(-2) - centres.unsqueeze(-3)  # (*B, P, O, 3)
    if shape == "sphere":
        return dist, diff / diff.norm(dim=-1).clamp_min(1e-300).unsqueeze(-1)
    h = diff[..., :2].norm(dim=-1)
    dh = h - radii.unsqueeze(-2)  # > 0 outside the mantle
    below, above = bottom - diff[..., 2], diff[..., 2] - top
    dz = torch.maximum(below, above)  # > 0 outside the band
    out_h, out_z = dh.clamp_min(0), dz.clamp_min(0)
    outside = torch.hypot(out_h, out_z)
    is_out = (dh > 0) | (dz > 0)
    u_h = torch.cat([diff[..., :2] / h.clamp_min(1e-300).unsqueeze(-1),
                     torch.zeros_like(h).unsqueeze(-1)], -1)  # the mantle's normal
    u_z = torch.zeros_like(diff)
    u_z[..., 2] = torch.where(below > above, -1.0, 1.0)  # the nearer end's normal
    g_out = (out_h.unsqueeze(-1) * u_h + out_z.unsqueeze(-1) * u_z) \
        / outside.clamp_min(1e-300).unsqueeze(-1)
    g_in = torch.where((dh >= dz).unsqueeze(-1), u_h, u_z)
    return dist, torch.where(is_out.unsqueeze(-1), g_out, g_in)


def obstacle_distance_xyz(px: Tensor, py: Tensor, pz: Tensor, centres: Tensor, radii: Tensor,
                          shape: str = "sphere", bottom: float = 0.0, top: float = 0.0
                          ) -> Tensor:
    """:func:`obstacle_distance` of points given one coordinate at a time, ``px, py, pz
    (*B, P)`` -> ``(*B, P, O)``: each coordinate's difference is a ``(*B, P, O)`` tensor
    instead of one ``(*B, P, O, 3)`` (a broadcast over an inner dimension of 3 is several
    times slower), and the vertical part is computed once per point where all obstacles
    stand at one height (as a scene on a table does)."""
    if shape not in ("sphere", "cylinder"):
        raise ValueError(f"shape must be 'sphere' or 'cylinder', got {shape!r}")
    cx, cy, cz = centres.unbind(-1)  # (*B, O) each
    dx = px.unsqueeze(-1) - cx.unsqueeze(-2)  # (*B, P, O)
    dy = py.unsqueeze(-1) - cy.unsqueeze(-2)
    r = radii.unsqueeze(-2)
    if shape == "sphere":
        dz = pz.unsqueeze(-1) - cz.unsqueeze(-2)
        return torch.sqrt(dx * dx + dy * dy + dz * dz) - r
    if not bottom < top:
        raise ValueError(f"a cylinder needs bottom < top, got {bottom} and {top}")
    # sqrt, not hypot: hypot is several times slower on CPU, and no distance here is
    # anywhere near overflow
    dh = torch.sqrt(dx * dx + dy * dy) - r  # > 0 outside the mantle
    level = cz.unsqueeze(-2)  # (*B, 1, O)
    if _one_level(cz):
        level = cz.flatten()[:1]  # one height: the band's distance is the point's alone
    return _cylinder(dh, _band(pz.unsqueeze(-1) - level, bottom, top))


def nearest_obstacle_distance_xyz(px: Tensor, py: Tensor, pz: Tensor, centres: Tensor,
                                  radii: Tensor, shape: str = "sphere", bottom: float = 0.0,
                                  top: float = 0.0) -> Tensor:
    """The distance of each point to its nearest obstacle, ``(*B, P)``: the minimum over
    obstacles of :func:`obstacle_distance_xyz`. For cylinders standing at one height the
    minimum is taken over the horizontal distances first (the vertical part is the
    point's alone and the distance grows with each), so that only the horizontal part
    is computed per obstacle."""
    if shape != "cylinder" or not _one_level(centres[..., 2]) or not bottom < top:
        return obstacle_distance_xyz(px, py, pz, centres, radii, shape, bottom, top).amin(-1)
    cx, cy = centres[..., 0].unsqueeze(-2), centres[..., 1].unsqueeze(-2)  # (*B, 1, O)
    dx, dy = px.unsqueeze(-1) - cx, py.unsqueeze(-1) - cy  # (*B, P, O)
    dh = (torch.sqrt(dx * dx + dy * dy) - radii.unsqueeze(-2)).amin(-1)  # (*B, P)
    return _cylinder(dh, _band(pz - centres[..., 2].flatten()[:1], bottom, top))


def _one_level(cz: Tensor) -> bool:
    """All obstacles' centres at one height (and at least one obstacle)."""
    return bool(cz.numel()) and bool((cz == cz.flatten()[0]).all())


def _band(rel: Tensor, bottom: float, top: float) -> Tensor:
    """The signed distance outside the band ``[bottom, top]`` of heights ``rel``."""
    return torch.maximum(bottom - rel, rel - top)  # > 0 outside the band


def _cylinder(dh: Tensor, dz: Tensor) -> Tensor:
    """A cylinder's signed distance from the mantle's ``dh`` and the band's ``dz``
    (each > 0 outside; broadcast): the corner's Euclidean distance outside, minus the
    nearest face's depth inside."""
    inside = torch.maximum(dh, dz)
    out_h, out_z = dh.clamp_min(0), dz.clamp_min(0)
    outside = torch.sqrt(out_h * out_h + out_z * out_z)
    return torch.where(inside > 0, outside, inside)

"""Obstacle distances against brute force, and the arm's covering spheres."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from torchpromp.robots.clearance import (
    nearest_obstacle_distance_xyz,
    obstacle_distance,
    obstacle_distance_grad,
    obstacle_distance_xyz,
)
from torchpromp.robots.wam import WAM7_LINK_RADII, wam7_arm_points

F64 = torch.float64


def _cylinder_surface(r: float, bottom: float, top: float, n: int = 200) -> torch.Tensor:
    """Dense samples of a solid cylinder's surface (mantle and both discs)."""
    a = torch.linspace(0, 2 * math.pi, n, dtype=F64)
    z = torch.linspace(bottom, top, n, dtype=F64)
    rr = torch.linspace(0, r, n // 2, dtype=F64)
    mantle = torch.stack([r * a.cos()[:, None].expand(n, n), r * a.sin()[:, None].expand(n, n),
                          z[None].expand(n, n)], -1).reshape(-1, 3)
    discs = [torch.stack([(rr[:, None] * a.cos()), (rr[:, None] * a.sin()),
                          torch.full((n // 2, n), h, dtype=F64)], -1).reshape(-1, 3)
             for h in (bottom, top)]
    return torch.cat([mantle, *discs])


@given(x=st.floats(-0.3, 0.3), y=st.floats(-0.3, 0.3), z=st.floats(-0.3, 0.4))
def test_cylinder_distance_outside_is_the_distance_to_the_solid(x, y, z):
    r, bottom, top = 0.05, -0.05, 0.2
    p = torch.tensor([[x, y, z]], dtype=F64)
    d = obstacle_distance(p, torch.zeros(1, 3, dtype=F64), torch.tensor([r], dtype=F64),
                          "cylinder", bottom, top)[0, 0]
    inside = math.hypot(x, y) < r and bottom < z < top
    if inside:  # minus the depth: the nearest face
        assert float(d) == pytest.approx(-min(r - math.hypot(x, y), z - bottom, top - z))
    else:
        brute = (_cylinder_surface(r, bottom, top) - p).norm(dim=-1).min()
        assert float(d) == pytest.approx(float(brute), abs=2e-3)  # the sampling's spacing


def test_sphere_distance_and_shapes_broadcast():
    pts = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], dtype=F64)  # (1, 2, 3)
    c = torch.zeros(1, 1, 3, dtype=F64)
    d = obstacle_distance(pts, c, torch.tensor([[0.25]], dtype=F64))
    assert d.shape == (1, 2, 1)
    torch.testing.assert_close(d[0, :, 0], torch.tensor([0.75, -0.25], dtype=F64))
    with pytest.raises(ValueError, match="shape must be"):
        obstacle_distance(pts, c, torch.tensor([[0.25]], dtype=F64), "cube")
    with pytest.raises(ValueError, match="bottom < top"):
        obstacle_distance(pts, c, torch.tensor([[0.25]], dtype=F64), "cylinder", 0.1, 0.0)


def test_arm_points_spheres_cover_each_links_cylinder():
    pts, radii = wam7_arm_points(tool_length=0.1)
    assert radii.shape == (len(pts),)
    # every link keeps at least its own radius, and each point's sphere covers the
    # cylinder between it and its neighbour on the same link
    r_of = {"wam_link3": WAM7_LINK_RADII[0], "wam_link4": WAM7_LINK_RADII[1],
            "wam_link7": WAM7_LINK_RADII[2]}
    for i, (link, off) in enumerate(zip(pts.links, pts.offsets, strict=True)):
        r = r_of[link]
        assert float(radii[i]) >= r
        if i + 1 < len(pts) and pts.links[i + 1] == link:
            half = float((pts.offsets[i + 1] - off).norm()) / 2
            assert float(radii[i]) ** 2 >= r**2 + half**2 - 1e-12
    assert float(pts.offsets[-1, 2]) == pytest.approx(0.06 + 0.1)  # flange + tool
    with pytest.raises(ValueError, match="link_radii"):
        wam7_arm_points((0.1, 0.1))


@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_distance_gradient_matches_autograd_away_from_the_kinks(shape):
    gen = torch.Generator().manual_seed(3)
    pts = (torch.rand(4, 300, 3, dtype=F64, generator=gen) - 0.5) * torch.tensor(
        [0.4, 0.4, 0.6], dtype=F64)  # inside, beside, above and below the solids
    centres = (torch.rand(4, 2, 3, dtype=F64, generator=gen) - 0.5) * 0.1
    radii = torch.tensor([0.05, 0.08], dtype=F64).expand(4, 2)
    d, g = obstacle_distance_grad(pts, centres, radii, shape, -0.1, 0.15)
    x = pts.clone().requires_grad_(True)
    ref = obstacle_distance(x, centres, radii, shape, -0.1, 0.15)
    torch.testing.assert_close(d, ref.detach(), atol=0, rtol=0)
    auto = torch.stack([torch.autograd.grad(ref[..., o].sum(), x, retain_graph=True)[0]
                        for o in range(2)], -2)  # (4, 300, 2, 3)
    if shape == "cylinder":  # the rim and the inside's medial surfaces are kinks
        diff = pts[:, :, None] - centres[:, None]
        dh = diff[..., :2].norm(dim=-1) - radii[:, None]
        dz = torch.maximum(-0.1 - diff[..., 2], diff[..., 2] - 0.15)
        below = -0.1 - diff[..., 2]
        smooth = ((dh - dz).abs() > 1e-9) & ((below - (diff[..., 2] - 0.15)).abs() > 1e-9)
        assert smooth.float().mean() > 0.99
        g, auto = g[smooth], auto[smooth]
    torch.testing.assert_close(g, auto, atol=1e-12, rtol=0)
    torch.testing.assert_close(g.norm(dim=-1), torch.ones_like(g[..., 0]), atol=1e-12, rtol=0)


@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
@pytest.mark.parametrize("one_level", [True, False])
def test_many_obstacles_equal_each_obstacle_alone(shape, one_level):
    """A batch of obstacles at one height (the per-point vertical shortcut) or at
    several: each column equals that obstacle's distance computed alone; the
    coordinate form (obstacle_distance_xyz) is the same numbers."""
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(4, 30, 3, dtype=F64, generator=g) - 0.5  # (B, P, 3)
    centres = torch.rand(4, 3, 3, dtype=F64, generator=g) - 0.5  # (B, O, 3)
    if one_level:
        centres[..., 2] = -0.1
    radii = 0.05 + 0.1 * torch.rand(4, 3, dtype=F64, generator=g)
    d = obstacle_distance(pts, centres, radii, shape, -0.05, 0.1)
    for o in range(3):
        alone = obstacle_distance(pts, centres[:, o:o + 1], radii[:, o:o + 1], shape, -0.05, 0.1)
        torch.testing.assert_close(d[..., o:o + 1], alone, rtol=0, atol=1e-15)
    xyz = obstacle_distance_xyz(*pts.unbind(-1), centres, radii, shape, -0.05, 0.1)
    torch.testing.assert_close(xyz, d, rtol=0, atol=0)
    # the nearest obstacle's distance (reduced over the horizontal part first where the
    # cylinders stand at one height): the minimum over the columns, to the bit
    nearest = nearest_obstacle_distance_xyz(*pts.unbind(-1), centres, radii, shape, -0.05, 0.1)
    torch.testing.assert_close(nearest, d.amin(-1), rtol=0, atol=0)
    # and the gradient path's distance is the same numbers
    torch.testing.assert_close(obstacle_distance_grad(pts, centres, radii, shape, -0.05, 0.1)[0],
                               d, rtol=0, atol=0)

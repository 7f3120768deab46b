"""Lifting plane paths to the WAM's joints by the elbow's swivel (:func:`lift_swivel`).

The flange follows a path in a horizontal plane with the tool pointing down; the 7
joints are then a closed-form function of the elbow's swivel angle
(:func:`~torchpromp.robots.wam_ik.wam7_ik_down`, the tool's roll held at a fixed world
heading). Lifting a path is choosing the swivel along it:

1. **search**: on every ``stride``-th frame a grid of ``grid`` swivel angles round the
   whole circle, each checked for reach, joint limits and the whole-arm clearance
   (the arm's skeleton points from the closed form: shoulder, elbow, wrist, flange),
   and a shortest path through the grid by dynamic programming over frames: each
   step moves the swivel by at most ``max_rate`` (rad/s), the cost is the swivel's
   squared rate, its distance from the start's swivel and a penalty for passing
   within ``buffer`` of a clearance; the path starts at the start posture's swivel
   and holds still on its first and last step;
2. **smoothing**: the grid path, interpolated to every frame, is fitted by a
   ``swivel_basis``-function Gaussian basis with the swivel at ``t = 0`` and its rate
   at both ends fixed (start posture; rest at both ends);
3. **evaluation** on every frame: joints in closed form, joint velocities as the closed
   form's derivative along the flange velocity and the swivel rate,
   and the whole-arm margin with the obstacles' true shape.

Everything is batched over paths and frames; the only sequential loop is the dynamic
programme's over the coarse frames, on ``(paths, grid)`` tensors.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from ..basis import GaussianBasis
from .clearance import nearest_obstacle_distance_xyz
from .kinematics import LinkPoints
from .wam import WAM7_D7_MANUAL, WAM7_DH
from .wam_ik import (
    WamBranch,
    flange_heading,
    ik_down_with_elbow,
    wam7_ik_down,
    wam7_swivel,
    within_limits,
)

__all__ = ["SwivelLift", "WamStart", "arm_skeleton", "lift_swivel", "skeleton_coordinates",
           "skeleton_points", "wam7_start"]


class WamStart(NamedTuple):
    """A branch's start: the tool-down posture ``(7,)`` at the start's flange position,
    its swivel and flange heading (rad) and IK branch."""

    posture: Tensor
    swivel: float
    heading: float
    branch: WamBranch


def wam7_start(flange: Tensor, reference: Tensor, d7: float = WAM7_D7_MANUAL) -> WamStart:
    """The tool-down posture at ``flange (3,)`` (shoulder frame) with the swivel, flange
    heading and branch of the posture ``reference (7,)`` (e.g. a recipe's ``q_home``)."""
    psi, branch = wam7_swivel(reference)
    heading = flange_heading(reference)
    q, ok = wam7_ik_down(flange, psi, heading, branch, d7)
    if not bool(ok):
        raise ValueError(f"the start {flange.tolist()} is out of the arm's reach")
    return WamStart(q, float(psi), float(heading), branch)


@dataclass
class SwivelLift:
    """Result of :func:`lift_swivel`.

    q, qd: joints and their velocities ``(*B, T, 7)`` (NaN where out of reach).
    swivel, swivel_rate: the elbow's swivel angle (rad) and its rate ``(*B, T)``.
    margin: ``(*B, T)`` whole-arm margin per frame: the smallest ``distance -
        point radius - clearance`` over the skeleton points and obstacles (``inf``
        without obstacles).
    in_limits: ``(*B, T)`` every joint within Barrett's limits.
    found: ``(*B,)`` the search found a path within the limits on its grid that keeps
        the buffer (else it returned the one that cuts into it least).
    """

    q: Tensor
    qd: Tensor
    swivel: Tensor
    swivel_rate: Tensor
    margin: Tensor
    in_limits: Tensor
    found: Tensor


_SEGMENTS = {"wam_link3": 0, "wam_link4": 1, "wam_link7": 2}


def arm_skeleton(points: LinkPoints, d7: float = WAM7_D7_MANUAL) -> tuple[Tensor, Tensor]:
    """Where the WAM's skeleton points lie: segment ``(P,)`` (0 shoulder -> elbow,
    1 elbow -> wrist centre, 2 wrist centre -> along the tool) and the distance along
    it as a fraction of the segment's length (segment 2: metres along the tool).

    Only points on the skeleton (e.g. :func:`~torchpromp.robots.wam7_arm_points`) are
    accepted: the closed form knows the shoulder, elbow, wrist and tool axis, not the
    links' frames."""
    axes = _segment_axes()
    seg, frac = [], []
    for link, off in zip(points.links, points.offsets.to(torch.float64), strict=True):
        if link not in _SEGMENTS:
            raise ValueError(f"points: {link!r} is not on the WAM's skeleton (links "
                             f"{sorted(_SEGMENTS)})")
        k = _SEGMENTS[link]
        s = float(off @ axes[k] / axes[k].square().sum())
        if float((off - s * axes[k]).norm()) > 1e-9:
            raise ValueError(f"points: the point {off.tolist()} on {link} is off the "
                             "skeleton segment")
        seg.append(k)
        frac.append(s)
    return torch.tensor(seg), torch.tensor(frac, dtype=torch.float64)


def _segment_axes() -> Tensor:
    """Each skeleton segment's vector in its link's frame ``(3, 3)`` (the tool: unit)."""
    a3, d3 = WAM7_DH[2][0], WAM7_DH[2][2]
    a4, d5 = WAM7_DH[3][0], WAM7_DH[4][2]
    return torch.tensor([[a3, 0.0, d3], [a4, -d5, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def skeleton_points(elbow: Tensor, wrist: Tensor, seg: Tensor, frac: Tensor) -> Tensor:
    """Skeleton points ``(..., P, 3)`` of tool-down postures from their elbow point and
    wrist centre ``(..., 3)`` (shoulder frame, the shoulder at the origin), in the
    order of ``seg``, ``frac`` (:func:`arm_skeleton`): each point is ``a E + b W + c
    (-e_z)`` (:func:`skeleton_coordinates`, stacked)."""
    return torch.stack(skeleton_coordinates(elbow, wrist, seg, frac), -1)


def skeleton_coordinates(elbow: Tensor, wrist: Tensor, seg: Tensor, frac: Tensor
                         ) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`skeleton_points` one coordinate at a time: ``x, y, z (..., P)``, each a
    broadcast of the elbow's and the wrist's coordinate (the form that
    :func:`~torchpromp.robots.clearance.nearest_obstacle_distance_xyz` takes)."""
    frac = frac.to(elbow)
    seg = seg.to(elbow.device)
    a = torch.where(seg == 0, frac, torch.where(seg == 1, 1 - frac, 0.0))  # (P,)
    b = torch.where(seg == 1, frac, torch.where(seg == 2, 1.0, 0.0))
    c = torch.where(seg == 2, frac, 0.0)
    x, y, z = (elbow[..., k, None] * a + wrist[..., k, None] * b for k in range(3))
    return x, y, (z - c if bool((c != 0).any()) else z)


_SKELETONS: dict = {}


def _skeletons(points: LinkPoints, radii: Tensor, d7: float, spacing: float
               ) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor, Tensor]]:
    """:func:`arm_skeleton` of the points and their :func:`_search_skeleton`, kept per
    set of points (a shard's lift and its retries ask for the same ones)."""
    key = (tuple(points.links), tuple(map(tuple, points.offsets.tolist())),
           tuple(radii.tolist()), d7, spacing)
    if key not in _SKELETONS:
        if len(_SKELETONS) > 16:
            _SKELETONS.clear()
        seg, frac = arm_skeleton(points, d7)
        _SKELETONS[key] = seg, frac, _search_skeleton(seg, frac, radii.to(torch.float64).cpu()
                                                      .float(), spacing)
    return _SKELETONS[key]


def _search_skeleton(seg: Tensor, frac: Tensor, radii: Tensor, spacing: float
                     ) -> tuple[Tensor, Tensor, Tensor]:
    """Fewer points for the search: each segment covered by points ``spacing`` apart,
    each with the segment's largest radius grown to cover the cylinder between them
    (``sqrt(r^2 + (s/2)^2)``, as :func:`~torchpromp.robots.wam7_arm_points`)."""
    lengths = _segment_axes().norm(dim=-1)
    out_seg, out_frac, out_r = [], [], []
    for k in range(3):
        on = seg == k
        if not bool(on.any()):
            continue
        lo, hi = float(frac[on].min()), float(frac[on].max())
        span = (hi - lo) * float(lengths[k])
        m = max(1, math.ceil(span / spacing))
        out_frac.append(torch.linspace(lo, hi, m + 1, dtype=torch.float64))
        out_seg.append(torch.full((m + 1,), k))
        out_r.append(torch.full((m + 1,), math.hypot(float(radii[on].max()), span / m / 2),
                                dtype=radii.dtype))
    return torch.cat(out_seg), torch.cat(out_frac), torch.cat(out_r)


def lift_swivel(xy: Tensor, xy_dot: Tensor, height: float, duration: float,
                starts: list[WamStart], branch: Tensor, *, points: LinkPoints | None = None,
                point_radii: Tensor | None = None, obstacles: Tensor | None = None,
                obstacle_radii: Tensor | None = None, shape: str = "sphere",
                bottom: float = 0.0, top: float = 0.0, clearance: float = 0.0,
                base_offset: Tensor | None = None, grid: int = 36, stride: int = 8,
                max_rate: float | Tensor = 1.0, buffer: float | Tensor = 0.01,
                raise_elbow: float | Tensor = 0.0,
                search_spacing: float = 0.1, limit_margin: float = 0.02,
                swivel_basis: int = 20, d7: float = WAM7_D7_MANUAL) -> SwivelLift:
    """Lift plane paths to the WAM's joints, the tool pointing down (module docstring).

    xy, xy_dot: flange positions and velocities in the plane ``(*B, T, 2)`` at ``T``
        equally spaced times over ``[0, duration]`` (base frame; ``z = height``).
    starts: one :class:`WamStart` per branch (e.g. the recipe's elbow side and its
        mirror image); ``branch (*B,)`` picks one per path. Its swivel is the path's at
        ``t = 0`` and its heading the flange's all along.
    points, point_radii: the arm's skeleton points (:func:`arm_skeleton`) and the radius
        each must keep; obstacles ``(*B, O, 3)``, obstacle_radii ``(*B, O)``, shape,
        bottom, top as :func:`~torchpromp.robots.clearance.obstacle_distance`;
        clearance (m) on top of the radii.
    base_offset: the shoulder's position in the base frame ``(3,)`` (None: at the base).
    grid, stride, max_rate, buffer: the search's swivel grid, frames between its
        steps, largest swivel rate (rad/s) and clearance buffer (m); the last two a
        float or one per path ``(*B,)``; the search runs in float32 on points
        ``search_spacing`` apart (radii grown to cover the links between them);
        limit_margin: how far inside the joint limits the search keeps.
    raise_elbow: the swivel (rad) the search prefers after the start, this much nearer
        the elbow-up swivel 0 than the start's (0: the start's own), weighed against
        the swivel's rate; a float or one per path ``(*B,)``. A raised elbow turns
        joint 1 less where the path swings round the shoulder.
    swivel_basis: Gaussian basis functions of the smooth swivel.
    """
    if xy.ndim < 2 or xy.shape[-1] != 2 or xy_dot.shape != xy.shape:
        raise ValueError(f"xy and xy_dot must have one shape (*B, T, 2), got "
                         f"{tuple(xy.shape)} and {tuple(xy_dot.shape)}")
    if not (isinstance(grid, int) and grid >= 8 and isinstance(stride, int) and stride >= 1):
        raise ValueError(f"grid must be an int >= 8 and stride an int >= 1, got {grid!r}, "
                         f"{stride!r}")
    rate_cap = torch.as_tensor(max_rate, dtype=torch.float64)
    if not (bool((rate_cap > 0).all()) and bool(torch.isfinite(rate_cap).all())
            and duration > 0):
        raise ValueError(f"max_rate and duration must be positive, got {max_rate}, {duration}")
    if not starts:
        raise ValueError("starts must hold at least one WamStart")
    batch, n_t = xy.shape[:-2], xy.shape[-2]
    dev, dt = xy.device, xy.dtype
    n = math.prod(batch)
    flat = xy.reshape(n, n_t, 2)
    flange = torch.cat([flat, torch.full_like(flat[..., :1], float(height))], -1)
    flange_dot = torch.cat([xy_dot.reshape(n, n_t, 2), torch.zeros_like(flat[..., :1])], -1)
    if base_offset is not None:  # the closed form works in the shoulder frame
        flange = flange - torch.as_tensor(base_offset, dtype=dt, device=dev)
    branch = torch.as_tensor(branch, device=dev).reshape(-1).expand(n)
    if not bool(((branch >= 0) & (branch < len(starts))).all()):
        raise ValueError(f"branch must index starts (0..{len(starts) - 1})")
    psi0 = torch.tensor([s.swivel for s in starts], dtype=dt, device=dev)[branch]  # (N,)
    heading = torch.tensor([s.heading for s in starts], dtype=dt, device=dev)[branch]
    buffer = torch.as_tensor(buffer, dtype=dt, device=dev).reshape(-1).expand(n)
    groups = [(b, s, (branch == b).nonzero().squeeze(-1)) for b, s in enumerate(starts)]

    use_obs = points is not None and obstacles is not None and obstacles.shape[-2] > 0
    if use_obs:
        seg, frac, search_sk = _skeletons(points, point_radii, d7, search_spacing)
        radii = point_radii.to(torch.float64).cpu()
        obs = obstacles.reshape(n, -1, 3).to(dt)
        if base_offset is not None:
            obs = obs - torch.as_tensor(base_offset, dtype=dt, device=dev)
        o_rad = obstacle_radii.reshape(n, -1).to(dt)

        fine_need = radii.to(dev) + clearance  # (P,) of the given points
        search_sk = tuple(x.to(dev) for x in search_sk)
        arm = search_sk[0] < 2  # upper arm and forearm move with the swivel; the hand not
        swing_sk = tuple(x[arm] for x in search_sk)
        hand_sk = tuple(x[~arm] for x in search_sk)

    # 1. the search on the coarse frames, in float32 (the final check is in dt)
    knots = torch.arange(0, n_t, stride, device=dev)
    if int(knots[-1]) != n_t - 1:
        knots = torch.cat([knots, torch.tensor([n_t - 1], device=dev)])
    n_k, f32 = knots.numel(), torch.float32
    steps = torch.arange(-(grid // 2), grid - grid // 2, device=dev)  # the start at grid // 2
    cell = 2 * math.pi / grid
    gaps = knots.diff().to(dt) * (duration / (n_t - 1))  # (K-1,) seconds
    # the cells a step may move: one band per path
    rate_cap = rate_cap.to(dev).reshape(-1).expand(n)
    band = (rate_cap * float(gaps.min()) / cell).floor().long().clamp_min(1)
    cand = (psi0[:, None] + cell * steps.to(dt)).to(f32)  # (N, G)
    cost = torch.full((n, n_k, grid), math.inf, dtype=f32, device=dev)
    short = torch.zeros(n, n_k, grid, dtype=torch.bool, device=dev)  # cuts into the buffer
    # (N, G) rad^2 from the preferred swivel: the start's, or raise_elbow nearer 0
    raise_elbow = torch.as_tensor(raise_elbow, dtype=f32, device=dev).reshape(-1).expand(n)
    prefer = -psi0.sign().to(f32)[:, None] * raise_elbow[:, None]
    dist_home = 0.1 * (cell * steps.to(f32) - prefer).square()
    per_path = n_k * grid * (len(swing_sk[0]) if use_obs else 1)
    chunk = max(1, 4_000_000 // per_path)
    flange32 = flange[:, knots].to(f32)
    for _, start, rows_b in groups:  # a handful of branches, each batched
        for lo in range(0, rows_b.numel(), chunk):
            rows = rows_b[lo:lo + chunk]
            f = flange32[rows].unsqueeze(-2)  # (m, K, 1, 3)
            q, ok, elbow = ik_down_with_elbow(f, cand[rows].unsqueeze(-2),
                                              heading[rows].to(f32)[:, None, None],
                                              start.branch, d7)  # (m, K, G, ...)
            ok = ok & within_limits(q, limit_margin)
            # a cost for the wrist near its singularity (q6 = 0: joints 5 and 7 aligned,
            # where following the tool axis spins them)
            c = dist_home[rows, None] \
                + WRIST_COST * (WRIST_BAND - q[..., 5].abs()).clamp_min(0).square()
            if use_obs:
                wrist = f + d7 * _UP.to(f)  # (m, K, 1, 3)
                o = obs[rows].to(f32)[:, None, None]  # (m, 1, 1, O, 3)
                r = o_rad[rows].to(f32)[:, None, None]
                m = torch.minimum(
                    _margin(skeleton_coordinates(elbow, wrist, *swing_sk[:2]), o, r,
                            swing_sk[2] + clearance, shape, bottom, top),
                    _margin(skeleton_coordinates(wrist, wrist, *hand_sk[:2]), o, r,
                            hand_sk[2] + clearance, shape, bottom, top))
                need = buffer[rows].to(f32)[:, None, None]
                # a penalty for passing within twice the buffer (room for the smoothing)
                # and a steep one below the buffer: where no grid path keeps the buffer,
                # the search returns the one that cuts into it least (and the final check
                # on every frame says whether that is clear)
                c = c + 10.0 * ((2 * need - m).clamp_min(0) / (2 * need)).square() \
                    + VIOLATION_COST * (need - m).clamp_min(0)
                short[rows] = m < need
            cost[rows] = torch.where(ok, c, math.inf)
    offset, path, found = _shortest_swivel_path(cost, band, cell, gaps.to(f32))
    found = found & ~short.gather(2, path.unsqueeze(-1)).squeeze(-1).any(-1)
    # 2. smoothing: values at every frame, then the constrained basis fit
    tt = torch.linspace(0.0, 1.0, n_t, dtype=dt, device=dev)
    target = _interp(knots.to(dt) / (n_t - 1), offset.to(dt), tt)  # (N, T)
    fit, rows0, rows1 = _smoother(swivel_basis, n_t, dt, torch.device(dev))
    w = target @ fit.mT  # (N, nb); the value at t = 0 and both end rates are 0
    swivel = psi0[:, None] + w @ rows0.mT  # (N, T)
    rate = (w @ rows1.mT) / duration
    # 3. every frame in closed form; velocities as the closed form's derivative along
    # (flange velocity, swivel rate), by a difference of step EPS seconds (the closed
    # form is smooth: error ~EPS |qdd| + 1e-9 rad/s; exactly 0 where both rates are 0)
    q = torch.empty(n, n_t, 7, dtype=dt, device=dev)
    qd = torch.empty_like(q)
    margin = torch.full((n, n_t), math.inf, dtype=dt, device=dev)
    for _, start, rows in groups:
        if rows.numel() == 0:
            continue
        f, fd, s, sd = flange[rows], flange_dot[rows], swivel[rows], rate[rows]
        h = heading[rows][:, None]
        qb, _, elbow = ik_down_with_elbow(f, s, h, start.branch, d7)
        ahead = wam7_ik_down(f + EPS * fd, s + EPS * sd, h, start.branch, d7)[0]
        q[rows], qd[rows] = qb, (ahead - qb) / EPS
        if use_obs:
            pts = skeleton_coordinates(elbow, f + d7 * _UP.to(f), seg, frac)  # (m, T, P) x 3
            margin[rows] = _margin(pts, obs[rows][:, None], o_rad[rows][:, None], fine_need,
                                   shape, bottom, top)
    in_limits = within_limits(q)
    shape_bt = (*batch, n_t)
    return SwivelLift(q.reshape(*shape_bt, 7), qd.reshape(*shape_bt, 7),
                      swivel.reshape(shape_bt), rate.reshape(shape_bt),
                      margin.reshape(shape_bt), in_limits.reshape(shape_bt),
                      found.reshape(batch))


_UP = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
#: The search's cost per metre that a grid posture cuts into the clearance buffer (the
#: smoothness costs are ~1 per rad^2/s: a centimetre outweighs any swivel motion).
VIOLATION_COST = 1e4
#: The search's cost per rad^2 that the wrist (|q6|) comes within WRIST_BAND of its
#: singularity at q6 = 0, where joints 5 and 7 spin (on the default recipe's 1,000
#: reaches of seeds 21-24, 10 left 4 over the speed limit and 11 over the
#: acceleration limit, 100 left 1 and 9; it outweighs the swivel's motion, not a bottle).
WRIST_COST = 100.0
WRIST_BAND = 0.6
#: Time step (s) of the difference that gives the joint velocities.
EPS = 1e-7


def _margin(points: tuple[Tensor, Tensor, Tensor], centres: Tensor, radii: Tensor,
            need: Tensor, shape: str, bottom: float, top: float) -> Tensor:
    """The smallest ``distance - need`` over points (``x, y, z (..., P)``) and obstacles
    ``centres (..., O, 3)``, ``radii (..., O)`` (broadcast), ``need (P,)``: the arm's
    margin by :func:`~torchpromp.robots.clearance.nearest_obstacle_distance_xyz`."""
    d = nearest_obstacle_distance_xyz(*points, centres, radii, shape, bottom, top)  # (..., P)
    return (d - need).amin(-1)


def _shortest_swivel_path(cost: Tensor, band: int | Tensor, cell: float, gaps: Tensor
                          ) -> tuple[Tensor, Tensor, Tensor]:
    """Dynamic programme over the knots: node costs ``(N, K, G)`` (inf: not allowed) on
    a grid round the circle, the path starting at ``G // 2``, each step moving at most
    ``band`` cells (an int, or one per path ``(N,)``; the first and the last step none:
    rest at both ends) at the cost of the
    squared rate times the step's time ``gaps (K-1,)``. Returns the path as unwrapped
    offsets from its start ``(N, K)`` (radians; zero where no path exists), its grid
    cells ``(N, K)`` and ``found (N,)`` (a path of finite cost exists)."""
    n, n_k, grid = cost.shape
    dev = cost.device
    value = torch.full((n, grid), math.inf, dtype=cost.dtype, device=dev)
    home = grid // 2
    value[:, home] = cost[:, 0, home]
    band = torch.as_tensor(band, device=dev).reshape(-1, 1)  # (N or 1, 1)
    widest = int(band.max())
    moves = torch.arange(-widest, widest + 1, device=dev)
    too_far = moves.abs() > band  # (N or 1, M): beyond a path's own band
    choice = torch.zeros(n, n_k, grid, dtype=torch.long, device=dev)
    for k in range(1, n_k):
        rate = cell * moves.to(cost.dtype) / gaps[k - 1]
        move_cost = torch.where(too_far, math.inf, rate.square() * gaps[k - 1])
        if k in (1, n_k - 1):
            move_cost = torch.where(moves == 0, move_cost, math.inf)
        move_cost = move_cost.unsqueeze(-2)  # (N or 1, 1, M)
        # from g - move to g: the value rolled by move (the grid wraps round the circle)
        prev = torch.stack([value.roll(int(mv), -1) for mv in moves], -1)  # (N, G, M)
        best, arg = (prev + move_cost).min(-1)
        value = best + cost[:, k]
        choice[:, k] = arg
    found = torch.isfinite(value).any(-1)
    g = value.argmin(-1)
    rows = torch.arange(n, device=dev)
    offset = torch.zeros(n, n_k, dtype=cost.dtype, device=dev)
    path = torch.empty(n, n_k, dtype=torch.long, device=dev)
    path[:, -1] = g
    for k in range(n_k - 1, 0, -1):  # backtrack: offset[k] - offset[k-1] = the move
        mv = moves[choice[rows, k, g]]
        offset[:, k] = mv.to(cost.dtype)
        g = (g - mv) % grid
        path[:, k - 1] = g
    offset = cell * offset.cumsum(-1)
    return torch.where(found[:, None], offset, torch.zeros_like(offset)), path, found


def _interp(x: Tensor, y: Tensor, at: Tensor) -> Tensor:
    """Piecewise-linear interpolation of ``y (N, K)`` at knots ``x (K,)`` to ``at (T,)``."""
    i = torch.searchsorted(x, at, right=True).clamp(1, x.numel() - 1)
    x0, x1 = x[i - 1], x[i]
    s = ((at - x0) / (x1 - x0)).clamp(0, 1)
    return y[:, i - 1] * (1 - s) + y[:, i] * s


@functools.lru_cache(maxsize=16)
def _smoother(n_basis: int, n_t: int, dtype: torch.dtype, device: torch.device
              ) -> tuple[Tensor, Tensor, Tensor]:
    """The linear map from swivel offsets on the phase grid ``linspace(0, 1, n_t)`` to
    the weights of their least-squares fit ``(nb, T)`` with the value at ``z = 0`` and
    the slopes at both ends zero (a KKT solve, once per grid: cached, read only), and
    the basis rows ``(T, nb)`` of the values and the phase derivatives."""
    z = torch.linspace(0.0, 1.0, n_t, dtype=dtype, device=device)
    basis = GaussianBasis(n_basis, dtype=dtype, device=device)
    phi, dphi = basis(z), basis.derivative(z)  # (T, nb)
    c = torch.stack([phi[0], dphi[0], dphi[-1]])  # (3, nb) constraints = 0
    kkt = torch.cat([torch.cat([phi.mT @ phi, c.mT], 1),
                     torch.cat([c, torch.zeros(3, 3, dtype=dtype, device=device)], 1)])
    rhs = torch.cat([phi.mT, torch.zeros(3, n_t, dtype=dtype, device=device)])
    return torch.linalg.solve(kkt, rhs)[:n_basis], phi, dphi

"""Rows of the trajectory-mode SCP (:mod:`torchpromp.avoid.scp`) at points inside two
overlapping clearances: one common normal for both obstacles.

At a point ``p`` inside the clearances of obstacles ``a`` and ``b`` whose offsets
``p - c_a`` and ``p - c_b`` make an obtuse angle (``p`` lies between the centres), the
two radial tangent half-spaces face nearly opposite ways. Each is an inner
approximation of its clearance, but their intersection is a thin wedge whose apex lies
``~ D / sin(angle / 2)`` away: the subproblem's answer moves the path there, a far loop
of tens to thousands of standard deviations (on the default recipe's overlapping
obstacle pairs, the first step from the mean ran to ``|u| ~ 2e6``), and the SCP either
walks back for many iterations or stays in a far local optimum. Both rows then take
one normal ``n = M e / ||e||_M``, ``e`` the path's offset from the line of centres
(M-orthogonal to it, summed over the problem's such points, so that the whole stretch
goes round one side); ``||x||_M >= n^T x`` (Cauchy-Schwarz in the metric), so each row
stays an inner half-space of its own clearance, ``n^T (p - c) >= D``, with its exact
offset ``n^T (p_k - c)``. With it (default recipe, seeds 11, 12, 21, 31, 1,000
problems): first steps below ``|u| = 310`` (2e6 before), none MAX_ITER with the batched
solver (103 on seeds 11 and 21), multi-start on 1 problem instead of 44, every status
the same, 37 answers 0.1-18 % shorter and two 0.1-2.4 % longer
(``scripts/bench_first_step.py``).

Measured first on the same problems (default recipe, seeds 11 and 21, 500 first steps,
136 of them above ``|u| = 30``) and not kept: a floor ``D >= eps max D`` on the
subproblem's Hessian (eps 0.1, 0.3, 1: 130, 121, 133 still above 30; the objective is
``||w - mu||^2`` whatever ``L``, so ``D``'s range is only the parametrisation, and the
step is long in ``w`` too); a ball ``||u|| <= 10`` or ``30`` on the first step (the
rows have no point in it for 459 and 183 of the 500); the elastic SCP with a trust
region (no far loop, but 347 of 500 answers more than 1e-3 longer, 30x the time).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["overlap_rows"]


def overlap_rows(pts: Tensor, obs: Tensor, f: Tensor, dd: Tensor, m: Tensor, ri: Tensor,
                 ti: Tensor, pi: Tensor, oi: Tensor, fr: Tensor,
                 nrm: Tensor) -> tuple[Tensor, Tensor]:
    """The rows' normals and offsets with the common normal at points between two
    overlapping clearances (module docstring).

    ``pts (R, Ta, P, k)`` the points, ``obs (R, O, k)`` the centres, ``f (R, Ta, P, O)``
    the metric distances, ``dd (R, P, O)`` the clearances ``D``, ``m (k,)`` the metric's
    diagonal; the rows: problem, time, point and obstacle indexes ``(Q,)``, offsets
    ``fr (Q,)`` (the row is ``nrm^T (p - c) >= D``, ``fr = nrm^T (p_k - c)``) and
    normals ``nrm (Q, k)``. Returns new ``fr``, ``nrm``; the inputs are not changed."""
    n_o, k = obs.shape[1:]
    if n_o < 2 or k < 2 or ri.numel() == 0:
        return fr, nrm
    inside = f < dd[:, None]  # (R, Ta, P, O)
    if not bool((inside.sum(-1) >= 2).any()):  # no point inside two (after the first steps)
        return fr, nrm
    tiny = torch.finfo(pts.dtype).tiny
    fr, nrm = fr.clone(), nrm.clone()
    for a in range(n_o):
        for b in range(a + 1, n_o):
            line = obs[:, b] - obs[:, a]  # (R, k)
            da = pts - obs[:, None, None, a]  # (R, Ta, P, k)
            # obtuse at p in the metric: <p - c_a, p - c_b>_M < 0
            obtuse = ((da * m) * (da - line[:, None, None])).sum(-1) < 0
            pair = inside[..., a] & inside[..., b] & obtuse  # (R, Ta, P)
            hit = pair[ri, ti, pi] & ((oi == a) | (oi == b))  # (Q,)
            if not bool(hit.any()):
                continue
            # the offset from the line of centres, M-orthogonal to it, summed over the
            # problem's points between the two
            ll = (line * m * line).sum(-1)  # (R,)
            along = (da * m * line[:, None, None]).sum(-1) / ll.clamp_min(tiny)[:, None, None]
            off = (da - along[..., None] * line[:, None, None]) * pair[..., None]
            e = off.sum((1, 2))  # (R, k)
            flat = (e * m * e).sum(-1) <= 1e-24 * ll  # the stretch runs along the line
            e = torch.where(flat[:, None], _orthogonal(line, m, tiny), e)
            ee = (e * m * e).sum(-1)
            # no side with a length in the metric (a slab metric's zero weights): radial
            hit &= (ee > 1e-24 * ll)[ri]
            if not bool(hit.any()):
                continue
            n_e = m * e / ee.clamp_min(tiny).sqrt()[:, None]  # (R, k), ||.||_M* = 1
            r = ri[hit]
            nrm[hit] = n_e[r]
            fr[hit] = (n_e[r] * (pts[r, ti[hit], pi[hit]] - obs[r, oi[hit]])).sum(-1)
    return fr, nrm


def _orthogonal(line: Tensor, m: Tensor, tiny: float) -> Tensor:
    """Some direction ``(R, k)`` M-orthogonal to each ``line (R, k)`` (the path runs
    along the line of centres: either side will do): the coordinate axis least aligned
    with it in the metric, its component along the line removed."""
    k = line.shape[-1]
    axis = torch.eye(k, dtype=line.dtype, device=line.device)[
        (line.abs() * m.sqrt()).argmin(-1)]  # (R, k)
    ll = (line * m * line).sum(-1, keepdim=True).clamp_min(tiny)
    return axis - (axis * m * line).sum(-1, keepdim=True) / ll * line

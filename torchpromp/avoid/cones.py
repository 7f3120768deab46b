"""Cones of the SCP subproblems' interior-point method: non-negative rows (shared or
per-problem matrices, masks), elastic rows, second-order cones, and the SOC algebra
(Jordan product, Nesterov-Todd scaling, step to the boundary). Used by
:mod:`torchpromp.avoid.ipm`; batch ``(B,)`` first everywhere."""

from __future__ import annotations

import torch
from torch import Tensor


# =============================================================== cone blocks
class _Lin:
    """Non-negative rows ``s = h - mask * (G x[:nb]) >= 0``; ``G (m, nb)`` shared or
    ``(B, m, nb)``; masked rows read ``s = 1``."""

    def __init__(self, g: Tensor, h: Tensor, mask: Tensor, nx: int) -> None:
        self.g, self.mask, self.nx, self.nb = g, mask, nx, g.shape[-1]
        self.h = torch.where(mask > 0, h, torch.ones_like(h))
        self.deg = h.shape[-1]

    def take(self, idx: Tensor) -> _Lin:
        out = _Lin.__new__(_Lin)
        out.g = self.g if self.g.ndim == 2 else self.g[idx]
        out.h, out.mask, out.nx, out.nb, out.deg = self.h[idx], self.mask[idx], self.nx, \
            self.nb, self.deg
        return out

    def mv(self, x: Tensor) -> Tensor:
        return self.mask * _bmv(self.g, x[:, :self.nb])

    def rmv(self, y: Tensor) -> Tensor:
        return _pad(_bmtv(self.g, self.mask * y), self.nx)

    def gram(self, sig: Tensor) -> Tensor:
        gt = self.g.transpose(-1, -2)
        return torch.matmul(gt * (self.mask * sig)[:, None, :], self.g)  # (B, nb, nb)

    def unit(self, like: Tensor) -> Tensor:
        return torch.ones_like(like)


class _Soc:
    """Second-order cone ``s = (h0 - g0 . x, x[:n] - center)``, ``||s_1|| <= s_0``."""

    deg = 1

    def __init__(self, h0: Tensor, g0: Tensor | None, center: Tensor, nx: int) -> None:
        self.h0, self.g0, self.center, self.nx = h0, g0, center, nx
        self.n = center.shape[-1]
        self.h = torch.cat([h0[:, None], -center], -1)

    def take(self, idx: Tensor) -> _Soc:
        return _Soc(self.h0[idx], None if self.g0 is None else self.g0[idx],
                    self.center[idx], self.nx)

    def mv(self, x: Tensor) -> Tensor:
        g0x = x.new_zeros(x.shape[0]) if self.g0 is None else (self.g0 * x).sum(-1)
        return torch.cat([g0x[:, None], -x[:, :self.n]], -1)

    def rmv(self, y: Tensor) -> Tensor:
        r = _pad(-y[:, 1:], self.nx)
        return r if self.g0 is None else r + self.g0 * y[:, :1]

    def unit(self, like: Tensor) -> Tensor:
        e = torch.zeros_like(like)
        e[:, 0] = 1
        return e


def _bmv(g: Tensor, x: Tensor) -> Tensor:
    """``g x`` for ``g (m, k)`` shared (one GEMM) or ``(B, m, k)`` (bmm)."""
    if g.ndim == 2:
        return x @ g.transpose(0, 1)
    return torch.bmm(g, x[..., None]).squeeze(-1)


def _bmtv(g: Tensor, y: Tensor) -> Tensor:
    """``g^T y`` for ``g (m, k)`` or ``(B, m, k)``, ``y (B, m)``."""
    if g.ndim == 2:
        return y @ g
    return torch.bmm(y[:, None, :], g).squeeze(1)


def _pad(r: Tensor, nx: int) -> Tensor:
    return r if r.shape[-1] == nx else torch.nn.functional.pad(r, (0, nx - r.shape[-1]))


# SOC algebra (Jordan product, its inverse, NT scaling); x (B, k+1)
def _jdot(x: Tensor) -> Tensor:
    return x[:, 0] ** 2 - x[:, 1:].square().sum(-1)


def _circ(x: Tensor, y: Tensor) -> Tensor:
    """Jordan product ``(x . y, x_0 y_1 + y_0 x_1)`` (no concatenation: fewer ops)."""
    out = x[:, :1] * y + y[:, :1] * x
    out[:, 0] = (x * y).sum(-1)
    return out


def _circ_solve(lam: Tensor, v: Tensor) -> Tensor:
    """``t`` with ``lam o t = v``."""
    t0 = (lam[:, 0] * v[:, 0] - (lam[:, 1:] * v[:, 1:]).sum(-1)) / _jdot(lam)
    out = (v - t0[:, None] * lam) / lam[:, :1]
    out[:, 0] = t0
    return out


def _nt(s: Tensor, z: Tensor):
    """Nesterov-Todd scaling ``W = beta (2 v v^T - J)`` with ``W z = W^-1 s = lam``."""
    ss, zz = _jdot(s).clamp_min(1e-300).sqrt(), _jdot(z).clamp_min(1e-300).sqrt()
    sb, zb = s / ss[:, None], z / zz[:, None]
    gam = ((1 + (sb * zb).sum(-1)) / 2).clamp_min(1e-300).sqrt()
    wb = (sb + _jv(zb)) / (2 * gam[:, None])
    v = wb.clone()
    v[:, 0] += 1
    v = v / (2 * (wb[:, 0] + 1)).sqrt()[:, None]
    beta = (ss / zz).sqrt()
    return beta, v


def _jv(v: Tensor) -> Tensor:
    """``J v`` with ``J = diag(1, -1, ..., -1)``."""
    out = v.neg()
    out[:, 0] = v[:, 0]
    return out


def _w_apply(beta, v, x, inverse: bool = False):
    if inverse:
        a = _jv(v)
        return (2 * a * (a * x).sum(-1, keepdim=True) - _jv(x)) / beta[:, None]
    return beta[:, None] * (2 * v * (v * x).sum(-1, keepdim=True) - _jv(x))


def _soc_step(lam: Tensor, d: Tensor) -> Tensor:
    """Largest ``alpha`` with ``lam + alpha d`` in the cone (``inf`` if none)."""
    a = _jdot(d)
    b = lam[:, 0] * d[:, 0] - (lam[:, 1:] * d[:, 1:]).sum(-1)
    c = _jdot(lam).clamp_min(0)
    disc = b * b - a * c
    sq = disc.clamp_min(0).sqrt()
    qq = -(b + torch.where(b >= 0, sq, -sq))
    inf = torch.full_like(a, float("inf"))
    r1 = torch.where(a != 0, qq / torch.where(a != 0, a, 1.0), inf)
    r2 = torch.where(qq != 0, c / torch.where(qq != 0, qq, 1.0), inf)
    r1 = torch.where(r1 > 0, r1, inf)
    r2 = torch.where(r2 > 0, r2, inf)
    alpha = torch.minimum(r1, r2)
    # no real root: the cone is never left (q > 0 throughout) unless d leaves the nappe
    alpha = torch.where(disc < 0, inf, alpha)
    return torch.where(c <= 0, torch.zeros_like(alpha), alpha)


class _Elastic(_Lin):
    """Elastic clearance rows ``G u + e >= h`` and ``e >= 0`` on ``x = (u, e)``:
    ``s = (G u + e - h, e)``, ``G (B, m, n)``."""

    def __init__(self, g: Tensor, h: Tensor, mask: Tensor, nx: int) -> None:
        self.gc, self.mask, self.nx, self.nb = g, torch.cat([mask, mask], -1), nx, nx
        self.m, self.n = g.shape[1], g.shape[2]
        hh = torch.cat([-h, torch.zeros_like(h)], -1)
        self.h = torch.where(self.mask > 0, hh, torch.ones_like(hh))
        self.deg = 2 * self.m
        self.g = g  # for phase one's row norms (unused: elastic rows are dropped there)

    def take(self, idx: Tensor) -> _Elastic:
        out = _Elastic.__new__(_Elastic)
        out.gc = out.g = self.gc[idx]
        out.mask, out.h = self.mask[idx], self.h[idx]
        out.nx, out.nb, out.m, out.n, out.deg = self.nx, self.nb, self.m, self.n, self.deg
        return out

    def mv(self, x: Tensor) -> Tensor:
        u, e = x[:, :self.n], x[:, self.n:]
        gu = _bmv(self.gc, u)
        return self.mask * torch.cat([-(gu + e), -e], -1)

    def rmv(self, y: Tensor) -> Tensor:
        y = self.mask * y
        yc, ye = y[:, :self.m], y[:, self.m:]
        ru = -_bmtv(self.gc, yc)
        return torch.cat([ru, -(yc + ye)], -1)

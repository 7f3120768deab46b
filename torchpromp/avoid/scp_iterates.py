"""The trajectory-mode SCP's iterates (:mod:`torchpromp.avoid.scp`): the path of
``w = mu + L u``, its points and their metric distances to the obstacles, the rows'
thresholds, the shortfall, the violation and the feasibility of an iterate, for all
problems of a batch at once.

Layout: the per-row tensors ``f``, ``act`` are ``(R, Ta, P, O)`` (the rows' order is
DAQP's constraint order, the violation's summation order); the path is dof-major
``(R, d, Ta)``, the distances are computed over whole ``(Ta, P)`` planes, and the
thresholds are made full-size along ``Ta`` once per run: a broadcast along ``Ta``
over the few trailing ``(P, O)`` (or ``(O, k)``) entries runs torch's slowest inner
loops."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["Iterates"]


def _identity_points(q: Tensor) -> tuple[Tensor, Tensor]:
    """Default ``points_fn``: the trajectory itself, ``P = 1``, ``k = d``."""
    t, d = q.shape
    eye = torch.eye(d, dtype=q.dtype, device=q.device)
    return q.unsqueeze(1), eye.expand(t, 1, d, d)


class Iterates:
    """The iterates of :class:`~torchpromp.avoid.scp._Engine` (a mixin: it uses the
    engine's ``q0c``, ``phi``, ``ell``, ``wv``, ``obs``, ``m``, ``clearance``, ``dd``,
    ``T``, ``d``, ``nf``, ``b``, ``lo``, ``hi``, ``points_fn`` and ``linear``)."""

    # ---- linear maps
    def wv_of(self, pid: Tensor) -> Tensor:
        return self.wv.expand(pid.numel(), -1) if self.shared else self.wv[pid]

    def l_times(self, pid: Tensor, u: Tensor) -> Tensor:
        """``L u`` ``(R, n)``."""
        if self.shared:
            return u @ self.ell[0].T
        return (self.ell[pid] @ u[..., None]).squeeze(-1)

    def path(self, pid: Tensor, u: Tensor, lu: Tensor | None = None) -> Tensor:
        """Joint path of ``w = mu + L u`` (``lu``: ``L u`` if known), dof-major
        ``(R, d, Ta)``."""
        dw = (self.l_times(pid, u) if lu is None else lu).unflatten(-1, (self.d, self.nf))
        # (R, d, Nf), (Ta, Nf) -> (R, Ta, d), read as (R, d, Ta)
        return self.q0c.index_select(0, pid) + torch.einsum("rjf,tf->rtj", dw, self.phi) \
            .transpose(1, 2)

    def evaluate(self, pid: Tensor, u: Tensor, on: Tensor, lu: Tensor | None = None,
                 obs: Tensor | None = None, on_all: bool | None = None):
        """Path ``q (R, Ta, d)`` (a view of a dof-major array), points ``(R, Ta, P, k)``
        (None for the identity map: the path is the point, :meth:`points`), their
        Jacobians ``(R, Ta, P, k, d)`` (None for the identity map) and metric distances
        ``f (R, Ta, P, O)`` (``inf`` for obstacles switched off); ``lu``: ``L u`` if
        known, ``obs``: ``self.obs[pid]`` if known, ``on_all``: whether ``on`` is all
        True, if known."""
        qc = self.path(pid, u, lu)
        q = qc.transpose(1, 2)
        r, ta, d = q.shape
        if self.linear:  # the identity map: J = I is never built
            pts = jac = None
            if self.dd is None:
                self._check(q.reshape(r * ta, 1, d), None, q, pid)
            pts_c = qc.unsqueeze(-1)  # (R, k, Ta, 1)
        else:
            pts, jac = self.points_fn(q.reshape(r * ta, d))
            if self.dd is None:
                self._check(pts, jac, q, pid)
            n_p, k = pts.shape[-2:]
            pts = pts.reshape(r, ta, n_p, k)
            jac = jac.reshape(r, ta, n_p, k, d).contiguous()
            pts_c = pts.permute(0, 3, 1, 2).contiguous()  # (R, k, Ta, P)
        obs = self.obs.index_select(0, pid) if obs is None else obs
        f = _metric_distances(pts_c, obs, self.m)  # (R, O, Ta, P)
        if not (bool(on.all()) if on_all is None else on_all):
            f.masked_fill_(~on[:, :, None, None], math.inf)
        return q, pts, jac, f.permute(0, 2, 3, 1).contiguous()

    @staticmethod
    def points(q: Tensor, pts: Tensor | None) -> Tensor:
        """The points ``(R, Ta, P, k)``: ``pts``, or for the identity map the path
        ``q (R, Ta, d)`` itself (a view)."""
        return q.unsqueeze(2) if pts is None else pts

    def _check(self, pts, jac, q, pid) -> None:
        rt, d = q.shape[0] * q.shape[1], q.shape[2]
        n_obs, k = self.obs.shape[-2:]
        if pts.ndim != 3 or pts.shape[0] != rt or pts.shape[-1] != k:
            raise ValueError(f"points_fn must return p of shape ({rt}, P, {k}) (k = the "
                             f"obstacles' dimension), got {tuple(pts.shape)}")
        n_pts = pts.shape[1]
        if jac is not None and tuple(jac.shape) != (rt, n_pts, k, d):
            raise ValueError(f"points_fn must return J of shape ({rt}, {n_pts}, {k}, {d}), "
                             f"got {tuple(jac.shape)}")
        cl = self.clearance
        nb = self.obs.shape[0]
        try:
            if cl.ndim > 2:
                dd = cl.expand(*cl.shape[:-2], n_pts, n_obs).reshape(-1, n_pts, n_obs)
                dd = dd.expand(nb, n_pts, n_obs)
            else:
                dd = cl.expand(n_pts, n_obs).expand(nb, n_pts, n_obs)
        except RuntimeError:
            raise ValueError(f"clearance must broadcast to (P, O) = ({n_pts}, {n_obs}) (or "
                             f"(*B, P, O)), got {tuple(cl.shape)}") from None
        self.dd = dd  # (nb, P, O)

    # ---- SCP pieces
    def thresholds(self, dd: Tensor, ta: int) -> dict:
        """The row thresholds of a run from the clearances ``dd = D (R, 1, P, O)``,
        made full-size along ``Ta`` (where they meet the per-row tensors): ``dd_full``
        ``D`` on every row ``(E, Ta, P, O)``, ``need`` the contract (``D`` on the grid,
        ``0.99 D`` between), ``dd01`` ``0.01 D`` on the check rows
        ``(E, Ta - T, P, O)``; ``E = 1`` where every problem has the same clearances
        (``each`` False), else ``R``. Select them with :func:`_thr_rows`."""
        each = not (self.dd.stride(0) == 0 or dd.shape[0] <= 1
                    or bool((dd == dd[:1]).all()))
        if not each:
            dd = dd[:1]
        e, _, n_p, n_o = dd.shape
        need = torch.cat([dd.expand(e, self.T, n_p, n_o),
                          (0.99 * dd).expand(e, ta - self.T, n_p, n_o)], 1)
        return {"each": each, "dd_full": dd.expand(e, ta, n_p, n_o).contiguous(),
                "need": need,
                "dd01": (0.01 * dd).expand(e, ta - self.T, n_p, n_o).contiguous()}

    def shortfall(self, c: dict, f: Tensor, act: Tensor) -> Tensor:
        """Per-row shortfall ``(R, Ta, P, O)``: grid rows and enforced check rows
        against ``D``, the other check rows against ``0.99 D`` (``c``:
        :meth:`thresholds`)."""
        sf = c["dd_full"] - f
        # the check rows not enforced: less 0.01 D (the others less an exact 0)
        sf[:, self.T:] -= torch.where(act[:, self.T:], 0.0, c["dd01"])
        return sf

    def violation(self, sf: Tensor, q: Tensor) -> Tensor:
        """The L1 violation ``(R,)`` of shortfall ``sf`` (:meth:`shortfall`) and of the
        bounds at path ``q``."""
        viol = sf.clamp_min(0).flatten(1).sum(-1)
        if self.lo is not None:
            qg = q[:, :self.T]
            viol = viol + ((self.lo - qg).clamp_min(0) + (qg - self.hi).clamp_min(0)) \
                .flatten(1).sum(-1)
        return viol

    def feasible(self, sf: Tensor, top: Tensor, q: Tensor, u: Tensor) -> Tensor:
        """Whether each iterate keeps its contract: shortfall ``sf`` at most ``1e-7``
        times the largest clearance ``top (R,)``, the bounds, the ball ``(R,)``."""
        ok = sf.flatten(1).amax(-1) <= 1e-7 * top
        if self.lo is not None:
            qg = q[:, :self.T]
            ok = ok & ((qg >= self.lo - 1e-7) & (qg <= self.hi + 1e-7)).flatten(1).all(-1)
        if self.b is not None:
            ok = ok & (u.norm(dim=-1) <= float(self.b) * (1 + 1e-6))
        return ok


def _metric_distances(pts_c: Tensor, obs: Tensor, m: Tensor) -> Tensor:
    """Metric distances ``(R, O, Ta, P)`` of points ``(R, k, Ta, P)`` to obstacles
    ``(R, O, k)`` with metric weights ``m (k,)``: coordinate by coordinate, over whole
    ``(Ta, P)`` planes (the same operations, in the same order, as
    :func:`~torchpromp.avoid.paper._mdist` of the offsets, whose broadcast over the
    trailing ``(O, k)`` runs torch's short inner loops)."""
    sq = (pts_c.unsqueeze(1) - obs[..., None, None]).square_()  # (R, O, k, Ta, P)
    sq.mul_(m[:, None, None])
    k = sq.shape[2]
    f = sq[:, :, 0] if k == 1 else sq[:, :, 0] + sq[:, :, 1]
    for j in range(2, k):
        f.add_(sq[:, :, j])
    return f.sqrt_()  # a sum of non-negative terms: no clamp needed


def _thr_rows(c: dict, idx: Tensor) -> dict:
    """The thresholds (:meth:`_Engine.thresholds`) of problems ``idx``: themselves
    where they are shared."""
    if not c["each"]:
        return c
    return {key: v.index_select(0, idx) if isinstance(v, Tensor) else v
            for key, v in c.items()}

"""Batched solver for the trajectory-mode SCP subproblems (thousands at once, in torch).

Each problem ``i`` of a batch, in whitened coordinates ``w = mu + L u``::

    min  1/2 u^T (diag(D) + V V^T) u + c^T u  (+ pen * 1^T e)
    s.t. G u >= h                  (clearance rows; ``G u + e >= h, e >= 0`` when elastic)
         lo <= A u <= hi           (position bounds, ``A`` shared or per problem)
         ||u|| <= b                (Mahalanobis ball)
         ||u - u_k|| <= rho        (trust region)

Method: a primal-dual interior point method (CVXOPT's ``coneqp`` scheme) with
Nesterov-Todd scaling for the two second-order cones and Mehrotra's
predictor-corrector. The Newton system is reduced to the ``(n_x, n_x)`` dense
system ``P + G^T W^-2 G`` of each problem (``n_x = n`` or ``n + rows`` when
elastic); the cones contribute identity-plus-rank-two terms, shared ``A`` enters
by broadcasting (never expanded), and it is solved by a batched Cholesky with
static regularisation and one step of iterative refinement. Problems that
converge leave the active set (the tensors are compacted), so the cost follows
the unfinished ones.

Infeasibility: a problem the IPM does not solve within ``max_iter`` (or whose
iterates stop being finite) is handed to a phase-one problem,
``min t`` s.t. every non-elastic row relaxed by ``t`` (rows normalised, so ``t``
is a distance in ``u``) and both balls' radii by ``t``, with ``t >= -1``. That
problem is strictly feasible by construction, so the same IPM solves it; its
optimum is ``> 0`` exactly when the original constraints have no common point,
and the status is then ``INFEASIBLE`` (the phase-one dual objective, a lower
bound on ``t``, is stored as the certificate). Otherwise the status is
``MAX_ITER``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import torch
from torch import Tensor

from .cones import _Elastic, _Lin, _Soc
from .ipm import _DenseHess, _ipm, _StructHess

__all__ = ["QPSolution", "QPStatus", "solve_qp"]


class QPStatus(IntEnum):
    """Per-problem outcome of :func:`solve_qp`."""

    #: Converged: residuals and duality gap below ``tol`` (relative).
    SOLVED = 0
    #: The constraints have no common point (phase-one optimum ``> 0``).
    INFEASIBLE = 1
    #: Not converged in ``max_iter`` iterations and not proven infeasible.
    MAX_ITER = 2


@dataclass
class QPSolution:
    """Result of :func:`solve_qp` for a batch ``(B,)``.

    ``u (B, n)``; ``status (B,)`` :class:`QPStatus` codes; ``iterations (B,)``
    (main IPM plus phase one); ``objective (B,)`` the primal objective (including the
    elastic penalty); ``slack (B, m)`` elastic slacks (zeros when not elastic);
    multipliers ``z_clear (B, m)`` (zero on masked rows), ``z_lo``/``z_hi`` ``(B, r)``,
    ``nu_ball``/``nu_trust`` ``(B,)``; ``certificate (B,)`` the phase-one lower bound
    on the relaxation ``t`` (NaN where phase one was not run). Entries of problems
    not SOLVED are the last iterate."""

    u: Tensor
    status: Tensor
    iterations: Tensor
    objective: Tensor
    slack: Tensor
    z_clear: Tensor
    z_lo: Tensor
    z_hi: Tensor
    nu_ball: Tensor
    nu_trust: Tensor
    certificate: Tensor

    def active_clearance(self, tol: float = 1e-6) -> Tensor:
        """``(B, m)`` bool: clearance rows with a multiplier above ``tol`` (relative to
        the largest one of the problem, at least ``tol``)."""
        if self.z_clear.shape[-1] == 0:
            return torch.zeros_like(self.z_clear, dtype=torch.bool)
        scale = self.z_clear.abs().amax(-1, keepdim=True).clamp_min(1.0)
        return self.z_clear > tol * scale


# ================================================================ public API
def solve_qp(
    diag: Tensor,
    c: Tensor,
    G: Tensor | None = None,
    h: Tensor | None = None,
    mask: Tensor | None = None,
    *,
    A: Tensor | None = None,
    lo: Tensor | None = None,
    hi: Tensor | None = None,
    ball: Tensor | float | None = None,
    trust_center: Tensor | None = None,
    trust_radius: Tensor | float | None = None,
    penalty: Tensor | float | None = None,
    lowrank: Tensor | None = None,
    tol: float = 1e-8,
    max_iter: int = 60,
) -> QPSolution:
    """Solve a batch of SCP subproblems (see the module docstring).

    Parameters
    ----------
    diag: ``(B, n)`` positive diagonal ``D`` of the Hessian.
    c: ``(B, n)`` linear term.
    G, h: ``(B, m, n)``, ``(B, m)`` clearance rows ``G u >= h`` (``m`` may be 0).
    mask: ``(B, m)`` bool, rows that exist (padding rows are False); default all.
    A: ``(r, n)`` shared or ``(B, r, n)`` bound rows; ``lo``/``hi`` ``(B, r)`` (``+-inf``
        entries are unbounded).
    ball: ``b`` scalar or ``(B,)``: ``||u|| <= b``.
    trust_center, trust_radius: ``(B, n)`` and scalar/``(B,)``: ``||u - u_k|| <= rho``.
    penalty: scalar or ``(B,)``: elastic clearance rows with this L1 weight.
    lowrank: ``(B, n, r)`` ``V``: the Hessian is ``diag(D) + V V^T``.
    tol: relative residual / gap tolerance; max_iter: IPM iterations (phase one gets
        as many again).

    Device and dtype follow ``c``.
    """
    if not isinstance(c, Tensor) or c.ndim != 2:
        raise ValueError(f"c must be a (B, n) tensor, got {getattr(c, 'shape', type(c))}")
    bsz, n = c.shape
    dt, dev = c.dtype, c.device

    def ten(x, name, shape):
        t = torch.as_tensor(x, dtype=dt, device=dev)
        try:
            return t.expand(shape)
        except RuntimeError:
            raise ValueError(f"{name} must broadcast to {shape}, got {tuple(t.shape)}") from None

    diag = ten(diag, "diag", (bsz, n))
    if bool((~(diag > 0)).any()):
        raise ValueError("diag must be positive (and not NaN)")
    if G is None:
        G, h = c.new_zeros(bsz, 0, n), c.new_zeros(bsz, 0)
    if G.ndim != 3 or G.shape[0] != bsz or G.shape[2] != n:
        raise ValueError(f"G must have shape ({bsz}, m, {n}), got {tuple(G.shape)}")
    m = G.shape[1]
    G = G.to(dt)
    h = ten(h, "h", (bsz, m))
    mask = torch.ones(bsz, m, dtype=torch.bool, device=dev) if mask is None else \
        torch.as_tensor(mask, device=dev).to(torch.bool).expand(bsz, m)
    for name, val in (("G", G), ("h", h), ("c", c)):
        if not bool(torch.isfinite(val).all()):
            raise ValueError(f"{name} must be finite")
    elastic = penalty is not None and m > 0
    nx = n + (m if elastic else 0)
    if lowrank is not None and (lowrank.ndim != 3 or lowrank.shape[:2] != (bsz, n)):
        raise ValueError(f"lowrank must have shape ({bsz}, {n}, r), got "
                         f"{tuple(getattr(lowrank, 'shape', ()))}")
    q = c.new_zeros(bsz, nx)
    q[:, :n] = c
    mf = mask.to(dt)
    blocks: list = []
    if elastic:
        pen = ten(penalty, "penalty", (bsz,))
        q[:, n:] = pen[:, None] * mf
        blocks.append(_Elastic(G, h, mf, nx))  # G u + e >= h, e >= 0
    elif m:
        blocks.append(_Lin(-G, -h, mf, nx))
    n_lim = 0
    if A is not None and A.shape[-2] == 0:
        A = None
    if A is not None:
        if A.ndim not in (2, 3) or A.shape[-1] != n or (A.ndim == 3 and A.shape[0] != bsz):
            raise ValueError(f"A must have shape (r, {n}) or ({bsz}, r, {n}), got "
                             f"{tuple(A.shape)}")
        n_lim = A.shape[-2]
        lo = ten(-torch.inf if lo is None else lo, "lo", (bsz, n_lim))
        hi = ten(torch.inf if hi is None else hi, "hi", (bsz, n_lim))
        if bool((lo > hi).any()) or bool(torch.isnan(lo).any() | torch.isnan(hi).any()):
            raise ValueError("lo must not exceed hi (and neither be NaN)")
        blocks.append(_Lin(A.to(dt), torch.nan_to_num(hi, posinf=1.0), torch.isfinite(hi).to(dt),
                           nx))
        blocks.append(_Lin(-A.to(dt), torch.nan_to_num(-lo, posinf=1.0),
                           torch.isfinite(lo).to(dt), nx))
    cones = []
    if ball is not None:
        bb = ten(ball, "ball", (bsz,))
        if bool((~(bb > 0)).any()):
            raise ValueError("ball must be positive")
        cones.append(("ball", bb, c.new_zeros(bsz, n)))
    if trust_radius is not None:
        rr = ten(trust_radius, "trust_radius", (bsz,))
        if bool((~(rr > 0)).any()):
            raise ValueError("trust_radius must be positive")
        ctr = c.new_zeros(bsz, n) if trust_center is None else ten(trust_center,
                                                                   "trust_center", (bsz, n))
        cones.append(("trust", rr, ctr))
    blocks += [_Soc(r, None, ctr, nx) for _, r, ctr in cones]

    hess = _StructHess(diag, None if lowrank is None else lowrank.to(dt), n, elastic,
                       m if (elastic or m) else 0, A is not None)
    x, _, z, ok, its, pobj, _ = _ipm(hess, q, blocks, tol, max_iter)
    status = torch.where(ok, int(QPStatus.SOLVED), int(QPStatus.MAX_ITER)).to(torch.long)
    cert = c.new_full((bsz,), float("nan"))
    fail = (~ok).nonzero().squeeze(-1)
    if fail.numel():
        _, t_low, t_ok, t_it = _phase_one(blocks, fail, elastic, n, tol, max_iter)
        its[fail] += t_it
        cert[fail] = t_low
        infeas = t_ok & (t_low > 1e-8)
        status[fail] = torch.where(infeas, int(QPStatus.INFEASIBLE), status[fail])
    # unpack multipliers
    j = 0
    if elastic:
        z_clear, e = z[0][:, :m] * mf, x[:, n:]
        j = 1
    else:
        z_clear, e = (z[0] * mf if m else c.new_zeros(bsz, 0)), c.new_zeros(bsz, m)
        j = 1 if m else 0
    if A is not None:
        z_hi, z_lo = z[j] * blocks[j].mask, z[j + 1] * blocks[j + 1].mask
        j += 2
    else:
        z_hi = z_lo = c.new_zeros(bsz, 0)
    nus = {name: z[j + i][:, 0] for i, (name, _, _) in enumerate(cones)}
    zero = c.new_zeros(bsz)
    return QPSolution(x[:, :n], status, its, pobj, e, z_clear, z_lo, z_hi,
                      nus.get("ball", zero), nus.get("trust", zero), cert)


def _phase_one(blocks, fail, elastic, n, tol, max_iter):
    """``min t`` over the non-elastic rows and the balls, each relaxed by ``t``."""
    blks = [b.take(fail) for b in blocks]
    if elastic:
        blks = blks[1:]  # elastic rows can always be met
    bsz = fail.numel()
    ref = blks[0].h if blks else None
    if ref is None:  # nothing but elastic rows: always feasible
        z = torch.zeros(bsz, dtype=torch.bool, device=fail.device)
        return None, torch.full((bsz,), -1.0, device=fail.device), ~z, \
            torch.zeros(bsz, dtype=torch.long, device=fail.device)
    dt, dev = ref.dtype, ref.device
    ny = n + 1  # (u, t)
    out = []
    for b in blks:
        if isinstance(b, _Lin):
            # rows act on u only; normalised, so that t is a distance (shared rows stay shared)
            nrm = b.g.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # (.., m, 1)
            out.append(_Lin(torch.cat([b.g, -nrm], -1), b.h, b.mask, ny))
        else:
            g0 = torch.zeros(bsz, ny, dtype=dt, device=dev)
            g0[:, n] = -1.0
            out.append(_Soc(b.h0, g0, b.center, ny))
    # t >= -1 keeps the phase-one problem bounded
    gt = torch.zeros(1, ny, dtype=dt, device=dev)
    gt[0, n] = -1.0
    out.append(_Lin(gt, torch.ones(bsz, 1, dtype=dt, device=dev),
                    torch.ones(bsz, 1, dtype=dt, device=dev), ny))
    q = torch.zeros(bsz, ny, dtype=dt, device=dev)
    q[:, n] = 1.0
    pmat = torch.zeros(bsz, ny, ny, dtype=dt, device=dev)
    pmat.diagonal(dim1=-2, dim2=-1)[:, :n] = 1e-10  # keeps the reduced system definite
    x, _, _, ok, its, pobj, dobj = _ipm(_DenseHess(pmat, init_reg=1.0), q, out, tol,
                                        max_iter, stall=False)
    # the dual objective bounds t from below (weak duality), up to the 1e-10 term
    low = torch.where(ok, torch.minimum(dobj, x[:, n]), torch.full_like(pobj, float("nan")))
    return x[:, n], low, ok, its

"""The ProMP stochastic feedback controller, in discrete time.

Paraschos et al., "Probabilistic Movement Primitives" (NeurIPS 2013) and "Using
probabilistic movement primitives in robotics" (Autonomous Robots 2018), Section 3.3:
a time-varying linear feedback law ``u_t = K_t x_t + k_t + eps_u``,
``eps_u ~ N(0, Sigma_u,t)``, for the linear(ised) system

    x_{t+1} = A_t x_t + B_t u_t + c_t + eps_s,    eps_s ~ N(0, Sigma_s,t),

chosen so that the closed loop reproduces the ProMP's distribution of the state
``x_t = [q_t; qdot_t] = Psi_t w`` (positions of all DoF, then velocities) at
every step. With ``Sigma_t = Psi_t Sigma_w Psi_t^T`` and the cross covariance
``C_t = Cov(x_t, x_{t+1}) = Psi_t Sigma_w Psi_{t+1}^T``, the ProMP's own one-step
transition is ``x_{t+1} | x_t ~ N(F_t x_t + f_t, M_t)`` with ``F_t = C_t^T
Sigma_t^-1`` and ``M_t = Sigma_{t+1} - C_t^T Sigma_t^-1 C_t``. The controller
matches it as closely as the actuation allows, by weighted least squares in
``range(B)``:

    K_t     = B^+ (F_t - A_t)                                  (cross covariance)
    k_t     = B^+ (mu_{t+1} - c_t - A_t mu_t) - K_t mu_t       (mean)
    Sigma_u = B^+ (M_t - Sigma_s) B^+T, projected onto the PSD cone   (residual)

with ``B^+ = (B^T W B)^-1 B^T W``. ``K_t`` minimises the cross-covariance mismatch
``||W^1/2 (Sigma_t (A + B K)^T - C_t)^T Sigma_t^-1/2||_F`` (a correlation-scale
error), ``k_t`` the Mahalanobis error of the mean at ``t + 1`` and ``Sigma_u`` the
weighted error of ``B Sigma_u B^T + Sigma_s = Sigma_{t+1} - F_cl Sigma_t F_cl^T``
(``F_cl = A + B K``; this equals ``B^+ (M_t - Sigma_s) B^+T`` because ``B^+``
annihilates ``F_t - F_cl``). The papers' continuous-time derivation uses
``W = I`` (``metric="euclidean"``); ``W = Sigma_{t+1}^-1`` (``metric="state"``)
measures the mismatch in the target's own spread, which matters where a via-point pins
the position: on the planar recipe (dt = 0.01) the closed loop's worst relative
variance error is 2.1 % (at the pinned step; 0.64 % at the steps beside it, median
over steps 0.23 %) against 7.1 % with ``W = I``, and it falls as ``dt^2``. Where the
state covariance is (nearly) rank-deficient, ``Sigma_{t+1}^-1`` weighs round-off and
the state metric can be worse: a weight covariance of exact rank 2 gives a
correlation-scale covariance error of 0.42 against 0.16 with ``W = I``, and with 3
demonstrations either wins depending on the data (``scripts/controller_metric.py``).
The default ``metric="auto"`` computes both and keeps, per ProMP, the one whose exact
closed loop is closer (:meth:`FeedbackController.moment_error`; twice the work of one).
When ``B`` is square and
invertible the closed loop is exact for either metric; for an under-actuated system
such as the double integrator (the default) the part of the ProMP's transition
outside ``range(B)`` is the discretisation error (``O(dt^3)`` per step in position
for a zero-order hold). Where the system noise
exceeds the ProMP's own step covariance (``B^+ (M_t - Sigma_s) B^+T`` not PSD), the
controller cannot remove it: ``Sigma_u`` is clipped to the PSD cone and
:attr:`FeedbackController.repaired` records the steps.

Numerics: the step quantities are formed from basis *differences*
``dPsi_t = Psi_{t+1} - Psi_t``, ``E_t = Psi_t Sigma_w dPsi_t^T = C_t - Sigma_t`` and
``V_t = dPsi_t Sigma_w dPsi_t^T``, so that ``M_t = V_t - E_t^T Sigma_t^-1 E_t``; the
naive ``Sigma_{t+1} - C_t^T Sigma_t^-1 C_t`` loses ``log10(1/dt^2)`` digits.
"""

from __future__ import annotations

import copy
import math
from typing import NamedTuple

import torch
from torch import Tensor

from ._linalg import (
    as_tensor_like,
    batch_mv,
    check_psd,
    psd_repair,
    robust_cholesky,
    symmetrize,
)
from .conditioning import apply_observation, observation_rows
from .promp import ProMP

__all__ = ["FeedbackController", "Rollout", "double_integrator"]


def _float64(promp: ProMP) -> ProMP:
    """The same ProMP in float64 (differentiably: the casts keep the graph)."""
    if promp.dtype == torch.float64:
        return promp
    basis = copy.deepcopy(promp.basis).to(torch.float64)
    return ProMP(promp.mean.to(torch.float64), promp.cov.to(torch.float64), basis,
                 promp.duration.to(torch.float64), validate=False)


class Rollout(NamedTuple):
    """Closed-loop rollouts: ``states (*S, *B, T + 1, 2d)`` (positions first) and
    ``controls (*S, *B, T, m)``."""

    states: Tensor
    controls: Tensor


def double_integrator(n_dof: int, dt: float, dtype: torch.dtype = torch.float64,
                      device=None) -> tuple[Tensor, Tensor]:
    """Zero-order-hold double integrator per DoF: ``A (2d, 2d)``, ``B (2d, d)`` for the
    state ``[q; qdot]`` and acceleration input,
    ``q' = q + dt qdot + dt^2/2 u``, ``qdot' = qdot + dt u``."""
    if not isinstance(n_dof, int) or n_dof < 1:
        raise ValueError(f"n_dof must be an int >= 1, got {n_dof!r}")
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be positive and finite, got {dt!r}")
    eye = torch.eye(n_dof, dtype=dtype, device=device)
    zero = torch.zeros_like(eye)
    a = torch.cat([torch.cat([eye, dt * eye], 1), torch.cat([zero, eye], 1)], 0)
    b = torch.cat([0.5 * dt**2 * eye, dt * eye], 0)
    return a, b


class FeedbackController:
    r"""Time-varying stochastic feedback controller that reproduces a ProMP.

    Parameters
    ----------
    promp:
        The ProMP to reproduce, batch shape ``B`` (e.g. ``ContextualProMP(y, xi)``):
        one controller per batch element, all computed at once. Its observation noise
        is not part of the state distribution and is ignored.
    dt:
        Control period; ``duration / dt`` must be an integer ``T`` (the number of
        steps). The controller acts at ``t_k = k dt``, ``k = 0 .. T - 1``, and the
        state distribution is matched at ``t_0 .. t_T``.
    A, B:
        System matrices ``A (*BA, [T,] 2d, 2d)`` and ``B (*BB, [T,] 2d, m)``: a third-
        to-last dimension of size ``T`` (or 1) makes them time-varying, leading
        dimensions broadcast against ``B``. ``B`` must have full column rank. Default
        (both None): :func:`double_integrator` at ``dt``.
    c:
        Drift ``(*, [T,] 2d)``, default zero.
    noise:
        System noise covariance ``Sigma_s (*, [T,] 2d, 2d)``, default none.
    metric:
        ``"state"``: least squares weighted by ``Sigma_{t+1}^-1``; ``"euclidean"``: the
        plain pseudo-inverse of the papers; ``"auto"`` (default): per ProMP the one of
        the two whose closed loop is closer (see the module docstring);
        :attr:`state_metric` says which.
    reg:
        Relative ridge on ``Sigma_t`` before it is solved against
        (``Sigma_t + reg diag(Sigma_t)``): bounds the gains where a via-point pins
        the state (``Sigma_t`` singular), and
        regularises the metric likewise.

    Attributes
    ----------
    t:        times ``(T + 1,)``.
    K:        feedback gains ``(*B, T, m, 2d)``.
    k:        feed-forward terms ``(*B, T, m)``.
    Sigma_u:  control noise covariances ``(*B, T, m, m)``, PSD.
    state_metric: ``(*B,)`` bool, True where the gains use ``W = Sigma_{t+1}^-1``.
    repaired: ``(*B, T)`` bool, steps whose ``Sigma_u`` had to be clipped to the PSD
              cone (system noise larger than the ProMP's step covariance).
    mean, cov: the ProMP's state marginals ``(*B, T + 1, 2d)``, ``(*B, T + 1, 2d, 2d)``.

    Everything is differentiable with respect to the ProMP's (and the system's)
    tensors; device and dtype follow the ProMP. The gains are computed in float64
    whatever the ProMP's dtype and handed out in it: computed in float32, the planar
    prior's ``K`` (dt = 0.01) was 3.6 % off and the closed loop's variance 7.5 % off at
    the pinned step (2.1 % in float64). A ProMP with zero covariance, or gains that
    come out non-finite (a state covariance singular beyond what ``reg`` bounds), raise
    a ValueError.
    """

    def __init__(self, promp: ProMP, dt: float, A: Tensor | None = None,
                 B: Tensor | None = None, c: Tensor | None = None,
                 noise: Tensor | None = None, reg: float = 1e-10,
                 metric: str = "auto") -> None:
        if not isinstance(promp, ProMP):
            raise TypeError(f"promp must be a ProMP, got {type(promp).__name__}")
        if isinstance(dt, Tensor) and dt.numel() == 1 and dt.is_floating_point():
            dt = float(dt)
        if isinstance(dt, bool) or not (isinstance(dt, int | float) and dt > 0
                                        and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite number, got {dt!r}")
        if metric not in ("auto", "state", "euclidean"):
            raise ValueError(f"metric must be 'auto', 'state' or 'euclidean', got {metric!r}")
        self.metric = metric
        if not (reg >= 0 and math.isfinite(reg)):
            raise ValueError(f"reg must be finite and >= 0, got {reg!r}")
        duration = float(promp.duration)
        n_steps = round(duration / dt)
        if n_steps < 1 or abs(n_steps * dt - duration) > 1e-6 * duration:
            raise ValueError(f"duration / dt must be a positive integer, got "
                             f"{duration:g} / {dt:g} = {duration / dt:g}")
        self.dt, self.n_steps, self.n_dof, self.reg = dt, n_steps, promp.n_dof, float(reg)
        s = 2 * self.n_dof
        dtype, device = promp.dtype, promp.device
        self.dtype = dtype
        if (A is None) != (B is None):
            raise ValueError("give both A and B, or neither (double integrator)")
        if A is None:
            A, B = double_integrator(self.n_dof, dt, dtype, device)
        self.A = self._system(promp, A, "A", (s, s))
        self.B = self._system(promp, B, "B", (s, None))
        self.c = None if c is None else self._system(promp, c, "c", (s,))
        self.noise = None
        if noise is not None:
            self.noise = self._system(promp, noise, "noise", (s, s))
            check_psd(self.noise, "noise")
        for name in ("A", "B", "c", "noise"):
            x = getattr(self, name)
            if x is None:
                continue
            ne = 1 if name == "c" else 2
            try:
                torch.broadcast_shapes(x.shape[:-ne - 1], promp.batch_shape)
            except RuntimeError:
                raise ValueError(f"{name}'s batch shape {tuple(x.shape[:-ne - 1])} does not "
                                 f"broadcast with the ProMP's {tuple(promp.batch_shape)}"
                                 ) from None
        self.n_controls = self.B.shape[-1]
        btb = self.B.mT @ self.B
        _, info = torch.linalg.cholesky_ex(btb)
        if bool((info > 0).any()):
            raise ValueError(f"B must have full column rank ({self.n_controls} independent "
                             "columns)")
        # t_k = k dt; the last one is the duration itself (no round-off past its end)
        t = torch.arange(n_steps + 1, dtype=dtype, device=device) * dt
        self.t = torch.cat([t[:-1], promp.duration.reshape(1)])
        self.batch_shape = promp.batch_shape
        if bool((promp.cov.diagonal(dim1=-2, dim2=-1) == 0).all()):
            raise ValueError("the ProMP has a zero covariance: the controller reproduces a "
                             "distribution's spread and has none to reproduce (give it a "
                             "covariance, or track its mean with k and no feedback)")
        # the gains in float64 whatever the ProMP's dtype: in float32 they are off by
        # ~4 % (planar prior, dt = 0.01; the step covariances are differences of
        # nearly equal numbers), then cast back
        work = _float64(promp)
        if metric == "auto":
            self._gains_auto(work)
        else:
            self._gains(work, self.dtype)
            self.state_metric = torch.full(self.batch_shape, metric == "state",
                                           device=device)
        bad = ~(torch.isfinite(self.K).flatten(-2).all(-1) & torch.isfinite(self.k).all(-1)
                & torch.isfinite(self.Sigma_u).flatten(-2).all(-1))
        if bool(bad.any()):
            steps = sorted(set(torch.nonzero(bad)[:, -1].tolist()))
            raise ValueError(f"the gains are not finite at steps {steps[:10]}: the ProMP's "
                             "state covariance is singular there beyond what reg bounds "
                             "(raise reg, or use metric='euclidean')")

    # ----------------------------------------------------------------- inputs
    def _system(self, promp: ProMP, x, name: str, event: tuple) -> Tensor:
        """Validate a system tensor ``(*, [T,] *event)`` -> ``(*, T or 1, *event)``."""
        x = promp._tensor(x, name)
        ne = len(event)
        shape_ok = x.ndim >= ne and all(e is None or x.shape[x.ndim - ne + i] == e
                                        for i, e in enumerate(event))
        if not shape_ok or (event[-1] is None and x.shape[-1] < 1):
            want = ", ".join("m" if e is None else str(e) for e in event)
            raise ValueError(f"{name} must have shape (*batch, [T,] {want}), got "
                             f"{tuple(x.shape)}")
        if x.ndim == ne:
            return x.unsqueeze(0)
        if x.shape[-ne - 1] not in (1, self.n_steps):
            raise ValueError(f"{name}'s time dimension (dim {-ne - 1}) must have size 1 or "
                             f"T = {self.n_steps}, got {x.shape[-ne - 1]}")
        return x

    @staticmethod
    def _at(x: Tensor | None, step: int, ne: int) -> Tensor | None:
        """Slice step ``step`` of a ``(*, T or 1, *event)`` system tensor."""
        if x is None:
            return None
        return x.select(-ne - 1, min(step, x.shape[-ne - 1] - 1))

    def _bpinv(self, x: Tensor) -> Tensor:
        """``B^+ x = (B^T W B)^-1 B^T W x`` for ``x (*, T, 2d, c)`` -> ``(*, T, m, c)``,
        ``W = (L L^T)^-1`` the metric (identity for ``metric="euclidean"``)."""
        if self._metric_chol is not None:
            x = torch.linalg.solve_triangular(self._metric_chol, x, upper=False)
        return torch.cholesky_solve(self._z.mT @ x, self._chol_zz)

    # ------------------------------------------------------------------ gains
    def _gains_auto(self, promp: ProMP) -> None:
        """Both metrics, and per ProMP the one whose exact closed loop is closer to the
        ProMP's state covariance (:meth:`moment_error`)."""
        self.metric = "state"
        self._gains(promp, self.dtype)
        state = (self.K, self.k, self.Sigma_u, self.repaired)
        err_state = self.moment_error()
        self.metric = "euclidean"
        self._gains(promp, self.dtype)
        pick = err_state <= self.moment_error()  # (*B,)
        self.K, self.k, self.Sigma_u, self.repaired = (
            torch.where(pick.reshape(*pick.shape, *([1] * (x.ndim - pick.ndim))), a, x)
            for a, x in zip(state, (self.K, self.k, self.Sigma_u, self.repaired),
                            strict=True))
        self.metric, self.state_metric = "auto", pick

    def _gains(self, promp: ProMP, dtype: torch.dtype) -> None:
        """K, k, Sigma_u, repaired, mean and cov from a float64 ``promp``, stored in
        ``dtype``."""
        d, s = self.n_dof, 2 * self.n_dof
        a_sys, b_sys = self.A.to(promp.dtype), self.B.to(promp.dtype)
        c_sys = None if self.c is None else self.c.to(promp.dtype)
        noise = None if self.noise is None else self.noise.to(promp.dtype)
        t = self.t.to(promp.dtype)
        rows = observation_rows(promp.basis, t, promp.duration, "state")  # (T+1, 2, Nf)
        drows = rows[1:] - rows[:-1]  # dPsi_t (T, 2, Nf)
        mean_w = promp.mean.unsqueeze(-2)  # (*Bm, 1, n)
        cov_w = promp.cov.unsqueeze(-3)  # (*B, 1, n, n)
        # (*Bm, 1, n), (T', 1, 2, Nf) -> (*Bm, T', 2d): state means and their steps
        mu = apply_observation(mean_w, rows.unsqueeze(-3), d)
        dmu = apply_observation(mean_w, drows.unsqueeze(-3), d)
        rows_b, drows_b = rows[:, None, None], drows[:, None, None]  # (T', 1, 1, 2, Nf)
        u = apply_observation(cov_w, rows_b, d)  # Sigma_w Psi_t^T (*B, T+1, n, 2d)
        du = apply_observation(cov_w, drows_b, d)  # Sigma_w dPsi_t^T (*B, T, n, 2d)
        cov = symmetrize(apply_observation(u.mT, rows_b, d))  # Sigma_t (*B, T+1, 2d, 2d)
        e = apply_observation(u[..., :-1, :, :].mT, drows_b, d)  # Psi_t Sigma_w dPsi_t^T
        v = symmetrize(apply_observation(du.mT, drows_b, d))  # dPsi_t Sigma_w dPsi_t^T
        batch = promp.batch_shape
        self.mean = mu.expand(*batch, *mu.shape[-2:]).to(dtype)
        self.cov = cov.expand(*batch, *cov.shape[-3:]).to(dtype)

        diag = cov.diagonal(dim1=-2, dim2=-1)
        floor = torch.finfo(cov.dtype).eps * diag.amax(-1, keepdim=True).clamp_min(
            torch.finfo(cov.dtype).tiny)
        ridge = self.reg * diag + floor  # relative per component: unit-free
        chol_all = robust_cholesky(cov + torch.diag_embed(ridge), "the ProMP state covariance")
        chol = chol_all[..., :-1, :, :]  # of Sigma_t, t = 0 .. T-1
        eye = torch.eye(s, dtype=cov.dtype, device=cov.device)
        # the metric of the least squares: Sigma_{t+1}^-1 (or the identity)
        self._metric_chol = chol_all[..., 1:, :, :] if self.metric == "state" else None
        self._z = b_sys if self._metric_chol is None else torch.linalg.solve_triangular(
            self._metric_chol, b_sys, upper=False)  # L^-1 B (*, T, 2d, m)
        self._chol_zz = robust_cholesky(self._z.mT @ self._z, "B^T W B")
        # F_t - I = E_t^T Sigma_t^-1; the target of B K_t is F_t - A_t
        f_minus_i = torch.cholesky_solve(e, chol).mT
        a_minus_i = a_sys - eye
        self.K = self._bpinv(f_minus_i - a_minus_i)  # (*, T, m, 2d)
        # mu_{t+1} - c - A mu_t = dmu_t - c - (A - I) mu_t
        resid = dmu - batch_mv(a_minus_i, mu[..., :-1, :])
        if c_sys is not None:
            resid = resid - c_sys
        self.k = self._bpinv(resid.unsqueeze(-1)).squeeze(-1) - batch_mv(self.K,
                                                                          mu[..., :-1, :])
        # M_t = V_t - E_t^T Sigma_t^-1 E_t, symmetric by construction
        w = torch.linalg.solve_triangular(chol, e, upper=False)
        m_t = v - w.mT @ w
        if noise is not None:
            m_t = m_t - noise
        bp = self._bpinv(eye.expand(*self._z.shape[:-1], s))  # B^+ (*, T, m, 2d)
        sigma_u = symmetrize(bp @ m_t @ bp.mT)
        sigma_u, self.repaired = psd_repair(sigma_u)
        self.Sigma_u = sigma_u
        self.K = self.K.expand(*batch, self.n_steps, *self.K.shape[-2:]).to(dtype)
        self.k = self.k.expand(*batch, self.n_steps, self.n_controls).to(dtype)
        self.Sigma_u = self.Sigma_u.expand(*batch, self.n_steps,
                                           *self.Sigma_u.shape[-2:]).to(dtype)
        self.repaired = self.repaired.expand(*batch, self.n_steps)

    # -------------------------------------------------------------- execution
    def initial_distribution(self) -> tuple[Tensor, Tensor]:
        """The ProMP's state distribution at ``t = 0``: mean ``(*B, 2d)``, cov
        ``(*B, 2d, 2d)``."""
        return self.mean[..., 0, :], self.cov[..., 0, :, :]

    def control(self, x: Tensor, step: int) -> Tensor:
        """Mean control ``K_t x + k_t`` ``(*S, *B, m)`` for states ``x (*S, *B, 2d)``."""
        if isinstance(step, bool) or not isinstance(step, int) or not 0 <= step < self.n_steps:
            raise ValueError(f"step must be an int in [0, {self.n_steps}), got {step!r}")
        s, batch = 2 * self.n_dof, self.batch_shape
        if not isinstance(x, Tensor) or x.ndim < 1 or x.shape[-1] != s:
            raise ValueError(f"x must be states of shape (*S, *B, {s}) with B = "
                             f"{tuple(batch)}, got {tuple(getattr(x, 'shape', ())) or x!r}")
        try:
            torch.broadcast_shapes(x.shape[:-1], batch)
        except RuntimeError:
            raise ValueError(f"x's batch dimensions {tuple(x.shape[:-1])} do not end in (a "
                             f"broadcast of) the controller's batch shape {tuple(batch)}"
                             ) from None
        return batch_mv(self.K[..., step, :, :], x) + self.k[..., step, :]

    def rollout(self, x0: Tensor | int, generator: torch.Generator | None = None,
                noise: bool = True) -> Rollout:
        """Simulate the closed loop on the controller's linear system.

        ``x0``: initial states ``(*S, *B, 2d)``, or an int ``n``: ``n`` states drawn from
        the ProMP's initial state distribution (``S = (n,)``). ``noise``: draw the
        control and system noise (False: the noise-free closed loop). One step per
        time step, each batched over all rollouts and ProMPs.
        """
        mean0, cov0 = self.initial_distribution()
        dtype, device = mean0.dtype, mean0.device
        s = mean0.shape[-1]
        if isinstance(x0, bool) or not isinstance(x0, int | Tensor):
            raise TypeError(f"x0 must be a tensor of states or an int, got {type(x0).__name__}")
        if isinstance(x0, int):
            if x0 < 1:
                raise ValueError(f"the number of rollouts must be >= 1, got {x0}")
            eps = torch.randn(x0, *mean0.shape, dtype=dtype, device=device,
                              generator=generator)
            x = mean0 + batch_mv(robust_cholesky(cov0, "the initial state covariance"), eps)
        else:
            x0 = as_tensor_like(x0, mean0, "x0")
            if x0.ndim < 1 or x0.shape[-1] != s:
                raise ValueError(f"x0 must have shape (*S, *B, {s}), got {tuple(x0.shape)}")
            x = x0
        chol_u = chol_s = None
        if noise:
            chol_u = robust_cholesky(self.Sigma_u, "Sigma_u")
            if self.noise is not None:
                chol_s = robust_cholesky(self.noise, "noise")
        states, controls = [x], []
        for step in range(self.n_steps):  # a loop over time only
            u = self.control(x, step)
            if chol_u is not None:
                eps = torch.randn(u.shape, dtype=dtype, device=device, generator=generator)
                u = u + batch_mv(chol_u[..., step, :, :], eps)
            x = batch_mv(self._at(self.A, step, 2), x) + batch_mv(self._at(self.B, step, 2), u)
            if self.c is not None:
                x = x + self._at(self.c, step, 1)
            if chol_s is not None:
                eps = torch.randn(x.shape, dtype=dtype, device=device, generator=generator)
                x = x + batch_mv(self._at(chol_s, step, 2), eps)
            states.append(x)
            controls.append(u)
        return Rollout(torch.stack(states, -2), torch.stack(controls, -2))

    def moments(self) -> tuple[Tensor, Tensor]:
        """The closed loop's exact state mean ``(*B, T + 1, 2d)`` and covariance
        ``(*B, T + 1, 2d, 2d)``, propagated from the ProMP's initial distribution:
        ``m' = (A + B K) m + B k + c``, ``P' = (A + B K) P (A + B K)^T + B Sigma_u B^T +
        Sigma_s``. Compare with :attr:`mean` / :attr:`cov` to see what the actuation
        cannot reproduce."""
        m, p = self.initial_distribution()
        means, covs = [m], [p]
        for step in range(self.n_steps):
            a, b = self._at(self.A, step, 2), self._at(self.B, step, 2)
            f = a + b @ self.K[..., step, :, :]
            m = batch_mv(f, m) + batch_mv(b, self.k[..., step, :])
            p = f @ p @ f.mT + b @ self.Sigma_u[..., step, :, :] @ b.mT
            if self.c is not None:
                m = m + self._at(self.c, step, 1)
            if self.noise is not None:
                p = p + self._at(self.noise, step, 2)
            means.append(m)
            covs.append(symmetrize(p))
        return torch.stack(means, -2), torch.stack(covs, -3)

    def moment_error(self) -> Tensor:
        """The closed loop's largest covariance error ``(*B,)`` over the steps
        ``t_1 .. t_T``, in correlation units: ``max_ij |P_t - Sigma_t|_ij / (sd_i sd_j)``
        with ``P_t`` from :meth:`moments` and ``sd`` the ProMP's state standard
        deviations (an exactly pinned component, ``sd = 0``, is measured against a
        floor of 1e-12 of the largest variance)."""
        p = self.moments()[1][..., 1:, :, :]
        cov = self.cov[..., 1:, :, :]
        sd = cov.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()  # (*B, T, 2d)
        scale = sd.unsqueeze(-1) * sd.unsqueeze(-2)
        floor = 1e-12 * scale.flatten(-3).amax(-1)[..., None, None, None]
        return ((p - cov).abs() / torch.maximum(scale, floor)).flatten(-3).amax(-1)

    def __repr__(self) -> str:
        return (f"FeedbackController(n_dof={self.n_dof}, n_controls={self.n_controls}, "
                f"n_steps={self.n_steps}, dt={self.dt:g}, "
                f"batch_shape={tuple(self.batch_shape)})")

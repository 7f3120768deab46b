"""Shared fixtures and independent oracles for the core tests.

The oracles here deliberately do things the slow, obvious way: the basis from
its textbook formula (derivatives by autograd), the observation operator as a
dense block-diagonal matrix built element by element, Gaussian conditioning as
the dense joint Gaussian of weights and observations, and Eqs. 7-8 with
explicit solves. The library must never do any of that; the tests compare the
two.
"""

from __future__ import annotations

import os

import pytest
import torch
from hypothesis import HealthCheck, settings

import torchpromp as tp

# Default: few, derandomised examples, so the suite is fast on 2 cores and a CI run
# is reproducible. HYPOTHESIS_PROFILE=explore searches more, with fresh randomness.
settings.register_profile(
    "torchpromp",
    max_examples=20,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "explore",
    max_examples=500,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "torchpromp"))

F64 = torch.float64
#: the default recipe's q_home (datasets/wam_reach.toml), fixed here for the WAM tests
WAM_Q_HOME = torch.tensor([-0.57, 1.768, 0.816, 2.505, -2.314, 1.327, 0.0], dtype=F64)


# ---------------------------------------------------------------------- basis
def ref_phi(z: torch.Tensor, centers: torch.Tensor, width: float) -> torch.Tensor:
    """Textbook normalised Gaussian basis ``(*z, Nf)``: ``b_i / sum_j b_j``."""
    b = torch.exp(-((z.unsqueeze(-1) - centers) ** 2) / (2.0 * width))
    return b / b.sum(-1, keepdim=True)


def ref_dphi(z: torch.Tensor, centers: torch.Tensor, width: float) -> torch.Tensor:
    """``d phi / dz`` of :func:`ref_phi` by autograd ``(*z, Nf)``.

    Each ``phi(z_k)`` depends on ``z_k`` alone, so the Jacobian of
    ``sum_k phi(z_k)`` w.r.t. ``z`` holds every ``d phi(z_k) / d z_k``."""
    flat = z.detach().reshape(-1)
    jac = torch.autograd.functional.jacobian(lambda x: ref_phi(x, centers, width).sum(0), flat)
    return jac.mT.reshape(*z.shape, centers.numel())


# ----------------------------------------------------------- dense operators
def dense_rows(basis: tp.GaussianBasis, t: torch.Tensor, duration: float,
               observe: str = "position") -> torch.Tensor:
    """Oracle basis rows ``(T, R, Nf)`` per observation time (velocity: d/dt)."""
    z = t / duration
    c, h = basis.centers.to(t), float(basis.width)
    kinds = {"position": [0], "velocity": [1], "state": [0, 1]}[observe]
    rows = []
    for k in kinds:
        rows.append(ref_phi(z, c, h) if k == 0 else ref_dphi(z, c, h) / duration)
    return torch.stack(rows, dim=-2)


def dense_H(basis: tp.GaussianBasis, t: torch.Tensor, duration: float, n_dof: int,
            observe: str = "position", dofs=None) -> torch.Tensor:
    """Dense block-diagonal observation matrix ``(K * R * m, n)`` for times ``t (K,)``.

    Row order (via-point, row kind, DoF); column order DoF-major, like the library.
    """
    rows = dense_rows(basis, t, duration, observe)  # (K, R, Nf)
    n_k, n_r, nf = rows.shape
    dofs = list(range(n_dof)) if dofs is None else list(dofs)
    H = torch.zeros(n_k, n_r, len(dofs), n_dof * nf, dtype=t.dtype)
    for k in range(n_k):
        for r in range(n_r):
            for i, j in enumerate(dofs):
                H[k, r, i, j * nf:(j + 1) * nf] = rows[k, r]
    return H.reshape(n_k * n_r * len(dofs), n_dof * nf)


def block_diag(blocks: torch.Tensor) -> torch.Tensor:
    """``(K, m, m)`` -> ``(K m, K m)`` by explicit placement."""
    return torch.block_diag(*blocks.unbind(0))


# ------------------------------------------------------------- dense Gaussians
def dense_condition(mu: torch.Tensor, sigma: torch.Tensor, H: torch.Tensor, y: torch.Tensor,
                    R: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Condition ``w ~ N(mu, sigma)`` on ``y = H w + e``, ``e ~ N(0, R)``.

    Written as the conditional of the dense joint Gaussian of ``(w, y)``:
    ``mu_w + S_wy S_yy^-1 (y - mu_y)``, ``S_ww - S_wy S_yy^-1 S_yw``.
    """
    s_wy = sigma @ H.mT
    s_yy = H @ sigma @ H.mT
    if R is not None:
        s_yy = s_yy + R
    gain = torch.linalg.solve(s_yy, s_wy.mT).mT
    mean = mu + gain @ (y - H @ mu)
    cov = sigma - gain @ s_wy.mT
    return mean, 0.5 * (cov + cov.mT)


def eq78(mu1, s1, mu2, s2):
    """Paper Eqs. 7-8 literally, with dense solves against ``S = s1 + s2``."""
    s = s1 + s2
    mean = s2 @ torch.linalg.solve(s, mu1) + s1 @ torch.linalg.solve(s, mu2)
    cov = s1 @ torch.linalg.solve(s, s2)
    return mean, 0.5 * (cov + cov.mT)


def random_spd(n: int, gen: torch.Generator, dtype=F64, batch=(), floor: float = 0.1,
               scale: float = 1.0) -> torch.Tensor:
    a = torch.randn(*batch, n, n, generator=gen, dtype=F64)
    out = scale * (a @ a.mT / n + floor * torch.eye(n, dtype=F64))
    return out.to(dtype)


def smooth_prior_cov(basis: tp.GaussianBasis, n_dof: int, gen: torch.Generator,
                     dtype=F64) -> torch.Tensor:
    """A full-rank weight covariance with cross-DoF correlation."""
    return random_spd(n_dof * basis.n_basis, gen, dtype)


def random_promp(gen: torch.Generator, d: int = 3, nf: int = 6, duration: float = 2.0,
                 batch=(), noise: bool | float = False, dtype=F64,
                 margin: float = 0.05) -> tp.ProMP:
    """A random ProMP: ``d`` DoF, ``nf`` bases, a random SPD weight covariance per batch
    element, and observation noise (random SPD scaled by ``noise``; 1e-2 for True)."""
    basis = tp.GaussianBasis(nf, margin=margin)
    n = d * nf
    mean = torch.randn(*batch, n, generator=gen, dtype=F64).to(dtype)
    cov = random_spd(n, gen, dtype, batch=batch)
    scale = 1e-2 if noise is True else float(noise)
    noise_cov = random_spd(d, gen, dtype, scale=scale) if noise else None
    return tp.ProMP(mean, cov, basis, duration=duration, noise_cov=noise_cov)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


@pytest.fixture
def small_prior(gen):
    """``d=2``, ``Nf=5``, duration 2, with observation noise: (ProMP, basis)."""
    basis = tp.GaussianBasis(5)
    n = 10
    mean = torch.randn(n, generator=gen, dtype=F64)
    cov = random_spd(n, gen)
    noise = torch.tensor([[0.02, 0.005], [0.005, 0.01]], dtype=F64)
    return tp.ProMP(mean, cov, basis, duration=2.0, noise_cov=noise), basis


def assert_psd(a: torch.Tensor, rtol: float = 1e-10, scale: float | None = None) -> None:
    """Smallest eigenvalue >= ``-rtol * scale`` (default scale: the largest diagonal)."""
    a = 0.5 * (a + a.mT)
    lo = torch.linalg.eigvalsh(a).amin(-1)
    if scale is None:
        scale = a.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp_min(1e-300)
    assert bool((lo >= -rtol * scale).all()), f"smallest eigenvalue {lo.min().item():.3g}"


def load_run(out):
    """A generated run read back: its LeRobot dataset (lerobot's own reader, offline),
    the dataset's columns as numpy arrays, and the MCAP's solved trajectories."""
    import os

    import numpy as np

    os.environ["HF_HUB_OFFLINE"] = "1"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from torchpromp.io import read_recording

    ds = LeRobotDataset("torchpromp/generated", root=out / "lerobot")
    table = ds.hf_dataset.with_format("numpy")
    cols = {k: np.asarray(table[k]) for k in ("episode_index", "timestamp", "frame_index")}
    for k in ("observation.state", "observation.environment_state"):
        if k in table.column_names:
            cols[k] = np.stack(table[k])
    solved = [r for r in read_recording(out / "trajectories.mcap").trajectories
              if r.info["feasible"]]
    return ds, cols, solved

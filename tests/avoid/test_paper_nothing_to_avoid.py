"""Paper mode with nothing to avoid: zero obstacles keep every mean (CLEAR), an empty
batch gives an empty result, as trajectory mode does."""

import pytest
import torch

import torchpromp as tp


def _promp(n: int) -> tp.ProMP:
    g = torch.Generator().manual_seed(0)
    basis = tp.GaussianBasis(6)
    a = torch.randn(n, 12, 12, dtype=torch.float64, generator=g)
    return tp.ProMP(torch.randn(n, 12, dtype=torch.float64, generator=g),
                    a @ a.mT + 0.1 * torch.eye(12, dtype=torch.float64), basis, 1.0)


@pytest.mark.parametrize(("n", "n_obs"), [(3, 0), (0, 1), (0, 0)])
def test_paper_mode_with_nothing_to_avoid_is_the_mean_and_clear_like_trajectory_mode(n, n_obs):
    promp = _promp(n)
    obstacles = torch.zeros(n, n_obs, 2, dtype=torch.float64)
    paper = tp.avoid(promp, obstacles, 0.1, mode="paper")
    traj = tp.avoid(promp, obstacles, 0.1, mode="trajectory")
    assert paper.weights.shape == traj.weights.shape == (n, 12)
    assert torch.equal(paper.weights, promp.mean)
    assert n == 0 or paper.weights.data_ptr() != promp.mean.data_ptr()  # not the caller's
    assert paper.status_names() == traj.status_names() == ["CLEAR"] * n
    assert paper.feasible.all() and paper.closest_time.shape == (n, n_obs)
    for name in ("objective", "mahalanobis", "clearance"):
        assert torch.equal(getattr(paper, name), getattr(traj, name)), name

"""GaussianBasis: values, normalisation and analytic derivative against oracles."""

from __future__ import annotations

import pytest
import torch
from conftest import ref_dphi, ref_phi
from hypothesis import given
from hypothesis import strategies as st

import torchpromp as tp

F64 = torch.float64


@pytest.mark.parametrize("n_basis,margin", [(2, 0.0), (7, 0.0), (12, 0.1)])
def test_values_match_textbook_formula(n_basis, margin):
    basis = tp.GaussianBasis(n_basis, margin=margin)
    z = torch.linspace(0, 1, 33, dtype=F64)
    expected_c = torch.linspace(-margin, 1 + margin, n_basis, dtype=F64)
    torch.testing.assert_close(basis.centers, expected_c, rtol=0, atol=1e-15)
    spacing = (1 + 2 * margin) / (n_basis - 1)
    assert float(basis.width) == pytest.approx(0.5 * spacing**2, rel=1e-14)
    torch.testing.assert_close(basis(z), ref_phi(z, expected_c, 0.5 * spacing**2),
                               rtol=0, atol=1e-14)


def test_rows_are_normalised_and_derivative_rows_sum_to_zero():
    basis = tp.GaussianBasis(9, margin=0.05)
    z = torch.linspace(-0.2, 1.2, 57, dtype=F64)
    torch.testing.assert_close(basis(z).sum(-1), torch.ones(57, dtype=F64), rtol=0, atol=1e-14)
    torch.testing.assert_close(basis.derivative(z).sum(-1), torch.zeros(57, dtype=F64),
                               rtol=0, atol=1e-12)
    assert bool((basis(z) > 0).all())


def test_custom_centers_and_width_are_used():
    c = torch.tensor([0.0, 0.2, 0.7, 1.0], dtype=F64)
    basis = tp.GaussianBasis(4, width=0.03, centers=c)
    z = torch.rand(20, dtype=F64)
    torch.testing.assert_close(basis(z), ref_phi(z, c, 0.03), rtol=0, atol=1e-14)
    torch.testing.assert_close(basis.derivative(z), ref_dphi(z, c, 0.03), rtol=0, atol=1e-11)


def test_derivative_matches_autograd():
    basis = tp.GaussianBasis(8, width=0.01)
    z = torch.linspace(0, 1, 13, dtype=F64)
    expected = ref_dphi(z, basis.centers, float(basis.width))
    torch.testing.assert_close(basis.derivative(z), expected, rtol=0, atol=1e-11)
    # and autograd through the module itself agrees with the analytic derivative
    jac = torch.autograd.functional.jacobian(lambda x: basis(x).sum(0), z)  # (Nf, T)
    torch.testing.assert_close(basis.derivative(z), jac.mT, rtol=0, atol=1e-11)


def test_derivative_matches_central_differences():
    basis = tp.GaussianBasis(10)
    z = torch.linspace(0.01, 0.99, 21, dtype=F64)
    h = 1e-6
    fd = (basis(z + h) - basis(z - h)) / (2 * h)
    scale = basis.derivative(z).abs().max()
    torch.testing.assert_close(basis.derivative(z), fd, rtol=0, atol=1e-7 * scale)


def test_rows_stack_requested_orders():
    basis = tp.GaussianBasis(6)
    z = torch.rand(3, 4, dtype=F64)
    rows = basis.rows(z, (1, 0))
    assert rows.shape == (3, 4, 2, 6)
    torch.testing.assert_close(rows[..., 0, :], basis.derivative(z), rtol=0, atol=0)
    torch.testing.assert_close(rows[..., 1, :], basis(z), rtol=0, atol=0)
    with pytest.raises(ValueError, match="derivatives"):
        basis.rows(z, (2,))


def test_far_outside_the_centres_stays_finite_and_normalised():
    basis = tp.GaussianBasis(20)  # narrow kernels: exp underflows far away
    z = torch.tensor([-50.0, -3.0, 4.0, 80.0], dtype=F64)
    phi, dphi = basis(z), basis.derivative(z)
    assert bool(torch.isfinite(phi).all()) and bool(torch.isfinite(dphi).all())
    torch.testing.assert_close(phi.sum(-1), torch.ones(4, dtype=F64), rtol=0, atol=1e-12)


@given(shape=st.lists(st.integers(0, 4), min_size=0, max_size=3),
       n_basis=st.integers(2, 15))
def test_shapes_follow_the_phase(shape, n_basis):
    basis = tp.GaussianBasis(n_basis)
    z = torch.rand(tuple(shape), dtype=F64)
    assert basis(z).shape == (*shape, n_basis)
    assert basis.derivative(z).shape == (*shape, n_basis)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_follows_the_phase(dtype):
    basis = tp.GaussianBasis(6)  # float64 buffers
    z = torch.linspace(0, 1, 11, dtype=dtype)
    phi = basis(z)
    assert phi.dtype == dtype and basis.derivative(z).dtype == dtype
    ref = ref_phi(z.double(), basis.centers, float(basis.width))
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    torch.testing.assert_close(phi.double(), ref, rtol=0, atol=tol)


def test_state_dict_round_trip():
    a = tp.GaussianBasis(5, centers=torch.tensor([0.0, 0.1, 0.5, 0.8, 1.0]), width=0.02)
    b = tp.GaussianBasis(5)
    b.load_state_dict(a.state_dict())
    z = torch.rand(9, dtype=F64)
    torch.testing.assert_close(b(z), a(z), rtol=0, atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    basis = tp.GaussianBasis(7)
    z = torch.rand(17, dtype=F64)
    gpu = basis.to("cuda")(z.cuda())
    torch.testing.assert_close(gpu.cpu(), tp.GaussianBasis(7)(z), rtol=0, atol=1e-14)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(n_basis=1), "n_basis"),
        (dict(n_basis=3.0), "n_basis"),
        (dict(n_basis=4, width=0.0), "width"),
        (dict(n_basis=4, width=float("nan")), "width"),
        (dict(n_basis=4, width=-1.0), "width"),
        (dict(n_basis=3, centers=torch.zeros(4)), "centers"),
        (dict(n_basis=2, centers=torch.tensor([0.0, float("inf")])), "centers"),
    ],
)
def test_bad_arguments_raise_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tp.GaussianBasis(**kwargs)

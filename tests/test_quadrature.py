import numpy as np
import pytest

from solvers.sem.quadrature import (
    derivative_matrix,
    element_basis,
    gauss,
    gll,
    interpolation_matrix,
)


@pytest.mark.parametrize("N", [2, 4, 7, 12])
def test_gll_exact_to_degree_2N_minus_1(N):
    x, w = gll(N)
    assert x[0] == -1 and x[-1] == 1 and np.all(np.diff(x) > 0)
    for k in range(2 * N):
        exact = (1 - (-1) ** (k + 1)) / (k + 1)
        assert abs(np.sum(w * x**k) - exact) < 1e-13
    # and not exact for degree 2N
    assert abs(np.sum(w * x ** (2 * N)) - 2 / (2 * N + 1)) > 1e-8


@pytest.mark.parametrize("n", [1, 3, 8])
def test_gauss_exact_to_degree_2n_minus_1(n):
    x, w = gauss(n)
    for k in range(2 * n):
        assert abs(np.sum(w * x**k) - (1 - (-1) ** (k + 1)) / (k + 1)) < 1e-13


def test_derivative_and_interpolation_exact_on_polynomials():
    x, _ = gll(8)
    D = derivative_matrix(x)
    f = 3 * x**8 - x**3 + 2
    assert np.abs(D @ f - (24 * x**7 - 3 * x**2)).max() < 1e-11
    t = np.linspace(-1, 1, 17)
    assert np.abs(interpolation_matrix(x, t) @ f - (3 * t**8 - t**3 + 2)).max() < 1e-12


def test_element_basis_gauss_derivative():
    b = element_basis(6)
    f = b["z"] ** 5
    assert np.abs(b["Dg"] @ f - 5 * b["zg"] ** 4).max() < 1e-12


def test_bad_order_rejected():
    with pytest.raises(ValueError, match="N=1"):
        element_basis(1)

"""Gauss-Lobatto-Legendre (GLL) and Gauss-Legendre quadrature on [-1, 1], with the 1D
Lagrange derivative and interpolation matrices used by every spectral-element operator.

Conventions: an element of order ``N`` carries ``N + 1`` GLL points (velocity) and ``N - 1``
Gauss points (pressure, PN-PN-2).
"""

from __future__ import annotations

from functools import cache

import numpy as np
from numpy.polynomial import legendre

__all__ = ["barycentric_weights", "check_order", "derivative_matrix", "element_basis", "gauss",
           "gll", "interpolation_matrix"]


def check_order(N: int, minimum: int = 2, name: str = "N", what: str = "polynomial order"
                ) -> int:
    """``N`` as an int, or ValueError naming ``name`` unless it is an integer >= ``minimum``."""
    try:
        ok = int(N) == N and N >= minimum
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError(f"{name}={N!r}: {what} must be an integer >= {minimum}")
    return int(N)


@cache
def _gll(N: int) -> tuple[np.ndarray, np.ndarray]:
    # Interior GLL points are the roots of P'_N; Newton on the Chebyshev-Gauss-Lobatto guess.
    x = -np.cos(np.pi * np.arange(N + 1) / N)
    cN = np.zeros(N + 1)
    cN[N] = 1.0
    dcN = legendre.legder(cN)
    d2cN = legendre.legder(dcN)
    for _ in range(100):
        xi = x[1:-1]
        dx = legendre.legval(xi, dcN) / legendre.legval(xi, d2cN)
        x[1:-1] = xi - dx
        if np.max(np.abs(dx), initial=0.0) < 1e-15:
            break
    x[0], x[-1] = -1.0, 1.0
    PN = legendre.legval(x, cN)
    w = 2.0 / (N * (N + 1) * PN**2)
    x.setflags(write=False)
    w.setflags(write=False)
    return x, w


def gll(N: int) -> tuple[np.ndarray, np.ndarray]:
    """GLL points and weights of order ``N`` (``N + 1`` points, exact for degree ``2N - 1``)."""
    return _gll(check_order(N, 1))


def gauss(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre points and weights, ``n`` points (exact for degree ``2n - 1``)."""
    x, w = legendre.leggauss(check_order(n, 1, "n", "number of Gauss points"))
    return x, w


def barycentric_weights(x: np.ndarray) -> np.ndarray:
    """Barycentric weights of the Lagrange basis on the nodes ``x``."""
    x = np.asarray(x, dtype=float)
    diff = x[:, None] - x[None, :]
    np.fill_diagonal(diff, 1.0)
    return 1.0 / np.prod(diff, axis=1)


def derivative_matrix(x: np.ndarray) -> np.ndarray:
    """``D[i, j] = l_j'(x_i)`` for the Lagrange basis on the nodes ``x``."""
    x = np.asarray(x, dtype=float)
    lam = barycentric_weights(x)
    diff = x[:, None] - x[None, :]
    np.fill_diagonal(diff, 1.0)
    D = (lam[None, :] / lam[:, None]) / diff
    np.fill_diagonal(D, 0.0)
    np.fill_diagonal(D, -D.sum(axis=1))  # rows of D annihilate constants
    return D


def interpolation_matrix(x_from: np.ndarray, x_to: np.ndarray) -> np.ndarray:
    """``I[i, j] = l_j(x_to[i])`` for the Lagrange basis on ``x_from``."""
    x_from = np.asarray(x_from, dtype=float)
    x_to = np.atleast_1d(np.asarray(x_to, dtype=float))
    lam = barycentric_weights(x_from)
    diff = x_to[:, None] - x_from[None, :]
    exact = np.isclose(diff, 0.0, rtol=0.0, atol=1e-14)
    diff[exact] = 1.0
    terms = lam[None, :] / diff
    I = terms / terms.sum(axis=1, keepdims=True)
    rows = np.any(exact, axis=1)
    I[rows] = exact[rows].astype(float)
    return I


@cache
def element_basis(N: int) -> dict[str, np.ndarray]:
    """Reference-element data for order ``N`` (cached): GLL ``z, w``, Gauss ``zg, wg``,
    derivative ``D`` on GLL, interpolation GLL->Gauss ``Ig`` and derivative GLL->Gauss ``Dg``."""
    N = check_order(N, 2)
    z, w = gll(N)
    zg, wg = gauss(N - 1)
    D = derivative_matrix(z)
    Ig = interpolation_matrix(z, zg)
    out = {"z": z, "w": w, "zg": zg, "wg": wg, "D": D, "Ig": Ig, "Dg": Ig @ D}
    for v in out.values():
        v.setflags(write=False)
    return out

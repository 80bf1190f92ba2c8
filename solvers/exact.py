"""Exact solutions used for verification (units: um, s; rho = 1)."""

from __future__ import annotations

import numpy as np

__all__ = ["ManufacturedStokes", "poiseuille_duct", "poiseuille_duct_flux", "poiseuille_slit",
           "taylor_green"]


def poiseuille_slit(y: np.ndarray, G: float, nu: float, h: float) -> np.ndarray:
    """u1 between walls at x2 = +-h driven by the body force G (um/s^2)."""
    return G / (2 * nu) * (h**2 - np.asarray(y) ** 2)


def _duct_series(y, z, a, b, terms):
    # Fourier series in x2 (half-width a), cosh in x3 (half-width b); the terms decay as
    # exp(-n pi (b - |z|) / (2a)) / n^3, so the series is cheap away from the x3 walls
    u = (a**2 - y**2) / 2
    zb = np.abs(z)
    for k in range(terms):
        n = 2 * k + 1
        beta = n * np.pi / (2 * a)
        ratio = np.exp(beta * (zb - b)) * (1 + np.exp(-2 * beta * zb)) / (1 + np.exp(-2 * beta * b))
        u -= (16 * a**2 / np.pi**3) * (-1) ** k / n**3 * ratio * np.cos(beta * y)
    return u


def poiseuille_duct(y: np.ndarray, z: np.ndarray, G: float, nu: float, a: float, b: float,
                    terms: int = 4000) -> np.ndarray:
    """u1 in the duct |x2| < a, |x3| < b driven by the body force G (um/s^2): nu lap u1 = -G,
    u1 = 0 on the walls. At each point the series (in x2 or in x3) whose terms decay faster there
    is summed (``terms`` odd modes); the truncation error is below 1e-9 of the peak velocity at
    points farther than 1e-3 a from a corner."""
    y, z = np.broadcast_arrays(np.asarray(y, float), np.asarray(z, float))
    u = np.empty(y.shape)
    use_y = (b - np.abs(z)) / a >= (a - np.abs(y)) / b
    u[use_y] = _duct_series(y[use_y], z[use_y], a, b, terms)
    u[~use_y] = _duct_series(z[~use_y], y[~use_y], b, a, terms)
    return G / nu * u


def poiseuille_duct_flux(G: float, nu: float, a: float, b: float, terms: int = 200) -> float:
    """Q through the duct of half-widths a (x2), b (x3)."""
    n = 2 * np.arange(terms) + 1
    s = np.sum(np.tanh(n * np.pi * b / (2 * a)) / n**5)
    return float(4 * G * a**3 * b / (3 * nu) * (1 - 192 * a / (np.pi**5 * b) * s))


def taylor_green(x, y, z, t: float, nu: float):
    """2D Taylor-Green vortex (exact Navier-Stokes solution on a 2 pi periodic box):
    returns (u, p) with u of shape (3, ...)."""
    F = np.exp(-2 * nu * t)
    u = np.stack([np.sin(x) * np.cos(y) * F, -np.cos(x) * np.sin(y) * F, 0 * z])
    p = 0.25 * (np.cos(2 * x) + np.cos(2 * y)) * F**2
    return u, p


class ManufacturedStokes:
    """A smooth 3D divergence-free field with no-slip walls at x2 = +-1, periodic (2 pi) in x1 and
    x3, with w(y) = (1 - y^2)^2:

        u1 = w' sin x cos z,  u2 = -1.5 w cos x cos z,  u3 = 0.5 w' cos x sin z,
        p = cos x sin y cos z,  f = -nu lap u + grad p  (steady Stokes forcing).
    """

    def __init__(self, nu: float = 1.0) -> None:
        self.nu = nu

    @staticmethod
    def _w(y):
        return (1 - y**2) ** 2, -4 * y * (1 - y**2), -4 + 12 * y**2, 24 * y

    def velocity(self, x, y, z):
        w, w1, _, _ = self._w(y)
        return np.stack([w1 * np.sin(x) * np.cos(z), -1.5 * w * np.cos(x) * np.cos(z),
                         0.5 * w1 * np.cos(x) * np.sin(z)])

    def pressure(self, x, y, z):
        return np.cos(x) * np.sin(y) * np.cos(z)

    def forcing(self, x, y, z):
        w, w1, w2, w3 = self._w(y)
        nu = self.nu
        lap_u1 = (w3 - 2 * w1) * np.sin(x) * np.cos(z)
        lap_u2 = -1.5 * (w2 - 2 * w) * np.cos(x) * np.cos(z)
        lap_u3 = 0.5 * (w3 - 2 * w1) * np.cos(x) * np.sin(z)
        px = -np.sin(x) * np.sin(y) * np.cos(z)
        py = np.cos(x) * np.cos(y) * np.cos(z)
        pz = -np.cos(x) * np.sin(y) * np.sin(z)
        return np.stack([-nu * lap_u1 + px, -nu * lap_u2 + py, -nu * lap_u3 + pz])

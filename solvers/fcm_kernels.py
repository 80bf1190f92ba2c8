"""numba kernels of the Force-Coupling Method: 1D Gaussian envelopes (with periodic images)
and their derivatives at the quadrature nodes. Compiled once and cached on disk."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, fastmath=False)
def gaussian_1d(x: np.ndarray, centers: np.ndarray, sigma: np.ndarray, period: float,
                images: int) -> tuple[np.ndarray, np.ndarray]:
    """g[i, n] = sum_k (2 pi s^2)^(-1/2) exp(-(x_i - c_n - k L)^2 / (2 s^2)) over the images
    k = -images..images (period L; images = 0 when not periodic), and dg/dx. Terms below
    exp(-0.5 * 8^2) (eight sigma) are skipped: their relative size is 1.3e-14."""
    nx, npart = x.shape[0], centers.shape[0]
    g = np.zeros((nx, npart))
    dg = np.zeros((nx, npart))
    for n in range(npart):
        s = sigma[n]
        inv2s2 = 0.5 / (s * s)
        norm = 1.0 / math.sqrt(2.0 * math.pi * s * s)
        cut = 8.0 * s
        for k in range(-images, images + 1):
            c = centers[n] + k * period
            for i in range(nx):
                d = x[i] - c
                if abs(d) < cut:
                    e = norm * math.exp(-d * d * inv2s2)
                    g[i, n] += e
                    dg[i, n] -= d / (s * s) * e
    return g, dg

"""numba kernels of the spectral-element operators (compiled once, cached on disk)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def advection(ul: np.ndarray, D: np.ndarray, gxr: np.ndarray, gyr: np.ndarray,
              gxs: np.ndarray, gys: np.ndarray, dtdz: np.ndarray
              ) -> tuple[np.ndarray, float]:
    """(u . grad) u at the GLL points of every element, and max(|u.grad r| + |u.grad s| +
    |u.grad t|) for the CFL number. ``ul``: (3, E2, n1, n1, Kz, n1); metric (E2, n1, n1) with
    d/dx1 = gxr d_r + gxs d_s, d/dx2 = gyr d_r + gys d_s; dtdz (Kz,)."""
    _, E, n1, _, K, _ = ul.shape
    adv = np.empty_like(ul)
    smax = 0.0
    for e in range(E):
        for k in range(K):
            for a in range(n1):
                for b in range(n1):
                    Gxr, Gyr, Gxs, Gys = gxr[e, a, b], gyr[e, a, b], gxs[e, a, b], gys[e, a, b]
                    for c in range(n1):
                        u0 = ul[0, e, a, b, k, c]
                        u1 = ul[1, e, a, b, k, c]
                        u2 = ul[2, e, a, b, k, c]
                        Ur = u0 * Gxr + u1 * Gyr
                        Us = u0 * Gxs + u1 * Gys
                        Ut = u2 * dtdz[k]
                        s = abs(Ur) + abs(Us) + abs(Ut)
                        if s > smax:
                            smax = s
                        for i in range(3):
                            dr = 0.0
                            ds = 0.0
                            dt = 0.0
                            for m in range(n1):
                                dr += D[a, m] * ul[i, e, m, b, k, c]
                                ds += D[b, m] * ul[i, e, a, m, k, c]
                                dt += D[c, m] * ul[i, e, a, b, k, m]
                            adv[i, e, a, b, k, c] = Ur * dr + Us * ds + Ut * dt
    return adv, smax

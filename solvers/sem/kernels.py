"""numba kernels of the spectral-element operators (compiled once, cached on disk)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True)
def _advection_into(ul: np.ndarray, D: np.ndarray, gxr: np.ndarray, gyr: np.ndarray,
                    gxs: np.ndarray, gys: np.ndarray, dtdz: np.ndarray, adv: np.ndarray
                    ) -> float:
    """(u . grad) u of one field into ``adv``; returns the largest reference-space speed."""
    _, E, n1, _, K, _ = ul.shape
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
    return smax


@njit(cache=True)
def advection(ul: np.ndarray, D: np.ndarray, gxr: np.ndarray, gyr: np.ndarray,
              gxs: np.ndarray, gys: np.ndarray, dtdz: np.ndarray
              ) -> tuple[np.ndarray, float]:
    """(u . grad) u at the GLL points of every element, and max(|u.grad r| + |u.grad s| +
    |u.grad t|) for the CFL number. ``ul``: (3, E2, n1, n1, Kz, n1); metric (E2, n1, n1) with
    d/dx1 = gxr d_r + gxs d_s, d/dx2 = gyr d_r + gys d_s; dtdz (Kz,)."""
    adv = np.empty_like(ul)
    smax = _advection_into(ul, D, gxr, gyr, gxs, gys, dtdz, adv)
    return adv, smax


@njit(cache=True, parallel=True)
def advection_batch(ul: np.ndarray, D: np.ndarray, gxr: np.ndarray, gyr: np.ndarray,
                    gxs: np.ndarray, gys: np.ndarray, dtdz: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``advection`` of a batch of fields ``ul`` (B, 3, E2, n1, n1, Kz, n1), in parallel over
    the batch: (B, 3, ...) and the largest reference-space speed of each field (B,)."""
    nb = ul.shape[0]
    adv = np.empty_like(ul)
    smax = np.empty(nb)
    for i in prange(nb):
        smax[i] = _advection_into(ul[i], D, gxr, gyr, gxs, gys, dtdz, adv[i])
    return adv, smax


@njit(cache=True)
def gather_rows(f: np.ndarray, index: np.ndarray) -> np.ndarray:
    """out[m, i, :] = f[m, index[i], :], zero where index[i] < 0 (a wall node):
    free-node values (m, n, c) to element nodes (m, len(index), c)."""
    nm, _, nc = f.shape
    out = np.zeros((nm, index.shape[0], nc))
    for m in range(nm):
        for i in range(index.shape[0]):
            j = index[i]
            if j >= 0:
                for c in range(nc):
                    out[m, i, c] = f[m, j, c]
    return out


@njit(cache=True)
def scatter_add_rows(f: np.ndarray, index: np.ndarray, n: int) -> np.ndarray:
    """out[m, index[i], :] += f[m, i, :] over i in increasing order, skipping index < 0:
    element-node values (m, len(index), c) summed onto the free nodes (m, n, c)."""
    nm, nl, nc = f.shape
    out = np.zeros((nm, n, nc))
    for m in range(nm):
        for i in range(nl):
            j = index[i]
            if j >= 0:
                for c in range(nc):
                    out[m, j, c] += f[m, i, c]
    return out

"""numba kernels of the spectral-element operators (compiled once, cached on disk)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["bdf_rhs", "convective_load", "gather_rows", "kron3_apply", "projected",
           "scatter_add_rows", "step_kernels"]


@njit(cache=True, nogil=True)
def _convective_load_into(u: np.ndarray, l2f2: np.ndarray, lz2f: np.ndarray, D: np.ndarray,
                          gxr: np.ndarray, gyr: np.ndarray, gxs: np.ndarray, gys: np.ndarray,
                          dtdz: np.ndarray, mass: np.ndarray, out: np.ndarray) -> float:
    """-(assembled (u . grad) u) of one free-node field u (3, n2, nz) into ``out`` (same
    shape); returns the largest reference-space speed. Element by element: the element's
    nodes are gathered from the free nodes (zero on walls), the three reference derivatives
    formed with unit-stride inner loops, the convection term weighted by the element
    quadrature and summed back onto the free nodes, with no element-sized intermediate."""
    E, n1 = gxr.shape[0], gxr.shape[1]
    K = dtdz.shape[0]
    U = np.empty((3, n1, n1, n1))
    dr = np.empty((3, n1, n1, n1))
    ds = np.empty((3, n1, n1, n1))
    dt = np.empty((3, n1, n1, n1))
    out[:] = 0.0
    smax = 0.0
    for e in range(E):
        for k in range(K):
            for a in range(n1):
                for b in range(n1):
                    j = l2f2[(e * n1 + a) * n1 + b]
                    for c in range(n1):
                        z = lz2f[k * n1 + c]
                        for i in range(3):
                            U[i, a, b, c] = u[i, j, z] if (j >= 0 and z >= 0) else 0.0
            dr[:] = 0.0
            ds[:] = 0.0
            for i in range(3):
                for a in range(n1):
                    for m in range(n1):
                        Dam = D[a, m]
                        for b in range(n1):
                            for c in range(n1):
                                dr[i, a, b, c] += Dam * U[i, m, b, c]
                    for b in range(n1):
                        for m in range(n1):
                            Dbm = D[b, m]
                            for c in range(n1):
                                ds[i, a, b, c] += Dbm * U[i, a, m, c]
                        for c in range(n1):
                            acc = 0.0
                            for m in range(n1):
                                acc += D[c, m] * U[i, a, b, m]
                            dt[i, a, b, c] = acc
            tz = dtdz[k]
            for a in range(n1):
                for b in range(n1):
                    Gxr, Gyr, Gxs, Gys = gxr[e, a, b], gyr[e, a, b], gxs[e, a, b], gys[e, a, b]
                    j = l2f2[(e * n1 + a) * n1 + b]
                    for c in range(n1):
                        u0 = U[0, a, b, c]
                        u1 = U[1, a, b, c]
                        Ur = u0 * Gxr + u1 * Gyr
                        Us = u0 * Gxs + u1 * Gys
                        Ut = U[2, a, b, c] * tz
                        s = abs(Ur) + abs(Us) + abs(Ut)
                        if s > smax:
                            smax = s
                        z = lz2f[k * n1 + c]
                        if j >= 0 and z >= 0:
                            w = mass[e, a, b, k, c]
                            for i in range(3):
                                out[i, j, z] -= (Ur * dr[i, a, b, c] + Us * ds[i, a, b, c]
                                                 + Ut * dt[i, a, b, c]) * w
    return smax


@njit(cache=True, nogil=True)
def convective_load(u: np.ndarray, l2f2: np.ndarray, lz2f: np.ndarray, D: np.ndarray,
                    gxr: np.ndarray, gyr: np.ndarray, gxs: np.ndarray, gys: np.ndarray,
                    dtdz: np.ndarray, mass: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The assembled convective load -(u . grad) u of a stack of free-node fields u
    (B, 3, n2, nz), and the largest reference-space speed |u.grad r| + |u.grad s| +
    |u.grad t| of each field (B,) for the CFL number. Metric (E2, n1, n1) with
    d/dx1 = gxr d_r + gxs d_s, d/dx2 = gyr d_r + gys d_s; dtdz (Kz,); ``mass`` the element
    quadrature weights (E2, n1, n1, Kz, n1); l2f2, lz2f: element node -> free node (-1 on
    walls) in x1-x2 and x3. The fields run one after another (each in cache)."""
    nb = u.shape[0]
    out = np.empty_like(u)
    smax = np.empty(nb)
    for f in range(nb):
        smax[f] = _convective_load_into(u[f], l2f2, lz2f, D, gxr, gyr, gxs, gys, dtdz, mass,
                                        out[f])
    return out, smax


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


@njit(cache=True, nogil=True)
def bdf_rhs(F: np.ndarray, B: np.ndarray, u: np.ndarray, u_prev: np.ndarray, Nc: np.ndarray,
            N_prev: np.ndarray, gp: np.ndarray, b1: np.ndarray, b2: np.ndarray, h: np.ndarray,
            e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """The right-hand side of a BDF/EXT step of a stack of flows (nb, 3, n2, nz), in one
    pass: F + B (b1 u + b2 u_prev) / h + (e1 Nc + e2 N_prev) + gp, with the coefficients per
    flow (nb,) and the mass B (n2, nz); each entry computed in the order of the separate
    array operations it replaces (the same numbers to the last bit)."""
    nb, nc, n2, nz = u.shape
    out = np.empty((nb, nc, n2, nz))
    for f in range(nb):
        c1, c2, hf, d1, d2 = b1[f], b2[f], h[f], e1[f], e2[f]
        for c in range(nc):
            for i in range(n2):
                for j in range(nz):
                    r = F[f, c, i, j] + B[i, j] * ((c1 * u[f, c, i, j] + c2 * u_prev[f, c, i, j])
                                                   / hf)
                    r = r + (d1 * Nc[f, c, i, j] + d2 * N_prev[f, c, i, j])
                    out[f, c, i, j] = r + gp[f, c, i, j]
    return out


@njit(cache=True, nogil=True)
def projected(u_star: np.ndarray, gdp: np.ndarray, h2: np.ndarray, B: np.ndarray,
              gp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The end of a projection step of a stack of flows (nb, 3, n2, nz), in one pass: the
    velocity u* + D^T dp / (h2 B) and the pressure load gp + D^T dp (h2 per flow (nb,), the
    mass B (n2, nz)), in the order of the array operations they replace."""
    nb, nc, n2, nz = u_star.shape
    u = np.empty((nb, nc, n2, nz))
    g = np.empty((nb, nc, n2, nz))
    for f in range(nb):
        for c in range(nc):
            for i in range(n2):
                for j in range(nz):
                    d = gdp[f, c, i, j]
                    u[f, c, i, j] = u_star[f, c, i, j] + d / (h2[f] * B[i, j])
                    g[f, c, i, j] = gp[f, c, i, j] + d
    return u, g


def step_kernels(x):
    """The module of the fused step kernels (``bdf_rhs``, ``projected``) for arrays like
    ``x``: this one (numba) for numpy arrays, ``kernels_torch`` for tensors."""
    if isinstance(x, np.ndarray):
        import sys

        return sys.modules[__name__]
    from . import kernels_torch

    return kernels_torch


def kron3_apply(F, Ax, Ay, Az):
    """sum_ijk F[m, i, j, k] Ax[i, a] Ay[j, b] Az[k, c] of a stack F (m, nx, ny, nz) by three
    matrix products: the x3 factor as one product over the whole stack, the x2 factor per
    field, the x1 factor per field (measured fastest on stacks of 1 to 96 fields of the pump
    meshes); a tensor by ``kernels_torch.kron3_apply``."""
    if not isinstance(F, np.ndarray):
        from .kernels_torch import kron3_apply as torch_form

        return torch_form(F, Ax, Ay, Az)
    m, nx, ny, nz = F.shape
    a, b, c = Ax.shape[1], Ay.shape[1], Az.shape[1]
    G = (F.reshape(-1, nz) @ Az).reshape(m, nx, ny, c)
    H = np.empty((m, nx, b, c))
    AyT = Ay.T
    for f in range(m):
        np.matmul(AyT, G[f], out=H[f])
    return (Ax.T @ H.reshape(m, nx, -1)).reshape(m, a, b, c)

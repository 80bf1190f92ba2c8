"""numba kernels of the spectral-element operators (compiled once, cached on disk)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["CONVECTION_BLOCK", "KRON_MAX_ENTRIES", "Kron3", "bdf_rhs", "convective_load",
           "gather_rows", "kron3_apply", "projected", "scatter_add_rows", "step_kernels"]


# elements per block of the convection kernel: its four work arrays (4 x 48 kB at N = 4) stay
# in the L2 cache, and an allocation of that size does not go to mmap (page faults at every
# call, which made an all-elements layout slower under load); the fastest of 4-16 measured on
# the case-II mesh (72 elements, N = 4)
CONVECTION_BLOCK = 16


@njit(cache=True, nogil=True)
def _convective_load_into(u: np.ndarray, l2f2: np.ndarray, lz2f: np.ndarray, D: np.ndarray,
                          gxr: np.ndarray, gyr: np.ndarray, gxs: np.ndarray, gys: np.ndarray,
                          dtdz: np.ndarray, mass: np.ndarray, out: np.ndarray,
                          eb: int) -> float:
    """-(assembled (u . grad) u) of one free-node field u (3, n2, nz) into ``out`` (same
    shape); returns the largest reference-space speed. Elements go in blocks of ``eb``: the
    block's nodes are gathered from the free nodes (zero on walls) into a layout with the
    element and the component innermost, (n1, n1, n1, eb, 3), so that each of the three
    reference derivatives is a sum of long unit-stride vector updates (not loops of n1 = 5
    trips); the convection term is weighted by the element quadrature and summed back onto
    the free nodes element by element, in the order of an element-by-element loop (the
    same numbers to the last bit)."""
    E2, n1 = gxr.shape[0], gxr.shape[1]
    K = dtdz.shape[0]
    E = E2 * K
    U = np.empty((n1, n1, n1, eb, 3))
    dr = np.empty((n1, n1, n1, eb, 3))
    ds = np.empty((n1, n1, n1, eb, 3))
    dt = np.empty((n1, n1, n1, eb, 3))
    L, M, P = n1 * n1 * eb * 3, n1 * eb * 3, eb * 3
    U_r, dr_r = U.reshape(n1, L), dr.reshape(n1, L)  # d/dr: along the first axis
    U_s, ds_s = U.reshape(n1, n1, M), ds.reshape(n1, n1, M)  # d/ds: the second
    U_t, dt_t = U.reshape(n1, n1, n1, P), dt.reshape(n1, n1, n1, P)  # d/dt: the third
    out[:] = 0.0
    smax = 0.0
    for e0 in range(0, E, eb):
        ne = min(eb, E - e0)
        U[:] = 0.0
        for q in range(ne):
            e, k = (e0 + q) // K, (e0 + q) % K
            for a in range(n1):
                for b in range(n1):
                    j = l2f2[(e * n1 + a) * n1 + b]
                    if j < 0:
                        continue
                    for c in range(n1):
                        z = lz2f[k * n1 + c]
                        if z >= 0:
                            for i in range(3):
                                U[a, b, c, q, i] = u[i, j, z]
        dr[:] = 0.0
        ds[:] = 0.0
        dt[:] = 0.0
        for a in range(n1):
            for m in range(n1):
                Dam = D[a, m]
                for r in range(L):
                    dr_r[a, r] += Dam * U_r[m, r]
        for a in range(n1):
            for b in range(n1):
                for m in range(n1):
                    Dbm = D[b, m]
                    for r in range(M):
                        ds_s[a, b, r] += Dbm * U_s[a, m, r]
        for a in range(n1):
            for b in range(n1):
                for c in range(n1):
                    for m in range(n1):
                        Dcm = D[c, m]
                        for r in range(P):
                            dt_t[a, b, c, r] += Dcm * U_t[a, b, m, r]
        for q in range(ne):
            e, k = (e0 + q) // K, (e0 + q) % K
            tz = dtdz[k]
            for a in range(n1):
                for b in range(n1):
                    Gxr, Gyr, Gxs, Gys = gxr[e, a, b], gyr[e, a, b], gxs[e, a, b], gys[e, a, b]
                    j = l2f2[(e * n1 + a) * n1 + b]
                    for c in range(n1):
                        u0 = U[a, b, c, q, 0]
                        u1 = U[a, b, c, q, 1]
                        Ur = u0 * Gxr + u1 * Gyr
                        Us = u0 * Gxs + u1 * Gys
                        Ut = U[a, b, c, q, 2] * tz
                        s = abs(Ur) + abs(Us) + abs(Ut)
                        if s > smax:
                            smax = s
                        z = lz2f[k * n1 + c]
                        if j >= 0 and z >= 0:
                            w = mass[e, a, b, k, c]
                            for i in range(3):
                                out[i, j, z] -= (Ur * dr[a, b, c, q, i] + Us * ds[a, b, c, q, i]
                                                 + Ut * dt[a, b, c, q, i]) * w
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
                                        out[f], CONVECTION_BLOCK)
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


# the largest Kronecker matrix of the x2-x3 factors ``Kron3`` forms (entries; 128 kB): its
# product costs (ny nz) / (ny + nz) times the arithmetic of the two separate factors, which
# the fewer, larger calls repay on the pump meshes' small cross-sections (77 velocity nodes:
# 4158-5929 entries), not on large ones (a 47 x 31 cross-section: 2.1 M entries, 17 MB, and
# 19x the arithmetic)
KRON_MAX_ENTRIES = 1 << 14


class Kron3:
    """The tensor-product operator F -> sum_ijk F[m, i, j, k] Ax[i, a] Ay[j, b] Az[k, c] of a
    stack F (m, nx, ny, nz). Where the x2-x3 factors' Kronecker matrix ``Kyz`` (ny nz, b c)
    has at most ``KRON_MAX_ENTRIES`` entries it is formed once, and a call is two matrix
    products, (m nx, ny nz) @ Kyz and Ax^T from the left, instead of three of which the
    middle one runs as m nx small products: more arithmetic, less time (on the pump meshes,
    N = 4, 15 % to 30 % faster per call at B = 1); larger ones apply the three factors
    (``kron3_apply``). The same forms on numpy and torch (the matrices are converted with
    the object that holds this one, ``BACKEND_ATTRIBUTES``)."""

    BACKEND_ATTRIBUTES = ("Ax", "Ay", "Az", "AxT", "Kyz")

    def __init__(self, Ax: np.ndarray, Ay: np.ndarray, Az: np.ndarray) -> None:
        self.Ax, self.Ay, self.Az = Ax, Ay, Az
        self.shape_out = (Ax.shape[1], Ay.shape[1], Az.shape[1])
        small = Ay.shape[0] * Az.shape[0] * Ay.shape[1] * Az.shape[1] <= KRON_MAX_ENTRIES
        self.AxT = np.ascontiguousarray(np.asarray(Ax).T) if small else None
        self.Kyz = np.kron(Ay, Az) if small else None

    def __call__(self, F):
        if self.Kyz is None:
            return kron3_apply(F, self.Ax, self.Ay, self.Az)
        m, nx = F.shape[0], F.shape[1]
        T = F.reshape(m * nx, -1) @ self.Kyz
        return (self.AxT @ T.reshape(m, nx, -1)).reshape(m, *self.shape_out)

"""numba kernels of the Force-Coupling Method (compiled once, cached on disk): 1D Gaussian
envelopes with periodic images and their derivatives at the quadrature nodes, the weighted
envelope factors of all particles, and the short-range particle forces (traps, particle-particle
and particle-wall contact: the implementation of the laws stated in ``solvers.fcm.forces``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..sem.geometry import wall_distance

__all__ = ["envelope_factors_unique", "gaussian_1d", "minimum_image", "pair_contact",
           "pair_distances", "plane_wall_distance", "trap_and_contact", "trap_and_contact_batch",
           "wall_distances"]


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


@njit(cache=True)
def _g1(d: float, s: float) -> float:
    return math.exp(-0.5 * d * d / (s * s)) / math.sqrt(2.0 * math.pi * s * s)


@njit(cache=True)
def _line_factors(x: np.ndarray, c: float, s1: float, s2: float, L: float, images: int,
                  out: np.ndarray) -> None:
    # out[:, 0] = g1(x), out[:, 1] = g2(x), out[:, 2] = g2'(x) with periodic images
    for i in range(x.shape[0]):
        g1 = 0.0
        g2 = 0.0
        dg2 = 0.0
        for k in range(-images, images + 1):
            d = x[i] - c - k * L
            if abs(d) < 8.0 * s1:
                g1 += _g1(d, s1)
            if abs(d) < 8.0 * s2:
                e = _g1(d, s2)
                g2 += e
                dg2 -= d / (s2 * s2) * e
        out[i, 0] = g1
        out[i, 1] = g2
        out[i, 2] = dg2


@njit(cache=True)
def envelope_factors_unique(ux: np.ndarray, ix: np.ndarray, uy: np.ndarray, iy: np.ndarray,
                            w2: np.ndarray, z: np.ndarray, wz: np.ndarray, Y: np.ndarray,
                            s1: np.ndarray, s2: np.ndarray, period: np.ndarray,
                            images: np.ndarray, l2f: np.ndarray, n2: int, lz2f: np.ndarray,
                            nz: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted envelope factors of all particles in one pass, the 1D Gaussians evaluated on
    the distinct node coordinates only (``x = ux[ix]``, ``y = uy[iy]``: on structured meshes a
    few dozen values per direction):

    plane (n2, 4 Np): w2 * [g1(x) g1(y), g2'(x) g2(y), g2(x) g2'(y), g2(x) g2(y)]
    line  (4 Np, nz):  wz * [g1(z), g2(z), g2(z), g2'(z)]  (rows; the layout of the products
    in ``FCM.spread``: column block j of plane pairs with row block j of line)
    (g1, g2: 1D Gaussians of widths sigma1, sigma2 with periodic images; ' = d/dx), already
    assembled onto the free nodes: element node i adds to free node l2f[i] (skipped if < 0)."""
    npart = Y.shape[0]
    nx, nl = ix.shape[0], z.shape[0]
    plane = np.zeros((n2, 4 * npart))
    line = np.zeros((4 * npart, nz))
    fx = np.empty((ux.shape[0], 3))
    fy = np.empty((uy.shape[0], 3))
    fz = np.empty((nl, 3))
    for n in range(npart):
        _line_factors(ux, Y[n, 0], s1[n], s2[n], period[0], images[0], fx)
        _line_factors(uy, Y[n, 1], s1[n], s2[n], period[1], images[1], fy)
        _line_factors(z, Y[n, 2], s1[n], s2[n], period[2], images[2], fz)
        for i in range(nx):
            g = l2f[i]
            if g < 0:
                continue
            a, b = ix[i], iy[i]
            wi = w2[i]
            plane[g, n] += wi * fx[a, 0] * fy[b, 0]
            plane[g, npart + n] += wi * fx[a, 2] * fy[b, 1]
            plane[g, 2 * npart + n] += wi * fx[a, 1] * fy[b, 2]
            plane[g, 3 * npart + n] += wi * fx[a, 1] * fy[b, 1]
        for i in range(nl):
            g = lz2f[i]
            if g < 0:
                continue
            line[n, g] += wz[i] * fz[i, 0]
            line[npart + n, g] += wz[i] * fz[i, 1]
            line[2 * npart + n, g] += wz[i] * fz[i, 1]
            line[3 * npart + n, g] += wz[i] * fz[i, 2]
    return plane, line


@njit(cache=True)
def minimum_image(d: float, L: float) -> float:
    """The periodic image of the separation ``d`` nearest to zero (period ``L``; ``L <= 0``:
    not periodic)."""
    if L > 0:
        return d - L * np.round(d / L)
    return d


@njit(cache=True)
def pair_distances(Y: np.ndarray, period: np.ndarray) -> np.ndarray:
    """Centre-to-centre distances (Np, Np), minimum image in periodic directions."""
    n = Y.shape[0]
    r = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.0
            for k in range(3):
                dk = minimum_image(Y[i, k] - Y[j, k], period[k])
                s += dk * dk
            r[i, j] = r[j, i] = math.sqrt(s)
    return r


@njit(cache=True)
def pair_contact(Y: np.ndarray, a: np.ndarray, period: np.ndarray, F_c: float, xi: float,
                 bonded: np.ndarray) -> np.ndarray:
    """Particle-particle contact forces (the law of ``solvers.fcm.forces``), minimum image in
    periodic directions (period 0: not periodic), bonded pairs exempt."""
    n = Y.shape[0]
    F = np.zeros((n, 3))
    d = np.empty(3)
    for i in range(n):
        for j in range(i + 1, n):
            if bonded[i, j]:
                continue
            for k in range(3):
                d[k] = minimum_image(Y[i, k] - Y[j, k], period[k])
            r = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            contact = a[i] + a[j]
            rc = contact * (1 + xi)
            if r < rc and r > 0:
                s = (rc * rc - r * r) / (rc * rc - contact * contact)
                f = F_c * s * s / r
                for k in range(3):
                    F[i, k] += f * d[k]
                    F[j, k] -= f * d[k]
    return F


@njit(cache=True)
def plane_wall_distance(Y: np.ndarray, axes: np.ndarray, pos: np.ndarray, sign: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the nearest plane wall and its inward normal (as ``wall_distance``)."""
    n = Y.shape[0]
    d = np.full(n, np.inf)
    nrm = np.zeros((n, 3))
    for i in range(n):
        for w in range(axes.shape[0]):
            dw = (Y[i, axes[w]] - pos[w]) * sign[w]
            if dw < d[i]:
                d[i] = dw
                nrm[i, 0] = 0.0
                nrm[i, 1] = 0.0
                nrm[i, 2] = 0.0
                nrm[i, axes[w]] = sign[w]
    return d, nrm


@njit(cache=True)
def _trap_and_contact_into(Y: np.ndarray, a: np.ndarray, stations: np.ndarray,
                           trap_k: np.ndarray, trap_mask: np.ndarray, period: np.ndarray,
                           contact: bool, F_c: float, xi: float, bonded: np.ndarray,
                           d: np.ndarray, nrm: np.ndarray, F: np.ndarray) -> None:
    n = Y.shape[0]
    for i in range(n):
        for k in range(3):
            F[i, k] = 0.0
            if trap_mask[i, k]:
                F[i, k] -= trap_k[i] * minimum_image(Y[i, k] - stations[i, k], period[k])
    if contact:
        F += pair_contact(Y, a, period, F_c, xi, bonded)
        for i in range(n):
            dc = a[i] * (1 + xi)
            if d[i] < dc:
                s = max((dc * dc - d[i] * d[i]) / (dc * dc - a[i] * a[i]), 0.0)
                for k in range(3):
                    F[i, k] += F_c * s * s * nrm[i, k]


@njit(cache=True)
def trap_and_contact_batch(Y: np.ndarray, a: np.ndarray, stations: np.ndarray,
                           trap_k: np.ndarray, trap_mask: np.ndarray, period: np.ndarray,
                           contact: bool, F_c: float, xi: float, bonded: np.ndarray,
                           d: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """Trap springs plus particle-particle and particle-wall contact forces (the laws of
    ``solvers.fcm.forces``) of B particle sets of one configuration in one pass (Y, stations,
    nrm: (B, Np, 3); d, trap_k: (B, Np): wall distances, inward normals, stiffnesses):
    (B, Np, 3). Serial: a set is a few microseconds of work, less than a thread hand-off."""
    nb = Y.shape[0]
    F = np.empty(Y.shape)
    for b in range(nb):
        _trap_and_contact_into(Y[b], a, stations[b], trap_k[b], trap_mask, period, contact,
                               F_c, xi, bonded, d[b], nrm[b], F[b])
    return F


def trap_and_contact(Y, a, stations, trap_k, trap_mask, period, contact: bool, F_c: float,
                     xi: float, bonded, d, nrm):
    """``trap_and_contact_batch`` of numpy arrays (numba), or its torch form for tensors."""
    if isinstance(Y, np.ndarray):
        return trap_and_contact_batch(Y, a, stations, trap_k, trap_mask, period, contact, F_c,
                                      xi, bonded, d, nrm)
    from .kernels_torch import trap_and_contact_batch as torch_form

    return torch_form(Y, a, stations, trap_k, trap_mask, period, contact, F_c, xi, bonded, d,
                      nrm)


def wall_distances(Y, planes: tuple, lobes: tuple | None, mesh) -> tuple:
    """Distance of the particle centres Y (B, Np, 3) to the nearest wall (B, Np; um) and the
    inward normal (B, Np, 3): the plane walls ``planes`` (axes, positions, signs) and a
    lobed channel's curved wall (``lobes``, its (W2, cavities); None for a box), by the
    numba kernel and ``solvers.sem.geometry.wall_distance`` for numpy arrays, by the torch
    form for tensors."""
    if not isinstance(Y, np.ndarray):
        from .kernels_torch import wall_distance as torch_form

        return torch_form(Y, planes, lobes)
    Yf = Y.reshape(-1, 3)
    d, nrm = (wall_distance(mesh, Yf) if lobes is not None
              else plane_wall_distance(Yf, *planes))
    return d.reshape(Y.shape[:2]), nrm.reshape(Y.shape)

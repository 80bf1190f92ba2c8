"""Force-Coupling Method on the spectral-element mesh: Gaussian force monopoles and dipoles
spread onto the quadrature points, and particle velocity, angular velocity and strain rate
averaged with the same quadrature, so spreading and averaging are exact adjoints.

Envelopes (the paper's eqs. 3-4): Delta(s, x) = (2 pi s^2)^(-3/2) exp(-|x|^2 / (2 s^2)) with
sigma1 = a / sqrt(pi) (monopole, velocity) and sigma2 = a / (6 sqrt(pi))^(1/3) (dipole,
rotation and strain). The force density of particle n is

    f_i(x) = F_i Delta(sigma1, x - Y) + G_ij d/dx_j Delta(sigma2, x - Y),
    G = S + G^A,  G^A_ij = (1/2) eps_ijk T_k   (T: torque, S: symmetric traceless stresslet).

Averages use integration by parts (u = 0 on the walls), which makes them the transposes of the
spreading operators:

    V_i = int u_i Delta1,  Omega_i = -(1/2) eps_ijk int u_k d_j Delta2,
    E_ij = -(1/2) int (u_i d_j Delta2 + u_j d_i Delta2).

Every Gaussian factorizes over x1, x2 (the extruded mesh's plane) and x3, so each particle's
envelope is a rank-one (plane x line) field: spreading and averaging are a few small dense
products. Periodic directions sum the nearest images; near a wall only the part of the Gaussian
inside the fluid is kept (the quadrature covers the fluid only). Units: um, s, rho = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..backend import device, namespace
from ..sem.operators import Operators
from .kernels import envelope_factors_unique, gaussian_1d

__all__ = ["EPS", "EPS_9x3", "Envelopes", "FCM", "SIGMA1_OVER_A", "SIGMA2_OVER_A", "SQRT_PI",
           "sigmas",
           "torque_dipole"]

SQRT_PI = np.sqrt(np.pi)
SIGMA1_OVER_A = 1.0 / SQRT_PI
SIGMA2_OVER_A = (6.0 * SQRT_PI) ** (-1.0 / 3.0)
EPS = np.zeros((3, 3, 3))
EPS[0, 1, 2] = EPS[1, 2, 0] = EPS[2, 0, 1] = 1.0
EPS[0, 2, 1] = EPS[2, 1, 0] = EPS[1, 0, 2] = -1.0
EPS_9x3 = EPS.reshape(9, 3)  # eps_(ij)k: a vector to its antisymmetric matrix, one product


def sigmas(a: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """(sigma1, sigma2) for radius a (um)."""
    a = np.asarray(a, dtype=float)
    return a * SIGMA1_OVER_A, a * SIGMA2_OVER_A


@dataclass
class Envelopes:
    """Weighted, assembled envelope factors of all particles at one configuration:
    plane factors (n2, Np) and line factors (nz, Np)."""

    A1: np.ndarray
    B1: np.ndarray
    A2: np.ndarray
    A2x: np.ndarray
    A2y: np.ndarray
    B2: np.ndarray
    B2z: np.ndarray
    Acat: np.ndarray | None = None
    Bcat: np.ndarray | None = None


class FCM:
    """Spreading and averaging operators of the Force-Coupling Method on one mesh."""

    # what a torch copy needs (``solvers.backend.on_backend``): the nodes, weights, periods and
    # local-to-free maps of the envelope factors
    BACKEND_ATTRIBUTES = ("ops", "w2", "wz", "z", "_ux", "_ix", "_uy", "_iy", "_l2f", "_lz2f")

    def on_converted(self) -> None:
        """The torch copy's assembly maps: the element nodes that land on free nodes."""
        keep, keepz = self._l2f >= 0, self._lz2f >= 0
        self._plane_map = (self._l2f[keep], self._ix[keep], self._iy[keep], self.w2[keep])
        self._line_map = (self._lz2f[keepz], self.z[keepz], self.wz[keepz])
        self.envelope_factors = self._envelope_factors_torch  # the copy's own form

    def __init__(self, ops: Operators) -> None:
        self.ops = ops
        m2, mz = ops.mesh.mesh2d, ops.mesh.meshz
        self.x2 = np.ascontiguousarray(m2.x.ravel())
        self.y2 = np.ascontiguousarray(m2.y.ravel())
        self.w2 = m2.mass.ravel()
        self.z = np.ascontiguousarray(mz.x_local.ravel())
        self.wz = ops.oz.mass_local.ravel()
        L1 = ops.mesh.L1
        L2 = float(m2.Y.max() - m2.Y.min())
        self.period = (L1, L2, mz.length)
        self.images = tuple(1 if p else 0 for p in ops.mesh.periodic)
        self._period = np.array(self.period, dtype=float)
        self._images = np.array(self.images, dtype=np.int64)
        # distinct node coordinates per direction (few on structured meshes)
        self._ux, self._ix = np.unique(np.round(self.x2, 12), return_inverse=True)
        self._uy, self._iy = np.unique(np.round(self.y2, 12), return_inverse=True)
        self._l2f = np.ascontiguousarray(m2.l2f.ravel())
        self._lz2f = np.ascontiguousarray(mz.l2f.ravel())
        self._n2, self._nz = ops.shape_u

    def _line(self, x, c, s, d):
        return gaussian_1d(x, np.ascontiguousarray(c, dtype=float),
                           np.ascontiguousarray(s, dtype=float), self.period[d], self.images[d])

    def envelope_factors(self, Y: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The weighted, assembled plane (n2, 4 Np) and line (4 Np, nz) factors of particles
        at Y (Np, 3) with radii a (Np,), in the layout of ``envelope_factors_unique``. A torch
        ``Y`` (on a torch copy of this object) gives torch factors, differentiable in Y."""
        Y = np.ascontiguousarray(Y, dtype=float)
        s1, s2 = sigmas(np.broadcast_to(a, (Y.shape[0],)))
        return envelope_factors_unique(self._ux, self._ix, self._uy, self._iy, self.w2,
                                       self.z, self.wz, Y, np.ascontiguousarray(s1),
                                       np.ascontiguousarray(s2), self._period, self._images,
                                       self._l2f, self._n2, self._lz2f, self._nz)

    def _envelope_factors_torch(self, Y, a):
        import torch

        from .kernels_torch import line_factors
        n = Y.shape[0]
        a = torch.broadcast_to(torch.as_tensor(a, dtype=Y.dtype, device=Y.device), (n,))
        s1, s2 = a * SIGMA1_OVER_A, a * SIGMA2_OVER_A
        fx = line_factors(self._ux, Y[:, 0], s1, s2, self.period[0], self.images[0])
        fy = line_factors(self._uy, Y[:, 1], s1, s2, self.period[1], self.images[1])
        dest, ix, iy, w = self._plane_map
        gx, gy = fx[ix], fy[iy]  # (nodes, Np, 3)
        vals = torch.stack([gx[..., 0] * gy[..., 0], gx[..., 2] * gy[..., 1],
                            gx[..., 1] * gy[..., 2], gx[..., 1] * gy[..., 1]], dim=1)
        plane = torch.zeros((self._n2, 4 * n), dtype=Y.dtype, device=Y.device).index_add(
            0, dest, w[:, None] * vals.reshape(len(w), 4 * n))
        destz, z, wz = self._line_map
        fz = line_factors(z, Y[:, 2], s1, s2, self.period[2], self.images[2])
        valz = torch.stack([fz[..., 0], fz[..., 1], fz[..., 1], fz[..., 2]], dim=1)
        line = torch.zeros((self._nz, 4 * n), dtype=Y.dtype, device=Y.device).index_add(
            0, destz, wz[:, None] * valz.reshape(len(wz), 4 * n))
        return plane, line.T

    def envelopes(self, Y: np.ndarray, a: np.ndarray) -> Envelopes:
        """Envelope factors for particle centres Y (Np, 3) and radii a (Np,)."""
        A, Bc = self.envelope_factors(Y, a)
        n = np.shape(Y)[0]
        return Envelopes(A1=A[:, :n], A2x=A[:, n:2 * n], A2y=A[:, 2 * n:3 * n], A2=A[:, 3 * n:],
                         B1=Bc[:n].T, B2=Bc[n:2 * n].T, B2z=Bc[3 * n:].T, Acat=A, Bcat=Bc)

    def envelope_integrals(self, Y: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Discrete integral of each monopole envelope over the fluid (quadrature incl. walls:
        < 1 where the Gaussian is cut by a wall)."""
        Y = np.asarray(Y, dtype=float)
        s1, _ = sigmas(a)
        gx1, _ = self._line(self.x2, Y[:, 0], s1, 0)
        gy1, _ = self._line(self.y2, Y[:, 1], s1, 1)
        gz1, _ = self._line(self.z, Y[:, 2], s1, 2)
        return (self.w2 @ (gx1 * gy1)) * (self.wz @ gz1)

    def spread(self, env: Envelopes, F: np.ndarray, G: np.ndarray | None = None) -> np.ndarray:
        """Assembled load (3, n2, nz) of monopoles F (Np, 3) and dipoles G (Np, 3, 3):
        load_i = sum_n F_ni a1_n b1_n^T + G_nij (d_j plane x line factors), one matrix product
        per component."""
        if G is None:
            return np.stack([(env.A1 * F[:, i]) @ env.B1.T for i in range(3)])
        self._concat(env)
        out = np.empty((3, env.A1.shape[0], env.B1.shape[0]))
        for i in range(3):
            coef = np.concatenate([F[:, i], G[:, i, 0], G[:, i, 1], G[:, i, 2]])
            out[i] = env.Acat @ (coef[:, None] * env.Bcat)  # scale the small factor
        return out

    @staticmethod
    def _concat(env: Envelopes) -> None:
        if env.Bcat is None:
            env.Bcat = np.ascontiguousarray(np.concatenate([env.B1, env.B2, env.B2, env.B2z],
                                                           axis=1).T)
            env.Acat = np.concatenate([env.A1, env.A2x, env.A2y, env.A2], axis=1)

    def averages(self, env: Envelopes, u: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """V, Omega, E of every particle with one product against u (the transposes of
        ``spread``)."""
        self._concat(env)
        n2, nz = u.shape[1:]
        n = env.A1.shape[1]
        M = (env.Acat.T @ u.transpose(1, 0, 2).reshape(n2, 3 * nz)).reshape(4, n, 3, nz)
        B = env.Bcat.reshape(4, n, nz)  # B1, B2, B2, B2z
        W = (M @ B[:, :, :, None])[..., 0]  # (4, n, 3): V and the three dipole moments
        V = W[0]
        Wd = W[1:].transpose(1, 0, 2)  # Wd[n, j, k] = int u_k d_j Delta2
        # Omega_i = -(1/2) eps_ijk Wd_jk
        Omega = -0.5 * np.stack([Wd[:, 1, 2] - Wd[:, 2, 1], Wd[:, 2, 0] - Wd[:, 0, 2],
                                 Wd[:, 0, 1] - Wd[:, 1, 0]], axis=1)
        E = -0.5 * (np.swapaxes(Wd, 1, 2) + Wd)
        return V, Omega, E

    def velocity(self, env: Envelopes, u: np.ndarray) -> np.ndarray:
        """V (Np, 3): the sigma1-Gaussian average of u."""
        n2, nz = u.shape[1:]
        Au = env.A1.T @ u.transpose(1, 0, 2).reshape(n2, 3 * nz)  # (Np, 3 nz)
        return np.einsum("nik,kn->ni", Au.reshape(-1, 3, nz), env.B1)

    def dipole_moments(self, env: Envelopes, u: np.ndarray) -> np.ndarray:
        """W[n, j, k] = int u_k d_j Delta2 (the transpose of dipole spreading)."""
        n2, nz = u.shape[1:]
        n = env.A1.shape[1]
        A = np.concatenate([env.A2x, env.A2y, env.A2], axis=1)  # (n2, 3 Np)
        Au = (A.T @ u.transpose(1, 0, 2).reshape(n2, 3 * nz)).reshape(3, n, 3, nz)
        Wxy = np.einsum("jnkz,zn->njk", Au[:2], env.B2)
        Wz = np.einsum("nkz,zn->nk", Au[2], env.B2z)
        return np.concatenate([Wxy, Wz[:, None, :]], axis=1)

    def rotation_and_strain(self, env: Envelopes, u: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
        """Omega (Np, 3) and E (Np, 3, 3): the sigma2 averages of (1/2) curl u and of e(u)."""
        W = self.dipole_moments(env, u)
        Omega = -0.5 * np.einsum("ijk,njk->ni", EPS, W)
        E = -0.5 * (np.swapaxes(W, 1, 2) + W)
        return Omega, E


def torque_dipole(T: np.ndarray) -> np.ndarray:
    """G^A_ij = (1/2) eps_ijk T_k for torques T (..., 3): (..., 3, 3), one product with the
    Levi-Civita symbol (each entry has one term: the numbers of the sum)."""
    xp = namespace(T)
    eps = xp.asarray(EPS_9x3, dtype=T.dtype, device=device(T))
    return 0.5 * xp.reshape(T @ eps.T, (*T.shape[:-1], 3, 3))

"""Fast diagonalisation (Lynch, Rice & Thomas 1964; Deville, Fischer & Mund) for box meshes:
when the x1-x2 mesh is itself a tensor product (straight columns and rows), every operator is a
sum of Kronecker products of 1D factors, and one generalized eigenproblem per direction makes
the Helmholtz and pressure solves three small dense tensor contractions each way, with no
sparse factorization at all.

    H = h1 (Ax (x) By (x) Bz + Bx (x) Ay (x) Bz + Bx (x) By (x) Az) + h2 Bx (x) By (x) Bz
    E = Ex (x) My (x) Mz + Mx (x) Ey (x) Mz + Mx (x) My (x) Ez

Curved meshes (the lobed channel) use ``solvers.extrusion`` instead.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from .operators import Operators, _apply3


def _eig(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lam, Z = sla.eigh(A, B)
    lam[np.abs(lam) < 1e-10 * max(1.0, np.abs(lam).max())] = 0.0
    return lam, Z


class BoxHelmholtz:
    """(h1 A + h2 B)^-1 on a box mesh by fast diagonalisation (same interface as
    ``extrusion.HelmholtzSolver``)."""

    def __init__(self, ops: Operators, h1: float, h2: float, factors) -> None:
        if not h1 > 0:
            raise ValueError(f"h1={h1}: the viscous coefficient must be > 0")
        if h2 < 0:
            raise ValueError(f"h2={h2}: the mass coefficient must be >= 0")
        ox, oy = factors
        oz = ops.oz
        self.ops = ops
        lx, self.Zx = _eig(ox.A, np.diag(ox.B))
        ly, self.Zy = _eig(oy.A, np.diag(oy.B))
        lz, self.Zz = _eig(oz.A, np.diag(oz.B))
        D = h1 * (lx[:, None, None] + ly[None, :, None] + lz[None, None, :]) + h2
        self.has_null = bool(np.any(D == 0.0))
        with np.errstate(divide="ignore"):
            self.Dinv = np.where(D == 0.0, 0.0, 1.0 / np.where(D == 0.0, 1.0, D))
        self.shape = (ox.n_free, oy.n_free, oz.n_free)
        self.ZxT, self.ZyT, self.ZzT = (np.ascontiguousarray(Z.T) for Z in (self.Zx, self.Zy,
                                                                             self.Zz))

    def solve(self, f: np.ndarray) -> np.ndarray:
        lead = f.shape[:-2]
        F = f.reshape(-1, *self.shape)
        # forward: Z^T in each direction, scale, then Z back
        w = _apply3(F, self.Zx, self.Zy, self.Zz) * self.Dinv
        u = _apply3(w, self.ZxT, self.ZyT, self.ZzT)
        if self.has_null:
            B = self.ops.B
            u2 = u.reshape(-1, *self.ops.shape_u)
            u2 -= (np.sum(B * u2, axis=(1, 2)) / B.sum())[:, None, None]
        return u.reshape(*lead, *self.ops.shape_u)


class BoxPressure:
    """E^-1 (the PN-PN-2 pressure operator) on a box mesh by fast diagonalisation; the
    solution has zero mean (same interface as ``extrusion.PressureSolver``)."""

    def __init__(self, ops: Operators, factors) -> None:
        ox, oy = factors
        oz = ops.oz
        self.ops = ops
        mx, self.Yx = _eig(ox.Ep, ox.Mp)
        my, self.Yy = _eig(oy.Ep, oy.Mp)
        mz, self.Yz = _eig(oz.Ep, oz.Mp)
        D = mx[:, None, None] + my[None, :, None] + mz[None, None, :]
        self.Dinv = np.where(D == 0.0, 0.0, 1.0 / np.where(D == 0.0, 1.0, D))
        self.factors = (ox, oy)
        self._to_kron, self._from_kron = ops._to_kron, ops._from_kron

    def solve(self, g: np.ndarray) -> np.ndarray:
        G = self._to_kron(g)
        w = _apply3(G[None], self.Yx, self.Yy, self.Yz)[0] * self.Dinv
        q = _apply3(w[None], self.Yx.T, self.Yy.T, self.Yz.T)[0]
        p = self._from_kron(q)
        return p - np.sum(self.ops.mass_p * p) / self.ops.mass_p.sum()

    def apply(self, p: np.ndarray) -> np.ndarray:
        o2, oz = self.ops.o2, self.ops.oz
        return o2.Ep @ p @ oz.Mp.T + o2.Mp @ p @ oz.Ep.T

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

from .mesh import Mesh1D
from .operators import Operators, Operators1D


def _tensor_factors(ops: Operators) -> tuple[Operators1D, Operators1D] | None:
    """1D factors in x1 and x2 if the x1-x2 mesh is a tensor product, else None."""
    m2 = ops.mesh.mesh2d
    if not (np.allclose(m2.X, m2.X[:, :1], rtol=0, atol=1e-13)
            and np.allclose(m2.Y, m2.Y[:1, :], rtol=0, atol=1e-13)):
        return None
    N = m2.N
    bx, by = m2.X[::N, 0], m2.Y[0, ::N]
    mx, my = Mesh1D(bx, N, m2.periodic[0]), Mesh1D(by, N, m2.periodic[1])
    # the nodes must be the affine GLL nodes of those elements (no custom x1_nodes)
    x_nodes = np.concatenate([mx.x_local[:, :-1].ravel(), [bx[-1]]])
    if not np.allclose(x_nodes, m2.X[:, 0], rtol=0, atol=1e-12):
        return None
    return Operators1D(mx), Operators1D(my)


def _apply3(F: np.ndarray, Ax: np.ndarray, Ay: np.ndarray, Az: np.ndarray) -> np.ndarray:
    """sum_ijk F[m, i, j, k] Ax[i, a] Ay[j, b] Az[k, c] by three matrix products."""
    m, nx, ny, _ = F.shape
    G = F @ Az  # (m, i, j, c)
    G = np.matmul(Ay.T, G)  # (m, i, b, c)
    return (Ax.T @ G.reshape(m, nx, -1)).reshape(m, Ax.shape[1], Ay.shape[1], Az.shape[1])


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
        # 2D pressure index e*(N-1)^2 + i*(N-1) + j (e = ex*Ky + ey) -> (ex, i, ey, j)
        m2 = ops.mesh.mesh2d
        n = m2.N - 1
        e, i, j = np.meshgrid(np.arange(m2.E), np.arange(n), np.arange(n), indexing="ij")
        ex, ey = np.divmod(e, m2.Ky)
        px, py = ex * n + i, ey * n + j
        self.kron_index = (px * (m2.Ky * n) + py).ravel()  # position in the kron ordering
        self.npx, self.npy, self.npz = ox.n_p, oy.n_p, oz.n_p
        self.factors = (ox, oy)

    def _to_kron(self, p: np.ndarray) -> np.ndarray:
        out = np.empty_like(p)
        out[self.kron_index] = p
        return out.reshape(self.npx, self.npy, self.npz)

    def _from_kron(self, q: np.ndarray) -> np.ndarray:
        return q.reshape(self.npx * self.npy, self.npz)[self.kron_index]

    def solve(self, g: np.ndarray) -> np.ndarray:
        G = self._to_kron(g)
        w = _apply3(G[None], self.Yx, self.Yy, self.Yz)[0] * self.Dinv
        q = _apply3(w[None], self.Yx.T, self.Yy.T, self.Yz.T)[0]
        p = self._from_kron(q)
        return p - np.sum(self.ops.mass_p * p) / self.ops.mass_p.sum()

    def apply(self, p: np.ndarray) -> np.ndarray:
        o2, oz = self.ops.o2, self.ops.oz
        return o2.Ep @ p @ oz.Mp.T + o2.Mp @ p @ oz.Ep.T

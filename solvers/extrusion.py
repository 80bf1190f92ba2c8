"""Fast diagonalisation in x3: one small dense generalized eigenproblem turns each 3D solve on
an extruded mesh into independent sparse 2D solves, one per x3 mode, each factorized once.

Helmholtz  H = (h1 A2 + h2 B2) (x) Bz + h1 B2 (x) Az.   With Az Z = Bz Z diag(lam), Z^T Bz Z = I:
           H = (I (x) Bz Z) [blockdiag_k (h1 A2 + (h2 + h1 lam_k) B2)] (I (x) Z^T Bz) ... so
           u = (I (x) Z) blockdiag^-1 (I (x) Z^T) f.
Pressure   E = E2 (x) Mz + M2 (x) Ez, with Ez Y = Mz Y diag(mu), Y^T Mz Y = I, likewise.

A mode whose 2D matrix is singular (the constant: pressure always, velocity when every direction
is periodic and h2 = 0) is solved with one pinned unknown after removing its mean from the right
side; the caller removes the constant from the solution.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .operators import Operators

_CACHE: OrderedDict = OrderedDict()
_CACHE_SIZE = 32


def cached(kind: str, ops: Operators, *params: float):
    """Factorized solver for ``(kind, mesh, params)``, built once and reused (LRU)."""
    key = (kind, ops.key, *(float(p) for p in params))
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    from .fdm import BoxHelmholtz, BoxPressure

    tf = ops.tensor
    if tf is not None:  # box mesh: full fast diagonalisation, no sparse factorization
        solver = (BoxHelmholtz(ops, *params, tf) if kind == "helmholtz"
                  else BoxPressure(ops, tf))
    else:
        solver = {"helmholtz": HelmholtzSolver, "pressure": PressureSolver}[kind](ops, *params)
    _CACHE[key] = solver
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return solver


def clear_cache() -> None:
    _CACHE.clear()


class _ModeSolver:
    """Factorization of the 2D matrices ``S_k = P + c_k Q`` (P, Q sparse symmetric) of all x3
    modes as one block-diagonal sparse LU: one triangular solve per call instead of one per mode
    (measured 15-20% faster at N = 6)."""

    def __init__(self, P: sp.spmatrix, Qm: sp.spmatrix, c: np.ndarray, singular: np.ndarray
                 ) -> None:
        self.n = P.shape[0]
        self.singular = singular
        P, Qm = sp.csc_matrix(P), sp.csc_matrix(Qm)
        blocks = []
        for k, ck in enumerate(c):
            S = P + ck * Qm
            if singular[k]:  # pin unknown 0
                S = S.tolil()
                S[0, :] = 0.0
                S[:, 0] = 0.0
                S[0, 0] = 1.0
            blocks.append(S)
        # measured: SuperLU's default COLAMD ordering is several times slower here, and dense
        # inverses lose to these sparse solves already at n ~ 500
        self.lu = spla.splu(sp.block_diag(blocks, format="csc"), permc_spec="MMD_AT_PLUS_A")

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """rhs of shape (nk, n, m): mode k solved with matrix k."""
        rhs = np.array(rhs, dtype=float)
        for k in np.nonzero(self.singular)[0]:
            rhs[k] -= rhs[k].mean(axis=0)
            rhs[k, 0] = 0.0
        nk, n, m = rhs.shape
        return self.lu.solve(rhs.reshape(nk * n, m)).reshape(nk, n, m)


class HelmholtzSolver:
    """Solves (h1 A + h2 B) u = f for every velocity component at once (h1 > 0, h2 >= 0)."""

    def __init__(self, ops: Operators, h1: float, h2: float) -> None:
        if not h1 > 0:
            raise ValueError(f"h1={h1}: the viscous coefficient must be > 0")
        if h2 < 0:
            raise ValueError(f"h2={h2}: the mass coefficient must be >= 0")
        o2, oz = ops.o2, ops.oz
        lam, Z = sla.eigh(oz.A, np.diag(oz.B))
        lam[np.abs(lam) < 1e-10 * max(1.0, np.abs(lam).max())] = 0.0
        self.Z = Z
        c = h2 + h1 * lam
        two_d_periodic = all(ops.mesh.mesh2d.periodic)
        singular = (c == 0.0) & two_d_periodic
        self.modes = _ModeSolver(h1 * o2.A, sp.diags(o2.B), c, singular)
        self.has_null = bool(singular.any())
        self.ops = ops

    def solve(self, f: np.ndarray) -> np.ndarray:
        """f: (..., n2, nz) -> u of the same shape. On a singular (all-periodic, h2 = 0) problem
        the constant is removed from f and from u (zero mean velocity)."""
        lead = f.shape[:-2]
        n2, nz = f.shape[-2:]
        F = f.reshape(-1, n2, nz)
        ft = (F @ self.Z).transpose(2, 1, 0)  # (nz modes, n2, m)
        w = self.modes.solve(ft)
        u = w.transpose(2, 1, 0) @ self.Z.T
        if self.has_null:
            B = self.ops.B
            u -= (np.sum(B * u, axis=(1, 2)) / B.sum())[:, None, None]
        return u.reshape(*lead, n2, nz)


class PressureSolver:
    """Solves E p = g with E = D B^-1 D^T (the PN-PN-2 pressure operator); the solution has
    zero mean."""

    def __init__(self, ops: Operators) -> None:
        o2, oz = ops.o2, ops.oz
        mu, Y = sla.eigh(oz.Ep, oz.Mp)
        mu[np.abs(mu) < 1e-10 * max(1.0, np.abs(mu).max())] = 0.0
        self.Y = Y
        singular = mu == 0.0
        self.modes = _ModeSolver(o2.Ep, o2.Mp, mu, singular)
        self.ops = ops

    def solve(self, g: np.ndarray) -> np.ndarray:
        gt = (g @ self.Y).T[:, :, None]  # (modes, np2, 1)
        w = self.modes.solve(gt)[:, :, 0]
        p = w.T @ self.Y.T
        return p - np.sum(self.ops.mass_p * p) / self.ops.mass_p.sum()

    def apply(self, p: np.ndarray) -> np.ndarray:
        """E p (for tests)."""
        o2, oz = self.ops.o2, self.ops.oz
        return o2.Ep @ p @ oz.Mp.T + o2.Mp @ p @ oz.Ep.T

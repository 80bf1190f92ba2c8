"""Fast diagonalisation (Lynch, Rice & Thomas 1964; Deville, Fischer & Mund 2002): the
factorized Helmholtz and PN-PN-2 pressure solves of the time stepper, one interface with two
implementations behind it.

``implementation="box"``: when the x1-x2 mesh is itself a tensor product (straight columns and
rows), every operator is a sum of Kronecker products of 1D factors, and one generalized
eigenproblem per direction makes each solve three small dense tensor contractions each way::

    H = h1 (Ax (x) By (x) Bz + Bx (x) Ay (x) Bz + Bx (x) By (x) Az) + h2 Bx (x) By (x) Bz
    E = Ex (x) My (x) Mz + Mx (x) Ey (x) Mz + Mx (x) My (x) Ez

``implementation="extruded"`` (any extruded mesh, curved x1-x2 elements included): one small
dense eigenproblem in x3 turns each 3D solve into independent sparse 2D solves, one per x3 mode,
factorized once as one block-diagonal sparse LU::

    H = (h1 A2 + h2 B2) (x) Bz + h1 B2 (x) Az,  Az Z = Bz Z diag(lam), Z^T Bz Z = I
      => u = (I (x) Z) blockdiag_k(h1 A2 + (h2 + h1 lam_k) B2)^-1 (I (x) Z^T) f
    E = E2 (x) Mz + M2 (x) Ez, with Ez Y = Mz Y diag(mu), likewise.

A mode whose matrix is singular (the constant: pressure always, velocity when every direction is
periodic and h2 = 0) is solved with one pinned unknown after removing its mean from the right
side, and the constant is removed from the solution. ``implementation="auto"`` (the default)
takes "box" where the mesh allows it. Solvers are cached per (kind, mesh, parameters).
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..backend import namespace
from .kernels import Kron3
from .operators import Operators

__all__ = ["BoxHelmholtz", "BoxPressure", "CACHE_SIZE", "ExtrudedHelmholtz", "ExtrudedPressure",
           "HelmholtzSolver", "IMPLEMENTATIONS", "ModeSolver", "PressureSolver",
           "ZERO_EIGENVALUE_RTOL", "clear_cache", "generalized_eigh", "helmholtz_solver",
           "pressure_solver"]

IMPLEMENTATIONS = ("auto", "box", "extruded")
# eigenvalues below this fraction of the largest (or of 1) are the exact zeros of the constant
# mode, perturbed by round-off
ZERO_EIGENVALUE_RTOL = 1e-10
CACHE_SIZE = 32  # factorized solvers kept (LRU)

_CACHE: OrderedDict = OrderedDict()


def generalized_eigh(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A Z = B Z diag(lam), Z^T B Z = I, with round-off zeros set to exactly 0."""
    lam, Z = sla.eigh(A, B)
    lam[np.abs(lam) < ZERO_EIGENVALUE_RTOL * max(1.0, np.abs(lam).max())] = 0.0
    return lam, Z


def _check_helmholtz(h1: float, h2: float) -> None:
    if not h1 > 0:
        raise ValueError(f"h1={h1}: the viscous coefficient must be > 0")
    if h2 < 0:
        raise ValueError(f"h2={h2}: the mass coefficient must be >= 0")


def _implementation(ops: Operators, implementation: str) -> str:
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation={implementation!r}: must be one of {IMPLEMENTATIONS}")
    if implementation == "auto":
        return "box" if ops.tensor is not None else "extruded"
    if implementation == "box" and ops.tensor is None:
        raise ValueError("implementation='box' needs a tensor-product x1-x2 mesh (a box); "
                         "use 'extruded' for curved meshes")
    return implementation


def _cached(kind: str, ops: Operators, params: tuple, implementation: str):
    impl = _implementation(ops, implementation)
    key = (kind, impl, ops.key, *(float(p) for p in params))
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    cls = {("helmholtz", "box"): BoxHelmholtz, ("helmholtz", "extruded"): ExtrudedHelmholtz,
           ("pressure", "box"): BoxPressure, ("pressure", "extruded"): ExtrudedPressure}
    solver = cls[kind, impl](ops, *params)
    _CACHE[key] = solver
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return solver


def helmholtz_solver(ops: Operators, h1: float, h2: float, implementation: str = "auto"
                     ) -> HelmholtzSolver:
    """The factorized (h1 A + h2 B)^-1 of ``ops``' mesh (h1 > 0, h2 >= 0), built once and
    cached."""
    return _cached("helmholtz", ops, (h1, h2), implementation)


def pressure_solver(ops: Operators, implementation: str = "auto") -> PressureSolver:
    """The factorized E^-1 (E = D B^-1 D^T, the PN-PN-2 pressure operator), built once and
    cached."""
    return _cached("pressure", ops, (), implementation)


def clear_cache() -> None:
    """Drop every cached factorization."""
    _CACHE.clear()


class HelmholtzSolver:
    """Solves (h1 A + h2 B) u = f for every velocity component at once."""

    has_null: bool

    def __init__(self, ops: Operators) -> None:
        self.ops = ops

    def solve(self, f: np.ndarray, h1=None, h2=None) -> np.ndarray:
        """f: (..., n2, nz) -> u of the same shape. On a singular (all-periodic, h2 = 0) problem
        the constant is removed from u (zero mean velocity). ``h1``, ``h2``: 0-d tensors
        holding this solver's coefficients, through which the solve is then differentiable
        (the viscosity and the time step; box meshes)."""
        lead = f.shape[:-2]
        F = f.reshape(-1, *self.ops.shape_u)
        u = self._solve(F) if h1 is None and h2 is None else self._solve_in(F, h1, h2)
        if self.has_null:
            B = self.ops.B
            u = u - (namespace(u).sum(B * u, axis=(1, 2)) / B.sum())[:, None, None]
        return u.reshape(*lead, *self.ops.shape_u)

    def _solve(self, F: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _solve_in(self, F, h1, h2):
        raise ValueError("a solve differentiable in the viscosity or the time step needs a box "
                         "mesh (fast diagonalisation); this mesh is not one")


class PressureSolver:
    """Solves E p = g; the solution has zero mean."""

    def __init__(self, ops: Operators) -> None:
        self.ops = ops

    def solve(self, g: np.ndarray) -> np.ndarray:
        """g: (np2, npz) or a stack (..., np2, npz) -> p of the same shape, zero mean."""
        mass = self.ops.mass_p
        p = self._solve(g.reshape(-1, *self.ops.shape_p))
        p = p - namespace(p).sum(mass * p, axis=(-2, -1), keepdims=True) / mass.sum()
        return p.reshape(g.shape)

    def apply(self, p: np.ndarray) -> np.ndarray:
        """E p."""
        return self.ops.pressure_operator(p)

    def _solve(self, g: np.ndarray) -> np.ndarray:
        raise NotImplementedError


# -- box meshes: full fast diagonalisation ------------------------------------------------------
class BoxHelmholtz(HelmholtzSolver):
    """(h1 A + h2 B)^-1 by eigen-decompositions in x1, x2 and x3."""

    BACKEND_ATTRIBUTES = ("ops", "Zx", "Zy", "Zz", "ZxT", "ZyT", "ZzT", "Dinv", "lam", "_fwd",
                          "_bwd")

    def __init__(self, ops: Operators, h1: float, h2: float) -> None:
        _check_helmholtz(h1, h2)
        super().__init__(ops)
        ox, oy = ops.tensor
        oz = ops.oz
        lx, self.Zx = generalized_eigh(ox.A, np.diag(ox.B))
        ly, self.Zy = generalized_eigh(oy.A, np.diag(oy.B))
        lz, self.Zz = generalized_eigh(oz.A, np.diag(oz.B))
        self.lam = lx[:, None, None] + ly[None, :, None] + lz[None, None, :]
        self.h1, self.h2 = float(h1), float(h2)
        D = h1 * self.lam + h2
        self.has_null = bool(np.any(D == 0.0))
        self.Dinv = np.where(D == 0.0, 0.0, 1.0 / np.where(D == 0.0, 1.0, D))
        self.shape = (ox.n_free, oy.n_free, oz.n_free)
        self.ZxT, self.ZyT, self.ZzT = (np.ascontiguousarray(Z.T) for Z in (self.Zx, self.Zy,
                                                                             self.Zz))
        # Z^T in each direction, and Z back
        self._fwd, self._bwd = Kron3(self.Zx, self.Zy, self.Zz), Kron3(self.ZxT, self.ZyT,
                                                                       self.ZzT)

    def _solve(self, F: np.ndarray) -> np.ndarray:
        # forward transform, scale by the eigenvalues, transform back
        w = self._fwd(F.reshape(-1, *self.shape)) * self.Dinv
        return self._bwd(w).reshape(F.shape)

    def _solve_in(self, F, h1, h2):
        """``_solve`` with the eigenvalues' scaling 1 / (h1 lam + h2) formed from the tensors
        ``h1``, ``h2`` (default: this solver's): differentiable in both."""
        h1 = self.h1 if h1 is None else h1
        h2 = self.h2 if h2 is None else h2
        D = h1 * self.lam + h2
        xp, null = namespace(D), self.Dinv == 0.0
        Dinv = xp.where(null, 0.0, 1.0 / xp.where(null, 1.0, D))  # no 1/0 in the backward
        w = self._fwd(F.reshape(-1, *self.shape)) * Dinv
        return self._bwd(w).reshape(F.shape)


class BoxPressure(PressureSolver):
    """E^-1 by eigen-decompositions in x1, x2 and x3."""

    BACKEND_ATTRIBUTES = ("ops", "Yx", "Yy", "Yz", "YxT", "YyT", "YzT", "Dinv", "_fwd", "_bwd")

    def __init__(self, ops: Operators) -> None:
        super().__init__(ops)
        ox, oy = ops.tensor
        oz = ops.oz
        mx, self.Yx = generalized_eigh(ox.Ep, ox.Mp)
        my, self.Yy = generalized_eigh(oy.Ep, oy.Mp)
        mz, self.Yz = generalized_eigh(oz.Ep, oz.Mp)
        D = mx[:, None, None] + my[None, :, None] + mz[None, None, :]
        self.Dinv = np.where(D == 0.0, 0.0, 1.0 / np.where(D == 0.0, 1.0, D))
        self.YxT, self.YyT, self.YzT = (np.ascontiguousarray(Y.T) for Y in (self.Yx, self.Yy,
                                                                             self.Yz))
        self._fwd, self._bwd = Kron3(self.Yx, self.Yy, self.Yz), Kron3(self.YxT, self.YyT,
                                                                       self.YzT)

    def _solve(self, g: np.ndarray) -> np.ndarray:
        G = self.ops.to_kron(g)  # (m, npx, npy, npz)
        w = self._fwd(G) * self.Dinv
        q = self._bwd(w)
        return self.ops.from_kron(q)


# -- any extruded mesh: x3 modes, sparse 2D factorizations -------------------------------------
class ModeSolver:
    """Factorization of the 2D matrices ``S_k = P + c_k Q`` (P, Q sparse symmetric) of all x3
    modes as one block-diagonal sparse LU: one triangular solve per call instead of one per mode
    (measured 15-20% faster at N = 6).

    On the torch backend (``solvers.backend.on_backend``; torch has no sparse LU) every mode is
    solved with the dense inverse of its (pinned, SPD) matrix, formed once per backend from its
    Cholesky factor in float64 on the host (``on_converted``): one batched matrix product per
    call, differentiable in the right side; the singular modes' mean removal and pin are those
    of the sparse path. Measured on the gear pump's mesh (``lobed_mesh`` N = 4: 7 modes of 720
    velocity unknowns, 6 of 432 pressure ones): relative difference to the sparse LU <= 2e-15
    (Helmholtz, mode condition numbers ~30) and <= 2e-14 (pressure, up to 1.5e4), as with
    dense Cholesky solves. The inverses hold 8 nk n^2 bytes: 29 and 9 MB there, 241 and 115 MB
    at N = 6. On one CPU core the sparse LU is faster for one load (the dense product is bound
    by memory bandwidth: the Helmholtz solve of one velocity takes 1.5 ms against 14 ms), the
    dense product for a batch (32 velocities: 47 ms against 112 ms)."""

    BACKEND_ATTRIBUTES = ()  # the torch copy builds its dense inverses (on_converted)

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
        self.blocks = blocks  # the (pinned) mode matrices: what another backend factorizes
        # measured: SuperLU's default COLAMD ordering is several times slower here, and dense
        # inverses lose to these sparse solves already at n ~ 500
        self.lu = spla.splu(sp.block_diag(blocks, format="csc"), permc_spec="MMD_AT_PLUS_A")

    def on_converted(self) -> None:
        """A torch copy: the dense inverse of every mode matrix (nk, n, n), and the masks that
        remove the mean of a singular mode's right side and zero its pinned unknown."""
        bk = self.backend
        eye = np.eye(self.n)
        inv = np.empty((len(self.blocks), self.n, self.n))
        for k, S in enumerate(self.blocks):
            cho = sla.cho_factor(S.toarray(), lower=True, check_finite=False)
            inv[k] = sla.cho_solve(cho, eye, check_finite=False)
        self.inv = bk.asarray(inv)
        sing = self.singular.astype(float)[:, None, None]
        keep = np.ones((self.singular.size, self.n, 1))
        keep[self.singular, 0] = 0.0
        self._mean_mask, self._keep = bk.asarray(sing), bk.asarray(keep)
        self.solve = self._solve_dense  # the copy's own form

    def _solve_dense(self, rhs):
        """``solve`` of the torch copy: the dense inverses (differentiable)."""
        if self.singular.any():  # as ``solve``: mean removed, unknown 0 pinned to 0
            mean = namespace(rhs).mean(rhs, axis=1, keepdims=True)
            rhs = (rhs - mean * self._mean_mask) * self._keep
        return self.inv @ rhs

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """rhs of shape (nk, n, m): mode k solved with matrix k."""
        rhs = np.array(rhs, dtype=float)
        for k in np.nonzero(self.singular)[0]:
            rhs[k] -= rhs[k].mean(axis=0)
            rhs[k, 0] = 0.0
        nk, n, m = rhs.shape
        return self.lu.solve(rhs.reshape(nk * n, m)).reshape(nk, n, m)


class ExtrudedHelmholtz(HelmholtzSolver):
    """(h1 A + h2 B)^-1 by x3 modes and one sparse LU of the 2D blocks (on torch: dense
    inverses, ``ModeSolver``)."""

    BACKEND_ATTRIBUTES = ("ops", "Z", "modes")

    def __init__(self, ops: Operators, h1: float, h2: float) -> None:
        _check_helmholtz(h1, h2)
        super().__init__(ops)
        o2, oz = ops.o2, ops.oz
        lam, self.Z = generalized_eigh(oz.A, np.diag(oz.B))
        c = h2 + h1 * lam
        singular = (c == 0.0) & all(ops.mesh.mesh2d.periodic)
        self.modes = ModeSolver(h1 * o2.A, sp.diags(o2.B), c, singular)
        self.has_null = bool(singular.any())

    def _solve(self, F: np.ndarray) -> np.ndarray:
        xp = namespace(F)
        ft = xp.permute_dims(F @ self.Z, (2, 1, 0))  # (nz modes, n2, m)
        w = self.modes.solve(ft)
        return xp.permute_dims(w, (2, 1, 0)) @ self.Z.T


class ExtrudedPressure(PressureSolver):
    """E^-1 by x3 modes and one sparse LU of the 2D blocks (on torch: dense inverses,
    ``ModeSolver``)."""

    BACKEND_ATTRIBUTES = ("ops", "Y", "modes")

    def __init__(self, ops: Operators) -> None:
        super().__init__(ops)
        o2, oz = ops.o2, ops.oz
        mu, self.Y = generalized_eigh(oz.Ep, oz.Mp)
        self.modes = ModeSolver(o2.Ep, o2.Mp, mu, mu == 0.0)

    def _solve(self, g: np.ndarray) -> np.ndarray:
        xp = namespace(g)
        gt = xp.permute_dims(g @ self.Y, (2, 1, 0))  # (modes, np2, m)
        w = self.modes.solve(gt)
        return xp.permute_dims(w, (2, 1, 0)) @ self.Y.T

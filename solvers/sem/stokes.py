"""Coupled (unsplit) Stokes solves: (h2 B + nu A) u - D^T p = F, D u = 0.

With H = h2 B + nu A, u = H^-1 (F + D^T p) and the pressure solves the Schur complement system
S p = -D H^-1 F, S = D H^-1 D^T. Two methods (``StokesSolver(method=...)``):

- ``"direct"``: S is formed densely once per (mesh, nu, h2) by x3 modes and dense 2D Cholesky
  factors (``SchurFactor``), factorized by dense Cholesky and cached (``schur_factor``); every
  solve is then two fast-diagonalised H^-1 solves (``solvers.sem.fast_diag``), one D, one D^T and
  two triangular solves: u_F = H^-1 F, p = S^-1 (-D u_F), u = u_F + H^-1 D^T p. D^T 1 = 0
  exactly, so S 1 = 0: the factor is that of S + s w w^T / (w^T w) (w the Gauss pressure mass,
  s = trace(S) / n_p), SPD, whose solution of S p = g (1^T g = 0) is the one with zero
  mass-weighted mean. It works on every extruded mesh (box or curved), as H^-1 does; what limits
  it is the memory of the dense factor, 8 n_p^2 bytes (``DIRECT_STOKES_MAX_BYTES``). A leading
  batch axis solves many independent loads at once (one BLAS-3 triangular solve for all).
- ``"pcg"``: Uzawa preconditioned conjugate gradients on S with the Cahouet-Chabard
  preconditioner nu Mp^-1 + h2 E^-1; the fallback when the dense factor exceeds the budget.

``"auto"`` (the default) takes "direct" when 8 n_p^2 <= the budget (whatever the mesh) and the
factor with the work arrays of its build fits the memory available now
(``check_direct_memory``, ``solvers.sem.memory``), else "pcg"; ``"direct"`` raises
``MeshTooLargeError`` where it does not fit. ``h2 = 0`` is the steady Stokes problem;
``h2 = b0 / dt`` the implicit Stokes step of a time stepper, free of splitting error.
"""

from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np
import scipy.linalg as sla
from scipy.linalg import blas

from ..backend import device, namespace, require_support
from .fast_diag import generalized_eigh, helmholtz_solver, pressure_solver
from .memory import (  # the sizes the memory estimate needs live with it
    DIRECT_BUILD_CHUNK_BYTES,
    DIRECT_STOKES_MAX_BYTES,
    MeshTooLargeError,
    check_memory,
)
from .operators import Operators

__all__ = ["DIRECT_BUILD_CHUNK_BYTES", "DIRECT_CACHE_SIZE", "DIRECT_STOKES_MAX_BYTES", "METHODS",
           "SchurFactor", "StokesConvergenceError", "StokesSolver", "check_direct_memory",
           "clear_direct_cache", "direct_factor_bytes", "schur_factor"]

METHODS = ("auto", "direct", "pcg")
DIRECT_CACHE_SIZE = 4  # dense Schur factors kept (LRU): at most 4 x the budget (1 GiB)

_FACTORS: OrderedDict = OrderedDict()


class StokesConvergenceError(RuntimeError):
    """The Uzawa-PCG iteration did not reach its tolerance."""


def direct_factor_bytes(ops: Operators) -> int:
    """Bytes of the dense Schur-complement factor of ``ops``' mesh: 8 n_p^2."""
    n = ops.shape_p[0] * ops.shape_p[1]
    return 8 * n * n


def check_direct_memory(ops: Operators) -> int:
    """``MeshTooLargeError`` unless the dense Schur factor of ``ops``' mesh and the work arrays
    of its build (``solvers.sem.memory``, part ``"dense_stokes"``) fit the memory available
    now; returns their estimate (bytes)."""
    m2, mz = ops.mesh.mesh2d, ops.mesh.meshz
    mesh = f"{m2.Kx} x {m2.Ky} x {mz.K} elements, N={ops.N}"
    return check_memory((m2.Kx, m2.Ky, mz.K), ops.N, direct=True, parts=("dense_stokes",),
                        what=f"the dense Stokes factor (n_p = {ops.shape_p[0] * ops.shape_p[1]:,}"
                             f" pressure unknowns) of the mesh {mesh}",
                        lower="use method='pcg', or lower the element counts or N")


def clear_direct_cache() -> None:
    """Drop every cached dense Schur-complement factor."""
    _FACTORS.clear()


class SchurFactor:
    """Dense inverse (from its Cholesky factor) of the Stokes pressure Schur complement
    S = D H^-1 D^T (plus the rank-one term that fixes the constant) of one (mesh, nu, h2).
    ``solve(g)`` for g of shape (m, n_p) (m right-hand sides) returns the zero-mass-mean p
    with S p = g.

    S is built by x3 modes (Az Z = Bz Z diag(lam), Z^T Bz Z = I, as ``fast_diag``'s extruded
    solver): H^-1 = (I (x) Z) blockdiag_k M_k^-1 (I (x) Z^T), M_k = nu A2 + (h2 + nu lam_k) B2,
    and D = [D2x (x) Jz, D2y (x) Jz, J2 (x) Dz], so

        S = sum_k (G_k^x + G_k^y) (x) a_k a_k^T + G_k^z (x) b_k b_k^T,
        G_k^c = D2_c M_k^-1 D2_c^T (np2 x np2),  a_k = Jz Z e_k,  b_k = Dz Z e_k,

    with one dense 2D Cholesky of M_k per mode: the work is that of 3 n_p2 2D solves per mode,
    not 3 n_p 3D solves (one per pressure unknown and component). S is not symmetrized: LAPACK's
    potrf reads one triangle only."""

    def __init__(self, ops: Operators, nu: float, h2: float) -> None:
        t0 = time.perf_counter()
        o2, oz = ops.o2, ops.oz
        np2, npz = ops.shape_p
        n = np2 * npz
        lam, Z = generalized_eigh(oz.A, np.diag(oz.B))
        shift2 = h2 + nu * lam
        a, b = oz.J @ Z, oz.Dw @ Z  # (npz, nz): the x3 factors of the x1/x2 and x3 parts
        nz = lam.size
        A2 = (nu * o2.A).toarray()
        B2 = np.asarray(o2.B, dtype=float)
        DT = np.hstack([o2.Dx.T.toarray(), o2.Dy.T.toarray(), o2.J.T.toarray()])  # (n2, 3 np2)
        G = np.empty((2 * nz, np2, np2))
        for k in range(nz):
            M = A2 + np.diag(shift2[k] * B2)
            if shift2[k] == 0.0 and all(ops.mesh.mesh2d.periodic):
                # the constant (all-periodic, h2 = 0): a rank-one term makes M SPD, and for the
                # compatible right sides here its solution is the B2-mean-free one (= H^-1's)
                M += (np.trace(M) / B2.sum()) * np.outer(B2, B2) / B2.sum()
            L = sla.cholesky(M, lower=True, overwrite_a=True, check_finite=False)
            W = sla.solve_triangular(L, DT, lower=True, check_finite=False)
            Wx, Wy, Wz = W[:, :np2], W[:, np2:2 * np2], W[:, 2 * np2:]
            G[2 * k] = Wx.T @ Wx + Wy.T @ Wy
            G[2 * k + 1] = Wz.T @ Wz
        ab = np.empty((2 * nz, npz, npz))
        ab[0::2] = a.T[:, :, None] * a.T[:, None, :]
        ab[1::2] = b.T[:, :, None] * b.T[:, None, :]
        ab = ab.reshape(2 * nz, npz * npz)
        diag = np.diagonal(G, axis1=1, axis2=2).T @ np.diagonal(
            ab.reshape(2 * nz, npz, npz), axis1=1, axis2=2)  # (np2, npz): diag(S)
        # S 1 = 0 (D^T 1 = 0): factor S + s w w^T / (w^T w), s = trace(S) / n, w the pressure
        # mass; for 1^T g = 0 its solution solves S p = g with w^T p = 0
        w = ops.mass_p.ravel()
        coef = diag.sum() / n / (w @ w)
        S = np.empty((n, n))
        S4 = S.reshape(np2, npz, np2, npz)
        Gm = G.reshape(2 * nz, np2 * np2)
        rows = max(1, DIRECT_BUILD_CHUNK_BYTES // (8 * np2 * npz * npz))
        for i0 in range(0, np2, rows):
            i1 = min(np2, i0 + rows)
            blk = (Gm[:, i0 * np2:i1 * np2].T @ ab).reshape(i1 - i0, np2, npz, npz)
            S4[i0:i1] = blk.transpose(0, 2, 1, 3)
            r = slice(i0 * npz, i1 * npz)
            S[r] += (coef * w[r])[:, None] * w[None, :]
        # S.T: the same memory in Fortran order (S is symmetric), factorized in place, then
        # inverted in place from its factor (LAPACK potri: the inverse's lower triangle)
        cho, _ = sla.cho_factor(S.T, lower=True, overwrite_a=True, check_finite=False)
        inv, info = sla.lapack.dpotri(cho, lower=1, overwrite_c=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"the Stokes Schur complement is singular (potri info "
                                        f"{info})")
        self.inv = np.asfortranarray(inv)  # the same memory: potri works in place
        self.n = n
        self.nbytes = int(self.inv.nbytes)
        self.build_s = time.perf_counter() - t0

    BACKEND_ATTRIBUTES = ("inv",)

    def on_converted(self) -> None:
        """A torch copy holds the whole symmetric inverse (LAPACK leaves S above the lower
        triangle)."""
        import torch
        low = torch.tril(self.inv)
        self.inv = low + torch.tril(low, -1).T
        self.solve = self._solve_torch  # the copy's own form

    def _solve_torch(self, g):
        """``solve`` of the torch copy: one product with the inverse, differentiable in g."""
        return g @ self.inv

    def solve(self, g: np.ndarray) -> np.ndarray:
        """g (m, n_p) -> p (m, n_p) = g S^-1 (S symmetric): one symmetric product with the
        inverse's lower triangle, symv for one right side, symm for several. It reads half
        the matrix once, where the Cholesky factor's two triangular solves read it twice
        (measured 2.1x faster at n_p = 1944, a product bound by memory bandwidth); the
        inverse's forward error is of the factor's order, cond(S) times the round-off.
        The torch copy solves by ``_solve_torch``."""
        if g.shape[0] == 1:
            return blas.dsymv(1.0, self.inv, g[0], lower=1)[None]
        return blas.dsymm(1.0, self.inv, np.asfortranarray(g.T), side=0, lower=1).T


def schur_factor(ops: Operators, nu: float, h2: float) -> SchurFactor:
    """The dense Schur factor of (ops' mesh, nu, h2), built once and cached (LRU of
    ``DIRECT_CACHE_SIZE``)."""
    key = (ops.key, float(nu), float(h2))
    if key in _FACTORS:
        _FACTORS.move_to_end(key)
        return _FACTORS[key]
    factor = SchurFactor(ops, nu, h2)
    _FACTORS[key] = factor
    while len(_FACTORS) > DIRECT_CACHE_SIZE:
        _FACTORS.popitem(last=False)
    return factor


def _as_given(F):
    """A load as it is (a torch copy's ``StokesSolver._load``)."""
    return F


class StokesSolver:
    """Coupled Stokes solver for one (mesh, nu, h2); factorizations are cached.

    ``method``: "direct" (dense Schur-complement Cholesky), "pcg" (Uzawa-PCG) or "auto" (direct
    when its factor, ``direct_factor_bytes(ops)``, fits ``max_direct_bytes``, which defaults to
    ``DIRECT_STOKES_MAX_BYTES``). ``self.method`` is the one chosen; ``iterations`` counts the
    PCG iterations of the last solve (0 for direct). ``rtol`` and ``maxiter`` apply to PCG.
    On the torch backend (``solvers.backend.on_backend``) the direct method solves
    differentiably; PCG is numpy only."""

    BACKEND_ATTRIBUTES = ("ops", "H", "E", "factor")

    def on_converted(self) -> None:
        """A copy on another backend takes the loads as they come (its arrays) and solves
        directly (``solvers.backend.require_support``: no PCG on torch)."""
        if self.method != "direct":
            require_support(self.backend, "pcg")
        self._load = _as_given

    def __init__(self, ops: Operators, nu: float, h2: float = 0.0, rtol: float = 1e-12,
                 maxiter: int = 500, method: str = "auto", max_direct_bytes: int | None = None
                 ) -> None:
        if not (np.isfinite(nu) and nu > 0):
            raise ValueError(f"nu={nu!r}: kinematic viscosity must be > 0 (um^2/s)")
        if h2 < 0:
            raise ValueError(f"h2={h2!r}: must be >= 0")
        if method not in METHODS:
            raise ValueError(f"method={method!r}: must be one of {METHODS}")
        self.ops, self.nu, self.h2 = ops, float(nu), float(h2)
        self.rtol, self.maxiter = rtol, maxiter
        self.H = helmholtz_solver(ops, nu, h2)
        self.E = pressure_solver(ops) if h2 > 0 else None
        self.iterations = 0
        budget = DIRECT_STOKES_MAX_BYTES if max_direct_bytes is None else max_direct_bytes
        need = direct_factor_bytes(ops)
        if method == "direct" and need > budget:
            raise ValueError(
                f"method='direct': the dense Schur factor needs {need / 2**20:.0f} MiB "
                f"(n_p = {ops.shape_p[0] * ops.shape_p[1]}), over the budget of "
                f"{budget / 2**20:.0f} MiB (max_direct_bytes / DIRECT_STOKES_MAX_BYTES)")
        self.method = "direct" if method == "direct" or (method == "auto" and need <= budget) \
            else "pcg"
        self.factor = None
        if self.method == "direct" and (ops.key, self.nu, self.h2) not in _FACTORS:
            try:
                check_direct_memory(ops)
            except MeshTooLargeError:
                if method == "direct":
                    raise
                self.method = "pcg"  # auto: the iteration needs no dense factor
        if self.method == "direct":
            try:
                self.factor = schur_factor(ops, nu, h2)
            except np.linalg.LinAlgError:
                if method == "direct":
                    raise
                self.method = "pcg"  # S + s w w^T not numerically SPD: keep the iteration

    @staticmethod
    def _load(F):
        """The load as this solver's arrays (numpy; a torch copy replaces it)."""
        return np.asarray(F, dtype=float)

    def _precond(self, r: np.ndarray) -> np.ndarray:
        z = self.nu * r / self.ops.mass_p
        if self.E is not None:
            z = z + self.h2 * self.E.solve(r)
        return z - np.sum(self.ops.mass_p * z) / self.ops.mass_p.sum()

    def solve(self, F: np.ndarray, p0: np.ndarray | None = None, check: bool = True
              ) -> tuple[np.ndarray, np.ndarray]:
        """Solve for (u, p) given the assembled load F (3, n2, nz), or a stack (B, 3, n2, nz) of
        independent loads (u of the same shape, p (B, np2, npz)). ``p0``: the PCG initial guess
        (ignored by the direct method). On an all-periodic mesh with h2 = 0 the mean of F is
        balanced by a uniform pressure gradient (removed) and u has zero mean. Returns p with
        zero mean. ``check=False``: the caller has checked that F is finite (on torch the
        check would bring a value to the host)."""
        ops = self.ops
        F = self._load(F)
        xp = namespace(F)
        batched = F.ndim == 4
        if tuple(F.shape[-3:]) != (3, *ops.shape_u) or F.ndim not in (3, 4):
            raise ValueError(f"F: shape {tuple(F.shape)}, expected (3, {ops.shape_u[0]}, "
                             f"{ops.shape_u[1]}) or (B, 3, {ops.shape_u[0]}, {ops.shape_u[1]})")
        if check and not bool(xp.all(xp.isfinite(F))):
            raise ValueError("Stokes load F contains NaN or infinite values")
        if self.H.has_null:
            F = F - (xp.sum(F, axis=(-2, -1)) / xp.sum(ops.B))[..., None, None] * ops.B
        Fb = F if batched else F[None]
        if self.method == "direct":
            u, p = self._solve_direct(Fb)
            self.iterations = 0
        else:
            P0 = None if p0 is None else np.broadcast_to(
                np.asarray(p0, dtype=float), (Fb.shape[0], *ops.shape_p))
            out = [self._solve_pcg(f, None if P0 is None else P0[b]) for b, f in enumerate(Fb)]
            u = np.stack([o[0] for o in out]) if out else np.zeros((0, 3, *ops.shape_u))
            p = np.stack([o[1] for o in out]) if out else np.zeros((0, *ops.shape_p))
            self.iterations = max((o[2] for o in out), default=0)
        return (u, p) if batched else (u[0], p[0])

    def _solve_direct(self, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ops, m = self.ops, F.shape[0]
        xp = namespace(F)
        if m == 0:
            return xp.zeros_like(F), xp.zeros((0, *ops.shape_p), dtype=F.dtype,
                                               device=device(F))
        uF = self.H.solve(F)
        g = -self.ops.divergence(uF).reshape(m, -1)
        p = self.factor.solve(g).reshape(m, *ops.shape_p)
        u = uF + self.H.solve(self.ops.divergence_T(p))
        w = ops.mass_p
        return u, p - (xp.sum(w * p, axis=(1, 2)) / xp.sum(w))[:, None, None]

    def _solve_pcg(self, F: np.ndarray, p0: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray, int]:
        ops = self.ops
        D, DT, H = ops.divergence, ops.divergence_T, self.H.solve
        uF = H(F)
        g = -D(uF)
        p = np.zeros(ops.shape_p) if p0 is None else np.array(p0, dtype=float)
        r = g - D(H(DT(p)))
        gnorm = np.sqrt(np.sum(g * self._precond(g))) if np.any(g) else 0.0
        z = self._precond(r)
        d = z.copy()
        rz = np.sum(r * z)
        tol = self.rtol * gnorm
        # r = -D u for the current iterate: also stop once the divergence at the pressure points
        # is below rtol * U / L (U = max |u| without pressure, L = domain size)
        div_tol = self.rtol * np.abs(uF).max() / ops.mesh.volume ** (1 / 3)
        it = 0
        while np.sqrt(abs(rz)) > tol and np.abs(r / ops.mass_p).max() > div_tol:
            if it >= self.maxiter:
                raise StokesConvergenceError(
                    f"Uzawa-PCG: no convergence in maxiter={self.maxiter} iterations "
                    f"(divergence {np.abs(r / ops.mass_p).max():.3g}, target {div_tol:.3g})")
            Sd = D(H(DT(d)))
            alpha = rz / np.sum(d * Sd)
            p += alpha * d
            r -= alpha * Sd
            z = self._precond(r)
            rz_new = np.sum(r * z)
            d = z + (rz_new / rz) * d
            rz = rz_new
            it += 1
        u = uF + H(DT(p))
        p -= np.sum(ops.mass_p * p) / ops.mass_p.sum()
        return u, p, it

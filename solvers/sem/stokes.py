"""Coupled (unsplit) Stokes solves: (h2 B + nu A) u - D^T p = F, D u = 0.

The pressure Schur complement S = D H^-1 D^T is solved by preconditioned conjugate gradients
(Uzawa) with the Cahouet-Chabard preconditioner nu Mp^-1 + h2 E^-1, where every H^-1 and E^-1 is
a fast-diagonalised extruded solve (``solvers.sem.fast_diag``). ``h2 = 0`` is the steady Stokes
problem; ``h2 = b0 / dt`` the implicit Stokes step of a time stepper, free of splitting error.
"""

from __future__ import annotations

import numpy as np

from .fast_diag import helmholtz_solver, pressure_solver
from .operators import Operators


class StokesConvergenceError(RuntimeError):
    """The Uzawa-PCG iteration did not reach its tolerance."""


class StokesSolver:
    """Coupled Stokes solver for one (mesh, nu, h2); factorizations are cached."""

    def __init__(self, ops: Operators, nu: float, h2: float = 0.0, rtol: float = 1e-12,
                 maxiter: int = 500) -> None:
        if not (np.isfinite(nu) and nu > 0):
            raise ValueError(f"nu={nu!r}: kinematic viscosity must be > 0 (um^2/s)")
        if h2 < 0:
            raise ValueError(f"h2={h2!r}: must be >= 0")
        self.ops, self.nu, self.h2 = ops, float(nu), float(h2)
        self.rtol, self.maxiter = rtol, maxiter
        self.H = helmholtz_solver(ops, nu, h2)
        self.E = pressure_solver(ops) if h2 > 0 else None
        self.iterations = 0

    def _precond(self, r: np.ndarray) -> np.ndarray:
        z = self.nu * r / self.ops.mass_p
        if self.E is not None:
            z = z + self.h2 * self.E.solve(r)
        return z - np.sum(self.ops.mass_p * z) / self.ops.mass_p.sum()

    def solve(self, F: np.ndarray, p0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Solve for (u, p) given the assembled load F (3, n2, nz). On an all-periodic mesh with
        h2 = 0 the mean of F is balanced by a uniform pressure gradient (removed) and u has zero
        mean. Returns p with zero mean."""
        ops = self.ops
        if not np.all(np.isfinite(F)):
            raise ValueError("Stokes load F contains NaN or infinite values")
        if self.H.has_null:
            F = F - (np.sum(F, axis=(1, 2)) / ops.B.sum())[:, None, None] * ops.B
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
        self.iterations = it
        u = uF + H(DT(p))
        p -= np.sum(ops.mass_p * p) / ops.mass_p.sum()
        return u, p

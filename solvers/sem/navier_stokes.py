"""Time integration of the incompressible Navier-Stokes equations on an extruded PN-PN-2 mesh.

    du/dt + (u . grad) u = -grad p + nu lap u + f,   div u = 0      (rho = 1, so mu = nu)

Schemes (``scheme=``):

- ``"projection"``: BDF2/EXT2, convection explicit, viscosity implicit, incremental pressure
  projection (Nek5000 PLAN3 style): H u* = rhs + D^T p^n; E dp = -(b0/dt) D u*;
  u = u* + (dt/b0) B^-1 D^T dp. Splitting error grows with nu dt / h^2.
- ``"coupled"``: the same BDF2/EXT2 step but the Stokes part solved exactly (Uzawa-PCG), no
  splitting error; use it when nu dt / h^2 >> 1.
- ``"quasi_steady"``: steady Stokes at every step (no inertia), for omega a^2 / nu << 1.

Body forces: a constant vector ``forcing`` (a uniform pressure gradient, um/s^2), plus at each
step an optional field at the element GLL quadrature points (``body_force``) or an already
assembled load (``load``, the integral of f against every velocity basis function): the hook the
FCM particles use.

Thermal fluctuations (``kT`` > 0, the thermal energy per unit density, um^5/s^2): every step
adds the random-stress load of fluctuating hydrodynamics (``solvers.sem.fluctuations``), with
covariance (2 kT nu / dt) A, drawn from the generator ``rng``. With kT = 0 (the default) nothing
is drawn and the step is the deterministic one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .fast_diag import helmholtz_solver, pressure_solver
from .fluctuations import check_kT, noise_scale, stochastic_stress
from .mesh import ExtrudedMesh
from .operators import Operators
from .quadrature import element_basis
from .stokes import StokesSolver

BDF = {1: (1.0, (1.0,), (1.0,)), 2: (1.5, (2.0, -0.5), (2.0, -1.0))}
SCHEMES = ("projection", "coupled", "quasi_steady")


class CFLError(ValueError):
    """The time step exceeds the convective stability limit."""


def cfl_message(dt: float, step: int, t: float, cfl: float, cfl_max: float) -> str:
    """Why a step of ``dt`` failed the CFL check, and the longest step that would pass (in
    the solver's own terms: a pump says which of its parameters sets dt)."""
    return (f"dt={dt:.4g} exceeds the convective stability limit at step {step} "
            f"(t={t:.4g}): CFL={cfl:.3g} > cfl_max={cfl_max}; a step of at most "
            f"{dt * cfl_max / cfl:.3g} would pass")


class SimulationBlowUpError(FloatingPointError):
    """The solution became non-finite."""


def operators_for(mesh_or_ops: ExtrudedMesh | Operators) -> Operators:
    """The operators of a mesh (built once per mesh object), or ``ops`` itself."""
    if isinstance(mesh_or_ops, Operators):
        return mesh_or_ops
    return _ops_cache(mesh_or_ops)


_OPS: dict[int, Operators] = {}


def _ops_cache(mesh: ExtrudedMesh) -> Operators:
    key = id(mesh)
    ops = _OPS.get(key)
    if ops is None or ops.mesh is not mesh:
        ops = Operators(mesh)
        _OPS[key] = ops
    return ops


def _check_positive(name: str, value: float, unit: str) -> float:
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name}={value!r}: must be a finite number > 0 ({unit})")
    return float(value)


def set_stepper_parameters(stepper, nu: float, dt: float, forcing: Sequence[float],
                           scheme: str, order: int, convection: bool, cfl_max: float) -> None:
    """Check the parameters of a time stepper (``NavierStokes``, ``BatchNavierStokes``) and set
    them on it: ``nu``, ``dt``, ``forcing``, ``scheme``, ``order``, ``convection`` (never for
    the quasi-steady scheme), ``cfl_max``, and ``dr_min`` (the closest GLL spacing, for the
    CFL number, in reference coordinates)."""
    stepper.nu = _check_positive("nu", nu, "kinematic viscosity, um^2/s")
    stepper.dt = _check_positive("dt", dt, "time step, s")
    if scheme not in SCHEMES:
        raise ValueError(f"scheme={scheme!r}: must be one of {SCHEMES}")
    if order not in BDF:
        raise ValueError(f"order={order!r}: BDF order must be 1 or 2")
    if not (0 < cfl_max <= 2.0):
        raise ValueError(f"cfl_max={cfl_max!r}: must be in (0, 2]")
    stepper.scheme, stepper.order = scheme, int(order)
    stepper.convection = bool(convection) and scheme != "quasi_steady"
    stepper.cfl_max = float(cfl_max)
    stepper.forcing = np.asarray(forcing, dtype=float).reshape(3)
    if not np.all(np.isfinite(stepper.forcing)):
        raise ValueError("forcing: must be finite (um/s^2)")
    z = element_basis(stepper.ops.N)["z"]
    stepper.dr_min = float(z[1] - z[0])


class NavierStokes:
    """BDF/EXT time stepper. ``u`` is (3, n2, nz) on the free velocity nodes (um/s), ``p`` is
    on the Gauss points (um^2/s^2, rho = 1)."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 kT: float = 0.0, rng: np.random.Generator | None = None) -> None:
        """``kT``: thermal energy per unit density (um^5/s^2), 0 for a deterministic flow;
        ``rng``: the generator of the thermal noise (default: a fresh unseeded one)."""
        self.ops = operators_for(mesh)
        set_stepper_parameters(self, nu, dt, forcing, scheme, order, convection, cfl_max)
        self.kT = check_kT(kT)
        self.rng = rng if rng is not None else (np.random.default_rng() if self.kT else None)
        self.noise = stochastic_stress(self.ops) if self.kT else None
        ops = self.ops
        self.t = 0.0
        self.nstep = 0
        self.u = ops.zeros_u()
        self.p = ops.zeros_p()
        self._u_hist: list[np.ndarray] = []
        self._n_hist: list[np.ndarray] = []
        self.cfl = 0.0
        self._stokes: dict[float, StokesSolver] = {}

    # -- state ------------------------------------------------------------------------------
    def set_initial_condition(self, u: np.ndarray, p: np.ndarray | None = None,
                              t: float = 0.0) -> None:
        """Start from velocity u (3, n2, nz) and pressure p; the BDF history restarts."""
        u = np.asarray(u, dtype=float)
        if u.shape != self.u.shape:
            raise ValueError(f"u: shape {u.shape}, expected {self.u.shape}")
        self.u = u.copy()
        self.p = self.ops.zeros_p() if p is None else np.asarray(p, dtype=float).copy()
        self.t = float(t)
        self._u_hist, self._n_hist = [], []

    def get_state(self) -> dict:
        """A snapshot (copies) from which ``set_state`` continues identically (with thermal
        noise: given the same state of ``rng``, which is not part of it)."""
        return {"u": self.u.copy(), "p": self.p.copy(), "t": self.t, "nstep": self.nstep,
                "u_hist": [a.copy() for a in self._u_hist],
                "n_hist": [a.copy() for a in self._n_hist]}

    def set_state(self, state: dict) -> None:
        """Continue from a ``get_state`` snapshot."""
        self.u, self.p = state["u"].copy(), state["p"].copy()
        self.t, self.nstep = float(state["t"]), int(state["nstep"])
        self._u_hist = [a.copy() for a in state["u_hist"]]
        self._n_hist = [a.copy() for a in state["n_hist"]]

    # -- physics ----------------------------------------------------------------------------
    def convective_load(self, u: np.ndarray) -> tuple[np.ndarray, float]:
        """Assembled -(u . grad) u and the CFL number (see ``cfl_number``)."""
        Nc, smax = self.ops.convective_load(u)
        return Nc, float(self.dt * smax / self.dr_min)

    def cfl_number(self, u: np.ndarray | None = None) -> float:
        """dt * max(|u . grad r| + |u . grad s| + |u . grad t|) / dr_min over all GLL points
        (Nek5000's definition: reference coordinates, dr_min the closest GLL spacing)."""
        _, speed = self.ops.advection_local(self.ops.to_local(self.u if u is None else u))
        return float(self.dt * speed.max() / self.dr_min)

    def _stokes_solver(self, h2: float) -> StokesSolver:
        s = self._stokes.get(h2)
        if s is None:
            s = StokesSolver(self.ops, self.nu, h2)
            self._stokes[h2] = s
        return s

    def step(self, body_force: np.ndarray | None = None, load: np.ndarray | None = None
             ) -> np.ndarray:
        """Advance one time step. ``body_force``: (3, E2, N+1, N+1, Kz, N+1) at the GLL points
        (um/s^2), ``load``: assembled (3, n2, nz). Both act at the new time level."""
        ops = self.ops
        F = ops.B[None] * self.forcing[:, None, None]
        if body_force is not None:
            F = F + ops.assemble(np.asarray(body_force, dtype=float))
        if load is not None:
            F = F + load
        if not np.all(np.isfinite(F)):
            raise ValueError(f"step {self.nstep + 1}: body force contains NaN or infinite values")
        if self.kT:
            F = F + self.noise.sample([self.rng], noise_scale(self.kT, self.nu, self.dt))[0]
        if self.scheme == "quasi_steady":
            self.u, self.p = self._stokes_solver(0.0).solve(F, p0=self.p)
            return self._finish()
        k = min(self.order, len(self._u_hist) + 1)
        b0, bs, es = BDF[k]
        hist_u = [self.u] + self._u_hist[: k - 1]
        rhs = F + ops.B[None] * (sum(b * h for b, h in zip(bs, hist_u)) / self.dt)
        if self.convection:
            Nc, self.cfl = self.convective_load(self.u)
            if self.cfl > self.cfl_max:
                raise CFLError(cfl_message(self.dt, self.nstep + 1, self.t, self.cfl,
                                           self.cfl_max))
            hist_n = [Nc] + self._n_hist[: k - 1]
            rhs = rhs + sum(e * h for e, h in zip(es, hist_n))
            self._n_hist = hist_n[: self.order - 1]
        self._u_hist = hist_u[: self.order - 1]
        h2 = b0 / self.dt
        if self.scheme == "coupled":
            self.u, self.p = self._stokes_solver(h2).solve(rhs, p0=self.p)
        else:
            H = helmholtz_solver(ops, self.nu, h2)
            E = pressure_solver(ops)
            us = H.solve(rhs + ops.divergence_T(self.p))
            dp = E.solve(-h2 * ops.divergence(us))
            self.u = us + ops.divergence_T(dp) / (h2 * ops.B[None])
            self.p = self.p + dp
        return self._finish()

    def _finish(self) -> np.ndarray:
        self.nstep += 1
        self.t += self.dt
        if not (np.all(np.isfinite(self.u)) and np.all(np.isfinite(self.p))):
            raise SimulationBlowUpError(
                f"the flow blew up at step {self.nstep} (t={self.t:.4g}): non-finite velocity "
                f"or pressure (last CFL {self.cfl:.3g}); reduce dt or the forcing")
        return self.u

    def run(self, n_steps: int) -> np.ndarray:
        for _ in range(int(n_steps)):
            self.step()
        return self.u

    def flux(self) -> float:
        """Q = (1/L1) int u1 dV (um^3/s)."""
        return self.ops.flux_volume(self.u)


def solve_stokes(mesh: ExtrudedMesh | Operators, nu: float,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), body_force: np.ndarray | None = None,
                 load: np.ndarray | None = None, rtol: float = 1e-12
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Steady Stokes: -nu lap u + grad p = f, div u = 0. Returns (u, p)."""
    ops = operators_for(mesh)
    F = ops.B[None] * np.asarray(forcing, dtype=float).reshape(3)[:, None, None]
    if body_force is not None:
        F = F + ops.assemble(np.asarray(body_force, dtype=float))
    if load is not None:
        F = F + load
    # a one-off solve: PCG, not the dense factor the quasi-steady stepper reuses
    return StokesSolver(ops, nu, 0.0, rtol=rtol, method="pcg").solve(F)

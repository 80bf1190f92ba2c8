"""Linearized fluctuating hydrodynamics for the unsteady schemes: the velocity is the sum of a
deterministic flow and a thermal fluctuation, u = u_det + u_th, where

- u_det solves the Navier-Stokes equations with the body forces (``NavierStokes``, kT = 0),
  advected by itself;
- u_th solves the unsteady Stokes equations with the random stress only (``NavierStokes`` with
  kT > 0 and no convection), the same scheme and time step.

The random stress enters exactly as in ``NavierStokes(kT=...)`` (covariance (2 kT nu / dt) A);
what the linearization leaves out is the advection by and of the fluctuations. In water it is
negligible (the thermal Reynolds number of a 0.5 um cell, (kT / rho)^(1/2) h^(-1/2) / nu, is
about 3e-3), but with the seed's nu = 1 um^2/s at a Peclet number of 30 the grid-scale thermal
velocity (about (kT / B_node)^(1/2), tens of um/s) would violate the convective CFL limit by a
factor of ten at the seed's time step: the full nonlinear fluctuating equations are then
neither feasible nor the physics of the colloids in water. The quasi-steady scheme is linear
and needs no split (``NavierStokes`` with kT adds the load directly).

``fluid_stepper`` / ``batch_fluid_stepper`` give the stepper a pump uses: the plain one without
noise or in the quasi-steady scheme, the split one otherwise. Both have the interface of
``NavierStokes`` / ``BatchNavierStokes`` that ``solvers.fcm`` reads.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .batched import BatchNavierStokes
from .mesh import ExtrudedMesh
from .navier_stokes import NavierStokes
from .operators import Operators


class ThermalFlow:
    """u = u_det + u_th for one flow (module docstring); ``u``, ``p`` the totals, ``cfl`` that
    of u_det (the advecting velocity)."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 kT: float = 0.0, rng: np.random.Generator | None = None) -> None:
        self.det = NavierStokes(mesh, nu, dt, forcing, scheme, order, convection, cfl_max)
        self.th = NavierStokes(self.det.ops, nu, dt, (0.0, 0.0, 0.0), scheme, order, False,
                               cfl_max, kT=kT, rng=rng)
        self.ops, self.nu, self.dt = self.det.ops, self.det.nu, self.det.dt
        self.scheme, self.kT = scheme, self.th.kT
        self.u = self.det.u + self.th.u

    @property
    def rng(self) -> np.random.Generator:
        return self.th.rng

    @rng.setter
    def rng(self, value: np.random.Generator) -> None:
        self.th.rng = value

    @property
    def p(self) -> np.ndarray:
        return self.det.p + self.th.p

    @property
    def t(self) -> float:
        return self.det.t

    @property
    def nstep(self) -> int:
        return self.det.nstep

    @property
    def cfl(self) -> float:
        return self.det.cfl

    @property
    def cfl_max(self) -> float:
        return self.det.cfl_max

    def step(self, body_force: np.ndarray | None = None, load: np.ndarray | None = None
             ) -> np.ndarray:
        """Advance both parts one step (the loads act on u_det); returns the total u."""
        self.det.step(body_force=body_force, load=load)
        self.th.step()
        self.u = self.det.u + self.th.u
        return self.u

    def flux(self) -> float:
        """Q = (1/L1) int u1 dV of the total velocity (um^3/s)."""
        return self.ops.flux_volume(self.u)

    def get_state(self) -> dict:
        """The deterministic part's snapshot (the keys of ``NavierStokes.get_state``) with
        the thermal part's under ``"thermal"``."""
        return {**self.det.get_state(), "thermal": self.th.get_state()}

    def set_state(self, state: dict) -> None:
        self.det.set_state(state)
        self.th.set_state(state["thermal"])
        self.u = self.det.u + self.th.u


class BatchThermalFlow:
    """u = u_det + u_th for B flows in lockstep (``BatchNavierStokes`` twice); a flow fails
    when its deterministic part does (or its thermal part blows up) and both restart."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float, batch: int,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 threads: int = 1, kT: float = 0.0, rngs: list | None = None) -> None:
        self.det = BatchNavierStokes(mesh, nu, dt, batch, forcing, scheme, order, convection,
                                     cfl_max, threads=threads)
        self.th = BatchNavierStokes(self.det.ops, nu, dt, batch, (0.0, 0.0, 0.0), scheme,
                                    order, False, cfl_max, threads=threads, kT=kT, rngs=rngs)
        self.ops, self.nu, self.dt, self.B = self.det.ops, self.det.nu, self.det.dt, batch
        self.scheme, self.kT = scheme, self.th.kT
        self.u = self.det.u + self.th.u
        self.reasons: list[str | None] = [None] * batch

    @property
    def rngs(self) -> list:
        return self.th.rngs

    @rngs.setter
    def rngs(self, value: list) -> None:
        self.th.rngs = value

    @property
    def p(self) -> np.ndarray:
        return self.det.p + self.th.p

    @property
    def t(self) -> np.ndarray:
        return self.det.t

    @property
    def nstep(self) -> np.ndarray:
        return self.det.nstep

    @property
    def cfl(self) -> np.ndarray:
        return self.det.cfl

    @property
    def cfl_max(self) -> float:
        return self.det.cfl_max

    def reset(self, which: np.ndarray | None = None) -> None:
        self.det.reset(which)
        self.th.reset(which)
        self.u = self.det.u + self.th.u

    def step(self, load: np.ndarray | None = None) -> np.ndarray:
        """Advance every flow; returns the mask of those that failed (``reasons``)."""
        bad = self.det.step(load=load)
        bad_th = self.th.step()
        self.reasons = [r if r is not None else rt
                        for r, rt in zip(self.det.reasons, self.th.reasons)]
        either = bad | bad_th
        if either.any():
            self.det.reset(either)
            self.th.reset(either)
        self.u = self.det.u + self.th.u
        return either

    def flux(self) -> np.ndarray:
        """Q of every flow's total velocity (B,), um^3/s."""
        return np.sum(self.ops.B * self.u[:, 0], axis=(-2, -1)) / self.ops.mesh.L1

    def get_state(self, i: int) -> dict:
        return {**self.det.get_state(i), "thermal": self.th.get_state(i)}

    def set_state(self, i: int, state: dict) -> None:
        self.det.set_state(i, state)
        self.th.set_state(i, state["thermal"])
        self.u[i] = self.det.u[i] + self.th.u[i]

    def set_state_from_single(self, i: int, state: dict) -> None:
        """Continue flow ``i`` from a ``ThermalFlow.get_state`` snapshot."""
        self.det.set_state_from_single(i, state)
        self.th.set_state_from_single(i, state["thermal"])
        self.u[i] = self.det.u[i] + self.th.u[i]


def fluid_stepper(mesh: ExtrudedMesh | Operators, nu: float, dt: float,
                  scheme: str = "projection", kT: float = 0.0,
                  rng: np.random.Generator | None = None, **kwargs
                  ) -> NavierStokes | ThermalFlow:
    """The fluid of a pump: ``NavierStokes`` (with the noise in its load when kT > 0 in the
    quasi-steady scheme), or ``ThermalFlow`` for kT > 0 in an unsteady scheme."""
    if kT and scheme != "quasi_steady":
        return ThermalFlow(mesh, nu, dt, scheme=scheme, kT=kT, rng=rng, **kwargs)
    return NavierStokes(mesh, nu, dt, scheme=scheme, kT=kT, rng=rng, **kwargs)


def batch_fluid_stepper(mesh: ExtrudedMesh | Operators, nu: float, dt: float, batch: int,
                        scheme: str = "projection", kT: float = 0.0, rngs: list | None = None,
                        **kwargs) -> BatchNavierStokes | BatchThermalFlow:
    """``fluid_stepper`` for B flows in lockstep."""
    if kT and scheme != "quasi_steady":
        return BatchThermalFlow(mesh, nu, dt, batch, scheme=scheme, kT=kT, rngs=rngs, **kwargs)
    return BatchNavierStokes(mesh, nu, dt, batch, scheme=scheme, kT=kT, rngs=rngs, **kwargs)

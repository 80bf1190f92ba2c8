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
from dataclasses import dataclass

import numpy as np

from ..backend import Backend, to_host
from .mesh import ExtrudedMesh
from .navier_stokes import BatchNavierStokes, FlowState, FlowView, NavierStokes
from .operators import Operators

__all__ = ["BatchThermalFlow", "ThermalFlow", "ThermalFlowState", "batch_fluid_stepper",
           "flow_view", "fluid_stepper"]


@dataclass
class ThermalFlowState:
    """A snapshot of one flow u_det + u_th: the ``FlowState`` of each part."""

    flow: FlowState
    thermal: FlowState

    def check(self, flows: BatchThermalFlow) -> None:
        self.flow.check(flows.det)
        self.thermal.check(flows.th)


class BatchThermalFlow:
    """u = u_det + u_th for B flows in lockstep (``BatchNavierStokes`` twice; module
    docstring); ``u``, ``p`` the totals, ``cfl`` and ``substeps`` those of u_det (the advecting
    velocity; u_th, not advected, never needs sub-steps). A flow fails when its deterministic
    part does (or its thermal part blows up) and both restart."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float, batch: int = 1,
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
        self.failures: list[Exception | None] = [None] * batch

    @property
    def reasons(self) -> list[str | None]:
        return [None if e is None else f"{type(e).__name__}: {e}" for e in self.failures]

    @property
    def backend(self) -> Backend:
        return self.det.backend

    def use_backend(self, backend: str | Backend, device: str | None = None,
                    dtype: str = "float64") -> None:
        """Both parts on ``backend`` (``BatchNavierStokes.use_backend``); the noise is drawn
        on the host from the same generators, so the backends see the same draws."""
        self.det.use_backend(backend, device, dtype)
        self.th.use_backend(self.det.backend)
        self.u = self.det.u + self.th.u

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

    @property
    def substeps(self) -> np.ndarray:
        return self.det.substeps

    @property
    def time_step(self):
        return self.det.time_step

    def differentiate_in(self, nu=None, dt=None) -> None:
        """``BatchNavierStokes.differentiate_in`` of both parts."""
        self.det.differentiate_in(nu, dt)
        self.th.differentiate_in(nu, dt)

    def tensors(self) -> dict:
        """Both parts' fields (``BatchNavierStokes.tensors``), as "det.NAME" and "th.NAME"."""
        return {f"{part}.{k}": v for part in ("det", "th")
                for k, v in getattr(self, part).tensors().items()}

    def set_tensors(self, values: dict) -> None:
        """Replace fields of either part (names of ``tensors``)."""
        for part in ("det", "th"):
            own = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith(part + ".")}
            if own:
                getattr(self, part).set_tensors(own)
        self.u = self.det.u + self.th.u

    def reset(self, which: np.ndarray | None = None) -> None:
        self.det.reset(which)
        self.th.reset(which)
        self.u = self.det.u + self.th.u

    def step(self, load: np.ndarray | None = None, which: np.ndarray | None = None,
             defer: bool = False) -> np.ndarray | None:
        """Advance the flows ``which`` (default all); returns the mask of those that failed
        (``failures``). ``defer``: as ``BatchNavierStokes.step`` (``pending`` holds both
        parts' checks, ``settle`` finishes)."""
        self.det.step(load=load, which=which, defer=True)
        self.th.step(which=which, defer=True)
        self.u = self.det.u + self.th.u
        self._split = len(self.det.pending)
        self.pending = (*self.det.pending, *self.th.pending)
        return None if defer else self.settle(to_host(*self.pending))

    def settle(self, checks: np.ndarray) -> np.ndarray:
        """Finish the step of both parts from the host copy of ``pending``; returns the mask
        of the flows that failed in either (both parts restart them)."""
        k = self._split
        bad, bad_th = self.det.settle(checks[:k]), self.th.settle(checks[k:])
        self.failures = [e if e is not None else et
                         for e, et in zip(self.det.failures, self.th.failures)]
        either = bad | bad_th
        if either.any():
            self.det.reset(either)
            self.th.reset(either)
            self.u = self.det.u + self.th.u
        return either

    def flux(self) -> np.ndarray:
        """Q of every flow's total velocity (B,), um^3/s."""
        return self.det.flux() + self.th.flux()

    def get_state(self, i: int) -> ThermalFlowState:
        return ThermalFlowState(self.det.get_state(i), self.th.get_state(i))

    def check_state(self, state) -> None:
        """ValueError unless ``state`` is a ``ThermalFlowState`` that fits these flows."""
        if not isinstance(state, ThermalFlowState):
            raise ValueError(f"snapshot: the fluid must be a ThermalFlowState (the get_state "
                             f"of a flow with linearized fluctuations), got "
                             f"{type(state).__name__}")
        state.check(self)

    def set_state(self, i: int, state: ThermalFlowState) -> None:
        self.check_state(state)
        self.det.set_state(i, state.flow)
        self.th.set_state(i, state.thermal)
        self.u = self.det.u + self.th.u


class ThermalFlow(FlowView):
    """One flow u = u_det + u_th: ``BatchThermalFlow`` with B = 1 (``FlowView``)."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 kT: float = 0.0, rng: np.random.Generator | None = None) -> None:
        self.flows = BatchThermalFlow(mesh, nu, dt, 1, forcing, scheme, order, convection,
                                      cfl_max, kT=kT, rngs=None if rng is None else [rng])


def fluid_stepper(mesh: ExtrudedMesh | Operators, nu: float, dt: float,
                  scheme: str = "projection", kT: float = 0.0,
                  rng: np.random.Generator | None = None, **kwargs
                  ) -> NavierStokes | ThermalFlow:
    """The fluid of a pump: ``NavierStokes`` (with the noise in its load when kT > 0 in the
    quasi-steady scheme), or ``ThermalFlow`` for kT > 0 in an unsteady scheme."""
    if kT and scheme != "quasi_steady":
        return ThermalFlow(mesh, nu, dt, scheme=scheme, kT=kT, rng=rng, **kwargs)
    return NavierStokes(mesh, nu, dt, scheme=scheme, kT=kT, rng=rng, **kwargs)


def flow_view(flows: BatchNavierStokes | BatchThermalFlow) -> NavierStokes | ThermalFlow:
    """The single flow of the B = 1 stepper ``flows`` (``NavierStokes`` or ``ThermalFlow``,
    sharing its arrays)."""
    if flows.B != 1:
        raise ValueError(f"flows: a view needs one flow, got B={flows.B}")
    cls = ThermalFlow if isinstance(flows, BatchThermalFlow) else NavierStokes
    view = cls.__new__(cls)  # not __init__: the view takes these flows, it builds none
    view.flows = flows
    return view


def batch_fluid_stepper(mesh: ExtrudedMesh | Operators, nu: float, dt: float, batch: int,
                        scheme: str = "projection", kT: float = 0.0, rngs: list | None = None,
                        **kwargs) -> BatchNavierStokes | BatchThermalFlow:
    """``fluid_stepper`` for B flows in lockstep."""
    if kT and scheme != "quasi_steady":
        return BatchThermalFlow(mesh, nu, dt, batch, scheme=scheme, kT=kT, rngs=rngs, **kwargs)
    return BatchNavierStokes(mesh, nu, dt, batch, scheme=scheme, kT=kT, rngs=rngs, **kwargs)

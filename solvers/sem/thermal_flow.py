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

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..backend import Backend, to_host
from .flow_state import FlowBatch, FlowState
from .mesh import ExtrudedMesh
from .navier_stokes import BatchNavierStokes, FlowView, Holder, NavierStokes, PendingStep
from .operators import Operators

__all__ = ["BatchThermalFlow", "ThermalFlow", "ThermalFlowBatch", "ThermalFlowState",
           "batch_fluid_stepper", "flow_view", "fluid_stepper"]


@dataclass
class ThermalFlowState:
    """A snapshot of one flow u_det + u_th: the ``FlowState`` of each part."""

    flow: FlowState
    thermal: FlowState

    def check(self, flows: BatchThermalFlow) -> None:
        self.flow.check(flows.det)
        self.thermal.check(flows.th)


@dataclass
class ThermalFlowBatch:
    """The state of B flows u = u_det + u_th, a value: the ``FlowBatch`` of each part,
    ``flow`` (u_det) and ``thermal`` (u_th), and ``u`` their sum; ``t``, ``nstep``, ``cfl``
    and ``substeps`` are those of u_det (the advecting velocity), ``failures`` either
    part's."""

    flow: FlowBatch
    thermal: FlowBatch
    u: object = None
    failures: tuple = ()

    def __post_init__(self) -> None:
        if self.u is None:
            self.u = self.flow.u + self.thermal.u
        if not self.failures:
            self.failures = tuple(e if e is not None else et for e, et in zip(
                self.flow.failures, self.thermal.failures, strict=True))

    B = property(lambda self: self.flow.B)
    p = property(lambda self: self.flow.p + self.thermal.p)
    t = property(lambda self: self.flow.t)
    nstep = property(lambda self: self.flow.nstep)
    cfl = property(lambda self: self.flow.cfl)
    substeps = property(lambda self: self.flow.substeps)
    reasons = FlowBatch.reasons

    def arrays(self) -> dict:
        """Both parts' backend arrays, as "flow.NAME" and "thermal.NAME"."""
        return {f"{part}.{k}": v for part in ("flow", "thermal")
                for k, v in getattr(self, part).arrays().items()}

    def map(self, fn: Callable) -> ThermalFlowBatch:
        """``FlowBatch.map`` of both parts."""
        return ThermalFlowBatch(self.flow.map(fn), self.thermal.map(fn))

    def replace(self, **changes) -> ThermalFlowBatch:
        """A new state with ``changes`` (``flow``, ``thermal``; ``conv=None`` forgets the
        kept convective load of u_det)."""
        if "conv" in changes:
            changes.setdefault("flow", self.flow.replace(conv=changes.pop("conv")))
        return ThermalFlowBatch(changes.get("flow", self.flow),
                                changes.get("thermal", self.thermal))

    def row(self, i: int) -> ThermalFlowState:
        return ThermalFlowState(self.flow.row(i), self.thermal.row(i))


@dataclass
class _ThermalPending:
    det: PendingStep
    th: PendingStep

    @property
    def checks(self) -> tuple:
        return (*self.det.checks, *self.th.checks)

    @property
    def u(self):
        """The new total velocity (``PendingStep.u``)."""
        return self.det.state.u + self.th.state.u


class BatchThermalFlow:
    """u = u_det + u_th for B flows in lockstep (``BatchNavierStokes`` twice; module
    docstring), their state a ``ThermalFlowBatch``. A flow fails when its deterministic part
    does (or its thermal part blows up) and both restart."""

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

    @property
    def backend(self) -> Backend:
        return self.det.backend

    def use_backend(self, backend: str | Backend, device: str | None = None,
                    dtype: str = "float64") -> None:
        """Both parts on ``backend`` (``BatchNavierStokes.use_backend``); the noise is drawn
        on the host from the same generators, so the backends see the same draws."""
        self.det.use_backend(backend, device, dtype)
        self.th.use_backend(self.det.backend)

    @property
    def rngs(self) -> list:
        return self.th.rngs

    @rngs.setter
    def rngs(self, value: list) -> None:
        self.th.rngs = value

    @property
    def cfl_max(self) -> float:
        return self.det.cfl_max

    @property
    def shape_u(self) -> tuple:
        return self.det.shape_u

    @property
    def order(self) -> int:
        return self.det.order

    @property
    def time_step(self):
        return self.det.time_step

    def differentiate_in(self, nu=None, dt=None) -> None:
        """``BatchNavierStokes.differentiate_in`` of both parts."""
        self.det.differentiate_in(nu, dt)
        self.th.differentiate_in(nu, dt)

    def rest(self) -> ThermalFlowBatch:
        return ThermalFlowBatch(self.det.rest(), self.th.rest())

    def convert(self, state: ThermalFlowBatch) -> ThermalFlowBatch:
        return ThermalFlowBatch(self.det.convert(state.flow), self.th.convert(state.thermal))

    def reset(self, state: ThermalFlowBatch, which: np.ndarray | None = None
              ) -> ThermalFlowBatch:
        return ThermalFlowBatch(self.det.reset(state.flow, which),
                                self.th.reset(state.thermal, which), failures=state.failures)

    def select(self, mask: np.ndarray, state: ThermalFlowBatch, other: ThermalFlowBatch
               ) -> ThermalFlowBatch:
        return ThermalFlowBatch(self.det.select(mask, state.flow, other.flow),
                                self.th.select(mask, state.thermal, other.thermal))

    def step(self, state: ThermalFlowBatch, load=None, which: np.ndarray | None = None
             ) -> tuple[ThermalFlowBatch, np.ndarray]:
        """Advance the flows ``which`` (default all) of ``state``; returns the new state and
        the mask of those that failed (its ``failures`` say why). ``begin`` and ``settle``
        are its halves (``BatchNavierStokes.step``)."""
        pending = self.begin(state, load, which)
        return self.settle(pending, to_host(*pending.checks))

    def begin(self, state: ThermalFlowBatch, load=None, which: np.ndarray | None = None
              ) -> _ThermalPending:
        return _ThermalPending(self.det.begin(state.flow, load, which),
                               self.th.begin(state.thermal, None, which))

    def settle(self, pending: _ThermalPending, checks: tuple
               ) -> tuple[ThermalFlowBatch, np.ndarray]:
        """Finish the step of both parts from the host copy of its checks; returns the new
        state and the mask of the flows that failed in either (both parts restart them)."""
        k = len(pending.det.checks)
        (flow, bad), (thermal, bad_th) = (self.det.settle(pending.det, checks[:k]),
                                          self.th.settle(pending.th, checks[k:]))
        failures = tuple(e if e is not None else et
                         for e, et in zip(flow.failures, thermal.failures, strict=True))
        either = bad | bad_th
        if either.any():
            flow, thermal = self.det.reset(flow, either), self.th.reset(thermal, either)
        return ThermalFlowBatch(flow, thermal, failures=failures), either

    def flux(self, state: ThermalFlowBatch) -> np.ndarray:
        """Q of every flow's total velocity (B,), um^3/s."""
        return self.det.flux(state.flow) + self.th.flux(state.thermal)

    def check_state(self, state) -> None:
        """ValueError unless ``state`` is a ``ThermalFlowState`` that fits these flows."""
        if not isinstance(state, ThermalFlowState):
            raise ValueError(f"snapshot: the fluid must be a ThermalFlowState (the get_state "
                             f"of a flow with linearized fluctuations), got "
                             f"{type(state).__name__}")
        state.check(self)

    def set_state(self, state: ThermalFlowBatch, i: int, snapshot: ThermalFlowState
                  ) -> ThermalFlowBatch:
        self.check_state(snapshot)
        return ThermalFlowBatch(self.det.set_state(state.flow, i, snapshot.flow),
                                self.th.set_state(state.thermal, i, snapshot.thermal))


class ThermalFlow(FlowView):
    """One flow u = u_det + u_th: ``BatchThermalFlow`` with B = 1 (``FlowView``)."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 kT: float = 0.0, rng: np.random.Generator | None = None) -> None:
        self.flows = BatchThermalFlow(mesh, nu, dt, 1, forcing, scheme, order, convection,
                                      cfl_max, kT=kT, rngs=None if rng is None else [rng])
        self.holder = Holder(self.flows.rest())


def fluid_stepper(mesh: ExtrudedMesh | Operators, nu: float, dt: float,
                  scheme: str = "projection", kT: float = 0.0,
                  rng: np.random.Generator | None = None, **kwargs
                  ) -> NavierStokes | ThermalFlow:
    """The fluid of a pump: ``NavierStokes`` (with the noise in its load when kT > 0 in the
    quasi-steady scheme), or ``ThermalFlow`` for kT > 0 in an unsteady scheme."""
    if kT and scheme != "quasi_steady":
        return ThermalFlow(mesh, nu, dt, scheme=scheme, kT=kT, rng=rng, **kwargs)
    return NavierStokes(mesh, nu, dt, scheme=scheme, kT=kT, rng=rng, **kwargs)


def flow_view(flows: BatchNavierStokes | BatchThermalFlow, holder: Holder
              ) -> NavierStokes | ThermalFlow:
    """The single flow of the B = 1 stepper ``flows`` (``NavierStokes`` or ``ThermalFlow``)
    whose state ``holder`` holds."""
    cls = ThermalFlow if isinstance(flows, BatchThermalFlow) else NavierStokes
    return cls.over(flows, holder)


def batch_fluid_stepper(mesh: ExtrudedMesh | Operators, nu: float, dt: float, batch: int,
                        scheme: str = "projection", kT: float = 0.0, rngs: list | None = None,
                        **kwargs) -> BatchNavierStokes | BatchThermalFlow:
    """``fluid_stepper`` for B flows in lockstep."""
    if kT and scheme != "quasi_steady":
        return BatchThermalFlow(mesh, nu, dt, batch, scheme=scheme, kT=kT, rngs=rngs, **kwargs)
    return BatchNavierStokes(mesh, nu, dt, batch, scheme=scheme, kT=kT, rngs=rngs, **kwargs)

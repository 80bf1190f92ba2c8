"""The state of B FCM simulations as a value: ``FCMBatch``, what
``BatchFCMSimulation.step(state) -> (state, failed)`` reads and returns, and ``FCMState``,
the snapshot of one of its simulations (host copies). A step never changes a state in place:
the state before a step stays what it was."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..backend import to_numpy

__all__ = ["FCMBatch", "FCMState", "PARTICLE_FIELDS"]

# the particles' fields of the state held in the backend's arrays
PARTICLE_FIELDS = ("Y", "stations", "trap_k", "F_restore", "T_restore", "V", "Omega", "E",
                   "S", "V_prev", "power", "last_forces")


@dataclass
class FCMState:
    """A snapshot of one simulation (copies): its fluid (a ``FlowState`` or
    ``ThermalFlowState``), the particles' positions, trap stations and restoring force and
    torque (Np, 3), their trap stiffnesses (Np,; um^3/s^2), the averaged V, Omega (Np, 3),
    E and the stresslet S (Np, 3, 3), and the previous V of the AB2 step (None before the
    first). ``check`` says whether it fits a simulation."""

    fluid: object
    Y: np.ndarray
    stations: np.ndarray
    F_restore: np.ndarray
    T_restore: np.ndarray
    trap_k: np.ndarray
    V: np.ndarray
    Omega: np.ndarray
    E: np.ndarray
    S: np.ndarray
    V_prev: np.ndarray | None

    def check(self, sim) -> None:
        """ValueError naming the first entry that does not fit ``sim`` (a
        ``BatchFCMSimulation``; its fluid's snapshot checks itself; the particle arrays must
        have the shapes of ``sim``'s particles and be finite)."""
        sim.ns.check_state(self.fluid)
        n = sim.n
        need = {"Y": (n, 3), "stations": (n, 3), "F_restore": (n, 3), "T_restore": (n, 3),
                "trap_k": (n,), "V": (n, 3), "Omega": (n, 3), "E": (n, 3, 3), "S": (n, 3, 3)}
        if self.V_prev is not None:
            need["V_prev"] = (n, 3)
        for name, shape in need.items():
            val = getattr(self, name)
            if np.shape(val) != shape:
                raise ValueError(f"snapshot: particles' {name} has shape {np.shape(val)}, this "
                                 f"simulation needs {shape}")
            if not np.all(np.isfinite(val)):
                raise ValueError(f"snapshot: particles' {name} holds NaN or infinite values")


@dataclass
class FCMBatch:
    """The state of B simulations, a value: ``fluid`` the flows' state (a ``FlowBatch`` or
    ``ThermalFlowBatch``); in the backend's arrays (``PARTICLE_FIELDS``) the positions ``Y``,
    trap ``stations``, restoring force and torque (B, Np, 3), trap stiffnesses ``trap_k``
    (B, Np; um^3/s^2), the averaged ``V``, ``Omega`` (B, Np, 3), ``E`` and the stresslet
    ``S`` (B, Np, 3, 3), the previous V of the AB2 step ``V_prev``, the drive's ``power``
    (B,; um^5/s^3) and ``last_forces`` (B, Np, 3), the monopole forces of the last step; on
    the host ``first`` (B,; no AB2 history yet) and ``failures`` (per simulation the
    exception of its failure in the step that made this state, None where none)."""

    fluid: object
    Y: object
    stations: object
    trap_k: object
    F_restore: object
    T_restore: object
    V: object
    Omega: object
    E: object
    S: object
    V_prev: object
    power: object
    last_forces: object
    first: np.ndarray
    failures: tuple = ()

    @property
    def B(self) -> int:
        return int(self.first.shape[0])

    @property
    def reasons(self) -> list[str | None]:
        """Why each simulation failed in the step that made this state, or None."""
        return [None if e is None else f"{type(e).__name__}: {e}" for e in self.failures]

    def arrays(self) -> dict:
        """The backend's arrays by name: the particles' (``PARTICLE_FIELDS``) and the flows'
        as "fluid.NAME" (on torch what carries gradients from one step to the next)."""
        out = {name: getattr(self, name) for name in PARTICLE_FIELDS}
        out.update({f"fluid.{k}": v for k, v in self.fluid.arrays().items()})
        return out

    def map(self, fn: Callable) -> FCMBatch:
        """The state with ``fn`` applied to each backend array (the fluid's too)."""
        return dataclasses.replace(self, fluid=self.fluid.map(fn),
                                   **{name: fn(getattr(self, name)) for name in PARTICLE_FIELDS})

    def replace(self, **changes) -> FCMBatch:
        """A new state with ``changes`` (field names)."""
        return dataclasses.replace(self, **changes)

    def row(self, i: int) -> FCMState:
        """The snapshot (copies, on the host) of simulation ``i``."""
        def copy(x):  # on the host (a tensor detached)
            return np.array(to_numpy(x[i]))

        return FCMState(self.fluid.row(i), copy(self.Y), copy(self.stations),
                        copy(self.F_restore), copy(self.T_restore), copy(self.trap_k),
                        copy(self.V), copy(self.Omega), copy(self.E), copy(self.S),
                        None if self.first[i] else copy(self.V_prev))

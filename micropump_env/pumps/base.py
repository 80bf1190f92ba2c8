"""What a pump is: fluid and FCM particles on a mesh, advanced step by step, with the flux
history Q(t) and state snapshots. ``PeristalticPump`` and ``GearPump`` build on it.

Units: um, s, rho = 1 (forces in um^4/s^2). Flux Q = (1/L1) int u1 dV (um^3/s).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np

from solvers.fcm import FCMSimulation, Particles
from solvers.sem import ExtrudedMesh, Operators

_OPERATORS: dict = {}


def shared_operators(key: tuple, build: Callable[[], ExtrudedMesh]) -> Operators:
    """Operators (and through them the cached factorizations) shared by every pump on the same
    mesh; ``key`` names the mesh, ``build`` makes it the first time."""
    ops = _OPERATORS.get(key)
    if ops is None:
        ops = Operators(build())
        _OPERATORS[key] = ops
    return ops


class Pump:
    """Base of the pumps. Subclasses set ``cfg``, ``ops``, ``dt``, ``steps_per_period`` and
    ``omega``, build ``particles`` and ``sim`` in ``reset``, and may hook ``_before_step`` /
    ``_after_step`` and add to the snapshot through ``_extra_state`` / ``_set_extra_state``."""

    cfg: object
    ops: Operators
    dt: float
    steps_per_period: int
    particles: Particles
    sim: FCMSimulation

    @property
    def mesh(self) -> ExtrudedMesh:
        return self.ops.mesh

    @property
    def omega(self) -> float:
        """Drive frequency (rad/s)."""
        return float(self.cfg.omega)

    @property
    def period(self) -> float:
        """Drive period T (s)."""
        return float(self.cfg.period)

    @property
    def a3omega(self) -> float:
        """The flux unit a^3 omega (um^3/s)."""
        return float(self.cfg.a**3 * self.cfg.omega)

    @property
    def t(self) -> float:
        """Simulated time (s)."""
        return self.sim.ns.t

    def _start_histories(self) -> None:
        self.t_hist: list[float] = []
        self.Q_hist: list[float] = []

    # -- running ---------------------------------------------------------------------------
    def _before_step(self) -> None:
        pass

    def _after_step(self) -> None:
        pass

    def advance(self, n_steps: int) -> np.ndarray:
        """Advance ``n_steps`` fluid steps; returns the Q samples (um^3/s) of these steps."""
        out = np.empty(int(n_steps))
        for k in range(int(n_steps)):
            self._before_step()
            self.sim.step()
            out[k] = self.sim.ns.flux()
            self.t_hist.append(self.t)
            self.Q_hist.append(out[k])
            self._after_step()
        return out

    def run_periods(self, periods: float) -> None:
        """Advance a whole number of fluid steps closest to ``periods`` drive periods."""
        self.advance(int(round(periods * self.steps_per_period)))

    def mean_Q(self, last_periods: int) -> float:
        """Time average of Q over the last ``last_periods`` whole periods (um^3/s)."""
        if int(last_periods) != last_periods or last_periods < 1:
            raise ValueError(f"last_periods={last_periods!r}: must be an integer >= 1")
        n = int(last_periods) * self.steps_per_period
        if n > len(self.Q_hist):
            ran = len(self.Q_hist) / self.steps_per_period
            raise ValueError(f"last_periods={last_periods}: needs {n} flux samples, the pump "
                             f"has {len(self.Q_hist)} ({ran:.3g} periods)")
        return float(np.mean(self.Q_hist[-n:]))

    def Q_over_a3omega(self, last_periods: int) -> float:
        """``mean_Q`` in units of a^3 omega."""
        return self.mean_Q(last_periods) / self.a3omega

    # -- snapshots -------------------------------------------------------------------------
    def get_state(self) -> dict:
        """A snapshot (copies) from which ``set_state`` continues identically: fluid, particles,
        flux history and the pump's own drive state."""
        return {"sim": self.sim.get_state(), "t_hist": list(self.t_hist),
                "Q_hist": list(self.Q_hist), "extra": copy.deepcopy(self._extra_state())}

    def set_state(self, state: dict) -> None:
        """Continue from a ``get_state`` snapshot of a pump of the same configuration."""
        self.sim.set_state(state["sim"])
        self.t_hist, self.Q_hist = list(state["t_hist"]), list(state["Q_hist"])
        self._set_extra_state(copy.deepcopy(state["extra"]))

    def _extra_state(self) -> dict:
        return {}

    def _set_extra_state(self, extra: dict) -> None:
        pass

"""The state of B pumps as a value: ``PumpBatch``, what ``BatchPump.step_state(state) ->
(state, failed)`` reads and returns: the simulations' state (an ``FCMBatch``: fluid and
particles) and the drive's own arrays (the action drive, a gear's pair angles and spin
rates), with the flux after the last step. A step never changes the state it starts from."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["PumpBatch"]


@dataclass
class PumpBatch:
    """The state of B pumps, a value: ``sim`` the simulations' (``FCMBatch``), ``drive`` the
    drive's own arrays by name (each (B, ...), the backend's; None where unset, e.g. the
    paper's drive without an action drive), ``Q`` the flux of each pump after the last step
    (B,; um^3/s; None before the first)."""

    sim: object
    drive: dict
    Q: object = None

    def arrays(self) -> dict:
        """The backend's arrays by name: the simulations' as "sim.NAME", the drive's by their
        names, and "Q" (on torch what carries gradients from one step to the next)."""
        out = {f"sim.{k}": v for k, v in self.sim.arrays().items()}
        if self.Q is not None:
            out["Q"] = self.Q
        out.update({k: v for k, v in self.drive.items() if v is not None})
        return out

    def map(self, fn: Callable) -> PumpBatch:
        """The state with ``fn`` applied to every backend array (``arrays``)."""
        return PumpBatch(self.sim.map(fn),
                         {k: None if v is None else fn(v) for k, v in self.drive.items()},
                         None if self.Q is None else fn(self.Q))

    def replace(self, **changes) -> PumpBatch:
        """A new state with ``changes`` (``sim``, ``Q``, or drive arrays by name)."""
        drive = {k: changes.pop(k) for k in list(changes) if k in self.drive}
        out = dataclasses.replace(self, **changes)
        if drive:
            out.drive = {**out.drive, **drive}
        return out

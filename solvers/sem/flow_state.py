"""The state of B flows as a value: ``FlowBatch``, what the steppers of ``navier_stokes`` read
and return (``BatchNavierStokes.step(state, load) -> (state, failed)``), and ``FlowState``,
the snapshot of one of its flows (host copies, what ``get_state`` hands out and a saved
snapshot holds).

A ``FlowBatch`` is never changed in place by the steppers: a step returns a new one, so the
state before a step stays what it was (a checkpoint, the start of a re-run, the comparison of
two branches). Its fields are the backend's arrays with the batch as their first axis (numpy
arrays, or tensors on the torch backend, which then carry the autograd graph from one step to
the next) and the host bookkeeping of each flow (time, step count, BDF/EXT history).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..backend import array_version, to_numpy

__all__ = ["FLOW_FIELDS", "FlowBatch", "FlowState"]

# the fields a step reads and replaces that live in the backend's arrays
FLOW_FIELDS = ("u", "p", "u_prev", "n_prev", "gp")


def _host_copy(x) -> np.ndarray:
    """A numpy copy of ``x`` (a numpy array, or a tensor: detached, on the host)."""
    return np.array(to_numpy(x))


@dataclass
class FlowState:
    """A snapshot of one flow (copies), from which ``set_state`` continues identically (with
    thermal noise: given the same generator state, which is not part of it). ``u_prev``,
    ``n_prev``: the velocity and convective load of the step before (the BDF/EXT history,
    ``n_hist`` of its levels held: 0 after a restart), ``h_prev`` that step's length (s);
    ``gp`` the pressure's load D^T p (the projection scheme keeps it across steps: D^T is
    linear, so D^T p^{n+1} = D^T p^n + D^T dp costs no product; None in a snapshot of an older
    version: then computed from ``p``)."""

    u: np.ndarray
    p: np.ndarray
    t: float
    nstep: int
    u_prev: np.ndarray
    n_prev: np.ndarray
    n_hist: int
    h_prev: float
    gp: np.ndarray | None = None  # D^T p, the pressure's load (None: computed from p)

    def check(self, flows) -> None:
        """ValueError naming the first entry that does not fit ``flows`` (a
        ``BatchNavierStokes``: shapes, finite values, a history of this flow)."""
        shape_u, shape_p = (3, *flows.ops.shape_u), tuple(flows.ops.shape_p)
        need = {"u": shape_u, "p": shape_p, "u_prev": shape_u, "n_prev": shape_u}
        if self.gp is not None:
            need["gp"] = shape_u
        for name, shape in need.items():
            val = getattr(self, name)
            if np.shape(val) != shape:
                raise ValueError(f"snapshot: fluid {name} has shape "
                                 f"{np.shape(val)}, this flow needs {shape}")
            # a blown-up state would step on as NaN (the particles' check does the same)
            if not np.all(np.isfinite(val)):
                raise ValueError(f"snapshot: fluid {name} holds NaN or infinite values")
        if not (0 <= int(self.n_hist) < flows.order and np.isfinite(self.t)
                and int(self.nstep) >= 0 and self.h_prev >= 0):
            raise ValueError(f"snapshot: fluid history (n_hist {self.n_hist}, t {self.t}, "
                             f"nstep {self.nstep}, h_prev {self.h_prev}) is not of this flow")


@dataclass
class FlowBatch:
    """The state of B flows, a value (module docstring). Backend arrays (``FLOW_FIELDS``):
    ``u`` (B, 3, n2, nz) on the free velocity nodes (um/s), ``p`` (B, np2, npz) on the Gauss
    points (um^2/s^2, rho = 1), ``u_prev`` and ``n_prev`` the velocity and convective load of
    the step before (the BDF/EXT history), ``gp`` the pressure's load D^T p. Host arrays
    (B,): ``t`` (s), ``nstep``, ``n_hist`` (history levels held, 0 after a restart),
    ``h_prev`` (the last sub-step's length, s), ``cfl`` (the CFL number of the last step's
    first sub-step), ``substeps`` (the sub-steps of the last step). ``failures``: per flow
    the exception of its failure in the step that made this state (None: none). ``conv``:
    the convective load of ``u`` and each flow's largest speed, as the step that made it
    computed them with its checks (the next step's explicit term: no second evaluation),
    with the ``u`` they belong to; None where not known."""

    u: object
    p: object
    u_prev: object
    n_prev: object
    gp: object
    t: np.ndarray
    nstep: np.ndarray
    n_hist: np.ndarray
    h_prev: np.ndarray
    cfl: np.ndarray
    substeps: np.ndarray
    failures: tuple = ()
    conv: tuple | None = None  # (Nc, smax on the host, the u they are of, its version)

    @property
    def B(self) -> int:
        """The number of flows."""
        return int(self.t.shape[0])

    @property
    def reasons(self) -> list[str | None]:
        """Why each flow failed in the step that made this state: "ExceptionName: message",
        None where it did not."""
        return [None if e is None else f"{type(e).__name__}: {e}" for e in self.failures]

    def arrays(self) -> dict:
        """The backend's arrays of the state by name (``FLOW_FIELDS``): on torch what carries
        gradients from one step to the next."""
        return {name: getattr(self, name) for name in FLOW_FIELDS}

    def replace(self, **changes) -> FlowBatch:
        """A new state with ``changes`` (field names); the kept convective load goes with a
        new velocity."""
        if "u" in changes and "conv" not in changes:
            changes["conv"] = None
        return dataclasses.replace(self, **changes)

    def map(self, fn: Callable) -> FlowBatch:
        """The state with ``fn`` applied to each of its backend arrays (e.g. ``detached``:
        the values kept, the graph cut), the host bookkeeping shared. The kept convective
        load is not carried over (the next step computes it from the mapped velocity: a
        function of it, so that gradients reach the velocity through it)."""
        return dataclasses.replace(self, conv=None, **{name: fn(getattr(self, name))
                                                      for name in FLOW_FIELDS})

    def kept_convection(self) -> tuple | None:
        """(Nc, smax) of the current velocity where the step that made the state computed
        them (the same array, not changed in place since); None otherwise."""
        conv = self.conv
        if (conv is not None and conv[1] is not None and conv[2] is self.u
                and conv[3] == array_version(self.u)):
            return conv[0], conv[1]
        return None

    def copy_host(self) -> FlowBatch:
        """A state sharing the backend's arrays, with its own copies of the host bookkeeping
        (what a step then writes into: the state it started from stays as it was)."""
        # the constructor itself (not dataclasses.replace): once per step, its cost shows
        return FlowBatch(self.u, self.p, self.u_prev, self.n_prev, self.gp, self.t.copy(),
                         self.nstep.copy(), self.n_hist.copy(), self.h_prev.copy(),
                         self.cfl.copy(), self.substeps.copy(), tuple(self.failures),
                         self.conv)

    def row(self, i: int) -> FlowState:
        """The snapshot (copies, on the host) of flow ``i``."""
        return FlowState(_host_copy(self.u[i]), _host_copy(self.p[i]), float(self.t[i]),
                         int(self.nstep[i]), _host_copy(self.u_prev[i]),
                         _host_copy(self.n_prev[i]), int(self.n_hist[i]),
                         float(self.h_prev[i]), _host_copy(self.gp[i]))

"""Time integration of the incompressible Navier-Stokes equations on an extruded PN-PN-2 mesh,
batch first: ``BatchNavierStokes`` advances B independent flows of one configuration (mesh,
nu, dt, scheme) in lockstep, and ``NavierStokes`` is its B = 1 case.

    du/dt + (u . grad) u = -grad p + nu lap u + f,   div u = 0      (rho = 1, so mu = nu)

Schemes (``scheme=``):

- ``"projection"``: BDF2/EXT2, convection explicit, viscosity implicit, incremental pressure
  projection (Nek5000 PLAN3 style): H u* = rhs + D^T p^n; E dp = -(b0/h) D u*;
  u = u* + (h/b0) B^-1 D^T dp. Splitting error grows with nu h / dx^2.
- ``"coupled"``: the same BDF2/EXT2 step but the Stokes part solved exactly (Uzawa-PCG), no
  splitting error; use it when nu h / dx^2 >> 1.
- ``"quasi_steady"``: steady Stokes at every step (no inertia), for omega a^2 / nu << 1.

Robust time stepping: a step of ``dt`` whose convective CFL number (from the velocity at its
start, which the explicit convection uses) would pass ``cfl_max`` is cut into sub-steps of
dt / 2^k, the longest that pass, for as long as the flow needs them, and the next step is
nominal again; the time levels dt, 2 dt, ... are kept exactly. The variable-step BDF2/EXT2
coefficients of the step ratio w = h / h_prev (``bdf_ext``) keep second order through every
change; the sub-steps grow back at most by w = 2 from one step to the next (the variable-step
BDF2 is zero-stable for w < 1 + sqrt 2), and never within a step, so that its end is met
exactly (measured on Taylor-Green flow: the error is within about 2 times that of a uniform
step as long as the longest sub-step taken, and falls 3.9 times when cfl_max halves).
``substeps`` counts the sub-steps of the last step per flow; a flow that would need more than
2^``MAX_SUBSTEP_LEVEL`` fails with a ``CFLError``. The decision of a flow depends on that flow
alone: the same alone as in a batch.

Body forces: a constant vector ``forcing`` (a uniform pressure gradient, um/s^2), plus at each
step an optional field at the element GLL quadrature points (``body_force``, the single flow) or
an already assembled load (``load``, the integral of f against every velocity basis function):
the hook the FCM particles use. The load of a step acts over all its sub-steps.

Thermal fluctuations (``kT`` > 0, the thermal energy per unit density, um^5/s^2): every step
(sub-step) of length h adds the random-stress load of fluctuating hydrodynamics
(``solvers.sem.fluctuations``), with covariance (2 kT nu / h) A, drawn from the flow's
generator. With kT = 0 (the default) nothing is drawn and the step is the deterministic one.

Failures: a flow that fails (non-finite load, a CFL limit that sub-stepping cannot meet, a
non-finite result) is reported in the mask ``step`` returns, with its exception object in
``failures`` (``NavierStokes.step`` raises it), and restarted from rest; the others go on.
Every operator and factorized solve acts on the whole stack at once (the fast-diagonalisation
products and the sparse products take all right-hand sides together, the convection kernel runs
in parallel over the batch), so the fixed per-call cost of a small step is paid once for B
flows.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..backend import (
    Backend,
    all_known_true,
    array_version,
    check_scalar_tensor,
    finite_rows,
    freeze,
    get_backend,
    namespace,
    on_backend,
    own_copy,
    replace_rows,
    require_gradients,
    require_support,
    set_rows,
    supports,
    to_host,
    to_numpy,
)
from ..delegate import delegate
from .fast_diag import helmholtz_solver, pressure_solver
from .flow_state import FLOW_FIELDS, FlowBatch, FlowState
from .fluctuations import check_kT, noise_scale, stochastic_stress
from .kernels import step_kernels
from .memory import check_memory
from .mesh import ExtrudedMesh
from .operators import Operators
from .quadrature import element_basis
from .stokes import StokesSolver

__all__ = ["BatchNavierStokes", "CFLError", "DEFAULT_THREADS", "FlowBatch", "FlowState",
           "FlowView", "Holder", "MAX_SUBSTEP_LEVEL", "NavierStokes", "PendingStep", "SCHEMES",
           "SimulationBlowUpError", "bdf_ext", "cfl_message", "operators_for", "solve_stokes"]

SCHEMES = ("projection", "coupled", "quasi_steady")
MAX_SUBSTEP_LEVEL = 6  # a step is cut into at most 2^6 = 64 sub-steps before a flow fails
DEFAULT_THREADS = min(os.cpu_count() or 1, 4)  # threads of a batched step (measured: 2 cores)
_CONTROLLER = []


_BDF1 = (1.0, 1.0, 0.0, 1.0, 0.0)  # bdf_ext(1): b0, b1, b2, e1, e2
_BDF2 = (1.5, 2.0, -0.5, 2.0, -1.0)  # bdf_ext(2, 1)


def bdf_ext(order, w=1.0) -> tuple:
    """(b0, b1, b2, e1, e2) of the BDF/EXT step of ``order`` 1 or 2 after a step ratio
    w = h / h_prev: (b0 u^{n+1} - b1 u^n - b2 u^{n-1}) / h = f^{n+1}, the explicit terms
    extrapolated as e1 N^n + e2 N^{n-1}. w = 1: BDF2 (3/2, 2, -1/2), EXT2 (2, -1). ``order``
    and ``w`` may be arrays (one step per flow)."""
    second = np.asarray(order) == 2
    w = np.asarray(w, dtype=float)
    b1 = np.where(second, 1 + w, 1.0)
    return (np.where(second, (1 + 2 * w) / (1 + w), 1.0), b1,
            np.where(second, -w * w / (1 + w), 0.0), b1, np.where(second, -w, 0.0))


class CFLError(ValueError):
    """The time step exceeds the convective stability limit: ``cfl`` the CFL number of a
    whole step, ``cfl_max`` the limit (None where not known)."""

    def __init__(self, message: str, cfl: float | None = None,
                 cfl_max: float | None = None) -> None:
        super().__init__(message)
        self.cfl, self.cfl_max = cfl, cfl_max


def cfl_message(dt: float, step: int, t: float, cfl: float, cfl_max: float) -> str:
    """Why a step of ``dt`` failed the CFL check, and the longest step that would pass (in
    the solver's own terms: a pump says which of its parameters sets dt)."""
    return (f"dt={dt:.4g} exceeds the convective stability limit at step {step} "
            f"(t={t:.4g}): CFL={cfl:.3g} > cfl_max={cfl_max}; a step of at most "
            f"{dt * cfl_max / cfl:.3g} would pass")


def _within_step(done: int, ticks: int, t: float) -> str:
    """Where in its step a sub-step failed: nothing for the step's start, else the part of
    the step done and the time reached."""
    if done <= 0:
        return ""
    return f" (after {done}/{ticks} of the step, at t={t:.4g})"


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


def _rows(idx: np.ndarray) -> slice | np.ndarray:
    """The rows ``idx`` (sorted indices) as a slice where they are contiguous: views of the
    batch arrays instead of copies."""
    if idx.size and idx[-1] - idx[0] + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def _blas_controller():
    """threadpoolctl's controller of the loaded BLAS libraries (made once)."""
    if not _CONTROLLER:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER.append(ThreadpoolController())
    return _CONTROLLER[0]


@dataclass
class PendingStep:
    """A step begun (``BatchNavierStokes.begin``) whose checks have not reached the host yet:
    ``state`` the new state so far (its own, written by the step), ``checks`` the step's
    checks on the backend (each (B,): the load finite, the result finite and, with
    convection, the next step's largest speeds), ``act`` the flows stepped, ``over`` those
    the CFL limit failed (host), ``conv`` the next step's convective load and the velocity
    it is of (its speeds are ``checks[2]``)."""

    state: FlowBatch
    checks: tuple
    act: np.ndarray
    over: np.ndarray
    conv: tuple | None = None

    @property
    def u(self):
        """The new velocity (before the checks: non-finite where a flow blew up)."""
        return self.state.u


class BatchNavierStokes:
    """B flows, BDF/EXT time stepping in lockstep (module docstring): the configuration (mesh,
    nu, dt, scheme, the backend) and the factorizations; the flows' state is a value, a
    ``FlowBatch`` (``rest()``), that ``step(state, load) -> (state, failed)`` advances."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float, batch: int = 1,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 threads: int = 1, kT: float = 0.0, rngs: list | None = None) -> None:
        """``threads``: parts of the batch advanced in parallel (``DEFAULT_THREADS`` is the
        machine's core count, at most 4); the results agree to round-off (the parts' products
        are of other sizes: 6.7e-16 measured on a 4-flow batch with sub-steps). ``kT``: thermal
        energy per unit density (um^5/s^2; 0: deterministic), ``rngs``: one generator per flow
        for its thermal noise (a list the owner may replace entries of; default fresh
        unseeded ones)."""
        self.ops = ops = operators_for(mesh)
        if isinstance(batch, bool) or int(batch) != batch or batch < 1:
            raise ValueError(f"batch={batch!r}: must be an integer >= 1 (flows)")
        if int(threads) != threads or threads < 1:
            raise ValueError(f"threads={threads!r}: must be an integer >= 1")
        self.nu = _check_positive("nu", nu, "kinematic viscosity, um^2/s")
        self.dt = _check_positive("dt", dt, "time step, s")
        if scheme not in SCHEMES:
            raise ValueError(f"scheme={scheme!r}: must be one of {SCHEMES}")
        if order not in (1, 2):
            raise ValueError(f"order={order!r}: BDF order must be 1 or 2")
        if not (0 < cfl_max <= 2.0):
            raise ValueError(f"cfl_max={cfl_max!r}: must be in (0, 2]")
        self.scheme, self.order = scheme, int(order)
        self.convection = bool(convection) and scheme != "quasi_steady"
        self.cfl_max = float(cfl_max)
        self.forcing = np.asarray(forcing, dtype=float).reshape(3)
        if not np.all(np.isfinite(self.forcing)):
            raise ValueError("forcing: must be finite (um/s^2)")
        z = element_basis(ops.N)["z"]
        self.dr_min = float(z[1] - z[0])  # the closest GLL spacing, for the CFL number
        m2, mz = ops.mesh.mesh2d, ops.mesh.meshz
        K = (m2.Kx, m2.Ky, mz.K)
        check_memory(K, ops.N, batch=int(batch), parts=("flows",),  # before the fields
                     what=f"{int(batch)} flows on the mesh {K[0]} x {K[1]} x {K[2]} elements, "
                          f"N={ops.N}",
                     lower="lower the batch (num_envs, workers) or the element counts or N")
        self.threads, self.B = int(threads), int(batch)
        self.kT = check_kT(kT)
        if rngs is not None and len(rngs) != self.B:
            raise ValueError(f"rngs: need one generator per flow ({self.B}), got {len(rngs)}")
        self.rngs = rngs if rngs is not None else (
            [np.random.default_rng() for _ in range(self.B)] if self.kT else None)
        self.noise = stochastic_stress(ops) if self.kT else None
        self._executor = None
        self._coef: dict = {}  # the uniform step's coefficients per (order, backend)
        self._stokes: dict[float, StokesSolver] = {}
        self.backend = get_backend("numpy")
        self._ops_bk = ops  # the operators on the backend
        self._nu_t = self._dt_t = None  # differentiable nu and dt (differentiate_in)
        self._F0 = ops.B[None] * self.forcing[:, None, None]  # the constant body force
        self._B_bk = ops.B  # the mass on the backend
        # the one-pass step of every flow (``_step_uniform``) where it applies: the unsteady
        # schemes without thermal noise and without a differentiable dt
        self._uniform = self.scheme != "quasi_steady" and not self.kT

    @property
    def shape_u(self) -> tuple:
        """The shape of one flow's velocity (3, n2, nz)."""
        return (3, *self.ops.shape_u)

    def rest(self) -> FlowBatch:
        """The state of every flow at rest at t = 0, in the backend's arrays."""
        B, bk = self.B, self.backend
        # an array each (asarray does not copy: the fields must not share memory)
        u, u_prev, n_prev, gp = (bk.asarray(np.zeros((B, *self.shape_u))) for _ in range(4))
        return FlowBatch(u, bk.asarray(np.zeros((B, *self.ops.shape_p))), u_prev, n_prev, gp,
                         t=np.zeros(B), nstep=np.zeros(B, dtype=np.int64),
                         n_hist=np.zeros(B, dtype=np.int64), h_prev=np.zeros(B),
                         cfl=np.zeros(B), substeps=np.ones(B, dtype=np.int64),
                         failures=(None,) * B)

    def convert(self, state: FlowBatch) -> FlowBatch:
        """``state`` in this stepper's backend's arrays (after ``use_backend``)."""
        bk = self.backend
        return state.map(lambda x: bk.asarray(to_numpy(x))).replace(conv=None)

    def use_backend(self, backend: str | Backend, device: str | None = None,
                    dtype: str = "float64") -> None:
        """Step in ``backend``'s arrays (``solvers.backend``: "numpy", or "torch" on
        ``device`` in ``dtype``) from now on (states made before: ``convert``); the step is
        then differentiable in the loads. The torch backend steps the projection scheme (the
        torch convection kernel and the fast-diagonalisation solves) and the quasi-steady one
        (the direct Stokes solve); ValueError for the coupled scheme, which is numpy only."""
        bk = get_backend(backend, device, dtype)
        if self.scheme == "coupled":
            require_support(bk, "coupled")
        self.backend = bk
        self._F0 = bk.asarray(self.ops.B[None] * self.forcing[:, None, None])
        self._B_bk = bk.asarray(self.ops.B)
        self._ops_bk = on_backend(self.ops, bk)
        self._stokes = {}

    def differentiate_in(self, nu=None, dt=None) -> None:
        """Make the steps differentiable in the viscosity and/or the time step: ``nu``
        (um^2/s) and ``dt`` (s) are 0-d tensors of the torch backend holding the flows' own
        ``nu`` and ``dt`` (relative 1e-12; the factorizations are built at those values), and
        enter every step's arithmetic from now on: the Helmholtz scaling 1 / (nu lam + b0 / h)
        and the BDF terms (projection scheme, box meshes), u ~ 1 / nu (quasi-steady Stokes),
        and the particles' dt V (``solvers.fcm``). A drive of frequency omega at a fixed number
        of steps per period has dt = 2 pi / (omega steps), so a tensor omega enters through
        ``dt``."""
        require_gradients(self.backend, "differentiate_in")
        for name, value in (("nu", nu), ("dt", dt)):
            if value is None:
                continue
            check_scalar_tensor(name, value)
            own = getattr(self, name)
            held = float(value.detach())
            if abs(held - own) > 1e-12 * own:
                raise ValueError(f"{name}={held!r}: must hold the flows' {name} ({own!r}); "
                                 "build the flows at the value to differentiate at")
            setattr(self, f"_{name}_t", self.backend.asarray(value))
        if self._dt_t is not None:  # the coefficients carry the tensor dt: the general path
            self._uniform = False
        if self._nu_t is not None and self.scheme != "quasi_steady" \
                and self.ops.tensor is None:
            raise ValueError("nu: a step differentiable in the viscosity needs a box mesh or "
                             "the quasi-steady scheme")

    @property
    def time_step(self):
        """``dt`` (s), as the differentiable tensor where ``differentiate_in`` gave one."""
        return self.dt if self._dt_t is None else self._dt_t

    # -- states -----------------------------------------------------------------------------
    def reset(self, state: FlowBatch, which: np.ndarray | None = None) -> FlowBatch:
        """``state`` with the flows ``which`` (a boolean mask or indices; default all)
        restarted from rest; the other rows keep their values (and on torch their graphs)."""
        idx = np.arange(self.B) if which is None else np.asarray(which)
        if idx.dtype == bool:
            idx = np.nonzero(idx)[0]
        new = {name: replace_rows(getattr(state, name), idx, 0.0) for name in FLOW_FIELDS}
        host = {}
        for name in ("t", "nstep", "cfl", "n_hist", "h_prev"):
            x = getattr(state, name).copy()
            x[idx] = 0
            host[name] = x
        return state.replace(conv=None, **new, **host)

    def start_from(self, state: FlowBatch, i: int, u, p=None, t: float = 0.0) -> FlowBatch:
        """``state`` with flow ``i`` restarted from the velocity ``u`` (3, n2, nz) and
        pressure ``p`` (default 0) at time ``t`` (s); its BDF history restarts."""
        state = self.reset(state, [i])
        changes = {"u": set_rows(state.u, [i], u)}  # the reset's own arrays
        if p is not None:
            p = np.asarray(p, dtype=float)
            changes["p"] = set_rows(state.p, [i], p)
            changes["gp"] = set_rows(state.gp, [i], self.ops.divergence_T(p))
        state.t[i] = float(t)
        return state.replace(**changes)

    def check_state(self, snapshot) -> None:
        """ValueError unless ``snapshot`` is a ``FlowState`` that fits these flows."""
        if not isinstance(snapshot, FlowState):
            raise ValueError(f"snapshot: the fluid must be a FlowState (the get_state of a "
                             f"flow), got {type(snapshot).__name__}")
        snapshot.check(self)

    def set_state(self, state: FlowBatch, i: int, snapshot: FlowState) -> FlowBatch:
        """``state`` with flow ``i`` continued from the ``FlowState`` ``snapshot`` (refused,
        ValueError, unless it fits these flows)."""
        self.check_state(snapshot)
        gp = (self.ops.divergence_T(np.asarray(snapshot.p, dtype=float)) if snapshot.gp is None
              else snapshot.gp)
        new = {name: replace_rows(getattr(state, name), [i], value) for name, value in (
            ("u", snapshot.u), ("p", snapshot.p), ("u_prev", snapshot.u_prev),
            ("n_prev", snapshot.n_prev), ("gp", gp))}
        out = state.copy_host().replace(conv=None, **new)
        out.t[i], out.nstep[i] = snapshot.t, snapshot.nstep
        out.n_hist[i], out.h_prev[i] = snapshot.n_hist, snapshot.h_prev
        return out

    def select(self, mask: np.ndarray, state: FlowBatch, other: FlowBatch) -> FlowBatch:
        """The rows ``mask`` (B,) of ``state``, the others of ``other``."""
        rows = np.nonzero(mask)[0]
        new = {name: replace_rows(getattr(other, name), rows, getattr(state, name)[
            self._index(rows)]) for name in FLOW_FIELDS}
        host = {name: np.where(mask, getattr(state, name), getattr(other, name))
                for name in ("t", "nstep", "n_hist", "h_prev", "cfl", "substeps")}
        failures = tuple(a if m else b for m, a, b in zip(mask, state.failures, other.failures,
                                                           strict=True))
        return other.replace(conv=None, failures=failures, **new, **host)

    def flux(self, state: FlowBatch) -> np.ndarray:
        """Q = (1/L1) int u1 dV of every flow of ``state`` (B,), um^3/s."""
        return namespace(state.u).sum(self._B_bk * state.u[:, 0], axis=(-2, -1)) \
            / self.ops.mesh.L1

    # -- stepping ---------------------------------------------------------------------------
    def _stokes_solver(self, h2: float) -> StokesSolver:
        s = self._stokes.get(h2)
        if s is None:
            s = StokesSolver(self.ops, self.nu, h2,
                             method="auto" if supports(self.backend, "pcg") else "direct")
            s = on_backend(s, self.backend)
            self._stokes[h2] = s
        return s

    @staticmethod
    def _fail(failures: list, bad: np.ndarray, error) -> None:
        for i in np.nonzero(bad)[0]:
            if failures[i] is None:
                failures[i] = error(i)

    def cfl_number(self, u: np.ndarray) -> np.ndarray:
        """dt * max(|u . grad r| + |u . grad s| + |u . grad t|) / dr_min over all GLL points
        of each flow of ``u`` (B, 3, n2, nz) (Nek5000's definition: reference coordinates,
        dr_min the closest GLL spacing)."""
        u = np.asarray(u, dtype=float).reshape(-1, *self.shape_u)
        return np.array([self.dt * self.ops.advection_local(self.ops.to_local(v))[1].max()
                         / self.dr_min for v in u])

    def step(self, state: FlowBatch, load=None, which: np.ndarray | None = None
             ) -> tuple[FlowBatch, np.ndarray]:
        """Advance the flows ``which`` (a boolean mask (B,); default all) of ``state`` one time
        step of ``dt`` (sub-stepped where the CFL limit asks) with the assembled loads
        ``load`` (B, 3, n2, nz), acting at the new time level; the others are left as they
        are. Returns the new state and the mask (B,) of flows that failed in this step (the
        new state's ``failures`` say why; they are restarted from rest). ``state`` itself is
        not changed. With ``threads`` > 1 the batch is split into that many contiguous parts
        advanced in parallel threads (the products and kernels release the interpreter
        lock). ``begin`` and ``settle`` are its two halves."""
        pending = self.begin(state, load, which)
        return self.settle(pending, to_host(*pending.checks))

    def begin(self, state: FlowBatch, load=None, which: np.ndarray | None = None
              ) -> PendingStep:
        """The arithmetic of ``step``, up to its checks: they end as the arrays
        ``checks`` (each (B,)) on the backend, so that a caller brings them to the host
        together with its own checks in one transfer and finishes with ``settle(pending,
        host copy)`` (a step on torch then costs one host synchronisation)."""
        B = self.B
        act = np.ones(B, dtype=bool) if which is None else np.asarray(which, dtype=bool)
        w = state.copy_host()  # the new state: its own bookkeeping, arrays rebound below
        w.failures, w.conv = [None] * B, None
        F = self._F0 if load is None else self._F0 + load
        xp = namespace(F)
        if F.shape != state.u.shape:
            F = xp.broadcast_to(F, state.u.shape)
        F_ok = finite_rows(F, (1, 2, 3))
        if not all_known_true(F_ok):  # a non-finite load steps as 0, then fails
            F = xp.where(F_ok[:, None, None, None], F, 0.0)
        kept = state.kept_convection()
        over = np.zeros(B, dtype=bool)
        if which is None and self._uniform and self._uniform_history(w):
            # no convection: no CFL limit (the step is implicit in everything it has)
            Nc, smax = (kept or self._convection_now(w.u)) if self.convection else (
                None, np.zeros(B))
            cfl = self.dt * smax / self.dr_min
            if (cfl <= self.cfl_max).all():  # else a cut (or a NaN speed): the general path
                self._advance_uniform(w, F, Nc, second=self.order == 2 and w.n_hist[0] > 0)
                w.n_hist = np.minimum(w.n_hist + 1, self.order - 1)
                w.h_prev = np.full(B, self.dt)
                w.t = w.t + self.dt
                w.cfl, w.substeps = cfl, np.ones(B, dtype=np.int64)
                return self._end(w, F_ok, act, over)
        idx = np.nonzero(act)[0]
        w.substeps[idx] = 1
        # the general path writes rows in place, parts of the batch in parallel threads: the
        # step's own copies of the fields first (once, here; the state it started from stays
        # as it was; torch writes out of place anyway)
        for name in FLOW_FIELDS:
            setattr(w, name, own_copy(getattr(w, name)))
        if idx.size and self.scheme == "quasi_steady":
            self._stokes_step(w, F, idx)
        elif idx.size:
            over = self._march(w, F, idx, kept if self.convection else None)
        return self._end(w, F_ok, act, over)

    def _uniform_history(self, w: FlowBatch) -> bool:
        """Whether every flow holds the same BDF history, its last step one of ``dt``."""
        n_hist = w.n_hist
        held = n_hist[0]
        return not ((n_hist != held).any() or (held and (w.h_prev != self.dt).any()))

    def _convection_now(self, u) -> tuple:
        """The convective load of the velocity ``u`` and each flow's largest speed."""
        Nc, smax = self._ops_bk.convective_load(u)
        return Nc, np.asarray(to_numpy(smax), dtype=float)  # as the kept ones: host floats

    def _end(self, w: FlowBatch, F_ok, act: np.ndarray, over: np.ndarray) -> PendingStep:
        """The checks of the step just taken (arrays (B,)): the load finite, the velocity and
        pressure finite, and, with convection, the next step's largest speeds (its convective
        load kept for it in the new state)."""
        up_ok = finite_rows(w.u, (1, 2, 3)) & finite_rows(w.p, (1, 2))
        checks = [F_ok, up_ok]
        conv = None
        if self.convection and self._uniform:
            Nc, smax = self._ops_bk.convective_load(w.u)
            conv = (Nc, w.u)
            checks.append(smax)
            # the velocity is not written in place from now on (the load kept for it would
            # no longer be its own): a numpy array is made read-only, a tensor counts changes
            freeze(w.u)
        return PendingStep(w, tuple(checks), act, over, conv)

    def settle(self, pending: PendingStep, checks: tuple) -> tuple[FlowBatch, np.ndarray]:
        """Finish the step ``pending`` from ``checks``, the host copy of its checks: the
        failures named, the failed flows restarted; returns the new state and the mask (B,)
        of failed flows. A pending step is settled once (its state becomes the result)."""
        w, act, over = pending.state, pending.act, pending.over
        if w is None:
            raise ValueError("pending: this step was settled already")
        pending.state = None
        failures = w.failures
        bad = act & ~(checks[0] > 0)
        self._fail(failures, bad, lambda i: ValueError(
            f"step {w.nstep[i] + 1}: body force contains NaN or infinite values"))
        if pending.conv is not None:
            Nc, u = pending.conv
            w.conv = (Nc, np.asarray(checks[2], dtype=float), u, array_version(u))
        w.nstep += act
        if self.scheme == "quasi_steady":
            w.t += np.where(act, self.dt, 0.0)
        blown = act & ~(checks[1] > 0)
        self._fail(failures, blown & ~bad & ~over, lambda i: SimulationBlowUpError(
            f"the flow blew up at step {w.nstep[i]} (t={w.t[i]:.4g}): non-finite "
            f"velocity or pressure (last CFL {w.cfl[i]:.3g}); reduce dt or the forcing"))
        w.failures = tuple(failures)
        bad = bad | over | blown
        if bad.any():
            w = self.reset(w, bad)
        return w, bad

    def _stokes_step(self, w: FlowBatch, F, idx: np.ndarray) -> None:
        """The quasi-steady step of the flows ``idx``: steady Stokes with the load ``F``."""
        rows = _rows(idx)
        Fq = F[rows]
        if self.kT:  # drawn on the host from each flow's generator: the same draws
            Fq = Fq + self.backend.asarray(self.noise.sample(
                [self.rngs[i] for i in idx], noise_scale(self.kT, self.nu, self.dt))
            ) * self._noise_factor()
        # the load is finite here (``begin``): no check of its own; the parts in threads
        p_rows = w.p[rows]
        u, p = self._run_parts(np.arange(idx.size), lambda k: self._stokes_solver(0.0).solve(
            Fq[_rows(k)], p0=p_rows[_rows(k)], check=False))
        if self._nu_t is not None:  # Stokes: u scales as 1 / nu, p does not
            u = u * (self.nu / self._nu_t)
        if idx.size == self.B:
            w.u, w.p = u, p
        else:  # torch: out of place, the fields before may be saved for the backward pass
            w.u, w.p = set_rows(w.u, rows, u), set_rows(w.p, rows, p)

    def _advance_uniform(self, w: FlowBatch, F, Nc, second: bool) -> None:
        """``_advance`` of every flow by one step of ``dt`` with the coefficients of BDF2/EXT2
        (``second``) or BDF1/EXT1 (kept per batch: no per-step arithmetic of its own)."""
        ops = self._ops_bk
        key = (second, self.backend)
        coef = self._coef.get(key)
        if coef is None:
            b0, b1, b2, e1, e2 = _BDF2 if second else _BDF1
            if not self.convection:
                e1 = e2 = 0.0
            B, bk = self.B, self.backend
            coef = tuple(bk.asarray(np.full(B, c)) for c in (b1, b2, self.dt, e1, e2,
                                                                b0 / self.dt))
            self._coef[key] = coef = (*coef, b0 / self.dt)
        b1, b2, h, e1, e2, h2_rows, h2 = coef
        u, p = w.u, w.p
        K = step_kernels(u)
        rhs = K.bdf_rhs(F, ops.B, u, w.u_prev, Nc if self.convection else w.n_prev,
                        w.n_prev, w.gp, b1, b2, h, e1, e2)
        if self.scheme == "coupled":
            u_new, p_new = self._stokes_solver(h2).solve(rhs, p0=p)
        else:
            u_star = self._helmholtz(h2).solve(rhs, *self._coefficients(h2))
            dp = self._pressure().solve(-h2 * ops.divergence(u_star))
            u_new, w.gp = K.projected(u_star, ops.divergence_T(dp), h2_rows, ops.B, w.gp)
            p_new = p + dp
        w.u_prev, w.u, w.p = u, u_new, p_new
        if self.convection:
            w.n_prev = Nc

    def _run_parts(self, idx: np.ndarray, fn) -> tuple:
        """``fn(part)`` of the index array ``idx`` split into ``threads`` parts (in parallel
        threads, BLAS single-threaded meanwhile), the results joined along the batch axis."""
        threads = self.threads if supports(self.backend, "threads") else 1
        parts = np.array_split(idx, min(threads, len(idx)))
        if len(parts) == 1:
            return fn(idx)
        with _blas_controller().limit(limits=1, user_api="blas"):
            results = list(self._pool().map(fn, parts))
        return tuple(np.concatenate([r[k] for r in results]) for k in range(len(results[0])))

    def _march(self, w: FlowBatch, F, idx: np.ndarray, kept: tuple | None = None
               ) -> np.ndarray:
        """The step of the unsteady schemes for the flows ``idx``: sub-steps of dt / 2^k until
        each has advanced dt (module docstring), the parts in parallel threads; returns the
        mask of flows the CFL limit failed."""
        over = np.zeros(self.B, dtype=bool)
        self._run_parts(idx, lambda part: self._march_part(w, part, F, over, kept))
        return over

    def _march_part(self, w: FlowBatch, idx: np.ndarray, F, over: np.ndarray,
                    kept: tuple | None = None) -> tuple:
        """``_march`` of the flows ``idx`` (only their rows of ``w``'s arrays are written);
        ``kept``: the convective load and speeds of the step's start, all rows (the state's
        ``kept_convection``), for its first sub-step."""
        if not idx.size:
            return ()
        ticks = 2 ** MAX_SUBSTEP_LEVEL  # the step in units of its finest sub-step
        left = np.full(self.B, 0, dtype=np.int64)
        left[idx] = ticks
        t0 = w.t.copy()
        floor_level = np.zeros(self.B, dtype=np.int64)
        first = True
        while True:
            idx = np.nonzero(left > 0)[0]
            if not idx.size:
                return ()
            rows = self._index(idx)
            if first and kept is not None:  # the load the last step computed for this start
                Nc, smax = kept[0][rows], kept[1][idx]
            else:
                Nc, smax = (self._ops_bk.convective_load(w.u[rows]) if self.convection
                            else (w.n_prev[rows], np.zeros(idx.size)))
                smax = to_numpy(smax)
            cfl = self.dt * smax / self.dr_min  # of a whole step
            level = np.maximum(np.ceil(np.log2(np.maximum(cfl / self.cfl_max, 1.0)) - 1e-12),
                               0).astype(np.int64)
            cut = level > MAX_SUBSTEP_LEVEL
            if cut.any():
                cfl_now = np.zeros(self.B)
                cfl_now[idx] = cfl
                left_at_cut = left.copy()
                over[idx[cut]] = True
                left[idx[cut]] = 0
                # the step is named by its start (t0); a later sub-step says how far it got
                def cut_error(i, c=cfl_now, d=left_at_cut):
                    return CFLError(
                        cfl_message(self.dt, w.nstep[i] + 1, t0[i], c[i], self.cfl_max)
                        + f", and {ticks} sub-steps would not"
                        + _within_step(ticks - int(d[i]), ticks, w.t[i]),
                        float(c[i]), self.cfl_max)

                self._fail(w.failures, over & (cfl_now > 0), cut_error)
                keep = ~cut
                idx, Nc, smax, level = idx[keep], Nc[keep], smax[keep], level[keep]
                if not idx.size:
                    return ()
            # the longest dyadic step that passes, at most twice the last one (the variable-step
            # BDF2 is zero-stable for ratios below 1 + sqrt 2), and within a step never longer
            # than its first sub-step (so the step's end is met exactly)
            if first:
                held = w.n_hist[idx] > 0
                h_last = np.where(held & (w.h_prev[idx] > 0), w.h_prev[idx], self.dt)
                last = np.round(np.log2(self.dt / h_last)).astype(np.int64)
                floor_level[idx] = np.where(held, np.maximum(level, last - 1), level)
            level = np.maximum(level, floor_level[idx])
            n = ticks >> level
            h = self.dt * n / ticks
            if first:
                w.cfl[idx] = h * smax / self.dr_min
                w.substeps[idx] = 0
                first = False
            self._advance(w, _rows(idx), F[self._index(_rows(idx))], h, Nc)
            w.substeps[idx] += 1
            left[idx] -= n
            w.t[idx] = t0[idx] + self.dt * (ticks - left[idx]) / ticks

    def _advance(self, w: FlowBatch, idx: slice | np.ndarray, F, h: np.ndarray, Nc) -> None:
        """One sub-step of length ``h`` (s, per flow) of the flows ``idx`` (rows), their convective
        loads ``Nc``: BDF2/EXT2 with the step ratio's coefficients (BDF1/EXT1 after a
        restart)."""
        ops, bk = self._ops_bk, self.backend
        if self.kT:  # drawn on the host from each flow's generator: the same draws
            scale = np.sqrt(2.0 * self.kT * self.nu / h)
            F = F + bk.asarray(scale[:, None, None, None] * self.noise.sample(
                [self.rngs[i] for i in np.arange(self.B)[idx]], 1.0)) * self._noise_factor()
        second = (self.order == 2) & (w.n_hist[idx] > 0)
        w_ratio = np.where(second, h / np.where(w.h_prev[idx] > 0, w.h_prev[idx], 1.0), 1.0)
        b0, b1, b2, e1, e2 = bdf_ext(np.where(second, 2, 1), w_ratio)
        h2 = b0 / h
        h_host, h2_host = h, h2
        # the per-flow coefficients as the backend's arrays (host arithmetic above)
        b1, b2, e1, e2, h, h2 = (bk.asarray(c) for c in (b1, b2, e1, e2, h, h2))
        if self._dt_t is not None:  # h = (dt / dt_host) h: value 1, gradient in dt
            rate = self._dt_t / self.dt
            h, h2 = h * rate, h2 / rate
        rows = self._index(idx)
        u, up, n_prev, gp = w.u[rows], w.u_prev[rows], w.n_prev[rows], w.gp[rows]
        if not self.convection:
            e1, e2 = 0.0 * e1, 0.0 * e2
        K = step_kernels(u)
        rhs = K.bdf_rhs(F, ops.B, u, up, Nc if self.convection else n_prev, n_prev,
                        gp if self.scheme != "coupled" else 0.0 * gp, b1, b2, h, e1, e2)
        p = w.p[rows]
        # one solver per BDF coefficient over step: a few at most
        groups = np.unique(h2_host)
        if self.scheme == "coupled":
            gp = None  # the coupled scheme keeps no pressure load
            u_new, p_new = np.empty_like(u), np.empty_like(p)
            for val in groups:
                g = slice(None) if groups.size == 1 else h2 == val
                u_new[g], p_new[g] = self._stokes_solver(float(val)).solve(rhs[g], p0=p[g])
        else:
            if groups.size == 1:
                u_new = self._helmholtz(float(groups[0])).solve(rhs, *self._coefficients(
                    float(groups[0])))
            else:
                u_new = namespace(rhs).zeros_like(rhs)
                for val in groups:
                    g = np.nonzero(h2_host == val)[0]
                    u_new = set_rows(u_new, g, self._helmholtz(float(val)).solve(
                        rhs[self._index(g)], *self._coefficients(float(val))))
            dp = self._pressure().solve(-h2[:, None, None] * ops.divergence(u_new))
            u_new, gp = K.projected(u_new, ops.divergence_T(dp), h2, ops.B, gp)
            p_new = p + dp
        self._store(w, idx, u, Nc, u_new, p_new, gp)
        w.n_hist[idx] = np.minimum(w.n_hist[idx] + 1, self.order - 1)
        w.h_prev[idx] = h_host

    def _store(self, w: FlowBatch, idx, u, Nc, u_new, p_new, gp) -> None:
        """The sub-step's results in rows ``idx`` (a slice or indices) of ``w``: the new
        velocity, pressure and its load ``gp`` (None: not kept, the coupled scheme), and the
        history (``u`` and ``Nc`` of the step's start); the whole batch is rebound."""
        if isinstance(idx, slice) and idx == slice(0, self.B):
            w.u_prev, w.u, w.p = u, u_new, p_new
            if gp is not None:
                w.gp = gp
            if self.convection:
                w.n_prev = Nc
            return
        values = [("u_prev", u), ("u", u_new), ("p", p_new)]
        if gp is not None:
            values.append(("gp", gp))
        if self.convection:
            values.append(("n_prev", Nc))
        for name, value in values:  # the step's own copies (numpy); torch: out of place
            setattr(w, name, set_rows(getattr(w, name), idx, value))

    def _index(self, idx):
        """Rows ``idx`` (a slice or indices) as an index of the backend's arrays."""
        return idx if isinstance(idx, slice) else self.backend.asarray(idx)

    def _coefficients(self, h2: float) -> tuple:
        """(h1, h2) of the Helmholtz solve of BDF coefficient over step ``h2`` as the tensors
        of ``differentiate_in`` (None where not differentiated)."""
        h1 = self._nu_t
        h2 = None if self._dt_t is None else h2 * self.dt / self._dt_t
        return h1, h2

    def _noise_factor(self):
        """sqrt((nu / dt) / (nu_host / dt_host)) of the tensors of ``differentiate_in``: the
        thermal load's scale, sqrt(2 kT nu / h), differentiable (1 otherwise)."""
        if self._nu_t is None and self._dt_t is None:
            return 1.0
        nu = self.nu if self._nu_t is None else self._nu_t
        dt = self.dt if self._dt_t is None else self._dt_t
        return ((nu / self.nu) * (self.dt / dt)) ** 0.5

    def _helmholtz(self, h2: float):
        """The factorized (nu A + h2 B)^-1 on this backend."""
        return on_backend(helmholtz_solver(self.ops, self.nu, h2), self.backend)

    def _pressure(self):
        """The factorized pressure operator E^-1 on this backend."""
        return on_backend(pressure_solver(self.ops), self.backend)

    def __getstate__(self) -> dict:
        # a thread pool does not pickle: a copy (pickle, deepcopy, a worker process) makes its
        # own when it first needs one
        return {**self.__dict__, "_executor": None}

    def _pool(self):
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=self.threads)
        return self._executor


class Holder:
    """Where a single object's current state lives: its own value (``Holder(value)``), or a
    part of another holder's (``Holder.part(source, get, put)``: the fluid of a simulation,
    the simulation of a pump), read and replaced through it. ``value`` is the state."""

    __slots__ = ("value",)

    def __init__(self, value=None) -> None:
        self.value = value

    @staticmethod
    def part(source: Holder, get, put) -> PartHolder:
        """The part ``get(value)`` of ``source``'s value, replaced by ``put(value, part)``."""
        return PartHolder(source, get, put)


class PartHolder:
    """A part of another holder's state (``Holder.part``)."""

    __slots__ = ("get", "put", "source")

    def __init__(self, source: Holder, get, put) -> None:
        self.source, self.get, self.put = source, get, put

    @property
    def value(self):
        return self.get(self.source.value)

    @value.setter
    def value(self, part) -> None:
        self.source.value = self.put(self.source.value, part)


@delegate("flows", ("backend", "cfl_max", "convection", "differentiate_in", "dr_min", "dt",
                    "forcing", "kT", "noise", "nu", "ops", "order", "scheme", "time_step"))
class FlowView:
    """One flow of a batched stepper ``flows`` (its B = 1 case) with the interface of a
    single flow: ``state`` the current ``FlowBatch`` of one flow (held in ``holder``: its
    own, or its simulation's), ``u``, ``p``, ``t``, ``nstep``, ``cfl``, ``substeps`` of that
    flow, and ``step`` raising the flow's failure instead of reporting it; the configuration
    (``DELEGATED``: ``ops``, ``nu``, ``dt``, ``scheme``, ``kT``, ...) is that of ``flows``."""

    flows: BatchNavierStokes
    holder: Holder

    @classmethod
    def over(cls, flows, holder: Holder) -> FlowView:
        """The single flow of the B = 1 stepper ``flows`` whose state ``holder`` holds."""
        if flows.B != 1:
            raise ValueError(f"flows: a view needs one flow, got B={flows.B}")
        view = cls.__new__(cls)  # not __init__: the view takes these flows, it builds none
        view.flows, view.holder = flows, holder
        return view

    @property
    def state(self):
        """The flow's state (a ``FlowBatch`` of one flow, or its thermal split's)."""
        return self.holder.value

    @state.setter
    def state(self, value) -> None:
        self.holder.value = value

    @property
    def u(self) -> np.ndarray:
        return self.state.u[0]

    @property
    def p(self) -> np.ndarray:
        return self.state.p[0]

    @property
    def t(self) -> float:
        return float(self.state.t[0])

    @property
    def nstep(self) -> int:
        return int(self.state.nstep[0])

    @property
    def cfl(self) -> float:
        return float(self.state.cfl[0])

    @property
    def substeps(self) -> int:
        return int(self.state.substeps[0])

    @property
    def rng(self) -> np.random.Generator | None:
        return None if self.flows.rngs is None else self.flows.rngs[0]

    @rng.setter
    def rng(self, value: np.random.Generator) -> None:
        self.flows.rngs = [value]

    def use_backend(self, backend: str | Backend, device: str | None = None,
                    dtype: str = "float64") -> None:
        """``BatchNavierStokes.use_backend``, the flow's state converted."""
        self.flows.use_backend(backend, device, dtype)
        self.state = self.flows.convert(self.state)

    def get_state(self):
        """A snapshot (copies) from which ``set_state`` continues identically."""
        return self.state.row(0)

    def check_state(self, state) -> None:
        self.flows.check_state(state)

    def set_state(self, state) -> None:
        """Continue from a ``get_state`` snapshot (of this flow, or of a flow of a batch of
        the same configuration)."""
        self.state = self.flows.set_state(self.state, 0, state)

    def step(self, body_force: np.ndarray | None = None, load: np.ndarray | None = None
             ) -> np.ndarray:
        """Advance one time step. ``body_force``: (3, E2, N+1, N+1, Kz, N+1) at the GLL points
        (um/s^2), ``load``: assembled (3, n2, nz). Both act at the new time level. Raises the
        failure (``CFLError``, ``SimulationBlowUpError``, ``ValueError``); the flow is then
        back at rest."""
        F = None if load is None else np.asarray(load, dtype=float)
        if body_force is not None:
            bf = self.ops.assemble(np.asarray(body_force, dtype=float))
            F = bf if F is None else F + bf
        self.state, bad = self.flows.step(self.state, None if F is None else F[None])
        if bad[0]:
            raise self.state.failures[0]
        return self.u

    def run(self, n_steps: int) -> np.ndarray:
        for _ in range(int(n_steps)):
            self.step()
        return self.u

    def flux(self) -> float:
        """Q = (1/L1) int u1 dV (um^3/s)."""
        return float(to_numpy(self.flows.flux(self.state))[0])


class NavierStokes(FlowView):
    """One flow: ``BatchNavierStokes`` with B = 1 (``FlowView``) holding its own state. ``u``
    is (3, n2, nz) on the free velocity nodes (um/s), ``p`` is on the Gauss points
    (um^2/s^2, rho = 1)."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 kT: float = 0.0, rng: np.random.Generator | None = None) -> None:
        """``kT``: thermal energy per unit density (um^5/s^2), 0 for a deterministic flow;
        ``rng``: the generator of the thermal noise (default: a fresh unseeded one)."""
        self.flows = BatchNavierStokes(mesh, nu, dt, 1, forcing, scheme, order, convection,
                                       cfl_max, kT=kT, rngs=None if rng is None else [rng])
        self.holder = Holder(self.flows.rest())

    def set_initial_condition(self, u: np.ndarray, p: np.ndarray | None = None,
                              t: float = 0.0) -> None:
        """Start from velocity u (3, n2, nz) and pressure p; the BDF history restarts."""
        u = np.asarray(u, dtype=float)
        if u.shape != self.u.shape:
            raise ValueError(f"u: shape {u.shape}, expected {self.u.shape}")
        self.state = self.flows.start_from(self.state, 0, u, p, t)

    def cfl_number(self, u: np.ndarray | None = None) -> float:
        """The CFL number of a step of dt at velocity ``u`` (default the flow's)."""
        return float(self.flows.cfl_number(self.u if u is None else u)[0])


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

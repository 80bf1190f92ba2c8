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
    require_gradients,
    require_support,
    set_rows,
    supports,
    to_host,
    to_numpy,
    writable,
)
from ..delegate import delegate
from .fast_diag import helmholtz_solver, pressure_solver
from .fluctuations import check_kT, noise_scale, stochastic_stress
from .kernels import step_kernels
from .memory import check_memory
from .mesh import ExtrudedMesh
from .operators import Operators
from .quadrature import element_basis
from .stokes import StokesSolver

__all__ = ["BatchNavierStokes", "CFLError", "DEFAULT_THREADS", "FlowState", "FlowView",
           "MAX_SUBSTEP_LEVEL", "NavierStokes", "SCHEMES", "SimulationBlowUpError", "bdf_ext",
           "cfl_message", "operators_for", "solve_stokes"]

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


def _host_copy(x) -> np.ndarray:
    """A numpy copy of ``x`` (a numpy array, or a tensor: detached, on the host)."""
    return np.array(to_numpy(x))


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

    def check(self, flows: BatchNavierStokes) -> None:
        """ValueError naming the first entry that does not fit ``flows`` (shapes, values)."""
        need = {"u": flows.u.shape[1:], "p": flows.p.shape[1:], "u_prev": flows.u.shape[1:],
                "n_prev": flows.u.shape[1:]}
        if self.gp is not None:
            need["gp"] = flows.u.shape[1:]
        for name, shape in need.items():
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"snapshot: fluid {name} has shape "
                                 f"{np.shape(getattr(self, name))}, this flow needs {shape}")
        if not (0 <= int(self.n_hist) < flows.order and np.isfinite(self.t)
                and int(self.nstep) >= 0 and self.h_prev >= 0):
            raise ValueError(f"snapshot: fluid history (n_hist {self.n_hist}, t {self.t}, "
                             f"nstep {self.nstep}, h_prev {self.h_prev}) is not of this flow")


class BatchNavierStokes:
    """B flows, BDF/EXT time stepping in lockstep (module docstring). ``u`` (B, 3, n2, nz) on
    the free velocity nodes (um/s), ``p`` (B, np2, npz) on the Gauss points (um^2/s^2,
    rho = 1); ``t`` (B,) s; ``substeps`` (B,) the sub-steps of each flow's last step."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float, batch: int = 1,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 threads: int = 1, kT: float = 0.0, rngs: list | None = None) -> None:
        """``threads``: parts of the batch advanced in parallel (``DEFAULT_THREADS`` is the
        machine's core count, at most 4); the results do not depend on it. ``kT``: thermal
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
        B = self.B
        self.u = np.zeros((B, 3, *ops.shape_u))
        self.p = np.zeros((B, *ops.shape_p))
        self.t = np.zeros(B)
        self.nstep = np.zeros(B, dtype=np.int64)
        self.cfl = np.zeros(B)
        self.substeps = np.ones(B, dtype=np.int64)
        self.failures: list[Exception | None] = [None] * B
        self._u_prev = np.zeros_like(self.u)
        self._n_prev = np.zeros_like(self.u)
        self._gp = np.zeros_like(self.u)  # D^T p (FlowState.gp)
        self._next = None  # torch: the next step's convective load (``_convection_now``)
        self._coef: dict = {}  # the uniform step's coefficients per (order, backend)
        self._n_hist = np.zeros(B, dtype=np.int64)  # history levels held (0 after a restart)
        self._h_prev = np.zeros(B)
        self._stokes: dict[float, StokesSolver] = {}
        self.backend = get_backend("numpy")
        self._ops_bk = ops  # the operators on the backend
        self._nu_t = self._dt_t = None  # differentiable nu and dt (differentiate_in)
        self._F0 = ops.B[None] * self.forcing[:, None, None]  # the constant body force
        self._B_bk = ops.B  # the mass on the backend
        # the one-pass step of every flow (``_step_uniform``) where it applies: the unsteady
        # schemes without thermal noise and without a differentiable dt
        self._uniform = self.scheme != "quasi_steady" and not self.kT

    FIELDS = ("u", "p", "_u_prev", "_n_prev", "_gp")  # the state held in backend arrays

    def use_backend(self, backend: str | Backend, device: str | None = None,
                    dtype: str = "float64") -> None:
        """Hold the fields in ``backend``'s arrays (``solvers.backend``: "numpy", or "torch"
        on ``device`` in ``dtype``) from now on; the step is then differentiable in the loads.
        The torch backend steps the projection scheme (the torch convection kernel and the
        fast-diagonalisation solves) and the quasi-steady one (the direct Stokes solve);
        ValueError for the coupled scheme, which is numpy only."""
        bk = get_backend(backend, device, dtype)
        if self.scheme == "coupled":
            require_support(bk, "coupled")
        self.backend = bk
        for name in self.FIELDS:
            setattr(self, name, bk.asarray(to_numpy(getattr(self, name))))
        self._F0 = bk.asarray(self.ops.B[None] * self.forcing[:, None, None])
        self._B_bk = bk.asarray(self.ops.B)
        self._ops_bk = on_backend(self.ops, bk)
        self._stokes = {}
        self._next = None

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
            setattr(self, f"_{name}_t", value.to(dtype=self.u.dtype, device=self.u.device))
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

    @property
    def reasons(self) -> list[str | None]:
        """Why each flow failed in the last step: "ExceptionName: message", None if not."""
        return [None if e is None else f"{type(e).__name__}: {e}" for e in self.failures]

    # -- state ------------------------------------------------------------------------------
    def reset(self, which: np.ndarray | None = None) -> None:
        """Restart the flows ``which`` (a boolean mask or indices; default all) from rest."""
        idx = np.arange(self.B) if which is None else np.asarray(which)
        if idx.dtype == bool:
            idx = np.nonzero(idx)[0]
        self._next = None
        for name in self.FIELDS:  # the other rows keep their graphs
            setattr(self, name, set_rows(getattr(self, name), idx, 0.0))
        self.t[idx] = 0.0
        self.nstep[idx] = 0
        self.cfl[idx] = 0.0
        self._n_hist[idx] = 0
        self._h_prev[idx] = 0.0

    def tensors(self) -> dict:
        """The fields of the state (``FIELDS``: velocity, pressure, the BDF/EXT history, the
        pressure load) by name: the backend's arrays a step reads and replaces (on torch
        what carries gradients from one step to the next)."""
        return {name: getattr(self, name) for name in self.FIELDS}

    def set_tensors(self, values: dict) -> None:
        """Replace fields of the state by ``values`` (names of ``tensors``; same shapes)."""
        for name, value in values.items():
            if name not in self.FIELDS:
                raise ValueError(f"{name!r}: not a field of the flows' state {self.FIELDS}")
            setattr(self, name, value)
        self._next = None

    def start_from(self, i: int, u, p=None, t: float = 0.0) -> None:
        """Restart flow ``i`` from the velocity ``u`` (3, n2, nz) and pressure ``p``
        (default 0) at time ``t`` (s); its BDF history restarts."""
        self.reset([i])
        self.u = set_rows(self.u, [i], u)
        if p is not None:
            p = np.asarray(p, dtype=float)
            self.p = set_rows(self.p, [i], p)
            self._gp = set_rows(self._gp, [i], self.ops.divergence_T(p))
        self.t[i] = float(t)

    def get_state(self, i: int) -> FlowState:
        """A snapshot (copies, on the host) of flow ``i``, from which ``set_state(i, ...)``
        continues."""
        return FlowState(_host_copy(self.u[i]), _host_copy(self.p[i]), float(self.t[i]),
                         int(self.nstep[i]), _host_copy(self._u_prev[i]),
                         _host_copy(self._n_prev[i]), int(self._n_hist[i]),
                         float(self._h_prev[i]), _host_copy(self._gp[i]))

    def check_state(self, state) -> None:
        """ValueError unless ``state`` is a ``FlowState`` that fits these flows."""
        if not isinstance(state, FlowState):
            raise ValueError(f"snapshot: the fluid must be a FlowState (the get_state of a "
                             f"flow), got {type(state).__name__}")
        state.check(self)

    def set_state(self, i: int, state: FlowState) -> None:
        """Continue flow ``i`` from a ``get_state`` snapshot (refused, ValueError, unless it
        fits these flows)."""
        self.check_state(state)
        self._next = None
        gp = (self.ops.divergence_T(np.asarray(state.p, dtype=float)) if state.gp is None
              else state.gp)
        for name, value in (("u", state.u), ("p", state.p), ("_u_prev", state.u_prev),
                            ("_n_prev", state.n_prev), ("_gp", gp)):
            setattr(self, name, set_rows(getattr(self, name), [i], value))
        self.t[i], self.nstep[i] = state.t, state.nstep
        self._n_hist[i], self._h_prev[i] = state.n_hist, state.h_prev

    # -- stepping ---------------------------------------------------------------------------
    def _stokes_solver(self, h2: float) -> StokesSolver:
        s = self._stokes.get(h2)
        if s is None:
            s = StokesSolver(self.ops, self.nu, h2,
                             method="auto" if supports(self.backend, "pcg") else "direct")
            s = on_backend(s, self.backend)
            self._stokes[h2] = s
        return s

    def _fail(self, bad: np.ndarray, error) -> None:
        for i in np.nonzero(bad)[0]:
            if self.failures[i] is None:
                self.failures[i] = error(i)

    def cfl_number(self, u: np.ndarray) -> np.ndarray:
        """dt * max(|u . grad r| + |u . grad s| + |u . grad t|) / dr_min over all GLL points
        of each flow of ``u`` (B, 3, n2, nz) (Nek5000's definition: reference coordinates,
        dr_min the closest GLL spacing)."""
        u = np.asarray(u, dtype=float).reshape(-1, *self.u.shape[1:])
        return np.array([self.dt * self.ops.advection_local(self.ops.to_local(v))[1].max()
                         / self.dr_min for v in u])

    def step(self, load: np.ndarray | None = None, which: np.ndarray | None = None,
             defer: bool = False) -> np.ndarray | None:
        """Advance the flows ``which`` (a boolean mask (B,); default all) one time step of
        ``dt`` (sub-stepped where the CFL limit asks) with the assembled loads ``load``
        (B, 3, n2, nz), acting at the new time level; the others are left as they are.
        Returns the mask (B,) of flows that failed in this step (``failures`` says why); they
        are restarted from rest. With ``threads`` > 1 the batch is split into that many
        contiguous parts advanced in parallel threads (the products and kernels release the
        interpreter lock).

        The step's checks (finite load, finite result and, on torch, the next step's CFL
        speeds) end as the arrays ``pending`` (each (B,)) on the backend: with ``defer`` the
        step stops there and returns None, so that a caller brings ``pending`` to the host
        together
        with its own checks in one transfer and finishes with ``settle(host copy)``, which
        returns the mask (a step on torch then costs one host synchronisation)."""
        self._begin(load, which)
        return None if defer else self.settle(to_host(*self.pending))

    def _begin(self, load, which) -> None:
        """The arithmetic of ``step``; leaves ``pending`` (the checks, on the backend),
        ``_act`` (the flows stepped) and ``_over`` (those the CFL limit failed, on the
        host)."""
        B = self.B
        act = np.ones(B, dtype=bool) if which is None else np.asarray(which, dtype=bool)
        self.failures = [None] * B
        self._act, self._over = act, np.zeros(B, dtype=bool)
        F = self._F0 if load is None else self._F0 + load
        xp = namespace(F)
        if F.shape != self.u.shape:
            F = xp.broadcast_to(F, self.u.shape)
        F_ok = finite_rows(F, (1, 2, 3))
        if not all_known_true(F_ok):  # a non-finite load steps as 0, then fails
            F = xp.where(F_ok[:, None, None, None], F, 0.0)
        kept = self._kept_convection()
        if which is None and self._uniform and self._uniform_history():
            # no convection: no CFL limit (the step is implicit in everything it has)
            Nc, smax = (kept or self._convection_now()) if self.convection else (
                None, np.zeros(B))
            cfl = self.dt * smax / self.dr_min
            if (cfl <= self.cfl_max).all():  # else a cut (or a NaN speed): the general path
                self._advance_uniform(F, Nc, second=self.order == 2 and self._n_hist[0] > 0)
                self._n_hist = np.minimum(self._n_hist + 1, self.order - 1)
                self._h_prev = np.full(B, self.dt)
                self.t = self.t + self.dt
                self.cfl, self.substeps = cfl, np.ones(B, dtype=np.int64)
                return self._end(F_ok)
        idx = np.nonzero(act)[0]
        self.substeps[idx] = 1
        # the general path writes rows in place, parts of the batch in parallel threads: the
        # fields writable first (once, here), or each part's write would copy the whole array
        for name in self.FIELDS:
            setattr(self, name, writable(getattr(self, name)))
        if idx.size and self.scheme == "quasi_steady":
            self._stokes_step(F, idx)
        elif idx.size:
            self._over = self._march(F, idx, kept if self.convection else None)
        self._end(F_ok)

    def _uniform_history(self) -> bool:
        """Whether every flow holds the same BDF history, its last step one of ``dt``."""
        n_hist = self._n_hist
        held = n_hist[0]
        return not ((n_hist != held).any() or (held and (self._h_prev != self.dt).any()))

    def _kept_convection(self) -> tuple | None:
        """The convective load of the current velocity and each flow's largest speed (on the
        host), as the previous step computed them with its checks (``pending``: on torch the
        sub-step decision then costs no transfer of its own), while the velocity is that
        step's (the same array, not changed in place); None otherwise."""
        nxt = self._next
        if (nxt is not None and nxt[3] is not None and nxt[0] is self.u
                and nxt[1] == array_version(self.u)):
            return nxt[2], nxt[3]
        return None

    def _convection_now(self) -> tuple:
        """The convective load of the current velocity and each flow's largest speed."""
        Nc, smax = self._ops_bk.convective_load(self.u)
        return Nc, to_numpy(smax)

    def _end(self, F_ok) -> None:
        """The checks of the step just taken as ``pending`` (arrays (B,)): the load finite, the
        velocity and pressure finite, and, with convection, the next step's largest speeds
        (its convective load kept for it, ``_kept_convection``)."""
        up_ok = finite_rows(self.u, (1, 2, 3)) & finite_rows(self.p, (1, 2))
        self._next = None
        checks = [F_ok, up_ok]
        if self.convection and self._uniform:
            Nc, smax = self._ops_bk.convective_load(self.u)
            self._next = [self.u, array_version(self.u), Nc, None]
            checks.append(smax)
            # the velocity is not written in place from now on (the load kept for it would
            # no longer be its own): a numpy array is made read-only, a tensor counts changes
            freeze(self.u)
        self.pending = tuple(checks)

    def settle(self, checks: tuple) -> np.ndarray:
        """Finish the step whose ``pending`` checks ``checks`` are (their host copy): the
        failures named, the failed flows restarted; returns the mask (B,) of failed flows."""
        act, over = self._act, self._over
        bad = act & ~(checks[0] > 0)
        self._fail(bad, lambda i: ValueError(f"step {self.nstep[i] + 1}: body force contains "
                                             "NaN or infinite values"))
        if self._next is not None:
            self._next[3] = np.asarray(checks[2], dtype=float)
        self.nstep += act
        if self.scheme == "quasi_steady":
            self.t += np.where(act, self.dt, 0.0)
        blown = act & ~(checks[1] > 0)
        self._fail(blown & ~bad & ~over, lambda i: SimulationBlowUpError(
            f"the flow blew up at step {self.nstep[i]} (t={self.t[i]:.4g}): non-finite "
            f"velocity or pressure (last CFL {self.cfl[i]:.3g}); reduce dt or the forcing"))
        bad = bad | over | blown
        if bad.any():
            self.reset(bad)
        return bad

    def _stokes_step(self, F, idx: np.ndarray) -> None:
        """The quasi-steady step of the flows ``idx``: steady Stokes with the load ``F``."""
        rows = _rows(idx)
        Fq = F[rows]
        if self.kT:  # drawn on the host from each flow's generator: the same draws
            Fq = Fq + self.backend.asarray(self.noise.sample(
                [self.rngs[i] for i in idx], noise_scale(self.kT, self.nu, self.dt))
            ) * self._noise_factor()
        # the load is finite here (``_begin``): no check of its own; the parts in threads
        u, p = self._run_parts(np.arange(idx.size), lambda k: self._stokes_solver(0.0).solve(
            Fq[_rows(k)], p0=self.p[rows][_rows(k)], check=False))
        if self._nu_t is not None:  # Stokes: u scales as 1 / nu, p does not
            u = u * (self.nu / self._nu_t)
        if idx.size == self.B:
            self.u, self.p = u, p
        else:  # torch: out of place, the fields before may be saved for the backward pass
            self.u, self.p = set_rows(self.u, rows, u), set_rows(self.p, rows, p)

    def _advance_uniform(self, F, Nc, second: bool) -> None:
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
        K = step_kernels(self.u)
        u, p = self.u, self.p
        rhs = K.bdf_rhs(F, ops.B, u, self._u_prev, Nc if self.convection else self._n_prev,
                        self._n_prev, self._gp, b1, b2, h, e1, e2)
        if self.scheme == "coupled":
            u_new, p_new = self._stokes_solver(h2).solve(rhs, p0=p)
        else:
            u_star = self._helmholtz(h2).solve(rhs, *self._coefficients(h2))
            dp = self._pressure().solve(-h2 * ops.divergence(u_star))
            u_new, self._gp = K.projected(u_star, ops.divergence_T(dp), h2_rows, ops.B,
                                          self._gp)
            p_new = p + dp
        self._u_prev, self.u, self.p = u, u_new, p_new
        if self.convection:
            self._n_prev = Nc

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

    def _march(self, F: np.ndarray, idx: np.ndarray, kept: tuple | None = None) -> np.ndarray:
        """The step of the unsteady schemes for the flows ``idx``: sub-steps of dt / 2^k until
        each has advanced dt (module docstring), the parts in parallel threads; returns the
        mask of flows the CFL limit failed."""
        over = np.zeros(self.B, dtype=bool)
        self._run_parts(idx, lambda part: self._march_part(part, F, over, kept))
        return over

    def _march_part(self, idx: np.ndarray, F: np.ndarray, over: np.ndarray,
                    kept: tuple | None = None) -> tuple:
        """``_march`` of the flows ``idx`` (only their rows of this object's arrays are
        written); ``kept``: the convective load and speeds of the step's start, all rows
        (``_kept_convection``), for its first sub-step."""
        if not idx.size:
            return ()
        ticks = 2 ** MAX_SUBSTEP_LEVEL  # the step in units of its finest sub-step
        left = np.full(self.B, 0, dtype=np.int64)
        left[idx] = ticks
        t0 = self.t.copy()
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
                Nc, smax = (self._ops_bk.convective_load(self.u[rows]) if self.convection
                            else (self._n_prev[rows], np.zeros(idx.size)))
                smax = to_numpy(smax)
            cfl = self.dt * smax / self.dr_min  # of a whole step
            level = np.maximum(np.ceil(np.log2(np.maximum(cfl / self.cfl_max, 1.0)) - 1e-12),
                               0).astype(np.int64)
            cut = level > MAX_SUBSTEP_LEVEL
            if cut.any():
                cfl_now = np.zeros(self.B)
                cfl_now[idx] = cfl
                over[idx[cut]] = True
                left[idx[cut]] = 0
                self._fail(over & (cfl_now > 0), lambda i, c=cfl_now: CFLError(
                    cfl_message(self.dt, self.nstep[i] + 1, self.t[i], c[i], self.cfl_max)
                    + f", and {ticks} sub-steps would not", float(c[i]), self.cfl_max))
                keep = ~cut
                idx, Nc, smax, level = idx[keep], Nc[keep], smax[keep], level[keep]
                if not idx.size:
                    return ()
            # the longest dyadic step that passes, at most twice the last one (the variable-step
            # BDF2 is zero-stable for ratios below 1 + sqrt 2), and within a step never longer
            # than its first sub-step (so the step's end is met exactly)
            if first:
                held = self._n_hist[idx] > 0
                h_last = np.where(held & (self._h_prev[idx] > 0), self._h_prev[idx], self.dt)
                last = np.round(np.log2(self.dt / h_last)).astype(np.int64)
                floor_level[idx] = np.where(held, np.maximum(level, last - 1), level)
            level = np.maximum(level, floor_level[idx])
            n = ticks >> level
            h = self.dt * n / ticks
            if first:
                self.cfl[idx] = h * smax / self.dr_min
                self.substeps[idx] = 0
                first = False
            self._advance(_rows(idx), F[self._index(_rows(idx))], h, Nc)
            self.substeps[idx] += 1
            left[idx] -= n
            self.t[idx] = t0[idx] + self.dt * (ticks - left[idx]) / ticks

    def _advance(self, idx: slice | np.ndarray, F: np.ndarray, h: np.ndarray, Nc: np.ndarray
                 ) -> None:
        """One sub-step of length ``h`` (s, per flow) of the flows ``idx`` (rows), their convective
        loads ``Nc``: BDF2/EXT2 with the step ratio's coefficients (BDF1/EXT1 after a
        restart)."""
        ops, bk = self._ops_bk, self.backend
        if self.kT:  # drawn on the host from each flow's generator: the same draws
            scale = np.sqrt(2.0 * self.kT * self.nu / h)
            F = F + bk.asarray(scale[:, None, None, None] * self.noise.sample(
                [self.rngs[i] for i in np.arange(self.B)[idx]], 1.0)) * self._noise_factor()
        second = (self.order == 2) & (self._n_hist[idx] > 0)
        w = np.where(second, h / np.where(self._h_prev[idx] > 0, self._h_prev[idx], 1.0), 1.0)
        b0, b1, b2, e1, e2 = bdf_ext(np.where(second, 2, 1), w)
        h2 = b0 / h
        h_host, h2_host = h, h2
        # the per-flow coefficients as the backend's arrays (host arithmetic above)
        b1, b2, e1, e2, h, h2 = (bk.asarray(c) for c in (b1, b2, e1, e2, h, h2))
        if self._dt_t is not None:  # h = (dt / dt_host) h: value 1, gradient in dt
            rate = self._dt_t / self.dt
            h, h2 = h * rate, h2 / rate
        rows = self._index(idx)
        u, up, n_prev, gp = self.u[rows], self._u_prev[rows], self._n_prev[rows], self._gp[rows]
        if not self.convection:
            e1, e2 = 0.0 * e1, 0.0 * e2
        K = step_kernels(u)
        rhs = K.bdf_rhs(F, ops.B, u, up, Nc if self.convection else n_prev, n_prev,
                        gp if self.scheme != "coupled" else 0.0 * gp, b1, b2, h, e1, e2)
        p = self.p[rows]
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
        self._store(idx, u, Nc, u_new, p_new, gp)
        self._n_hist[idx] = np.minimum(self._n_hist[idx] + 1, self.order - 1)
        self._h_prev[idx] = h_host

    def _store(self, idx, u, Nc, u_new, p_new, gp) -> None:
        """The sub-step's results in rows ``idx`` (a slice or indices): the new velocity,
        pressure and its load ``gp`` (None: not kept, the coupled scheme), and the history
        (``u`` and ``Nc`` of the step's start); the whole batch is rebound."""
        if isinstance(idx, slice) and idx == slice(0, self.B):
            self._u_prev, self.u, self.p = u, u_new, p_new
            if gp is not None:
                self._gp = gp
            if self.convection:
                self._n_prev = Nc
            return
        values = [("_u_prev", u), ("u", u_new), ("p", p_new)]
        if gp is not None:
            values.append(("_gp", gp))
        if self.convection:
            values.append(("_n_prev", Nc))
        for name, value in values:  # torch: out of place (the backward pass may need them)
            setattr(self, name, set_rows(getattr(self, name), idx, value))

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

    def _pool(self):
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=self.threads)
        return self._executor

    def flux(self) -> np.ndarray:
        """Q = (1/L1) int u1 dV of every flow (B,), um^3/s."""
        return namespace(self.u).sum(self._B_bk * self.u[:, 0], axis=(-2, -1)) \
            / self.ops.mesh.L1


@delegate("flows", ("backend", "cfl_max", "convection", "differentiate_in", "dr_min", "dt",
                    "forcing", "kT", "noise", "nu", "ops", "order", "scheme", "time_step",
                    "use_backend"))
class FlowView:
    """One flow of a batched stepper ``flows`` (its B = 1 case) with the interface of a
    single flow: ``u``, ``p``, ``t``, ``nstep``, ``cfl``, ``substeps`` of that flow, and
    ``step`` raising the flow's failure instead of reporting it; the configuration
    (``DELEGATED``: ``ops``, ``nu``, ``dt``, ``scheme``, ``kT``, ...) is that of ``flows``."""

    flows: BatchNavierStokes

    @property
    def u(self) -> np.ndarray:
        return self.flows.u[0]

    @property
    def p(self) -> np.ndarray:
        return self.flows.p[0]

    @property
    def t(self) -> float:
        return float(self.flows.t[0])

    @property
    def nstep(self) -> int:
        return int(self.flows.nstep[0])

    @property
    def cfl(self) -> float:
        return float(self.flows.cfl[0])

    @property
    def substeps(self) -> int:
        return int(self.flows.substeps[0])

    @property
    def rng(self) -> np.random.Generator | None:
        return None if self.flows.rngs is None else self.flows.rngs[0]

    @rng.setter
    def rng(self, value: np.random.Generator) -> None:
        self.flows.rngs = [value]

    def get_state(self):
        """A snapshot (copies) from which ``set_state`` continues identically."""
        return self.flows.get_state(0)

    def check_state(self, state) -> None:
        self.flows.check_state(state)

    def set_state(self, state) -> None:
        """Continue from a ``get_state`` snapshot (of this flow, or of a flow of a batch of
        the same configuration)."""
        self.flows.set_state(0, state)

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
        if self.flows.step(load=None if F is None else F[None])[0]:
            raise self.flows.failures[0]
        return self.u

    def run(self, n_steps: int) -> np.ndarray:
        for _ in range(int(n_steps)):
            self.step()
        return self.u

    def flux(self) -> float:
        """Q = (1/L1) int u1 dV (um^3/s)."""
        return float(to_numpy(self.flows.flux())[0])


class NavierStokes(FlowView):
    """One flow: ``BatchNavierStokes`` with B = 1 (``FlowView``). ``u`` is (3, n2, nz) on the
    free velocity nodes (um/s), ``p`` is on the Gauss points (um^2/s^2, rho = 1)."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 kT: float = 0.0, rng: np.random.Generator | None = None) -> None:
        """``kT``: thermal energy per unit density (um^5/s^2), 0 for a deterministic flow;
        ``rng``: the generator of the thermal noise (default: a fresh unseeded one)."""
        self.flows = BatchNavierStokes(mesh, nu, dt, 1, forcing, scheme, order, convection,
                                       cfl_max, kT=kT, rngs=None if rng is None else [rng])

    def set_initial_condition(self, u: np.ndarray, p: np.ndarray | None = None,
                              t: float = 0.0) -> None:
        """Start from velocity u (3, n2, nz) and pressure p; the BDF history restarts."""
        u = np.asarray(u, dtype=float)
        if u.shape != self.u.shape:
            raise ValueError(f"u: shape {u.shape}, expected {self.u.shape}")
        self.flows.start_from(0, u, p, t)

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

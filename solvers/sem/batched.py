"""Many flows on one mesh advanced in lockstep: the ``NavierStokes`` time stepper with a
leading batch axis, for B independent problems of one configuration (mesh, nu, dt, scheme).

Every operator and factorized solve acts on the whole stack at once (the fast-diagonalisation
products and the sparse products take all B right-hand sides together, the convection kernel
runs in parallel over the batch), so the fixed per-call cost of a small step is paid once for
B flows. The arithmetic of each flow is that of ``NavierStokes``: a batched flow agrees with a
single one step for step (bitwise where the products keep their order).

Each flow keeps its own time, step count and BDF history, so flows can be restarted one at a
time (``reset``). A flow that fails (non-finite load, CFL limit exceeded, non-finite result) is
reported in the mask ``step`` returns, with its reason in ``reasons`` (the message the single
stepper's exception would carry, prefixed with the exception's name), and restarted from rest;
the others are untouched.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from .fast_diag import helmholtz_solver, pressure_solver
from .fluctuations import check_kT, noise_scale, stochastic_stress
from .memory import check_memory
from .mesh import ExtrudedMesh
from .navier_stokes import BDF, cfl_message, operators_for, set_stepper_parameters
from .operators import Operators
from .stokes import StokesSolver

DEFAULT_THREADS = min(os.cpu_count() or 1, 4)  # threads of a batched step (measured: 2 cores)
_CONTROLLER = []


def _blas_controller():
    """threadpoolctl's controller of the loaded BLAS libraries (made once)."""
    if not _CONTROLLER:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER.append(ThreadpoolController())
    return _CONTROLLER[0]


class BatchNavierStokes:
    """B flows, BDF/EXT time stepping in lockstep. ``u`` (B, 3, n2, nz) on the free velocity
    nodes (um/s), ``p`` (B, np2, npz) on the Gauss points (um^2/s^2, rho = 1); ``t`` (B,) s."""

    def __init__(self, mesh: ExtrudedMesh | Operators, nu: float, dt: float, batch: int,
                 forcing: Sequence[float] = (0.0, 0.0, 0.0), scheme: str = "projection",
                 order: int = 2, convection: bool = True, cfl_max: float = 0.5,
                 threads: int = 1, kT: float = 0.0, rngs: list | None = None) -> None:
        """``threads``: parts of the batch advanced in parallel (``DEFAULT_THREADS`` is the
        machine's core count, at most 4); the results do not depend on it. ``kT``: thermal
        energy per unit density (um^5/s^2; 0: deterministic), ``rngs``: one generator per flow
        for its thermal noise (a list the owner may replace entries of; default fresh
        unseeded ones)."""
        self.ops = operators_for(mesh)
        if int(batch) != batch or batch < 1:
            raise ValueError(f"batch={batch!r}: must be an integer >= 1 (flows)")
        if int(threads) != threads or threads < 1:
            raise ValueError(f"threads={threads!r}: must be an integer >= 1")
        set_stepper_parameters(self, nu, dt, forcing, scheme, order, convection, cfl_max)
        m2, mz = self.ops.mesh.mesh2d, self.ops.mesh.meshz
        K = (m2.Kx, m2.Ky, mz.K)
        check_memory(K, self.ops.N, batch=int(batch), parts=("flows",),  # before the fields
                     what=f"{int(batch)} flows on the mesh {K[0]} x {K[1]} x {K[2]} elements, "
                          f"N={self.ops.N}",
                     lower="lower the batch (num_envs, workers) or the element counts or N")
        self.threads, self.B = int(threads), int(batch)
        self.kT = check_kT(kT)
        if rngs is not None and len(rngs) != self.B:
            raise ValueError(f"rngs: need one generator per flow ({self.B}), got {len(rngs)}")
        self.rngs = rngs if rngs is not None else (
            [np.random.default_rng() for _ in range(self.B)] if self.kT else None)
        self.noise = stochastic_stress(self.ops) if self.kT else None
        self._executor = None
        ops, B = self.ops, self.B
        self.u = np.zeros((B, 3, *ops.shape_u))
        self.p = np.zeros((B, *ops.shape_p))
        self.t = np.zeros(B)
        self.nstep = np.zeros(B, dtype=np.int64)
        self.cfl = np.zeros(B)
        self.reasons: list[str | None] = [None] * B
        self._u_prev = np.zeros_like(self.u)
        self._n_prev = np.zeros_like(self.u)
        self._n_hist = np.zeros(B, dtype=np.int64)  # history levels held (0 after a restart)
        self._stokes: dict[float, StokesSolver] = {}

    # -- state ------------------------------------------------------------------------------
    def reset(self, which: np.ndarray | None = None) -> None:
        """Restart the flows ``which`` (a boolean mask or indices; default all) from rest."""
        idx = np.arange(self.B) if which is None else np.asarray(which)
        for arr in (self.u, self.p, self._u_prev, self._n_prev):
            arr[idx] = 0.0
        self.t[idx] = 0.0
        self.nstep[idx] = 0
        self.cfl[idx] = 0.0
        self._n_hist[idx] = 0

    def get_state(self, i: int) -> dict:
        """A snapshot (copies) of flow ``i``, from which ``set_state(i, ...)`` continues."""
        return {"u": self.u[i].copy(), "p": self.p[i].copy(), "t": float(self.t[i]),
                "nstep": int(self.nstep[i]), "u_prev": self._u_prev[i].copy(),
                "n_prev": self._n_prev[i].copy(), "n_hist": int(self._n_hist[i])}

    def set_state(self, i: int, state: dict) -> None:
        """Continue flow ``i`` from a ``get_state`` snapshot."""
        self.u[i], self.p[i] = state["u"], state["p"]
        self.t[i], self.nstep[i] = state["t"], state["nstep"]
        self._u_prev[i], self._n_prev[i] = state["u_prev"], state["n_prev"]
        self._n_hist[i] = state["n_hist"]

    def set_state_from_single(self, i: int, state: dict) -> None:
        """Continue flow ``i`` from a ``NavierStokes.get_state`` snapshot (same mesh, nu, dt,
        scheme): its one-step BDF/EXT history becomes this flow's."""
        self.u[i], self.p[i] = state["u"], state["p"]
        self.t[i], self.nstep[i] = state["t"], state["nstep"]
        self._u_prev[i] = state["u_hist"][0] if state["u_hist"] else 0.0
        self._n_prev[i] = state["n_hist"][0] if state["n_hist"] else 0.0
        self._n_hist[i] = len(state["u_hist"])

    # -- stepping ---------------------------------------------------------------------------
    def _stokes_solver(self, h2: float) -> StokesSolver:
        s = self._stokes.get(h2)
        if s is None:
            s = StokesSolver(self.ops, self.nu, h2)
            self._stokes[h2] = s
        return s

    def _fail(self, bad: np.ndarray, reason) -> None:
        for i in np.nonzero(bad)[0]:
            if self.reasons[i] is None:
                self.reasons[i] = reason(i)

    def step(self, load: np.ndarray | None = None) -> np.ndarray:
        """Advance every flow one time step with the assembled loads ``load`` (B, 3, n2, nz),
        acting at the new time level. Returns the mask (B,) of flows that failed in this step
        (``reasons`` says why); they are restarted from rest. With ``threads`` > 1 the batch
        is split into that many contiguous parts advanced in parallel threads (the products
        and kernels release the interpreter lock)."""
        ops, B = self.ops, self.B
        self.reasons = [None] * B
        F = np.broadcast_to(ops.B[None] * self.forcing[:, None, None], self.u.shape)
        if load is not None:
            F = F + load
        bad = ~np.isfinite(F).all(axis=(1, 2, 3))
        self._fail(bad, lambda i: f"ValueError: step {self.nstep[i] + 1}: body force contains "
                   "NaN or infinite values")
        if bad.any():
            F = np.where(bad[:, None, None, None], 0.0, F)
        if self.kT:
            F = F + self.noise.sample(self.rngs, noise_scale(self.kT, self.nu, self.dt))
        parts = [slice(int(a[0]), int(a[-1]) + 1)
                 for a in np.array_split(np.arange(B), min(self.threads, B))]
        if len(parts) == 1:
            results = [self._advance(parts[0], F)]
        else:  # BLAS single-threaded meanwhile: the threads are the parallelism
            with _blas_controller().limit(limits=1, user_api="blas"):
                results = list(self._pool().map(lambda sl: self._advance(sl, F), parts))
        u_new, p_new, n_new = (np.concatenate([r[k] for r in results]) for k in range(3))
        cfl = np.concatenate([r[3] for r in results])
        if self.convection:
            self.cfl = cfl
            over = cfl > self.cfl_max
            self._fail(over, lambda i: "CFLError: " + cfl_message(
                self.dt, self.nstep[i] + 1, self.t[i], self.cfl[i], self.cfl_max))
            bad |= over
            self._n_prev = n_new
        if self.scheme != "quasi_steady":
            self._u_prev = self.u
            self._n_hist = np.minimum(self._n_hist + 1, self.order - 1)
        self.u, self.p = u_new, p_new
        return self._finish(bad)

    def _pool(self):
        if self._executor is None:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=self.threads)
        return self._executor

    def _advance(self, sl: slice, F: np.ndarray) -> tuple:
        """The new velocity, pressure and convective load, and the CFL numbers, of the flows
        ``sl`` (this object's arrays are only read)."""
        ops = self.ops
        F, u, p = F[sl], self.u[sl], self.p[sl]
        if self.scheme == "quasi_steady":
            u_new, p_new = self._stokes_solver(0.0).solve(np.ascontiguousarray(F), p0=p)
            return u_new, p_new, self._n_prev[sl], np.zeros(len(u))
        k = np.minimum(self.order, self._n_hist[sl] + 1)  # BDF order of each flow
        b0 = np.array([BDF[int(v)][0] for v in k])
        c = np.array([[*BDF[int(v)][1], 0.0][:2] for v in k])  # (b, 2) BDF coefficients
        e = np.array([[*BDF[int(v)][2], 0.0][:2] for v in k])  # (b, 2) extrapolation
        x = (slice(None), None, None, None)
        rhs = F + ops.B[None] * ((c[:, 0][x] * u + c[:, 1][x] * self._u_prev[sl]) / self.dt)
        Nc, cfl = self._n_prev[sl], np.zeros(len(u))
        if self.convection:
            Nc, smax = ops.convective_load(u)
            cfl = self.dt * smax / self.dr_min
            rhs = rhs + (e[:, 0][x] * Nc + e[:, 1][x] * self._n_prev[sl])
        h2 = b0 / self.dt
        u_new = np.empty_like(u)
        if self.scheme == "coupled":
            p_new = np.empty_like(p)
            for val in np.unique(h2):  # at most two groups: BDF1 (restarted) and BDF2
                g = h2 == val
                u_new[g], p_new[g] = self._stokes_solver(float(val)).solve(rhs[g], p0=p[g])
            return u_new, p_new, Nc, cfl
        rhs = rhs + ops.divergence_T(p)
        for val in np.unique(h2):
            g = h2 == val
            u_new[g] = helmholtz_solver(ops, self.nu, float(val)).solve(rhs[g])
        dp = pressure_solver(ops).solve(-h2[:, None, None] * ops.divergence(u_new))
        u_new = u_new + ops.divergence_T(dp) / (h2[x] * ops.B[None, None])
        return u_new, p + dp, Nc, cfl

    def _finish(self, bad: np.ndarray) -> np.ndarray:
        self.nstep += 1
        self.t += self.dt
        blown = ~(np.isfinite(self.u).all(axis=(1, 2, 3)) & np.isfinite(self.p).all(axis=(1, 2)))
        self._fail(blown & ~bad, lambda i: (
            f"SimulationBlowUpError: the flow blew up at step {self.nstep[i]} "
            f"(t={self.t[i]:.4g}): non-finite velocity or pressure (last CFL "
            f"{self.cfl[i]:.3g}); reduce dt or the forcing"))
        bad = bad | blown
        if bad.any():
            self.reset(bad)
        return bad

    def flux(self) -> np.ndarray:
        """Q = (1/L1) int u1 dV of every flow (B,), um^3/s."""
        return np.sum(self.ops.B * self.u[:, 0], axis=(-2, -1)) / self.ops.mesh.L1

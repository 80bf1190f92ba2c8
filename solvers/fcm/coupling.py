"""Two-way coupling of FCM particles and the spectral-element flow: one call of ``step``
advances fluid and particles by dt.

Per step, at the particle configuration Y^n: the monopole forces (external + trap + contact +
penalty restoring) and dipoles (torque part, and the stresslet found by iteration) are spread
onto the mesh; the fluid advances (any ``NavierStokes`` scheme: BDF2/EXT2 projection, coupled, or
quasi-steady Stokes for small omega a^2/nu); V, Omega, E are averaged from the new velocity; the
stresslet iteration repeats the fluid step until |E| < tol |V|/a (a per-particle secant on the
self-response, starting from Batchelor's S = (20/3) pi mu a^3 E); held particles update their
restoring force and torque (the paper's eqs. 8-9); free particles move by AB2, dY/dt = V (eq. 7).

Brownian motion (the fluid's ``kT`` > 0): the fluid step carries the random stress
(``solvers.sem.fluctuations``), so V = J u fluctuates with covariance (2 kT / dt) M, M = J S J^T
the discrete FCM mobility, exactly (fluctuation-dissipation of the discrete system). In the
quasi-steady scheme the particles then follow the midpoint scheme of Delong, Balboa Usabiaga,
Delgado-Buscalioni, Griffith & Donev (J. Chem. Phys. 140, 134110, 2014), which supplies the Ito
drift kT div M without extra solves: a random finite difference (RFD) adds the force pair
+-(kT/delta) W (W standard normal, delta = ``RFD_DELTA`` a) spread at Y + delta W and at Y (the
J S (div J^T) part), and the velocity is averaged at the midpoint Y + (dt/2) J(Y) u (the
(grad J) S J^T part); Y^{n+1} = Y^n + dt J(Y^{n+1/2}) u. In the unsteady schemes the particles
follow the interpolated fluctuating velocity (AB2, no drift term).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..sem.geometry import is_lobed, plane_walls, wall_distance
from ..sem.navier_stokes import NavierStokes
from .envelopes import FCM, torque_dipole
from .forces import ParticleError, Particles
from .kernels import pair_distances, plane_wall_distance, trap_and_contact

DIPOLES = ("none", "torque", "stresslet")
# Random finite difference displacement, in particle radii: the drift's bias is O(delta), its
# round-off O(eps / delta); 1e-4 keeps both below 1e-8 of the drift (Delong et al. use 1e-4 to
# 1e-6 of the grid spacing)
RFD_DELTA = 1e-4


@dataclass
class StepTimings:
    """Wall-clock seconds accumulated per phase."""

    spread: float = 0.0
    fluid: float = 0.0
    average: float = 0.0
    stresslet_fluid: float = 0.0
    other: float = 0.0
    steps: int = 0
    stresslet_iterations: int = 0


class FCMSimulation:
    """Fluid (``NavierStokes``) plus FCM ``Particles`` on its mesh."""

    def __init__(self, ns: NavierStokes, particles: Particles, dipole: str = "stresslet",
                 stresslet_tol: float = 0.01, stresslet_maxiter: int = 8,
                 velocity_floor: float | None = None, thermal_drift: bool = True) -> None:
        """``dipole``: "none" (monopoles only), "torque" (plus the antisymmetric dipole), or
        "stresslet" (plus the stresslet iteration to |E| < stresslet_tol |V|/a).
        ``thermal_drift``: with thermal noise in the quasi-steady scheme, the midpoint scheme
        with the RFD drift (default); False moves the particles by Euler-Maruyama without the
        Ito drift kT div M (wrong near walls: for demonstrations)."""
        if dipole not in DIPOLES:
            raise ValueError(f"dipole={dipole!r}: must be one of {DIPOLES}")
        if ns.kT and dipole == "stresslet":
            raise ValueError("dipole='stresslet' with kT > 0: the stresslet iteration is not "
                             "implemented for thermal noise; use dipole 'torque' or 'none'")
        self.ns, self.p = ns, particles
        self.fcm = FCM(ns.ops)
        self.mesh = ns.ops.mesh
        self.dipole = dipole
        self.thermal_drift = bool(thermal_drift)
        self.tol, self.maxiter = float(stresslet_tol), int(stresslet_maxiter)
        self.mu = ns.nu  # rho = 1
        n = particles.n
        self.V = np.zeros((n, 3))
        self.Omega = np.zeros((n, 3))
        self.E = np.zeros((n, 3, 3))
        self.S = np.zeros((n, 3, 3))
        self._V_prev: np.ndarray | None = None
        self.velocity_floor = velocity_floor
        m2 = self.mesh.mesh2d
        self.period = (self.mesh.L1 if m2.periodic[0] else None,
                       float(m2.Y.max() - m2.Y.min()) if m2.periodic[1] else None,
                       self.mesh.meshz.length if self.mesh.meshz.periodic else None)
        self._period_arr = np.array([L or 0.0 for L in self.period], dtype=float)
        self._planes = None if is_lobed(self.mesh) else plane_walls(self.mesh)
        self._bonded = np.zeros((n, n), dtype=np.bool_)
        for i, j in particles.bonded:
            self._bonded[i, j] = self._bonded[j, i] = True
        self._lo = (float(m2.X.min()), float(m2.Y.min()), float(self.mesh.meshz.breakpoints[0]))
        self.timings = StepTimings()
        self.power = 0.0
        self.last_forces = np.zeros((n, 3))
        self._wall_cache = None
        self.check_configuration(at_setup=True)

    # -- state ----------------------------------------------------------------------------
    def get_state(self) -> dict:
        """A snapshot (copies) of fluid, particles and the particle averages, from which
        ``set_state`` continues identically (with thermal noise, given the same state of the
        fluid's ``rng``, which is not part of it)."""
        return {"fluid": self.ns.get_state(), "particles": self.p.get_state(),
                "V": self.V.copy(), "Omega": self.Omega.copy(), "E": self.E.copy(),
                "S": self.S.copy(),
                "V_prev": None if self._V_prev is None else self._V_prev.copy()}

    def set_state(self, state: dict) -> None:
        """Continue from a ``get_state`` snapshot of a simulation of the same configuration."""
        self.ns.set_state(state["fluid"])
        self.p.set_state(state["particles"])
        self.V, self.Omega = state["V"].copy(), state["Omega"].copy()
        self.E, self.S = state["E"].copy(), state["S"].copy()
        self._V_prev = None if state["V_prev"] is None else state["V_prev"].copy()
        self._wall_cache = None

    # -- configuration checks --------------------------------------------------------------
    def _walls(self) -> tuple[np.ndarray, np.ndarray]:
        # the check after a move and the contact forces of the next step see the same Y
        Y = self.p.Y
        if self._wall_cache is None or not np.array_equal(self._wall_cache[0], Y):
            if self._planes is not None:  # box: plane walls only, numba
                dist = plane_wall_distance(Y, *self._planes)
            else:
                dist = wall_distance(self.mesh, Y)
            self._wall_cache = (Y.copy(), *dist)
        return self._wall_cache[1], self._wall_cache[2]

    def check_configuration(self, at_setup: bool = False) -> None:
        """Set-up: no particle overlaps another or a wall. During a run: every centre stays
        inside the fluid."""
        Y, a = self.p.Y, self.p.a
        dist, _ = self._walls()
        where = "at set-up" if at_setup else f"at step {self.ns.nstep} (t={self.ns.t:.4g})"
        bad = dist < (a if at_setup else 0.0)
        if bad.any():
            k = int(np.nonzero(bad)[0][0])
            if dist[k] < 0:
                raise ParticleError(f"particle {k} at {Y[k]} is outside the fluid {where}")
            raise ParticleError(f"particle {k} at {Y[k]} overlaps a wall {where}: centre "
                                f"{dist[k]:.3g} um from it, radius {a[k]:.3g}")
        if at_setup and self.p.n > 1:
            r = pair_distances(Y, self._period_arr)
            i, j = np.triu_indices(self.p.n, 1)
            bad = r[i, j] < (a[i] + a[j]) * (1 - 1e-9)
            if bad.any():
                k = int(np.nonzero(bad)[0][0])
                raise ParticleError(f"particles {i[k]} and {j[k]} overlap {where}: centres "
                                    f"{r[i[k], j[k]]:.3g} um apart, radii sum "
                                    f"{a[i[k]] + a[j[k]]:.3g}")

    # -- forces ----------------------------------------------------------------------------
    def monopole_forces(self, t: float) -> np.ndarray:
        p = self.p
        law = p.contact
        d, nrm = self._walls()
        fused = trap_and_contact(p.Y, p.a, p.stations, p.trap_k, p.trap_mask, self._period_arr,
                                 law is not None, float(law.F_c) if law else 0.0,
                                 float(law.xi) if law else 0.0, self._bonded, d, nrm)
        return p.external_force(t, self.V) + fused + p.F_restore

    # -- stepping --------------------------------------------------------------------------
    def _wrap(self, Y: np.ndarray) -> np.ndarray:
        """Y (Np, 3) with periodic coordinates brought into the periodic cell (in place)."""
        for i, L in enumerate(self.period):
            if L:
                lo = self._lo[i]
                Y[:, i] = lo + np.mod(Y[:, i] - lo, L)
        return Y

    def _after_move(self) -> None:
        self._wrap(self.p.Y)
        if not np.all(np.isfinite(self.p.Y)):
            raise FloatingPointError(f"particle positions blew up at step {self.ns.nstep}")
        self.check_configuration()

    def step(self) -> None:
        ns, p, fcm, T = self.ns, self.p, self.fcm, self.timings
        if ns.kT and ns.scheme == "quasi_steady":
            return self._brownian_step()
        t0 = time.perf_counter()
        t_new = ns.t + ns.dt
        F = self.monopole_forces(t_new)
        torque = p.T_restore if p.torque is None else p.external_torque(t_new, self.V) + p.T_restore
        t1 = time.perf_counter()
        env = fcm.envelopes(p.Y, p.a)
        G = torque_dipole(torque) if self.dipole != "none" else None
        if self.dipole == "stresslet":
            G = G + self.S
        load = fcm.spread(env, F, G)
        t2 = time.perf_counter()
        snap = ns.get_state() if self.dipole == "stresslet" else None
        ns.step(load=load)
        t3 = time.perf_counter()
        V, Omega, E = fcm.averages(env, ns.u)
        t4 = time.perf_counter()
        if self.dipole == "stresslet":
            E = self._stresslet_iteration(env, F, torque, snap, V, E)
            V, Omega, _ = fcm.averages(env, ns.u)
        t5 = time.perf_counter()
        self.power = float(np.sum(F * V) + np.sum(torque * Omega))
        self.last_forces = F
        self.V, self.Omega, self.E = V, Omega, E
        p.update_penalty(V, Omega, ns.dt, self.mu)
        Vm = V if self._V_prev is None else 1.5 * V - 0.5 * self._V_prev
        p.Y += ns.dt * Vm * ~p.hold_mask
        self._V_prev = V
        self._after_move()
        t6 = time.perf_counter()
        T.other += (t1 - t0) + (t6 - t5)
        T.spread += t2 - t1
        T.fluid += t3 - t2
        T.average += t4 - t3
        T.stresslet_fluid += t5 - t4
        T.steps += 1

    def _brownian_step(self) -> None:
        """One step of the midpoint scheme with the RFD drift (module docstring)."""
        ns, p, fcm = self.ns, self.p, self.fcm
        t0 = time.perf_counter()
        dt = ns.dt
        F = self.monopole_forces(ns.t + dt)
        torque = (p.T_restore if p.torque is None
                  else p.external_torque(ns.t + dt, self.V) + p.T_restore)
        free = ~p.hold_mask
        G = torque_dipole(torque) if self.dipole != "none" else None
        n = p.n
        if self.thermal_drift:
            W = ns.rng.standard_normal((n, 3)) * free  # drawn before the fluid's noise
            delta = RFD_DELTA * p.a[:, None]
            c = (ns.kT / delta) * W
            # the particles and their RFD images in one envelope evaluation and one spread
            env2 = fcm.envelopes(np.concatenate([p.Y, p.Y + delta * W]), np.tile(p.a, 2))
            G2 = None if G is None else np.concatenate([G, np.zeros_like(G)])
            load = fcm.spread(env2, np.concatenate([F - c, c]), G2)
        else:
            env = fcm.envelopes(p.Y, p.a)
            load = fcm.spread(env, F, G)
        t1 = time.perf_counter()
        ns.step(load=load)
        t2 = time.perf_counter()
        if self.thermal_drift:
            V0 = fcm.velocity(env2, ns.u)[:n]
            Y_mid = self._wrap(p.Y + 0.5 * dt * V0 * free)
            env = fcm.envelopes(Y_mid, p.a)
        V, Omega, E = fcm.averages(env, ns.u)
        t3 = time.perf_counter()
        self.power = float(np.sum(F * V) + np.sum(torque * Omega))
        self.last_forces = F
        self.V, self.Omega, self.E = V, Omega, E
        p.update_penalty(V, Omega, dt, self.mu)
        p.Y += dt * V * free
        self._V_prev = V
        self._after_move()
        T = self.timings
        T.spread += t1 - t0
        T.fluid += t2 - t1
        T.average += t3 - t2
        T.other += time.perf_counter() - t3
        T.steps += 1

    def _stresslet_iteration(self, env, F, torque, snap, V, E) -> np.ndarray:
        ns, fcm, p = self.ns, self.fcm, self.p
        a = p.a
        # tolerance scale |V|/a; a held particle has V -> 0, so the scale never drops below
        # velocity_floor / a (default: 10% of the largest fluid speed)
        floor = (self.velocity_floor if self.velocity_floor is not None
                 else 0.1 * float(np.abs(ns.u).max()))
        scale = np.maximum(np.linalg.norm(V, axis=1), floor) / a
        c = -3.0 / (20 * np.pi * self.mu * a**3)  # dE/dS of an isolated sphere (Batchelor)
        c = np.full(p.n, c)
        S_prev, E_prev = None, None
        for _ in range(self.maxiter):
            err = np.linalg.norm(E, axis=(1, 2))
            if np.all(err <= self.tol * np.maximum(scale, 1e-300)):
                break
            if S_prev is not None:  # per-particle secant on the response E(S)
                dS = (self.S - S_prev).reshape(p.n, -1)
                dE = (E - E_prev).reshape(p.n, -1)
                den = np.sum(dS * dS, axis=1)
                est = np.where(den > 0, np.sum(dE * dS, axis=1) / np.maximum(den, 1e-300), c)
                c = np.where(est < 0, est, c)
            S_prev, E_prev = self.S.copy(), E.copy()
            self.S = self.S - E / c[:, None, None]
            self.S = 0.5 * (self.S + np.swapaxes(self.S, 1, 2))
            tr = np.trace(self.S, axis1=1, axis2=2) / 3
            self.S -= tr[:, None, None] * np.eye(3)
            ns.set_state(snap)
            ns.step(load=fcm.spread(env, F, torque_dipole(torque) + self.S))
            self.timings.stresslet_iterations += 1
            V, _, E = fcm.averages(env, ns.u)
            scale = np.maximum(np.linalg.norm(V, axis=1), floor) / a
        return E

    def run(self, n_steps: int, progress: bool = False) -> None:
        it = range(int(n_steps))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="FCM steps", leave=False)
        for _ in it:
            self.step()


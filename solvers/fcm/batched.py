"""B FCM simulations of one configuration advanced in lockstep over a ``BatchNavierStokes``:
the particles of all B flows in single kernel calls (envelopes, traps and contacts, wall
distances), spreading and averaging as batched matrix products. Each simulation keeps its own
particle state; one that fails (its flow fails, or a particle leaves the fluid) is reported in
the mask ``step`` returns, with the reason, and the others go on. The physics of each
simulation is that of ``FCMSimulation`` with the monopole and torque dipole (the stresslet
iteration, which repeats the fluid step, is not batched), thermal noise included: with the
flows' kT > 0 in the quasi-steady scheme, the midpoint scheme with the random finite difference
drift (``solvers.fcm.coupling``), each simulation drawing from its own generator
(``ns.rngs[b]``: first its RFD direction, then the fluid's noise)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..sem.geometry import is_lobed, plane_walls, wall_distance
from ..sem.navier_stokes import BatchNavierStokes
from .coupling import RFD_DELTA
from .envelopes import FCM, torque_dipole
from .forces import Particles
from .kernels import plane_wall_distance, trap_and_contact_batch

BATCH_DIPOLES = ("none", "torque")


class BatchFCMSimulation:
    """B copies of the FCM particles ``template`` (radii, traps, holds and contact law shared;
    positions, stations, restoring forces and averages per copy) on the flows of ``ns``.

    ``drive``: the external force, a callable ``f(t, Y, V) -> (B, Np, 3)`` with t (B,) the new
    time level (s), Y and V (B, Np, 3); ``None`` for no external force."""

    def __init__(self, ns: BatchNavierStokes, template: Particles, dipole: str = "torque",
                 drive: Callable | None = None, thermal_drift: bool = True) -> None:
        """``thermal_drift``: with thermal noise in the quasi-steady scheme, the midpoint scheme
        with the RFD drift (default); False moves the particles by Euler-Maruyama without the
        Ito drift kT div M (wrong near walls: for demonstrations)."""
        if dipole not in BATCH_DIPOLES:
            raise ValueError(f"dipole={dipole!r}: the batched coupling takes one of "
                             f"{BATCH_DIPOLES} (the stresslet iteration is not batched)")
        if template.torque is not None:
            raise ValueError("template.torque: external torques are not batched")
        self.ns, self.template, self.dipole, self.drive = ns, template, dipole, drive
        self.brownian = bool(ns.kT) and ns.scheme == "quasi_steady"
        self.thermal_drift = bool(thermal_drift)
        self.fcm = FCM(ns.ops)
        self.mesh = ns.ops.mesh
        self.mu = ns.nu
        B, n = ns.B, template.n
        self.B, self.n = B, n
        self.a = template.a
        self._a_all = np.tile(template.a, B)
        rep = lambda x: np.repeat(np.asarray(x)[None], B, axis=0)  # noqa: E731
        self.Y, self.stations = rep(template.Y), rep(template.stations)
        self.trap_k = rep(template.trap_k)  # (B, Np): each simulation's trap stiffness
        self.F_restore, self.T_restore = np.zeros((B, n, 3)), np.zeros((B, n, 3))
        self.V, self.Omega = np.zeros((B, n, 3)), np.zeros((B, n, 3))
        self.E = np.zeros((B, n, 3, 3))
        self._V_prev = np.zeros((B, n, 3))
        self._first = np.ones(B, dtype=bool)  # no AB2 history yet
        self.power = np.zeros(B)
        self.last_forces = np.zeros((B, n, 3))
        m2 = self.mesh.mesh2d
        self.period = np.array([self.mesh.L1 if m2.periodic[0] else 0.0,
                                float(m2.Y.max() - m2.Y.min()) if m2.periodic[1] else 0.0,
                                self.mesh.meshz.length if self.mesh.meshz.periodic else 0.0])
        self._lo = np.array([m2.X.min(), m2.Y.min(), self.mesh.meshz.breakpoints[0]])
        self._planes = None if is_lobed(self.mesh) else plane_walls(self.mesh)
        self._bonded = np.zeros((n, n), dtype=np.bool_)
        for i, j in template.bonded:
            self._bonded[i, j] = self._bonded[j, i] = True
        law = template.contact
        self._law = (law is not None, float(law.F_c) if law else 0.0,
                     float(law.xi) if law else 0.0)
        self._held_any = bool(template.hold_mask.any() or template.hold_rotation.any())
        self.reasons: list[str | None] = [None] * B
        self._wall_cache: tuple | None = None

    # -- state ----------------------------------------------------------------------------
    def reset(self, which: np.ndarray, Y: np.ndarray, stations: np.ndarray) -> None:
        """Restart the simulations ``which`` (indices) with particles at ``Y`` and trap
        stations ``stations`` (len(which), Np, 3); their flows restart from rest."""
        idx = np.asarray(which)
        self.ns.reset(idx)
        self.Y[idx], self.stations[idx] = Y, stations
        for arr in (self.F_restore, self.T_restore, self.V, self.Omega, self.E, self._V_prev,
                    self.last_forces):
            arr[idx] = 0.0
        self.power[idx] = 0.0
        self._first[idx] = True

    def set_state_from_single(self, i: int, state: dict) -> None:
        """Continue simulation ``i`` from an ``FCMSimulation.get_state`` snapshot of the same
        configuration (its stresslets, not batched, are not taken)."""
        self.ns.set_state(i, state["fluid"])
        part = state["particles"]
        self.Y[i], self.stations[i] = part["Y"], part["stations"]
        self.F_restore[i], self.T_restore[i] = part["F_restore"], part["T_restore"]
        self.V[i], self.Omega[i], self.E[i] = state["V"], state["Omega"], state["E"]
        first = state["V_prev"] is None
        self._V_prev[i] = 0.0 if first else state["V_prev"]
        self._first[i] = first
        self._wall_cache = None

    # -- one step -------------------------------------------------------------------------
    def walls(self) -> tuple[np.ndarray, np.ndarray]:
        """Distance of every particle centre to the nearest wall (B, Np) and the inward
        normal (B, Np, 3). The check after a move and the contact forces of the next step see
        the same Y: computed once for it (positions changed in place, e.g. by a reset, are
        noticed)."""
        cache = self._wall_cache
        if cache is not None and np.array_equal(cache[0], self.Y):
            return cache[1], cache[2]
        Yf = self.Y.reshape(-1, 3)
        if self._planes is not None:
            d, nrm = plane_wall_distance(Yf, *self._planes)
        else:
            d, nrm = wall_distance(self.mesh, Yf)
        out = d.reshape(self.B, self.n), nrm.reshape(self.B, self.n, 3)
        self._wall_cache = (self.Y.copy(), *out)
        return out

    def _wrap(self, Y: np.ndarray) -> np.ndarray:
        """Y (B, Np, 3) with periodic coordinates brought into the periodic cell (in place)."""
        per = self.period > 0
        Y[..., per] = self._lo[per] + np.mod(Y[..., per] - self._lo[per], self.period[per])
        return Y

    def monopole_forces(self, t: np.ndarray) -> np.ndarray:
        """Drive + traps + contacts + penalty restoring force (B, Np, 3) at time t (B,)."""
        tp = self.template
        d, nrm = self.walls()
        F = trap_and_contact_batch(self.Y, tp.a, self.stations, self.trap_k, tp.trap_mask,
                                   self.period, *self._law, self._bonded, d, nrm)
        if self.drive is not None:
            ext = np.asarray(self.drive(t, self.Y, self.V), dtype=float)
            F = ext + F
        return F + self.F_restore

    def _envelopes(self, Y: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Per simulation the plane (B, n2, 4 Np) and line (B, 4 Np, nz) envelope factors of
        particles at Y (B, Np, 3; default the current positions), in the column layout of
        ``FCM.spread``."""
        B, n = self.B, self.n
        Y = self.Y if Y is None else Y
        A, Bc = self.fcm.envelope_factors(Y.reshape(-1, 3), self._a_all)
        n2, nz = A.shape[0], Bc.shape[1]
        Ab = np.ascontiguousarray(A.reshape(n2, 4, B, n).transpose(2, 0, 1, 3)).reshape(
            B, n2, 4 * n)
        Bb = np.ascontiguousarray(Bc.reshape(4, B, n, nz).transpose(1, 0, 2, 3)).reshape(
            B, 4 * n, nz)
        return Ab, Bb

    def _spread(self, A: np.ndarray, Bl: np.ndarray, F: np.ndarray, G: np.ndarray | None
                ) -> np.ndarray:
        n = self.n
        if G is None:
            A1, B1 = A[:, :, :n], Bl[:, :n, :]
            return (A1[:, None] * F.transpose(0, 2, 1)[:, :, None, :]) @ B1[:, None]
        coef = np.concatenate([F.transpose(0, 2, 1),
                               G.transpose(0, 2, 3, 1).reshape(self.B, 3, 3 * n)], axis=2)
        return A[:, None] @ (coef[:, :, :, None] * Bl[:, None])

    def _averages(self, A: np.ndarray, Bl: np.ndarray, u: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        B, n = self.B, self.n
        n2, nz = u.shape[-2:]
        M = (A.transpose(0, 2, 1) @ u.transpose(0, 2, 1, 3).reshape(B, n2, 3 * nz))
        M = M.reshape(B, 4, n, 3, nz)
        W = (M @ Bl.reshape(B, 4, n, nz)[..., None])[..., 0]  # (B, 4, n, 3)
        V = W[:, 0]
        Wd = W[:, 1:].transpose(0, 2, 1, 3)  # Wd[b, n, j, k] = int u_k d_j Delta2
        Omega = -0.5 * np.stack([Wd[..., 1, 2] - Wd[..., 2, 1], Wd[..., 2, 0] - Wd[..., 0, 2],
                                 Wd[..., 0, 1] - Wd[..., 1, 0]], axis=-1)
        E = -0.5 * (np.swapaxes(Wd, -1, -2) + Wd)
        return V, Omega, E

    def step(self) -> np.ndarray:
        """Advance every simulation by one time step; returns the mask (B,) of those that
        failed in it (``reasons`` says why). A failed simulation's particles are left where
        they were; its owner restarts it (``reset``)."""
        ns, tp = self.ns, self.template
        t_new = ns.t + ns.dt
        F = self.monopole_forces(t_new)
        torque = self.T_restore
        A, Bl = self._envelopes()
        G = (torque_dipole(torque.reshape(-1, 3)).reshape(self.B, self.n, 3, 3)
             if self.dipole != "none" else None)
        free = ~tp.hold_mask
        drift = self.brownian and self.thermal_drift
        if drift:  # the RFD force pair (``FCMSimulation._brownian_step``)
            W = np.stack([rng.standard_normal((self.n, 3)) for rng in ns.rngs]) * free
            delta = RFD_DELTA * tp.a[:, None]
            c = (ns.kT / delta) * W
            Ar, Br = self._envelopes(self.Y + delta * W)
            load = self._spread(A, Bl, F - c, G) + self._spread(Ar, Br, c, None)
        else:
            load = self._spread(A, Bl, F, G)
        failed = ns.step(load=load)
        reasons = list(ns.reasons)
        if drift:  # the velocity at the midpoint
            V0 = self._averages(A, Bl, ns.u)[0]
            Y_mid = self._wrap(self.Y + 0.5 * ns.dt * V0 * free)
            A, Bl = self._envelopes(Y_mid)
        V, Omega, E = self._averages(A, Bl, ns.u)
        self.power = np.sum(F * V, axis=(1, 2)) + np.sum(torque * Omega, axis=(1, 2))
        self.last_forces = F
        self.V, self.Omega, self.E = V, Omega, E
        if self._held_any:
            kF = 6 * np.pi * self.mu * tp.a[:, None] / tp.tau_restore
            kT = 8 * np.pi * self.mu * tp.a[:, None] ** 3 / tp.tau_restore
            self.F_restore -= ns.dt * kF * V * tp.hold_mask
            self.T_restore -= ns.dt * kT * Omega * tp.hold_rotation[:, None]
        if self.brownian:  # Euler-Maruyama (at the midpoint velocity with the drift)
            Vm = V
        else:
            Vm = np.where(self._first[:, None, None], V, 1.5 * V - 0.5 * self._V_prev)
        Y_old = self.Y
        self.Y = self._wrap(self.Y + ns.dt * Vm * free)
        self._V_prev, self._first = V, np.zeros(self.B, dtype=bool)
        finite = np.isfinite(self.Y).all(axis=(1, 2))
        d, _ = self.walls()
        outside = ~finite | (np.where(np.isfinite(d), d, -1.0) < 0).any(axis=1)
        for b in np.nonzero(outside & ~failed)[0]:
            k = int(np.argmin(np.where(np.isfinite(d[b]), d[b], -np.inf)))
            reasons[b] = (f"ParticleError: particle {k} at {self.Y[b, k]} is outside the "
                          f"fluid at step {ns.nstep[b]} (t={ns.t[b]:.4g})" if finite[b] else
                          f"FloatingPointError: particle positions blew up at step "
                          f"{ns.nstep[b]}")
        failed = failed | outside
        self.Y[failed] = Y_old[failed]
        self.reasons = reasons
        return failed

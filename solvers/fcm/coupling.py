"""Two-way coupling of FCM particles and the spectral-element flow, batch first:
``BatchFCMSimulation`` advances B simulations of one configuration in lockstep over a
``BatchNavierStokes`` (or ``BatchThermalFlow``), and ``FCMSimulation`` is its B = 1 case.

Per step, at the particle configuration Y^n: the monopole forces (external + trap + contact +
penalty restoring) and dipoles (torque part, and the stresslet found by iteration) are spread
onto the mesh; the fluid advances (any scheme: BDF2/EXT2 projection, coupled, or quasi-steady
Stokes for small omega a^2/nu); V, Omega, E are averaged from the new velocity; the stresslet
iteration repeats the fluid step of the simulations whose |E| >= tol |V|/a (masked re-steps: a
per-particle secant on the self-response, starting from Batchelor's S = (20/3) pi mu a^3 E);
held particles update their restoring force and torque (the paper's eqs. 8-9); free particles
move by AB2, dY/dt = V (eq. 7).

Brownian motion (the fluid's ``kT`` > 0): the fluid step carries the random stress
(``solvers.sem.fluctuations``), so V = J u fluctuates with covariance (2 kT / dt) M, M = J S J^T
the discrete FCM mobility, exactly (fluctuation-dissipation of the discrete system). In the
quasi-steady scheme the particles then follow the midpoint scheme of Delong, Balboa Usabiaga,
Delgado-Buscalioni, Griffith & Donev (J. Chem. Phys. 140, 134110, 2014), which supplies the Ito
drift kT div M without extra solves: a random finite difference (RFD) adds the force pair
+-(kT/delta) W (W standard normal, delta = ``RFD_DELTA`` a) spread at Y + delta W and at Y (the
J S (div J^T) part), and the velocity is averaged at the midpoint Y + (dt/2) J(Y) u (the
(grad J) S J^T part); Y^{n+1} = Y^n + dt J(Y^{n+1/2}) u. Each simulation draws from its own
generator (``ns.rngs[b]``: first its RFD direction, then the fluid's noise). In the unsteady
schemes the particles follow the interpolated fluctuating velocity (AB2, no drift term).

The particles of all B simulations go through single kernel calls (envelopes, traps and
contacts, wall distances), spreading and averaging through batched matrix products. A
simulation that fails (its flow fails, or a particle leaves the fluid) is reported in the mask
``step`` returns, with its exception in ``failures``, and the others go on.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..backend import (
    Backend,
    device,
    finite_rows,
    get_backend,
    namespace,
    on_backend,
    replace_rows,
    require_support,
    same_as,
    snapshot_of,
    to_host,
    to_numpy,
)
from ..delegate import delegate
from ..sem.geometry import is_lobed, plane_walls
from ..sem.navier_stokes import FlowView, Holder
from ..sem.thermal_flow import flow_view
from .envelopes import FCM, EPS_9x3, torque_dipole
from .forces import ParticleError, Particles
from .kernels import pair_distances, trap_and_contact, wall_distances
from .state import PARTICLE_FIELDS, FCMBatch, FCMState

DIPOLES = ("none", "torque", "stresslet")
# Random finite difference displacement, in particle radii: the drift's bias is O(delta), its
# round-off O(eps / delta); 1e-4 keeps both below 1e-8 of the drift (Delong et al. use 1e-4 to
# 1e-6 of the grid spacing)
RFD_DELTA = 1e-4
VELOCITY_FLOOR_FRACTION = 0.1  # stresslet tolerance scale: at least this of the fluid's speed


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


class BatchFCMSimulation:
    """B copies of the FCM particles ``template`` (radii, traps, holds and contact law shared;
    positions, stations, trap stiffnesses, restoring forces and averages per copy) on the flows
    of ``ns`` (B of them): the configuration; the simulations' state is a value, an
    ``FCMBatch`` (``rest()``), that ``step(state) -> (state, failed)`` advances.

    ``drive``: the external force, a callable ``f(t, Y, V) -> (B, Np, 3)`` with t (B,) the new
    time level (s), Y and V (B, Np, 3); ``None``: the template's ``external`` (an array, or a
    callable of one copy ``f(t, Y, V) -> (Np, 3)``, then B = 1). ``torque`` the same for
    external torques (the template's ``torque`` by default). ``dipole``: "none" (monopoles
    only), "torque" (plus the antisymmetric dipole) or "stresslet" (plus the stresslet
    iteration to |E| < stresslet_tol |V|/a, at most ``stresslet_maxiter`` re-steps).
    ``thermal_drift``: with thermal noise in the quasi-steady scheme, the midpoint scheme with
    the RFD drift (default); False moves the particles by Euler-Maruyama without the Ito drift
    kT div M (wrong near walls: for demonstrations)."""

    def __init__(self, ns, template: Particles, dipole: str = "torque",
                 drive: Callable | None = None, torque: Callable | None = None,
                 stresslet_tol: float = 0.01, stresslet_maxiter: int = 8,
                 velocity_floor: float | None = None, thermal_drift: bool = True) -> None:
        if dipole not in DIPOLES:
            raise ValueError(f"dipole={dipole!r}: must be one of {DIPOLES}")
        if ns.kT and dipole == "stresslet":
            raise ValueError("dipole='stresslet' with kT > 0: the stresslet iteration is not "
                             "implemented for thermal noise; use dipole 'torque' or 'none'")
        self.ns, self.template, self.dipole = ns, template, dipole
        B, n = ns.B, template.n
        self.B, self.n = B, n
        self.drive = drive if drive is not None else self._copy_law(template.external,
                                                                    "external force")
        self.torque = torque if torque is not None else self._copy_law(template.torque,
                                                                       "external torque")
        self.brownian = bool(ns.kT) and ns.scheme == "quasi_steady"
        self.thermal_drift = bool(thermal_drift)
        self.tol, self.maxiter = float(stresslet_tol), int(stresslet_maxiter)
        self.velocity_floor = velocity_floor
        self.fcm = FCM(ns.ops)
        self.mesh = ns.ops.mesh
        self.mu = ns.nu  # rho = 1
        self.a = template.a
        self._a_all = np.tile(template.a, B)
        m2 = self.mesh.mesh2d
        self.period = np.array([self.mesh.L1 if m2.periodic[0] else 0.0,
                                float(m2.Y.max() - m2.Y.min()) if m2.periodic[1] else 0.0,
                                self.mesh.meshz.length if self.mesh.meshz.periodic else 0.0])
        self._lo = np.array([m2.X.min(), m2.Y.min(), self.mesh.meshz.breakpoints[0]])
        self._bonded = np.zeros((n, n), dtype=np.bool_)
        for i, j in template.bonded:
            self._bonded[i, j] = self._bonded[j, i] = True
        law = template.contact
        self._law = (law is not None, float(law.F_c) if law else 0.0,
                     float(law.xi) if law else 0.0)
        self._held_any = bool(template.hold_mask.any() or template.hold_rotation.any())
        self._torque_free = self.torque is None and not self._held_any  # torques stay 0
        self.timings = StepTimings()
        self._wall_cache: tuple | None = None
        self.backend = get_backend("numpy")
        self._free = ~template.hold_mask
        self._consts = self._constants(self.backend)
        self.check_configuration(self.rest(), at_setup=True)

    def rest(self) -> FCMBatch:
        """The state of every simulation with the template's particles, its fluid at rest."""
        B, n, bk, tp = self.B, self.n, self.backend, self.template
        rep = lambda x: bk.asarray(np.repeat(np.asarray(x, dtype=float)[None], B, axis=0))  # noqa: E731
        zeros = lambda *shape: bk.asarray(np.zeros((B, *shape)))  # noqa: E731
        return FCMBatch(self.ns.rest(), rep(tp.Y), rep(tp.stations), rep(tp.trap_k),
                        rep(tp.F_restore), rep(tp.T_restore), zeros(n, 3), zeros(n, 3),
                        zeros(n, 3, 3), zeros(n, 3, 3), zeros(n, 3), zeros(), zeros(n, 3),
                        first=np.ones(B, dtype=bool), failures=(None,) * B)

    def convert(self, state: FCMBatch) -> FCMBatch:
        """``state`` in this simulation's backend's arrays (after ``use_backend``)."""
        bk = self.backend
        return dataclasses.replace(
            state, fluid=self.ns.convert(state.fluid),
            **{name: bk.asarray(to_numpy(getattr(state, name))) for name in PARTICLE_FIELDS})

    def use_backend(self, backend: str | Backend, device: str | None = None,
                    dtype: str = "float64") -> None:
        """Step in ``backend``'s arrays (``solvers.backend``), the fluid too, from now on
        (states made before: ``convert``); on torch a step is differentiable in the drive
        forces, the positions, the trap stiffness and stations. Torch steps monopoles and
        torque dipoles on plane and lobed walls, with traps, contacts and Brownian motion
        (ValueError for the stresslet iteration and the penalty hold, which are numpy
        only)."""
        bk = get_backend(backend, device, dtype)
        if self.dipole == "stresslet":
            require_support(bk, "stresslet")
        if self._held_any:
            require_support(bk, "penalty")
        self.ns.use_backend(bk)
        self.backend = bk
        self.fcm = on_backend(self.fcm, bk)
        self._consts = self._constants(bk)
        self._wall_cache = None

    def _constants(self, bk: Backend) -> dict:
        """The configuration's arrays the step reads, as ``bk``'s arrays (held once)."""
        tp = self.template
        info = self.mesh.info  # a lobed channel's curved x2 wall (kernels_torch.wall_distance)
        lobes = ((float(info["W2"]), tuple(tuple(map(float, c)) for c in info["cavities"]))
                 if is_lobed(self.mesh) else None)
        return {"a": bk.asarray(tp.a), "a_all": bk.asarray(self._a_all),
                "trap_mask": bk.asarray(tp.trap_mask), "bonded": bk.asarray(self._bonded),
                "period": bk.asarray(self.period), "lo": bk.asarray(self._lo),
                "free": bk.asarray(self._free), "lobes": lobes,
                "planes": tuple(bk.asarray(x) for x in plane_walls(self.mesh))}

    def _copy_law(self, src, name: str) -> Callable | None:
        """A force law of the template (an (Np, 3) array, or a callable of one copy
        ``f(t, Y, V) -> (Np, 3)``, then B = 1) as a law of the batch, refusing non-finite
        values (ParticleError naming the particle)."""
        if src is None:
            return None
        if callable(src) and self.B != 1:
            raise ValueError(f"template {name}: a callable of one copy; give a batched law "
                             "(drive=, torque=) for B > 1")

        def law(t, Y, V):
            val = (np.asarray(src(float(t[0]), Y[0], V[0]), dtype=float)[None] if callable(src)
                   else np.asarray(src, dtype=float))
            val = np.broadcast_to(val, Y.shape)
            if not np.isfinite(val).all():
                b, k = (int(v[0]) for v in np.nonzero(~np.all(np.isfinite(val), axis=2)))
                raise ParticleError(f"particle {k}: {name} {val[b, k]} is NaN or infinite at "
                                    f"t={float(t[b]):.4g}")
            return val

        return law

    # -- state ----------------------------------------------------------------------------
    def reset(self, state: FCMBatch, which: np.ndarray, Y: np.ndarray, stations: np.ndarray
              ) -> FCMBatch:
        """``state`` with the simulations ``which`` (indices) restarted with particles at
        ``Y`` and trap stations ``stations`` (len(which), Np, 3) and their flows from rest;
        the other rows keep their values (and on torch their graphs)."""
        idx = np.asarray(which)
        new = {"Y": replace_rows(state.Y, idx, Y),
               "stations": replace_rows(state.stations, idx, stations)}
        for name in ("F_restore", "T_restore", "V", "Omega", "E", "S", "V_prev",
                     "last_forces", "power"):
            new[name] = replace_rows(getattr(state, name), idx, 0.0)
        first = state.first.copy()
        first[idx] = True
        out = state.replace(fluid=self.ns.reset(state.fluid, idx), first=first, **new)
        self.check_configuration(out, at_setup=True, which=idx)
        return out

    def with_rows(self, state: FCMBatch, name: str, idx, value) -> FCMBatch:
        """``state`` with rows ``idx`` of its array ``name`` (one of ``PARTICLE_FIELDS``) set
        to ``value`` (out of place: the other rows keep their graphs on torch)."""
        if name not in PARTICLE_FIELDS:
            raise ValueError(f"{name!r}: not a particle field of the state {PARTICLE_FIELDS}")
        return state.replace(**{name: replace_rows(getattr(state, name), idx, value)})

    def check_state(self, snapshot) -> None:
        """ValueError unless ``snapshot`` is an ``FCMState`` that fits these simulations."""
        if not isinstance(snapshot, FCMState):
            raise ValueError(f"snapshot: the simulation must be an FCMState (the get_state of "
                             f"an FCM simulation), got {type(snapshot).__name__}")
        snapshot.check(self)

    def set_state(self, state: FCMBatch, i: int, snapshot: FCMState) -> FCMBatch:
        """``state`` with simulation ``i`` continued from the ``FCMState`` ``snapshot``
        (refused, ValueError, unless it fits); from it a step continues identically, in this
        batch or another of the same configuration (with thermal noise: given the same
        generator state)."""
        self.check_state(snapshot)
        first = snapshot.V_prev is None
        new = {name: replace_rows(getattr(state, name), [i], value) for name, value in (
            ("Y", snapshot.Y), ("stations", snapshot.stations),
            ("F_restore", snapshot.F_restore), ("T_restore", snapshot.T_restore),
            ("trap_k", snapshot.trap_k), ("V", snapshot.V), ("Omega", snapshot.Omega),
            ("E", snapshot.E), ("S", snapshot.S),
            ("V_prev", 0.0 if first else snapshot.V_prev))}
        flags = state.first.copy()
        flags[i] = first
        return state.replace(fluid=self.ns.set_state(state.fluid, i, snapshot.fluid),
                             first=flags, **new)

    # -- configuration ----------------------------------------------------------------------
    def walls(self, Y) -> tuple[np.ndarray, np.ndarray]:
        """Distance of every particle centre at ``Y`` (B, Np, 3) to the nearest wall (B, Np;
        inf without walls) and the inward normal (B, Np, 3). The check after a move and the
        contact forces of the next step see the same Y: computed once for it."""
        cache = self._wall_cache
        if cache is not None and same_as(cache[0], Y):
            return cache[1], cache[2]
        c = self._consts
        d, nrm = wall_distances(Y, c["planes"], c["lobes"], self.mesh)
        self._wall_cache = (snapshot_of(Y), d, nrm)
        return d, nrm

    def check_configuration(self, state: FCMBatch, at_setup: bool = False,
                            which: np.ndarray | None = None) -> None:
        """ParticleError naming the first particle of the first simulation of ``state`` (of
        ``which``, default all) that is outside the fluid (during a run) or, at set-up, that
        overlaps a wall or another particle."""
        d, Y = to_numpy(self.walls(state.Y)[0]), to_numpy(state.Y)
        nstep, t = state.fluid.nstep, state.fluid.t
        for b in (range(self.B) if which is None else np.atleast_1d(which)):
            where = ("at set-up" if at_setup else
                     f"at step {int(nstep[b])} (t={float(t[b]):.4g})")
            bad = d[b] < (self.a if at_setup else 0.0)
            if bad.any():
                k = int(np.nonzero(bad)[0][0])
                if d[b, k] < 0:
                    raise ParticleError(f"particle {k} at {Y[b, k]} is outside the fluid "
                                        f"{where}")
                raise ParticleError(f"particle {k} at {Y[b, k]} overlaps a wall {where}: "
                                    f"centre {d[b, k]:.3g} um from it, radius {self.a[k]:.3g}")
            if at_setup and self.n > 1:
                r = pair_distances(Y[b], self.period)
                i, j = np.triu_indices(self.n, 1)
                over = r[i, j] < (self.a[i] + self.a[j]) * (1 - 1e-9)
                if over.any():
                    k = int(np.nonzero(over)[0][0])
                    raise ParticleError(f"particles {i[k]} and {j[k]} overlap {where}: "
                                        f"centres {r[i[k], j[k]]:.3g} um apart, radii sum "
                                        f"{self.a[i[k]] + self.a[j[k]]:.3g}")

    def _wrap(self, Y: np.ndarray) -> np.ndarray:
        """Y (B, Np, 3) with periodic coordinates brought into the periodic cell (a new
        array: the positions before may be needed, by a failure or the backward pass)."""
        if not (self.period > 0).any():
            return Y
        c, xp = self._consts, namespace(Y)
        L = xp.where(c["period"] > 0, c["period"], 1.0)
        return xp.where(c["period"] > 0, c["lo"] + (Y - c["lo"]) % L, Y)

    # -- forces ----------------------------------------------------------------------------
    def monopole_forces(self, state: FCMBatch, t: np.ndarray, external=None) -> np.ndarray:
        """Drive + traps + contacts + penalty restoring force (B, Np, 3) at time t (B,) on the
        particles of ``state``; the drive is ``external`` (B, Np, 3) where given, else the
        ``drive`` law's."""
        c, bk = self._consts, self.backend
        d, nrm = self.walls(state.Y)
        F = trap_and_contact(state.Y, c["a"], state.stations, state.trap_k, c["trap_mask"],
                             c["period"], *self._law, c["bonded"], d, nrm)
        if external is not None:
            F = bk.asarray(external) + F
        elif self.drive is not None:
            F = bk.asarray(self.drive(t, state.Y, state.V)) + F
        return F + state.F_restore

    def _torques(self, state: FCMBatch, t: np.ndarray) -> np.ndarray:
        if self.torque is None:
            return state.T_restore
        return self.backend.asarray(self.torque(t, state.Y, state.V)) + state.T_restore

    def _envelopes(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per simulation the plane (B, n2, 4 Np) and line (B, 4 Np, nz) envelope factors of
        particles at Y (B, Np, 3), in the column layout of ``FCM.spread``."""
        B, n = self.B, self.n
        A, Bc = self.fcm.envelope_factors(Y.reshape(-1, 3), self._consts["a_all"])
        n2, nz = A.shape[0], Bc.shape[1]
        xp = namespace(A)
        return (xp.reshape(xp.permute_dims(A.reshape(n2, 4, B, n), (2, 0, 1, 3)), (B, n2, 4 * n)),
                xp.reshape(xp.permute_dims(Bc.reshape(4, B, n, nz), (1, 0, 2, 3)),
                           (B, 4 * n, nz)))

    def _spread(self, A: np.ndarray, Bl: np.ndarray, F: np.ndarray, G: np.ndarray | None
                ) -> np.ndarray:
        n = self.n
        xp = namespace(F)
        Ft = xp.permute_dims(F, (0, 2, 1))
        if G is None:
            A1, B1 = A[:, :, :n], Bl[:, :n, :]
            return (A1[:, None] * Ft[:, :, None, :]) @ B1[:, None]
        coef = xp.concat([Ft, xp.permute_dims(G, (0, 2, 3, 1)).reshape(F.shape[0], 3, 3 * n)],
                         axis=2)
        return A[:, None] @ (coef[:, :, :, None] * Bl[:, None])

    def _averages(self, A: np.ndarray, Bl: np.ndarray, u: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        B, n = u.shape[0], self.n
        n2, nz = u.shape[-2:]
        xp = namespace(u)
        M = (xp.permute_dims(A, (0, 2, 1))
             @ xp.permute_dims(u, (0, 2, 1, 3)).reshape(B, n2, 3 * nz))
        M = M.reshape(B, 4, n, 3, nz)
        W = (M @ Bl.reshape(B, 4, n, nz)[..., None])[..., 0]  # (B, 4, n, 3)
        V = W[:, 0]
        Wd = xp.permute_dims(W[:, 1:], (0, 2, 1, 3))  # Wd[b, n, j, k] = int u_k d_j Delta2
        # Omega_i = -1/2 eps_ijk Wd_jk: one product with the Levi-Civita symbol
        eps = xp.asarray(EPS_9x3, dtype=u.dtype, device=device(u))
        Omega = -0.5 * (xp.reshape(Wd, (B, n, 9)) @ eps)
        E = -0.5 * (xp.matrix_transpose(Wd) + Wd)
        return V, Omega, E

    def _dipoles(self, torque: np.ndarray, S) -> np.ndarray | None:
        # no torque law and no penalty hold: the torques, so their dipoles, stay 0
        if self.dipole == "none" or (self.dipole == "torque" and self._torque_free):
            return None
        G = torque_dipole(torque.reshape(-1, 3)).reshape(self.B, self.n, 3, 3)
        return G + S if self.dipole == "stresslet" else G

    # -- one step -------------------------------------------------------------------------
    def step(self, state: FCMBatch, external=None) -> tuple[FCMBatch, np.ndarray]:
        """Advance every simulation of ``state`` by one time step, driven by the external
        forces ``external`` (B, Np, 3; um^4/s^2, at the new time level; default the ``drive``
        law's); returns the new state and the mask (B,) of those that failed in it (the new
        state's ``failures`` say why).
        ``state`` itself is not changed. A failed simulation's particles are left where they
        were; its owner restarts it (``reset``)."""
        ns, tp, T = self.ns, self.template, self.timings
        fluid = state.fluid
        t0 = time.perf_counter()
        t_new = fluid.t + ns.dt
        F = self.monopole_forces(state, t_new, external)
        torque = self._torques(state, t_new)
        A, Bl = self._envelopes(state.Y)
        G = self._dipoles(torque, state.S)
        free = self._consts["free"]
        xp = namespace(F)
        drift = self.brownian and self.thermal_drift
        if drift:  # the RFD force pair (module docstring)
            W = np.stack([rng.standard_normal((self.n, 3)) for rng in ns.rngs])
            a = self._consts["a"]
            W = self.backend.asarray(W) * free
            delta = RFD_DELTA * a[:, None]
            c = (ns.kT / delta) * W
            Ar, Br = self._envelopes(state.Y + delta * W)
            load = self._spread(A, Bl, F - c, G) + self._spread(Ar, Br, c, None)
        else:
            load = self._spread(A, Bl, F, G)
        t1 = time.perf_counter()
        # the fluid's checks come to the host with the particles' below, in one transfer (a
        # failed flow's particles move with its non-finite velocity, then go back); the
        # stresslet iteration needs the fluid's failures before it
        deferred = self.dipole != "stresslet"
        if deferred:
            pending = ns.begin(fluid, load)
            u = pending.u
        else:
            new_fluid, failed = ns.step(fluid, load)
            failures, u = list(new_fluid.failures), new_fluid.u
        t2 = time.perf_counter()
        if drift:  # the velocity at the midpoint
            V0 = self._averages(A, Bl, u)[0]
            Y_mid = self._wrap(state.Y + 0.5 * ns.time_step * V0 * free)
            A, Bl = self._envelopes(Y_mid)
        V, Omega, E = self._averages(A, Bl, u)
        t3 = time.perf_counter()
        S = state.S
        if self.dipole == "stresslet":
            new_fluid, S, E = self._stresslet_iteration(fluid, new_fluid, A, Bl, F, torque,
                                                        S, V, E, failed, failures)
            V, Omega, _ = self._averages(A, Bl, new_fluid.u)
        t4 = time.perf_counter()
        power = xp.sum(F * V, axis=(1, 2))
        if not self._torque_free:
            power = power + xp.sum(torque * Omega, axis=(1, 2))
        F_restore, T_restore = state.F_restore, state.T_restore
        if self._held_any:
            kF = 6 * np.pi * self.mu * tp.a[:, None] / tp.tau_restore
            kT = 8 * np.pi * self.mu * tp.a[:, None] ** 3 / tp.tau_restore
            F_restore = F_restore - ns.dt * kF * V * tp.hold_mask
            T_restore = T_restore - ns.dt * kT * Omega * tp.hold_rotation[:, None]
        bk = self.backend
        if self.brownian:  # Euler-Maruyama (at the midpoint velocity with the drift)
            Vm = V
        else:
            Vm = 1.5 * V - 0.5 * state.V_prev  # AB2; Euler where there is no history yet
            if state.first.any():
                Vm = xp.where(bk.asarray(state.first)[:, None, None], V, Vm)
        Y = self._wrap(state.Y + ns.time_step * Vm * free)  # dt: maybe a tensor
        if deferred:
            *checks, finite, d = to_host(*pending.checks, finite_rows(Y, (1, 2)),
                                         self.walls(Y)[0])
            new_fluid, failed = ns.settle(pending, checks)
            failures = list(new_fluid.failures)
            finite = finite > 0
        else:  # numpy (the stresslet iteration)
            finite, d = finite_rows(Y, (1, 2)), self.walls(Y)[0]
        outside = ~finite | ~(d >= 0).all(axis=1)  # a NaN distance is outside
        nstep, t_now = new_fluid.nstep, new_fluid.t
        for b in np.nonzero(outside & ~failed)[0] if outside.any() else ():
            k = int(np.argmin(np.where(np.isnan(d[b]), -np.inf, d[b])))
            failures[b] = (ParticleError(f"particle {k} at {to_numpy(Y[b, k])} is outside "
                                         f"the fluid at step {nstep[b]} (t={t_now[b]:.4g})")
                           if finite[b] else FloatingPointError(
                               f"particle positions blew up at step {nstep[b]}"))
        failed = failed | outside
        if failed.any():  # back where they were
            Y = xp.where(bk.asarray(failed)[:, None, None], state.Y, Y)
        new = FCMBatch(new_fluid, Y, state.stations, state.trap_k, F_restore, T_restore, V,
                       Omega, E, S, V, power, F, first=np.zeros(self.B, dtype=bool),
                       failures=tuple(failures))
        t5 = time.perf_counter()
        T.spread += t1 - t0
        T.fluid += t2 - t1
        T.average += t3 - t2
        T.stresslet_fluid += t4 - t3
        T.other += t5 - t4
        T.steps += 1
        return new, failed

    def _stresslet_iteration(self, before, fluid, A, Bl, F, torque, S, V, E, failed,
                             failures) -> tuple:
        """The stresslets S that make every particle's strain rate vanish (to the tolerance):
        re-steps of the simulations not yet converged from ``before``, their fluid before the
        step (``fluid`` after it). Returns the fluid, S and E after the last re-step."""
        ns, a = self.ns, self.a
        # tolerance scale |V|/a; a held particle has V -> 0, so the scale never drops below
        # velocity_floor / a (default: VELOCITY_FLOOR_FRACTION of the largest fluid speed)
        floor = (np.full(self.B, float(self.velocity_floor)) if self.velocity_floor is not None
                 else VELOCITY_FLOOR_FRACTION * np.abs(fluid.u).max(axis=(1, 2, 3)))
        scale = np.maximum(np.linalg.norm(V, axis=2), floor[:, None]) / a
        c = np.full((self.B, self.n), -3.0 / (20 * np.pi * self.mu) / a**3)  # dE/dS, Batchelor
        S_prev, E_prev = None, None
        Gt = torque_dipole(torque.reshape(-1, 3)).reshape(self.B, self.n, 3, 3)
        for _ in range(self.maxiter):
            err = np.linalg.norm(E, axis=(2, 3))
            todo = ~np.all(err <= self.tol * np.maximum(scale, 1e-300), axis=1) & ~failed
            if not todo.any():
                break
            if S_prev is not None:  # per-particle secant on the response E(S)
                dS = (S - S_prev).reshape(self.B, self.n, -1)
                dE = (E - E_prev).reshape(self.B, self.n, -1)
                den = np.sum(dS * dS, axis=2)
                est = np.where(den > 0, np.sum(dE * dS, axis=2) / np.maximum(den, 1e-300), c)
                c = np.where(todo[:, None] & (est < 0), est, c)
            S_prev, E_prev = S, E
            S_new = S - E / c[:, :, None, None]
            S_new = 0.5 * (S_new + np.swapaxes(S_new, 2, 3))
            S_new = S_new - (np.trace(S_new, axis1=2, axis2=3) / 3)[:, :, None, None] * np.eye(3)
            S = np.where(todo[:, None, None, None], S_new, S)
            # the simulations to re-step from their fluid before the step, the others as
            # they are
            fluid, bad = ns.step(ns.select(todo, before, fluid),
                                 load=self._spread(A, Bl, F, Gt + S), which=todo)
            for b in np.nonzero(bad)[0]:
                failures[b] = fluid.failures[b]
            failed |= bad
            self.timings.stresslet_iterations += int(todo.sum())
            Vn, _, En = self._averages(A, Bl, fluid.u)
            E = np.where(todo[:, None, None, None], En, E)
            V = np.where(todo[:, None, None], Vn, V)
            scale = np.maximum(np.linalg.norm(V, axis=2), floor[:, None]) / a
        # the fluid's failures of the step and of every re-step (a re-step's own record
        # starts empty)
        return fluid.replace(failures=tuple(failures)), S, E

    def run(self, state: FCMBatch, n_steps: int, progress: bool = False
            ) -> tuple[FCMBatch, np.ndarray]:
        """``n_steps`` steps from ``state``; returns the state after them and the mask of
        simulations that failed in any of them."""
        it = range(int(n_steps))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="FCM steps", leave=False)
        failed = np.zeros(self.B, dtype=bool)
        for _ in it:
            state, bad = self.step(state)
            failed |= bad
        return state, failed


def _fluid_of(state: FCMBatch):
    return state.fluid


def _with_fluid(state: FCMBatch, fluid) -> FCMBatch:
    return state.replace(fluid=fluid)


def _row_field(name: str) -> property:
    def get(self):  # the row of the current state (read-only on numpy: a value's)
        row = to_numpy(getattr(self.holder.value, name)[0])
        if row.flags.writeable:
            row = row.view()
            row.flags.writeable = False
        return row

    def put(self, value) -> None:
        self.holder.value = self.batch.with_rows(self.holder.value, name, [0], value)

    return property(get, put, doc=f"``{name}`` of the current state's row (Particles)")


class RowParticles(Particles):
    """The ``Particles`` of a B = 1 simulation (``FCMSimulation``): the positions, stations,
    restoring forces and trap stiffness are the row of the state its ``holder`` holds, read
    when asked (read-only: assign a new array to change them), a host copy on torch made
    when read (no copy at every step: the steps stay on the device)."""

    batch: BatchFCMSimulation  # the batch of one whose row these are
    holder: Holder
    Y = _row_field("Y")
    stations = _row_field("stations")
    F_restore = _row_field("F_restore")
    T_restore = _row_field("T_restore")
    trap_k = _row_field("trap_k")


@delegate("batch", ("a", "backend", "brownian", "dipole", "drive", "fcm", "maxiter", "mesh",
                    "mu", "n", "period", "template", "thermal_drift", "timings", "tol",
                    "torque", "velocity_floor"))
class FCMSimulation:
    """Fluid (a ``NavierStokes`` or ``ThermalFlow``: one flow) plus FCM ``Particles`` on its
    mesh: ``BatchFCMSimulation`` with B = 1 and the current state (``state``, an ``FCMBatch``
    of one simulation, held in ``holder``: its own, or its pump's). ``particles`` stays the
    simulation's own: its positions, stations and restoring forces are the state's row.
    ``step`` raises what fails (``ParticleError``, ``CFLError``, ...)."""

    def __init__(self, ns: FlowView, particles: Particles, dipole: str = "stresslet",
                 stresslet_tol: float = 0.01, stresslet_maxiter: int = 8,
                 velocity_floor: float | None = None, thermal_drift: bool = True) -> None:
        """``dipole``: "none" (monopoles only), "torque" (plus the antisymmetric dipole), or
        "stresslet" (plus the stresslet iteration to |E| < stresslet_tol |V|/a).
        ``thermal_drift``: see ``BatchFCMSimulation``. The flow ``ns`` continues from its
        state now."""
        batch = BatchFCMSimulation(ns.flows, particles, dipole, stresslet_tol=stresslet_tol,
                                   stresslet_maxiter=stresslet_maxiter,
                                   velocity_floor=velocity_floor, thermal_drift=thermal_drift)
        holder = Holder(batch.rest().replace(fluid=ns.state))
        self._bind(batch, particles, holder)
        ns.holder = self.ns.holder  # the flow object given reads the simulation's fluid

    @classmethod
    def view(cls, batch: BatchFCMSimulation, particles: Particles, holder: Holder
             ) -> FCMSimulation:
        """The one simulation of the B = 1 ``batch`` whose state ``holder`` holds;
        ``particles`` (the batch's template) then reads its row."""
        if batch.B != 1:
            raise ValueError(f"batch: a view needs a batch of one simulation, got B={batch.B}")
        self = cls.__new__(cls)
        self._bind(batch, particles, holder)
        return self

    def _bind(self, batch: BatchFCMSimulation, particles: Particles, holder: Holder) -> None:
        """The flow view and the particles over the state ``holder`` holds."""
        self.batch, self.holder, self.p = batch, holder, particles
        self.ns = flow_view(batch.ns, Holder.part(holder, _fluid_of, _with_fluid))
        particles.__class__ = RowParticles
        particles.batch, particles.holder = batch, holder

    @property
    def state(self) -> FCMBatch:
        """The current state (an ``FCMBatch`` of one simulation)."""
        return self.holder.value

    @state.setter
    def state(self, value: FCMBatch) -> None:
        self.holder.value = value

    Y = property(lambda self: self.p.Y)
    stations = property(lambda self: self.p.stations)
    trap_k = property(lambda self: self.p.trap_k)
    F_restore = property(lambda self: self.p.F_restore)
    T_restore = property(lambda self: self.p.T_restore)

    @property
    def V(self) -> np.ndarray:
        return self.state.V[0]

    @property
    def Omega(self) -> np.ndarray:
        return self.state.Omega[0]

    @property
    def E(self) -> np.ndarray:
        return self.state.E[0]

    @property
    def S(self) -> np.ndarray:
        return self.state.S[0]

    @property
    def power(self) -> float:
        return float(self.state.power[0])

    @property
    def last_forces(self) -> np.ndarray:
        return self.state.last_forces[0]

    @property
    def failures(self) -> tuple:
        return self.state.failures

    def use_backend(self, backend: str | Backend, device: str | None = None,
                    dtype: str = "float64") -> None:
        """``BatchFCMSimulation.use_backend``, the state converted."""
        self.batch.use_backend(backend, device, dtype)
        self.state = self.batch.convert(self.state)

    def walls(self) -> tuple[np.ndarray, np.ndarray]:
        """``BatchFCMSimulation.walls`` of the current positions."""
        return self.batch.walls(self.state.Y)

    def check_configuration(self, at_setup: bool = False) -> None:
        self.batch.check_configuration(self.state, at_setup)

    def monopole_forces(self, t: float) -> np.ndarray:
        """Drive + traps + contacts + penalty restoring force (Np, 3) at time t (s)."""
        return self.batch.monopole_forces(self.state, np.array([float(t)]))[0]

    def get_state(self) -> FCMState:
        """A snapshot (copies) of fluid, particles and the particle averages, from which
        ``set_state`` continues identically (with thermal noise, given the same state of the
        fluid's ``rng``, which is not part of it); the same as a batch state's ``row(i)``."""
        return self.state.row(0)

    def set_state(self, state: FCMState) -> None:
        """Continue from a ``get_state`` snapshot of a simulation of the same configuration."""
        self.state = self.batch.set_state(self.state, 0, state)

    def step(self) -> None:
        self.state, bad = self.batch.step(self.state)
        if bad[0]:
            raise self.state.failures[0]

    def run(self, n_steps: int, progress: bool = False) -> None:
        it = range(int(n_steps))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="FCM steps", leave=False)
        for _ in it:
            self.step()


__all__ = ["DIPOLES", "RFD_DELTA", "BatchFCMSimulation", "FCMBatch", "FCMSimulation",
           "FCMState", "RowParticles", "StepTimings"]

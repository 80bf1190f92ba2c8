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
    require_support,
    same_as,
    set_rows,
    snapshot_of,
    to_host,
    to_numpy,
)
from ..delegate import delegate
from ..sem.geometry import is_lobed, plane_walls
from ..sem.navier_stokes import FlowView
from ..sem.thermal_flow import flow_view
from .envelopes import FCM, EPS_9x3, torque_dipole
from .forces import ParticleError, Particles
from .kernels import pair_distances, trap_and_contact, wall_distances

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


@dataclass
class FCMState:
    """A snapshot of one simulation (copies): its fluid (a ``FlowState`` or
    ``ThermalFlowState``), the particles' positions, trap stations and restoring force and
    torque (Np, 3), their trap stiffnesses (Np,; um^3/s^2), the averaged V, Omega (Np, 3),
    E and the stresslet S (Np, 3, 3), and the previous V of the AB2 step (None before the
    first). ``check`` says whether it fits a
    simulation."""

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

    def check(self, sim: BatchFCMSimulation) -> None:
        """ValueError naming the first entry that does not fit ``sim`` (its fluid's snapshot
        checks itself; the particle arrays must have the shapes of ``sim``'s particles and
        be finite)."""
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


class BatchFCMSimulation:
    """B copies of the FCM particles ``template`` (radii, traps, holds and contact law shared;
    positions, stations, trap stiffnesses, restoring forces and averages per copy) on the flows
    of ``ns`` (B of them).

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
        rep = lambda x: np.repeat(np.asarray(x, dtype=float)[None], B, axis=0)  # noqa: E731
        self.Y, self.stations = rep(template.Y), rep(template.stations)
        self.trap_k = rep(template.trap_k)  # (B, Np): each simulation's trap stiffness
        self.F_restore, self.T_restore = rep(template.F_restore), rep(template.T_restore)
        self.V, self.Omega = np.zeros((B, n, 3)), np.zeros((B, n, 3))
        self.E, self.S = np.zeros((B, n, 3, 3)), np.zeros((B, n, 3, 3))
        self._V_prev = np.zeros((B, n, 3))
        self._first = np.ones(B, dtype=bool)  # no AB2 history yet
        self.power = np.zeros(B)
        self.last_forces = np.zeros((B, n, 3))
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
        self.failures: list[Exception | None] = [None] * B
        self.timings = StepTimings()
        self._wall_cache: tuple | None = None
        self.backend = get_backend("numpy")
        self._free = ~template.hold_mask
        self._consts = self._constants(self.backend)
        self.check_configuration(at_setup=True)

    # the state held in the backend's arrays (the rest is bookkeeping, numpy)
    STATE_ARRAYS = ("Y", "stations", "trap_k", "F_restore", "T_restore", "V", "Omega", "E",
                    "S", "_V_prev", "power", "last_forces")

    def use_backend(self, backend: str | Backend, device: str | None = None,
                    dtype: str = "float64") -> None:
        """Hold the particles' state and the fluid in ``backend``'s arrays from now on
        (``solvers.backend``); on torch a step is differentiable in the drive forces, the
        positions, the trap stiffness and stations. Torch steps monopoles and torque dipoles on
        plane and lobed walls, with traps, contacts and Brownian motion (ValueError for the
        stresslet iteration and the penalty hold, which are numpy only)."""
        bk = get_backend(backend, device, dtype)
        if self.dipole == "stresslet":
            require_support(bk, "stresslet")
        if self._held_any:
            require_support(bk, "penalty")
        self.ns.use_backend(bk)
        self.backend = bk
        for name in self.STATE_ARRAYS:
            setattr(self, name, bk.asarray(to_numpy(getattr(self, name))))
        self.fcm = on_backend(self.fcm, bk)
        self._consts = self._constants(bk)
        self._wall_cache = None

    def tensors(self) -> dict:
        """The state the steps carry (``STATE_ARRAYS``, and the flows' as "ns.NAME") by name:
        the backend's arrays (on torch what carries gradients from one step to the next)."""
        out = {name: getattr(self, name) for name in self.STATE_ARRAYS}
        out.update({f"ns.{k}": v for k, v in self.ns.tensors().items()})
        return out

    def set_tensors(self, values: dict) -> None:
        """Replace parts of the state by ``values`` (names of ``tensors``)."""
        fluid = {k[3:]: v for k, v in values.items() if k.startswith("ns.")}
        for name, value in values.items():
            if name.startswith("ns."):
                continue
            if name not in self.STATE_ARRAYS:
                raise ValueError(f"{name!r}: not part of the simulations' state")
            setattr(self, name, value)
        if fluid:
            self.ns.set_tensors(fluid)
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

    @property
    def reasons(self) -> list[str | None]:
        """Why each simulation failed in the last step: "ExceptionName: message", or None."""
        return [None if e is None else f"{type(e).__name__}: {e}" for e in self.failures]

    # -- state ----------------------------------------------------------------------------
    def reset(self, which: np.ndarray, Y: np.ndarray, stations: np.ndarray) -> None:
        """Restart the simulations ``which`` (indices) with particles at ``Y`` and trap
        stations ``stations`` (len(which), Np, 3); their flows restart from rest."""
        idx = np.asarray(which)
        self.ns.reset(idx)  # the other rows keep their graphs (torch)
        self.set_rows("Y", idx, Y)
        self.set_rows("stations", idx, stations)
        for name in ("F_restore", "T_restore", "V", "Omega", "E", "S", "_V_prev",
                     "last_forces", "power"):
            self.set_rows(name, idx, 0.0)
        self._first[idx] = True
        self.check_configuration(at_setup=True, which=idx)

    def set_rows(self, name: str, idx, value) -> None:
        """Rows ``idx`` of the state array ``name`` (one of ``STATE_ARRAYS``) set to ``value``:
        in place on numpy (the single pump's objects view the rows), out of place on torch
        (the values before may be saved for a backward pass)."""
        setattr(self, name, set_rows(getattr(self, name), idx, value))

    def get_state(self, i: int) -> FCMState:
        """A snapshot (copies) of simulation ``i``; ``set_state`` continues from it
        identically, in this batch or another of the same configuration (with thermal noise:
        given the same generator state)."""
        def copy(x):  # on the host (a tensor detached)
            return np.array(to_numpy(x[i]))

        return FCMState(self.ns.get_state(i), copy(self.Y), copy(self.stations),
                        copy(self.F_restore), copy(self.T_restore), copy(self.trap_k),
                        copy(self.V), copy(self.Omega), copy(self.E), copy(self.S),
                        None if self._first[i] else copy(self._V_prev))

    def check_state(self, state) -> None:
        """ValueError unless ``state`` is an ``FCMState`` that fits these simulations."""
        if not isinstance(state, FCMState):
            raise ValueError(f"snapshot: the simulation must be an FCMState (the get_state of "
                             f"an FCM simulation), got {type(state).__name__}")
        state.check(self)

    def set_state(self, i: int, state: FCMState) -> None:
        """Continue simulation ``i`` from a ``get_state`` snapshot (refused, ValueError,
        unless it fits)."""
        self.check_state(state)
        self.ns.set_state(i, state.fluid)
        first = state.V_prev is None
        for name, value in (("Y", state.Y), ("stations", state.stations),
                            ("F_restore", state.F_restore), ("T_restore", state.T_restore),
                            ("trap_k", state.trap_k), ("V", state.V), ("Omega", state.Omega),
                            ("E", state.E), ("S", state.S),
                            ("_V_prev", 0.0 if first else state.V_prev)):
            self.set_rows(name, i, value)
        self._first[i] = first
        self._wall_cache = None

    # -- configuration ----------------------------------------------------------------------
    def walls(self) -> tuple[np.ndarray, np.ndarray]:
        """Distance of every particle centre to the nearest wall (B, Np; inf without walls)
        and the inward normal (B, Np, 3). The check after a move and the contact forces of the
        next step see the same Y: computed once for it (positions changed in place, e.g. by a
        reset, are noticed)."""
        cache = self._wall_cache
        if cache is not None and same_as(cache[0], self.Y):
            return cache[1], cache[2]
        c = self._consts
        d, nrm = wall_distances(self.Y, c["planes"], c["lobes"], self.mesh)
        self._wall_cache = (snapshot_of(self.Y), d, nrm)
        return d, nrm

    def check_configuration(self, at_setup: bool = False, which: np.ndarray | None = None
                            ) -> None:
        """ParticleError naming the first particle of the first simulation (of ``which``,
        default all) that is outside the fluid (during a run) or, at set-up, that overlaps a
        wall or another particle."""
        d, Y = to_numpy(self.walls()[0]), to_numpy(self.Y)
        for b in (range(self.B) if which is None else np.atleast_1d(which)):
            where = ("at set-up" if at_setup else
                     f"at step {int(self.ns.nstep[b])} (t={float(self.ns.t[b]):.4g})")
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
    def monopole_forces(self, t: np.ndarray) -> np.ndarray:
        """Drive + traps + contacts + penalty restoring force (B, Np, 3) at time t (B,)."""
        c, bk = self._consts, self.backend
        d, nrm = self.walls()
        F = trap_and_contact(self.Y, c["a"], self.stations, self.trap_k, c["trap_mask"],
                             c["period"], *self._law, c["bonded"], d, nrm)
        if self.drive is not None:
            F = bk.asarray(self.drive(t, self.Y, self.V)) + F
        return F + self.F_restore

    def _torques(self, t: np.ndarray) -> np.ndarray:
        if self.torque is None:
            return self.T_restore
        return self.backend.asarray(self.torque(t, self.Y, self.V)) + self.T_restore

    def _envelopes(self, Y: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Per simulation the plane (B, n2, 4 Np) and line (B, 4 Np, nz) envelope factors of
        particles at Y (B, Np, 3; default the current positions), in the column layout of
        ``FCM.spread``."""
        B, n = self.B, self.n
        Y = self.Y if Y is None else Y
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

    def _dipoles(self, torque: np.ndarray) -> np.ndarray | None:
        # no torque law and no penalty hold: the torques, so their dipoles, stay 0
        if self.dipole == "none" or (self.dipole == "torque" and self._torque_free):
            return None
        G = torque_dipole(torque.reshape(-1, 3)).reshape(self.B, self.n, 3, 3)
        return G + self.S if self.dipole == "stresslet" else G

    # -- one step -------------------------------------------------------------------------
    def step(self) -> np.ndarray:
        """Advance every simulation by one time step; returns the mask (B,) of those that
        failed in it (``failures`` says why). A failed simulation's particles are left where
        they were; its owner restarts it (``reset``)."""
        ns, tp, T = self.ns, self.template, self.timings
        t0 = time.perf_counter()
        t_new = ns.t + ns.dt
        F = self.monopole_forces(t_new)
        torque = self._torques(t_new)
        A, Bl = self._envelopes()
        G = self._dipoles(torque)
        free = self._consts["free"]
        xp = namespace(F)
        drift = self.brownian and self.thermal_drift
        if drift:  # the RFD force pair (module docstring)
            W = np.stack([rng.standard_normal((self.n, 3)) for rng in ns.rngs])
            a = self._consts["a"]
            W = self.backend.asarray(W) * free
            delta = RFD_DELTA * a[:, None]
            c = (ns.kT / delta) * W
            Ar, Br = self._envelopes(self.Y + delta * W)
            load = self._spread(A, Bl, F - c, G) + self._spread(Ar, Br, c, None)
        else:
            load = self._spread(A, Bl, F, G)
        t1 = time.perf_counter()
        snap = self._fluid_rows() if self.dipole == "stresslet" else None
        # the fluid's checks come to the host with the particles' below, in one transfer (a
        # failed flow's particles move with its non-finite velocity, then go back); the
        # stresslet iteration needs the fluid's failures before it
        deferred = self.dipole != "stresslet"
        failed = ns.step(load=load, defer=deferred)
        failures = None if deferred else list(ns.failures)
        t2 = time.perf_counter()
        if drift:  # the velocity at the midpoint
            V0 = self._averages(A, Bl, ns.u)[0]
            Y_mid = self._wrap(self.Y + 0.5 * ns.time_step * V0 * free)
            A, Bl = self._envelopes(Y_mid)
        V, Omega, E = self._averages(A, Bl, ns.u)
        t3 = time.perf_counter()
        if self.dipole == "stresslet":
            E = self._stresslet_iteration(A, Bl, F, torque, snap, V, E, failed, failures)
            V, Omega, _ = self._averages(A, Bl, ns.u)
        t4 = time.perf_counter()
        self.power = xp.sum(F * V, axis=(1, 2))
        if not self._torque_free:
            self.power = self.power + xp.sum(torque * Omega, axis=(1, 2))
        self.last_forces = F
        self.V, self.Omega, self.E = V, Omega, E
        if self._held_any:
            kF = 6 * np.pi * self.mu * tp.a[:, None] / tp.tau_restore
            kT = 8 * np.pi * self.mu * tp.a[:, None] ** 3 / tp.tau_restore
            self.F_restore -= ns.dt * kF * V * tp.hold_mask
            self.T_restore -= ns.dt * kT * Omega * tp.hold_rotation[:, None]
        bk = self.backend
        if self.brownian:  # Euler-Maruyama (at the midpoint velocity with the drift)
            Vm = V
        else:
            Vm = 1.5 * V - 0.5 * self._V_prev  # AB2; Euler where there is no history yet
            if self._first.any():
                Vm = xp.where(bk.asarray(self._first)[:, None, None], V, Vm)
        Y_old = self.Y  # a new array replaces it: kept for a failure and the backward pass
        self.Y = self._wrap(self.Y + ns.time_step * Vm * free)  # dt: maybe a tensor
        self._V_prev, self._first = V, np.zeros(self.B, dtype=bool)
        if deferred:
            *checks, finite, d = to_host(*ns.pending, finite_rows(self.Y, (1, 2)),
                                         self.walls()[0])
            failed = ns.settle(checks)
            failures = list(ns.failures)
            finite = finite > 0
        else:  # numpy (the stresslet iteration)
            finite, d = finite_rows(self.Y, (1, 2)), self.walls()[0]
        outside = ~finite | ~(d >= 0).all(axis=1)  # a NaN distance is outside
        for b in np.nonzero(outside & ~failed)[0] if outside.any() else ():
            k = int(np.argmin(np.where(np.isnan(d[b]), -np.inf, d[b])))
            failures[b] = (ParticleError(f"particle {k} at {to_numpy(self.Y[b, k])} is outside "
                                         f"the fluid at step {ns.nstep[b]} (t={ns.t[b]:.4g})")
                           if finite[b] else FloatingPointError(
                               f"particle positions blew up at step {ns.nstep[b]}"))
        failed = failed | outside
        if failed.any():
            self.Y = xp.where(bk.asarray(failed)[:, None, None], Y_old, self.Y)
        self.failures = failures
        t5 = time.perf_counter()
        T.spread += t1 - t0
        T.fluid += t2 - t1
        T.average += t3 - t2
        T.stresslet_fluid += t4 - t3
        T.other += t5 - t4
        T.steps += 1
        return failed

    def _fluid_rows(self) -> list:
        return [self.ns.get_state(b) for b in range(self.B)]

    def _stresslet_iteration(self, A, Bl, F, torque, snap, V, E, failed, failures
                             ) -> np.ndarray:
        """The stresslets S that make every particle's strain rate vanish (to the tolerance):
        re-steps of the simulations not yet converged, from their fluid before the step."""
        ns, a = self.ns, self.a
        # tolerance scale |V|/a; a held particle has V -> 0, so the scale never drops below
        # velocity_floor / a (default: VELOCITY_FLOOR_FRACTION of the largest fluid speed)
        floor = (np.full(self.B, float(self.velocity_floor)) if self.velocity_floor is not None
                 else VELOCITY_FLOOR_FRACTION * np.abs(ns.u).max(axis=(1, 2, 3)))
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
                dS = (self.S - S_prev).reshape(self.B, self.n, -1)
                dE = (E - E_prev).reshape(self.B, self.n, -1)
                den = np.sum(dS * dS, axis=2)
                est = np.where(den > 0, np.sum(dE * dS, axis=2) / np.maximum(den, 1e-300), c)
                c = np.where(todo[:, None] & (est < 0), est, c)
            S_prev, E_prev = self.S.copy(), E.copy()
            S = self.S - E / c[:, :, None, None]
            S = 0.5 * (S + np.swapaxes(S, 2, 3))
            S -= (np.trace(S, axis1=2, axis2=3) / 3)[:, :, None, None] * np.eye(3)
            self.S = np.where(todo[:, None, None, None], S, self.S)
            for b in np.nonzero(todo)[0]:
                ns.set_state(b, snap[b])
            bad = ns.step(load=self._spread(A, Bl, F, Gt + self.S), which=todo)
            for b in np.nonzero(bad)[0]:
                failures[b] = ns.failures[b]
            failed |= bad
            self.timings.stresslet_iterations += int(todo.sum())
            Vn, _, En = self._averages(A, Bl, ns.u)
            E = np.where(todo[:, None, None, None], En, E)
            V = np.where(todo[:, None, None], Vn, V)
            scale = np.maximum(np.linalg.norm(V, axis=2), floor[:, None]) / a
        return E

    def run(self, n_steps: int, progress: bool = False) -> np.ndarray:
        """``n_steps`` steps; returns the mask of simulations that failed in any of them."""
        it = range(int(n_steps))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="FCM steps", leave=False)
        failed = np.zeros(self.B, dtype=bool)
        for _ in it:
            failed |= self.step()
        return failed


def _row_field(name: str) -> property:
    def get(self):  # numpy: a view of the row; torch: a host copy
        return to_numpy(getattr(self.batch, name)[0])

    def put(self, value) -> None:
        self.batch.set_rows(name, [0], value)

    return property(get, put, doc=f"``{name}`` of the batch's row (Particles)")


class RowParticles(Particles):
    """The ``Particles`` of a B = 1 batch (``FCMSimulation.view``): the positions, stations,
    restoring forces and trap stiffness are the batch's row, read when asked: a view of the
    row on numpy (every step moves it in place), a host copy on torch made when read (no copy
    at every step: the steps stay on the device)."""

    batch: BatchFCMSimulation  # the batch of one whose row these are
    Y = _row_field("Y")
    stations = _row_field("stations")
    F_restore = _row_field("F_restore")
    T_restore = _row_field("T_restore")
    trap_k = _row_field("trap_k")


@delegate("batch", ("F_restore", "T_restore", "Y", "a", "backend", "brownian",
                    "check_configuration", "dipole", "drive", "fcm", "maxiter", "mesh", "mu",
                    "n", "period", "stations", "template", "thermal_drift", "timings", "tol",
                    "torque", "trap_k", "use_backend", "velocity_floor", "walls"))
class FCMSimulation:
    """Fluid (a ``NavierStokes`` or ``ThermalFlow``: one flow) plus FCM ``Particles`` on its
    mesh: ``BatchFCMSimulation`` with B = 1. ``particles`` stays the simulation's own: its
    positions, stations and restoring forces are views of the batch's row, updated in place
    by every step. ``step`` raises what fails (``ParticleError``, ``CFLError``, ...)."""

    def __init__(self, ns: FlowView, particles: Particles, dipole: str = "stresslet",
                 stresslet_tol: float = 0.01, stresslet_maxiter: int = 8,
                 velocity_floor: float | None = None, thermal_drift: bool = True) -> None:
        """``dipole``: "none" (monopoles only), "torque" (plus the antisymmetric dipole), or
        "stresslet" (plus the stresslet iteration to |E| < stresslet_tol |V|/a).
        ``thermal_drift``: see ``BatchFCMSimulation``."""
        self.ns, self.p = ns, particles
        self.batch = BatchFCMSimulation(ns.flows, particles, dipole,
                                        stresslet_tol=stresslet_tol,
                                        stresslet_maxiter=stresslet_maxiter,
                                        velocity_floor=velocity_floor,
                                        thermal_drift=thermal_drift)
        self.bind()

    @classmethod
    def view(cls, batch: BatchFCMSimulation, particles: Particles) -> FCMSimulation:
        """The one simulation of the B = 1 ``batch`` as an ``FCMSimulation``; ``particles``
        (the batch's template) then views its row."""
        if batch.B != 1:
            raise ValueError(f"batch: a view needs a batch of one simulation, got B={batch.B}")
        self = cls.__new__(cls)
        self.ns, self.p, self.batch = flow_view(batch.ns), particles, batch
        self.bind()
        return self

    def bind(self) -> None:
        """Make the particles read the batch's row (``RowParticles``)."""
        self.p.__class__ = RowParticles
        self.p.batch = self.batch

    @property
    def V(self) -> np.ndarray:
        return self.batch.V[0]

    @property
    def Omega(self) -> np.ndarray:
        return self.batch.Omega[0]

    @property
    def E(self) -> np.ndarray:
        return self.batch.E[0]

    @property
    def S(self) -> np.ndarray:
        return self.batch.S[0]

    @property
    def power(self) -> float:
        return float(self.batch.power[0])

    @property
    def last_forces(self) -> np.ndarray:
        return self.batch.last_forces[0]

    def monopole_forces(self, t: float) -> np.ndarray:
        """Drive + traps + contacts + penalty restoring force (Np, 3) at time t (s)."""
        return self.batch.monopole_forces(np.array([float(t)]))[0]

    def get_state(self) -> FCMState:
        """A snapshot (copies) of fluid, particles and the particle averages, from which
        ``set_state`` continues identically (with thermal noise, given the same state of the
        fluid's ``rng``, which is not part of it); the same as a batch's ``get_state(i)``."""
        return self.batch.get_state(0)

    def set_state(self, state: FCMState) -> None:
        """Continue from a ``get_state`` snapshot of a simulation of the same configuration."""
        self.batch.set_state(0, state)

    def step(self) -> None:
        if self.batch.step()[0]:
            raise self.batch.failures[0]

    def run(self, n_steps: int, progress: bool = False) -> None:
        it = range(int(n_steps))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="FCM steps", leave=False)
        for _ in it:
            self.step()


__all__ = ["DIPOLES", "RFD_DELTA", "BatchFCMSimulation", "FCMSimulation", "FCMState",
           "RowParticles", "StepTimings"]

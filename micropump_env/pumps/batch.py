"""B pumps of one configuration advanced in lockstep: the peristaltic and gear pumps over the
batched fluid and particles of ``solvers`` (``BatchNavierStokes``, ``BatchFCMSimulation``).
Each pump has its own drive, particle state and time; a pump that fails in a step (CFL limit,
blow-up, a particle leaving the fluid) is reported with its reason and restarted by its owner
(``reset``), the others go on. The physics of pump b is that of the single pump."""

from __future__ import annotations

import numpy as np

from solvers.fcm import BatchFCMSimulation, ContactLaw, Particles
from solvers.sem import DEFAULT_THREADS, BatchNavierStokes, CFLError
from solvers.sem.thermal_flow import BatchThermalFlow, batch_fluid_stepper

from .base import with_steps_advice
from .gear import GearConfig, GearPump
from .peristaltic import PeristalticConfig, PeristalticPump


class BatchPump:
    """What the batched pumps share: the batch size ``B``, the single pump ``single`` whose
    configuration, mesh and set-up they copy, the batched simulation ``sim`` and its flows
    ``ns``."""

    single: PeristalticPump | GearPump
    sim: BatchFCMSimulation

    @property
    def ns(self) -> BatchNavierStokes | BatchThermalFlow:
        return self.sim.ns

    @property
    def cfg(self):
        return self.single.cfg

    @property
    def ops(self):
        return self.single.ops

    @property
    def dt(self) -> float:
        return self.single.dt

    @property
    def omega(self) -> float:
        return self.single.omega

    @property
    def period(self) -> float:
        return self.single.period

    @property
    def t(self) -> np.ndarray:
        """Time of each pump (B,), s."""
        return self.ns.t

    def _before_step(self) -> None:
        pass

    def _after_step(self) -> None:
        pass

    def set_from_single(self, i: int, state: dict) -> None:
        """Continue pump ``i`` from a ``get_state`` snapshot of the single pump's
        configuration (e.g. ``single.settled_state()``)."""
        self.single.check_state(state)
        self.sim.set_state(i, state["sim"])
        self._set_extra(i, state["extra"])

    def _set_extra(self, i: int, extra: dict) -> None:
        pass

    def advance(self, n_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
        """Advance every pump ``n_steps`` fluid steps. Returns the flux Q (n_steps, B) and
        power (n_steps, B) of each step, the step at which each pump failed (B,; -1 if it did
        not) and the reasons (a list, None where none); ``substeps`` (B,): the fluid steps
        taken, n_steps where none was cut. A failed pump keeps running from rest
        (its later samples are meaningless) until its owner resets it."""
        n = int(n_steps)
        Q, power = np.empty((n, self.B)), np.empty((n, self.B))
        failed_at = np.full(self.B, -1, dtype=np.int64)
        reasons: list = [None] * self.B
        self.substeps = np.zeros(self.B, dtype=np.int64)
        for k in range(n):
            self._before_step()
            bad = self.sim.step()
            self.substeps += self.ns.substeps
            Q[k] = self.ns.flux()
            power[k] = self.sim.power
            new = bad & (failed_at < 0)
            for b in np.nonzero(new)[0]:
                exc = self.sim.failures[b]
                if isinstance(exc, CFLError):
                    exc = with_steps_advice(exc, self.single.steps_per_period)
                reasons[b] = f"{type(exc).__name__}: {exc}"
            failed_at[new] = k
            self._after_step()
            if bad.any():  # keep failed pumps finite until their owner resets them
                self.reset(np.nonzero(bad)[0])
        return Q, power, failed_at, reasons


class BatchPeristalticPump(BatchPump):
    """B peristaltic pumps of one configuration. ``drive_override`` (B, Np): the transverse
    drive forces (um^4/s^2) of every pump, or None for the paper's sinusoidal drive."""

    def __init__(self, batch: int, config: PeristalticConfig | None = None,
                 single: PeristalticPump | None = None, threads: int = DEFAULT_THREADS,
                 **overrides) -> None:
        """``single``: a pump of the configuration to copy (default: built from ``config``
        and ``overrides``: resolved, P calibrated, meshed); ``threads``: parts of the batch
        whose fluid steps run in parallel (the results do not depend on it)."""
        self.single = single if single is not None else PeristalticPump(config, **overrides)
        cfg = self.cfg
        if int(batch) != batch or batch < 1:
            raise ValueError(f"batch={batch!r}: must be an integer >= 1 (pumps)")
        self.B = int(batch)
        self.P = self.single.P
        self.phases = self.single.phases
        self.stations = self.single.stations
        self.drive_override: np.ndarray | None = None
        tp = self.single.particles
        template = Particles(Y=tp.Y, a=tp.a, stations=tp.stations, trap_k=tp.trap_k,
                             trap_mask=tp.trap_mask, contact=ContactLaw(F_c=cfg.contact_force),
                             hold_mask=tp.hold_mask, hold_rotation=tp.hold_rotation,
                             tau_restore=tp.tau_restore)
        ns = batch_fluid_stepper(self.ops, cfg.nu, self.dt, self.B, scheme=cfg.scheme,
                                 threads=threads, kT=self.single.kT)
        self.sim = BatchFCMSimulation(ns, template, dipole=cfg.dipole, drive=self._drive)
        self.reset()

    def reset(self, which: np.ndarray | None = None, Y0: np.ndarray | None = None,
              trap_k: np.ndarray | None = None) -> None:
        """Restart pumps ``which`` (default all) with fluid at rest and particles at ``Y0``
        (k, Np, 3; default the single pump's initial positions), with the trap stiffness
        ``trap_k`` (k,) (um^3/s^2; default the configuration's)."""
        idx = np.arange(self.B) if which is None else np.asarray(which)
        k = idx.size
        Y = (np.repeat(self.single.initial_positions()[None], k, axis=0) if Y0 is None
             else np.array(Y0, dtype=float).reshape(k, -1, 3))
        stations = np.repeat(self.stations[None], k, axis=0)
        stations[..., 1] = Y[..., 1]
        self.sim.reset(idx, Y, stations)
        self.sim.trap_k[idx] = (self.single.particles.trap_k[None] if trap_k is None
                                else np.asarray(trap_k, dtype=float).reshape(k, 1))

    def _drive(self, t: np.ndarray, Y: np.ndarray, V: np.ndarray) -> np.ndarray:
        F = np.zeros((self.B, self.cfg.n_particles, 3))
        if self.drive_override is not None:
            F[..., 1] = self.drive_override
        else:
            F[..., 1] = -self.P * np.sin(self.cfg.omega * t[:, None] + self.phases)
        return F


class BatchGearPump(BatchPump):
    """B gear pumps of one configuration; ``spin`` (B, 2) the pair spin rates (rad/s)."""

    def __init__(self, batch: int, config: GearConfig | None = None,
                 single: GearPump | None = None, threads: int = DEFAULT_THREADS,
                 **overrides) -> None:
        """``single``: a pump of the configuration to copy (default: built from ``config``
        and ``overrides``); ``threads`` as for ``BatchPeristalticPump``."""
        self.single = single if single is not None else GearPump(config, **overrides)
        if int(batch) != batch or batch < 1:
            raise ValueError(f"batch={batch!r}: must be an integer >= 1 (pumps)")
        self.B = int(batch)
        g = self.single
        self.centres, self.spring, self.drag = g.centres, g.spring, g.drag
        tp = g.particles
        template = Particles(Y=tp.Y, a=tp.a, contact=tp.contact, bonded=tp.bonded)
        ns = batch_fluid_stepper(self.ops, self.cfg.nu, self.dt, self.B, threads=threads,
                                 kT=g.kT)
        self.sim = BatchFCMSimulation(ns, template, dipole=self.cfg.dipole, drive=self._drive)
        self.theta = np.zeros((self.B, 2))
        self.spin = np.zeros((self.B, 2))
        self.deviation = np.zeros(self.B)
        self.reset()

    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """Prescribed positions and velocities (B, 4, 3) of every pump's particles."""
        arm = self.cfg.arm
        th = self.theta[:, :, None] + np.array([0.0, np.pi])  # (B, pair, member)
        c, s = np.cos(th), np.sin(th)
        Y = np.zeros((self.B, 2, 2, 3))
        V = np.zeros((self.B, 2, 2, 3))
        Y[..., 0] = self.centres[None, :, None, 0] + arm * c
        Y[..., 1] = self.centres[None, :, None, 1] + arm * s
        Y[..., 2] = self.centres[None, :, None, 2]
        w = arm * self.spin[:, :, None]
        V[..., 0], V[..., 1] = -w * s, w * c
        return Y.reshape(self.B, 4, 3), V.reshape(self.B, 4, 3)

    def reset(self, which: np.ndarray | None = None) -> None:
        """Restart pumps ``which`` (default all): fluid at rest, pairs at their starting
        angles spinning at the baseline rates."""
        idx = np.arange(self.B) if which is None else np.asarray(which)
        cfg = self.cfg
        self.theta[idx] = (0.0, cfg.phase_offset)
        self.spin[idx] = np.asarray(cfg.directions, dtype=float) * cfg.omega
        Y0, _ = self.target()
        self.sim.reset(idx, Y0[idx], Y0[idx])
        self.deviation[idx] = 0.0

    def _drive(self, t: np.ndarray, Y: np.ndarray, V: np.ndarray) -> np.ndarray:
        Yt, Vt = self.target()
        return self.spring * (Yt - Y) + self.drag * Vt

    def _set_extra(self, i: int, extra: dict) -> None:
        self.theta[i], self.spin[i] = extra["theta"], extra["spin"]

    def _before_step(self) -> None:
        self.theta = self.theta + self.spin * self.dt

    def _after_step(self) -> None:
        Yt, _ = self.target()
        self.deviation = np.linalg.norm(self.sim.Y - Yt, axis=2).max(axis=1)


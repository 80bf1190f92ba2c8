"""The paper's gear pump (section 5, Figures 8-9) in a feasible form.

The lobed channel (19 x 6 x 4, lobes of radius 3.5 centred at x2 = +-2.25 at mid-channel), each
lobe holding one pair of touching particles (a = 1.5, arm 1.5) spinning about the lobe centre;
the pairs counter-rotate 90 degrees out of phase with period T = 4. The drive is a periodic
force in the monopole: a stiff spring toward the prescribed orbit position plus the Stokes drag
of the prescribed velocity. The pair angles advance at ``spin`` (rad/s per pair; default
+-omega), which an environment may change step by step.

Units: um, s, rho = 1 (forces in um^4/s^2). Flux Q = (1/L1) int u1 dV (um^3/s).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from solvers.backend import detached, device, namespace, replace_rows, to_numpy
from solvers.fcm import DIPOLES, BatchFCMSimulation, ContactLaw, Particles
from solvers.sem import DEFAULT_THREADS, lobed_mesh
from solvers.sem.thermal_flow import batch_fluid_stepper

from ..arguments import check_field, ranged
from .base import (
    BatchPump,
    Pump,
    check_real,
    check_thermal,
    drive_field,
    flushed,
    shared_operators,
    thermal_energy,
)
from .state import PumpBatch

GEAR_PRESETS = {
    "reduced": {"N": 4, "h1": 2.0, "lobe_columns": 4, "layers": 4, "layers_x3": 2,
                "steps_per_period": 512},
    "paper": {"N": 6, "h1": 2.0, "lobe_columns": 4, "layers": 4, "layers_x3": 2,
              "steps_per_period": 1024},
}
# Tuning numbers, in units of the Stokes drag 6 pi mu a of a particle:
ORBIT_SPRING_FACTOR = 50.0  # orbit-tracking spring 6 pi mu a * 50 omega
GEAR_CONTACT_FACTOR = 10.0  # contact force 6 pi mu a * 10 omega (um^4/s^2 with a = 1.5)


def _presets(key: str) -> str:
    return "the preset's (" + ", ".join(f"{p} {v[key]}" for p, v in GEAR_PRESETS.items()) + ")"


def _positive(default: float, what: str, unit: str):
    return ranged(default, what=what, low=0, low_strict=True, unit=unit)


@dataclass
class GearConfig:
    """Every parameter of the gear pump (defaults: a feasible version of the paper's). Each
    field declares its allowed values (``micropump_env.arguments.Range`` in its metadata),
    which ``resolved()`` checks and the task pages state."""

    preset: str = ranged("reduced", choices=tuple(GEAR_PRESETS))
    L1: float = _positive(19.0, "the channel length", "um")
    W2: float = _positive(6.0, "the channel width in x2", "um")
    W3: float = _positive(4.0, "the channel width in x3", "um")
    R: float = _positive(3.5, "the lobe radius", "um")
    yc: float = ranged(2.25, what="the lobe centre offset", real=True, unit="um")  # +-yc in x2
    a: float = _positive(1.5, "the particle radius", "um")
    # distance of each particle from its lobe centre
    arm: float = _positive(1.5, "the orbit radius", "um")
    period: float = _positive(4.0, "the drive period", "s")
    nu: float = _positive(1.0, "the kinematic viscosity", "um^2/s")
    phase_offset: float = ranged(np.pi / 2, what="the phase of the lower pair", real=True,
                                 unit="rad")
    directions: tuple = ranged((1.0, -1.0), text="two finite numbers (rotation sense of the "
                               "upper and lower pair: the pump's own drive, which `warm_start` "
                               "settles with; in an episode the actions set the spins)")
    spring: float | None = ranged(None, what="the orbit-tracking spring", low=0,
                                  unit="um^3/s^2", none=f"6 pi mu a x {ORBIT_SPRING_FACTOR:g} "
                                                        "omega")
    N: int | None = ranged(None, what="the polynomial order", integer=True, low=2,
                           none=_presets("N"))
    steps_per_period: int | None = ranged(
        None, what="the number of fluid steps per drive period", integer=True, low=1,
        text="with the default `control_interval` (T / 16) a multiple of 16: a control "
             "interval is a whole number of fluid steps", none=_presets("steps_per_period"))
    dipole: str = ranged("torque", choices=DIPOLES)
    # thermal energy per unit density; 0: no Brownian motion
    kT: float = ranged(0.0, what="the thermal energy per unit density", low=0,
                       unit="um^5/s^2", text="not together with `peclet`")
    # instead of kT: Pe = (6 pi mu a arm omega) a / kT
    peclet: float | None = ranged(None, what="the Peclet number (drive force x a / kT)", low=0,
                                  low_strict=True, none="kT as given",
                                  text="Pe = drive force x a / kT; not together with kT > 0")

    @property
    def omega(self) -> float:
        return 2 * np.pi / self.period

    def resolved(self) -> GearConfig:
        """A copy with the preset's N, steps per period and the default spring filled in and
        every value checked (ValueError naming the parameter and its allowed range: the
        ranges its fields declare)."""
        check_field(self, "preset")
        check_field(self, "dipole")
        check_thermal(self)
        p = GEAR_PRESETS[self.preset]
        out = GearConfig(**asdict(self))
        out.kT = float(self.kT)
        out.peclet = None if self.peclet is None else float(self.peclet)
        for name in ("L1", "W2", "W3", "R", "a", "arm", "period", "nu", "yc", "phase_offset"):
            setattr(out, name, check_field(self, name))
        bad = f"directions={self.directions!r}: must be two finite numbers (the rotation " \
              "sense of the upper and lower pair, e.g. (1.0, -1.0))"
        if isinstance(self.directions, str | bytes | dict):
            raise ValueError(bad)
        try:
            values = tuple(self.directions)
            if len(values) != 2:
                raise ValueError(bad)
            out.directions = tuple(check_real("directions", v, "a direction") for v in values)
        except (TypeError, ValueError):
            raise ValueError(bad) from None
        out.N = check_field(self, "N", p["N"] if self.N is None else self.N)
        out.steps_per_period = check_field(
            self, "steps_per_period", p["steps_per_period"] if self.steps_per_period is None
            else self.steps_per_period)
        drag = 6 * np.pi * out.nu * out.a
        out.spring = check_field(self, "spring")
        if out.spring is None:
            out.spring = float(drag * ORBIT_SPRING_FACTOR * out.omega)
        return out


class BatchGearPump(BatchPump):
    """B gear pumps of one configuration in lockstep: two counter-rotating particle pairs in
    the lobed channel each; ``theta`` (B, 2) the pair angles (rad), ``spin`` (B, 2) the pair
    spin rates (rad/s), ``deviation`` (B,) the largest distance of a particle from its
    prescribed orbit position after the last step (um)."""

    KIND = "GearPump"
    DRIVE_FIELDS = ("theta", "spin")
    theta = drive_field("theta", "(B, 2) the pair angles (rad)")
    spin = drive_field("spin", "(B, 2) the pair spin rates (rad/s)")

    def __init__(self, batch: int, config: GearConfig | None = None,
                 threads: int = DEFAULT_THREADS, backend: str = "numpy",
                 device: str | None = None, dtype: str = "float64", **overrides) -> None:
        """``overrides``: fields of ``GearConfig`` replacing those of ``config``; ``threads``
        as for ``BatchPeristalticPump``; ``backend``, ``device``, ``dtype``: where the batch's
        state lives (``solvers.backend``: "numpy", or "torch" on a device, differentiable in
        the drive; the pair angles stay numpy until tensor spin rates are set, e.g. by
        actions of ``PumpControl.step``)."""
        if isinstance(batch, bool) or int(batch) != batch or batch < 1:
            raise ValueError(f"batch={batch!r}: must be an integer >= 1 (pumps)")
        self.B = int(batch)
        self._init_state()
        cfg = config or GearConfig()
        if overrides:
            cfg = GearConfig(**{**asdict(cfg), **overrides})
        self.cfg = cfg = cfg.resolved()
        p = GEAR_PRESETS[cfg.preset]
        self.steps_per_period = cfg.steps_per_period
        xc = cfg.L1 / 2
        self.centres = np.array([[xc, cfg.yc, 0.0], [xc, -cfg.yc, 0.0]])
        cav = ((xc, cfg.yc, cfg.R), (xc, -cfg.yc, cfg.R))
        key = ("lobed", cfg.L1, cfg.W2, cfg.W3, cav, cfg.N, p["h1"], p["lobe_columns"],
               p["layers"])
        self.ops = shared_operators(key, lambda: lobed_mesh(cfg.L1, cfg.W2, cfg.W3, cav, cfg.N,
                                                            p["h1"], p["lobe_columns"],
                                                            p["layers"], p["layers_x3"]))
        self.dt = cfg.period / self.steps_per_period
        self.drag = 6 * np.pi * cfg.nu * cfg.a
        self.spring = cfg.spring
        self.kT = thermal_energy(cfg.kT, cfg.peclet, self.force_scale, cfg.a)
        self.theta = np.zeros((self.B, 2))
        self.spin = np.zeros((self.B, 2))
        self.deviation = np.zeros(self.B)
        self._start_angles()
        Y0, _ = self.target()
        template = Particles(Y=Y0[0], a=cfg.a,
                             contact=ContactLaw(F_c=self.drag * GEAR_CONTACT_FACTOR * cfg.omega),
                             bonded=((0, 1), (2, 3)))
        ns = batch_fluid_stepper(self.ops, cfg.nu, self.dt, self.B, threads=threads, kT=self.kT)
        self.sim = BatchFCMSimulation(ns, template, dipole=cfg.dipole)  # drive: step_state
        self.state = self.sim.rest()
        self.reset()
        self._use_backend(backend, device, dtype)
        bk = self.sim.backend  # the angles on the backend (tensor spin rates: differentiable)
        self.theta, self.spin = bk.asarray(self.theta), bk.asarray(self.spin)
        self.deviation = bk.asarray(self.deviation)

    @property
    def force_scale(self) -> float:
        """The Stokes drag of the orbit speed, 6 pi mu a arm omega (um^4/s^2)."""
        return float(self.drag * self.cfg.arm * self.cfg.omega)

    def _start_angles(self, idx: np.ndarray | slice = slice(None)) -> None:
        self.value = self._started(self.value, idx)

    def _started(self, value: PumpBatch, idx) -> PumpBatch:
        """``value`` with the pairs of pumps ``idx`` at their starting angles and spin rates
        (torch: out of place, the other pumps keep their graphs)."""
        cfg, drive = self.cfg, value.drive
        theta = replace_rows(self._as_drive(drive["theta"]), idx, (0.0, cfg.phase_offset))
        spin = replace_rows(self._as_drive(drive["spin"]), idx,
                            np.asarray(cfg.directions, dtype=float) * cfg.omega)
        return value.replace(theta=theta, spin=spin)

    def target(self, theta: np.ndarray | None = None, spin: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Prescribed positions and velocities (B, 4, 3) of every pump's particles for the
        pair angles ``theta`` (B, 2; rad) and spin rates ``spin`` (B, 2; rad/s; default the
        current ones): pair k sits at angle theta_k about its lobe centre (its two members
        opposite) and spins at ``spin[k]``."""
        arm = self.cfg.arm
        theta = self.theta if theta is None else theta
        spin = self.spin if spin is None else spin
        xp = namespace(theta)
        at = {"dtype": theta.dtype, "device": device(theta)}
        cen, pair = xp.asarray(self.centres, **at), xp.asarray(np.array([0.0, np.pi]), **at)
        th = theta[:, :, None] + pair
        c, s = xp.cos(th), xp.sin(th)  # (B, pair, member)
        zero = xp.zeros_like(c)
        Y = xp.stack([cen[None, :, None, 0] + arm * c, cen[None, :, None, 1] + arm * s,
                      cen[None, :, None, 2] + zero], axis=-1)
        w = arm * spin[:, :, None]
        V = xp.stack([-w * s, w * c, zero], axis=-1)
        return Y.reshape(th.shape[0], 4, 3), V.reshape(th.shape[0], 4, 3)

    def reset_state(self, value: PumpBatch, which: np.ndarray | None = None) -> PumpBatch:
        """``value`` with pumps ``which`` (default all) restarted: fluid at rest, pairs at
        their starting angles spinning at the baseline rates."""
        idx = np.arange(self.B) if which is None else np.atleast_1d(which)
        value = self._started(value, idx)
        Y0, _ = self.target(value.drive["theta"], value.drive["spin"])
        return value.replace(sim=self.sim.reset(value.sim, idx, Y0[idx], Y0[idx]))

    def _after_reset(self, idx: np.ndarray) -> None:
        self.deviation = replace_rows(self.deviation, idx, 0.0)

    def drive_law(self, drive: dict, t: np.ndarray, Y: np.ndarray, V: np.ndarray) -> np.ndarray:
        """The drive force (B, Np, 3; um^4/s^2): a stiff spring toward the target position of
        the state's angles plus the feed-forward Stokes drag of the target velocity (at the
        new time level of a step: the angles already advanced, ``_drive_step``)."""
        Yt, Vt = self.target(drive["theta"], drive["spin"])
        return self.spring * (Yt - Y) + self.drag * Vt

    def _drive_step(self, drive: dict) -> dict:
        return {**drive, "theta": drive["theta"] + drive["spin"] * self.dt}

    def _extra_state(self, i: int) -> dict:
        return {"theta": np.array(to_numpy(self.theta[i])),
                "spin": np.array(to_numpy(self.spin[i]))}

    def _set_extra_state(self, i: int, extra: dict) -> None:
        for name in ("theta", "spin"):  # a tensor: out of place (``replace_rows``)
            setattr(self, name, replace_rows(getattr(self, name), [i], extra[name]))

    def _after_step(self) -> None:
        Yt, _ = self.target()
        Y = self.state.Y
        xp, dY = namespace(Y), Y - Yt
        self.deviation = xp.max(xp.sqrt(xp.sum(dY * dY, axis=2)), axis=1)  # on the backend


class GearPump(Pump):
    """One gear pump (``BatchGearPump`` with B = 1); records Q(t) and the orbit deviation
    from the prescribed motion after every step (``deviation``, um)."""

    def __init__(self, config: GearConfig | None = None, **overrides) -> None:
        self.batch = BatchGearPump(1, config, threads=1, **overrides)
        self._bind()

    @property
    def theta(self) -> np.ndarray:
        """The pair angles (2,), rad."""
        return self.batch.theta[0]

    @theta.setter
    def theta(self, value) -> None:
        self.batch.theta = replace_rows(self.batch.theta, [0], value)

    @property
    def spin(self) -> np.ndarray:
        """The pair spin rates (2,), rad/s."""
        return self.batch.spin[0]

    @spin.setter
    def spin(self, value) -> None:
        self.batch.spin = replace_rows(self.batch.spin, [0], value)

    def target(self, theta: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Prescribed positions and velocities (4, 3) for the pair angles ``theta`` (2,; rad;
        default the current ones)."""
        bk = self.batch.sim.backend
        Y, V = self.batch.target(None if theta is None else bk.asarray(np.asarray(theta))[None])
        return Y[0], V[0]

    def reset(self) -> None:
        """Fluid at rest, pairs at their starting angles, empty histories."""
        self._restart()

    def _after_step(self) -> None:
        self._deviation[1].append(detached(self.batch.deviation[0]))  # no graph kept alive

    def reset_histories(self) -> None:
        super().reset_histories()
        self.deviation = []

    @property
    def deviation(self) -> list[float]:
        """The orbit deviation after every step recorded (um; torch: brought to the host
        when read)."""
        return flushed(self._deviation)

    @deviation.setter
    def deviation(self, values) -> None:
        self._deviation = ([float(v) for v in values], [])

    def _history_state(self) -> dict:
        return {"deviation": self.deviation}

    def _set_history_state(self, extra: dict) -> None:
        self.deviation = extra.get("deviation", [])


__all__ = ["GEAR_CONTACT_FACTOR", "GEAR_PRESETS", "ORBIT_SPRING_FACTOR", "BatchGearPump",
           "GearConfig", "GearPump"]

"""The paper's peristaltic pump (section 4, Table 2).

Six particles of radius 1.5 at stations 4 um apart in a 24 x 6 x 4 channel (x1 periodic, four
no-slip side walls), driven across the channel by F2 = -P sin(omega t + phi_i),
phi_i = (i - 1) pi / 2, with P calibrated so that the transverse motion has amplitude A = 1.5
(the paper's eqs. 10-11); contact forces between particles and with the walls. What holds the
particles in x1 (and x3) is not stated in the paper; ``hold`` chooses: ``"trap"`` springs toward
the station in x1 and x3 (optical tweezers), ``"penalty"`` (held exactly in x1 and x3 by eqs.
8-9), or ``"free"`` (contact forces only).

Units: um, s, rho = 1 (forces in um^4/s^2). Flux Q = (1/L1) int u1 dV (um^3/s).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from solvers.backend import replace_rows, to_numpy
from solvers.fcm import DIPOLES, BatchFCMSimulation, ContactLaw, Particles
from solvers.sem import DEFAULT_THREADS, SCHEMES, box_mesh
from solvers.sem.thermal_flow import batch_fluid_stepper

from ..arguments import check_field, field_range, ranged
from .base import (
    BatchPump,
    Pump,
    check_int,
    check_real,
    check_thermal,
    drive_field,
    shared_operators,
    thermal_energy,
)
from .calibration import load_or_calibrate_P
from .state import PumpBatch

PERISTALTIC_CASES = {
    "I": {"omega": 4 * np.pi, "nu": 1.0},
    "II": {"omega": np.pi / 2, "nu": 1.0},
    "III": {"omega": np.pi / 12, "nu": 1.0},
    "IV": {"omega": np.pi / 12, "nu": 1000.0},
    "V": {"omega": np.pi / 2, "nu": 1000.0},
}
PAPER_TABLE2 = {"I": 0.38, "II": 0.40, "III": 0.44, "IV": 0.37, "V": 0.31}
HOLDS = ("trap", "penalty", "free")
PRESETS = {
    # elements (x1, x2, x3) and order for the 24 x 6 x 4 channel; steps per period
    "reduced": {"elements": (12, 3, 2), "N": 4, "steps_per_period": 192},
    "paper": {"elements": (12, 3, 2), "N": 6, "steps_per_period": 512},
}

# Tuning numbers (the defaults of ``PeristalticConfig``, in units of the Stokes drag
# 6 pi mu a of a particle):
TRAP_STIFFNESS_FACTOR = 4.0  # trap_k = 6 pi mu a * 4 omega: stiff against the drive
CONTACT_FACTOR = 10.0  # contact_force = 6 pi mu a * 10 A omega
QUASI_STEADY_WOMERSLEY = 0.05  # omega a^2 / nu below which the default scheme is quasi-steady
INERTIAL_WOMERSLEY = 10.0  # omega a^2 / nu above which the flow counts as inertial (case I)
INERTIAL_STEP_FACTOR = 4  # inertial flow: 4 times the preset's steps per period
QUASI_STEADY_STEP_FACTOR = 0.5  # quasi-steady Stokes has no CFL limit: half the steps
INERTIAL_MIN_PERIODS = 12  # inertial flow: periods run for a period-mean flux, at least
INERTIAL_TRANSIENT_PERIODS = 4  # inertial flow: periods skipped before averaging
WALL_CLEARANCE = 1.12  # start positions keep their centres this many radii off the walls
TAU_RESTORE_STEPS = 20  # penalty hold: restoring time scale tau_R in fluid steps


def unknown_case(case: str) -> ValueError:
    return ValueError(f"case={case!r}: unknown peristaltic case; valid cases: "
                      f"{', '.join(PERISTALTIC_CASES)}")


def _cases(key: str, unit: str) -> str:
    return ("the case's (" + ", ".join(f"{c} {v[key]:.4g}" for c, v in PERISTALTIC_CASES.items())
            + f" {unit})")


def _presets(key: str) -> str:
    return "the preset's (" + ", ".join(f"{p} {v[key]}" for p, v in PRESETS.items()) + ")"


STEPS_TEXT = ("with the default `control_interval` (T / 16) a multiple of 16: a control "
              "interval is a whole number of fluid steps")


@dataclass
class PeristalticConfig:
    """Every parameter of the peristaltic pump (defaults: the paper's case II). Each field
    declares its allowed values (``micropump_env.arguments.Range`` in its metadata), which
    ``resolved()`` checks and the task pages state."""

    case: str = ranged("II", choices=tuple(PERISTALTIC_CASES), text="the paper's Table 2 case")
    preset: str = ranged("reduced", choices=tuple(PRESETS))
    omega: float | None = ranged(None, what="the drive frequency", low=0, low_strict=True,
                                 unit="rad/s", none=_cases("omega", "rad/s"))
    nu: float | None = ranged(None, what="the kinematic viscosity", low=0, low_strict=True,
                              unit="um^2/s", none=_cases("nu", "um^2/s"))
    L1: float = ranged(24.0, what="the channel length", low=0, low_strict=True, unit="um")
    W2: float = ranged(6.0, what="the channel width in x2", low=0, low_strict=True, unit="um")
    W3: float = ranged(4.0, what="the channel width in x3", low=0, low_strict=True, unit="um")
    a: float = ranged(1.5, what="the particle radius", low=0, low_strict=True, unit="um")
    n_particles: int = ranged(6, what="the particle count", integer=True, low=1,
                              high=lambda c: c["L1"] / (2 * c["a"]), high_text="L1 / (2 a)",
                              high_why="stations L1 / n_particles apart must hold particles "
                                       "of radius a")
    # the target amplitude of the transverse motion
    A: float = ranged(1.5, what="the target amplitude", low=0, low_strict=True,
                      high=lambda c: c["W2"] / 2 - c["a"], high_text="W2/2 - a",
                      high_why="a particle of radius a swinging by more would pass the walls",
                      unit="um")
    phases: tuple | None = ranged(None, text="n_particles finite numbers (rad, one per "
                                             "particle)", none="(i - 1) pi / 2")
    P: float | None = ranged(None, what="the drive amplitude", low=0, low_strict=True,
                             unit="um^4/s^2", none="calibrated for the amplitude A (cached)")
    hold: str = ranged("trap", choices=HOLDS)
    trap_k: float | None = ranged(None, what="the trap stiffness", low=0, unit="um^3/s^2",
                                  none=f"6 pi mu a x {TRAP_STIFFNESS_FACTOR:g} omega")
    contact_force: float | None = ranged(None, what="the contact force", low=0,
                                         unit="um^4/s^2",
                                         none=f"6 pi mu a x {CONTACT_FACTOR:g} A omega")
    elements: tuple | None = ranged(None, text="three integers >= 1 (elements along x1, x2, "
                                               "x3)", none=_presets("elements"))
    N: int | None = ranged(None, what="the polynomial order", integer=True, low=2,
                           none=_presets("N"))
    steps_per_period: int | None = ranged(
        None, what="the number of fluid steps per drive period", integer=True, low=1,
        text=STEPS_TEXT, none=_presets("steps_per_period")
        + f"; x{INERTIAL_STEP_FACTOR} when omega a^2 / nu > {INERTIAL_WOMERSLEY:g}, "
        f"x{QUASI_STEADY_STEP_FACTOR:g} for quasi_steady")
    scheme: str | None = ranged(None, choices=SCHEMES,
                                none=f"quasi_steady when omega a^2 / nu < "
                                     f"{QUASI_STEADY_WOMERSLEY:g}, else projection")
    dipole: str = ranged("torque", choices=DIPOLES)
    # restoring torques (eq. 9) keep the particles from turning
    hold_rotation: bool = ranged(False, choices=(True, False))
    # thermal energy per unit density; 0: no Brownian motion
    kT: float = ranged(0.0, what="the thermal energy per unit density", low=0,
                       unit="um^5/s^2", text="not together with `peclet`")
    # instead of kT: Pe = P a / kT (P the drive amplitude)
    peclet: float | None = ranged(None, what="the Peclet number (drive force x a / kT)", low=0,
                                  low_strict=True, none="kT as given",
                                  text="Pe = drive force x a / kT; not together with kT > 0")

    def resolved(self) -> PeristalticConfig:
        """A copy with every default filled in and every value checked (ValueError naming the
        parameter and its allowed range: the ranges its fields declare)."""
        if not (isinstance(self.case, str) and self.case in PERISTALTIC_CASES):
            raise unknown_case(self.case)
        for name in ("preset", "hold", "scheme", "dipole", "hold_rotation"):
            check_field(self, name)
        check_thermal(self)
        c = PERISTALTIC_CASES[self.case]
        p = PRESETS[self.preset]
        out = PeristalticConfig(**asdict(self))
        out.hold_rotation = bool(self.hold_rotation)
        out.kT = float(self.kT)
        out.peclet = None if self.peclet is None else float(self.peclet)
        out.omega = check_field(out, "omega", c["omega"] if self.omega is None else self.omega)
        out.nu = check_field(out, "nu", c["nu"] if self.nu is None else self.nu)
        for name in ("L1", "W2", "W3", "a"):
            setattr(out, name, check_field(out, name))
        out.A = check_field(out, "A")  # at most W2/2 - a: checked with the resolved sizes
        out.P = check_field(out, "P")
        out.n_particles = check_field(out, "n_particles")
        out.elements = self._elements(p)
        out.N = check_field(out, "N", p["N"] if self.N is None else self.N)
        if out.scheme is None:
            out.scheme = ("quasi_steady" if out.womersley < QUASI_STEADY_WOMERSLEY
                          else "projection")
        out.steps_per_period = self._steps_per_period(out, p)
        out.phases = self._phases(out.n_particles)
        drag = 6 * np.pi * out.nu * out.a
        out.trap_k = check_field(out, "trap_k")
        if out.trap_k is None:
            out.trap_k = float(drag * TRAP_STIFFNESS_FACTOR * out.omega)
        out.contact_force = check_field(out, "contact_force")
        if out.contact_force is None:
            out.contact_force = float(drag * CONTACT_FACTOR * out.A * out.omega)
        return out

    def _elements(self, preset: dict) -> tuple:
        if self.elements is None:
            return tuple(preset["elements"])
        rng = field_range(PeristalticConfig, "elements")
        bad = ValueError(f"elements={self.elements!r}: must be {rng.text}, or None "
                         f"({rng.none})")
        if isinstance(self.elements, str | bytes | dict):
            raise bad
        try:
            values = tuple(self.elements)
        except TypeError:
            raise bad from None
        if len(values) != 3:
            raise bad
        try:
            return tuple(check_int("elements", v, 1, "an element count") for v in values)
        except ValueError:
            raise bad from None

    def _phases(self, n: int) -> tuple:
        if self.phases is None:
            return tuple(float(i * np.pi / 2) for i in range(n))
        bad = (f"phases={self.phases!r}: need {n} finite numbers (rad, one per particle), or "
               f"None ({field_range(PeristalticConfig, 'phases').none})")
        if isinstance(self.phases, str | bytes | dict):
            raise ValueError(bad)
        try:
            values = tuple(self.phases)
        except TypeError:
            raise ValueError(bad) from None
        if len(values) != n:
            raise ValueError(f"{bad}, got {len(values)}")
        try:
            return tuple(check_real("phases", v, "a phase", unit="rad") for v in values)
        except ValueError:
            raise ValueError(bad) from None

    def _steps_per_period(self, out: PeristalticConfig, preset: dict) -> int:
        if self.steps_per_period is not None:
            return check_field(self, "steps_per_period")
        # the CFL number per period is set by A/h, not by omega, but inertia sharpens the flow
        # around the particles; quasi-steady Stokes has no CFL limit
        factor = INERTIAL_STEP_FACTOR if out.inertial else 1
        factor = QUASI_STEADY_STEP_FACTOR if out.scheme == "quasi_steady" else factor
        return int(preset["steps_per_period"] * factor)

    @property
    def period(self) -> float:
        return 2 * np.pi / self.omega

    @property
    def womersley(self) -> float:
        """omega a^2 / nu (of a resolved configuration)."""
        return self.omega * self.a**2 / self.nu

    @property
    def inertial(self) -> bool:
        """omega a^2 / nu > INERTIAL_WOMERSLEY (case I): finer steps, longer calibration and
        averaging."""
        return self.womersley > INERTIAL_WOMERSLEY

    def averaging(self, periods: int) -> tuple[int, int]:
        """(periods to run, last periods to average) for a period-mean flux: ``periods`` and
        ``periods - 1`` (the first is start-up), except in inertial flow (case I), which keeps
        changing for about four periods while the mean flow builds up and then fluctuates from
        period to period: at least INERTIAL_MIN_PERIODS, averaging all after the first
        INERTIAL_TRANSIENT_PERIODS."""
        if self.inertial:
            run = max(int(periods), INERTIAL_MIN_PERIODS)
            return run, run - INERTIAL_TRANSIENT_PERIODS
        return int(periods), int(periods) - 1


class BatchPeristalticPump(BatchPump):
    """B peristaltic pumps of one configuration in lockstep: builds mesh, fluid and particles
    from the configuration (P calibrated when not given), drives them and advances them.
    ``drive_override`` (B, Np): the transverse drive forces (um^4/s^2) of every pump, or None
    for the paper's sinusoidal drive F2 = -P sin(omega t + phi_i)."""

    KIND = "PeristalticPump"
    DRIVE_FIELDS = ("drive_override",)
    drive_override = drive_field("drive_override", "(B, Np) the transverse drive forces "
                                 "(um^4/s^2) of every pump, or None for the paper's drive")

    def __init__(self, batch: int, config: PeristalticConfig | None = None,
                 threads: int = DEFAULT_THREADS, backend: str = "numpy",
                 device: str | None = None, dtype: str = "float64", **overrides) -> None:
        """``overrides``: fields of ``PeristalticConfig`` replacing those of ``config``;
        ``threads``: parts of the batch whose fluid steps run in parallel (the results agree
        to round-off, ``BatchNavierStokes``); ``backend``, ``device``, ``dtype``: where the
        batch's state lives (``solvers.backend``: "numpy", or "torch" on a device,
        differentiable; every case, with the torque dipole and traps)."""
        if isinstance(batch, bool) or int(batch) != batch or batch < 1:
            raise ValueError(f"batch={batch!r}: must be an integer >= 1 (pumps)")
        self.B = int(batch)
        self._init_state()
        cfg = (config or PeristalticConfig())
        if overrides:
            cfg = PeristalticConfig(**{**asdict(cfg), **overrides})
        self.cfg = cfg = cfg.resolved()
        key = ("box", cfg.L1, cfg.W2, cfg.W3, cfg.elements, cfg.N)
        self.ops = shared_operators(key, lambda: box_mesh((cfg.L1, cfg.W2, cfg.W3),
                                                          cfg.elements, cfg.N))
        self.steps_per_period = cfg.steps_per_period
        self.dt = cfg.period / cfg.steps_per_period
        self.stations = np.stack([(np.arange(cfg.n_particles) + 0.5) * cfg.L1 / cfg.n_particles,
                                  np.zeros(cfg.n_particles), np.zeros(cfg.n_particles)], axis=1)
        self.phases = np.asarray(cfg.phases, dtype=float)
        # the drive is calibrated without noise: the amplitude A is that of the deterministic
        # motion, and the Peclet number is measured with it
        self.P = cfg.P if cfg.P is not None else load_or_calibrate_P(
            replace(cfg, kT=0.0, peclet=None), PeristalticPump)
        self.kT = thermal_energy(cfg.kT, cfg.peclet, self.P, cfg.a)
        n = cfg.n_particles
        hold = np.zeros((n, 3), dtype=bool)
        trap = np.zeros((n, 3), dtype=bool)
        if cfg.hold == "trap":
            trap[:, [0, 2]] = True
        elif cfg.hold == "penalty":
            hold[:, [0, 2]] = True
        template = Particles(Y=self.initial_positions(), a=cfg.a, stations=self.stations,
                             trap_k=cfg.trap_k, trap_mask=trap,
                             contact=ContactLaw(F_c=cfg.contact_force), hold_mask=hold,
                             hold_rotation=cfg.hold_rotation,
                             tau_restore=self.dt * TAU_RESTORE_STEPS)
        ns = batch_fluid_stepper(self.ops, cfg.nu, self.dt, self.B, scheme=cfg.scheme,
                                 threads=threads, kT=self.kT)
        self.sim = BatchFCMSimulation(ns, template, dipole=cfg.dipole)  # drive: step_state
        self.state = self.sim.rest()
        self.reset()
        self._use_backend(backend, device, dtype)

    def initial_positions(self, offsets: np.ndarray | None = None) -> np.ndarray:
        """Stations, displaced in x2 to the target wave at t = 0 (Y2 = A sin phi_i), plus
        ``offsets`` (Np,) in x2 (um; domain randomization), kept ``WALL_CLEARANCE`` radii off
        the walls (Np, 3)."""
        Y = self.stations.copy()
        lim = self.cfg.W2 / 2 - self.cfg.a * WALL_CLEARANCE
        Y[:, 1] = np.clip(self.cfg.A * np.sin(self.phases), -lim, lim)
        if offsets is not None:
            Y[:, 1] = np.clip(Y[:, 1] + offsets, -lim, lim)
        return Y

    def reset_state(self, value: PumpBatch, which: np.ndarray | None = None,
                    Y0: np.ndarray | None = None, trap_k: np.ndarray | None = None
                    ) -> PumpBatch:
        """``value`` with pumps ``which`` (default all) restarted: fluid at rest and particles
        at ``Y0`` (k, Np, 3; default ``initial_positions``; checked inside the fluid and free
        of overlaps), their trap stations at the same x2, with the trap stiffness ``trap_k``
        (k,) (um^3/s^2; default the configuration's)."""
        idx = np.arange(self.B) if which is None else np.atleast_1d(which)
        k = idx.size
        Y = (np.repeat(self.initial_positions()[None], k, axis=0) if Y0 is None
             else np.array(Y0, dtype=float).reshape(k, -1, 3))
        stations = np.repeat(self.stations[None], k, axis=0)
        stations[..., 1] = Y[..., 1]
        state = self.sim.with_rows(value.sim, "trap_k", idx, self.cfg.trap_k if trap_k is None
                                   else np.asarray(trap_k, dtype=float).reshape(k, 1))
        return value.replace(sim=self.sim.reset(state, idx, Y, stations))

    @property
    def force_scale(self) -> float:
        """The drive amplitude P (um^4/s^2)."""
        return float(self.P)

    @property
    def transient_periods(self) -> int:
        """1 period, 4 in inertial flow (``PeristalticConfig.averaging``)."""
        run, last = self.cfg.averaging(2)
        return int(run - last)

    def drive_law(self, drive: dict, t: np.ndarray, Y: np.ndarray, V: np.ndarray) -> np.ndarray:
        """The drive force (B, Np, 3; um^4/s^2) at times t (B,): F2 of the state's
        ``drive_override``, or the paper's -P sin(omega t + phi_i)."""
        bk = self.sim.backend  # on the backend's arrays (torch: differentiable)
        override = drive["drive_override"]
        F2 = (override if override is not None else
              -self.P * bk.xp.sin(self.cfg.omega * bk.asarray(t)[:, None]
                                  + bk.asarray(self.phases)))
        F = bk.xp.zeros((self.B, self.cfg.n_particles, 3), dtype=getattr(
            bk.xp, bk.dtype), device=bk.device)
        F[..., 1] = F2  # torch: a copy into a fresh tensor, differentiable in F2
        return F

    def _extra_state(self, i: int) -> dict:
        ov = self.drive_override
        return {"drive_override": None if ov is None else np.array(to_numpy(ov[i]))}

    def _set_extra_state(self, i: int, extra: dict) -> None:
        ov = extra["drive_override"]
        if ov is None:
            if self.B == 1:
                self.drive_override = None
            return
        if self.drive_override is None:
            self.drive_override = np.zeros((self.B, self.cfg.n_particles))
        # a tensor (torch actions): out of place, the other pumps keep their graphs
        self.drive_override = replace_rows(self.drive_override, [i], ov)


class PeristalticPump(Pump):
    """One peristaltic pump (``BatchPeristalticPump`` with B = 1): builds mesh, fluid,
    particles; advances them; records Q(t). ``drive_override`` (Np,): the transverse drive
    forces, or None for the paper's drive."""

    def __init__(self, config: PeristalticConfig | None = None, **overrides) -> None:
        self.batch = BatchPeristalticPump(1, config, threads=1, **overrides)
        self._bind()

    @property
    def drive_override(self) -> np.ndarray | None:
        ov = self.batch.drive_override
        return None if ov is None else ov[0]

    @drive_override.setter
    def drive_override(self, value) -> None:
        # the backend's array, a new one (a tensor keeps its gradient; a numpy array is not
        # the caller's, which the pump's row updates would otherwise write into)
        bk = self.batch.sim.backend
        self.batch.drive_override = (None if value is None else
                                     bk.asarray(value).reshape(1, -1) * 1.0)

    def initial_positions(self, offsets: np.ndarray | None = None) -> np.ndarray:
        return self.batch.initial_positions(offsets)

    def reset(self, Y0: np.ndarray | None = None) -> None:
        """Fluid at rest, particles at ``Y0`` (default ``initial_positions``; checked inside
        the fluid and free of overlaps), empty histories."""
        self._restart(Y0=None if Y0 is None else np.asarray(Y0, dtype=float)[None])

    def reset_histories(self) -> None:
        super().reset_histories()
        self._pos_hist: list[np.ndarray] = []

    def _history_state(self) -> dict:
        return {"pos_hist": self._pos_hist}

    def _set_history_state(self, extra: dict) -> None:
        self._pos_hist = extra.get("pos_hist", [])

    # -- running ---------------------------------------------------------------------------
    def run_periods(self, periods: float, progress: bool = False) -> None:
        """Advance ``periods`` drive periods (a progress bar with ``progress``)."""
        n = int(round(periods * self.cfg.steps_per_period))
        if progress:
            from tqdm import tqdm

            for _ in tqdm(range(n), desc=f"case {self.cfg.case}", leave=False):
                self.advance(1)
        else:
            self.advance(n)

    def amplitude(self, last_periods: int = 1) -> float:
        """Half the peak-to-peak x2 excursion, mean over particles, of the last periods
        (from the positions recorded by ``run_recording``)."""
        pos = np.array(self._pos_hist[-int(last_periods * self.cfg.steps_per_period):])
        return float(np.mean((pos[:, :, 1].max(axis=0) - pos[:, :, 1].min(axis=0)) / 2))

    def run_recording(self, periods: float) -> np.ndarray:
        """Advance and record positions (steps, Np, 3)."""
        n = int(round(periods * self.cfg.steps_per_period))
        for _ in range(n):
            self.advance(1)
            self._pos_hist.append(self.particles.Y.copy())
        return np.array(self._pos_hist)


__all__ = ["HOLDS", "PAPER_TABLE2", "PERISTALTIC_CASES", "PRESETS", "BatchPeristalticPump",
           "PeristalticConfig", "PeristalticPump", "unknown_case"]

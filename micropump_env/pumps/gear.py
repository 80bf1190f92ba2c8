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

from solvers.fcm import ContactLaw, FCMSimulation, Particles
from solvers.sem import NavierStokes, lobed_mesh

from .base import Pump, shared_operators

GEAR_PRESETS = {
    "reduced": {"N": 4, "h1": 2.0, "lobe_columns": 4, "layers": 4, "layers_x3": 2,
                "steps_per_period": 512},
    "paper": {"N": 6, "h1": 2.0, "lobe_columns": 4, "layers": 4, "layers_x3": 2,
              "steps_per_period": 1024},
}
# Tuning numbers, in units of the Stokes drag 6 pi mu a of a particle:
ORBIT_SPRING_FACTOR = 50.0  # orbit-tracking spring 6 pi mu a * 50 omega
GEAR_CONTACT_FACTOR = 10.0  # contact force 6 pi mu a * 10 omega (um^4/s^2 with a = 1.5)


@dataclass
class GearConfig:
    """Every parameter of the gear pump (defaults: a feasible version of the paper's)."""

    preset: str = "reduced"
    L1: float = 19.0
    W2: float = 6.0
    W3: float = 4.0
    R: float = 3.5  # lobe radius
    yc: float = 2.25  # lobe centres at x2 = +-yc
    a: float = 1.5
    arm: float = 1.5  # distance of each particle from its lobe centre
    period: float = 4.0
    nu: float = 1.0
    phase_offset: float = np.pi / 2
    directions: tuple = (1.0, -1.0)  # rotation sense of the upper and lower pair
    spring: float | None = None  # orbit-tracking spring (default ORBIT_SPRING_FACTOR)
    N: int | None = None
    steps_per_period: int | None = None
    dipole: str = "torque"

    @property
    def omega(self) -> float:
        return 2 * np.pi / self.period


class GearPump(Pump):
    """Two counter-rotating particle pairs in the lobed channel; records Q(t) and the orbit
    deviation from the prescribed motion."""

    def __init__(self, config: GearConfig | None = None, **overrides) -> None:
        cfg = config or GearConfig()
        if overrides:
            cfg = GearConfig(**{**asdict(cfg), **overrides})
        if cfg.preset not in GEAR_PRESETS:
            raise ValueError(f"preset={cfg.preset!r}: must be one of {sorted(GEAR_PRESETS)}")
        for name in ("L1", "W2", "W3", "R", "a", "arm", "period", "nu"):
            v = getattr(cfg, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r}: must be > 0")
        p = GEAR_PRESETS[cfg.preset]
        self.cfg = cfg
        N = int(p["N"] if cfg.N is None else cfg.N)
        self.steps_per_period = int(p["steps_per_period"] if cfg.steps_per_period is None
                                    else cfg.steps_per_period)
        xc = cfg.L1 / 2
        self.centres = np.array([[xc, cfg.yc, 0.0], [xc, -cfg.yc, 0.0]])
        cav = ((xc, cfg.yc, cfg.R), (xc, -cfg.yc, cfg.R))
        key = ("lobed", cfg.L1, cfg.W2, cfg.W3, cav, N, p["h1"], p["lobe_columns"], p["layers"])
        self.ops = shared_operators(key, lambda: lobed_mesh(cfg.L1, cfg.W2, cfg.W3, cav, N,
                                                            p["h1"], p["lobe_columns"],
                                                            p["layers"], p["layers_x3"]))
        self.dt = cfg.period / self.steps_per_period
        drag = 6 * np.pi * cfg.nu * cfg.a
        self.spring = (drag * ORBIT_SPRING_FACTOR * cfg.omega if cfg.spring is None
                       else float(cfg.spring))
        self.drag = drag
        self.reset()

    def target(self, theta: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Prescribed positions and velocities (4, 3) for the pair angles ``theta`` (rad;
        default: the current ones): pair k sits at angle theta_k about its lobe centre and
        spins at ``spin[k]`` rad/s."""
        cfg = self.cfg
        th_all = self.theta if theta is None else theta
        Y = np.zeros((4, 3))
        V = np.zeros((4, 3))
        for k in range(2):
            for j, off in enumerate((0.0, np.pi)):
                th = th_all[k] + off
                Y[2 * k + j] = self.centres[k] + cfg.arm * np.array([np.cos(th), np.sin(th), 0])
                V[2 * k + j] = cfg.arm * self.spin[k] * np.array([-np.sin(th), np.cos(th), 0])
        return Y, V

    def _drive(self, t: float, Y: np.ndarray, V: np.ndarray) -> np.ndarray:
        # called once per step at the new time level (target angles already advanced):
        # feed-forward Stokes drag of the target velocity plus a stiff spring toward the target
        Yt, Vt = self.target()
        return self.spring * (Yt - Y) + self.drag * Vt

    def reset(self) -> None:
        """Fluid at rest, pairs at their starting angles, empty histories."""
        cfg = self.cfg
        ns = NavierStokes(self.ops, cfg.nu, self.dt)
        self.theta = np.array([0.0, cfg.phase_offset])
        self.spin = np.asarray(cfg.directions, dtype=float) * cfg.omega
        Y0, _ = self.target()
        self.particles = Particles(Y=Y0, a=cfg.a, external=self._drive,
                                   contact=ContactLaw(F_c=self.drag * GEAR_CONTACT_FACTOR
                                                      * cfg.omega),
                                   bonded=((0, 1), (2, 3)))
        self.sim = FCMSimulation(ns, self.particles, dipole=cfg.dipole)
        self._start_histories()
        self.deviation: list[float] = []

    def _before_step(self) -> None:
        self.theta = self.theta + self.spin * self.dt

    def _after_step(self) -> None:
        Yt, _ = self.target()
        self.deviation.append(float(np.linalg.norm(self.particles.Y - Yt, axis=1).max()))

    def _extra_state(self) -> dict:
        return {"theta": self.theta, "spin": self.spin, "deviation": self.deviation}

    def _set_extra_state(self, extra: dict) -> None:
        self.theta, self.spin = extra["theta"], extra["spin"]
        self.deviation = extra["deviation"]

"""``PeristalticPump-v0``: six colloidal particles driven across a microchannel."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .env import START_JITTER, PumpEnv
from .pumps import PeristalticConfig, PeristalticPump
from .randomize import OPERATOR_KEYS, check_randomize, draw


class PeristalticPumpEnv(PumpEnv):
    """
    ## Description

    The micro-peristaltic pump of Liu, Maxey & Karniadakis: colloidal spheres (radius 1.5 um)
    at stations 4 um apart in a 24 x 6 x 4 um channel (periodic in x1, no-slip side walls),
    pushed across the channel (x2) by optical-trap-like forces. The fluid is solved by a
    spectral-element Navier-Stokes solver coupled two-way to the particles by the
    Force-Coupling Method. A travelling transverse wave of the particles pumps fluid along the
    channel; the paper's sinusoidal wave (``agents.baselines.SinusoidalWave``) gives
    Q/(a^3 omega) of order 0.4 in the direction of the wave.

    ## Action Space

    ``Box(-1, 1, (n_particles,), float32)``: the transverse force F2 on each particle, in units
    of the force bound ``force_bound`` (default: the drive amplitude P calibrated for the
    paper's amplitude A = 1.5 um), held over the control interval (T/16 by default).
    Out-of-range values are clipped (and counted in ``info["clipped_actions"]``); NaN or
    infinite values raise ValueError.

    ## Observation Space

    ``Box(-inf, inf, (6 n_particles + 3,), float32)`` (n = n_particles, default 6):

    | index | quantity | scale |
    |---|---|---|
    | 3 i + k (i < n, k = 0, 1, 2) | displacement of particle i from its station, x1, x2, x3 | a |
    | 3 n + 3 i + k | velocity of particle i, x1, x2, x3 | a omega |
    | 6 n | sin(omega t) | 1 |
    | 6 n + 1 | cos(omega t) | 1 |
    | 6 n + 2 | mean flux Q of the last control interval (0 after a reset) | a^3 omega |

    The x3 entries are zero to round-off without thermal noise (the drive and the channel are
    symmetric about x3 = 0); they are kept because with ``kT``/``peclet`` the particles move in
    x3 too, and so that both pumps share one layout.

    ## Rewards

    The mean volume flux Q = (1/L1) int u1 dV over the control interval, in the pumping
    ``direction`` (default -1: toward -x1, the paper wave's direction), in units of a^3 omega,
    times (interval / T): summed over one period it is the period-averaged Q/(a^3 omega).
    Minus ``power_cost`` times the mean power F.V + T.Omega spent, in units of
    force_bound * a * omega, times (interval / T). ``info`` carries both terms
    (``flux_term``, ``power_term``; reward = flux_term - power_term).

    ## Starting State

    Fluid at rest; particles at their stations with Y2 = A sin(phi_i) (phi_i = (i-1) pi/2),
    plus a uniform jitter of +-``start_jitter`` (default 0.02 um) in x2 drawn from
    ``reset(seed=...)``. ``reset(options={"start_jitter": w, "positions": Y})`` changes the
    jitter of this reset and the start positions ((n, 3), um; checked inside the fluid and
    free of overlaps). ``warm_start=True``: every episode starts instead from the settled
    state of the paper's wave after its start-up transient (one period; four in case I),
    made once per configuration, plus the jitter.

    ``randomize={key: range}`` (domain randomization, ``micropump_env.randomize``): every
    reset draws the episode's start offsets (``positions``: x2 offsets uniform in [-w, w] um),
    trap stiffness, force bound, viscosity and frequency (``trap_k``, ``force_bound``, ``nu``,
    ``omega``: factors (lo, hi) of the nominal values) from the seeded generator;
    ``info["randomized"]`` of the reset says what was drawn, and the observation does not.

    ## Episode End

    Truncation at the horizon (``max_episode_steps``, 64 intervals = 4 periods when made with
    ``gym.make``). Termination when the simulation breaks a constraint or blows up (a particle
    leaves the fluid, CFL exceeded, non-finite flow); ``info["reason"]`` says why.

    ## Arguments

    ``gym.make("PeristalticPump-v0", case="II", preset="reduced", control_interval=None,
    force_bound=None, direction=-1, power_cost=0.0, start_jitter=0.02, render_mode=None,
    warm_start=False, randomize=None,
    **pump)`` with ``case``
    one of I-V (the paper's Table 2), ``preset`` "reduced" (fast, for learning) or "paper"; ``pump``
    overrides any field of ``micropump_env.pumps.PeristalticConfig`` (W3, nu, omega, A, phases,
    n_particles, hold, ...).

    ```python
    import gymnasium as gym, micropump_env
    env = gym.make("PeristalticPump-v0", case="II")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    ```
    """

    def __init__(self, case: str = "II", preset: str = "reduced",
                 control_interval: float | None = None, force_bound: float | None = None,
                 direction: int = -1, power_cost: float = 0.0,
                 start_jitter: float = START_JITTER, render_mode: str | None = None,
                 warm_start: bool = False, randomize: dict | None = None, **pump) -> None:
        self.randomize = check_randomize(randomize)
        if warm_start and set(self.randomize) - {"force_bound"}:
            raise ValueError(f"randomize keys {sorted(set(self.randomize) - {'force_bound'})} "
                             "with warm_start=True: a warm start begins at the settled state "
                             "of the nominal configuration (only force_bound may vary)")
        pp = PeristalticPump(PeristalticConfig(case=case, preset=preset, **pump))
        cfg = pp.cfg
        self.force_bound = float(pp.P if force_bound is None else force_bound)
        if not (np.isfinite(self.force_bound) and self.force_bound > 0):
            raise ValueError(f"force_bound={force_bound!r}: must be > 0")
        super().__init__(pp, cfg.n_particles, self.force_bound * cfg.a * cfg.omega,
                         control_interval, direction, power_cost, start_jitter, render_mode,
                         warm_start)
        pp.drive_override = np.zeros(cfg.n_particles)
        self._nominal = {"cfg": pp.cfg, "force_bound": self.force_bound, "P": pp.P}
        self.randomized: dict = {}

    def _after_warm_start(self) -> None:
        self.pump.drive_override = np.zeros(self.pump.cfg.n_particles)  # actions drive it

    @staticmethod
    def action_dim(**kwargs) -> int:
        """Action channels of the env made with ``kwargs``: one per particle."""
        return int(kwargs.get("n_particles", PeristalticConfig.n_particles))

    RESET_OPTIONS = ("start_jitter", "positions")

    def _randomize(self) -> np.ndarray | None:
        """Draw and apply this episode's conditions; returns the start positions (or None)."""
        vals = draw(self.np_random, self.randomize, self.pump.cfg.n_particles)
        self.randomized = {k: (v.copy() if isinstance(v, np.ndarray) else v)
                           for k, v in vals.items()}
        cfg0 = self._nominal["cfg"]
        changes = {k: getattr(cfg0, k) * vals[k] for k in ("nu", "omega", "trap_k")
                   if k in vals}
        cfg = replace(cfg0, **changes)
        if any(getattr(cfg, k) != getattr(self.pump.cfg, k) for k in OPERATOR_KEYS):
            pp = PeristalticPump(replace(cfg, P=self._nominal["P"]))  # not re-calibrated
            pp.rng = self.np_random
            pp.drive_override = np.zeros(cfg.n_particles)
            self.pump, self.omega, self.period = pp, pp.omega, pp.period
            self.control_interval = self.n_sub * pp.dt
        else:
            self.pump.cfg = replace(self.pump.cfg, trap_k=cfg.trap_k)
        self.force_bound = self._nominal["force_bound"] * vals.get("force_bound", 1.0)
        if "positions" not in vals:
            return None
        return self.pump.initial_positions(vals["positions"])

    def _reset_pump(self, positions) -> None:
        drawn = self._randomize() if self.randomize else None
        if positions is None:
            positions = drawn
        if positions is None:
            self.pump.reset()
            return
        Y = np.asarray(positions, dtype=float)
        n = self.pump.cfg.n_particles
        if Y.shape != (n, 3) or not np.all(np.isfinite(Y)):
            raise ValueError(f"options['positions']: need {n} x 3 finite coordinates (um), "
                             f"got shape {Y.shape}")
        self.pump.reset(Y0=Y)  # checked there: inside the fluid, no overlaps

    def reference_positions(self) -> np.ndarray:
        """The stations (um)."""
        return self.pump.stations

    def _apply_action(self, act: np.ndarray) -> None:
        self.pump.drive_override = act * self.force_bound

"""``PeristalticPump-v1``: six colloidal particles driven across a microchannel."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .arguments import Range
from .env import START_JITTER, PumpControl, PumpEnv
from .pumps import BatchPeristalticPump, PeristalticConfig, PeristalticPump
from .pumps.base import plain
from .randomize import KEYS, OPERATOR_KEYS, check_randomize, draw
from .randomize import RANGE as RANDOMIZE_RANGE

FORCE_BOUND = Range(what="the force bound", low=0, low_strict=True, unit="um^4/s^2",
                    none="the calibrated drive amplitude P")


class PeristalticControl(PumpControl):
    """The control loop of B peristaltic pump environments: an action is the transverse force
    F2 on each particle in units of the force bound (``force_bound`` (B,), um^4/s^2, per
    environment: drawn with ``randomize``); ``randomize`` draws each episode's conditions
    (``micropump_env.randomize``); ``randomized``: per key the values of every environment's
    episode. Operator conditions (nu, omega) need ``rebuild``: a callable taking the drawn
    configuration and returning the pump to control (a single env sets it)."""

    def __init__(self, pump: BatchPeristalticPump, force_bound: float | None = None,
                 control_interval: float | None = None, direction: int = -1,
                 power_cost: float = 0.0, start_jitter: float = START_JITTER,
                 warm_start: bool = False, randomize: dict | None = None) -> None:
        self.randomize = check_randomize(randomize, batched=pump.B > 1)
        if warm_start and set(self.randomize) - {"force_bound"}:
            raise ValueError(f"randomize keys {sorted(set(self.randomize) - {'force_bound'})} "
                             "with warm_start=True: a warm start begins at the settled state "
                             "of the nominal configuration (only force_bound may vary)")
        cfg = pump.cfg
        bound = FORCE_BOUND.check("force_bound", force_bound)
        bound = float(pump.P) if bound is None else bound
        super().__init__(pump, cfg.n_particles, bound * cfg.a * cfg.omega, control_interval,
                         direction, power_cost, start_jitter, warm_start)
        self.nominal = {"cfg": cfg, "force_bound": bound, "P": pump.P}
        self.force_bound = np.full(pump.B, bound)
        self.randomized: dict = {}
        self.rebuild = None
        pump.drive_override = np.zeros((pump.B, cfg.n_particles))

    def with_actions(self, value, act):
        bk = self.pump.sim.backend  # torch actions: the drive keeps their gradient
        return value.replace(drive_override=bk.asarray(act)
                             * bk.asarray(self.force_bound[:, None]))

    def reference_positions(self) -> np.ndarray:
        """The stations (um)."""
        return self.pump.stations

    def after_warm_start(self, idx: np.ndarray) -> None:
        if self.pump.drive_override is None:  # actions drive it
            self.pump.drive_override = np.zeros((self.B, self.pump.cfg.n_particles))

    def drawn(self, i: int) -> dict:
        """What environment ``i``'s episode drew: factors, and x2 offsets (Np,)."""
        return {k: (v[i].copy() if v.ndim > 1 else float(v[i]))
                for k, v in self.randomized.items()}

    def control_state(self, i: int) -> dict:
        """Environment ``i``'s force bound (um^4/s^2: drawn with ``randomize``) and the record
        of what its episode drew (``drawn``); the drawn trap stiffness and start positions act
        through the pump's state, which the snapshot holds already."""
        return {"force_bound": float(self.force_bound[i]),
                "randomized": plain(self.drawn(i))}

    def check_control_state(self, state) -> None:
        super().check_control_state(state)
        fb = state["force_bound"]
        if isinstance(fb, bool) or not isinstance(fb, int | float) or not (
                np.isfinite(fb) and fb > 0):
            raise ValueError(f"snapshot: control.force_bound={fb!r} must be a number > 0 "
                             "(um^4/s^2)")
        drawn = state["randomized"]
        if not isinstance(drawn, dict) or not set(drawn) <= set(KEYS):
            raise ValueError(f"snapshot: control.randomized={drawn!r} must be a dict of the "
                             f"keys {', '.join(KEYS)}")

    def set_control_state(self, i: int, state: dict) -> None:
        """Environment ``i`` continues with the snapshot's force bound; its record of the draws
        (``drawn``) becomes the snapshot's for the keys this control randomizes (NaN where the
        snapshot's env did not draw one)."""
        self.force_bound[i] = float(state["force_bound"])
        n = self.pump.cfg.n_particles
        for key in self.randomize:
            shape = (self.B, n) if key == "positions" else (self.B,)
            vals = self.randomized.setdefault(key, np.full(shape, np.nan))
            vals[i] = state["randomized"].get(key, np.nan)

    def draw_conditions(self, idx: np.ndarray) -> dict:
        if not self.randomize:
            return {}
        n = self.pump.cfg.n_particles
        draws = [draw(self.rngs[int(i)], self.randomize, n) for i in idx]
        for key in self.randomize:
            shape = (self.B, n) if key == "positions" else (self.B,)
            vals = self.randomized.setdefault(key, np.full(shape, np.nan))
            vals[idx] = [d[key] for d in draws]
        cfg0 = self.nominal["cfg"]
        if set(OPERATOR_KEYS) & set(self.randomize):  # B = 1: check_randomize refuses them else
            cfg = replace(cfg0, **{k: getattr(cfg0, k) * draws[0][k] for k in OPERATOR_KEYS
                                   if k in draws[0]}, P=self.nominal["P"])  # not re-calibrated
            if any(getattr(cfg, k) != getattr(self.pump.cfg, k) for k in OPERATOR_KEYS):
                self.use_pump(self.rebuild(cfg))
                self.pump.drive_override = np.zeros((self.B, n))
        fb = np.array([d.get("force_bound", 1.0) for d in draws])
        self.force_bound[idx] = self.nominal["force_bound"] * fb
        out: dict = {}
        if "trap_k" in self.randomize:
            out["trap_k"] = cfg0.trap_k * np.array([d["trap_k"] for d in draws])
        if "positions" in self.randomize:
            out["Y0"] = np.stack([self.pump.initial_positions(d["positions"]) for d in draws])
        return out


class PeristalticPumpEnv(PumpEnv):
    """
    ## Description

    The micro-peristaltic pump of Liu, Maxey & Karniadakis: colloidal spheres (radius 1.5 um)
    at stations 4 um apart in a 24 x 6 x 4 um channel (periodic in x1, no-slip side walls),
    pushed across the channel (x2) by optical-trap-like forces. The fluid is solved by a
    spectral-element Navier-Stokes solver coupled two-way to the particles by the
    Force-Coupling Method. A travelling transverse wave of the particles pumps fluid along the
    channel in the direction of the wave (-x1); the paper's sinusoidal wave
    (``agents.baselines.SinusoidalWave``) pumps a period-mean Q/(a^3 omega) of 0.67 in case II
    at the reduced preset (the paper's Table 2 reports 0.40; docs/pumps.md).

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
    clipped to keep the centres 1.12 a off the walls (+-1.32 um in the 6 um channel), their
    trap stations at the same x2, plus a uniform jitter of +-``start_jitter`` (default
    0.02 um) in x2 drawn from ``reset(seed=...)``.
    ``reset(options={"start_jitter": w, "positions": Y})`` changes the jitter of this reset
    and the start positions ((n, 3), um; checked inside the fluid and free of overlaps).
    ``warm_start=True``: every episode starts instead from the settled state of the paper's
    wave after its start-up transient (one period; four in case I),
    made once per configuration, plus the jitter.

    ``randomize={key: range}`` (domain randomization, ``micropump_env.randomize``): every
    reset draws the episode's start offsets (``positions``: x2 offsets uniform in [-w, w] um),
    trap stiffness, force bound, viscosity and frequency (``trap_k``, ``force_bound``, ``nu``,
    ``omega``: factors (lo, hi) of the nominal values) from the seeded generator;
    ``info["randomized"]`` of the reset says what was drawn, and the observation does not.

    ## Episode End

    Truncation at the horizon (``max_episode_steps``, 64 intervals = 4 periods when made with
    ``gym.make``). Termination when the simulation breaks a constraint or blows up (a particle
    leaves the fluid, a non-finite flow); ``info["reason"]`` says why. A fluid step past the
    convective CFL limit is cut into sub-steps (``info["substeps"]``), so no action in the box
    ends an episode through it.

    ## Arguments

    ``gym.make("PeristalticPump-v1", case="II", preset="reduced", control_interval=None,
    force_bound=None, direction=-1, power_cost=0.0, start_jitter=0.02, render_mode=None,
    warm_start=False, randomize=None, backend="numpy", device=None, dtype="float64",
    **pump)`` with ``case``
    one of I-V (the paper's Table 2), ``preset`` "reduced" (fast, for learning) or "paper"; ``pump``
    overrides any field of ``micropump_env.pumps.PeristalticConfig`` (W3, nu, omega, A, phases,
    n_particles, hold, ...). ``backend="torch"`` (``device`` "cpu" or "cuda", ``dtype``
    "float64" or "float32") holds the simulation in torch tensors: the same numbers to
    round-off, and ``env.unwrapped.control.step(actions)`` with a torch ``actions`` (B, n)
    returns the rewards as tensors differentiable in the actions (every case).

    ```python
    import gymnasium as gym, micropump_env
    env = gym.make("PeristalticPump-v1", case="II")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    ```
    """

    def __init__(self, case: str = "II", preset: str = "reduced",
                 control_interval: float | None = None, force_bound: float | None = None,
                 direction: int = -1, power_cost: float = 0.0,
                 start_jitter: float = START_JITTER, render_mode: str | None = None,
                 warm_start: bool = False, randomize: dict | None = None,
                 backend: str = "numpy", device: str | None = None, dtype: str = "float64",
                 **pump) -> None:
        self._backend = {"backend": backend, "device": device, "dtype": dtype}
        pp = PeristalticPump(PeristalticConfig(case=case, preset=preset, **pump),
                             **self._backend)
        control = PeristalticControl(pp.batch, force_bound, control_interval, direction,
                                     power_cost, start_jitter, warm_start, randomize)
        control.rebuild = self._rebuild
        super().__init__(pp, control, render_mode)
        self.randomize = control.randomize

    def _rebuild(self, cfg: PeristalticConfig) -> BatchPeristalticPump:
        """A pump of the drawn configuration ``cfg`` (its noise from the env's stream)."""
        self.pump = PeristalticPump(cfg, **self._backend)
        self.pump.rng = self.np_random
        return self.pump.batch

    @property
    def force_bound(self) -> float:
        """The force of action 1 this episode (um^4/s^2)."""
        return float(self.control.force_bound[0])

    @property
    def randomized(self) -> dict:
        """What this episode drew (domain randomization)."""
        return self.control.drawn(0)

    @staticmethod
    def action_dim(**kwargs) -> int:
        """Action channels of the env made with ``kwargs``: one per particle."""
        return int(kwargs.get("n_particles", PeristalticConfig.n_particles))

    RESET_OPTIONS = ("start_jitter", "positions")
    ARGUMENTS = {**PumpEnv.ARGUMENTS, "force_bound": FORCE_BOUND, "randomize": RANDOMIZE_RANGE}


__all__ = ["FORCE_BOUND", "PeristalticControl", "PeristalticPumpEnv"]

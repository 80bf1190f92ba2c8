"""What the pump environments share: the control loop over an FCM pump, observation, reward,
termination on blow-up or violated constraints, state snapshots, rendering. The env step is
``PumpEnv.step``."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from solvers.fcm import ParticleError
from solvers.sem import CFLError, SimulationBlowUpError, StokesConvergenceError

from .control import check_actions, observe, reward_terms
from .pumps import Pump
from .pumps.base import check_keys, first_difference, foreign_snapshot, plain

FAILURES = (CFLError, SimulationBlowUpError, ParticleError, StokesConvergenceError,
            FloatingPointError)
CONTROL_INTERVALS_PER_PERIOD = 16  # default control interval T/16
START_JITTER = 0.02  # um: half-width of the uniform x2 perturbation of the start positions


class PumpEnv(gym.Env):
    """A Gymnasium env over a ``Pump``. Subclasses pass the pump and its action count and
    define ``_apply_action`` (how a normalized action drives the pump) and
    ``reference_positions`` (what the observed particle offsets are measured from)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}  # RecordVideo: 8 intervals a second

    def __init__(self, pump: Pump, n_actions: int, power_scale: float,
                 control_interval: float | None = None, direction: int = -1,
                 power_cost: float = 0.0, start_jitter: float = START_JITTER,
                 render_mode: str | None = None, warm_start: bool = False) -> None:
        """
        Args:
            pump: the simulation, built and reset.
            n_actions: number of action channels (each in [-1, 1]).
            power_scale: the unit of the power cost (um^4/s^2 * um/s).
            control_interval: seconds an action is held; a multiple of the pump's fluid time
                step (default T / ``CONTROL_INTERVALS_PER_PERIOD``).
            direction: pumping direction rewarded, -1 (toward -x1) or +1.
            power_cost: weight of the mean power F.V + T.Omega (in units of ``power_scale``)
                subtracted from the reward, >= 0.
            start_jitter: half-width (um) of the uniform x2 perturbation of the start positions
                drawn at every reset, >= 0.
            render_mode: None or "rgb_array".
            warm_start: start every episode from the settled state of the paper's drive
                (``Pump.settled_state``: after its start-up transient) instead of rest.
        """
        if direction not in (-1, 1):
            raise ValueError(f"direction={direction!r}: must be -1 (toward -x1) or +1")
        if not (np.isfinite(power_cost) and power_cost >= 0):
            raise ValueError(f"power_cost={power_cost!r}: must be >= 0")
        if not (np.isfinite(start_jitter) and start_jitter >= 0):
            raise ValueError(f"start_jitter={start_jitter!r}: must be >= 0 (um)")
        if not isinstance(warm_start, bool | np.bool_):
            raise ValueError(f"warm_start={warm_start!r}: must be True or False")
        self.warm_start = bool(warm_start)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: must be None or 'rgb_array'")
        self.pump = pump
        self.omega = pump.omega
        self.period = pump.period
        self.render_mode = render_mode
        self.direction = int(direction)
        self.power_cost = float(power_cost)
        self.start_jitter = float(start_jitter)
        self._power_scale = float(power_scale)
        interval = (self.period / CONTROL_INTERVALS_PER_PERIOD if control_interval is None
                    else float(control_interval))
        n_sub = int(round(interval / pump.dt))
        if n_sub < 1 or abs(n_sub * pump.dt - interval) > 1e-9 * max(interval, 1):
            raise ValueError(f"control_interval={interval!r}: must be a positive multiple of "
                             f"the fluid time step {pump.dt:.6g} s")
        self.n_sub = n_sub
        self.control_interval = n_sub * pump.dt
        self.action_space = spaces.Box(-1.0, 1.0, shape=(int(n_actions),), dtype=np.float32)
        n_obs = 6 * pump.particles.n + 3
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
        self.clipped_actions = 0
        self._last_Q = 0.0

    # -- what subclasses define -------------------------------------------------------------
    def _apply_action(self, act: np.ndarray) -> None:
        raise NotImplementedError

    def reference_positions(self) -> np.ndarray:
        """(Np, 3) positions the observed particle offsets are measured from (um)."""
        raise NotImplementedError

    # -- helpers ----------------------------------------------------------------------------
    @property
    def a(self) -> float:
        return self.pump.cfg.a

    @property
    def power_scale(self) -> float:
        """The unit of the power cost (um^4/s^2 * um/s)."""
        return self._power_scale

    def _obs(self) -> np.ndarray:
        return observe(self.pump.particles.Y, self.reference_positions(), self.pump.sim.V,
                       self.pump.t, self._last_Q, self.a, self.omega)

    def _check_action(self, action) -> np.ndarray:
        clipped, was = check_actions(action, self.action_space.shape)
        self.clipped_actions += int(was)
        return clipped

    # -- Gymnasium API ----------------------------------------------------------------------
    RESET_OPTIONS = ("start_jitter",)  # what reset(options=...) takes (subclasses add)

    def _reset_pump(self, positions) -> None:
        self.pump.reset()

    def _after_warm_start(self) -> None:
        """What the env's control needs back after a settled state is restored."""

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Fluid at rest, particles at their start positions plus the seeded jitter.
        ``options``: ``start_jitter`` (um, this reset's half-width instead of the env's) and,
        where ``RESET_OPTIONS`` lists it, ``positions`` ((Np, 3) start positions, um)."""
        opts = dict(options or {})
        unknown = sorted(set(opts) - set(self.RESET_OPTIONS))
        if unknown:
            raise ValueError(f"reset options {unknown}: not supported; this env takes "
                             f"{', '.join(self.RESET_OPTIONS)}")
        half = opts.get("start_jitter", self.start_jitter)
        if not (isinstance(half, int | float) and np.isfinite(half) and half >= 0):
            raise ValueError(f"options['start_jitter']={half!r}: must be a number >= 0 (um)")
        if self.warm_start and opts.get("positions") is not None:
            raise ValueError("options['positions'] with warm_start=True: a warm start begins "
                             "at the settled state of the paper's drive")
        super().reset(seed=seed)
        self.pump.rng = self.np_random  # the thermal noise comes from the env's stream
        self._reset_pump(opts.get("positions"))
        if self.warm_start:
            self.pump.set_state(self.pump.settled_state())
            self._after_warm_start()
        p = self.pump.particles
        jitter = self.np_random.uniform(-half, half, size=(p.n,))
        p.Y[:, 1] += jitter  # small seeded perturbation of the start
        p.stations[:, 1] = p.Y[:, 1]
        self.clipped_actions = 0
        self._last_Q = 0.0
        info = {"t": self.pump.t, "positions": p.Y.copy()}
        if getattr(self, "randomize", None):  # what this episode drew (domain randomization)
            info["randomized"] = dict(self.randomized)
        return self._obs(), info

    def step(self, action):
        act = self._check_action(action)
        self._apply_action(act)
        Q = np.empty(self.n_sub)
        power = np.empty(self.n_sub)
        info: dict = {}
        terminated = False
        substeps = 0
        for k in range(self.n_sub):
            try:
                Q[k] = self.pump.advance(1)[0]
                substeps += self.pump.substeps
            except FAILURES as exc:
                terminated = True
                info["reason"] = f"{type(exc).__name__}: {exc}"
                Q, power = Q[:k], power[:k]
                break
            power[k] = self.pump.sim.power
        Qm = float(np.mean(Q)) if Q.size else 0.0
        Pm = float(np.mean(power)) if power.size else 0.0
        self._last_Q = Qm
        flux_term, power_term = reward_terms(Qm, Pm, self.direction, self.a**3 * self.omega,
                                             self.control_interval / self.period,
                                             self.power_cost, self._power_scale)
        reward = flux_term - power_term
        if terminated and not np.isfinite(reward):
            reward = 0.0
        # the same keys and shapes on every step (vector envs stack them): Q has one entry per
        # fluid step of the interval, NaN after a failure
        Q_all = np.full(self.n_sub, np.nan)
        Q_all[:Q.size] = Q
        info.setdefault("reason", "")
        info.update({"t": self.pump.t, "Q": Q_all, "power": Pm, "flux_term": flux_term,
                     "power_term": power_term, "positions": self.pump.particles.Y.copy(),
                     "clipped_actions": self.clipped_actions, "substeps": substeps})
        return self._obs(), float(reward), terminated, False, info

    # -- snapshots --------------------------------------------------------------------------
    STATE_KEYS = ("config", "pump", "last_Q", "clipped", "np_random")

    def config_record(self) -> dict:
        """What a snapshot must match to be restored in this env: the pump's configuration
        record (``Pump.config_record``: class, every configuration field, mesh, particle
        count, time step) and the control interval."""
        return {**self.pump.config_record(), "n_sub": int(self.n_sub),
                "control_interval": float(self.control_interval)}

    def get_state(self) -> dict:
        """A snapshot from which ``set_state`` continues identically (the pump's fluid,
        particles and drive, and the random generator), with the configuration it belongs
        to."""
        return copy.deepcopy({"config": self.config_record(), "pump": self.pump.get_state(),
                              "last_Q": self._last_Q, "clipped": self.clipped_actions,
                              "np_random": self.np_random.bit_generator.state})

    def set_state(self, state: dict) -> None:
        """Continue from a ``get_state`` snapshot of an env of the same configuration. The
        snapshot is checked first (ValueError naming the first difference for a snapshot of
        another configuration, or what is missing or malformed); nothing changes unless it
        passes."""
        check_keys(state, self.STATE_KEYS, "PumpEnv")
        diff = first_difference(self.config_record(), plain(state["config"]), "config")
        if diff is not None:
            raise foreign_snapshot(diff, "env")
        self.pump.check_state(state["pump"])
        s = copy.deepcopy(state)
        probe = copy.deepcopy(self.np_random.bit_generator)
        try:
            probe.state = s["np_random"]
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(f"snapshot: np_random is not the state of a "
                             f"{type(probe).__name__} generator ({exc})") from None
        try:
            last_Q, clipped = float(s["last_Q"]), int(s["clipped"])
        except (TypeError, ValueError):
            raise ValueError(f"snapshot: last_Q={s['last_Q']!r} and clipped={s['clipped']!r} "
                             "must be a number and an integer") from None
        self.pump.set_state(s["pump"])
        self._last_Q, self.clipped_actions = last_Q, clipped
        self.np_random.bit_generator.state = s["np_random"]

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .render import render_pump

        return render_pump(self.pump)

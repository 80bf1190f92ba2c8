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

from .pumps import Pump

FAILURES = (CFLError, SimulationBlowUpError, ParticleError, StokesConvergenceError,
            FloatingPointError)
CONTROL_INTERVALS_PER_PERIOD = 16  # default control interval T/16
START_JITTER = 0.02  # um: half-width of the uniform x2 perturbation of the start positions


class PumpEnv(gym.Env):
    """A Gymnasium env over a ``Pump``. Subclasses pass the pump and its action count and
    define ``_apply_action`` (how a normalized action drives the pump) and
    ``reference_positions`` (what the observed particle offsets are measured from)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, pump: Pump, n_actions: int, power_scale: float,
                 control_interval: float | None = None, direction: int = -1,
                 power_cost: float = 0.0, start_jitter: float = START_JITTER,
                 render_mode: str | None = None) -> None:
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
        """
        if direction not in (-1, 1):
            raise ValueError(f"direction={direction!r}: must be -1 (toward -x1) or +1")
        if not (np.isfinite(power_cost) and power_cost >= 0):
            raise ValueError(f"power_cost={power_cost!r}: must be >= 0")
        if not (np.isfinite(start_jitter) and start_jitter >= 0):
            raise ValueError(f"start_jitter={start_jitter!r}: must be >= 0 (um)")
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

    def _obs(self) -> np.ndarray:
        p = self.pump.particles
        rel = (p.Y - self.reference_positions()) / self.a
        vel = self.pump.sim.V / (self.a * self.omega)
        ph = self.omega * self.pump.t
        obs = np.concatenate([rel.ravel(), vel.ravel(), [np.sin(ph), np.cos(ph),
                                                        self._last_Q / (self.a**3 * self.omega)]])
        return np.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64).reshape(self.action_space.shape)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {a}: NaN or infinite values are not allowed (range "
                             "[-1, 1])")
        clipped = np.clip(a, -1.0, 1.0)
        if np.any(clipped != a):
            self.clipped_actions += 1
        return clipped

    # -- Gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pump.reset()
        p = self.pump.particles
        jitter = self.np_random.uniform(-self.start_jitter, self.start_jitter, size=(p.n,))
        p.Y[:, 1] += jitter  # small seeded perturbation of the start
        p.stations[:, 1] = p.Y[:, 1]
        self.clipped_actions = 0
        self._last_Q = 0.0
        return self._obs(), {"t": self.pump.t, "positions": p.Y.copy()}

    def step(self, action):
        act = self._check_action(action)
        self._apply_action(act)
        Q = np.empty(self.n_sub)
        power = np.empty(self.n_sub)
        info: dict = {}
        terminated = False
        for k in range(self.n_sub):
            try:
                Q[k] = self.pump.advance(1)[0]
            except FAILURES as exc:
                terminated = True
                info["reason"] = f"{type(exc).__name__}: {exc}"
                Q, power = Q[:k], power[:k]
                break
            power[k] = self.pump.sim.power
        Qm = float(np.mean(Q)) if Q.size else 0.0
        Pm = float(np.mean(power)) if power.size else 0.0
        self._last_Q = Qm
        frac = self.control_interval / self.period
        flux_term = self.direction * Qm / (self.a**3 * self.omega) * frac
        power_term = self.power_cost * Pm / self._power_scale * frac
        reward = flux_term - power_term
        if terminated and not np.isfinite(reward):
            reward = 0.0
        info.update({"t": self.pump.t, "Q": Q.copy(), "power": Pm, "flux_term": flux_term,
                     "power_term": power_term, "positions": self.pump.particles.Y.copy(),
                     "clipped_actions": self.clipped_actions})
        return self._obs(), float(reward), terminated, False, info

    # -- snapshots --------------------------------------------------------------------------
    def get_state(self) -> dict:
        """A snapshot from which ``set_state`` continues identically (the pump's fluid,
        particles and drive, and the random generator)."""
        return copy.deepcopy({"pump": self.pump.get_state(), "last_Q": self._last_Q,
                              "clipped": self.clipped_actions,
                              "np_random": self.np_random.bit_generator.state})

    def set_state(self, state: dict) -> None:
        """Continue from a ``get_state`` snapshot."""
        s = copy.deepcopy(state)
        self.pump.set_state(s["pump"])
        self._last_Q, self.clipped_actions = s["last_Q"], s["clipped"]
        self.np_random.bit_generator.state = s["np_random"]

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .render import render_pump

        return render_pump(self.pump)

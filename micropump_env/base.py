"""What the pump environments share: the control loop over the FCM pump, observation,
reward, termination on blow-up or violated constraints, state snapshots, rendering."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from solvers.navier_stokes import CFLError, SimulationBlowUpError
from solvers.particles import ParticleError
from solvers.stokes import StokesConvergenceError

FAILURES = (CFLError, SimulationBlowUpError, ParticleError, StokesConvergenceError,
            FloatingPointError)


class PumpEnv(gym.Env):
    """Base class; subclasses build ``self.pump`` and define ``_apply_action`` and
    ``_stations``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def _setup(self, n_act: int, n_particles: int, control_interval: float | None,
               direction: int, power_cost: float, render_mode: str | None) -> None:
        if direction not in (-1, 1):
            raise ValueError(f"direction={direction!r}: must be -1 (toward -x1) or +1")
        if not (np.isfinite(power_cost) and power_cost >= 0):
            raise ValueError(f"power_cost={power_cost!r}: must be >= 0")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: must be None or 'rgb_array'")
        self.render_mode = render_mode
        self.direction = int(direction)
        self.power_cost = float(power_cost)
        T = self.period
        interval = T / 16 if control_interval is None else float(control_interval)
        n_sub = int(round(interval / self.pump.dt))
        if n_sub < 1 or abs(n_sub * self.pump.dt - interval) > 1e-9 * max(interval, 1):
            raise ValueError(f"control_interval={interval!r}: must be a positive multiple of "
                             f"the fluid time step {self.pump.dt:.6g} s")
        self.n_sub = n_sub
        self.control_interval = n_sub * self.pump.dt
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        n_obs = 6 * n_particles + 3
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
        self.clipped_actions = 0
        self._last_Q = 0.0
        self._pump_state0 = None

    # -- helpers ----------------------------------------------------------------------------
    @property
    def a(self) -> float:
        return self.pump.cfg.a

    def _obs(self) -> np.ndarray:
        p = self.pump.particles
        rel = (p.Y - self._stations()) / self.a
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
        jitter = self.np_random.uniform(-0.02, 0.02, size=(self.pump.particles.n,))
        self.pump.particles.Y[:, 1] += jitter  # small seeded perturbation of the start
        self.pump.particles.stations[:, 1] = self.pump.particles.Y[:, 1]
        self.clipped_actions = 0
        self._last_Q = 0.0
        return self._obs(), {"t": self.pump.t, "positions": self.pump.particles.Y.copy()}

    def step(self, action):
        act = self._check_action(action)
        self._apply_action(act)
        Q = np.empty(self.n_sub)
        power = np.empty(self.n_sub)
        info: dict = {}
        terminated = False
        for k in range(self.n_sub):
            try:
                self.pump.advance(1)
            except FAILURES as exc:
                terminated = True
                info["reason"] = f"{type(exc).__name__}: {exc}"
                Q, power = Q[:k], power[:k]
                break
            Q[k] = self.pump.Q_hist[-1]  # the flux advance() just recorded
            power[k] = self.pump.sim.power
        Qm = float(np.mean(Q)) if Q.size else 0.0
        Pm = float(np.mean(power)) if power.size else 0.0
        self._last_Q = Qm
        frac = self.control_interval / self.period
        reward = self.direction * Qm / (self.a**3 * self.omega) * frac
        reward -= self.power_cost * Pm / self._power_scale * frac
        if terminated:
            reward = 0.0 if not np.isfinite(reward) else reward
        info.update({"t": self.pump.t, "Q": Q.copy(), "power": Pm,
                     "positions": self.pump.particles.Y.copy(),
                     "clipped_actions": self.clipped_actions})
        return self._obs(), float(reward), terminated, False, info

    # -- snapshots --------------------------------------------------------------------------
    def get_state(self) -> dict:
        """A snapshot from which ``set_state`` continues identically (fluid, particles, drive
        and the random generator)."""
        sim = self.pump.sim
        p = sim.p
        return copy.deepcopy({
            "fluid": sim.ns.get_state(), "Y": p.Y, "F_restore": p.F_restore,
            "T_restore": p.T_restore, "stations": p.stations, "V": sim.V, "Omega": sim.Omega,
            "E": sim.E, "S": sim.S, "V_prev": sim._V_prev, "last_Q": self._last_Q,
            "clipped": self.clipped_actions, "pump": self._pump_extra(),
            "np_random": self.np_random.bit_generator.state})

    def set_state(self, state: dict) -> None:
        s = copy.deepcopy(state)
        sim = self.pump.sim
        sim.ns.restore(s["fluid"])
        p = sim.p
        p.Y[...] = s["Y"]
        p.F_restore[...] = s["F_restore"]
        p.T_restore[...] = s["T_restore"]
        p.stations[...] = s["stations"]
        sim.V, sim.Omega, sim.E, sim.S, sim._V_prev = s["V"], s["Omega"], s["E"], s["S"], s[
            "V_prev"]
        sim._wall_cache = None
        self._last_Q, self.clipped_actions = s["last_Q"], s["clipped"]
        self._set_pump_extra(s["pump"])
        self.np_random.bit_generator.state = s["np_random"]

    def _pump_extra(self) -> dict:
        return {}

    def _set_pump_extra(self, extra: dict) -> None:
        pass

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .render import render_pump

        return render_pump(self.pump)

"""Native vector environments: ``gym.make_vec("PeristalticPump-v0", num_envs=B)`` and
``gym.make_vec("GearPump-v0", num_envs=B)`` step B pumps of one configuration in lockstep
(``micropump_env.pumps.batch``), one batched fluid and particle step for all of them, instead
of B environments one after another.

Sub-environment i is the single environment with the same arguments, reset with seed s + i
(``reset(seed=s)``): the same actions give the same observations, rewards and fluxes (to
round-off; ``threads`` parts of the batch step in parallel, with the same results).
Gymnasium 1.x conventions: batched spaces, ``autoreset_mode`` in the metadata
(next-step autoreset by default; same-step on request), infos as arrays with ``_key`` masks and
the same keys and shapes on every step, truncation at ``max_episode_steps``.
``randomize=`` (``micropump_env.randomize``): each sub-environment draws its episode's start
offsets, trap stiffness and force bound from its own stream, as the single env does.
"""

from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from solvers.sem import DEFAULT_THREADS

from .control import check_actions, observe, reward_terms
from .env import START_JITTER
from .gear import GearPumpEnv
from .peristaltic import PeristalticPumpEnv
from .pumps.batch import BatchGearPump, BatchPeristalticPump, BatchPump
from .randomize import check_randomize, draw

INFO_KEYS = ("t", "Q", "power", "flux_term", "power_term", "positions", "clipped_actions",
             "substeps", "reason")


class PumpVectorEnv(VectorEnv):
    """B pump environments over one ``BatchPump``. Subclasses make the batched pump and the
    single environment that defines the spaces, and map actions to drives."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, single, batch: BatchPump, num_envs: int, max_episode_steps: int | None,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP) -> None:
        mode = AutoresetMode(autoreset_mode)
        if mode == AutoresetMode.DISABLED:
            raise ValueError("autoreset_mode='Disabled' is not supported: use 'NextStep' or "
                             "'SameStep'")
        if max_episode_steps is not None and (int(max_episode_steps) != max_episode_steps
                                              or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps={max_episode_steps!r}: must be an integer >= 1 "
                             "or None")
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.single, self.pump = single, batch
        self.num_envs = int(num_envs)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.single_action_space = single.action_space
        self.single_observation_space = single.observation_space
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.n_sub, self.control_interval = single.n_sub, single.control_interval
        self.omega, self.period, self.a = single.omega, single.period, single.a
        self.direction, self.power_cost = single.direction, single.power_cost
        self.start_jitter, self.warm_start = single.start_jitter, single.warm_start
        self._power_scale = single.power_scale
        B = self.num_envs
        self._rngs = [seeding.np_random(None)[0] for _ in range(B)]
        if batch.ns.kT:  # each pump's thermal noise comes from its env's stream
            batch.ns.rngs = self._rngs
        self._last_Q = np.zeros(B)
        self._clipped = np.zeros(B, dtype=np.int64)
        self._steps = np.zeros(B, dtype=np.int64)
        self._needs_reset = np.zeros(B, dtype=bool)
        self._reference = np.repeat(single.reference_positions()[None], B, axis=0)

    # -- what subclasses define -------------------------------------------------------------
    def _apply_actions(self, act: np.ndarray) -> None:
        raise NotImplementedError

    def _draw_conditions(self, idx: np.ndarray) -> dict:
        """Arguments of the batched pump's reset of sub-environments ``idx`` for their drawn
        episode conditions (domain randomization; none by default)."""
        return {}

    # -- helpers ----------------------------------------------------------------------------
    def _obs(self) -> np.ndarray:
        return observe(self.pump.sim.Y, self._reference, self.pump.sim.V, self.pump.t,
                       self._last_Q, self.a, self.omega)

    def _reset_envs(self, idx: np.ndarray, start_jitter: float | None = None) -> None:
        """Restart sub-environments ``idx`` from their own random streams."""
        if idx.size == 0:
            return
        half = self.start_jitter if start_jitter is None else start_jitter
        self.pump.reset(idx, **self._draw_conditions(idx))
        if self.warm_start:
            settled = self.single.pump.settled_state()
            for i in idx:
                self.pump.set_from_single(int(i), settled)
        sim = self.pump.sim
        for i in idx:
            jitter = self._rngs[i].uniform(-half, half, size=(sim.n,))
            sim.Y[i, :, 1] += jitter
            sim.stations[i, :, 1] = sim.Y[i, :, 1]
        self._last_Q[idx] = 0.0
        self._clipped[idx] = 0
        self._steps[idx] = 0
        self._needs_reset[idx] = False

    def _empty_info(self) -> dict:
        B, n = self.num_envs, self.pump.sim.n
        return {"t": np.zeros(B), "Q": np.full((B, self.n_sub), np.nan), "power": np.zeros(B),
                "flux_term": np.zeros(B), "power_term": np.zeros(B),
                "positions": np.zeros((B, n, 3)), "clipped_actions": np.zeros(B, np.int64),
                "substeps": np.zeros(B, np.int64), "reason": np.full(B, "", dtype=object)}

    @staticmethod
    def _with_masks(info: dict, masks: dict) -> dict:
        out = dict(info)
        for k in INFO_KEYS:
            out["_" + k] = masks[k]
        return out

    # -- Gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        """Reset every sub-environment (or those of ``options["reset_mask"]``); with ``seed``
        s, sub-environment i is seeded with s + i (or ``seed[i]`` for a list).
        ``options["start_jitter"]``: this reset's jitter half-width (um)."""
        B = self.num_envs
        options = dict(options or {})
        mask = np.asarray(options.pop("reset_mask", np.ones(B, dtype=bool)), dtype=bool)
        if mask.shape != (B,):
            raise ValueError(f"options['reset_mask']: need a boolean array of shape ({B},)")
        half = options.pop("start_jitter", None)
        if half is not None and not (isinstance(half, int | float) and np.isfinite(half)
                                     and half >= 0):
            raise ValueError(f"options['start_jitter']={half!r}: must be a number >= 0 (um)")
        if options:
            raise ValueError(f"reset options {sorted(options)}: not supported (only "
                             "'reset_mask' and 'start_jitter')")
        if seed is not None:
            seeds = [seed + i for i in range(B)] if isinstance(seed, int) else list(seed)
            if len(seeds) != B:
                raise ValueError(f"seed: need {B} seeds, got {len(seeds)}")
            for i in np.nonzero(mask)[0]:
                if seeds[i] is not None:
                    self._rngs[i], _ = seeding.np_random(int(seeds[i]))
        idx = np.nonzero(mask)[0]
        self._reset_envs(idx, half)
        info = self._empty_info()
        info["t"] = self.pump.t.copy()
        info["positions"] = self.pump.sim.Y.copy()
        masks = {k: np.zeros(B, dtype=bool) for k in INFO_KEYS}
        masks["t"] = masks["positions"] = mask.copy()
        return self._obs(), self._with_masks(info, masks)

    def step(self, actions):
        B = self.num_envs
        act, was_clipped = check_actions(actions, (B, *self.single_action_space.shape))
        mode = self.metadata["autoreset_mode"]
        restarting = self._needs_reset.copy() if mode == AutoresetMode.NEXT_STEP else \
            np.zeros(B, dtype=bool)
        self._clipped += was_clipped & ~restarting
        self._apply_actions(act)
        Q, power, failed_at, reasons = self.pump.advance(self.n_sub)
        valid = np.arange(self.n_sub)[None, :] < np.where(failed_at < 0, self.n_sub,
                                                           failed_at)[:, None]
        count = valid.sum(axis=1)
        Qv = np.where(valid, Q.T, np.nan)
        # per env the mean over its valid fluid steps, as the single env takes it
        QT, PT = np.ascontiguousarray(Q.T), np.ascontiguousarray(power.T)
        Qm = np.array([float(np.mean(QT[b, :c])) if c else 0.0 for b, c in enumerate(count)])
        Pm = np.array([float(np.mean(PT[b, :c])) if c else 0.0 for b, c in enumerate(count)])
        terminated = (failed_at >= 0) & ~restarting
        self._last_Q = np.where(restarting, 0.0, Qm)
        flux, pw = reward_terms(Qm, Pm, self.direction, self.a**3 * self.omega,
                                self.control_interval / self.period, self.power_cost,
                                self._power_scale)
        reward = flux - pw
        reward = np.where(terminated & ~np.isfinite(reward), 0.0, reward)
        reward = np.where(restarting, 0.0, reward)
        self._steps += ~restarting
        truncated = (np.zeros(B, dtype=bool) if self.max_episode_steps is None
                     else (self._steps >= self.max_episode_steps) & ~terminated & ~restarting)
        # next-step autoreset: the envs that ended last step return their reset state (the
        # lockstep advance moved them too; that interval is discarded)
        self._reset_envs(np.nonzero(restarting)[0])
        info = self._empty_info()
        info.update({"t": self.pump.t.copy(), "Q": Qv, "power": Pm, "flux_term": flux,
                     "power_term": pw, "positions": self.pump.sim.Y.copy(),
                     "clipped_actions": self._clipped.copy(),
                     "substeps": self.pump.substeps.copy()})
        for b in np.nonzero(terminated)[0]:
            info["reason"][b] = reasons[b] or ""
        stepped = ~restarting
        masks = {k: stepped.copy() for k in INFO_KEYS}
        masks["t"] = masks["positions"] = np.ones(B, dtype=bool)
        masks["reason"] = terminated.copy()
        done = terminated | truncated
        obs = self._obs()
        if mode == AutoresetMode.SAME_STEP and done.any():
            info["final_obs"] = np.where(done[:, None], obs, 0.0).astype(np.float32)
            info["_final_obs"] = done.copy()
            self._reset_envs(np.nonzero(done)[0])
            obs = self._obs()
        else:
            self._needs_reset = done
        return (obs, reward.astype(np.float64), terminated, truncated,
                self._with_masks(info, masks))

    def close_extras(self, **kwargs) -> None:
        pass


class PeristalticPumpVectorEnv(PumpVectorEnv):
    """``PeristalticPump-v0`` x ``num_envs`` on batched pumps (the single env's arguments)."""

    def __init__(self, num_envs: int = 1, case: str = "II", preset: str = "reduced",
                 control_interval: float | None = None, force_bound: float | None = None,
                 direction: int = -1, power_cost: float = 0.0,
                 start_jitter: float = START_JITTER, max_episode_steps: int | None = 64,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 threads: int = DEFAULT_THREADS, warm_start: bool = False,
                 randomize: dict | None = None, **pump) -> None:
        self.randomize = check_randomize(randomize, batched=True)
        single = PeristalticPumpEnv(case=case, preset=preset, control_interval=control_interval,
                                    force_bound=force_bound, direction=direction,
                                    power_cost=power_cost, start_jitter=start_jitter,
                                    warm_start=warm_start, randomize=randomize, **pump)
        batch = BatchPeristalticPump(int(num_envs), single=single.pump, threads=threads)
        self.force_bound = np.full(int(num_envs), single.force_bound)  # (B,)
        self.randomized: dict = {}  # per key the values of every sub-environment's episode
        super().__init__(single, batch, num_envs, max_episode_steps, autoreset_mode)
        batch.drive_override = np.zeros((self.num_envs, batch.cfg.n_particles))

    def _apply_actions(self, act: np.ndarray) -> None:
        self.pump.drive_override = act * self.force_bound[:, None]

    def _draw_conditions(self, idx: np.ndarray) -> dict:
        if not self.randomize:
            return {}
        n, cfg = self.pump.cfg.n_particles, self.pump.cfg
        draws = [draw(self._rngs[int(i)], self.randomize, n) for i in idx]
        for key in self.randomize:
            shape = (self.num_envs, n) if key == "positions" else (self.num_envs,)
            vals = self.randomized.setdefault(key, np.full(shape, np.nan))
            vals[idx] = [d[key] for d in draws]
        fb = np.array([d.get("force_bound", 1.0) for d in draws])
        self.force_bound[idx] = self.single.force_bound * fb
        out: dict = {}
        if "trap_k" in self.randomize:
            out["trap_k"] = cfg.trap_k * np.array([d["trap_k"] for d in draws])
        if "positions" in self.randomize:
            out["Y0"] = np.stack([self.pump.single.initial_positions(d["positions"])
                                  for d in draws])
        return out


class GearPumpVectorEnv(PumpVectorEnv):
    """``GearPump-v0`` x ``num_envs`` on batched pumps (the single env's arguments)."""

    def __init__(self, num_envs: int = 1, preset: str = "reduced",
                 control_interval: float | None = None, direction: int = -1,
                 power_cost: float = 0.0, start_jitter: float = START_JITTER,
                 max_episode_steps: int | None = 64,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 threads: int = DEFAULT_THREADS, warm_start: bool = False,
                 randomize: dict | None = None, **pump) -> None:
        single = GearPumpEnv(preset=preset, control_interval=control_interval,
                             direction=direction, power_cost=power_cost,
                             start_jitter=start_jitter, warm_start=warm_start,
                             randomize=randomize, **pump)
        batch = BatchGearPump(int(num_envs), single=single.pump, threads=threads)
        super().__init__(single, batch, num_envs, max_episode_steps, autoreset_mode)

    def _apply_actions(self, act: np.ndarray) -> None:
        self.pump.spin = act * self.omega


__all__ = ["INFO_KEYS", "GearPumpVectorEnv", "PeristalticPumpVectorEnv", "PumpVectorEnv"]

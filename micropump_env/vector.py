"""Native vector environments: ``gym.make_vec("PeristalticPump-v1", num_envs=B)`` and
``gym.make_vec("GearPump-v1", num_envs=B)`` step B pumps of one configuration in lockstep
(``micropump_env.pumps``: ``BatchPeristalticPump``, ``BatchGearPump``), one batched fluid and
particle step for all of them, instead of B environments one after another.

The vector env and the single env run one control loop (``micropump_env.env.PumpControl``)
over one batched pump, B pumps here and one there. Sub-environment i is the single
environment with the same arguments, reset with seed s + i (``reset(seed=s)``): the same
actions give the same observations, rewards and fluxes (to round-off; ``threads`` parts of
the batch step in parallel, with the same results).
Gymnasium 1.x conventions: batched spaces, ``autoreset_mode`` in the metadata
(next-step autoreset by default; same-step on request), infos as arrays with ``_key`` masks and
the same keys and shapes on every step, truncation at ``max_episode_steps``.
``randomize=`` (``micropump_env.randomize``): each sub-environment draws its episode's start
offsets, trap stiffness and force bound from its own stream, as the single env does.
"""

from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from solvers.backend import to_numpy
from solvers.sem import DEFAULT_THREADS

from .control import control_attributes
from .env import START_JITTER, PumpControl, host_arrays
from .gear import GearControl
from .peristaltic import PeristalticControl
from .pumps import BatchGearPump, BatchPeristalticPump, GearConfig, PeristalticConfig
from .registration import TaskSpec

INFO_KEYS = ("t", "Q", "power", "flux_term", "power_term", "positions", "clipped_actions",
             "substeps", "reason")


@control_attributes
class PumpVectorEnv(VectorEnv):
    """B pump environments over one ``PumpControl`` (``control``, its batched pump ``pump``).
    Subclasses build the control."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}
    spec = TaskSpec()  # gym.make_vec sets it; a deprecated id warns (micropump_env.registration)

    def __init__(self, control: PumpControl, max_episode_steps: int | None,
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
        self.control = control
        self.num_envs = control.B
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.single_action_space = control.action_space
        self.single_observation_space = control.observation_space
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        B = self.num_envs
        self._steps = np.zeros(B, dtype=np.int64)
        self._needs_reset = np.zeros(B, dtype=bool)

    # what the control holds: omega, period, control_interval, n_sub, ... (control_attributes)
    @property
    def pump(self):
        """The batched pump (``BatchPump``)."""
        return self.control.pump

    # -- helpers ----------------------------------------------------------------------------
    def _reset_envs(self, idx: np.ndarray, start_jitter: float | None = None) -> None:
        """Restart sub-environments ``idx`` from their own random streams."""
        self.control.reset(idx, start_jitter)
        self._steps[idx] = 0
        self._needs_reset[idx] = False

    def _empty_info(self) -> dict:
        B, n = self.num_envs, self.pump.sim.n
        return {"t": np.zeros(B), "Q": np.full((B, self.n_sub), np.nan), "power": np.zeros(B),
                "flux_term": np.zeros(B), "power_term": np.zeros(B),
                "positions": np.zeros((B, n, 3)), "clipped_actions": np.zeros(B, np.int64),
                "substeps": np.zeros(B, np.int64), "reason": np.full(B, "", dtype=object)}

    def _add_randomized(self, info: dict, reset: np.ndarray) -> None:
        """With domain randomization, what the episodes of the sub-environments ``reset``
        (B,) drew: ``info["randomized"]`` (per key the values of every sub-environment, as
        the single env's reset info has them for its one) and the mask ``_randomized``."""
        drawn = getattr(self.control, "randomized", None)
        if drawn and reset.any():
            info["randomized"] = {k: np.array(v) for k, v in drawn.items()}
            info["_randomized"] = reset.copy()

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
                    self.control.seed(int(i), int(seeds[i]))
        self._reset_envs(np.nonzero(mask)[0], half)
        info = self._empty_info()
        info["t"] = self.pump.t.copy()
        info["positions"] = np.array(to_numpy(self.pump.state.Y))
        masks = {k: np.zeros(B, dtype=bool) for k in INFO_KEYS}
        masks["t"] = masks["positions"] = mask.copy()
        self._add_randomized(info, mask)
        return self.control.observe(), self._with_masks(info, masks)

    def step(self, actions):
        B = self.num_envs
        control = self.control
        act, was_clipped = control.check_actions(actions)
        mode = self.metadata["autoreset_mode"]
        restarting = self._needs_reset.copy() if mode == AutoresetMode.NEXT_STEP else \
            np.zeros(B, dtype=bool)
        control.clipped += was_clipped & ~restarting
        out = host_arrays(control.step(act))
        terminated = out["terminated"] & ~restarting
        control.last_Q[restarting] = 0.0
        reward = np.where(restarting, 0.0, out["reward"])
        self._steps += ~restarting
        truncated = (np.zeros(B, dtype=bool) if self.max_episode_steps is None
                     else (self._steps >= self.max_episode_steps) & ~terminated & ~restarting)
        # next-step autoreset: the envs that ended last step return their reset state (the
        # lockstep advance moved them too; that interval is discarded)
        self._reset_envs(np.nonzero(restarting)[0])
        info = self._empty_info()
        info.update({"t": self.pump.t.copy(), "Q": out["Q"], "power": out["power"],
                     "flux_term": out["flux_term"], "power_term": out["power_term"],
                     "positions": np.array(to_numpy(self.pump.state.Y)),
                     "clipped_actions": control.clipped.copy(), "substeps": out["substeps"]})
        for b in np.nonzero(terminated)[0]:
            exc = out["failures"][b]
            info["reason"][b] = f"{type(exc).__name__}: {exc}"
        stepped = ~restarting
        masks = {k: stepped.copy() for k in INFO_KEYS}
        masks["t"] = masks["positions"] = np.ones(B, dtype=bool)
        masks["reason"] = terminated.copy()
        done = terminated | truncated
        obs = control.observe()
        if mode == AutoresetMode.SAME_STEP and done.any():
            info["final_obs"] = np.where(done[:, None], obs, 0.0).astype(np.float32)
            info["_final_obs"] = done.copy()
            self._reset_envs(np.nonzero(done)[0])
            self._add_randomized(info, done)
            obs = control.observe()
        else:
            self._needs_reset = done
            self._add_randomized(info, restarting)
        return (obs, reward.astype(np.float64), terminated, truncated,
                self._with_masks(info, masks))

    def close_extras(self, **kwargs) -> None:
        pass


class PeristalticPumpVectorEnv(PumpVectorEnv):
    """``PeristalticPump-v1`` x ``num_envs`` on batched pumps (the single env's arguments)."""

    def __init__(self, num_envs: int = 1, case: str = "II", preset: str = "reduced",
                 control_interval: float | None = None, force_bound: float | None = None,
                 direction: int = -1, power_cost: float = 0.0,
                 start_jitter: float = START_JITTER, max_episode_steps: int | None = 64,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 threads: int = DEFAULT_THREADS, warm_start: bool = False,
                 randomize: dict | None = None, backend: str = "numpy",
                 device: str | None = None, dtype: str = "float64", **pump) -> None:
        batch = BatchPeristalticPump(check_num_envs(num_envs),
                                     PeristalticConfig(case=case, preset=preset, **pump),
                                     threads=threads, backend=backend, device=device,
                                     dtype=dtype)
        control = PeristalticControl(batch, force_bound, control_interval, direction,
                                     power_cost, start_jitter, warm_start, randomize)
        super().__init__(control, max_episode_steps, autoreset_mode)
        self.randomize = control.randomize

    @property
    def force_bound(self) -> np.ndarray:
        """The force of action 1 in each sub-environment's episode (B,; um^4/s^2)."""
        return self.control.force_bound

    @property
    def randomized(self) -> dict:
        """Per key the drawn values of every sub-environment's episode."""
        return self.control.randomized


class GearPumpVectorEnv(PumpVectorEnv):
    """``GearPump-v1`` x ``num_envs`` on batched pumps (the single env's arguments)."""

    def __init__(self, num_envs: int = 1, preset: str = "reduced",
                 control_interval: float | None = None, direction: int = -1,
                 power_cost: float = 0.0, start_jitter: float = START_JITTER,
                 max_episode_steps: int | None = 64,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 threads: int = DEFAULT_THREADS, warm_start: bool = False,
                 randomize: dict | None = None, backend: str = "numpy",
                 device: str | None = None, dtype: str = "float64", **pump) -> None:
        batch = BatchGearPump(check_num_envs(num_envs), GearConfig(preset=preset, **pump),
                              threads=threads, backend=backend, device=device, dtype=dtype)
        control = GearControl(batch, control_interval, direction, power_cost, start_jitter,
                              warm_start, randomize)
        super().__init__(control, max_episode_steps, autoreset_mode)


def check_num_envs(num_envs) -> int:
    """``num_envs`` as an int, or ValueError unless it is an integer >= 1."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
        raise ValueError(f"num_envs={num_envs!r}: must be an integer >= 1 (sub-environments)")
    return int(num_envs)


__all__ = ["INFO_KEYS", "GearPumpVectorEnv", "PeristalticPumpVectorEnv", "PumpVectorEnv",
           "check_num_envs"]

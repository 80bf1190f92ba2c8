"""stable-baselines3 over the native batched vector environments: ``BatchedVecEnv`` adapts a
Gymnasium ``VectorEnv`` (same-step autoreset) to SB3's ``VecEnv`` interface, which SB3's
algorithms, ``VecNormalize`` and ``VecMonitor`` take (SB3 does not take Gymnasium vector envs).
Needs the ``rl`` extra."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from .evaluators import check_env_id

__all__ = ["BatchedVecEnv", "make_batched_vec_env"]


class BatchedVecEnv(VecEnv):
    """SB3 ``VecEnv`` over a Gymnasium vector env in same-step autoreset mode: a finished
    episode's last observation goes to ``infos[i]["terminal_observation"]`` and the returned
    observation is the new episode's first, ``infos[i]["TimeLimit.truncated"]`` marks the
    horizon, as SB3's own vec envs do."""

    def __init__(self, venv: gym.vector.VectorEnv) -> None:
        if venv.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError("BatchedVecEnv needs a vector env with autoreset_mode='SameStep' "
                             "(make it with gym.make_vec(..., autoreset_mode='SameStep'))")
        self.venv = venv
        self.render_mode = None
        super().__init__(venv.num_envs, venv.single_observation_space,
                         venv.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self):
        seed = None if all(s is None for s in self._seeds) else list(self._seeds)
        obs, info = self.venv.reset(seed=seed)
        self.reset_infos = [self._info_at(info, i) for i in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape(
            self.num_envs, *self.action_space.shape)

    def step_wait(self):
        obs, rew, term, trunc, info = self.venv.step(self._actions)
        dones = term | trunc
        infos = []
        for i in range(self.num_envs):
            d = self._info_at(info, i)
            d["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            if dones[i]:
                d["terminal_observation"] = info["final_obs"][i]
            infos.append(d)
        return obs, rew.astype(np.float32), dones, infos

    @classmethod
    def _info_at(cls, info: dict, i: int) -> dict:
        """Sub-environment i's entries of a vector info (those its mask marks valid); a
        nested info (``info["randomized"]``: per key the draws of every sub-environment) is
        taken apart the same way, as Gymnasium's vector envs build it."""
        out = {}
        for k, v in info.items():
            mask = info.get("_" + k)
            if not k.startswith("_") and k != "final_obs" and (mask is None or mask[i]):
                out[k] = cls._info_at(v, i) if isinstance(v, dict) else v[i]
        return out

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        if attr_name == "render_mode":
            return [None] * len(self._indices(indices))
        value = getattr(self.venv.unwrapped, attr_name)
        return [value] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise AttributeError(f"set_attr({attr_name!r}): the batched pumps share their "
                             "attributes; make a new environment instead")

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
        raise AttributeError(f"env_method({method_name!r}): not available on the batched "
                             "vector environment")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else list(indices)


def make_batched_vec_env(env_id: str, n_envs: int, seed: int = 0,
                         env_kwargs: dict | None = None, residual: dict | None = None
                         ) -> VecEnv:
    """``n_envs`` batched pumps of ``env_id`` for stable-baselines3, with episode statistics
    (``VecMonitor``); env i is seeded with seed + i at the first reset. ``residual``: a
    ``agents.residual.drive_spec`` record; the actions are then corrections to that drive."""
    from stable_baselines3.common.vec_env import VecMonitor

    import micropump_env  # noqa: F401

    check_env_id(env_id)
    venv = gym.make_vec(env_id, num_envs=int(n_envs), autoreset_mode="SameStep",
                        **(env_kwargs or {}))
    if residual is not None:
        from .residual import ResidualDriveVector

        venv = ResidualDriveVector(venv, residual)
    vec = BatchedVecEnv(venv)
    vec.seed(seed)
    return VecMonitor(vec)

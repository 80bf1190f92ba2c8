"""Residual policies over an open-loop drive (residual reinforcement learning: Johannink et al.
2019, Silver et al. 2018): the env's action becomes a correction to a fixed drive,

    a_total(t) = clip(a_drive(omega t_mid) + scale * a_policy, -1, 1),

with a_drive a CMA-ES drive (``agents.waveforms``) evaluated at the control interval's
mid-phase (as ``OpenLoopPolicy`` plays it) and the total clipped to the env's force bound. A
policy that outputs zero plays the open-loop drive exactly; what it learns is feedback on the
particles and the flux. ``ResidualDrive`` wraps one env, ``ResidualDriveVector`` a
Gymnasium vector env (the batched pumps), both reading the drive time from the pumps.
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np

from .waveforms import SPACES, FourierDrive, WaveDrive

__all__ = ["DEFAULT_RESIDUAL_SCALE", "ResidualDrive", "ResidualDriveVector", "check_scale",
           "drive_from_spec", "drive_spec"]

DEFAULT_RESIDUAL_SCALE = 1.0  # policy action 1 = a change of the full force bound


def check_scale(scale) -> float:
    if isinstance(scale, bool) or not np.isfinite(scale) or not 0 < scale <= 2:
        raise ValueError(f"residual scale={scale!r}: must be in (0, 2] (units of the force "
                         "bound)")
    return float(scale)


def drive_spec(path: str, env_id: str, env_kwargs: dict | None = None, K: int | None = None,
               space: str | None = None, scale: float = DEFAULT_RESIDUAL_SCALE) -> dict:
    """The record of a residual drive (stored in a training's meta.json, so that the model
    folder is complete without the file): the parameters of the CMA-ES ``best.json`` at
    ``path`` in its drive space for ``env_id`` (the one it records, else K = 3 wave;
    ``space``/``K`` override it), and the residual ``scale``."""
    from .cmaes import load_drive

    if space is not None and space not in SPACES:
        raise ValueError(f"space={space!r}: must be one of {SPACES}")
    drive, x = load_drive(path, env_id, env_kwargs, K=K, space=space, option="residual")
    space = "wave" if isinstance(drive, WaveDrive) else "fourier"
    K = drive.K
    return {"path": path, "space": space, "K": int(K), "n": int(drive.n),
            "x": [float(v) for v in x], "scale": check_scale(scale)}


def drive_from_spec(spec: dict, action_shape: tuple | None = None
                    ) -> tuple[FourierDrive | WaveDrive, np.ndarray, float]:
    """(drive, parameters, scale) of a ``drive_spec`` record; with ``action_shape`` (an env's
    single action shape) the drive's channel count is checked against it."""
    try:
        space, K, n = spec["space"], int(spec["K"]), int(spec["n"])
        x = np.asarray(spec["x"], dtype=float)
        scale = check_scale(float(spec["scale"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"residual drive record {json.dumps(spec)[:200]}: malformed "
                         f"({type(exc).__name__}: {exc})") from None
    if space not in SPACES:
        raise ValueError(f"residual drive record: space {space!r} not one of {SPACES}")
    drive = WaveDrive(n=n, K=K) if space == "wave" else FourierDrive(n=n, K=K, dc=False)
    if x.shape != (drive.dim,):
        raise ValueError(f"residual drive record: {x.size} parameters, the {space} space with "
                         f"K={K} has {drive.dim}")
    if action_shape is not None and tuple(action_shape) != (drive.n,):
        raise ValueError(f"residual drive of {drive.n} channels for an env with "
                         f"actions of shape {tuple(action_shape)}")
    return drive, x, scale


def _total(drive, x: np.ndarray, scale: float, tau: np.ndarray, act: np.ndarray) -> np.ndarray:
    base = drive.actions(x, np.atleast_1d(tau))
    return np.clip(base + scale * np.asarray(act, dtype=float), -1.0, 1.0).astype(np.float32)


def _check_policy_action(act, shape) -> np.ndarray:
    from micropump_env.control import check_actions

    return check_actions(act, shape)[0]


class ResidualDrive(gym.Wrapper):
    """One env whose action is a correction to an open-loop drive (see the module)."""

    def __init__(self, env: gym.Env, spec: dict) -> None:
        super().__init__(env)
        self.drive, self.x, self.scale = drive_from_spec(spec, env.action_space.shape)

    def _tau(self) -> np.ndarray:
        """The drive phase at the middle of the coming control interval (1,)."""
        base = self.env.unwrapped
        return np.array([base.omega * (base.pump.t + 0.5 * base.control_interval)])

    def base_action(self) -> np.ndarray:
        """The open-loop drive's action for the coming control interval."""
        return self.drive.actions(self.x, self._tau())[0]

    def step(self, action):
        act = _check_policy_action(action, self.action_space.shape)
        return self.env.step(_total(self.drive, self.x, self.scale, self._tau(), act)[0])


class ResidualDriveVector(gym.vector.VectorWrapper):
    """A vector env of the pumps whose actions are corrections to an open-loop drive; each
    sub-environment's drive phase is its own pump's time."""

    def __init__(self, env: gym.vector.VectorEnv, spec: dict) -> None:
        super().__init__(env)
        self.drive, self.x, self.scale = drive_from_spec(spec, env.single_action_space.shape)

    def step(self, actions):
        act = _check_policy_action(actions, self.action_space.shape)
        base = self.env.unwrapped
        tau = base.omega * (np.asarray(base.pump.t, dtype=float) + 0.5 * base.control_interval)
        return self.env.step(_total(self.drive, self.x, self.scale, tau, act))

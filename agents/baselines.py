"""Baseline policies: the paper's drives."""

from __future__ import annotations

import numpy as np

__all__ = ["COUNTER_ROTATION", "CounterRotation", "SinusoidalWave", "baseline_policy", "rollout"]


class SinusoidalWave:
    """The paper's travelling wave (eq. 11): F2_i = -P sin(omega t + phi_i), phi_i = (i-1) pi/2,
    as normalized actions of ``PeristalticPump-v1`` (P = the env's force bound by default).
    The force is evaluated at the middle of each control interval."""

    def __init__(self, env, amplitude: float = 1.0, phases: np.ndarray | None = None) -> None:
        base = env.unwrapped
        self.omega = base.omega
        self.dt = base.control_interval
        n = base.action_space.shape[0]
        self.phases = (np.arange(n) * np.pi / 2 if phases is None
                       else np.asarray(phases, dtype=float))
        self.amplitude = float(amplitude)
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def __call__(self, obs=None) -> np.ndarray:
        t = (self.k + 0.5) * self.dt
        self.k += 1
        return (-self.amplitude * np.sin(self.omega * t + self.phases)).astype(np.float32)


COUNTER_ROTATION = (1.0, -1.0)  # the gear pump's baseline action: spins of +-omega


class CounterRotation:
    """The gear pump's baseline: the pairs counter-rotate at omega, (+1, -1)."""

    def __init__(self, env=None, spins=COUNTER_ROTATION) -> None:
        self.spins = np.asarray(spins, dtype=np.float32)

    def reset(self) -> None:
        pass

    def __call__(self, obs=None) -> np.ndarray:
        return self.spins.copy()


def baseline_policy(env) -> SinusoidalWave | CounterRotation:
    """The paper's drive for ``env``: the counter-rotation for the gear pump, the travelling
    wave for the peristaltic pump."""
    from micropump_env.gear import GearPumpEnv

    if isinstance(env.unwrapped, GearPumpEnv):
        return CounterRotation(env)
    return SinusoidalWave(env)


def rollout(env, policy, steps: int, seed: int = 0) -> dict:
    """Run ``policy`` for ``steps`` control intervals; returns rewards and the Q samples."""
    obs, _ = env.reset(seed=seed)
    policy.reset()
    rewards, Q = [], []
    for _ in range(int(steps)):
        obs, r, term, trunc, info = env.step(policy(obs))
        rewards.append(r)
        Q.extend(info["Q"][np.isfinite(info["Q"])].tolist())
        if term or trunc:
            break
    return {"rewards": rewards, "Q": Q, "return": float(np.sum(rewards))}

"""What a pump environment observes and rewards, for one environment or a batch: the
observation vector, the reward's flux and power terms, and the action check. Used by the
single environments (``env.py``) and the batched vector environments (``vector.py``), so both
compute the same numbers."""

from __future__ import annotations

import numpy as np

from solvers.backend import namespace

# what an env reads from its control loop (``micropump_env.env.PumpControl``), with its doc
CONTROL_ATTRIBUTES = {
    "omega": "Drive frequency (rad/s).", "period": "Drive period T (s).",
    "control_interval": "Seconds an action is held.",
    "n_sub": "Fluid steps per control interval.", "a": "Particle radius (um).",
    "power_scale": "The unit of the power cost (um^4/s^2 * um/s).",
    "direction": "Pumping direction rewarded: -1 (toward -x1) or +1.",
    "power_cost": "Weight of the mean power in the reward.",
    "start_jitter": "Half-width (um) of the start jitter drawn at every reset.",
    "warm_start": "Whether episodes start from the settled state of the paper's drive."}


def control_attributes(cls: type) -> type:
    """Class decorator: read-only properties ``CONTROL_ATTRIBUTES`` of ``cls``, read from
    ``self.control``."""
    for name, doc in CONTROL_ATTRIBUTES.items():
        setattr(cls, name, property(lambda self, n=name: getattr(self.control, n), doc=doc))
    return cls


def observe(Y, reference, V, t, last_Q, a: float, omega: float):
    """The observation of each pump: particle offsets from ``reference`` / a (Np x 3),
    velocities / (a omega) (Np x 3), sin and cos of the drive phase omega t, and the last
    interval's mean flux / (a^3 omega). Y, reference, V: (..., Np, 3) (um, um/s); t, last_Q:
    (...) (s, um^3/s), all arrays of one backend (numpy, or torch tensors: the result is then
    differentiable in them). Returns (..., 6 Np + 3) in their dtype, non-finite entries as 0."""
    xp = namespace(Y, reference, V, t, last_Q)
    lead = tuple(t.shape)
    rel = (Y - reference) / a
    vel = V / (a * omega)
    ph = omega * t
    extra = xp.stack([xp.sin(ph), xp.cos(ph), last_Q / (a**3 * omega)], axis=-1)
    obs = xp.concat([xp.reshape(rel, (*lead, -1)), xp.reshape(vel, (*lead, -1)), extra],
                    axis=-1)
    # a blown-up pump's state must not reach a policy as NaN (it ends its episode instead)
    return xp.where(xp.isfinite(obs), obs, xp.zeros_like(obs))


def reward_terms(Q_mean: np.ndarray, power_mean: np.ndarray, direction: int, a3omega: float,
                 fraction: float, power_cost: float, power_scale: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(flux term, power term) of the reward: direction x mean Q / (a^3 omega) x fraction, and
    power_cost x mean power / power_scale x fraction (fraction = interval / period)."""
    flux = direction * Q_mean / a3omega * fraction
    power = power_cost * power_mean / power_scale * fraction
    return flux, power


def check_actions(action, shape: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Actions as float64 of exactly ``shape`` (one env: (n,); a batch: (B, n)), clipped to
    [-1, 1], and whether each (env) was clipped. ValueError for another shape (also one of the
    same size, such as (n, 1)), a ragged sequence, a complex or non-numeric type, or NaN or
    infinite values; bool and integer arrays of the right shape are taken as numbers."""
    shape = tuple(shape)
    expect = f"expected real numbers of shape {shape}, one per channel, in [-1, 1]"
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError) as exc:  # ragged sequences
        raise ValueError(f"action {action!r}: not an array ({exc}); {expect}") from None
    if raw.dtype.kind not in "biuf":  # complex, strings, objects, dates
        raise ValueError(f"action {action!r}: dtype {raw.dtype} is not allowed; {expect}")
    if raw.shape != shape:
        raise ValueError(f"action of shape {raw.shape}: {expect}")
    a = raw.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action {a}: NaN or infinite values are not allowed (range [-1, 1])")
    clipped = np.clip(a, -1.0, 1.0)
    was = (clipped != a).reshape(*shape[:-1], -1).any(axis=-1)
    return clipped, was


__all__ = ["CONTROL_ATTRIBUTES", "check_actions", "control_attributes", "observe", "reward_terms"]

"""Open-loop drive waveforms for the pumps: per particle a Fourier series of the drive (K
harmonics), a per-particle phase and a global amplitude, always within the force bound.

Parameters (a flat vector, all in [0, 1] or [-1, 1] so that CMA-ES bounds are simple):
``[g, phi_1..phi_n, (c_i1, s_i1, ..., c_iK, s_iK) for each particle]``: the normalized action
of particle i at phase tau = omega t is

    a_i(tau) = g * w_i(tau + 2 pi phi_i) / max_tau |w_i|,
    w_i(tau) = sum_k c_ik cos k tau + s_ik sin k tau,

so |a_i| <= g <= 1: the force never exceeds the env's bound (the baseline's P). The paper's wave
is g = 1, phi_i = (i-1)/4, s_i1 = -1, all else 0. With ``dc=True`` each channel also has a
constant part d_i in [-1, 1]: a_i = g (d_i + (1 - |d_i|) w_i / max |w_i|), still |a_i| <= g (the
gear pump's baseline is the constant spin d = (+1, -1)).

``WaveDrive`` is the travelling-wave subspace: one waveform shared by all particles, a phase
step between neighbours plus small per-particle phase offsets, and a saturation gain that lets
the drive approach bang-bang while staying within the bound (see its docstring). It has 15
parameters for K = 3 instead of the 43 of the per-particle space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ActionSequence", "FourierDrive", "OpenLoopPolicy", "SPACES", "WaveDrive"]

_TAU = np.linspace(0.0, 2 * np.pi, 256, endpoint=False)


def _check_sizes(n, K) -> None:
    if int(n) != n or n < 1:
        raise ValueError(f"n={n!r}: need at least one drive channel")
    if int(K) != K or K < 1:
        raise ValueError(f"K={K!r}: need at least one harmonic")


def _check_params(x: np.ndarray, dim: int) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != (dim,):
        raise ValueError(f"parameters: expected {dim} values, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("parameters: NaN or infinite values")
    return x


def _peak(coef: np.ndarray) -> float:
    """max over a period of |sum_k c_k cos k tau + s_k sin k tau| for coef (K, 2) (on a
    256-point grid: callers clip to keep |a| <= 1 exactly)."""
    k = np.arange(1, coef.shape[0] + 1)
    return float(np.abs(coef[:, 0] @ np.cos(np.outer(k, _TAU))
                        + coef[:, 1] @ np.sin(np.outer(k, _TAU))).max())


@dataclass(frozen=True)
class FourierDrive:
    """Parameterization of ``n`` drive channels with ``K`` harmonics each."""

    n: int
    K: int = 1
    dc: bool = False

    def __post_init__(self) -> None:
        _check_sizes(self.n, self.K)

    @property
    def dim(self) -> int:
        return 1 + self.n + 2 * self.n * self.K + (self.n if self.dc else 0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        nd = self.n if self.dc else 0
        lo = np.concatenate([[0.0], np.zeros(self.n), -np.ones(2 * self.n * self.K + nd)])
        hi = np.concatenate([[1.0], np.ones(self.n), np.ones(2 * self.n * self.K + nd)])
        return lo, hi

    def stds(self) -> np.ndarray:
        """Typical search step per parameter (pycma's CMA_stds): amplitude 0.1, phases 0.05
        turns, harmonics and constants 0.3."""
        nd = self.n if self.dc else 0
        return np.concatenate([[0.1], np.full(self.n, 0.05), np.full(2 * self.n * self.K + nd,
                                                                      0.3)])

    def baseline(self, phases: np.ndarray | None = None, dc: np.ndarray | None = None
                 ) -> np.ndarray:
        """The paper's sinusoidal travelling wave in these coordinates (with ``dc``: a constant
        drive per channel, e.g. the gear pump's counter-rotation (+1, -1))."""
        ph = np.arange(self.n) / 4.0 if phases is None else np.asarray(phases) / (2 * np.pi)
        c = np.zeros((self.n, self.K, 2))
        c[:, 0, 1] = -1.0
        x = np.concatenate([[1.0], np.mod(ph, 1.0), c.ravel()])
        if self.dc:
            x = np.concatenate([x, np.zeros(self.n) if dc is None else np.asarray(dc, float)])
        return x

    def split(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        x = _check_params(x, self.dim)
        g = float(np.clip(x[0], 0.0, 1.0))
        phi = x[1:1 + self.n]
        coef = x[1 + self.n:1 + self.n + 2 * self.n * self.K].reshape(self.n, self.K, 2)
        return g, phi, coef

    def constants(self, x: np.ndarray) -> np.ndarray:
        if not self.dc:
            return np.zeros(self.n)
        return np.clip(np.asarray(x, dtype=float)[-self.n:], -1.0, 1.0)

    def actions(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Normalized actions (len(tau), n) at drive phases tau = omega t."""
        g, phi, coef = self.split(x)
        d = self.constants(x)
        k = np.arange(1, self.K + 1)
        out = np.empty((np.size(tau), self.n))
        for i in range(self.n):
            peak = _peak(coef[i])
            arg = np.outer(k, np.atleast_1d(tau) + 2 * np.pi * phi[i])
            w = coef[i, :, 0] @ np.cos(arg) + coef[i, :, 1] @ np.sin(arg)
            osc = 0.0 if peak < 1e-12 else np.clip(w / peak, -1.0, 1.0)
            out[:, i] = g * (d[i] + (1 - abs(d[i])) * osc)
        return out


@dataclass(frozen=True)
class WaveDrive:
    """A travelling wave of ``n`` channels: one shared waveform of K harmonics.

    Parameters ``[g, dphi, delta_0..delta_{n-1}, beta, (c_1, s_1, ..., c_K, s_K)]``; channel
    i = 0..n-1 has the phase phi_i = i dphi + delta_i (in turns, 1 = 2 pi) and the action

        a_i(tau) = g * clip(beta * w(tau + 2 pi phi_i) / max_tau |w|, -1, 1),
        w(tau) = sum_k c_k cos k tau + s_k sin k tau,

    so |a_i| <= g <= 1 (the force bound). ``beta`` in [1, 4] saturates the waveform toward a
    square wave (beta = 1: the waveform itself). Bounds: dphi in [-1/2, 1/2] turns (every
    wavelength, both directions), delta_i in [-1/4, 1/4]. The paper's wave: g = 1, dphi = 1/4,
    delta = 0, beta = 1, s_1 = -1.
    """

    n: int
    K: int = 1

    def __post_init__(self) -> None:
        _check_sizes(self.n, self.K)

    @property
    def dim(self) -> int:
        return 3 + self.n + 2 * self.K

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.concatenate([[0.0, -0.5], np.full(self.n, -0.25), [1.0],
                             -np.ones(2 * self.K)])
        hi = np.concatenate([[1.0, 0.5], np.full(self.n, 0.25), [4.0], np.ones(2 * self.K)])
        return lo, hi

    def stds(self) -> np.ndarray:
        """Typical search step per parameter (pycma's CMA_stds): amplitude and phase step 0.1,
        offsets 0.03 turns, saturation 0.8, harmonics 0.3 (one sigma for all would scramble
        the offsets and harmonics; docs/agents.md compares)."""
        return np.concatenate([[0.1, 0.1], np.full(self.n, 0.03), [0.8],
                               np.full(2 * self.K, 0.3)])

    def baseline(self) -> np.ndarray:
        c = np.zeros((self.K, 2))
        c[0, 1] = -1.0
        return np.concatenate([[1.0, 0.25], np.zeros(self.n), [1.0], c.ravel()])

    def phases(self, x: np.ndarray) -> np.ndarray:
        """Per-channel phases phi_i (turns)."""
        x = self._check(x)
        return np.arange(self.n) * x[1] + x[2:2 + self.n]

    def _check(self, x: np.ndarray) -> np.ndarray:
        return _check_params(x, self.dim)

    def actions(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Normalized actions (len(tau), n) at drive phases tau = omega t. A torch ``x``
        gives torch actions, differentiable in x (``agents.gradient_search``)."""
        if not isinstance(x, np.ndarray) and hasattr(x, "requires_grad"):
            return self._actions_torch(x, tau)
        x = self._check(x)
        g = float(np.clip(x[0], 0.0, 1.0))
        beta = float(max(x[2 + self.n], 1.0))
        coef = x[3 + self.n:].reshape(self.K, 2)
        k = np.arange(1, self.K + 1)
        peak = _peak(coef)
        if peak < 1e-12:
            return np.zeros((np.size(tau), self.n))
        arg = k[:, None, None] * (np.atleast_1d(tau)[None, :, None]
                                  + 2 * np.pi * self.phases(x)[None, None, :])
        w = np.einsum("k,ktn->tn", coef[:, 0], np.cos(arg)) + np.einsum(
            "k,ktn->tn", coef[:, 1], np.sin(arg))
        return g * np.clip(beta * w / peak, -1.0, 1.0)

    def _actions_torch(self, x, tau):
        """``actions`` on a torch ``x`` (the same formula; the peak is the maximum over the
        same 256-point grid, differentiable almost everywhere)."""
        import torch

        g = torch.clamp(x[0], 0.0, 1.0)
        beta = torch.clamp(x[2 + self.n], min=1.0)
        coef = x[3 + self.n:].reshape(self.K, 2)
        k = torch.arange(1, self.K + 1, dtype=x.dtype)
        grid = torch.as_tensor(_TAU, dtype=x.dtype)
        peak = (coef[:, 0] @ torch.cos(k[:, None] * grid)
                + coef[:, 1] @ torch.sin(k[:, None] * grid)).abs().max()
        phases = torch.arange(self.n, dtype=x.dtype) * x[1] + x[2:2 + self.n]
        tau = torch.as_tensor(np.atleast_1d(tau), dtype=x.dtype)
        arg = k[:, None, None] * (tau[None, :, None] + 2 * np.pi * phases[None, None, :])
        w = (coef[:, 0, None, None] * torch.cos(arg)).sum(0) + (
            coef[:, 1, None, None] * torch.sin(arg)).sum(0)
        return g * torch.clamp(beta * w / peak, -1.0, 1.0)


SPACES = ("fourier", "wave")


class OpenLoopPolicy:
    """Plays a ``FourierDrive`` or ``WaveDrive`` in an env: the action of each control
    interval is the drive at the interval's mid-phase."""

    def __init__(self, env, drive: FourierDrive | WaveDrive, x: np.ndarray) -> None:
        base = env.unwrapped
        self.omega, self.dt = base.omega, base.control_interval
        self.drive, self.x = drive, np.asarray(x, dtype=float)
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def __call__(self, obs=None) -> np.ndarray:
        tau = self.omega * (self.k + 0.5) * self.dt
        self.k += 1
        return self.drive.actions(self.x, np.array([tau]))[0].astype(np.float32)


class ActionSequence:
    """Plays fixed actions interval by interval, whatever the observation: the ``T x n``
    actions of an open-loop optimum (``agents.open_loop``, its ``actions.json``), action k at
    the k-th control interval after ``reset``. Asking for more than ``T`` intervals is a
    ValueError: the actions say nothing of what comes after them."""

    def __init__(self, actions) -> None:
        a = np.asarray(actions, dtype=float)
        if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
            raise ValueError(f"actions: expected a T x n array (T, n >= 1), got shape "
                             f"{a.shape}")
        if not np.all(np.isfinite(a)) or np.abs(a).max() > 1.0:
            raise ValueError("actions: every value must be finite and in [-1, 1] (the env's "
                             "action box)")
        # float32 as the env's action space (the optimum was confirmed with these values)
        self.actions = a.astype(np.float32)
        self.k = 0

    @classmethod
    def from_file(cls, path: str, n: int | None = None) -> ActionSequence:
        """The actions of the ``actions.json`` at ``path`` (``micropump optimize
        open-loop``), read as data; ``n``: the action dimension they must have."""
        import json

        try:
            with open(path, encoding="utf-8") as f:
                record = json.load(f)
            actions = record["actions"]
        except (OSError, ValueError, TypeError, KeyError) as exc:
            raise ValueError(f"actions file {path!r}: not an actions.json of an open-loop "
                             f"optimum ({type(exc).__name__}: {exc})") from None
        seq = cls(actions)
        if n is not None and seq.actions.shape[1] != n:
            raise ValueError(f"actions file {path!r}: {seq.actions.shape[1]} actions per "
                             f"interval, the env takes {n}")
        return seq

    @property
    def intervals(self) -> int:
        """T, the control intervals the actions cover."""
        return int(self.actions.shape[0])

    def reset(self) -> None:
        self.k = 0

    def __call__(self, obs=None) -> np.ndarray:
        if self.k >= self.intervals:
            raise ValueError(f"actions: interval {self.k + 1} asked of {self.intervals} "
                             "fixed actions (an episode longer than the optimum's)")
        self.k += 1
        return self.actions[self.k - 1]

"""Particle state and the forces in the FCM monopole: external drive forces, the penalty
restoring method of the paper's eqs. 8-9 for held particles, trap springs, and short-range
contact forces between particles and with walls. The laws are evaluated for a whole batch by
``solvers.fcm.coupling.BatchFCMSimulation`` (traps and contacts in the numba kernel
``solvers.fcm.kernels.trap_and_contact_batch``, the penalty of eqs. 8-9 explicit in time);
this module states them and holds their parameters.

Force laws (units: um, s, rho = 1, so forces are um^4/s^2 per unit density):

- contact between particles i, j at centre distance r < r_c = (a_i + a_j)(1 + xi):
  F_ij = F_c ((r_c^2 - r^2) / (r_c^2 - (a_i + a_j)^2))^2 e_ij, pushing them apart
  (Glowinski et al. 2001 / Dance & Maxey 2003 form); defaults xi = 0.1, F_c = 6 pi mu a U_c with
  the contact velocity scale U_c = 10 a omega or 1 um/s.
- contact with a wall at distance d < d_c = a(1 + xi) from the centre: the same law with
  (d_c^2 - d^2) / (d_c^2 - a^2), along the wall normal.
- trap spring toward a station X0 in chosen directions: F = -k (Y - X0) * mask.
- penalty (held particles): dF_R/dt = -k_F V, dT_R/dt = -k_T Omega with k_F = 6 pi mu a / tau_R,
  k_T = 8 pi mu a^3 / tau_R: at convergence V = Omega = 0 and F_R, T_R are minus the
  hydrodynamic force and torque (the paper's restoring force and torque). tau_R sets only the
  convergence speed (paper: c1 lambda1).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ContactLaw", "ParticleError", "Particles"]


class ParticleError(ValueError):
    """Bad particle set-up: overlap, outside the fluid, bad forces."""


@dataclass
class ContactLaw:
    """Short-range repulsion (see module docstring). ``F_c`` in um^4/s^2, ``xi`` the range as
    a fraction of the contact distance."""

    F_c: float = 1.0
    xi: float = 0.1

    def __post_init__(self) -> None:
        if not (np.isfinite(self.F_c) and self.F_c >= 0):
            raise ParticleError(f"contact force F_c={self.F_c!r}: must be a finite number >= 0 "
                                "(um^4/s^2)")
        if not (np.isfinite(self.xi) and self.xi > 0):
            raise ParticleError(f"contact range xi={self.xi!r}: must be a finite number > 0 "
                                "(a fraction of the contact distance)")


@dataclass
class Particles:
    """Positions Y (Np, 3) and radii a (Np,) of the FCM particles, and what acts on them.

    ``held``: particles held fixed by the penalty method (restoring force and torque);
    ``hold_mask`` (Np, 3) restricts the restoring force to chosen directions (a particle held
    in x1 and x3 only moves in x2; its torque is then not restrained unless ``hold_rotation``).
    ``external``: (Np, 3) array or callable ``f(t, Y, V) -> (Np, 3)`` (um^4/s^2).
    ``torque``: (Np, 3) external torques or callable of the same signature.
    ``trap_k``, ``trap_mask``, ``stations``: trap springs toward ``stations``.
    """

    Y: np.ndarray
    a: np.ndarray
    held: np.ndarray | None = None
    external: np.ndarray | Callable | None = None
    torque: np.ndarray | Callable | None = None
    stations: np.ndarray | None = None
    trap_k: np.ndarray | float = 0.0
    trap_mask: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=bool))
    contact: ContactLaw | None = None
    tau_restore: float = 0.5
    hold_mask: np.ndarray | None = None
    bonded: tuple = ()  # pairs (i, j) exempt from contact forces (rigid dimers)
    hold_rotation: np.ndarray | None = None  # (Np,) restoring torque (eq. 9); default: held

    def __post_init__(self) -> None:
        self.Y = np.array(self.Y, dtype=float).reshape(-1, 3)
        n = self.Y.shape[0]
        self.a = np.broadcast_to(np.asarray(self.a, dtype=float), (n,)).copy()
        if not np.all(np.isfinite(self.Y)):
            k = int(np.nonzero(~np.all(np.isfinite(self.Y), axis=1))[0][0])
            raise ParticleError(f"particle {k}: position {self.Y[k]} is not finite")
        if np.any(self.a <= 0) or not np.all(np.isfinite(self.a)):
            k = int(np.nonzero(~(self.a > 0))[0][0])
            raise ParticleError(f"particle {k}: radius a={self.a[k]} must be > 0 (um)")
        self.held = (np.zeros(n, dtype=bool) if self.held is None
                     else np.broadcast_to(np.asarray(self.held, dtype=bool), (n,)).copy())
        if self.hold_mask is None:
            self.hold_mask = np.repeat(self.held[:, None], 3, axis=1)
        else:
            self.hold_mask = np.broadcast_to(np.asarray(self.hold_mask, dtype=bool), (n, 3)).copy()
            self.held = self.held & self.hold_mask.all(axis=1)
        self.stations = self.Y.copy() if self.stations is None else np.array(
            self.stations, dtype=float).reshape(n, 3)
        self.trap_mask = np.broadcast_to(np.asarray(self.trap_mask, dtype=bool), (n, 3)).copy()
        self.trap_k = np.broadcast_to(np.asarray(self.trap_k, dtype=float), (n,)).copy()
        if not (self.tau_restore > 0):
            raise ParticleError(f"tau_restore={self.tau_restore}: must be > 0 (s)")
        self.hold_rotation = (self.held.copy() if self.hold_rotation is None else
                              np.broadcast_to(np.asarray(self.hold_rotation, dtype=bool),
                                              (n,)).copy())
        self.F_restore = np.zeros((n, 3))
        self.T_restore = np.zeros((n, 3))

    @property
    def n(self) -> int:
        return self.Y.shape[0]

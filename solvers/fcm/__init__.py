"""The Force-Coupling Method on the spectral-element mesh (Maxey & Patel 2001; the paper's
eqs. 3-9): Gaussian force monopoles and dipoles spread onto the quadrature points, particle
velocities averaged with the same quadrature.

``envelopes`` (spreading and averaging), ``forces`` (particle state, traps, contact, penalty),
``coupling`` (the two-way coupled step of B simulations in lockstep, and its B = 1 case),
``kernels`` (numba). Units: um, s, rho = 1.
"""

from .coupling import (
    DIPOLES,
    BatchFCMSimulation,
    FCMBatch,
    FCMSimulation,
    FCMState,
    StepTimings,
)
from .envelopes import FCM, SIGMA1_OVER_A, SIGMA2_OVER_A, Envelopes, sigmas, torque_dipole
from .forces import ContactLaw, ParticleError, Particles

__all__ = ["BatchFCMSimulation", "ContactLaw", "DIPOLES", "Envelopes", "FCM", "FCMBatch",
           "FCMSimulation", "FCMState", "ParticleError", "Particles", "SIGMA1_OVER_A",
           "SIGMA2_OVER_A", "StepTimings", "sigmas", "torque_dipole"]

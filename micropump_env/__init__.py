"""micropump-env: Gymnasium environments over colloidal micro-pump simulations.

Importing the package registers ``PeristalticPump-v1`` and ``GearPump-v1`` (64 control
intervals = 4 drive periods per episode), each with a native batched vector environment
(``gym.make_vec(id, num_envs=B)``: B pumps stepped in lockstep, ``micropump_env.vector``), and
the variants of the peristaltic pump on the difficulty ladder (``VARIANTS``: the paper's
other cases, thermal noise, randomized conditions; docs/envs/). The deprecated ids
(``PeristalticPump-v0``, ``GearPump-v0``, ``PeristalticPumpCaseIV-v0``) stay registered and
warn when made (``micropump_env.registration``: the version history of every id)::

    import gymnasium as gym
    import micropump_env  # noqa: F401
    env = gym.make("PeristalticPump-v1", case="II")

``run_provenance`` is what a run records of the code and the environment it ran on.
"""

from .provenance import PACKAGE_VERSION, run_provenance
from .registration import (
    BASE_ID,
    DEPRECATED,
    GEAR_ID,
    MAX_EPISODE_STEPS,
    PECLET_THERMAL,
    RANDOMIZED,
    VARIANTS,
    DeprecatedTaskWarning,
    register_envs,
)

__version__ = PACKAGE_VERSION

register_envs()

__all__ = ["BASE_ID", "DEPRECATED", "GEAR_ID", "MAX_EPISODE_STEPS", "PECLET_THERMAL",
           "RANDOMIZED", "VARIANTS", "DeprecatedTaskWarning", "__version__", "run_provenance"]

"""micropump-env: Gymnasium environments over colloidal micro-pump simulations.

Importing the package registers ``PeristalticPump-v0`` and ``GearPump-v0`` (64 control
intervals = 4 drive periods per episode), each with a native batched vector environment
(``gym.make_vec(id, num_envs=B)``: B pumps stepped in lockstep, ``micropump_env.vector``)::

    import gymnasium as gym
    import micropump_env  # noqa: F401
    env = gym.make("PeristalticPump-v0", case="II")
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

MAX_EPISODE_STEPS = 64  # control intervals per episode: 4 drive periods at T/16

# the defaults every env takes, shown in gym.spec(id).kwargs (any pump configuration field
# may be added: case, nu, omega, kT, peclet, ...)
_COMMON = {"preset": "reduced", "control_interval": None, "direction": -1, "power_cost": 0.0,
           "start_jitter": 0.02, "warm_start": False, "randomize": None}
for _id, _entry, _vector, _kwargs in (
        ("PeristalticPump-v0", "micropump_env.peristaltic:PeristalticPumpEnv",
         "micropump_env.vector:PeristalticPumpVectorEnv",
         {"case": "II", **_COMMON, "force_bound": None}),
        ("GearPump-v0", "micropump_env.gear:GearPumpEnv",
         "micropump_env.vector:GearPumpVectorEnv", dict(_COMMON))):
    if _id not in registry:
        register(id=_id, entry_point=_entry, vector_entry_point=_vector,
                 max_episode_steps=MAX_EPISODE_STEPS, kwargs=_kwargs)

__all__ = ["MAX_EPISODE_STEPS", "__version__"]

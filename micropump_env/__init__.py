"""micropump-env: Gymnasium environments over colloidal micro-pump simulations.

Importing the package registers ``PeristalticPump-v0`` and ``GearPump-v0`` (64 control
intervals = 4 drive periods per episode)::

    import gymnasium as gym
    import micropump_env  # noqa: F401
    env = gym.make("PeristalticPump-v0", case="II")
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

for _id, _entry in (("PeristalticPump-v0", "micropump_env.peristaltic:PeristalticPumpEnv"),
                    ("GearPump-v0", "micropump_env.gear:GearPumpEnv")):
    if _id not in registry:
        register(id=_id, entry_point=_entry, max_episode_steps=64)

__all__ = ["__version__"]

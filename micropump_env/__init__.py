"""micropump-env: Gymnasium environments over colloidal micro-pump simulations.

Importing the package registers ``PeristalticPump-v0`` and ``GearPump-v0`` (64 control
intervals = 4 drive periods per episode), each with a native batched vector environment
(``gym.make_vec(id, num_envs=B)``: B pumps stepped in lockstep, ``micropump_env.vector``), and
the variants of the peristaltic pump on the difficulty ladder (``VARIANTS``: the paper's
other cases, thermal noise, randomized conditions; docs/envs/)::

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
_PERISTALTIC = {"case": "II", **_COMMON, "force_bound": None}

# The randomized conditions of the leaderboard's tasks (docs/leaderboard.md): per episode x2
# start offsets within +-0.5 um, the trap stiffness times 0.5-2 and the force bound times
# 0.7-1.3 (log-uniform), drawn from the episode's seed
RANDOMIZED = {"positions": 0.5, "trap_k": [0.5, 2.0], "force_bound": [0.7, 1.3]}
PECLET_THERMAL = 30.0  # drive force x a / kT of PeristalticPumpThermal-v0
# The difficulty ladder: variants of PeristalticPump-v0 (case II), what each changes
VARIANTS = {
    "PeristalticPumpCaseI-v0": {"case": "I"},  # omega 8x: inertial flow (Wo 28)
    "PeristalticPumpCaseIII-v0": {"case": "III"},  # omega / 6
    "PeristalticPumpCaseIV-v0": {"case": "IV"},  # omega / 6, nu 1000x: quasi-steady Stokes
    "PeristalticPumpCaseV-v0": {"case": "V"},  # nu 1000x: quasi-steady Stokes
    "PeristalticPumpThermal-v0": {"case": "V", "peclet": PECLET_THERMAL},  # Brownian motion
    "PeristalticPumpRandomized-v0": {"case": "II", "randomize": RANDOMIZED},
    "PeristalticPumpRandomizedCaseV-v0": {"case": "V", "randomize": RANDOMIZED},
}
_ENVS = [("PeristalticPump-v0", "micropump_env.peristaltic:PeristalticPumpEnv",
          "micropump_env.vector:PeristalticPumpVectorEnv", _PERISTALTIC),
         ("GearPump-v0", "micropump_env.gear:GearPumpEnv",
          "micropump_env.vector:GearPumpVectorEnv", dict(_COMMON))]
_ENVS += [(_id, _ENVS[0][1], _ENVS[0][2], {**_PERISTALTIC, **_kw}) for _id, _kw in VARIANTS.items()]
for _id, _entry, _vector, _kwargs in _ENVS:
    if _id not in registry:
        register(id=_id, entry_point=_entry, vector_entry_point=_vector,
                 max_episode_steps=MAX_EPISODE_STEPS, kwargs=_kwargs)

__all__ = ["MAX_EPISODE_STEPS", "PECLET_THERMAL", "RANDOMIZED", "VARIANTS", "__version__"]

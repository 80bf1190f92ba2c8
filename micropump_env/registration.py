"""The registered environments: their ids, entry points and default arguments, the difficulty
ladder (``VARIANTS``), the version history of every id (``HISTORY``) and the deprecated ids
(``DEPRECATED``), kept registered as Gymnasium keeps an old version of a task.

Versions follow Gymnasium's rule: an id's version changes when a change can alter its
results (its dynamics, spaces or rewards); added arguments whose defaults leave it as it was
do not. ``PeristalticPump`` and ``GearPump`` are at v1: their v0 ids ended an episode at a
fluid step past the convective CFL limit until 2026-12-17 and sub-step it since (the change
was made in place, so a v0 run's dynamics depend on when it ran; v1 names the sub-stepping
dynamics). The v0 ids stay registered, make the same environment as v1 (the same entry point
and arguments, so that a v0 and a v1 run of the same arguments are one task, e.g. on the
leaderboard) and warn (``DeprecatedTaskWarning``, besides Gymnasium's own "out of date"
warning) saying what changed. The variants of the ladder were registered after that change
and have not changed since: they stay at v0. ``PeristalticPumpCaseIV-v0`` is registered but
off the ladder (deprecated): it is case V with time stretched six-fold.
"""

from __future__ import annotations

import dataclasses
import warnings

from gymnasium.envs.registration import register, registry

MAX_EPISODE_STEPS = 64  # control intervals per episode: 4 drive periods at T/16

PERISTALTIC_ENTRY = "micropump_env.peristaltic:PeristalticPumpEnv"
PERISTALTIC_VECTOR = "micropump_env.vector:PeristalticPumpVectorEnv"
GEAR_ENTRY = "micropump_env.gear:GearPumpEnv"
GEAR_VECTOR = "micropump_env.vector:GearPumpVectorEnv"
BASE_ID = "PeristalticPump-v1"  # the reference task every variant of the ladder changes
GEAR_ID = "GearPump-v1"

# the defaults every env takes, shown in gym.spec(id).kwargs (any pump configuration field
# may be added: case, nu, omega, kT, peclet, ...)
COMMON_KWARGS = {"preset": "reduced", "control_interval": None, "direction": -1,
                 "power_cost": 0.0, "start_jitter": 0.02, "warm_start": False,
                 "randomize": None}
PERISTALTIC_KWARGS = {"case": "II", **COMMON_KWARGS, "force_bound": None}

# The randomized conditions of the leaderboard's tasks (docs/leaderboard.md): per episode x2
# start offsets within +-0.5 um, the trap stiffness times 0.5-2 and the force bound times
# 0.7-1.3 (log-uniform), drawn from the episode's seed
RANDOMIZED = {"positions": 0.5, "trap_k": [0.5, 2.0], "force_bound": [0.7, 1.3]}
PECLET_THERMAL = 30.0  # drive force x a / kT of PeristalticPumpThermal-v0
# The difficulty ladder: variants of PeristalticPump-v1 (case II), what each changes (case IV
# is not a rung: see DEPRECATED)
VARIANTS = {
    "PeristalticPumpCaseI-v0": {"case": "I"},  # omega 8x: inertial flow (Wo 28)
    "PeristalticPumpCaseIII-v0": {"case": "III"},  # omega / 6
    "PeristalticPumpCaseV-v0": {"case": "V"},  # nu 1000x: quasi-steady Stokes
    "PeristalticPumpThermal-v0": {"case": "V", "peclet": PECLET_THERMAL},  # Brownian motion
    "PeristalticPumpRandomized-v0": {"case": "II", "randomize": RANDOMIZED},
    "PeristalticPumpRandomizedCaseV-v0": {"case": "V", "randomize": RANDOMIZED},
}
CASE_IV_ID = "PeristalticPumpCaseIV-v0"
CASE_IV_RATIO = 6  # case IV's drive period over case V's (the same quasi-steady Stokes flow)


@dataclasses.dataclass(frozen=True)
class Change:
    """One entry of an id's version history: the ``version`` it concerns, the ``date``
    (UTC) and ``commit`` of the change (None: this version of the package) and what it
    changed (``text``, Markdown)."""

    version: str
    date: str
    commit: str | None
    text: str


@dataclasses.dataclass(frozen=True)
class Deprecation:
    """A deprecated id: the id to use instead (``replacement``), whether it makes the same
    environment (``same_env``) and what changed (``why``, one paragraph)."""

    replacement: str
    same_env: bool
    why: str

    def message(self, env_id: str) -> str:
        """The warning of making ``env_id``."""
        same = (f" It makes the same environment as {self.replacement}." if self.same_env
                else "")
        return f"{env_id} is deprecated; use {self.replacement}.{same} {self.why}"


class DeprecatedTaskWarning(DeprecationWarning):
    """Making a deprecated environment id (``DEPRECATED``)."""


_SUBSTEPS = ("a fluid step whose convective CFL number would pass the limit is cut into "
             "sub-steps (variable-step BDF2/EXT2; `info[\"substeps\"]`) instead of ending the "
             "episode")
_V0_WHY = ("Until 2026-12-17 (commit b9ee7d1) an episode of this id ended (terminated, "
           "CFLError) at a fluid step past the convective CFL limit; since then " + _SUBSTEPS
           + ". The change was made in place, so the dynamics of a v0 run depend on when it "
           "ran; v1 names the sub-stepping dynamics.")
DEPRECATED = {
    "PeristalticPump-v0": Deprecation("PeristalticPump-v1", True, _V0_WHY),
    "GearPump-v0": Deprecation("GearPump-v1", True, _V0_WHY),
    CASE_IV_ID: Deprecation(
        "PeristalticPumpCaseV-v0", False,
        "Case IV repeats case V: in quasi-steady Stokes flow (both cases) the "
        "particles' velocities are linear in the forces, and the trap stiffness, the contact "
        "force and the calibrated drive all scale with nu omega, so in the observation's and "
        f"the reward's units (a, 1/omega, a^3 omega) case IV is case V with time stretched "
        f"{CASE_IV_RATIO}-fold: the same observations and rewards for the same actions and "
        "seed, to round-off (measured with the calibrated drives over 64 intervals of random "
        "actions: rewards 5.7e-16 apart, observations 1.5e-13). The paper's Table 2 reports "
        "different fluxes for them (0.37 and 0.31), which its stated model does not explain "
        "(docs/pumps.md)."),
}

_ARGUMENTS_2026_12_15 = Change(
    "v0", "2026-12-15", "8ed83a7, 47450d9, 1d34f70",
    "the arguments `start_jitter` (and the reset options `start_jitter`, `positions`), "
    "`warm_start` and `randomize`; their defaults leave the dynamics as they were")
_V1 = Change("v1", "2026-12-22", None,
             "the id of the sub-stepping dynamics (the same environment as v0 since "
             "2026-12-17); v0 stays registered and warns when made (`DeprecatedTaskWarning`)")
HISTORY: dict[str, tuple[Change, ...]] = {
    "PeristalticPump": (
        Change("v0", "2026-12-13", "e107a75",
               "first release; a fluid step past the convective CFL limit ended the episode "
               "(terminated, `CFLError`)"),
        Change("v0", "2026-12-13", "f38342f",
               "changed in place: the reduced preset's fluid step, 192 steps a period instead "
               "of 256 (the measured period-mean flux unchanged to 4e-4)"),
        _ARGUMENTS_2026_12_15,
        Change("v0", "2026-12-17", "b9ee7d1",
               "**changed in place**: " + _SUBSTEPS + "; in 16 episodes of random bang-bang "
               "actions of case II, 6 used to end after 5-33 steps, none does now "
               "(docs/solver.md)"),
        Change("v0", "2026-12-21", "77b4afb",
               "the arguments `backend`, `device` and `dtype` (the torch backend); the "
               "default's dynamics unchanged"),
        _V1,
    ),
    "GearPump": (
        Change("v0", "2026-12-13", "e107a75",
               "first release; a fluid step past the convective CFL limit ended the episode "
               "(terminated, `CFLError`)"),
        dataclasses.replace(_ARGUMENTS_2026_12_15, commit="8ed83a7, 47450d9",
                            text="the arguments `start_jitter` (and the reset option "
                                 "`start_jitter`) and `warm_start`; their defaults leave the "
                                 "dynamics as they were"),
        Change("v0", "2026-12-17", "b9ee7d1",
               "**changed in place**: " + _SUBSTEPS + "; no step of 64 episodes of random "
               "bang-bang actions needed it (docs/solver.md)"),
        Change("v0", "2026-12-21", "269e4ea",
               "the arguments `backend`, `device` and `dtype` (the torch backend); the "
               "default's dynamics unchanged"),
        _V1,
    ),
}
QUASI_STEADY_CASES = ("IV", "V")  # their default scheme: quasi-steady Stokes (Wo < 0.05)


def _variant_history(case: str) -> tuple[Change, ...]:
    stepping = ("quasi-steady Stokes flow, which has no convection and no CFL limit (never "
                "sub-stepped)" if case in QUASI_STEADY_CASES else
                "a fluid step past the convective CFL limit is cut into sub-steps from the "
                "start (the change of 2026-12-17 that PeristalticPump-v1 names)")
    return (Change("v0", "2026-12-21", "3b711a8",
                   f"first release, as a rung of the ladder; {stepping}"),
            Change("v0", "2026-12-21", "77b4afb",
                   "the arguments `backend`, `device` and `dtype` (the torch backend); the "
                   "default's dynamics unchanged"))


for _id, _kw in VARIANTS.items():
    HISTORY[_id.rsplit("-v", 1)[0]] = _variant_history(_kw["case"])
HISTORY["PeristalticPumpCaseIV"] = _variant_history("IV") + (
    Change("v0", "2026-12-22", None,
           f"deprecated and off the ladder (the same task as PeristalticPumpCaseV-v0, time "
           f"stretched {CASE_IV_RATIO}-fold); still registered and unchanged"),)


def family(env_id: str) -> str:
    """The name of ``env_id`` without its version ("PeristalticPump" of
    "PeristalticPump-v1")."""
    return env_id.rsplit("-v", 1)[0]


def history(env_id: str) -> tuple[Change, ...]:
    """The version history of ``env_id`` (every version of its name)."""
    return HISTORY[family(env_id)]


def registered_envs() -> list[tuple[str, str, str, dict]]:
    """(id, entry point, vector entry point, default kwargs) of every id this package
    registers: the pumps at their versions, the ladder, then the deprecated ids."""
    out = [(BASE_ID, PERISTALTIC_ENTRY, PERISTALTIC_VECTOR, dict(PERISTALTIC_KWARGS)),
           (GEAR_ID, GEAR_ENTRY, GEAR_VECTOR, dict(COMMON_KWARGS))]
    out += [(i, PERISTALTIC_ENTRY, PERISTALTIC_VECTOR, {**PERISTALTIC_KWARGS, **kw})
            for i, kw in VARIANTS.items()]
    out += [("PeristalticPump-v0", PERISTALTIC_ENTRY, PERISTALTIC_VECTOR,
             dict(PERISTALTIC_KWARGS)),
            ("GearPump-v0", GEAR_ENTRY, GEAR_VECTOR, dict(COMMON_KWARGS)),
            (CASE_IV_ID, PERISTALTIC_ENTRY, PERISTALTIC_VECTOR,
             {**PERISTALTIC_KWARGS, "case": "IV"})]
    return out


def register_envs() -> None:
    """Register every id of ``registered_envs`` not registered yet (with
    ``max_episode_steps=MAX_EPISODE_STEPS``)."""
    for env_id, entry, vector, kwargs in registered_envs():
        if env_id not in registry:
            register(id=env_id, entry_point=entry, vector_entry_point=vector,
                     max_episode_steps=MAX_EPISODE_STEPS, kwargs=kwargs)


# gym.make sets the spec (env.unwrapped.spec = ...) after building the env, and for a vector
# entry point make_vec does the same: the one place where an env learns its id. The caller of
# gym.make / gym.make_vec is 3 frames above the setter.
_CALLER = 3


class TaskSpec:
    """The ``spec`` attribute of the micropump envs: as Gymnasium's, and setting it to the
    spec of a deprecated id warns (``DeprecatedTaskWarning`` with the id's
    ``Deprecation.message``). The deprecated ids keep the entry point and arguments of the
    id that replaces them (runs of both are one task), so the warning cannot come from the
    constructor."""

    def __set_name__(self, owner, name: str) -> None:
        self.key = "_" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            return None
        return obj.__dict__.get(self.key)

    def __set__(self, obj, spec) -> None:
        obj.__dict__[self.key] = spec
        dep = DEPRECATED.get(getattr(spec, "id", None))
        if dep is not None:
            warnings.warn(dep.message(spec.id), DeprecatedTaskWarning, stacklevel=_CALLER)


__all__ = ["BASE_ID", "CASE_IV_ID", "CASE_IV_RATIO", "COMMON_KWARGS", "DEPRECATED",
           "GEAR_ENTRY", "GEAR_ID", "GEAR_VECTOR", "HISTORY", "MAX_EPISODE_STEPS",
           "PECLET_THERMAL", "PERISTALTIC_ENTRY", "PERISTALTIC_KWARGS", "PERISTALTIC_VECTOR",
           "QUASI_STEADY_CASES", "RANDOMIZED", "VARIANTS", "Change", "DeprecatedTaskWarning",
           "Deprecation", "TaskSpec", "family", "history", "register_envs", "registered_envs"]

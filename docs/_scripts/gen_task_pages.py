"""Task pages of the registered environments, generated from the environments themselves.

One Markdown page per environment id that importing ``micropump_env`` registers (the pumps
``PeristalticPump-v1`` and ``GearPump-v1``, every id of ``micropump_env.VARIANTS`` and a short
page for each deprecated id), in the style of Gymnasium's MuJoCo pages, and an index page with
the difficulty ladder. Like Gymnasium's ``docs/_scripts/gen_mds.py`` it lives outside the
installed package; run it from the checkout::

    python docs/_scripts/gen_task_pages.py --out docs/envs [--references REFS.json] [--calibrate]

Every page is read off the environment as ``gym.make`` builds it: the action and observation
spaces, the registered ``gym.spec(id).kwargs``, the constructor's signature (types and
defaults of the environment arguments), the fields of the pump configuration dataclass
(``PeristalticConfig`` / ``GearConfig``: every ``**pump`` override, with its annotation and
default) and the resolved configuration (frequency, viscosity, scheme, time step, start
positions, ...); the native vector env is built too (``gym.make_vec(id, num_envs=2)``) and its
single spaces checked against the env's. The allowed range of each argument is the one the
checks use (``micropump_env.arguments.Range``): the configuration fields declare theirs in
their dataclass metadata, the other arguments in their env class's ``ARGUMENTS``. The
generator refuses to write pages when an argument declares no range, so a new argument cannot
go undocumented. The version history of each id is ``micropump_env.registration.HISTORY``.

The peristaltic pumps calibrate their drive amplitude P on first construction (cached in
``$MICROPUMP_CACHE``; about 45 s for case I when not cached). Nothing on the pages depends on
the value of P (they show no force, power or kT in absolute units), so by default the
peristaltic envs are built with ``P=PLACEHOLDER_P`` and nothing is calibrated;
``--calibrate`` builds them exactly as ``gym.make(id)`` does (the same pages; the test checks
this for ``PeristalticPump-v1``).

Reference returns: ``--references PATH`` fills the "Reference returns" section of each page
from a JSON file ``{env_id: {policy: {"mean": x, "ci95": [lo, hi], "episodes": n}}}``
(``micropump leaderboard --variants`` writes it); an id the file lacks takes the entry of the
deprecated id that makes the same environment (``PeristalticPump-v0`` for ``-v1``), and
otherwise the section says "not measured yet".
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import inspect
import json
import math
import re
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import load_env_creator

import micropump_env
from micropump_env import env as env_module
from micropump_env import randomize as randomize_module
from micropump_env import registration
from micropump_env.arguments import Range, config_ranges
from micropump_env.gear import GearPumpEnv
from micropump_env.peristaltic import PeristalticPumpEnv
from micropump_env.pumps import GearConfig, PeristalticConfig
from micropump_env.pumps import peristaltic as peristaltic_module
from solvers.sem import DEFAULT_THREADS, MAX_SUBSTEP_LEVEL

BASE_ID = registration.BASE_ID  # the task every variant of the ladder changes
GEAR_ID = registration.GEAR_ID
PLACEHOLDER_P = 1.0  # drive amplitude the pages' peristaltic envs are built with (no calibration)
GENERATOR = "python docs/_scripts/gen_task_pages.py --out docs/envs"
VECTOR_PROBE_ENVS = 2  # sub-environments of the vector env built to check its spaces
CONFIGS = {PeristalticPumpEnv: PeristalticConfig, GearPumpEnv: GearConfig}


def current_ids() -> list[str]:
    """The ids to use, in page order: the two pumps, then the ladder (``VARIANTS``)."""
    return [BASE_ID, GEAR_ID, *micropump_env.VARIANTS]


def task_ids() -> list[str]:
    """Every registered id with a page: ``current_ids``, then the deprecated ids."""
    return [*current_ids(), *micropump_env.DEPRECATED]


def anchor(title: str) -> str:
    """The anchor MkDocs gives a heading (lower case, spaces as hyphens, no punctuation)."""
    return re.sub(r"[^a-z0-9 _-]", "", title.lower()).strip().replace(" ", "-")


# -- formatting ------------------------------------------------------------------------------
def num(x: float) -> str:
    """A number for the pages: 4 significant digits, round-off zeros as 0."""
    x = float(x)
    if abs(x) < 1e-12:
        return "0"
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return f"{x:.4g}"


def fmt(value) -> str:
    """A Python value as it is written in ``gym.make(...)``."""
    if value is None or isinstance(value, bool | np.bool_):
        return str(bool(value)) if value is not None else "None"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        x = float(value)
        return f"{x:.1f}" if x == int(x) and abs(x) < 1e15 else num(x)
    if isinstance(value, enum.Enum):
        return f"{type(value).__name__}.{value.name}"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)}: {fmt(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list | tuple | np.ndarray):
        items = [fmt(v) for v in value]
        return ("[" + ", ".join(items) + "]" if isinstance(value, list)
                else "(" + ", ".join(items) + ("," if len(items) == 1 else "") + ")")
    return repr(value)


def code(text: str) -> str:
    """Inline code (for a table cell: no pipes, which Markdown flavours split differently
    inside code spans)."""
    text = str(text)
    if "|" in text:
        raise ValueError(f"{text!r}: a pipe in inline code of a table cell")
    return "`" + text + "`"


def cell(text: str) -> str:
    """Text for a Markdown table cell (pipes escaped)."""
    return str(text).replace("|", "\\|")


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def docstring_sections(cls: type) -> dict[str, str]:
    """The ``## Section`` blocks of a class docstring, with ``code`` in Markdown backticks."""
    doc = inspect.getdoc(cls) or ""
    out: dict[str, str] = {}
    for block in re.split(r"^## ", doc, flags=re.M)[1:]:
        title, _, body = block.partition("\n")
        out[title.strip()] = body.strip().replace("``", "`")
    return out


# -- what the pages are built from -----------------------------------------------------------
@dataclass
class TaskFacts:
    """What one registered environment is, read off the built env: spec, classes, spaces,
    arguments and the resolved configuration."""

    env_id: str
    spec: gym.envs.registration.EnvSpec
    env_class: type
    config_class: type
    vector_class: type
    env: gym.Env
    kwargs: dict  # gym.spec(id).kwargs
    cfg: object  # the resolved pump configuration
    action_space: gym.spaces.Box
    observation_space: gym.spaces.Box
    reference: np.ndarray  # (Np, 3) what the observed offsets are measured from (um)
    start: np.ndarray  # (Np, 3) the start positions before the jitter (um)

    @property
    def u(self):
        """The unwrapped env."""
        return self.env.unwrapped

    @property
    def n_particles(self) -> int:
        return int(self.reference.shape[0])

    @property
    def peristaltic(self) -> bool:
        return self.config_class is PeristalticConfig

    @property
    def womersley(self) -> float:
        """omega a^2 / nu."""
        c = self.cfg
        return float(c.omega * c.a**2 / c.nu)

    @property
    def scheme(self) -> str:
        return str(getattr(self.cfg, "scheme", None) or "projection")

    @property
    def peclet(self) -> float | None:
        pe = self.kwargs.get("peclet", getattr(self.cfg, "peclet", None))
        return None if pe is None else float(pe)

    @property
    def randomize(self) -> dict:
        return dict(self.kwargs.get("randomize") or {})


def build(env_id: str, calibrate: bool = False) -> TaskFacts:
    """Build ``env_id`` with ``gym.make`` (and its vector env with ``gym.make_vec``) and read
    what its page says. ``calibrate=False``: peristaltic envs get ``P=PLACEHOLDER_P``
    (module docstring)."""
    spec = gym.spec(env_id)
    env_class = load_env_creator(spec.entry_point)
    vector_class = load_env_creator(spec.vector_entry_point)
    config_class = CONFIGS[env_class]
    fields = {f.name for f in dataclasses.fields(config_class)}
    extra = {} if calibrate or "P" not in fields else {"P": PLACEHOLDER_P}
    with warnings.catch_warnings():  # a deprecated id warns; its page says why
        warnings.simplefilter("ignore", DeprecationWarning)
        env = gym.make(env_id, **extra)
        venv = gym.make_vec(env_id, num_envs=VECTOR_PROBE_ENVS, **extra)
    u = env.unwrapped
    cfg = u.pump.cfg
    if type(cfg) is not config_class:
        raise TypeError(f"{env_id}: pump configuration {type(cfg).__name__}, expected "
                        f"{config_class.__name__}")
    try:
        if (venv.single_action_space != env.action_space
                or venv.single_observation_space != env.observation_space):
            raise ValueError(f"{env_id}: the vector env's single spaces "
                             f"{venv.single_action_space}, {venv.single_observation_space} "
                             f"differ from the env's {env.action_space}, "
                             f"{env.observation_space}")
    finally:
        venv.close()
    reference = np.asarray(u.reference_positions(), dtype=float)
    start = np.asarray(u.pump.initial_positions() if config_class is PeristalticConfig
                       else u.pump.target()[0], dtype=float)
    facts = TaskFacts(env_id, spec, env_class, config_class, vector_class, env,
                      dict(spec.kwargs), cfg, env.action_space, env.observation_space,
                      reference, start)
    n_obs = facts.observation_space.shape[0]
    if n_obs != 6 * facts.n_particles + 3 or u.pump.sim.n != facts.n_particles:
        raise ValueError(f"{env_id}: observation of {n_obs} entries for "
                         f"{facts.n_particles} particles; the pages describe 6 Np + 3")
    if facts.action_space.shape != (env_class.action_dim(**facts.kwargs),):
        raise ValueError(f"{env_id}: action space {facts.action_space} but action_dim says "
                         f"{env_class.action_dim(**facts.kwargs)}")
    return facts


def constructor_arguments(cls: type) -> list[inspect.Parameter]:
    """The named arguments of ``cls.__init__`` (not self, not ``**pump``)."""
    params = inspect.signature(cls.__init__).parameters.values()
    return [p for p in params if p.name != "self" and p.kind not in (p.VAR_KEYWORD,
                                                                     p.VAR_POSITIONAL)]


def config_defaults(config_class: type) -> dict:
    """The dataclass defaults of a pump configuration."""
    return {f.name: f.default for f in dataclasses.fields(config_class)}


def ranges_for(facts: TaskFacts) -> dict[str, Range]:
    """The allowed range of every constructor argument and configuration field of the env,
    as the checks use them: the configuration dataclass's field metadata and the env class's
    ``ARGUMENTS``; KeyError naming what declares none."""
    ranges = {**config_ranges(facts.config_class), **facts.env_class.ARGUMENTS}
    names = [p.name for p in constructor_arguments(facts.env_class)]
    names += [f.name for f in dataclasses.fields(facts.config_class)]
    missing = [n for n in names if ranges.get(n) is None]
    if missing:
        raise KeyError(f"{facts.env_id}: no allowed range for {', '.join(missing)}; declare "
                       f"them (micropump_env.arguments.ranged in "
                       f"{facts.config_class.__name__}, or {facts.env_class.__name__}"
                       ".ARGUMENTS)")
    return ranges


def boundary_probes(rng: Range, defaults: dict) -> list[tuple[object, bool]]:
    """Values just outside (False) and just inside (True) the numeric bounds of ``rng``, for
    the test that ``gym.make`` refuses and accepts them as the pages say."""
    out: list[tuple[object, bool]] = []
    if rng.choices is not None:
        return out
    step_in, step_out = 1e-3, 1e-9
    if rng.low is not None:
        low = rng.low
        if rng.integer:
            first = math.floor(low) + 1 if rng.low_strict else math.ceil(low)
            out += [(first - 1, False), (first, True)]
        elif rng.low_strict:
            out += [(low, False), (low + step_in * max(1.0, abs(low)), True)]
        else:
            out += [(low - step_out * max(1.0, abs(low)), False), (low, True)]
    high = rng.high_value(defaults)
    if high is not None:
        if rng.integer:
            last = math.ceil(high) - 1 if rng.high_strict else math.floor(high)
            out += [(last + 1, False), (last, True)]
        elif rng.high_strict:
            out += [(high, False), (high - step_in * max(1.0, abs(high)), True)]
        else:
            out += [(high + step_out * max(1.0, abs(high)), False), (high, True)]
    return out


# -- the page --------------------------------------------------------------------------------
def variant_changes(facts: TaskFacts, base: TaskFacts) -> list[tuple[str, object, object]]:
    """(key, base value, this value) of the variant's entry in ``micropump_env.VARIANTS``
    (empty for an id that is not a variant); ValueError unless the registered kwargs are
    those of ``BASE_ID`` updated by that entry."""
    entry = micropump_env.VARIANTS.get(facts.env_id)
    if entry is None:
        return []
    if facts.kwargs != {**base.kwargs, **entry}:
        raise ValueError(f"{facts.env_id}: registered kwargs {facts.kwargs} are not those of "
                         f"{BASE_ID} updated by its VARIANTS entry {entry}")
    # a key the base does not register (a pump field) has its dataclass default there
    defaults = config_defaults(base.config_class)
    return [(k, base.kwargs.get(k, defaults.get(k)), v) for k, v in entry.items()]


def regime(facts: TaskFacts) -> str:
    """The flow regime the configuration puts the pump in."""
    if not facts.peristaltic:
        return "unsteady"
    if facts.scheme == "quasi_steady":
        return "quasi-steady Stokes"
    if facts.cfg.inertial:
        return "inertial"
    return "unsteady"


def summary(facts: TaskFacts, base: TaskFacts) -> str:
    """One line: what the task is."""
    if not facts.peristaltic:
        return ("Two counter-rotating particle pairs in a lobed channel: the colloidal gear "
                "pump; 2 actions (the pairs' spin rates).")
    if facts.env_id == BASE_ID:
        return (f"{facts.n_particles} colloidal particles driven across a microchannel: the "
                f"paper's case {facts.cfg.case} (Wo = {num(facts.womersley)}, "
                f"{regime(facts)} flow); "
                f"{facts.action_space.shape[0]} actions (transverse forces).")
    parts = []
    changed = {k: b for k, a, b in variant_changes(facts, base) if a != b}
    if "case" in changed:
        parts.append(f"case {changed['case']} (Wo = {num(facts.womersley)}, {regime(facts)} "
                     "flow)")
    if facts.peclet is not None:
        parts.append(f"thermal noise at Pe = {num(facts.peclet)}")
    if facts.randomize:
        parts.append("randomized conditions (" + ", ".join(facts.randomize) + ")")
    other = [k for k in changed if k not in ("case", "peclet", "randomize")]
    parts += [f"{k}={fmt(changed[k])}" for k in other]
    return f"{BASE_ID} with " + ", ".join(parts) + "."


def _description(facts: TaskFacts, base: TaskFacts) -> str:
    text = docstring_sections(facts.env_class).get("Description", "")
    lines = ["## Description", "", text, ""]
    if facts.peristaltic and facts.env_id != BASE_ID:
        lines += [f"This task is `{BASE_ID}` with "
                  + ", ".join(f"`{k}={fmt(b)}`" for k, _, b in variant_changes(facts, base))
                  + " (its entry in `micropump_env.VARIANTS`); "
                    f"[what changes and why it matters](#{anchor('Relative to ' + BASE_ID)}).",
                  ""]
    c = facts.cfg
    if facts.peristaltic:
        geometry = (f"{num(c.L1)} x {num(c.W2)} x {num(c.W3)} um channel, "
                    f"{facts.n_particles} particles of radius a = {num(c.a)} um, "
                    f"omega = {num(c.omega)} rad/s (T = {num(c.period)} s), "
                    f"nu = {num(c.nu)} um^2/s: Womersley number omega a^2 / nu = "
                    f"{num(facts.womersley)}, {regime(facts)} flow, scheme `{facts.scheme}`, "
                    f"{c.steps_per_period} fluid steps per period on {c.elements[0]} x "
                    f"{c.elements[1]} x {c.elements[2]} elements of order N = {c.N} "
                    f"(preset {fmt(c.preset)}).")
    else:
        geometry = (f"{num(c.L1)} x {num(c.W2)} x {num(c.W3)} um channel, lobes of radius "
                    f"{num(c.R)} um centred at x2 = +-{num(c.yc)} um, {facts.n_particles} "
                    f"particles of radius a = {num(c.a)} um on orbits of radius "
                    f"{num(c.arm)} um, omega = {num(c.omega)} rad/s (T = {num(c.period)} s), "
                    f"nu = {num(c.nu)} um^2/s (omega a^2 / nu = {num(facts.womersley)}), "
                    f"{c.steps_per_period} fluid steps per period at order N = {c.N} "
                    f"(preset {fmt(c.preset)}).")
    lines += ["As built by `gym.make(" + json.dumps(facts.env_id) + ")`: " + geometry, ""]
    return "\n".join(lines)


def _action_section(facts: TaskFacts) -> str:
    space = facts.action_space
    u = facts.u
    lo, hi = num(float(space.low.min())), num(float(space.high.max()))
    rows = []
    if facts.peristaltic:
        for i in range(space.shape[0]):
            rows.append([str(i), f"transverse force F2 on particle {i} (station x1 = "
                         f"{num(facts.reference[i, 0])} um) / force_bound", f"[{lo}, {hi}]",
                         "force_bound (um^4/s^2)"])
        meaning = ("each channel is the transverse force F2 on one particle in units of the "
                   "force bound `force_bound` (default: the drive amplitude P calibrated so "
                   f"that the paper's travelling wave moves the particles by A = "
                   f"{num(facts.cfg.A)} um; the paper's wave is "
                   "`agents.baselines.SinusoidalWave`).")
    else:
        names = ("upper", "lower")
        for i in range(space.shape[0]):
            rows.append([str(i), f"spin rate of the {names[i]} pair / omega", f"[{lo}, {hi}]",
                         f"omega = {num(u.omega)} rad/s"])
        meaning = ("each channel is the spin rate of one particle pair about its lobe centre "
                   "in units of omega (positive: counter-clockwise in the x1-x2 plane); the "
                   "baseline is (+1, -1), the pairs counter-rotating at omega.")
    return "\n".join([
        "## Action space", "",
        f"`{space}`: {meaning}", "",
        table(["index", "action", "range", "unit"], rows), "",
        f"An action is held over the control interval of {num(u.control_interval)} s "
        f"(T / {num(u.period / u.control_interval)}, {u.n_sub} fluid steps). Values outside "
        "the range are clipped and counted in `info[\"clipped_actions\"]`; NaN or infinite "
        "values raise `ValueError`.", ""])


def _observation_section(facts: TaskFacts) -> str:
    u = facts.u
    n = facts.n_particles
    a, omega = float(u.a), float(u.omega)
    axes = ("x1", "x2", "x3")
    if facts.peristaltic:
        whom = [f"particle {i}" for i in range(n)]
        origin = [f"its station ({num(facts.reference[i, 0])}, "
                  f"{num(facts.reference[i, 1])}, {num(facts.reference[i, 2])}) um"
                  for i in range(n)]
    else:
        pair = ("upper", "lower")
        whom = [f"particle {i} ({pair[i // 2]} pair)" for i in range(n)]
        origin = [f"its lobe centre ({num(facts.reference[i, 0])}, "
                  f"{num(facts.reference[i, 1])}, {num(facts.reference[i, 2])}) um"
                  for i in range(n)]
    rows = []
    for i in range(n):
        for k in range(3):
            rows.append([str(3 * i + k), f"{whom[i]}: {axes[k]} offset from {origin[i]}",
                         f"a = {num(a)} um"])
    for i in range(n):
        for k in range(3):
            rows.append([str(3 * n + 3 * i + k), f"{whom[i]}: velocity {axes[k]}",
                         f"a omega = {num(a * omega)} um/s"])
    rows += [[str(6 * n), "sin(omega t), t the time since the reset", "1"],
             [str(6 * n + 1), "cos(omega t)", "1"],
             [str(6 * n + 2), "mean flux Q of the last control interval (0 after a reset)",
              f"a^3 omega = {num(a**3 * omega)} um^3/s"]]
    return "\n".join([
        "## Observation space", "",
        f"`{facts.observation_space}`: {6 * n + 3} = 6 x {n} + 3 entries, each a physical "
        "quantity divided by its scale (non-finite values are returned as 0):", "",
        table(["index", "quantity", "scale"], rows), "",
        "Q = (1/L1) int u1 dV is the volume flux along the channel (um^3/s). The x3 entries "
        "stay at round-off without thermal noise (drive and channel are symmetric about "
        "x3 = 0). The fluid velocity field is not observed.", ""])


def _reward_section(facts: TaskFacts) -> str:
    u = facts.u
    frac = u.control_interval / u.period
    d = int(facts.kwargs.get("direction", -1))
    power_unit = ("force_bound x a x omega (the nominal force bound)" if facts.peristaltic
                  else "6 pi mu a (a omega)^2")
    return "\n".join([
        "## Rewards", "",
        "The reward of a step is",
        "",
        "    reward = direction x mean(Q) / (a^3 omega) x (interval / T)"
        "  -  power_cost x mean(F.V + T.Omega) / power_unit x (interval / T)",
        "",
        f"with the means over the {u.n_sub} fluid steps of the control interval and "
        f"interval / T = {num(frac)} (a^3 omega = {num(u.a**3 * u.omega)} um^3/s here). "
        "Summed over the "
        f"{num(1 / frac)} intervals of a period, the flux term is the period-mean "
        "Q/(a^3 omega) in the rewarded direction; the return of an episode is the sum of "
        "its period means (the start-up period included).", "",
        f"**Sign.** The pumped flux is direction x Q. `direction` = {d} by default, i.e. "
        f"toward {'-' if d < 0 else '+'}x1, the direction in which the paper's travelling "
        "wave pumps: a positive reward means fluid pumped in the rewarded direction, a "
        "negative one fluid pumped backwards. `direction=+1` rewards the opposite sense.", "",
        f"The power term is zero by default (`power_cost=0`); its unit is {power_unit}. "
        "`info` carries both terms (`flux_term`, `power_term`; reward = flux_term - "
        "power_term), the flux of every fluid step (`Q`, um^3/s) and the mean power "
        "(`power`).", ""])


def _start_section(facts: TaskFacts) -> str:
    u = facts.u
    rows = [[str(i), num(facts.start[i, 0]), num(facts.start[i, 1]), num(facts.start[i, 2])]
            for i in range(facts.n_particles)]
    jitter = facts.kwargs.get("start_jitter", env_module.START_JITTER)
    lines = ["## Starting state", ""]
    if facts.peristaltic:
        c = facts.cfg
        lim = c.W2 / 2 - c.a * peristaltic_module.WALL_CLEARANCE
        lines += [
            "Fluid at rest; the particles at their stations, displaced in x2 to the paper's "
            f"wave at t = 0, Y2 = A sin(phi_i) with A = {num(c.A)} um and phases "
            f"{fmt(tuple(round(p, 4) for p in c.phases))} rad, clipped to "
            f"+-(W2/2 - {num(peristaltic_module.WALL_CLEARANCE)} a) = +-{num(lim)} um "
            "(positions in um, before the jitter):", ""]
    else:
        c = facts.cfg
        lines += ["Fluid at rest; the upper pair at angle 0, the lower pair at "
                  f"{num(c.phase_offset)} rad about their lobe centres (positions in um, "
                  "before the jitter):", ""]
    lines += [table(["particle", "x1", "x2", "x3"], rows), ""]
    lines += [f"Every reset adds a uniform jitter of +-{num(jitter)} um (`start_jitter`) in x2, "
              "drawn from the generator seeded by `reset(seed=...)`; "
              "`reset(options={\"start_jitter\": w})` changes it for one reset"
              + (" and `options={\"positions\": Y}` ((n, 3) um, checked inside the fluid and "
                 "free of overlaps) sets the start" if "positions" in u.RESET_OPTIONS else "")
              + ". `warm_start=True` starts every episode instead from the settled state of "
              "the paper's drive after its start-up transient (made once per configuration).",
              ""]
    if facts.randomize:
        rows = []
        for key, rng in facts.randomize.items():
            if key == "positions":
                rows.append([code(key), f"x2 offset of each start position, uniform in "
                             f"[-{num(rng)}, {num(rng)}] um"])
            else:
                how = ("one of 9 log-spaced levels" if key in randomize_module.OPERATOR_KEYS
                       else "log-uniform")
                rows.append([code(key), f"the nominal value x a factor in "
                             f"[{num(rng[0])}, {num(rng[1])}] ({how})"])
        lines += ["**Randomized conditions.** Every reset draws the episode's conditions from "
                  "the same seeded generator (`micropump_env.randomize`):", "",
                  table(["key", "drawn per episode"], rows), "",
                  "`info[\"randomized\"]` of the reset says what was drawn; the observation "
                  "does not.", ""]
    return "\n".join(lines)


def _episode_end_section(facts: TaskFacts) -> str:
    u = facts.u
    steps = facts.spec.max_episode_steps
    failures = ", ".join(f"`{e.__name__}`" for e in env_module.FAILURES)
    return "\n".join([
        "## Episode end", "",
        f"- **Truncation** at {steps} control intervals (`max_episode_steps`, set by "
        f"`gym.make`): {num(steps * u.control_interval)} s = "
        f"{num(steps * u.control_interval / u.period)} drive periods.",
        f"- **Termination** when the simulation fails in a step ({failures}: a particle "
        "leaving the fluid, a non-finite flow, a Stokes solve that does not converge); "
        "`info[\"reason\"]` holds the exception's name and message (empty otherwise). The "
        "reward of that step is the mean over the fluid steps before the failure (0 if "
        "not finite), and `info[\"Q\"]` is NaN from the failure on.",
        "- **No termination on the CFL limit:** a fluid step whose convective CFL number "
        "would pass the limit is cut into sub-steps (variable-step BDF2/EXT2, at most "
        f"2^{MAX_SUBSTEP_LEVEL} = {2**MAX_SUBSTEP_LEVEL} per step; `info[\"substeps\"]` "
        f"counts the fluid steps taken in the interval, {u.n_sub} where none was cut); only "
        "a step that would need more ends the episode (`CFLError`).", ""])


def _arguments_section(facts: TaskFacts) -> str:
    ranges = ranges_for(facts)
    defaults = config_defaults(facts.config_class)
    rows = []
    for p in constructor_arguments(facts.env_class):
        default = facts.kwargs.get(p.name, p.default)
        rows.append([code(p.name), cell(p.annotation), code(fmt(default)),
                     cell(ranges[p.name].describe(defaults))])
    env_args = {p.name for p in constructor_arguments(facts.env_class)}
    frows = []
    for f in dataclasses.fields(facts.config_class):
        if f.name in env_args:
            continue
        default = facts.kwargs.get(f.name, f.default)
        resolved = getattr(facts.cfg, f.name)
        if f.name == "P":
            here = "calibrated"
        elif f.name in ("kT",) and facts.peclet is not None:
            here = "P a / peclet"
        elif resolved != default and default is None:
            here = fmt(resolved) if not isinstance(resolved, tuple) else fmt(
                tuple(round(float(v), 4) for v in resolved))
        else:
            here = ""
        frows.append([code(f.name), cell(f.type), code(fmt(default)),
                      code(here) if here else "", cell(ranges[f.name].describe(defaults))])
    sig = "".join(f"    {p.name}={fmt(facts.kwargs.get(p.name, p.default))},\n"
                  for p in constructor_arguments(facts.env_class))
    cfg_name = f"micropump_env.pumps.{facts.config_class.__name__}"
    return "\n".join([
        "## Arguments", "",
        "```python",
        f"gym.make(\n    {json.dumps(facts.env_id)},\n{sig}    **pump,\n)",
        "```", "",
        "Defaults are this id's registered `gym.spec(id).kwargs` (else the constructor's); "
        "every value is checked when the env is built (`ValueError` naming the argument and "
        "its range).", "",
        "### Environment arguments", "",
        table(["argument", "type", "default", "allowed"], rows), "",
        f"### Pump configuration (`**pump`: the fields of `{cfg_name}`)", "",
        "Any field of the configuration dataclass may be passed to `gym.make` (and to "
        "`gym.make_vec`). \"Here\" is the value this id resolves a None default to.", "",
        table(["field", "type", "default", "here", "allowed"], frows), ""])


def _ratio(a: float, b: float) -> str:
    r = b / a
    return "same" if abs(r - 1) < 1e-12 else f"x {num(r)}" if r >= 1 else f"/ {num(1 / r)}"


def _relative_section(facts: TaskFacts, base: TaskFacts) -> str:
    lines = [f"## Relative to {BASE_ID}", ""]
    if not facts.peristaltic:
        lines += [f"Not a variant of `{BASE_ID}`: another pump (the lobed channel, two "
                  "spinning pairs, 2 actions instead of 6), without calibration (the orbit is "
                  "prescribed; the actions set how fast it is run) and without domain "
                  "randomization. Its reward has the same units and sign convention.", ""]
        return "\n".join(lines)
    if facts.env_id == BASE_ID:
        lines += ["This is the reference task: every rung of the ladder "
                  "(`micropump_env.VARIANTS`, [index](index.md)) changes some of its "
                  "registered arguments.", ""]
        return "\n".join(lines)
    b, c = base.cfg, facts.cfg
    visc_b, visc_c = b.a**2 / b.nu, c.a**2 / c.nu
    rows = [[code(k), code(fmt(x)), code(fmt(y))] for k, x, y in variant_changes(facts, base)]
    derived = [
        ["omega (rad/s)", num(b.omega), num(c.omega), _ratio(b.omega, c.omega)],
        ["nu (um^2/s)", num(b.nu), num(c.nu), _ratio(b.nu, c.nu)],
        ["Womersley number omega a^2 / nu", num(base.womersley), num(facts.womersley),
         _ratio(base.womersley, facts.womersley)],
        ["flow regime, scheme", f"{regime(base)}, {base.scheme}",
         f"{regime(facts)}, {facts.scheme}", ""],
        ["viscous time a^2 / nu, in control intervals",
         num(visc_b / base.u.control_interval), num(visc_c / facts.u.control_interval), ""],
        ["fluid steps per period", str(b.steps_per_period), str(c.steps_per_period),
         _ratio(b.steps_per_period, c.steps_per_period)],
        ["fluid steps per env step (cost)", str(base.u.n_sub), str(facts.u.n_sub),
         _ratio(base.u.n_sub, facts.u.n_sub)],
        ["thermal noise (Peclet number)", "none" if base.peclet is None else num(base.peclet),
         "none" if facts.peclet is None else num(facts.peclet), ""],
        ["randomized conditions", ", ".join(base.randomize) or "none",
         ", ".join(facts.randomize) or "none", ""],
    ]
    lines += ["Its entry in `micropump_env.VARIANTS` (the registered arguments it sets), "
              f"against those of `{BASE_ID}`:", "",
              table(["argument", BASE_ID, facts.env_id], rows), "",
              "What they change in the resolved configuration:", "",
              table(["quantity", BASE_ID, facts.env_id, "ratio"], derived), "",
              "Why this makes the task harder or easier (the ordering is by physics; the "
              "reference returns below are what will measure it):", ""]
    lines += [f"- {t}" for t in _reasons(facts, base)]
    lines.append("")
    return "\n".join(lines)


def _reasons(facts: TaskFacts, base: TaskFacts) -> list[str]:
    """Why the variant is harder or easier than ``BASE_ID``, from what it changes."""
    b, c = base.cfg, facts.cfg
    fu, bu = facts.u, base.u
    memory = num(c.a**2 / c.nu / fu.control_interval)
    out = []
    if c.omega != b.omega or c.nu != b.nu:
        wo = f"Wo = omega a^2 / nu goes from {num(base.womersley)} to {num(facts.womersley)}"
        if facts.scheme == "quasi_steady":
            out.append(
                f"{wo}: the flow is solved as quasi-steady Stokes (no fluid inertia; "
                "`scheme=\"quasi_steady\"` below Wo = "
                f"{num(peristaltic_module.QUASI_STEADY_WOMERSLEY)}). The fluid then holds no "
                "state of its own: the flow at any instant is set by the particles' "
                "positions and forces, which the observation (offsets, velocities) and the "
                "action give, so the task is close to fully observed and the flux responds "
                f"to an action at once. Easier to learn, and cheaper ({fu.n_sub} fluid steps "
                f"per env step against {bu.n_sub}).")
        elif c.inertial:
            out.append(
                f"{wo}, above {num(peristaltic_module.INERTIAL_WOMERSLEY)}: inertial flow. "
                "The fluid carries momentum from one control interval to the next (the "
                f"viscous time a^2 / nu is {memory} control intervals) and none of that flow "
                "is observed: the task is strongly partially observed and the flux responds "
                f"to an action with a long delay. An env step costs {fu.n_sub} fluid steps "
                f"against {bu.n_sub} ({c.steps_per_period} per period). Harder.")
        else:
            less = facts.womersley < base.womersley
            out.append(
                f"{wo}: the flow is still unsteady (scheme `{facts.scheme}`) but with "
                f"{'less' if less else 'more'} inertia: the unobserved fluid remembers about "
                f"{memory} control intervals (a^2 / nu) against "
                f"{num(b.a**2 / b.nu / bu.control_interval)}, so the task is "
                f"{'closer to' if less else 'further from'} fully observed "
                f"({'easier' if less else 'harder'}); "
                + (f"the same cost per env step ({fu.n_sub} fluid steps)."
                   if fu.n_sub == bu.n_sub else
                   f"an env step costs {fu.n_sub} fluid steps against {bu.n_sub}."))
        if c.omega != b.omega:
            out.append(
                f"The drive frequency is {_ratio(b.omega, c.omega)} that of {BASE_ID} "
                f"(T = {num(c.period)} s against {num(b.period)} s). An episode is still "
                f"{num(facts.spec.max_episode_steps * fu.control_interval / c.period)} "
                "periods of control intervals T/16, and the rewards are in units of "
                "a^3 omega, so returns at different frequencies are comparable.")
        if c.nu != b.nu:
            out.append(
                f"The viscosity is {_ratio(b.nu, c.nu)} that of {BASE_ID} (the viscosity "
                "ratio of the paper's cases IV and V to I-III).")
        out.append(
            "The default trap stiffness and contact force are multiples of the Stokes drag "
            "6 pi mu a times omega, and the drive is calibrated for the same amplitude A "
            "(where the calibration reaches it), "
            "so in units of a, 1/omega and a^3 omega the task differs from "
            f"{BASE_ID} only through the Womersley number.")
    if facts.peclet is not None:
        text = (f"Thermal noise at Pe = {num(facts.peclet)} (drive force x a / kT; kT = P a / "
                "Pe): Brownian forces on the particles and the fluctuating stress of the "
                "fluid, drawn from the env's seeded generator, make the transitions and the "
                "rewards stochastic: a noisy return, harder to learn from and to rank "
                "policies by.")
        if c.case == "V" and facts.peclet == 30:
            text += (" At this Pe in case V, [docs/thermal.md](../thermal.md) measured "
                     "the paper's wave losing about 18 % of its flux and a standard "
                     "deviation of about 0.15 a^3 omega in the 3-period mean flux of one "
                     "episode; a thermal step costs about 1.45 times a deterministic one "
                     "(README).")
        out.append(text)
    if facts.randomize:
        keys = ", ".join(f"`{k}`" for k in facts.randomize)
        out.append(
            f"Randomized conditions ({keys}) drawn at every reset and not observed: a "
            "partially observed task with hidden per-episode parameters. The trap stiffness "
            "sets the x1 holding force that the flux works against ([docs/pumps.md](../pumps.md)) "
            "and the "
            "force bound what action 1 means, so the best drive differs between episodes; "
            "a policy must be robust to them or infer them from the particles' response. "
            "Harder; evaluate it on held-out seeds.")
    for old, dep in micropump_env.DEPRECATED.items():  # an id dropped as a copy of this one
        if dep.replacement == facts.env_id and not dep.same_env:
            out.append(f"`{old}` (deprecated, not a rung): {dep.why}")
    if c.case == "I" and c.inertial:
        out.append(
            "Known limitations ([docs/pumps.md](../pumps.md)): case I is not "
            "time-periodic with the default wall contact (the period means of the paper's "
            "drive scatter by about 0.1 a^3 omega), and on the reduced preset the "
            "calibration reaches an amplitude of about 0.6 um instead of A (stronger drives "
            "fail in the calibration).")
    return out


def _vector_section(facts: TaskFacts) -> str:
    single = {p.name for p in constructor_arguments(facts.env_class)}
    vec = constructor_arguments(facts.vector_class)
    extra = [p for p in vec if p.name not in single]
    rows = []
    for p in extra:  # the thread count depends on the machine: named, not its value
        threads = p.name == "threads" and p.default == DEFAULT_THREADS
        rows.append([code(p.name), cell(p.annotation),
                     code("solvers.sem.DEFAULT_THREADS") + " (min(os.cpu_count(), 4))"
                     if threads else code(fmt(p.default))])
    dropped = sorted(single - {p.name for p in vec})
    lines = [
        "## Vector environment", "",
        "```python",
        f"venv = gym.make_vec({json.dumps(facts.env_id)}, num_envs=B)",
        "obs, info = venv.reset(seed=0)   # sub-environment i seeded with 0 + i",
        "```", "",
        f"`{facts.spec.vector_entry_point}` steps B pumps of one configuration in lockstep "
        "(one batched fluid and particle step for all): sub-environment i is the single env "
        "with the same arguments reset with seed s + i (the same actions give the same "
        "observations and rewards to round-off). Gymnasium 1.x conventions: next-step "
        "autoreset by default, infos as arrays with `_key` masks. It takes the single env's "
        "arguments and any `**pump` field, and these of its own:", "",
        table(["argument", "type", "default"], rows), ""]
    if dropped:
        lines += ["Not taken by the vector env: " + ", ".join(f"`{n}`" for n in dropped) + ".",
                  ""]
    if facts.peristaltic:
        lines += ["Randomized " + " and ".join(f"`{k}`" for k in randomize_module.OPERATOR_KEYS)
                  + " need one fluid operator per pump: for them use "
                  "`gym.make_vec(..., vectorization_mode=\"sync\")` or `\"async\"`.", ""]
    lines += [f"When this page was generated, the vector env was built with "
              f"`num_envs={VECTOR_PROBE_ENVS}` and its single spaces equal the env's.", ""]
    return "\n".join(lines)


def references_of(env_id: str, references: dict | None) -> tuple[dict | None, str | None]:
    """The reference returns of ``env_id`` in ``references`` and the id they were measured
    under: its own entry, else that of a deprecated id that makes the same environment
    (``Deprecation.same_env``), else (None, None)."""
    refs = references or {}
    if refs.get(env_id):
        return refs[env_id], env_id
    for old, dep in micropump_env.DEPRECATED.items():
        if dep.replacement == env_id and dep.same_env and refs.get(old):
            return refs[old], old
    return None, None


def _references_section(env_id: str, references: dict | None) -> str:
    lines = ["## Reference returns", ""]
    entry, measured = references_of(env_id, references)
    if not entry:
        lines += ["Not measured yet. (The generator fills this section from "
                  "`--references FILE`: per policy the mean return of full episodes, its 95 % "
                  "confidence interval and the number of episodes.)", ""]
        return "\n".join(lines)
    rows = [[cell(policy), num(r["mean"]), f"[{num(r['ci95'][0])}, {num(r['ci95'][1])}]",
             str(int(r["episodes"]))] for policy, r in entry.items()]
    under = ("" if measured == env_id else
             f" (measured under the id `{measured}`, which makes the same environment)")
    lines += ["Returns of full episodes (the sum of the rewards over "
              f"{gym.spec(env_id).max_episode_steps} intervals), mean and 95 % confidence "
              f"interval{under}:", "",
              table(["policy", "mean return", "95 % CI", "episodes"], rows), ""]
    return "\n".join(lines)


def _history_section(env_id: str) -> str:
    """The version history of ``env_id``'s name (``micropump_env.registration.HISTORY``)."""
    lines = ["## Version history", ""]
    name = registration.family(env_id)
    for ch in registration.history(env_id):
        when = ch.date + (f", {ch.commit}" if ch.commit else "")
        lines.append(f"- {name}-{ch.version} ({when}): {ch.text}.")
    lines.append("")
    return "\n".join(lines)


def _deprecation_note(env_id: str) -> str:
    dep = micropump_env.DEPRECATED.get(env_id)
    if dep is None:
        return ""
    return (
        f"**Deprecated: use [{dep.replacement}]({dep.replacement}.md).** "
        + (f"`gym.make({json.dumps(env_id)})` makes the same environment as "
           f"`{dep.replacement}` (the same entry point and arguments) and warns "
           "(`micropump_env.DeprecatedTaskWarning`). " if dep.same_env else
           f"`gym.make({json.dumps(env_id)})` still makes it, and warns "
           "(`micropump_env.DeprecatedTaskWarning`). ") + dep.why)


def render_deprecated_page(facts: TaskFacts, references: dict | None = None) -> str:
    """The short page of a deprecated id: what to use instead and why, its registered
    arguments, its reference returns and the version history."""
    s = facts.spec
    header = table(["", ""], [
        ["Action space", code(facts.action_space)],
        ["Observation space", code(facts.observation_space)],
        ["Make", code(f"gym.make({json.dumps(facts.env_id)})") + " (warns)"],
        ["Entry point", code(s.entry_point)],
        ["Registered arguments", code(fmt(dict(s.kwargs)))],
    ])
    parts = [
        f"# {facts.env_id}", "",
        f"<!-- generated by `{GENERATOR}` from the registered environment; do not edit -->", "",
        _deprecation_note(facts.env_id), "",
        header, "",
        _references_section(facts.env_id, references),
        _history_section(facts.env_id),
    ]
    return "\n".join(parts).rstrip("\n") + "\n"


def render_page(facts: TaskFacts, base: TaskFacts, references: dict | None = None) -> str:
    """The Markdown page of one environment id (``render_deprecated_page`` for a deprecated
    one)."""
    if facts.env_id in micropump_env.DEPRECATED:
        return render_deprecated_page(facts, references)
    s = facts.spec
    header = table(["", ""], [
        ["Action space", code(facts.action_space)],
        ["Observation space", code(facts.observation_space)],
        ["Make", code(f"gym.make({json.dumps(facts.env_id)})")],
        ["Vector env", code(f"gym.make_vec({json.dumps(facts.env_id)}, num_envs=B)")],
        ["Episode", f"{s.max_episode_steps} steps of {num(facts.u.control_interval)} s = "
                    f"{num(s.max_episode_steps * facts.u.control_interval / facts.u.period)} "
                    "drive periods"],
        ["Entry point", code(s.entry_point)],
    ])
    parts = [
        f"# {facts.env_id}", "",
        f"<!-- generated by `{GENERATOR}` from the registered environment; do not edit -->", "",
        summary(facts, base), "",
        header, "",
        _description(facts, base),
        _action_section(facts),
        _observation_section(facts),
        _reward_section(facts),
        _start_section(facts),
        _episode_end_section(facts),
        _arguments_section(facts),
        _relative_section(facts, base),
        _vector_section(facts),
        _references_section(facts.env_id, references),
        _history_section(facts.env_id),
    ]
    return "\n".join(parts).rstrip("\n") + "\n"


def render_index(all_facts: list[TaskFacts], base: TaskFacts) -> str:
    """The index page: every current id with a one-line summary, the ladder, and the
    deprecated ids."""
    current = [f for f in all_facts if f.env_id not in micropump_env.DEPRECATED]
    rows = [[f"[{f.env_id}]({f.env_id}.md)", cell(summary(f, base))] for f in current]
    ladder = [f for f in current if f.peristaltic]
    lrows = []
    for rung, f in enumerate(ladder):
        lrows.append([str(rung), f"[{f.env_id}]({f.env_id}.md)", f"case {f.cfg.case}",
                      num(f.womersley), f"{regime(f)}", str(f.u.n_sub),
                      "none" if f.peclet is None else f"Pe = {num(f.peclet)}",
                      ", ".join(f.randomize) or "none"])
    drows = [[f"[{i}]({i}.md)", f"[{d.replacement}]({d.replacement}.md)",
              "the same environment" if d.same_env else "a copy of it (its page says why)"]
             for i, d in micropump_env.DEPRECATED.items()]
    case_iv = micropump_env.DEPRECATED[registration.CASE_IV_ID]
    return "\n".join([
        "# Environments", "",
        f"<!-- generated by `{GENERATOR}` from the registered environments; do not edit -->",
        "",
        "Importing `micropump_env` registers these Gymnasium environments (64 control "
        "intervals = 4 drive periods per episode, a native vector env each through "
        "`gym.make_vec(id, num_envs=B)`):", "",
        table(["id", "task"], rows), "",
        "## The ladder", "",
        f"The variants of `{BASE_ID}` (`micropump_env.VARIANTS`, in their registered order, "
        "rung 0 the reference task) each change physical aspects of case II: the fluid's "
        "inertia (the Womersley number omega a^2 / nu: quasi-steady Stokes flow holds no "
        "state of its own, inertial flow remembers many control intervals and is not "
        "observed), the drive frequency, the viscosity, thermal noise (the Peclet number) "
        f"and unobserved per-episode conditions. `{GEAR_ID}` is a different pump, not on "
        "the ladder.", "",
        table(["rung", "id", "case", "Wo", "flow", "fluid steps per env step", "noise",
               "randomized"], lrows), "",
        "Each page says what its rung changes and why it should be harder or easier; the "
        "reference returns on the pages are the measurement of the ordering "
        "(\"not measured yet\" until a reference file is given to the generator). "
        "`tests/test_rungs.py` checks that every two rungs give different returns for the "
        "same actions and seeds.", "",
        f"**The paper's case IV is not a rung.** {case_iv.why}", "",
        "## Versions and deprecated ids", "",
        "An id's version changes when a change can alter its results (its dynamics, spaces "
        "or rewards); each page lists its id's history. These ids stay registered and warn "
        "when made (`micropump_env.DeprecatedTaskWarning`; for an older version also "
        "Gymnasium's \"out of date\" warning):", "",
        table(["deprecated id", "use", "what it makes"], drows), "",
        "Runs of a v0 id and of its v1 id with the same arguments are runs of one task: the "
        "leaderboard matches a run to its task by entry point and arguments (`micropump "
        "leaderboard`), which the two ids share, and scores both on the same held-out "
        "episodes of the current dynamics. What differs is only how a v0 run trained if it "
        "ran before 2026-12-17 (episodes that passed the CFL limit ended); a run records the "
        "package version, the commit and the env's spec it ran with in its meta.json "
        "(`provenance`; `micropump_env.run_provenance`), so that no later run is ambiguous.",
        "",
        "## Regenerating", "",
        "```bash",
        f"{GENERATOR}                 # every page and this index",
        f"{GENERATOR} --references R.json   # with reference returns",
        "```", "",
        "`tests/test_task_pages.py` fails when the committed pages differ from what the "
        "generator writes.", ""])


# -- references ------------------------------------------------------------------------------
def load_references(path: str | Path, ids: Sequence[str]) -> dict:
    """The reference returns file, checked: {env_id: {policy: {"mean": x, "ci95": [lo, hi],
    "episodes": n}}} with known ids, finite numbers, lo <= hi and n >= 1 (ValueError)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--references {path}: cannot read a JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--references {path}: must be a JSON object {{env_id: {{policy: "
                         "{mean, ci95, episodes}}}}")
    for env_id, policies in data.items():
        if env_id not in ids:
            raise ValueError(f"--references {path}: unknown env id {env_id!r}; the ids are "
                             f"{', '.join(ids)}")
        if not isinstance(policies, dict):
            raise ValueError(f"--references {path}: {env_id} must map policies to results")
        for policy, r in policies.items():
            where = f"--references {path}: {env_id} / {policy}"
            try:
                mean, (lo, hi), n = float(r["mean"]), map(float, r["ci95"]), r["episodes"]
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{where}: need {{\"mean\": x, \"ci95\": [lo, hi], "
                                 "\"episodes\": n}") from None
            if not all(map(math.isfinite, (mean, lo, hi))) or lo > hi:
                raise ValueError(f"{where}: mean and ci95 must be finite with lo <= hi")
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ValueError(f"{where}: episodes must be an integer >= 1")
    return data


# -- writing ---------------------------------------------------------------------------------
def render_all(references: dict | None = None, calibrate: bool = False,
               ids: Sequence[str] | None = None) -> dict[str, str]:
    """{file name: Markdown} of every page and the index (``ids``: a subset of the pages, no
    index unless all)."""
    wanted = list(ids) if ids is not None else task_ids()
    base = build(BASE_ID, calibrate)
    facts = {BASE_ID: base}
    try:
        for env_id in wanted:
            if env_id not in facts:
                facts[env_id] = build(env_id, calibrate)
        pages = {f"{i}.md": render_page(facts[i], base, references) for i in wanted}
        if ids is None:
            pages["index.md"] = render_index([facts[i] for i in wanted], base)
    finally:
        for f in facts.values():
            f.env.close()
    return pages


def stale_pages(folder: str | Path, references: str | Path | None = None,
                calibrate: bool = False) -> list[str]:
    """The page names of ``folder`` that differ from a fresh generation (or are missing, or
    are there but no longer generated)."""
    refs = load_references(references, task_ids()) if references else None
    pages = render_all(refs, calibrate)
    folder = Path(folder)
    have = {p.name for p in folder.glob("*.md")}
    return sorted(name for name in set(pages) | have
                  if name not in pages or name not in have
                  or (folder / name).read_text(encoding="utf-8") != pages[name])


def write_pages(out: str | Path, references: str | Path | None = None,
                calibrate: bool = False) -> list[Path]:
    """Write every page and the index into ``out``; returns the paths written."""
    refs = load_references(references, task_ids()) if references else None
    pages = render_all(refs, calibrate)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in pages.items():
        path = folder / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (``--help``)."""
    parser = argparse.ArgumentParser(
        prog="python docs/_scripts/gen_task_pages.py",
        description="Write the task page of every registered micropump_env environment (and "
                    "an index with the difficulty ladder) as Markdown, read off the "
                    "environments as gym.make builds them.")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", help="folder for the pages (docs/envs)")
    where.add_argument("--check", metavar="DIR", help="write nothing; exit 1 naming the pages "
                       "of DIR that differ from a fresh generation (what CI runs on docs/envs)")
    parser.add_argument("--references", metavar="PATH",
                        help="JSON {env_id: {policy: {\"mean\": x, \"ci95\": [lo, hi], "
                             "\"episodes\": n}}} for the 'Reference returns' sections "
                             "(default: 'not measured yet')")
    parser.add_argument("--calibrate", action="store_true",
                        help="build the peristaltic envs exactly as gym.make(id) does, "
                             "calibrating P where it is not cached (case I: ~45 s); the pages "
                             "are the same")
    args = parser.parse_args(argv)
    try:
        if args.check:
            stale = stale_pages(args.check, args.references, args.calibrate)
            for name in stale:
                print(f"{Path(args.check) / name}: stale; regenerate with {GENERATOR}",
                      file=sys.stderr)
            return 1 if stale else 0
        written = write_pages(args.out, args.references, args.calibrate)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0


__all__ = ["BASE_ID", "CONFIGS", "GEAR_ID", "GENERATOR", "PLACEHOLDER_P", "TaskFacts", "anchor",
           "boundary_probes", "build", "config_defaults", "constructor_arguments",
           "current_ids", "load_references", "main", "ranges_for", "references_of",
           "render_all", "render_deprecated_page", "render_index", "render_page",
           "stale_pages", "task_ids", "write_pages"]


if __name__ == "__main__":
    sys.exit(main())

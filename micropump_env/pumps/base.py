"""What a pump is: fluid and FCM particles on a mesh, advanced step by step, with the flux
history Q(t) and state snapshots. ``PeristalticPump`` and ``GearPump`` build on it.

Units: um, s, rho = 1 (forces in um^4/s^2). Flux Q = (1/L1) int u1 dV (um^3/s).
"""

from __future__ import annotations

import copy
import dataclasses
import numbers
from collections.abc import Callable

import numpy as np

from solvers.fcm import FCMSimulation, Particles
from solvers.sem import CFLError, ExtrudedMesh, Operators, check_order

_OPERATORS: dict = {}
_SETTLED: dict = {}
WARM_START_SEED = 0  # seed of the thermal noise while a settled state is made (kT > 0)


def shared_operators(key: tuple, build: Callable[[], ExtrudedMesh]) -> Operators:
    """Operators (and through them the cached factorizations) shared by every pump on the same
    mesh; ``key`` names the mesh, ``build`` makes it the first time."""
    ops = _OPERATORS.get(key)
    if ops is None:
        ops = Operators(build())
        _OPERATORS[key] = ops
    return ops


# -- checks of configuration values (shared by the pump configurations) ---------------------
def check_real(name: str, value, what: str, low: float | None = None, strict: bool = False,
               unit: str = "", none_means: str | None = None) -> float | None:
    """``value`` as a float, or ValueError naming ``name`` and the allowed range unless it is a
    finite real number (> ``low`` when ``strict``, >= ``low`` otherwise, any when ``low`` is
    None). ``None`` passes (and is returned) when ``none_means`` says what it stands for."""
    if value is None and none_means is not None:
        return None
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)
    ok = ok and bool(np.isfinite(value))
    if ok and low is not None:
        ok = bool(value > low) if strict else bool(value >= low)
    if not ok:
        bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"
        unit = f" ({unit})" if unit else ""
        alt = f", or None {none_means}" if none_means is not None else ""
        raise ValueError(f"{name}={value!r}: {what} must be a finite number{bound}{unit}{alt}")
    return float(value)


def check_int(name: str, value, minimum: int, what: str) -> int:
    """``value`` as an int, or ValueError naming ``name`` unless it is an integer >=
    ``minimum`` (booleans and strings are refused)."""
    if isinstance(value, bool | np.bool_ | str | bytes):
        raise ValueError(f"{name}={value!r}: {what} must be an integer >= {minimum}")
    return check_order(value, minimum, name, what)


def check_choice(name: str, value, valid: tuple, default: str | None = None) -> None:
    """ValueError naming ``name`` and listing ``valid`` unless ``value`` is one of them
    (``default``: what None means, when None is allowed)."""
    if value is None and default is not None:
        return
    if not (isinstance(value, str) and value in valid):
        alt = f", or None ({default})" if default is not None else ""
        raise ValueError(f"{name}={value!r}: unknown; must be one of {', '.join(valid)}{alt}")


def plain(value):
    """``value`` with tuples and arrays as lists and numpy scalars as Python numbers (what a
    configuration record holds, comparable with ``==``)."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def first_difference(ours, theirs, path: str) -> tuple[str, object, object] | None:
    """The first place (a dotted path below ``path``) where two ``plain`` records differ, with
    the two values there; None when they are equal."""
    if isinstance(ours, dict) and isinstance(theirs, dict):
        for k in [*ours, *(k for k in theirs if k not in ours)]:
            if k not in theirs or k not in ours:
                return (f"{path}.{k}", ours.get(k, "<missing>"), theirs.get(k, "<missing>"))
            d = first_difference(ours[k], theirs[k], f"{path}.{k}")
            if d is not None:
                return d
        return None
    return None if ours == theirs else (path, ours, theirs)


def foreign_snapshot(diff: tuple[str, object, object], what: str) -> ValueError:
    """The error of a snapshot taken on another configuration (``diff`` from
    ``first_difference``)."""
    path, ours, theirs = diff
    return ValueError(f"snapshot of another configuration: {path} is {theirs!r} in the "
                      f"snapshot but {ours!r} in this {what}; set_state takes only a get_state "
                      f"snapshot of a {what} of the same configuration (pump class, every "
                      "configuration field, mesh, particle count, time step)")


def check_keys(state, keys: tuple, what: str) -> None:
    """ValueError unless ``state`` is a dict holding ``keys`` (a ``get_state`` snapshot)."""
    if not isinstance(state, dict):
        raise ValueError(f"snapshot: must be the dict returned by {what}.get_state, got "
                         f"{type(state).__name__}")
    missing = [k for k in keys if k not in state]
    if missing:
        raise ValueError(f"snapshot: lacks the keys {', '.join(map(repr, missing))}; must be "
                         f"the dict returned by {what}.get_state (keys {', '.join(keys)})")


def check_thermal(kT, peclet) -> None:
    """ValueError unless ``kT`` (>= 0, um^5/s^2) and ``peclet`` (> 0 or None) are valid and not
    both set."""
    check_real("kT", kT, "the thermal energy per unit density", 0, unit="um^5/s^2")
    check_real("peclet", peclet, "the Peclet number (drive force x a / kT)", 0, strict=True,
               none_means="for kT as given")
    if peclet is not None and kT:
        raise ValueError(f"kT={kT!r} and peclet={peclet!r}: give one of them (peclet sets "
                         "kT = force x a / peclet)")


def thermal_energy(kT: float, peclet: float | None, force: float, a: float) -> float:
    """kT (um^5/s^2) of a pump whose drive force scale is ``force`` (um^4/s^2) and particle
    radius ``a`` (um): ``kT`` itself, or force a / peclet when ``peclet`` is given."""
    return float(force * a / peclet) if peclet is not None else float(kT)


def with_steps_advice(exc: CFLError, steps_per_period: int) -> CFLError:
    """The CFL failure ``exc`` of a pump's fluid, its message completed with what it means for
    the pump's parameters: the ``steps_per_period`` (which sets dt = period /
    steps_per_period) that would have passed the failed step."""
    if exc.cfl is None or not exc.cfl_max:
        return exc
    need = int(np.ceil(steps_per_period * exc.cfl / exc.cfl_max))
    return CFLError(f"{exc} (steps_per_period={steps_per_period} sets dt here; "
                    f"steps_per_period >= {need} would pass this step)", exc.cfl, exc.cfl_max)


class Pump:
    """Base of the pumps. Subclasses set ``cfg``, ``ops``, ``dt``, ``steps_per_period`` and
    ``omega``, build ``particles`` and ``sim`` in ``reset``, and may hook ``_before_step`` /
    ``_after_step`` and add to the snapshot through ``_extra_state`` / ``_set_extra_state``."""

    cfg: object
    ops: Operators
    dt: float
    steps_per_period: int
    particles: Particles
    sim: FCMSimulation
    kT: float = 0.0  # thermal energy per unit density (um^5/s^2); 0: deterministic
    rng: np.random.Generator | None = None  # the thermal noise's generator (an env sets it)

    @property
    def force_scale(self) -> float:
        """The drive force scale (um^4/s^2) the Peclet number is measured with."""
        raise NotImplementedError

    def drive_forces(self) -> np.ndarray:
        """The drive force on each particle now (Np, 3; um^4/s^2)."""
        raise NotImplementedError

    @property
    def peclet(self) -> float:
        """Pe = force_scale a / kT (infinite without thermal noise)."""
        return float(self.force_scale * self.cfg.a / self.kT) if self.kT else float("inf")

    def _thermal_rng(self) -> np.random.Generator | None:
        if self.kT and self.rng is None:
            self.rng = np.random.default_rng()
        return self.rng

    @property
    def mesh(self) -> ExtrudedMesh:
        return self.ops.mesh

    @property
    def omega(self) -> float:
        """Drive frequency (rad/s)."""
        return float(self.cfg.omega)

    @property
    def period(self) -> float:
        """Drive period T (s)."""
        return float(self.cfg.period)

    @property
    def a3omega(self) -> float:
        """The flux unit a^3 omega (um^3/s)."""
        return float(self.cfg.a**3 * self.cfg.omega)

    @property
    def t(self) -> float:
        """Simulated time (s)."""
        return self.sim.ns.t

    def _start_histories(self) -> None:
        self.t_hist: list[float] = []
        self.Q_hist: list[float] = []

    # -- running ---------------------------------------------------------------------------
    def _before_step(self) -> None:
        pass

    def _after_step(self) -> None:
        pass

    def advance(self, n_steps: int) -> np.ndarray:
        """Advance ``n_steps`` fluid steps; returns the Q samples (um^3/s) of these steps. A
        step past the CFL limit is cut into sub-steps by the fluid (``substeps``: their count
        over these steps); one that sub-steps cannot make pass raises ``CFLError`` naming the
        ``steps_per_period`` that would."""
        out = np.empty(int(n_steps))
        self.substeps = 0
        for k in range(int(n_steps)):
            self._before_step()
            try:
                self.sim.step()
                self.substeps += self.sim.ns.substeps
            except CFLError as exc:
                raise with_steps_advice(exc, self.steps_per_period) from None
            out[k] = self.sim.ns.flux()
            self.t_hist.append(self.t)
            self.Q_hist.append(out[k])
            self._after_step()
        return out

    def run_periods(self, periods: float) -> None:
        """Advance a whole number of fluid steps closest to ``periods`` drive periods."""
        self.advance(int(round(periods * self.steps_per_period)))

    def mean_Q(self, last_periods: int) -> float:
        """Time average of Q over the last ``last_periods`` whole periods (um^3/s)."""
        if int(last_periods) != last_periods or last_periods < 1:
            raise ValueError(f"last_periods={last_periods!r}: must be an integer >= 1")
        n = int(last_periods) * self.steps_per_period
        if n > len(self.Q_hist):
            ran = len(self.Q_hist) / self.steps_per_period
            raise ValueError(f"last_periods={last_periods}: needs {n} flux samples, the pump "
                             f"has {len(self.Q_hist)} ({ran:.3g} periods)")
        return float(np.mean(self.Q_hist[-n:]))

    def Q_over_a3omega(self, last_periods: int) -> float:
        """``mean_Q`` in units of a^3 omega."""
        return self.mean_Q(last_periods) / self.a3omega

    # -- snapshots -------------------------------------------------------------------------
    STATE_KEYS = ("config", "sim", "t_hist", "Q_hist", "extra")

    def config_record(self) -> dict:
        """What a snapshot must match to be restored here: the pump class, every field of the
        (resolved) configuration, the mesh fingerprint, the particle count and the time
        step."""
        return {"pump": type(self).__name__, "cfg": plain(dataclasses.asdict(self.cfg)),
                "mesh": self.ops.key, "n_particles": int(self.particles.n),
                "dt": float(self.dt)}

    def get_state(self) -> dict:
        """A snapshot (copies) from which ``set_state`` continues identically: fluid, particles,
        flux history and the pump's own drive state, and the configuration they belong to
        (with thermal noise, given the same state of ``rng``: the env's snapshot carries it)."""
        return {"config": self.config_record(), "sim": self.sim.get_state(),
                "t_hist": list(self.t_hist), "Q_hist": list(self.Q_hist),
                "extra": copy.deepcopy(self._extra_state())}

    def check_state(self, state) -> None:
        """ValueError (naming the first difference) unless ``state`` is a ``get_state``
        snapshot of a pump of this configuration, with the arrays this pump holds."""
        check_keys(state, self.STATE_KEYS, "Pump")
        diff = first_difference(self.config_record(), plain(state["config"]), "config")
        if diff is not None:
            raise foreign_snapshot(diff, "pump")
        sim = state["sim"]
        check_keys(sim, ("fluid", "particles", "V", "Omega", "E", "S", "V_prev"), "FCMSimulation")
        self.sim.ns.check_state(sim["fluid"])  # the fluid's snapshot checks itself
        check_keys(sim["particles"], ("Y", "stations", "F_restore", "T_restore"), "Particles")
        shapes = {"sim.particles.Y": (sim["particles"]["Y"], self.particles.Y)}
        for name, (theirs, ours) in shapes.items():
            if np.shape(theirs) != np.shape(ours):
                raise ValueError(f"snapshot: {name} has shape {np.shape(theirs)}, this pump "
                                 f"needs {np.shape(ours)}")
        check_keys(state["extra"], tuple(self._extra_state()), type(self).__name__)

    def set_state(self, state: dict) -> None:
        """Continue from a ``get_state`` snapshot of a pump of the same configuration; a
        foreign or malformed snapshot is refused (``check_state``) before anything changes."""
        self.check_state(state)
        self.sim.set_state(state["sim"])
        self.t_hist, self.Q_hist = list(state["t_hist"]), list(state["Q_hist"])
        self._set_extra_state(copy.deepcopy(state["extra"]))

    # -- the settled state of the paper's drive (warm starts) ------------------------------
    @property
    def transient_periods(self) -> int:
        """Drive periods after which the paper's drive has settled (the start-up transient
        a period-mean flux skips)."""
        return 1

    def fresh_copy(self) -> Pump:
        """A new pump of this configuration, reset, with the paper's drive."""
        return type(self)(self.cfg)

    def settled_state(self) -> dict:
        """A snapshot of this configuration after ``transient_periods`` periods of the paper's
        drive from rest (made once per configuration in this process, thermal noise from
        ``WARM_START_SEED``): what a warm-started episode starts from."""
        import json

        key = json.dumps(plain(self.config_record()), sort_keys=True)
        if key not in _SETTLED:
            warm = self.fresh_copy()
            if warm.kT:
                warm.rng = np.random.default_rng(WARM_START_SEED)
                warm.reset()
            warm.run_periods(warm.transient_periods)
            _SETTLED[key] = warm.get_state()
        return copy.deepcopy(_SETTLED[key])

    def _extra_state(self) -> dict:
        return {}

    def _set_extra_state(self, extra: dict) -> None:
        pass

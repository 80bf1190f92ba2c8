"""What a pump is: fluid and FCM particles on a mesh, advanced step by step. ``BatchPump`` is
the implementation, B pumps of one configuration in lockstep over the batched fluid and
particles of ``solvers`` (``BatchFCMSimulation``); ``Pump`` is one pump, its B = 1 case, with
the flux history Q(t). ``PeristalticPump`` and ``GearPump`` (and their batches) build on them.
Snapshots of a pump of a batch and of a single pump are the same object.

Units: um, s, rho = 1 (forces in um^4/s^2). Flux Q = (1/L1) int u1 dV (um^3/s).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import numbers
from collections.abc import Callable

import numpy as np

from solvers.backend import detached, host_floats, namespace, to_numpy
from solvers.delegate import delegate
from solvers.fcm import BatchFCMSimulation, FCMBatch, FCMSimulation, Particles
from solvers.sem import CFLError, ExtrudedMesh, Holder, Operators, check_order

from ..arguments import check_field
from .state import PumpBatch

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


def check_thermal(config) -> None:
    """ValueError unless the ``kT`` and ``peclet`` of the pump configuration ``config`` are
    in the ranges its fields declare and not both set."""
    kT, peclet = check_field(config, "kT"), check_field(config, "peclet")
    if peclet is not None and kT:
        raise ValueError(f"kT={config.kT!r} and peclet={config.peclet!r}: give one of them "
                         "(peclet sets kT = force x a / peclet)")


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


def flushed(record: tuple[list, list]) -> list[float]:
    """The list of host floats of a per-step ``record`` (values, pending): the pending values
    (numpy scalars, or 0-d tensors of the torch backend: brought to the host together, one
    transfer) appended to the values first."""
    done, pending = record
    if pending:
        done.extend(host_floats(pending))
        pending.clear()
    return done


def _sim_of(value: PumpBatch):
    return value.sim


def _with_sim(value: PumpBatch, sim) -> PumpBatch:
    return value.replace(sim=sim)


def drive_field(name: str, doc: str) -> property:
    """A drive array of the pumps' state (``PumpBatch.drive[name]``) as a property: read from
    the current state, set by replacing it (the backend's array)."""
    def get(self):
        return self.holder.value.drive[name]

    def put(self, value) -> None:
        self.value = self.value.replace(**{name: self._as_drive(value)})

    return property(get, put, doc=doc)


class BatchPump:
    """B pumps of one configuration advanced in lockstep. Each pump has its own drive, particle
    state and time; a pump that fails in a step (blow-up, a particle leaving the fluid) is
    reported with its exception and the others go on. Subclasses set ``cfg``, ``ops``,
    ``dt``, ``steps_per_period``, ``kT``, ``B`` and ``sim`` (a ``BatchFCMSimulation``),
    define ``reset``, ``force_scale`` and the drive law (``drive_law``, with the drive's own
    arrays ``DRIVE_FIELDS`` in the state and ``_drive_step`` advancing them), and may hook
    ``_after_step`` and add per-pump drive state to snapshots (``_extra_state`` /
    ``_set_extra_state``). ``KIND`` names the pump in snapshots (the single pump's class).

    The pumps' state is a value, a ``PumpBatch`` (``value``): ``step_state(value) -> (value,
    failed)`` is the step as a function; the pumps hold the current value (``holder``), which
    ``step`` advances, and show its parts: ``state`` (the simulations'), the drive's arrays
    by name, ``Q``."""

    KIND = "Pump"
    B: int
    cfg: object
    ops: Operators
    dt: float
    steps_per_period: int
    sim: BatchFCMSimulation
    kT: float = 0.0  # thermal energy per unit density (um^5/s^2); 0: deterministic
    on_step: Callable[[np.ndarray], None] | None = None  # called after every step (B = 1 view)
    DRIVE_FIELDS: tuple[str, ...] = ()  # the drive's own arrays in the state
    holder: Holder  # the current ``PumpBatch``

    def _init_state(self) -> None:
        """The holder of the current state, before anything is set (subclasses call it
        first)."""
        self.holder = Holder(PumpBatch(None, dict.fromkeys(self.DRIVE_FIELDS)))

    @property
    def value(self) -> PumpBatch:
        """The pumps' current state (``PumpBatch``), a value every step replaces."""
        return self.holder.value

    @value.setter
    def value(self, value: PumpBatch) -> None:
        self.holder.value = value

    @property
    def state(self) -> FCMBatch:
        """The current state of the pumps' simulations (``FCMBatch``: fluid and particles)."""
        return self.holder.value.sim

    @state.setter
    def state(self, sim: FCMBatch) -> None:
        self.holder.value = self.holder.value.replace(sim=sim)

    @property
    def Q(self):
        """(B,) the flux after the last step (um^3/s; a tensor on torch; None before the
        first)."""
        return self.holder.value.Q

    def _as_drive(self, value):
        """A drive array as the simulation's backend's (numpy before it is built)."""
        if value is None:
            return None
        sim = getattr(self, "sim", None)
        return np.asarray(value, dtype=float) if sim is None else sim.backend.asarray(value)

    @property
    def ns(self):
        """The batched flows' stepper (``BatchNavierStokes`` or ``BatchThermalFlow``)."""
        return self.sim.ns

    def _use_backend(self, backend: str, device: str | None, dtype: str) -> None:
        """The simulation on ``backend`` (``BatchFCMSimulation.use_backend``), the state
        converted."""
        self.sim.use_backend(backend, device, dtype)
        self.state = self.sim.convert(self.state)

    @property
    def force_scale(self) -> float:
        """The drive force scale (um^4/s^2) the Peclet number is measured with."""
        raise NotImplementedError

    @property
    def peclet(self) -> float:
        """Pe = force_scale a / kT (infinite without thermal noise)."""
        return float(self.force_scale * self.cfg.a / self.kT) if self.kT else float("inf")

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
    def t(self) -> np.ndarray:
        """Simulated time of each pump (B,), s."""
        return self.state.fluid.t

    @property
    def transient_periods(self) -> int:
        """Drive periods after which the paper's drive has settled (the start-up transient
        a period-mean flux skips)."""
        return 1

    def tensors(self) -> dict:
        """The pumps' state as the backend's arrays by name, read only (``PumpBatch.arrays``:
        the simulations' as "sim.NAME", "Q", the drive's): on torch, what carries gradients
        from one step to the next. The order is that in which ``map_state`` visits them."""
        return self.value.arrays()

    def map_state(self, fn: Callable) -> None:
        """Replace every array of the pumps' state by ``fn`` of it (``PumpBatch.map``), e.g.
        ``detached``."""
        self.value = self.value.map(fn)

    def checkpoint(self) -> PumpBatch:
        """The pumps' state, a value from which ``restore`` continues (the arrays themselves:
        no step or reset changes them)."""
        return self.value

    def restore(self, checkpoint: PumpBatch) -> None:
        """Continue from a ``checkpoint`` of these pumps (nothing checked)."""
        self.value = checkpoint

    def detach(self) -> None:
        """Cut the autograd graph of the pumps' state (torch backend), values unchanged:
        every array of ``tensors`` replaced by its detached value, so that the pumps go on
        from the same state and a new graph starts there (truncated backpropagation through
        time). Nothing changes on numpy."""
        self.map_state(detached)

    def differentiate_in(self, nu=None, omega=None) -> None:
        """Make the pumps' steps differentiable (torch backend) in the viscosity ``nu``
        (um^2/s) and/or the drive frequency ``omega`` (rad/s): 0-d tensors holding the
        configuration's values. omega enters through the time step dt = 2 pi / (omega
        steps_per_period) (the drive's phase at each step does not depend on it); the other
        parameters (drive force, trap stiffness, contact force) are held at their resolved
        values (``BatchNavierStokes.differentiate_in``)."""
        held = None if omega is None else float(omega.detach())
        if held is not None and abs(held - self.omega) > 1e-12 * self.omega:
            raise ValueError(f"omega={held!r}: must hold the pumps' omega "
                             f"({self.omega!r}); build the pumps at the value to "
                             "differentiate at")
        dt = None if omega is None else 2 * np.pi / (omega * self.steps_per_period)
        self.ns.differentiate_in(nu=nu, dt=dt)

    def reset(self, which: np.ndarray | None = None, **conditions) -> None:
        """Restart the held pumps ``which`` (default all; ``reset_state``)."""
        self.value = self.reset_state(self.value, which, **conditions)
        self._after_reset(np.arange(self.B) if which is None else np.atleast_1d(which))

    def reset_state(self, value: PumpBatch, which: np.ndarray | None = None, **conditions
                    ) -> PumpBatch:
        """``value`` with the pumps ``which`` (default all) restarted: fluid at rest, the
        particles and the drive's arrays at their start (``conditions``: what a subclass
        takes, e.g. start positions); the other rows as they were."""
        raise NotImplementedError

    def _after_reset(self, idx: np.ndarray) -> None:
        """What a reset of the held pumps ``idx`` clears beside the state (per-step
        outputs)."""

    # -- running ---------------------------------------------------------------------------
    def drive_law(self, drive: dict, t: np.ndarray, Y, V):
        """The drive force (B, Np, 3; um^4/s^2) at times t (B,) on particles at Y with
        velocities V (B, Np, 3), of the drive's arrays ``drive`` (``DRIVE_FIELDS``)."""
        raise NotImplementedError

    def drive(self, t: np.ndarray, Y, V):
        """``drive_law`` of the current drive state."""
        return self.drive_law(self.value.drive, t, Y, V)

    def _drive_step(self, drive: dict) -> dict:
        """The drive's arrays at the new time level of a step (a gear's angles advanced)."""
        return drive

    def _after_step(self) -> None:
        pass

    def step_state(self, value: PumpBatch) -> tuple[PumpBatch, np.ndarray]:
        """One fluid step of every pump from ``value``: returns the new state and the mask
        (B,) of the pumps that failed in it (the new state's ``sim.failures`` say why; their
        particles are where the step found them, their flows at rest). ``value`` itself is
        not changed."""
        drive = self._drive_step(value.drive)
        sim = value.sim
        F = self.drive_law(drive, sim.fluid.t + self.dt, sim.Y, sim.V)  # at the new level
        sim, bad = self.sim.step(sim, external=F)
        return PumpBatch(sim, drive, self.ns.flux(sim.fluid)), bad

    def step(self) -> np.ndarray:
        """One fluid step of every pump (``step_state`` of the current state); returns the
        mask (B,) of the pumps that failed in it (``failure(b)`` says why; their state is
        what the failed step left). ``substeps`` (B,): the fluid steps each pump took (1
        where none was cut); ``Q`` (B,): the flux of each pump after the step (um^3/s; a
        tensor on torch)."""
        self.value, bad = self.step_state(self.value)
        self.substeps = self.state.fluid.substeps.copy()
        self._after_step()
        if self.on_step is not None:
            self.on_step(bad)
        return bad

    def failure(self, b: int, value: PumpBatch | None = None) -> Exception:
        """The exception of pump ``b``'s failure in the step that made ``value`` (default the
        current state; a CFL failure completed with the ``steps_per_period`` that would pass
        it)."""
        exc = (self.value if value is None else value).sim.failures[b]
        if isinstance(exc, CFLError):
            exc = with_steps_advice(exc, self.steps_per_period)
        return exc

    def advance(self, n_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
        """Advance every pump ``n_steps`` fluid steps. Returns the flux Q (n_steps, B) and
        power (n_steps, B) of each step, the step at which each pump failed (B,; -1 if it did
        not) and the exceptions (a list, None where none); ``substeps`` (B,): the fluid steps
        taken, n_steps where none was cut. A failed pump keeps running from rest (its later
        samples are meaningless) until its owner resets it; when every pump has failed the
        steps stop there, each left as its failed step left it."""
        self.value, out = self.advance_state(self.value, n_steps, each=self.record_step)
        self.substeps = out["substeps"]
        return out["Q"], out["power"], out["failed_at"], out["failures"]

    def record_step(self, value: PumpBatch, bad: np.ndarray) -> None:
        """The held pumps' per-step hooks of a step that made ``value`` (``advance_state``'s
        ``each``): the value held, ``substeps``, ``_after_step``, ``on_step``."""
        self.value = value
        self.substeps = value.sim.fluid.substeps.copy()
        self._after_step()
        if self.on_step is not None:
            self.on_step(bad)

    def advance_state(self, value: PumpBatch, n_steps: int,
                      each: Callable[[PumpBatch, np.ndarray], None] | None = None
                      ) -> tuple[PumpBatch, dict]:
        """``n_steps`` fluid steps of every pump from ``value`` (``step_state``), a function
        of it: returns the state after them and ``out``: the flux ``Q`` and ``power``
        (n_steps, B) of each step, the step at which each pump failed ``failed_at`` (B,; -1 if
        it did not), the exceptions ``failures`` (a list, None where none) and ``substeps``
        (B,), the fluid steps taken. A failed pump is restarted (``reset_state``) and keeps
        running from rest (its later samples are meaningless); when every pump has failed the
        steps stop there. ``each(value, failed)``, where given, sees every step's state."""
        n = int(n_steps)
        Q, power = [], []  # the backend's arrays (on torch: differentiable)
        failed_at = np.full(self.B, -1, dtype=np.int64)
        failures: list = [None] * self.B
        total = np.zeros(self.B, dtype=np.int64)
        for k in range(n):
            value, bad = self.step_state(value)
            if each is not None:
                each(value, bad)
            total += value.sim.fluid.substeps
            Q.append(value.Q)
            power.append(value.sim.power)
            if not bad.any():
                continue
            for b in np.nonzero(bad & (failed_at < 0))[0]:
                failures[b] = self.failure(b, value)
                failed_at[b] = k
            if (failed_at >= 0).all():
                break
            value = self.reset_state(value, np.nonzero(bad)[0])  # kept finite meanwhile
        xp = namespace(Q[0])  # the steps not taken (all pumps failed: never read) as NaN
        pad = [xp.full_like(Q[0], float("nan"))] * (n - len(Q))
        return value, {"Q": xp.stack(Q + pad), "power": xp.stack(power + pad),
                       "failed_at": failed_at, "failures": failures, "substeps": total}

    # -- snapshots -------------------------------------------------------------------------
    STATE_KEYS = ("config", "sim", "t_hist", "Q_hist", "extra")

    def config_record(self) -> dict:
        """What a snapshot must match to be restored here: the pump kind, every field of the
        (resolved) configuration, the mesh fingerprint, the particle count and the time
        step."""
        return {"pump": self.KIND, "cfg": plain(dataclasses.asdict(self.cfg)),
                "mesh": self.ops.key, "n_particles": int(self.sim.n), "dt": float(self.dt)}

    def get_state(self, i: int) -> dict:
        """A snapshot (copies) of pump ``i`` from which ``set_state`` continues identically,
        here or in a single pump or another batch of this configuration: the simulation (an
        ``FCMState``), the pump's drive state and the configuration they belong to (the flux
        history is the single pump's: empty here)."""
        return {"config": self.config_record(), "sim": self.state.row(i), "t_hist": [],
                "Q_hist": [], "extra": copy.deepcopy(self._extra_state(i))}

    def check_state(self, state) -> None:
        """ValueError (naming the first difference) unless ``state`` is a ``get_state``
        snapshot of a pump of this configuration; each level's snapshot checks itself."""
        check_keys(state, self.STATE_KEYS, self.KIND)
        diff = first_difference(self.config_record(), plain(state["config"]), "config")
        if diff is not None:
            raise foreign_snapshot(diff, "pump")
        self.sim.check_state(state["sim"])
        check_keys(state["extra"], tuple(self._extra_state(0)), self.KIND)

    def set_state(self, i: int, state: dict) -> None:
        """Continue pump ``i`` from a ``get_state`` snapshot of this configuration (of a pump
        of a batch or of a single pump); refused (``check_state``) before anything changes."""
        self.check_state(state)
        self.state = self.sim.set_state(self.state, i, state["sim"])
        self._set_extra_state(i, copy.deepcopy(state["extra"]))

    def _extra_state(self, i: int) -> dict:
        return {}

    def _set_extra_state(self, i: int, extra: dict) -> None:
        pass

    # -- the settled state of the paper's drive (warm starts) ------------------------------
    def fresh_copy(self, batch: int = 1) -> BatchPump:
        """New pumps of this configuration (``batch`` of them), reset, with the paper's
        drive."""
        return type(self)(batch, self.cfg)

    def settled_state(self) -> dict:
        """A snapshot of this configuration after ``transient_periods`` periods of the paper's
        drive from rest, with its flux history (made once per configuration in this process,
        thermal noise from ``WARM_START_SEED``): what a warm-started episode starts from."""
        key = json.dumps(plain(self.config_record()), sort_keys=True)
        if key not in _SETTLED:
            warm = self.fresh_copy()
            if warm.kT:
                warm.ns.rngs = [np.random.default_rng(WARM_START_SEED)]
            t_hist, Q_hist = [], []
            for _ in range(warm.transient_periods * warm.steps_per_period):
                if warm.step()[0]:
                    raise warm.failure(0)
                t_hist.append(float(warm.t[0]))
                Q_hist.append(float(to_numpy(warm.Q)[0]))
            state = warm.get_state(0)
            state["t_hist"], state["Q_hist"] = t_hist, Q_hist
            _SETTLED[key] = state
        return copy.deepcopy(_SETTLED[key])


@delegate("batch", ("P", "a3omega", "centres", "detach", "differentiate_in", "drag", "dt",
                    "force_scale", "kT", "mesh", "ns", "omega", "ops", "peclet", "period",
                    "phases", "spring", "stations", "steps_per_period", "transient_periods"))
class Pump:
    """One pump: the B = 1 case of a ``BatchPump`` (``batch``), with the interface of a single
    simulation (``sim`` an ``FCMSimulation``, ``particles`` its ``Particles``, ``t`` a float)
    and the flux history Q(t). Subclasses build ``batch`` and call ``_bind``; the
    configuration they show (``DELEGATED``: ``ops``, ``dt``, ``steps_per_period``, ``kT``,
    ``force_scale``, ...) is the batch's, and ``cfg`` is the batch's configuration."""

    batch: BatchPump
    sim: FCMSimulation
    particles: Particles
    rng: np.random.Generator | None = None  # the thermal noise's generator (an env sets it)

    @property
    def cfg(self):
        return self.batch.cfg

    @cfg.setter
    def cfg(self, value) -> None:  # an env's per-episode conditions (trap stiffness)
        self.batch.cfg = value

    @property
    def t(self) -> float:
        """Simulated time (s)."""
        return float(self.batch.t[0])

    @property
    def Q(self) -> float:
        """The flux now, Q = (1/L1) int u1 dV (um^3/s)."""
        return float(to_numpy(self.batch.ns.flux(self.batch.state.fluid))[0])

    def _bind(self) -> None:
        """The single simulation over the batch's row, and empty histories."""
        sim = self.batch.sim
        self.particles = sim.template
        self.sim = FCMSimulation.view(sim, self.particles,
                                      Holder.part(self.batch.holder, _sim_of, _with_sim))
        self.batch.on_step = self._record
        self.reset_histories()

    def reset_histories(self) -> None:
        """Empty flux history (and the pump's own per-step records)."""
        self.t_hist: list[float] = []
        self.Q_hist = []

    @property
    def Q_hist(self) -> list[float]:
        """Q after every step recorded (um^3/s); the values of the torch backend come to the
        host when this is read, not at every step."""
        return flushed(self._Q_record)

    @Q_hist.setter
    def Q_hist(self, values) -> None:
        self._Q_record = ([float(q) for q in values], [])

    def _record(self, bad: np.ndarray) -> None:
        """After each step of the batch, whoever drives it: the histories."""
        if not bad[0]:
            self.t_hist.append(self.t)
            self._Q_record[1].append(detached(self.batch.Q[0]))  # no graph kept alive
            self._after_step()

    def _thermal_rng(self) -> np.random.Generator | None:
        if self.kT and self.rng is None:
            self.rng = np.random.default_rng()
        return self.rng

    def _restart(self, **kwargs) -> None:
        """The batch's reset with this pump's noise generator, and empty histories."""
        if self.kT:
            ns = self.batch.ns
            if ns.rngs is None:
                ns.rngs = [self._thermal_rng()]
            else:  # the list an env's control shares
                ns.rngs[0] = self._thermal_rng()
        self.batch.reset(**kwargs)
        self.reset_histories()

    def drive_forces(self) -> np.ndarray:
        """The drive force on each particle now (Np, 3; um^4/s^2)."""
        b = self.batch
        return b.drive(b.t, b.state.Y, b.state.V)[0]

    # -- running ---------------------------------------------------------------------------
    def _after_step(self) -> None:
        pass

    def advance(self, n_steps: int) -> np.ndarray:
        """Advance ``n_steps`` fluid steps; returns the Q samples (um^3/s) of these steps. A
        step past the CFL limit is cut into sub-steps by the fluid (``substeps``: their count
        over these steps); a failure raises its exception (``CFLError`` naming the
        ``steps_per_period`` that would pass, ``ParticleError``, ...), leaving the pump as
        the failed step left it."""
        self.substeps = 0
        for _ in range(int(n_steps)):
            if self.batch.step()[0]:  # recorded by _record
                raise self.batch.failure(0)
            self.substeps += int(self.batch.substeps[0])
        return np.array(self.Q_hist[len(self.Q_hist) - int(n_steps):], dtype=float)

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
    def config_record(self) -> dict:
        return self.batch.config_record()

    def get_state(self) -> dict:
        """A snapshot (copies) from which ``set_state`` continues identically: fluid, particles,
        flux history and the pump's own drive state, and the configuration they belong to
        (with thermal noise, given the same state of ``rng``: the env's snapshot carries it);
        the object a batch's ``get_state(i)`` gives."""
        state = self.batch.get_state(0)
        state["t_hist"], state["Q_hist"] = list(self.t_hist), list(self.Q_hist)
        state["extra"].update(copy.deepcopy(self._history_state()))
        return state

    def check_state(self, state) -> None:
        """ValueError (naming the first difference) unless ``state`` is a ``get_state``
        snapshot of a pump of this configuration."""
        self.batch.check_state(state)

    def set_state(self, state: dict) -> None:
        """Continue from a ``get_state`` snapshot of a pump of the same configuration (single
        or of a batch); a foreign or malformed snapshot is refused before anything changes."""
        self.batch.set_state(0, state)
        self.t_hist, self.Q_hist = list(state["t_hist"]), list(state["Q_hist"])
        self._set_history_state(copy.deepcopy(state["extra"]))

    def _history_state(self) -> dict:
        """What the single pump records beyond the batch's state (per-step histories)."""
        return {}

    def _set_history_state(self, extra: dict) -> None:
        pass

    def fresh_copy(self) -> Pump:
        """A new pump of this configuration, reset, with the paper's drive."""
        return type(self)(self.cfg)

    def settled_state(self) -> dict:
        """``BatchPump.settled_state`` of this configuration."""
        return self.batch.settled_state()


__all__ = ["BatchPump", "Pump", "WARM_START_SEED", "check_choice", "check_int", "check_keys",
           "check_real", "check_thermal", "drive_field", "first_difference", "flushed",
           "foreign_snapshot", "plain", "shared_operators", "thermal_energy", "with_steps_advice"]

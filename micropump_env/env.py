"""What the pump environments share: the control loop over B pumps (``PumpControl``: actions
to drives, the fluid steps of a control interval, observation, reward, termination on
blow-up or violated constraints, resets with seeded start jitter and drawn conditions), and
the single Gymnasium env over it (``PumpEnv``, B = 1: snapshots, rendering). The vector envs
(``micropump_env.vector``) run the same control loop with B pumps. The env step is
``PumpControl.step``."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from solvers.backend import BACKENDS, DTYPES, namespace, to_numpy
from solvers.fcm import ParticleError
from solvers.sem import CFLError, SimulationBlowUpError, StokesConvergenceError

from .arguments import Range
from .control import check_actions, control_attributes, observe, reward_terms
from .pumps import BatchPump, Pump
from .pumps.base import check_keys, first_difference, foreign_snapshot, plain
from .pumps.state import PumpBatch
from .registration import TaskSpec

FAILURES = (CFLError, SimulationBlowUpError, ParticleError, StokesConvergenceError,
            FloatingPointError)
CONTROL_INTERVALS_PER_PERIOD = 16  # default control interval T/16
START_JITTER = 0.02  # um: half-width of the uniform x2 perturbation of the start positions

# The allowed values of the control loop's arguments (``PumpControl`` checks them, the task
# pages state them): declared once here
CONTROL_ARGUMENTS = {
    "control_interval": Range(what="the control interval", low=0, low_strict=True, unit="s",
                              text="a whole multiple of the fluid time step "
                                   "dt = T / steps_per_period",
                              none=f"T / {CONTROL_INTERVALS_PER_PERIOD}"),
    "direction": Range(choices=(-1, 1), text="the rewarded pumping direction along x1; -1: "
                                             "toward -x1"),
    "power_cost": Range(what="the weight of the mean power in the reward", low=0),
    "start_jitter": Range(what="the half-width of the start jitter", low=0, unit="um"),
    "warm_start": Range(choices=(True, False)),
}
# where the simulation's arrays live (checked by solvers.backend, from the same tuples)
BACKEND_ARGUMENTS = {
    "backend": Range(choices=BACKENDS, text="where the simulation's arrays live; torch is "
                                            "differentiable (docs/gradients.md)"),
    "device": Range(text="a torch device: 'cpu', 'cuda', 'cuda:1'", none="'cpu'"),
    "dtype": Range(choices=DTYPES, text="floating point; float32 on torch only"),
}
RENDER_MODE = Range(choices=("rgb_array",), none="no rendering")


class PumpControl:
    """The control loop of B pump environments over one ``BatchPump``: each environment has
    its own random stream (``rngs``: start jitter, drawn conditions, thermal noise), last
    flux and clip count. Subclasses map actions to drives (``with_actions``), say what the
    observed particle offsets are measured from (``reference_positions``) and may draw
    per-episode conditions (``draw_conditions``)."""

    def __init__(self, pump: BatchPump, n_actions: int, power_scale: float,
                 control_interval: float | None = None, direction: int = -1,
                 power_cost: float = 0.0, start_jitter: float = START_JITTER,
                 warm_start: bool = False) -> None:
        """
        Args:
            pump: the B simulations, built.
            n_actions: number of action channels (each in [-1, 1]).
            power_scale: the unit of the power cost (um^4/s^2 * um/s).
            control_interval: seconds an action is held; a multiple of the pump's fluid time
                step (default T / ``CONTROL_INTERVALS_PER_PERIOD``).
            direction: pumping direction rewarded, -1 (toward -x1) or +1.
            power_cost: weight of the mean power F.V + T.Omega (in units of ``power_scale``)
                subtracted from the reward, >= 0.
            start_jitter: half-width (um) of the uniform x2 perturbation of the start positions
                drawn at every reset, >= 0.
            warm_start: start every episode from the settled state of the paper's drive
                (``BatchPump.settled_state``: after its start-up transient) instead of rest.
        """
        arg = CONTROL_ARGUMENTS
        self.direction = int(arg["direction"].check("direction", direction))
        self.power_cost = arg["power_cost"].check("power_cost", power_cost)
        self.start_jitter = arg["start_jitter"].check("start_jitter", start_jitter)
        self.warm_start = bool(arg["warm_start"].check("warm_start", warm_start))
        self.power_scale = float(power_scale)
        interval = arg["control_interval"].check("control_interval", control_interval)
        if interval is None:
            interval = pump.period / CONTROL_INTERVALS_PER_PERIOD
        n_sub = int(round(interval / pump.dt))
        if n_sub < 1 or abs(n_sub * pump.dt - interval) > 1e-9 * max(interval, 1):
            raise ValueError(f"control_interval={interval!r}: must be a positive multiple of "
                             f"the fluid time step {pump.dt:.6g} s")
        self.n_sub = n_sub
        self.action_space = spaces.Box(-1.0, 1.0, shape=(int(n_actions),), dtype=np.float32)
        n_obs = 6 * pump.sim.n + 3
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
        B = pump.B
        self.rngs = [seeding.np_random(None)[0] for _ in range(B)]
        self.last_Q = np.zeros(B)
        self.clipped = np.zeros(B, dtype=np.int64)
        self.use_pump(pump)

    def use_pump(self, pump: BatchPump) -> None:
        """Control ``pump`` (of the same batch size and particle count) from now on: its
        thermal noise from the environments' streams, the drive frequency and the control
        interval (``n_sub`` of its fluid steps) its own."""
        self.pump, self.B = pump, pump.B
        if pump.kT:
            pump.ns.rngs = self.rngs
        self.omega, self.period = pump.omega, pump.period
        self.control_interval = self.n_sub * pump.dt
        self.a = float(pump.cfg.a)

    def seed(self, i: int, seed: int | None) -> None:
        """A fresh random stream for environment ``i`` from ``seed``."""
        self.set_rng(i, seeding.np_random(seed)[0])

    def set_rng(self, i: int, rng: np.random.Generator) -> None:
        self.rngs[i] = rng  # the same list as the pump's noise streams

    # -- what subclasses define -------------------------------------------------------------
    def with_actions(self, value: PumpBatch, act) -> PumpBatch:
        """The pumps' state ``value`` driven by the clipped actions ``act`` (B, n_actions):
        the drive's arrays set from them (on torch differentiable in them)."""
        raise NotImplementedError

    def reference_positions(self) -> np.ndarray:
        """(Np, 3) positions the observed particle offsets are measured from (um)."""
        raise NotImplementedError

    def draw_conditions(self, idx: np.ndarray) -> dict:
        """Arguments of the pump's reset of environments ``idx`` for their drawn episode
        conditions (domain randomization; none by default), drawn from their streams."""
        return {}

    def after_warm_start(self, idx: np.ndarray) -> None:
        """What the control needs back after a settled state is restored."""

    # -- what a snapshot carries beyond the pump's state -------------------------------------
    def control_state(self, i: int) -> dict:
        """What environment ``i``'s episode holds outside the pump (the conditions its reset
        drew that act through the control, e.g. a drawn force bound), as plain values: an env
        snapshot carries it, so that it continues identically in another env. None by
        default."""
        return {}

    def check_control_state(self, state) -> None:
        """ValueError unless ``state`` is a ``control_state`` of a control of this kind."""
        check_keys(state, tuple(self.control_state(0)), "PumpControl")

    def set_control_state(self, i: int, state: dict) -> None:
        """Environment ``i`` continues from ``state`` (a ``control_state``, checked)."""

    # -- the loop ---------------------------------------------------------------------------
    def observe(self) -> np.ndarray:
        """The observation of every environment (B, 6 Np + 3), float32 on the host."""
        return to_numpy(self.observe_on_backend()).astype(np.float32)

    def observe_on_backend(self, last_Q=None):
        """The observation of every environment (B, 6 Np + 3) as the pumps' backend arrays in
        its dtype (on torch: differentiable in the positions, the velocities and ``last_Q``).
        ``last_Q`` (B,): the last interval's mean fluxes (um^3/s), a tensor to differentiate
        through; default the control's (constants)."""
        state, bk = self.pump.state, self.pump.sim.backend
        last_Q = self.last_Q if last_Q is None else last_Q
        return observe(state.Y, bk.asarray(self.reference_positions()), state.V,
                       bk.asarray(np.asarray(self.pump.t, dtype=float)), bk.asarray(last_Q),
                       self.a, self.omega)

    def reset(self, idx: np.ndarray, start_jitter: float | None = None,
              positions: np.ndarray | None = None) -> None:
        """Restart environments ``idx`` from their own streams: their drawn conditions, the
        settled state with ``warm_start``, start positions ``positions`` (len(idx), Np, 3;
        default the pump's) plus the jitter (half-width ``start_jitter``, default the
        control's)."""
        if idx.size == 0:
            return
        half = self.start_jitter if start_jitter is None else start_jitter
        conditions = self.draw_conditions(idx)
        if positions is not None:
            conditions["Y0"] = positions
        self.pump.reset(idx, **conditions)
        if self.warm_start:
            settled = self.pump.settled_state()
            for i in idx:
                self.pump.set_state(int(i), settled)
            self.after_warm_start(idx)
        sim, state = self.pump.sim, self.pump.state
        Y, stations = np.array(to_numpy(state.Y)[idx]), np.array(to_numpy(state.stations)[idx])
        for k, i in enumerate(idx):
            Y[k, :, 1] += self.rngs[i].uniform(-half, half, size=(sim.n,))
        stations[:, :, 1] = Y[:, :, 1]
        state = sim.with_rows(state, "Y", idx, Y)
        self.pump.state = sim.with_rows(state, "stations", idx, stations)
        self.last_Q[idx] = 0.0
        self.clipped[idx] = 0

    def check_actions(self, actions) -> tuple[np.ndarray, np.ndarray]:
        """``check_actions`` for (B, n_actions): the clipped actions and which were clipped."""
        return check_actions(actions, (self.B, *self.action_space.shape))

    def step(self, act: np.ndarray) -> dict:
        """One control interval of every environment with the clipped actions ``act``
        (B, n_actions): ``n_sub`` fluid steps. Returns per environment the interval-mean
        flux ``Q_mean`` and power ``power`` over its valid steps, the reward and its terms,
        ``Q`` (B, n_sub; NaN from a failure on), ``terminated`` and the failures' exceptions
        (``failures``, None where none), ``substeps``."""
        pump = self.pump
        pump.value, out = self.advance(pump.value, act, each=pump.record_step)
        pump.substeps = out["substeps"]
        self.last_Q = np.array(to_numpy(out["Q_mean"]), dtype=float)
        return out

    def advance(self, value: PumpBatch, act, each=None) -> tuple[PumpBatch, dict]:
        """One control interval from the pumps' state ``value`` with the clipped actions
        ``act``, a function of them: returns the state after its ``n_sub`` fluid steps
        (``BatchPump.advance_state``; ``each`` sees every step's) and the result ``step``
        returns."""
        value, res = self.pump.advance_state(self.with_actions(value, act), self.n_sub, each)
        Q, power, failed_at, failures = res["Q"], res["power"], res["failed_at"], \
            res["failures"]
        n = self.n_sub
        count = np.where(failed_at < 0, n, failed_at)
        valid = np.arange(n)[None, :] < count[:, None]
        terminated = failed_at >= 0
        # per env the mean over its valid fluid steps, as masked sums (on torch
        # differentiable in the actions)
        bk = self.pump.sim.backend
        xp, mask, c = namespace(Q), bk.asarray(valid), bk.asarray(np.maximum(count, 1))
        QT, PT = Q.T, power.T
        Qm = xp.sum(xp.where(mask, QT, 0.0), axis=1) / c
        Pm = xp.sum(xp.where(mask, PT, 0.0), axis=1) / c
        flux, pw = reward_terms(Qm, Pm, self.direction, self.a**3 * self.omega,
                                self.control_interval / self.period, self.power_cost,
                                self.power_scale)
        reward = flux - pw
        if terminated.any():  # a failed interval's reward: 0 where it is not finite
            reward = xp.where(bk.asarray(terminated) & ~xp.isfinite(reward), 0.0, reward)
        return value, {"reward": reward, "flux_term": flux, "power_term": pw, "Q_mean": Qm,
                       "power": Pm, "Q": np.where(valid, to_numpy(QT), np.nan),
                       "terminated": terminated, "failures": failures,
                       "substeps": res["substeps"].copy()}


def host_arrays(out: dict) -> dict:
    """A ``PumpControl.step`` result with its backend arrays (torch tensors, on any device)
    as numpy arrays: what the Gymnasium envs return."""
    return {k: (v if k == "failures" else to_numpy(v)) for k, v in out.items()}


@control_attributes
class PumpEnv(gym.Env):
    """A Gymnasium env over one pump: ``PumpControl`` with B = 1 over the single pump's
    batch. Subclasses build the pump (a ``Pump``) and the control (``make_control``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}  # RecordVideo: 8 intervals a second
    # the allowed values of the constructor's arguments that are not pump configuration
    # fields (those declare theirs in the configuration dataclass): checked by the control
    # and the constructor, stated by the task pages
    ARGUMENTS = {**CONTROL_ARGUMENTS, "render_mode": RENDER_MODE, **BACKEND_ARGUMENTS}
    spec = TaskSpec()  # gym.make sets it; a deprecated id warns (micropump_env.registration)

    def __init__(self, pump: Pump, control: PumpControl, render_mode: str | None = None
                 ) -> None:
        """``pump``: the simulation, built and reset; ``control``: the control loop over its
        batch (``pump.batch``)."""
        RENDER_MODE.check("render_mode", render_mode)
        self.pump, self.control = pump, control
        self.render_mode = render_mode
        self.action_space = control.action_space
        self.observation_space = control.observation_space
        self.clipped_actions = 0

    # what the control holds: omega, period, control_interval, n_sub, ... (control_attributes)
    def reference_positions(self) -> np.ndarray:
        """(Np, 3) positions the observed particle offsets are measured from (um)."""
        return self.control.reference_positions()

    def _obs(self) -> np.ndarray:
        return self.control.observe()[0]

    # -- Gymnasium API ----------------------------------------------------------------------
    RESET_OPTIONS = ("start_jitter",)  # what reset(options=...) takes (subclasses add)

    def _before_reset(self) -> None:
        """What the env changes before the pump restarts (a rebuilt pump for drawn operator
        conditions)."""

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Fluid at rest, particles at their start positions plus the seeded jitter.
        ``options``: ``start_jitter`` (um, this reset's half-width instead of the env's) and,
        where ``RESET_OPTIONS`` lists it, ``positions`` ((Np, 3) start positions, um)."""
        opts = dict(options or {})
        unknown = sorted(set(opts) - set(self.RESET_OPTIONS))
        if unknown:
            raise ValueError(f"reset options {unknown}: not supported; this env takes "
                             f"{', '.join(self.RESET_OPTIONS)}")
        half = opts.get("start_jitter", self.start_jitter)
        if not (isinstance(half, int | float) and np.isfinite(half) and half >= 0):
            raise ValueError(f"options['start_jitter']={half!r}: must be a number >= 0 (um)")
        positions = opts.get("positions")
        if self.warm_start and positions is not None:
            raise ValueError("options['positions'] with warm_start=True: a warm start begins "
                             "at the settled state of the paper's drive")
        if positions is not None:
            Y = np.asarray(positions, dtype=float)
            n = self.pump.sim.n
            if Y.shape != (n, 3) or not np.all(np.isfinite(Y)):
                raise ValueError(f"options['positions']: need {n} x 3 finite coordinates (um), "
                                 f"got shape {Y.shape}")
            positions = Y[None]
        super().reset(seed=seed)
        self.control.set_rng(0, self.np_random)  # jitter, conditions and noise: one stream
        self.pump.rng = self.np_random
        self._before_reset()
        self.control.reset(np.array([0]), half, positions)  # checked: in the fluid, no overlaps
        self.pump.reset_histories()
        self.clipped_actions = 0
        p = self.pump.particles
        info = {"t": self.pump.t, "positions": p.Y.copy()}
        if getattr(self, "randomize", None):  # what this episode drew (domain randomization)
            info["randomized"] = self.control.drawn(0)
        return self._obs(), info

    def step(self, action):
        act, was = check_actions(action, self.action_space.shape)
        self.clipped_actions += int(was)
        out = host_arrays(self.control.step(act[None]))
        info = {"reason": ""}
        terminated = bool(out["terminated"][0])
        if terminated:
            exc = out["failures"][0]
            info["reason"] = f"{type(exc).__name__}: {exc}"
        # the same keys and shapes on every step (vector envs stack them): Q has one entry per
        # fluid step of the interval, NaN after a failure
        info.update({"t": self.pump.t, "Q": out["Q"][0], "power": float(out["power"][0]),
                     "flux_term": float(out["flux_term"][0]),
                     "power_term": float(out["power_term"][0]),
                     "positions": self.pump.particles.Y.copy(),
                     "clipped_actions": self.clipped_actions,
                     "substeps": int(out["substeps"][0])})
        return self._obs(), float(out["reward"][0]), terminated, False, info

    # -- snapshots --------------------------------------------------------------------------
    # "control": the episode's conditions held by the control (a drawn force bound, what the
    # reset drew): without them a snapshot of a randomized episode would continue under the
    # conditions of the env it is restored into
    STATE_KEYS = ("config", "pump", "control", "last_Q", "clipped", "np_random")

    def config_record(self) -> dict:
        """What a snapshot must match to be restored in this env: the pump's configuration
        record (``Pump.config_record``: class, every configuration field, mesh, particle
        count, time step) and the control interval."""
        return {**self.pump.config_record(), "n_sub": int(self.n_sub),
                "control_interval": float(self.control_interval)}

    def get_state(self) -> dict:
        """A snapshot from which ``set_state`` continues identically (the pump's fluid,
        particles and drive, the conditions the episode drew (``control``: with
        ``randomize``, the force bound and the record of the draws; the drawn trap stiffness
        and positions are in the pump's state) and the random generator), with the
        configuration it belongs to."""
        return copy.deepcopy({"config": self.config_record(), "pump": self.pump.get_state(),
                              "control": self.control.control_state(0),
                              "last_Q": float(self.control.last_Q[0]),
                              "clipped": self.clipped_actions,
                              "np_random": self.np_random.bit_generator.state})

    def set_state(self, state: dict) -> None:
        """Continue from a ``get_state`` snapshot of an env of the same configuration. The
        snapshot is checked first (ValueError naming the first difference for a snapshot of
        another configuration, or what is missing or malformed); nothing changes unless it
        passes."""
        check_keys(state, self.STATE_KEYS, "PumpEnv")
        diff = first_difference(self.config_record(), plain(state["config"]), "config")
        if diff is not None:
            raise foreign_snapshot(diff, "env")
        self.pump.check_state(state["pump"])
        self.control.check_control_state(state["control"])
        s = copy.deepcopy(state)
        probe = copy.deepcopy(self.np_random.bit_generator)
        try:
            probe.state = s["np_random"]
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(f"snapshot: np_random is not the state of a "
                             f"{type(probe).__name__} generator ({exc})") from None
        try:
            last_Q, clipped = float(s["last_Q"]), int(s["clipped"])
        except (TypeError, ValueError):
            raise ValueError(f"snapshot: last_Q={s['last_Q']!r} and clipped={s['clipped']!r} "
                             "must be a number and an integer") from None
        self.pump.set_state(s["pump"])
        self.control.set_control_state(0, s["control"])
        self.control.last_Q[0], self.clipped_actions = last_Q, clipped
        self.np_random.bit_generator.state = s["np_random"]

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .render import render_pump

        return render_pump(self.pump)


__all__ = ["BACKEND_ARGUMENTS", "CONTROL_ARGUMENTS", "CONTROL_INTERVALS_PER_PERIOD", "FAILURES",
           "RENDER_MODE", "START_JITTER", "PumpControl", "PumpEnv", "host_arrays"]

"""Evaluating drives on the pump environments, serially, in a local process pool, or on Dask
distributed (a LocalCluster by default, or a running scheduler), all behind one ``map``."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from micropump_env.registration import BASE_ID

from .waveforms import SPACES, FourierDrive, OpenLoopPolicy, WaveDrive

__all__ = ["AllEvaluationsFailedError", "BatchedEvaluator", "DEFAULT_PRESET", "DaskEvaluator",
           "DriveObjective", "EVALUATORS", "PARENT_POLL_SECONDS", "PoolEvaluator",
           "SCHEDULER_TIMEOUT_SECONDS", "SEED_MAX", "SerialEvaluator", "action_dim",
           "check_env_id", "check_env_kwargs", "check_preset", "check_seed", "current_id",
           "env_class",
           "env_ids", "env_parameters", "make_evaluator", "one_value", "spins_pairs"]

PARENT_POLL_SECONDS = 0.5  # how often a pool worker checks that the process that made it lives
SCHEDULER_TIMEOUT_SECONDS = 5.0  # how long DaskEvaluator tries to reach a given scheduler
DEFAULT_PRESET = "reduced"  # the resolution of a run that names none


class AllEvaluationsFailedError(ValueError):
    """Every evaluation of a search failed (the simulation blew up or a particle left the
    fluid for every candidate): there is no result to report; the reasons are in its log."""

def env_ids() -> list[str]:
    """The ids of the environments ``micropump_env`` registers (from the Gymnasium
    registry)."""
    import gymnasium as gym

    import micropump_env  # noqa: F401  (registers the ids)

    return sorted(k for k, s in gym.registry.items()
                  if isinstance(s.entry_point, str) and s.entry_point.startswith("micropump_env"))


def check_env_id(env_id: str) -> None:
    """ValueError listing the valid ids unless ``env_id`` is a micropump environment."""
    ids = env_ids()
    if env_id not in ids:
        raise ValueError(f"env id {env_id!r}: unknown; valid ids: {', '.join(ids)}")


def current_id(env_id: str) -> str:
    """The id to read a recorded run's environment under: the replacement of a deprecated id
    that makes the same environment (``micropump_env.DEPRECATED``: ``PeristalticPump-v0`` ->
    ``PeristalticPump-v1``, the same entry point and arguments), else ``env_id``. For what
    needs only the environment's spaces or task (the leaderboard, a policy's loader), so that
    reading a run trained on a v0 id makes no deprecated id; a run is played on its own id."""
    from micropump_env.registration import DEPRECATED

    dep = DEPRECATED.get(env_id)
    return dep.replacement if dep is not None and dep.same_env else env_id


def env_class(env_id: str) -> type:
    """The environment class registered under ``env_id``."""
    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    check_env_id(env_id)
    return load_env_creator(gym.spec(env_id).entry_point)


def action_dim(env_id: str, env_kwargs: dict | None = None) -> int:
    """The number of action channels of ``env_id`` made with ``env_kwargs`` (from the
    environment class, without building the pump)."""
    import gymnasium as gym

    kw = {**gym.spec(env_id).kwargs, **(env_kwargs or {})}
    return int(env_class(env_id).action_dim(**kw))


def env_parameters(env_id: str) -> list[str]:
    """The keyword arguments ``gym.make(env_id, ...)`` takes: the fields of the pump's
    configuration (``micropump_env.pumps.PeristalticConfig`` or ``GearConfig``) and the
    environment's own keyword arguments (what a sweep may vary, what ``env_kwargs`` may
    hold)."""
    import dataclasses
    import inspect

    from micropump_env.pumps import GearConfig, PeristalticConfig

    cfg = GearConfig if spins_pairs(env_id) else PeristalticConfig
    names = {f.name for f in dataclasses.fields(cfg)}
    params = inspect.signature(env_class(env_id).__init__).parameters.values()
    names |= {p.name for p in params if p.kind is p.KEYWORD_ONLY
              or p.kind is p.POSITIONAL_OR_KEYWORD}
    return sorted(names - {"self", "render_mode"})


def check_env_kwargs(env_id: str, env_kwargs, option: str = "env_kwargs") -> dict:
    """``env_kwargs`` checked before any work: a JSON object (dict) whose names are
    parameters of ``env_id`` (``env_parameters``); a ValueError naming ``option`` and the
    valid names otherwise. Returns a copy."""
    if not isinstance(env_kwargs, dict):
        raise ValueError(f"{option}={env_kwargs!r}: must be a JSON object")
    valid = env_parameters(env_id)
    unknown = sorted(k for k in env_kwargs if k not in valid)
    if unknown:
        raise ValueError(f"{option}: {', '.join(map(repr, unknown))}: not a parameter of "
                         f"{env_id}; valid names: {', '.join(valid)}")
    return dict(env_kwargs)


SEED_MAX = 2**32 - 1  # the largest seed numpy's legacy generator (SB3, pycma) takes


def check_seed(seed, option: str = "seed") -> int:
    """A random seed: a whole number 0 <= seed <= ``SEED_MAX`` (what numpy's, pycma's and
    Gymnasium's generators all take, also the legacy ``np.random.seed`` of SB3)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not \
            0 <= seed <= SEED_MAX:
        raise ValueError(f"{option}={seed!r}: must be an integer from 0 to {SEED_MAX}")
    return int(seed)


def check_preset(preset) -> str:
    """ValueError unless ``preset`` names a resolution preset of the pumps."""
    from micropump_env.pumps import GEAR_PRESETS, PRESETS

    names = sorted(set(PRESETS) | set(GEAR_PRESETS))
    if preset not in names:
        raise ValueError(f"preset {preset!r}: unknown; must be one of {', '.join(names)}")
    return preset


def one_value(env_kwargs: dict, name: str, value, default, option: str):
    """The value of ``name`` given as its own option (``value``, None if not given) or in
    ``env_kwargs``: one value given twice is honoured when both agree and an error when they
    differ, never silently replaced; ``default`` when neither is given."""
    if name in env_kwargs and value is not None and env_kwargs[name] != value:
        raise ValueError(f"{option}={value!r} and env_kwargs={{{name!r}: {env_kwargs[name]!r}}}: "
                         f"{name} given twice with different values; give it once")
    if value is not None:
        return value
    return env_kwargs.get(name, default)


def spins_pairs(env_id: str) -> bool:
    """True when the env's actions are spin rates of particle pairs (the gear pump), whose
    baseline is a constant per channel; False for transverse forces (the peristaltic pump)."""
    from micropump_env.gear import GearPumpEnv

    return issubclass(env_class(env_id), GearPumpEnv)


@dataclass(frozen=True)
class DriveObjective:
    """Net flux of an open-loop drive: the period-mean Q/(a^3 omega) in the env's pumping
    direction over the last ``periods - 1`` of ``periods`` drive periods (the first is the
    start-up transient). Picklable, so it runs in other processes and on Dask workers.

    ``space``: "fourier" (per-particle harmonics, ``FourierDrive``) or "wave" (a shared
    travelling-wave waveform, ``WaveDrive``; peristaltic only). ``seed=None`` starts every
    evaluation from a fresh random perturbation (a noisy objective). ``power_budget``: a bound
    on the mean power F.V over the measured periods (env units, um^4/s^2 * um/s); a drive
    above it keeps its true ``Q_over_a3omega`` but scores ``score = Q - 10 (p / budget - 1)
    |Q|``, which is what the search maximizes."""

    env_id: str = BASE_ID
    env_kwargs: dict = field(default_factory=dict)
    K: int = 1
    periods: int = 2
    seed: int | None = 0
    space: str = "fourier"
    power_budget: float | None = None

    def __post_init__(self) -> None:
        check_env_id(self.env_id)
        if int(self.periods) != self.periods or self.periods < 2:
            raise ValueError(f"periods={self.periods!r}: need >= 2 (the first is start-up)")
        if self.space not in SPACES:
            raise ValueError(f"space={self.space!r}: must be one of {SPACES}")
        if self.power_budget is not None and not (self.power_budget > 0):
            raise ValueError(f"power_budget={self.power_budget!r}: must be > 0")
        if self.space == "wave" and spins_pairs(self.env_id):
            raise ValueError(f"space='wave': a travelling wave needs the peristaltic pump's "
                             f"particles; use space='fourier' for {self.env_id}")

    def drive(self) -> FourierDrive | WaveDrive:
        if self.space == "wave":
            return WaveDrive(n=self.n_channels(), K=self.K)
        # the gear's channels are spin rates: they need a constant part (baseline (+1, -1))
        return FourierDrive(n=self.n_channels(), K=self.K, dc=spins_pairs(self.env_id))

    def baseline(self) -> np.ndarray:
        """The paper's drive in the search space's coordinates."""
        if spins_pairs(self.env_id):
            from .baselines import COUNTER_ROTATION

            return self.drive().baseline(dc=np.asarray(COUNTER_ROTATION))
        return self.drive().baseline()

    def n_channels(self) -> int:
        return action_dim(self.env_id, self.env_kwargs)

    def episode(self, x: np.ndarray) -> dict:
        """Play drive ``x`` for ``periods`` periods: per control interval the reward and the
        mean power, per fluid step the flux Q (um^3/s); ``dt`` (s), ``a3omega`` (um^3/s),
        ``steps_per_period`` (control intervals), ``ok`` and the ``reason`` of a failure."""
        import gymnasium as gym

        import micropump_env  # noqa: F401

        check_env_id(self.env_id)
        # gym.make(max_episode_steps=None) keeps the registered horizon (64 intervals, 4
        # periods), which would truncate longer evaluations: the registered TimeLimit is
        # replaced by one of exactly the intervals played here
        env = gym.make(self.env_id, **self.env_kwargs)
        base = env.unwrapped
        steps_per_period = int(round(base.period / base.control_interval))
        n_steps = self.periods * steps_per_period
        if isinstance(env, gym.wrappers.TimeLimit):
            env = env.env
        env = gym.wrappers.TimeLimit(env, max_episode_steps=n_steps)
        policy = OpenLoopPolicy(env, self.drive(), x)
        env.reset(seed=self.seed)
        out = {"rewards": [], "power": [], "Q": [], "ok": True, "reason": "",
               "dt": base.pump.dt, "a3omega": base.a**3 * base.omega,
               "steps_per_period": steps_per_period}
        for _ in range(n_steps):
            _, r, term, _, info = env.step(policy())
            out["rewards"].append(r)
            out["power"].append(info["power"])
            out["Q"].extend(info["Q"][np.isfinite(info["Q"])].tolist())
            if term:
                out["ok"], out["reason"] = False, info.get("reason", "")
                break
        env.close()
        return out

    def episodes(self, xs: Sequence[np.ndarray]) -> list[dict]:
        """``episode`` of every drive in ``xs`` at once: one batched vector environment
        (``gym.make_vec``), all drives stepped in lockstep, each sub-environment reset with
        this objective's seed (as ``episode`` resets its env)."""
        import gymnasium as gym

        import micropump_env  # noqa: F401

        check_env_id(self.env_id)
        xs = [np.asarray(x, dtype=float) for x in xs]
        B = len(xs)
        venv = gym.make_vec(self.env_id, num_envs=B, max_episode_steps=None,
                            **self.env_kwargs)
        base = venv.unwrapped
        steps_per_period = int(round(base.period / base.control_interval))
        n_steps = self.periods * steps_per_period
        drive = self.drive()
        policies = [OpenLoopPolicy(venv, drive, x) for x in xs]
        venv.reset(seed=[self.seed] * B)
        outs = [{"rewards": [], "power": [], "Q": [], "ok": True, "reason": "",
                 "dt": base.pump.dt, "a3omega": base.a**3 * base.omega,
                 "steps_per_period": steps_per_period} for _ in range(B)]
        live = np.ones(B, dtype=bool)
        for _ in range(n_steps):
            act = np.stack([pol() for pol in policies]).astype(np.float32)
            _, r, term, _, info = venv.step(act)
            for b in np.nonzero(live)[0]:
                o = outs[b]
                o["rewards"].append(float(r[b]))
                o["power"].append(float(info["power"][b]))
                q = info["Q"][b]
                o["Q"].extend(q[np.isfinite(q)].tolist())
                if term[b]:
                    o["ok"], o["reason"] = False, str(info["reason"][b])
                    live[b] = False
            if not live.any():
                break
        venv.close()
        return outs

    def batch(self, xs: Sequence[np.ndarray]) -> list[dict]:
        """The objective of every drive in ``xs``, evaluated as one batch (``episodes``)."""
        return [self._result(ep) for ep in self.episodes(xs)]

    def __call__(self, x: np.ndarray) -> dict:
        return self._result(self.episode(x))

    def _result(self, ep: dict) -> dict:
        rewards, power, ok, reason = ep["rewards"], ep["power"], ep["ok"], ep["reason"]
        steps_per_period = ep["steps_per_period"]
        last = rewards[steps_per_period:]
        q = float(np.sum(last) / max(self.periods - 1, 1)) if ok else float("nan")
        p = float(np.mean(power[steps_per_period:])) if ok else float(np.mean(power))
        out = {"Q_over_a3omega": q, "mean_power": p, "ok": ok, "reason": reason}
        if self.power_budget is not None:
            over = max(0.0, p / self.power_budget - 1.0)
            out["within_power_budget"] = bool(over == 0.0)
            out["score"] = q - 10.0 * over * abs(q)
        return out


class BatchedEvaluator:
    """Evaluates a whole population as one batch of pumps stepped in lockstep (the objective's
    ``batch``, e.g. ``DriveObjective.batch``); other functions run one after another."""

    def map(self, fn: Callable, xs: Sequence) -> list:
        xs = list(xs)
        if hasattr(fn, "batch") and xs:
            return list(fn.batch(xs))
        return [fn(x) for x in xs]

    def close(self) -> None:
        pass


class SerialEvaluator:
    """Evaluates one after another in this process."""

    def map(self, fn: Callable, xs: Sequence) -> list:
        return [fn(x) for x in xs]

    def close(self) -> None:
        pass


def _exit_with_parent(parent_pid: int) -> None:
    """Pool worker initializer: a daemon thread that kills the worker (SIGKILL to itself, which
    ends it even inside compiled code) once the process that made the pool is gone, so that
    killing that process (even with SIGKILL, which runs no clean-up) leaves no orphaned
    workers. It polls every ``PARENT_POLL_SECONDS`` whether the worker has been re-parented
    (``os.getppid()`` changed from its value at start; with the forkserver start method the
    parent is the fork server, which exits with the pool's process) or ``parent_pid`` no
    longer exists. Portable (no prctl)."""
    start_ppid = os.getppid()

    def parent_alive() -> bool:
        if os.getppid() != start_ppid:
            return False
        try:
            os.kill(parent_pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # exists, owned by someone else
            pass
        return True

    def watch() -> None:
        while parent_alive():
            time.sleep(PARENT_POLL_SECONDS)
        os.kill(os.getpid(), getattr(signal, "SIGKILL", signal.SIGTERM))

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _pool_worker(parent_pid: int) -> None:
    """Pool worker initializer: the worker ignores Ctrl-C (SIGINT, which a terminal sends to
    the whole process group: the parent handles it and stops the workers, so no worker prints
    a traceback), takes SIGTERM at its default action (a forked worker would otherwise inherit
    the parent's handler, e.g. the console script's, and not end when terminated), and exits
    with its parent (``_exit_with_parent``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _exit_with_parent(parent_pid)


class PoolEvaluator:
    """A local process pool of ``workers`` processes, which ignore Ctrl-C and exit by
    themselves when the process that made them dies (``_pool_worker``). A KeyboardInterrupt
    in the parent while it waits (``map``) or shuts the pool down (``close``) kills the workers
    at once (the evaluations in flight are lost; those finished before were returned by
    earlier calls), waits for the pool's threads to end, ignoring further KeyboardInterrupts
    meanwhile (a second and third Ctrl-C while it cleans up), and goes on."""

    def __init__(self, workers: int = 2) -> None:
        self.pool = ProcessPoolExecutor(max_workers=int(workers), initializer=_pool_worker,
                                        initargs=(os.getpid(),))
        self._closed = False

    def map(self, fn: Callable, xs: Sequence) -> list:
        try:
            return list(self.pool.map(fn, xs))
        except KeyboardInterrupt:
            self._abort()
            raise

    def close(self) -> None:
        if self._closed:
            return
        try:
            self.pool.shutdown()
        except KeyboardInterrupt:
            self._abort()
            raise
        self._closed = True

    def _abort(self) -> None:
        """Kill the workers, drop the queued calls and wait for the pool's threads (short once
        the workers are dead), through any further KeyboardInterrupt."""
        self._closed = True
        procs = None
        while True:
            try:
                if procs is None:  # the executor's processes (private; None once shut down)
                    procs = list((getattr(self.pool, "_processes", None) or {}).values())
                for p in procs:
                    try:
                        p.kill()  # nothing once the process is reaped
                    except (OSError, ValueError, AttributeError):  # gone already / closed
                        pass
                self.pool.shutdown(wait=True, cancel_futures=True)
                for p in procs:
                    p.join(timeout=PARENT_POLL_SECONDS)
                return
            except KeyboardInterrupt:  # a repeated Ctrl-C: the clean-up is short, finish it
                continue


class DaskEvaluator:
    """Dask distributed: a LocalCluster of ``workers`` by default, or the scheduler at
    ``address`` (ValueError when it cannot be reached within ``SCHEDULER_TIMEOUT_SECONDS``)."""

    def __init__(self, address: str | None = None, workers: int = 2,
                 processes: bool = True) -> None:
        from dask.distributed import Client, LocalCluster

        self.cluster = None
        if address is None:
            self.cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1,
                                        processes=processes, dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(address, timeout=SCHEDULER_TIMEOUT_SECONDS)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ValueError(
                    f"scheduler={address!r}: the Dask scheduler at {address} could not be "
                    f"reached within {SCHEDULER_TIMEOUT_SECONDS:g} s ({type(exc).__name__}: "
                    f"{exc}); give the address of a running scheduler (e.g. "
                    "tcp://host:8786), or none for a LocalCluster") from None

    def map(self, fn: Callable, xs: Sequence) -> list:
        futures = self.client.map(fn, list(xs), pure=False)
        return self.client.gather(futures)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


EVALUATORS = ("serial", "pool", "dask", "batched")


def make_evaluator(kind: str = "serial", workers: int = 2, scheduler: str | None = None):
    """An evaluator by name (``EVALUATORS``)."""
    if kind == "serial":
        return SerialEvaluator()
    if kind == "pool":
        return PoolEvaluator(workers)
    if kind == "dask":
        return DaskEvaluator(scheduler, workers)
    if kind == "batched":
        return BatchedEvaluator()
    raise ValueError(f"evaluator={kind!r}: must be one of {', '.join(EVALUATORS)}")

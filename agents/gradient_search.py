"""Gradient-based drive search: the exact gradient of the CMA-ES objective (the period-mean
pumped Q/(a^3 omega) of an open-loop drive, ``agents.evaluators.DriveObjective``) by reverse
mode through the simulator on the torch backend (``solvers.backend``), and L-BFGS-B over the
same drive space and bounds as CMA-ES.

One evaluation is one episode forward (the env on torch, float64: the numpy env's numbers to
round-off) and one pass backward; both are counted in the log (``periods_forward``,
``periods_backward``). ``best.json`` has the CMA-ES format (``best_x``, ``best_score``,
``evaluations``, ``reported_x`` with its evaluation on the numpy env, ``search``), so that
``micropump evaluate --drive`` and the score table read it.

The torch backend steps every case of the peristaltic pump and the gear pump (not the
stresslet iteration or the penalty hold: those are refused with the reason).

Memory (``gradient_memory_terms``, ``check_gradient_memory``; also for ``agents.open_loop``):
reverse mode keeps every fluid step's saved tensors until the backward pass, so the graph grows
with the episode: per control interval and pump about ``GRAPH_BYTES_PER_STATE_STEP`` times the
interval's fluid steps (``n_sub``) times the bytes of one pump's state (its snapshot: fluid
fields, BDF histories, particles). Measured as the growth of the resident memory per interval
(torch float64, one CPU thread, random actions, intervals 2-6): 8.9 x (case II reduced preset,
28.8 MiB an interval), 8.7 x (case I, 112.9 MiB), 8.7 x (case III), 6.0 to 6.8 x (cases V and
IV, 9.7 and 11.0 MiB), 8.3 x (the gear, 98.1 MiB), 8.2 x (case II paper preset, 262 MiB); the
first interval holds constants besides (case V's 30 MB Schur factor): counted as
``GRAPH_FIXED_INTERVALS`` more intervals. With ``checkpoint`` the graph is one interval's, and
the forward pass keeps a snapshot of every pump per interval (``SNAPSHOT_OVERHEAD`` times the
state's bytes: 0.28 MB on the reduced preset). The log keeps each evaluation's parameters
(``LOG_BYTES_PER_PARAMETER``). The sum is checked against the memory the machine has
(``solvers.sem.memory.memory_limit``: ``MICROPUMP_MEMORY_LIMIT`` replaces it) before any
episode is played, and an episode longer than ``MAX_INTERVALS`` control intervals is refused
whatever the memory.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from micropump_env.adjoint import episode_return_and_gradient
from micropump_env.provenance import run_provenance
from solvers.io import write_atomic

from .cmaes import check_new_run, record_reported_drive
from .drive_search import default_space
from .evaluators import (
    DEFAULT_PRESET,
    AllEvaluationsFailedError,
    DriveObjective,
    check_env_kwargs,
    check_preset,
    one_value,
)
from .ratios import improvement, over_baseline

__all__ = ["AllEvaluationsFailedError", "GRADIENT_METHODS", "GRAPH_BYTES_PER_STATE_STEP",
           "GRAPH_FIXED_INTERVALS", "LOG_BYTES_PER_PARAMETER", "MAX_INTERVALS",
           "SNAPSHOT_OVERHEAD", "GradientObjective",
           "check_gradient_memory", "gradient_memory_terms", "maximize_with_budget",
           "search_gradient", "state_bytes"]

GRADIENT_METHODS = ("L-BFGS-B",)
# -- the memory of a gradient (measured: see the module docstring) ---------------------------
GRAPH_BYTES_PER_STATE_STEP = 10.0  # graph bytes per fluid step over one pump's state bytes
GRAPH_FIXED_INTERVALS = 4  # the first interval's constants (Schur factor, ...), in intervals
SNAPSHOT_OVERHEAD = 1.5  # a checkpoint's host snapshot of a pump over its state's bytes
LOG_BYTES_PER_PARAMETER = 32  # the log keeps each evaluation's x as Python floats
# control intervals of one episode, whatever the memory: 62,500 periods at T/16, some hours of
# simulation per evaluation at the measured 0.06-0.7 s an interval
MAX_INTERVALS = 1_000_000



def _nbytes(obj, seen: set) -> int:
    """The bytes of the arrays (numpy, torch) held in ``obj`` (dicts, sequences, objects)."""
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if hasattr(obj, "untyped_storage"):  # a torch tensor
        return int(obj.untyped_storage().nbytes())
    if isinstance(obj, dict):
        return sum(_nbytes(v, seen) for v in obj.values())
    if isinstance(obj, list | tuple):
        return sum(_nbytes(v, seen) for v in obj)
    if hasattr(obj, "__dict__") and not isinstance(obj, type):
        return sum(_nbytes(v, seen) for v in vars(obj).values())
    return 0


def state_bytes(control) -> int:
    """The bytes of one pump's state (``BatchPump.get_state``: fluid, histories, particles) of
    a ``PumpControl``: what the graph of a fluid step scales with."""
    return _nbytes(control.pump.get_state(0), set())


def gradient_memory_terms(control, intervals: int, checkpoint: bool, evaluations: int = 0,
                          parameters: int = 0) -> dict[str, int]:
    """The estimated memory (bytes) of gradients of ``intervals`` control intervals of
    ``control`` (its B pumps), by part: ``"graph"`` (the saved tensors: every interval's, or
    one interval's with ``checkpoint``), ``"snapshots"`` (with ``checkpoint``: one per
    interval and pump) and ``"log"`` (``evaluations`` x ``parameters`` values kept)."""
    pumps = int(control.pump.B)
    state = state_bytes(control)
    per_interval = GRAPH_BYTES_PER_STATE_STEP * int(control.n_sub) * state * pumps
    held = 1 if checkpoint else int(intervals)
    return {"graph": int(per_interval * (held + GRAPH_FIXED_INTERVALS)),
            "snapshots": int(SNAPSHOT_OVERHEAD * state * pumps * (int(intervals) + 1))
            if checkpoint else 0,
            "log": int(LOG_BYTES_PER_PARAMETER * int(evaluations) * int(parameters))}


def check_gradient_memory(control, intervals: int, checkpoint: bool, evaluations: int = 0,
                          parameters: int = 0, what: str = "the gradient",
                          lower: str = "intervals") -> int:
    """Refuse, before any episode is played, gradients of ``intervals`` control intervals
    of ``control`` whose estimated memory (``gradient_memory_terms``) exceeds what this
    machine may use (``solvers.sem.memory.memory_limit``): ``MeshTooLargeError`` (a
    ValueError and a MemoryError) with the estimate, naming ``checkpoint=`` (``--checkpoint``)
    where it would fit, else ``lower`` (the option that sets the length). Episodes longer
    than ``MAX_INTERVALS`` intervals are refused whatever the memory (ValueError). Returns the
    estimate (bytes)."""
    from solvers.sem.memory import MEMORY_LIMIT_ENV, MeshTooLargeError, memory_limit

    terms = gradient_memory_terms(control, intervals, checkpoint, evaluations, parameters)
    need = sum(terms.values())
    limit, source = memory_limit()
    if limit is None or need <= limit:
        if int(intervals) > MAX_INTERVALS:  # the memory check off, or a machine that has it
            raise ValueError(f"{what}: {int(intervals):,} control intervals; at most "
                             f"{MAX_INTERVALS:,} an episode (lower {lower})")
        return need
    gib = 2.0**30
    per = gradient_memory_terms(control, 1, False)["graph"] / (1 + GRAPH_FIXED_INTERVALS)
    parts = ", ".join(f"{k} {v / gib:.3g} GiB" for k, v in terms.items() if v)
    advice = f"lower {lower}"
    if terms["log"] > limit / 2:  # the log of the evaluations, whatever the episode
        advice = "lower budget (evaluations)"
    elif not checkpoint:
        ck = sum(gradient_memory_terms(control, intervals, True, evaluations,
                                       parameters).values())
        if ck <= limit:
            advice = (f"take checkpoint=True (--checkpoint: the graph of one interval, "
                      f"{ck / gib:.3g} GiB in all, for one more forward pass) or {advice}")
    raise MeshTooLargeError(
        f"{what}: {int(intervals):,} control intervals x {int(control.pump.B)} pump(s) "
        f"{'checkpointed' if checkpoint else 'with the whole autograd graph'} need an "
        f"estimated {need / gib:.3g} GiB of memory ({parts}; the graph about "
        f"{per / 2**20:.3g} MiB an interval), more than the {limit / gib:.3g} GiB it may use "
        f"({source}); {advice} (or set {MEMORY_LIMIT_ENV})", need, limit)


class GradientObjective:
    """``DriveObjective`` ``objective`` and its gradient in the drive parameters, by reverse
    mode through one torch env (built once, reset with the objective's seed per call) on
    ``device`` in ``dtype``."""

    def __init__(self, objective: DriveObjective, device: str = "cpu",
                 dtype: str = "float64", checkpoint: bool = False,
                 evaluations: int = 0) -> None:
        """``checkpoint``: the gradient with the memory of one control interval
        (``micropump_env.adjoint``), at the cost of one more forward pass. The memory of the
        gradients (and of a log of ``evaluations``) is checked first
        (``check_gradient_memory``: ``MeshTooLargeError``)."""
        import gymnasium as gym

        import micropump_env  # noqa: F401

        if objective.seed is None:
            raise ValueError("seed=None: the gradient search needs a fixed start (seed)")
        self.objective = objective
        kwargs = {**objective.env_kwargs, "backend": "torch", "device": device, "dtype": dtype}
        self.env = gym.make(objective.env_id, **kwargs).unwrapped
        self.drive = objective.drive()
        self.steps_per_period = int(round(self.env.period / self.env.control_interval))
        self.checkpoint = bool(checkpoint)
        self.memory = check_gradient_memory(
            self.env.control, int(objective.periods) * self.steps_per_period, self.checkpoint,
            evaluations, self.drive.dim, what=f"gradients of periods={objective.periods}",
            lower="periods")

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray, dict]:
        """(Q/(a^3 omega), its gradient (dim,), the episode record ``ok``/``reason``) of drive
        ``x``; NaN and a zero gradient for an episode that fails."""
        import torch

        env, obj, spp = self.env, self.objective, self.steps_per_period
        env.reset(seed=obj.seed)
        n = obj.periods * spp
        # the first period is the start-up transient; the mean over the others
        weights = np.where(np.arange(n) >= spp, 1.0 / (obj.periods - 1), 0.0)

        def actions(p, k):
            tau = env.omega * (k + 0.5) * env.control_interval
            return self.drive.actions(p, np.array([tau]))

        return episode_return_and_gradient(env.control, actions,
                                           torch.tensor(np.asarray(x, dtype=float)), n,
                                           weights, checkpoint=self.checkpoint)


def maximize_with_budget(value_and_grad, x0: np.ndarray, bounds: list, budget: int,
                         desc: str, progress: bool = True) -> tuple[list[dict], str, float]:
    """L-BFGS-B maximizing ``value_and_grad(x) -> (value, gradient, record)`` within
    ``bounds`` for at most ``budget`` evaluations (a NaN value, a failed episode, counts as a
    large loss without direction). Returns the log (per evaluation the record plus ``value``,
    ``grad_norm``, ``wall_s`` and ``x``), the optimizer's message and the wall seconds."""
    from scipy.optimize import minimize

    log: list[dict] = []
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(budget), desc=desc)

    def fun(x):
        if len(log) >= budget:  # L-BFGS-B may ask past maxfun inside a line search
            raise _BudgetSpentError
        value, g, rec = value_and_grad(x)
        log.append({**rec, "value": value, "grad_norm": float(np.linalg.norm(g)),
                    "wall_s": time.perf_counter() - t0, "x": [float(v) for v in x]})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(value=f"{value:.4f}")
        if not np.isfinite(value):
            return 1e3, np.zeros_like(g)
        return -value, -g

    try:
        res = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                       options={"maxfun": int(budget), "maxiter": int(budget)})
        message = str(res.message)
    except _BudgetSpentError:
        message = "budget spent"
    finally:
        if bar is not None:
            bar.close()
    return log, message, time.perf_counter() - t0


def search_gradient(env_id: str, out: str, budget: int = 32, K: int = 3, periods: int = 2,
                    preset: str | None = None, space: str = "auto", seed: int = 1,
                    env_kwargs: dict | None = None, device: str = "cpu",
                    start: np.ndarray | None = None, progress: bool = True,
                    dtype: str = "float64", checkpoint: bool = False) -> dict:
    """L-BFGS-B from the paper's drive (or ``start``) over the drive space of CMA-ES, at most
    ``budget`` evaluations (episode + gradient); writes ``log.json`` (per evaluation x, Q,
    |gradient|, wall seconds, periods simulated) and ``best.json`` into ``out`` and returns
    the summary that ``optimize cmaes`` returns (``best_over_baseline``: Q / Q_baseline of the
    paper's drive where Q_baseline > 0, else None; ``best_improvement_over_abs_baseline``:
    (Q - Q_baseline) / |Q_baseline|, ``agents.ratios``; ...) plus the wall time and the
    periods simulated. The memory of the gradients is checked before any episode
    (``check_gradient_memory``: ``periods`` and ``budget`` bounded by it). ``device``,
    ``dtype``: of the torch env that takes the gradients (the reported drive is evaluated on
    the numpy env); ``checkpoint``: with the memory of one control interval
    (``micropump_env.adjoint``)."""
    if isinstance(budget, bool) or int(budget) != budget or budget < 2:
        raise ValueError(f"budget={budget!r}: must be an integer >= 2 (evaluations)")
    if isinstance(K, bool) or int(K) != K or K < 1:
        raise ValueError(f"K={K!r}: must be an integer >= 1 (harmonics)")
    env_kwargs = check_env_kwargs(env_id, env_kwargs or {})
    preset = check_preset(one_value(env_kwargs, "preset", preset, DEFAULT_PRESET, "preset"))
    env_kwargs.pop("preset", None)
    space = default_space(env_id) if space == "auto" else space
    check_new_run(out)
    exact = DriveObjective(env_id, {**env_kwargs, "preset": preset}, K=K, periods=periods,
                           seed=seed, space=space)
    grad = GradientObjective(exact, device=device, dtype=dtype, checkpoint=checkpoint,
                             evaluations=budget)
    drive = exact.drive()
    x0 = exact.baseline() if start is None else np.asarray(start, dtype=float)
    lo, hi = drive.bounds()
    os.makedirs(out, exist_ok=True)
    runs, message, wall = maximize_with_budget(grad, np.clip(x0, lo, hi),
                                               list(zip(lo, hi, strict=True)), budget,
                                               "gradient evaluations", progress)
    log = [{"x": r["x"], "Q_over_a3omega": r["value"], "grad_norm": r["grad_norm"],
            "ok": r["ok"], "reason": r["reason"], "wall_s": r["wall_s"],
            "periods_forward": periods * (k + 1), "periods_backward": periods * (k + 1)}
           for k, r in enumerate(runs)]
    ok = [r for r in log if np.isfinite(r["Q_over_a3omega"])]
    # written before the check: a run whose evaluations all failed keeps why (no NaN in JSON)
    write_atomic(os.path.join(out, "log.json"), json.dumps(
        [{k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in r.items()}
         for r in log], indent=1).encode())
    if not ok:
        raise AllEvaluationsFailedError(
            f"gradient search: every one of the {len(log)} evaluations failed "
            f"({log[0]['reason']}); the log is in {os.path.join(out, 'log.json')}")
    best = max(ok, key=lambda r: r["Q_over_a3omega"])
    result = {"best_x": best["x"], "best_score": best["Q_over_a3omega"],
              "evaluations": len(log), "method": "L-BFGS-B", "message": message,
              "wall_s": wall, "config": {"env": env_id, "env_kwargs": env_kwargs, "K": K,
                                         "periods": periods, "preset": preset,
                                         "space": space, "seed": seed},
              "provenance": run_provenance(env_id, env_kwargs)}
    base = exact(exact.baseline())
    q0 = base["Q_over_a3omega"]
    result["baseline_Q_over_a3omega"] = q0
    write_atomic(os.path.join(out, "best.json"), json.dumps(result, indent=1).encode())
    confirmed = exact(np.asarray(best["x"]))  # on the numpy env, as CMA-ES reports its drive
    record_reported_drive(out, best["x"], confirmed, search={"env": env_id, "K": K,
                                                              "space": space})
    return {"best_over_baseline": over_baseline(confirmed["Q_over_a3omega"], q0),
            "best_improvement_over_abs_baseline": improvement(confirmed["Q_over_a3omega"], q0),
            "best_Q_over_a3omega": confirmed["Q_over_a3omega"], "baseline_Q_over_a3omega": q0,
            "best_mean_power_over_baseline": confirmed["mean_power"] / base["mean_power"],
            "best_params": os.path.join(out, "best.json"), "evaluations": len(log),
            "env": env_id, "K": K, "space": space, "method": "L-BFGS-B",
            "wall_s": wall, "periods_forward": periods * len(log),
            "periods_backward": periods * len(log), "message": message}


class _BudgetSpentError(Exception):
    """The evaluation budget is spent (ends the L-BFGS-B run)."""

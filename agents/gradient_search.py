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
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from micropump_env.adjoint import episode_return_and_gradient
from solvers.io import write_atomic

from .cmaes import check_new_run, record_reported_drive
from .drive_search import default_space
from .evaluators import DEFAULT_PRESET, DriveObjective, check_env_kwargs, check_preset, one_value

__all__ = ["GRADIENT_METHODS", "GradientObjective", "maximize_with_budget", "search_gradient"]

GRADIENT_METHODS = ("L-BFGS-B",)


class GradientObjective:
    """``DriveObjective`` ``objective`` and its gradient in the drive parameters, by reverse
    mode through one torch env (built once, reset with the objective's seed per call) on
    ``device`` in ``dtype``."""

    def __init__(self, objective: DriveObjective, device: str = "cpu",
                 dtype: str = "float64", checkpoint: bool = False) -> None:
        """``checkpoint``: the gradient with the memory of one control interval
        (``micropump_env.adjoint``), at the cost of one more forward pass."""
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
    the summary that ``optimize cmaes`` returns (``best_over_baseline``, ...) plus the
    wall time and the periods simulated. ``device``, ``dtype``: of the torch env that takes
    the gradients (the reported drive is evaluated on the numpy env); ``checkpoint``: with
    the memory of one control interval (``micropump_env.adjoint``)."""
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
    grad = GradientObjective(exact, device=device, dtype=dtype, checkpoint=checkpoint)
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
    if not ok:
        raise RuntimeError(f"gradient search: no evaluation succeeded ({log[0]['reason']})")
    best = max(ok, key=lambda r: r["Q_over_a3omega"])
    write_atomic(os.path.join(out, "log.json"), json.dumps(log, indent=1).encode())
    result = {"best_x": best["x"], "best_score": best["Q_over_a3omega"],
              "evaluations": len(log), "method": "L-BFGS-B", "message": message,
              "wall_s": wall, "config": {"env": env_id, "env_kwargs": env_kwargs, "K": K,
                                         "periods": periods, "preset": preset,
                                         "space": space, "seed": seed}}
    base = exact(exact.baseline())
    q0 = base["Q_over_a3omega"]
    result["baseline_Q_over_a3omega"] = q0
    write_atomic(os.path.join(out, "best.json"), json.dumps(result, indent=1).encode())
    confirmed = exact(np.asarray(best["x"]))  # on the numpy env, as CMA-ES reports its drive
    record_reported_drive(out, best["x"], confirmed, search={"env": env_id, "K": K,
                                                              "space": space})
    return {"best_over_baseline": confirmed["Q_over_a3omega"] / q0 if q0 else None,
            "best_Q_over_a3omega": confirmed["Q_over_a3omega"], "baseline_Q_over_a3omega": q0,
            "best_mean_power_over_baseline": confirmed["mean_power"] / base["mean_power"],
            "best_params": os.path.join(out, "best.json"), "evaluations": len(log),
            "env": env_id, "K": K, "space": space, "method": "L-BFGS-B",
            "wall_s": wall, "periods_forward": periods * len(log),
            "periods_backward": periods * len(log), "message": message}


class _BudgetSpentError(Exception):
    """The evaluation budget is spent (ends the L-BFGS-B run)."""

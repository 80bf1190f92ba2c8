"""The open-loop drive search of ``micropump optimize cmaes``: the paper's drive as the start
and the reference, optional power budget and noise, CMA-ES, and the best drive re-evaluated on
the fixed-seed objective, recorded and drawn."""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from solvers.io import RUN_MARKER, read_run_marker, run_folder

from .cmaes import (
    CHECKPOINT,
    CMAES_MANIFEST,
    CheckpointError,
    CMAESRun,
    check_checkpoint,
    check_new_run,
    record_reported_drive,
)
from .evaluators import (
    DEFAULT_PRESET,
    AllEvaluationsFailedError,
    DriveObjective,
    check_env_id,
    check_env_kwargs,
    check_preset,
    check_seed,
    one_value,
    spins_pairs,
)
from .ratios import improvement, over_baseline

__all__ = ["check_options", "default_space", "search_drive"]


def default_space(env_id: str) -> str:
    """"wave" for force-driven particles (the peristaltic pump), "fourier" for the gear."""
    return "fourier" if spins_pairs(env_id) else "wave"


def search_drive(env_id: str, out: str, evaluator, budget: int = 64, K: int = 1,
                 periods: int = 2, preset: str | None = None, space: str = "auto",
                 sigma0: float = 1.0, popsize: int | None = None, restarts: int = 0,
                 restart_mode: str = "ipop", power_budget: float | None = None,
                 noise: bool = False, scales: bool = True, seed: int = 1,
                 env_kwargs: dict | None = None, start: np.ndarray | None = None,
                 resume: bool = False, progress: bool = False) -> dict:
    """CMA-ES over open-loop drives of ``env_id`` into ``out``; returns the summary
    (``best_over_baseline``: the ratio of the true, fixed-seed fluxes of the reported drive and
    of the paper's drive). ``power_budget``: a multiple of the baseline's mean power;
    ``noise``: every evaluation from a fresh random start, with pycma's noise handling (the
    reported drive is then the search mean); ``scales``: per-parameter step scales. Holds
    ``out`` locked (``solvers.io.run_folder``: a new or empty folder, or this kind's run
    folder) for the whole search; every option is
    checked before anything is evaluated or written. ``env_kwargs``: further environment
    arguments (e.g. ``{"case": "V", "peclet": 30}``; a ``preset`` there is taken when
    ``preset`` is None, an error when it differs from ``preset``; default "reduced");
    ``start``: the search's first mean (a drive of the search space, e.g. an earlier run's
    best; default the paper's drive, which stays the reference of
    ``best_over_baseline``)."""
    check_env_id(env_id)
    check_seed(seed)
    env_kwargs = check_env_kwargs(env_id, {} if env_kwargs is None else env_kwargs)
    preset = check_preset(one_value(env_kwargs, "preset", preset, DEFAULT_PRESET, "preset"))
    env_kwargs.pop("preset", None)
    if start is not None:
        sp = default_space(env_id) if space == "auto" else space
        dim = DriveObjective(env_id, {**(env_kwargs or {}), "preset": preset}, K=K,
                             space=sp).drive().dim
        if np.shape(start) != (dim,):
            raise ValueError(f"start: a drive of {dim} parameters is needed for the {sp} "
                             f"space with K = {K}, got {np.size(start)}")
    check_options(budget=budget, K=K, periods=periods, sigma0=sigma0, popsize=popsize,
                  restarts=restarts, power_budget=power_budget)
    if resume:
        _check_resumable(out)  # JSON only, before the folder is touched
    # no adopt=: an unmarked folder is never resumed (deciding that it is an earlier
    # version's run folder would mean unpickling its checkpoint)
    with run_folder(out, "cmaes", CMAES_MANIFEST, new=not resume,
                    what="CMA-ES run", hint="use resume= to continue it or another out="):
        if resume:
            _check_resumable(out)  # again under the lock (the folder may have changed)
        else:
            check_new_run(out)
        return _search(env_id, out, evaluator, budget, K, periods, preset, space, sigma0,
                       popsize, restarts, restart_mode, power_budget, noise, scales, seed,
                       resume, progress, dict(env_kwargs or {}), start)


def _check_resumable(out: str) -> None:
    """CheckpointError unless ``out`` is a run folder that a CMA-ES run marked
    (``solvers.io.RUN_MARKER`` of kind cmaes) holding a checkpoint with its record, of the
    recorded SHA-256 (``agents.cmaes.check_checkpoint``): what decides that the checkpoint may
    be unpickled, read from JSON and a hash only."""
    if not os.path.isdir(out):
        raise CheckpointError(f"resume={out}: no such folder")
    try:
        mark = read_run_marker(out)
    except ValueError as exc:
        raise CheckpointError(f"resume={out}: {exc}") from None
    if mark is None or mark["kind"] != "cmaes":
        raise CheckpointError(
            f"resume={out}: not the run folder of a CMA-ES run (it has "
            + (f"no {RUN_MARKER}" if mark is None else f"the {RUN_MARKER} of a {mark['kind']} "
               "run") + "); a checkpoint is unpickled only in a folder its run marked")
    check_checkpoint(os.path.join(out, CHECKPOINT))


def _is_int(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float, np.integer)) \
        and math.isfinite(v) and int(v) == v


def check_options(budget: int, K: int, periods: int, sigma0: float, popsize: int | None,
                  restarts: int, power_budget: float | None) -> None:
    """ValueError naming the parameter of the first bad value (``name=value: ...``)."""
    if not _is_int(budget) or budget <= 0:
        raise ValueError(f"budget={budget}: must be a positive number of evaluations")
    if not _is_int(K) or K < 1:
        raise ValueError(f"K={K}: must be a positive number of harmonics")
    if not _is_int(periods) or periods < 2:
        raise ValueError(f"periods={periods}: must be an integer >= 2 (the first is "
                         "start-up)")
    if not (math.isfinite(sigma0) and sigma0 > 0):
        raise ValueError(f"sigma0={sigma0}: must be a finite number > 0")
    if popsize is not None and (not _is_int(popsize) or popsize < 2):
        raise ValueError(f"popsize={popsize}: must be an integer >= 2 (CMA-ES ranks at "
                         "least two candidates per generation)")
    if not _is_int(restarts) or restarts < 0:
        raise ValueError(f"restarts={restarts}: must be an integer >= 0")
    if power_budget is not None and not (math.isfinite(power_budget) and power_budget > 0):
        raise ValueError(f"power_budget={power_budget}: must be a finite number > 0 (a "
                         "multiple of the baseline's mean power)")


def _search(env_id: str, out: str, evaluator, budget: int, K: int, periods: int, preset: str,
            space: str, sigma0: float, popsize: int | None, restarts: int, restart_mode: str,
            power_budget: float | None, noise: bool, scales: bool, seed: int, resume: bool,
            progress: bool, env_kwargs: dict, start: np.ndarray | None) -> dict:
    space = default_space(env_id) if space == "auto" else space
    exact = DriveObjective(env_id, {**env_kwargs, "preset": preset}, K=K, periods=periods,
                           seed=seed, space=space)
    x0 = exact.baseline()
    try:
        base_res = exact(x0)
    except TypeError as exc:  # an argument the environment does not take
        raise ValueError(f"env_kwargs={env_kwargs}: {str(exc).splitlines()[0]}") from None
    if not base_res["ok"]:  # the reference of every score: refused before the search
        raise ValueError(f"env_kwargs={env_kwargs}: the paper's drive, the reference of the "
                         f"search, fails in this configuration ({base_res['reason']})")
    base = base_res["Q_over_a3omega"]
    if power_budget is not None:
        exact = dataclasses.replace(exact, power_budget=power_budget * base_res["mean_power"])
    obj = dataclasses.replace(exact, seed=None) if noise else exact
    drive = exact.drive()
    run = CMAESRun(obj, x0 if start is None else start, sigma0, drive.bounds(), budget, out,
                   seed=seed, popsize=popsize,
                   restarts=restarts, restart_mode=restart_mode, noise_handling=noise,
                   stds=drive.stds() if scales else None,
                   config={"env": env_id, **({"env_kwargs": env_kwargs} if env_kwargs else {}),
                           **({"x0": [float(v) for v in start]} if start is not None else {}),
                           "K": K, "periods": periods, "preset": preset,
                           "space": space, "power_budget_over_baseline": power_budget})
    res = run.run(evaluator, resume=resume, progress=progress)
    # under noise the luckiest single evaluation is a poor answer: take the search mean
    best_x = res["mean_x"] if noise else res["best_x"]
    best = exact(np.asarray(best_x))
    if not best["ok"]:
        raise AllEvaluationsFailedError(
            f"CMA-ES: the best drive of the {res['evaluations']} evaluations fails "
            f"({best['reason']}): every evaluation failed; the log is in "
            f"{os.path.join(out, 'log.json')}")
    power0 = base_res["mean_power"]
    summary = {"best_over_baseline": over_baseline(best["Q_over_a3omega"], base),
               "best_improvement_over_abs_baseline": improvement(best["Q_over_a3omega"], base),
               "best_Q_over_a3omega": best["Q_over_a3omega"], "baseline_Q_over_a3omega": base,
               "best_mean_power_over_baseline": best["mean_power"] / power0 if power0 else None,
               "best_params": os.path.join(out, "best.json"),
               "evaluations": res["evaluations"], "env": env_id, "K": K, "space": space,
               "restarts_used": res["restarts_used"]}
    if power_budget is not None:
        summary["within_power_budget"] = best["within_power_budget"]
    record_reported_drive(out, best_x, best, search={"env": env_id, "K": K, "space": space})
    from .report import cmaes_figures

    summary.update(cmaes_figures(out, exact, best_x, x0))
    return summary

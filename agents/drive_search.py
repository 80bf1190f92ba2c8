"""The open-loop drive search of ``micropump optimize cmaes``: the paper's drive as the start
and the reference, optional power budget and noise, CMA-ES, and the best drive re-evaluated on
the fixed-seed objective, recorded and drawn."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from .cmaes import CMAESRun, record_reported_drive
from .evaluators import DriveObjective, check_env_id, spins_pairs


def default_space(env_id: str) -> str:
    """"wave" for force-driven particles (the peristaltic pump), "fourier" for the gear."""
    return "fourier" if spins_pairs(env_id) else "wave"


def search_drive(env_id: str, out: str, evaluator, budget: int = 64, K: int = 1,
                 periods: int = 2, preset: str = "reduced", space: str = "auto",
                 sigma0: float = 1.0, popsize: int | None = None, restarts: int = 0,
                 restart_mode: str = "ipop", power_budget: float | None = None,
                 noise: bool = False, scales: bool = True, seed: int = 1, resume: bool = False,
                 progress: bool = False) -> dict:
    """CMA-ES over open-loop drives of ``env_id`` into ``out``; returns the summary
    (``best_over_baseline``: the ratio of the true, fixed-seed fluxes of the reported drive and
    of the paper's drive). ``power_budget``: a multiple of the baseline's mean power;
    ``noise``: every evaluation from a fresh random start, with pycma's noise handling (the
    reported drive is then the search mean); ``scales``: per-parameter step scales."""
    check_env_id(env_id)
    if budget <= 0:
        raise ValueError(f"--budget {budget}: must be a positive number of evaluations")
    if power_budget is not None and not power_budget > 0:
        raise ValueError(f"--power-budget {power_budget}: must be > 0 (a multiple of the "
                         "baseline's mean power)")
    space = default_space(env_id) if space == "auto" else space
    exact = DriveObjective(env_id, {"preset": preset}, K=K, periods=periods, seed=seed,
                           space=space)
    x0 = exact.baseline()
    base_res = exact(x0)
    base = base_res["Q_over_a3omega"]
    if power_budget is not None:
        exact = dataclasses.replace(exact, power_budget=power_budget * base_res["mean_power"])
    obj = dataclasses.replace(exact, seed=None) if noise else exact
    drive = exact.drive()
    run = CMAESRun(obj, x0, sigma0, drive.bounds(), budget, out, seed=seed, popsize=popsize,
                   restarts=restarts, restart_mode=restart_mode, noise_handling=noise,
                   stds=drive.stds() if scales else None,
                   config={"env": env_id, "K": K, "periods": periods, "preset": preset,
                           "space": space, "power_budget_over_baseline": power_budget})
    res = run.run(evaluator, resume=resume, progress=progress)
    # under noise the luckiest single evaluation is a poor answer: take the search mean
    best_x = res["mean_x"] if noise else res["best_x"]
    best = exact(np.asarray(best_x))
    summary = {"best_over_baseline": best["Q_over_a3omega"] / base if base else None,
               "best_Q_over_a3omega": best["Q_over_a3omega"], "baseline_Q_over_a3omega": base,
               "best_mean_power_over_baseline": best["mean_power"] / base_res["mean_power"],
               "best_params": os.path.join(out, "best.json"),
               "evaluations": res["evaluations"], "env": env_id, "K": K, "space": space,
               "restarts_used": res["restarts_used"]}
    if power_budget is not None:
        summary["within_power_budget"] = best["within_power_budget"]
    record_reported_drive(out, best_x, best)
    from .report import cmaes_figures

    summary.update(cmaes_figures(out, exact, best_x, x0))
    return summary

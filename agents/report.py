"""Figures of a CMA-ES run: convergence and Q(t) of the best drive against the baseline."""

from __future__ import annotations

import json
import os

import numpy as np


def drive_Q(obj, x) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and Q/(a^3 omega) of every fluid step of drive ``x`` under ``obj``."""
    ep = obj.episode(np.asarray(x))
    return ep["dt"] * np.arange(1, len(ep["Q"]) + 1), np.array(ep["Q"]) / ep["a3omega"]


def _finish(fig, ax, xlabel: str, ylabel: str, path: str) -> str:
    """Label, save atomically and close a one-axes figure; returns its path."""
    import matplotlib.pyplot as plt

    from solvers.io import save_figure_atomic

    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend()
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)
    return path


def cmaes_figures(out: str, obj, best_x, x0) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(os.path.join(out, "log.json")) as f:
        log = json.load(f)
    # the true flux (a power-budget run ranks by a penalized score, logged beside it)
    s = np.array([r.get("Q_over_a3omega", r["score"]) for r in log], dtype=float)
    s[~np.isfinite(s)] = np.nan
    fig, ax = plt.subplots(figsize=(6, 3.8))
    ax.plot(s, ".", ms=3, alpha=0.5, label="evaluations")
    ax.plot(np.fmax.accumulate(np.nan_to_num(s, nan=-np.inf)), "-", label="best so far")
    conv = _finish(fig, ax, "evaluation", "Q / (a^3 omega)", os.path.join(out, "convergence.png"))
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for x, label in ((x0, "baseline (the paper's wave)"), (best_x, "best CMA-ES drive")):
        t, q = drive_Q(obj, np.asarray(x))
        ax.plot(t, obj_sign(obj) * q, label=label)
    qt = _finish(fig, ax, "t (s)", "Q / (a^3 omega), pumping direction",
                 os.path.join(out, "best_vs_baseline.png"))
    return {"convergence_plot": conv, "Q_plot": qt}


def obj_sign(obj) -> float:
    return float(obj.env_kwargs.get("direction", -1))

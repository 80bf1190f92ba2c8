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


def learning_curve(run: str, path: str, reference: dict | None = None,
                   command: str = "") -> str:
    """The deterministic evaluation return of a ``micropump train`` run (``OUT/eval``)
    against environment steps and against wall time (the run's mean rate), with horizontal
    lines at ``reference`` returns ({label: return}); ``command`` in the caption."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from solvers.io import save_figure_atomic

    ev = np.load(os.path.join(run, "eval", "evaluations.npz"))
    with open(os.path.join(run, "meta.json")) as f:
        meta = json.load(f)
    steps, ret = ev["timesteps"], ev["results"].mean(axis=1)
    rate = meta["steps_done"] / meta["wall_s"] if meta.get("wall_s") else None
    fig, axes = plt.subplots(1, 2 if rate else 1, figsize=(9, 3.6), squeeze=False)
    for ax, x, xlabel in zip(axes[0], (steps, steps / rate / 60 if rate else None),
                             ("environment steps", "wall time (min)")):
        ax.plot(x, ret, "o-", label=f"{meta['algo'].upper()}, seed {meta['seed']}")
        for label, value in (reference or {}).items():
            ax.axhline(value, ls="--", lw=1, color="gray")
            ax.text(x[0], value, f" {label}", va="bottom", fontsize=7, color="gray")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("evaluation return (4 periods)")
        ax.legend(fontsize=8)
    if command:
        fig.text(0.01, 0.005, command, fontsize=6, family="monospace")
    fig.tight_layout(rect=(0, 0.04 if command else 0, 1, 1))
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)
    return path

"""Figures of a CMA-ES run: convergence and Q(t) of the best drive against the baseline."""

from __future__ import annotations

import json
import os
import textwrap

import numpy as np

__all__ = ["CAPTION_WIDTH", "cmaes_figures", "drive_Q", "learning_curve", "obj_sign"]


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


CAPTION_WIDTH = 180  # characters of the command per caption line (monospace 6 pt, 9 in wide)


def learning_curve(runs: str | list[str], path: str, reference: dict | None = None,
                   command: str = "", title: str = "") -> str:
    """The deterministic evaluation return of ``micropump train`` runs (``OUT/eval``; one line
    per run, and their mean where they share the evaluation steps; for an RLlib run the mean
    return of its stochastic training episodes, ``progress.jsonl``) against environment steps
    and against wall time (each run's mean rate), with horizontal lines at ``reference``
    returns ({label: return}); ``command`` in the caption."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from solvers.io import save_figure_atomic

    runs = [runs] if isinstance(runs, str) else list(runs)
    curves = []
    for run in runs:
        with open(os.path.join(run, "meta.json")) as f:
            meta = json.load(f)
        rate = meta["steps_done"] / meta["wall_s"] if meta.get("wall_s") else None
        if meta.get("backend") == "rllib":  # no evaluation env: the training episodes
            with open(os.path.join(run, "progress.jsonl")) as f:
                lines = [json.loads(s) for s in f if s.strip()]
            lines = [ln for ln in lines if ln["episode_return_mean"] is not None]
            curves.append((meta, np.array([ln["env_steps"] for ln in lines]),
                           np.array([ln["episode_return_mean"] for ln in lines]), rate))
            continue
        ev = np.load(os.path.join(run, "eval", "evaluations.npz"))
        curves.append((meta, ev["timesteps"], ev["results"].mean(axis=1), rate))
    timed = all(c[3] for c in curves)
    fig, axes = plt.subplots(1, 2 if timed else 1, figsize=(9, 3.6), squeeze=False)
    same = len(curves) > 1 and all(np.array_equal(c[1], curves[0][1]) for c in curves)
    for j, (ax, xlabel) in enumerate(zip(axes[0], ("environment steps", "wall time (min)"))):
        for meta, steps, ret, rate in curves:
            x = steps if j == 0 else steps / rate / 60
            rllib = meta.get("backend") == "rllib"
            ax.plot(x, ret, "-" if rllib else "o-", ms=3, lw=1, alpha=0.7 if same else 1,
                    label=f"{meta['algo'].upper()}{' (RLlib), training episodes' if rllib else ''}"
                          f", seed {meta['seed']}")
        if same and j == 0:
            ax.plot(curves[0][1], np.mean([c[2] for c in curves], axis=0), "k-", lw=2,
                    label=f"mean of {len(curves)} seeds")
        x0 = curves[0][1][0] if j == 0 else curves[0][1][0] / curves[0][3] / 60
        for label, value in (reference or {}).items():
            ax.axhline(value, ls="--", lw=1, color="gray")
            ax.text(x0, value, f" {label}", va="bottom", fontsize=7, color="gray")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("evaluation return (4 periods)")
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    lines = textwrap.wrap(command, CAPTION_WIDTH) if command else []
    if lines:
        fig.text(0.01, 0.005, "\n".join(lines), fontsize=6, family="monospace")
    fig.tight_layout(rect=(0, 0.035 * len(lines) + (0.005 if lines else 0), 1, 1))
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)
    return path

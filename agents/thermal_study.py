"""Pumping with Brownian motion: the net flux of open-loop drives against the Peclet number,
with confidence intervals from independent seeds (``micropump thermal flux``).

Every (Peclet number) runs all drives x seeds as one batched vector environment; episode b
plays its drive for ``periods`` periods from seed ``seeds[b]`` (start jitter and thermal noise
both from it), and its flux is the period-mean Q/(a^3 omega) in the pumping direction over the
last ``periods - 1`` periods. A failed episode (e.g. the CFL limit) is counted and left out.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence

import numpy as np
from scipy import stats

from micropump_env.registration import BASE_ID

from .cmaes import load_drive
from .waveforms import OpenLoopPolicy, WaveDrive

__all__ = ["CONFIDENCE", "flux_vs_peclet", "interval", "play", "plot_flux_vs_peclet"]

CONFIDENCE = 0.95  # two-sided level of the intervals


def interval(values: Sequence[float]) -> dict:
    """Mean, standard error and the ``CONFIDENCE`` t-interval half-width of ``values``."""
    v = np.asarray(values, dtype=float)
    n = v.size
    if n == 0:
        return {"mean": None, "se": None, "ci": None, "n": 0}
    if n == 1:  # no spread from one sample: None (JSON null), never NaN
        return {"mean": float(v[0]), "se": None, "ci": None, "n": 1}
    se = float(v.std(ddof=1) / np.sqrt(n))
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * se)
    return {"mean": float(v.mean()), "se": se, "ci": half, "n": int(n)}


def play(env_kwargs: dict, drives: dict, seeds: Sequence[int], periods: int) -> dict:
    """Per drive the fluxes of its seeded episodes (and the failures) in one batched env.
    ``drives``: name -> (WaveDrive, x)."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    names = list(drives)
    B = len(names) * len(seeds)
    venv = gym.make_vec(BASE_ID, num_envs=B, max_episode_steps=None,
                        **env_kwargs)
    per = int(round(venv.unwrapped.period / venv.unwrapped.control_interval))
    policies = [OpenLoopPolicy(venv, *drives[n]) for n in names for _ in seeds]
    venv.reset(seed=[int(s) for _ in names for s in seeds])
    rewards = np.zeros((B, periods * per))
    alive = np.ones(B, dtype=bool)
    reasons = [""] * B
    for k in range(periods * per):
        act = np.stack([p() for p in policies]).astype(np.float32)
        _, r, term, _, info = venv.step(act)
        rewards[:, k] = np.where(alive, r, 0.0)
        for b in np.nonzero(term & alive)[0]:
            reasons[b] = str(info["reason"][b])
        alive &= ~term
    venv.close()
    Q = rewards[:, per:].sum(axis=1) / (periods - 1)
    out = {}
    for i, n in enumerate(names):
        sl = slice(i * len(seeds), (i + 1) * len(seeds))
        ok = alive[sl]
        out[n] = {"Q_over_a3omega": Q[sl][ok].tolist(), "failed": int((~ok).sum()),
                  "reasons": sorted({r for r in np.array(reasons)[sl] if r})}
    return out


def flux_vs_peclet(case: str, peclets: Sequence[float], seeds: Sequence[int],
                   drives: dict[str, str | None], periods: int = 4, preset: str = "reduced",
                   steps_per_period: int | None = None, progress: bool = False,
                   env_kwargs: dict | None = None) -> dict:
    """Q/(a^3 omega) of each drive at each Peclet number (``inf``: no noise) of peristaltic
    ``case``: mean, standard error and 95 % interval over ``seeds``. ``drives``: name -> the
    path of a CMA-ES ``best.json`` over the K = 3 travelling-wave space, or None for the
    paper's wave. Every argument is checked before any episode runs; the result's
    ``failed`` counts the episodes that stopped (their reasons in ``reasons``).
    ``env_kwargs``: further arguments of every env (e.g. the backend: ``{"backend":
    "torch"}``)."""
    from .evaluators import check_seed

    if isinstance(periods, bool) or int(periods) != periods or periods < 2:
        raise ValueError(f"periods={periods}: must be an integer >= 2 (the first is "
                         "start-up, the flux is the mean over the others)")
    if len(seeds) == 0:
        raise ValueError("seeds: at least one episode per point")
    for s in seeds:
        check_seed(s)
    for pe in peclets:
        if not pe > 0:
            raise ValueError(f"peclets: {pe}: Peclet numbers must be > 0 (inf: no noise)")
    wave = WaveDrive(n=6, K=3)
    table = {n: (wave, wave.baseline() if p is None else
                 load_drive(p, BASE_ID, {"case": case}, K=3, space="wave")[1])
             for n, p in drives.items()}
    kw = {**(env_kwargs or {}), "case": case, "preset": preset}
    if steps_per_period is not None:
        kw["steps_per_period"] = int(steps_per_period)
    rows = []
    it = list(peclets)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"case {case} (Peclet numbers)")
    for pe in it:
        env_kw = dict(kw) if math.isinf(pe) else {**kw, "peclet": float(pe)}
        res = play(env_kw, table, seeds, periods)
        for n, r in res.items():
            rows.append({"peclet": None if math.isinf(pe) else float(pe), "drive": n,
                         **interval(r["Q_over_a3omega"]), "failed": r["failed"],
                         "reasons": r["reasons"], "values": r["Q_over_a3omega"]})
    return {"case": case, "preset": preset, "periods": periods, "seeds": list(map(int, seeds)),
            "steps_per_period": steps_per_period, "confidence": CONFIDENCE,
            "drives": {n: p for n, p in drives.items()}, "rows": rows}


def plot_flux_vs_peclet(result: dict, path: str, command: str = "") -> None:
    """Q/(a^3 omega) against Pe per drive with the 95 % intervals (no noise drawn at the right
    edge, as Pe = infinity); ``command`` goes into the caption."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from solvers.io import save_figure_atomic

    rows = result["rows"]
    finite = sorted({r["peclet"] for r in rows if r["peclet"] is not None})
    x_inf = (max(finite) * 3) if finite else 1.0
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in result["drives"]:
        rs = [r for r in rows if r["drive"] == name and r["mean"] is not None]
        x = [x_inf if r["peclet"] is None else r["peclet"] for r in rs]
        ax.errorbar(x, [r["mean"] for r in rs], yerr=[r["ci"] or 0 for r in rs], marker="o",
                    capsize=3, label=name)
    ax.set_xscale("log")
    ax.set_xticks([*finite, x_inf], [*(f"{v:g}" for v in finite), "inf"])
    ax.set_xlabel("Peclet number P a / kT")
    ax.set_ylabel("Q / (a^3 omega)")
    ax.set_title(f"case {result['case']}: net flux with Brownian motion "
                 f"({len(result['seeds'])} seeds, {int(100 * result['confidence'])} % CI)",
                 fontsize=9)
    ax.legend()
    lines = textwrap.wrap(command, 105) if command else []
    if lines:
        fig.text(0.01, 0.005, "\n".join(lines), fontsize=6, family="monospace", va="bottom")
    fig.tight_layout(rect=(0, 0.012 + 0.022 * len(lines), 1, 1))
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)

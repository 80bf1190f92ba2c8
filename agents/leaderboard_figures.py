"""The figures of the leaderboard page (docs/leaderboard.md), drawn from the table that
``agents.leaderboard.build`` returns (its ``leaderboard.json``), and the learning curves of
the runs they show, read from each run's own evaluation record.

``write_figures(table, folder)`` writes ``FIGURES`` into ``folder`` (``micropump leaderboard
... --page PAGE`` writes them into ``figures/`` beside PAGE):

- ``leaderboard_aggregate.png``: per (recipe, budget) with runs on every task, the IQM of the
  normalized scores over the tasks with its stratified bootstrap interval;
- ``leaderboard_profiles.png``: per budget, the performance profiles of those aggregates
  (the fraction of runs scoring above tau) with their bootstrap bands;
- ``leaderboard_curves.png``: per task and budget, each entry's learning curve (the
  normalized return its runs recorded while training, against environment steps), the IQM
  over its seeds with a bootstrap band, and its held-out score at its steps.

The figures are deterministic: the bootstraps are seeded (the protocol's ``bootstrap_seed``),
matplotlib's default style is used whatever the user's matplotlibrc says, and the PNG
carries no software or time metadata, so the same table gives the same bytes with the same
matplotlib and FreeType.

``learning_curve(path, meta, kind)`` reads a run's record as data (numbers only; nothing
unpickled, no code of the folder run): ``CURVE_SOURCES`` says which record each kind has.
"""

from __future__ import annotations

import io
import json
import os

import numpy as np

from solvers.io import write_atomic

from .leaderboard_stats import curve_iqm, performance_profile, profile_band
from .policy_files import finite_number, shown

FIGURES = ("leaderboard_aggregate.png", "leaderboard_profiles.png", "leaderboard_curves.png")
# what each kind of run records while it trains (the learning curve the figures draw)
CURVE_SOURCES = {
    "sb3": "eval/evaluations.npz (stable-baselines3's EvalCallback): the mean return of its "
           "evaluation episodes (deterministic actions; n_eval episodes of an evaluation env "
           "seeded apart from training)",
    "rllib": "progress.jsonl: episode_return_mean, the mean return of the training episodes "
             "of each iteration (stochastic actions)",
    "apg": "meta.json history: mean_return of the evaluation episodes (deterministic "
           "actions; reset seeds eval_seed + k)",
    "callable": "meta.json history (optional; as APG's: a list of {env_steps, mean_return})",
}
# the legend's short name of each record
CURVE_RECORDS = {"sb3": "evaluation episodes", "rllib": "training episodes",
                 "apg": "evaluation episodes", "callable": "its history"}
MAX_CURVE_POINTS = 100_000  # points of one run's record; a longer one is not drawn
MAX_CURVE_BYTES = 16 * 2**20  # a record file (an SB3 evaluations.npz of 98k steps: 2 kB)
MAX_WHY_CHARS = 600  # why a run has no curve: one line of at most this many characters
DPI = 110
PROFILE_TAUS = 201  # thresholds of a performance profile
PANEL_W, PANEL_H = 5.2, 3.6  # inches of one panel
# a learning curve is drawn where its normalized scores stay within +-this (0 the random
# policy, 1 the CMA-ES drive): beyond it the panel would show nothing else, and the IQM band
# of scores near 1e308 overflows
MAX_CURVE_SCORE = 1e6
# the width of a character of the figures' sans-serif font, as a fraction of its size: a
# title is wrapped to the figure's width by it (DejaVu Sans averages about 0.55)
CHAR_WIDTH = 0.6

__all__ = ["CHAR_WIDTH", "CURVE_RECORDS", "CURVE_SOURCES", "DPI", "FIGURES", "MAX_CURVE_BYTES",
           "MAX_CURVE_POINTS", "MAX_CURVE_SCORE", "MAX_WHY_CHARS", "PROFILE_TAUS",
           "learning_curve", "normalized_curves", "write_figures"]


# -- learning curves from the runs' records -------------------------------------------------
def _numbers(values, where: str, what: str) -> np.ndarray:
    """``values`` (a list of JSON values or a real numeric array) as a flat float array;
    ValueError naming ``where`` for anything else (a dict, a string, an integer too large for
    a float, an array of complex numbers or dates)."""
    if isinstance(values, np.ndarray):
        if values.dtype.kind not in "iuf":
            raise ValueError(f"{where}: {what} of dtype {values.dtype}: not real numbers")
        return values.astype(float).ravel()
    out = [finite_number(x) for x in values]
    if any(x is None for x in out):
        bad = next(x for x, f in zip(values, out, strict=True) if f is None)
        raise ValueError(f"{where}: {what} {shown(bad)}: not a finite number")
    return np.asarray(out, dtype=float)


def _points(steps, values, where: str) -> dict:
    """A record's points as {"env_steps", "returns"} (sorted by steps, the last of repeated
    steps kept: a resumed run may evaluate a step again); ValueError naming ``where``."""
    s = _numbers(steps, where, "steps")
    v = _numbers(values, where, "returns")
    if s.size == 0 or s.size != v.size:
        raise ValueError(f"{where}: {s.size} steps and {v.size} returns")
    if s.size > MAX_CURVE_POINTS:
        raise ValueError(f"{where}: {s.size} points, more than {MAX_CURVE_POINTS}")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(v)) and np.all(s >= 0)):
        raise ValueError(f"{where}: steps and returns must be finite (steps >= 0)")
    order = np.argsort(s, kind="stable")
    s, v = s[order], v[order]
    last = np.append(s[1:] != s[:-1], True)  # the last point of each step
    return {"env_steps": [int(x) if float(x).is_integer() else float(x) for x in s[last]],
            "returns": v[last].tolist()}


def _read(path: str, run: str) -> bytes:
    """The bytes of a run's record ``path``: a regular file reached from the run folder
    ``run`` through no symbolic link (``eval/`` a link to another run's would show that
    run's curve)."""
    from .policy_files import read_checked

    return read_checked(path, MAX_CURVE_BYTES, root=run)


def _sb3_curve(path: str) -> dict:
    from .policy_files import read_npz

    where = os.path.join(path, "eval", "evaluations.npz")
    # members read as data (no pickles, no header claiming more than the member holds),
    # numbers only (not dates, not complex; EvalCallback's successes are bools)
    arrays = read_npz(_read(where, path), where, "biuf", MAX_CURVE_BYTES)
    if "timesteps" not in arrays or "results" not in arrays:
        raise ValueError(f"{where}: not an EvalCallback record (no timesteps and results "
                         "arrays)")
    steps, results = arrays["timesteps"], arrays["results"]
    for key, a in (("timesteps", steps), ("results", results)):
        if a.dtype.kind not in "iuf":
            raise ValueError(f"{where}: {key} of dtype {a.dtype}: not real numbers")
    results = np.asarray(results, dtype=float)
    if results.ndim != 2 or results.shape[0] != np.size(steps) or results.shape[1] == 0:
        raise ValueError(f"{where}: results of shape {results.shape} for {np.size(steps)} "
                         "evaluations")
    return _points(steps, results.mean(axis=1), where)


def _rllib_curve(path: str) -> dict:
    where = os.path.join(path, "progress.jsonl")
    steps, values = [], []
    for line in _read(where, path).decode("utf-8", errors="replace").splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue  # a line cut by an interruption
        s, v = (row.get("env_steps"), row.get("episode_return_mean")) if isinstance(row, dict) \
            else (None, None)
        # numbers only (a JSON integer of 400 digits is no float: not one)
        if finite_number(s) is not None and finite_number(v) is not None:
            steps.append(s)
            values.append(v)
    return _points(steps, values, where)


def _history_curve(meta: dict) -> dict:
    history = meta.get("history")
    if not isinstance(history, list) or not history:
        raise ValueError("meta.json records no history (env_steps, mean_return)")
    rows = [r for r in history if isinstance(r, dict)]
    return _points([r.get("env_steps") for r in rows], [r.get("mean_return") for r in rows],
                   "meta.json history")


def learning_curve(path: str, meta: dict, kind: str) -> dict:
    """The learning curve a run recorded while it trained (``CURVE_SOURCES[kind]``):
    ``{"source", "env_steps", "returns"}`` (returns: the record's mean return at each step),
    or ``{"source": None, "why"}`` where the run has no readable record (it is not drawn)."""
    try:
        if kind == "sb3":
            curve = _sb3_curve(path)
        elif kind == "rllib":
            curve = _rllib_curve(path)
        elif kind in ("apg", "callable"):
            curve = _history_curve(meta)
        else:
            raise ValueError(f"kind {kind!r}: no record known")
    except (ValueError, OSError) as exc:
        why = " ".join(str(exc).split())
        return {"source": None, "why": why if len(why) <= MAX_WHY_CHARS else
                f"{why[:MAX_WHY_CHARS]}... ({len(why)} characters)"}
    return {"source": CURVE_SOURCES[kind], "record": CURVE_RECORDS[kind], **curve}


def normalized_curves(entry: dict, references: dict) -> list[tuple[list, list]]:
    """An entry's learning curves, normalized as its scores are (0 the random policy, 1 the
    CMA-ES drive, by their mean returns on the held-out episodes), one (steps, scores) pair
    a seed that has a record and can be drawn: a curve whose normalized scores are not
    finite or leave +-``MAX_CURVE_SCORE`` (returns of 1e308 in a record) is left out, so
    that the band over the seeds stays finite and the legend, which counts these pairs,
    counts the curves drawn."""
    lo = references["random"]["mean_return"]
    hi = references["cmaes"]["mean_return"]
    out = []
    for c in entry.get("curves") or []:
        if not c.get("source"):
            continue
        with np.errstate(over="ignore", invalid="ignore"):
            score = (np.asarray(c["returns"], dtype=float) - lo) / (hi - lo)
        if np.all(np.isfinite(score)) and np.all(np.abs(score) <= MAX_CURVE_SCORE):
            out.append((c["env_steps"], score.tolist()))
    return out


# -- drawing --------------------------------------------------------------------------------
def _figure(ncols: int, nrows: int = 1, height: float = PANEL_H):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(PANEL_W * ncols, height * nrows))
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str) -> None:
    """The PNG of ``fig``, written atomically, with no metadata that changes between runs
    (matplotlib writes its version as "Software"; a PNG has no date)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    write_atomic(path, buf.getvalue())


def _colors(table: dict) -> dict:
    """One color per recipe (over the whole table), the same in every figure."""
    labels = sorted({e["recipe"] for t in table["tasks"].values() for e in t["entries"]})
    cycle = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
             "tab:pink", "tab:gray", "tab:olive", "tab:cyan"]
    return {label: cycle[i % len(cycle)] for i, label in enumerate(labels)}


def _suptitle(fig, text: str, fontsize: float = 10) -> None:
    """The figure's title, wrapped to its width (a one-panel figure cut a long title at both
    edges)."""
    import textwrap

    width = fig.get_figwidth() * 72 / (CHAR_WIDTH * fontsize)  # characters a line holds
    fig.suptitle(textwrap.fill(text, max(int(width), 20)), fontsize=fontsize)


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])


def _seeds_text(agg: dict, min_seeds: int) -> str:
    n = agg["n_seeds"]
    text = str(n[0]) if len(set(n)) == 1 else "/".join(map(str, n))
    return text + ("" if agg["enough_seeds"] else f" (of {min_seeds})")


def _aggregate_figure(table: dict, path: str, colors: dict) -> None:
    p = table["protocol"]
    aggs = table.get("aggregate") or []
    fig = _figure(2, height=max(PANEL_H, 0.45 * len(aggs) + 1.4))
    ax = fig.add_subplot(1, 1, 1)
    if not aggs:
        _empty(ax, "no recipe and budget has runs on every task")
    else:
        for y, a in enumerate(reversed(aggs)):
            lo, hi = a["iqm_ci95"]
            full = a["enough_seeds"]
            c = colors.get(a["recipe"], "k")
            if lo is not None:
                ax.plot([lo, hi], [y, y], color=c, lw=4 if full else 1.5, alpha=0.6,
                        solid_capstyle="butt")
            ax.plot([a["iqm"]], [y], "o", color=c, mfc=c if full else "white", ms=8)
        ax.set_yticks(range(len(aggs)))
        ax.set_yticklabels([f"{a['recipe']}, at most {a['budget']:,} steps, seeds "
                            f"{_seeds_text(a, p['min_seeds'])}" for a in reversed(aggs)],
                           fontsize=8)
        for x, name in ((0.0, "random policy"), (1.0, "CMA-ES drive")):
            ax.axvline(x, color="0.6", ls=":", lw=1)
            ax.text(x, len(aggs) - 0.4, name, fontsize=7, ha="center", color="0.4")
        ax.set_ylim(-0.6, len(aggs) - 0.2)
        ax.set_xlabel("IQM of normalized scores over the tasks (0: random policy, 1: CMA-ES "
                      "drive)")
        ax.set_title(f"Aggregate over {len(aggs[0]['tasks'])} tasks: IQM with its "
                     f"{p['ci']:.0%} stratified bootstrap interval ({p['bootstrap']} "
                     f"resamples)\nhollow: fewer than {p['min_seeds']} seeds on a task",
                     fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def _profile_figure(table: dict, path: str, colors: dict) -> None:
    p = table["protocol"]
    aggs = table.get("aggregate") or []
    budgets = sorted({a["budget"] for a in aggs})
    fig = _figure(max(len(budgets), 1))
    if not budgets:
        _empty(fig.add_subplot(1, 1, 1), "no recipe and budget has runs on every task")
    else:
        scores = np.concatenate([np.concatenate([np.asarray(s, float) for s in a["normalized"]])
                                 for a in aggs])
        taus = np.linspace(min(0.0, scores.min()) - 0.05, max(1.0, scores.max()) + 0.05,
                           PROFILE_TAUS)
        for k, budget in enumerate(budgets):
            ax = fig.add_subplot(1, len(budgets), k + 1)
            for a in (a for a in aggs if a["budget"] == budget):
                c = colors.get(a["recipe"], "k")
                prof = performance_profile(a["normalized"], taus)
                lo, hi = profile_band(a["normalized"], taus, p["bootstrap"], p["ci"],
                                      p["bootstrap_seed"])
                ax.plot(taus, prof, color=c, lw=1.6, ls="-" if a["enough_seeds"] else "--",
                        label=f"{a['recipe']} ({_seeds_text(a, p['min_seeds'])} seeds)")
                ax.fill_between(taus, lo, hi, color=c, alpha=0.18, lw=0)
            for x in (0.0, 1.0):
                ax.axvline(x, color="0.6", ls=":", lw=1)
            ax.set_xlabel("normalized score tau")
            ax.set_ylabel("fraction of runs with score > tau")
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"at most {budget:,} steps", fontsize=9)
            ax.legend(fontsize=6.5, loc="lower left")
            ax.grid(alpha=0.3)
    _suptitle(fig, f"Performance profiles over the tasks, {p['ci']:.0%} bootstrap bands")
    fig.tight_layout()
    _save(fig, path)


def _curves_figure(table: dict, path: str, colors: dict) -> None:
    p = table["protocol"]
    tasks = list(table["tasks"])
    budgets = sorted({e["budget"] for t in table["tasks"].values() for e in t["entries"]})
    fig = _figure(max(len(budgets), 1), max(len(tasks), 1))
    if not budgets:
        _empty(fig.add_subplot(1, 1, 1), "no entries")
    for i, task in enumerate(tasks):
        t = table["tasks"][task]
        for k, budget in enumerate(budgets):
            ax = fig.add_subplot(len(tasks), len(budgets), i * len(budgets) + k + 1)
            ax.set_title(f"{task}: at most {budget:,} steps", fontsize=8)
            entries = [e for e in t["entries"] if e["budget"] == budget]
            if not entries:
                _empty(ax, "no entry")
                continue
            for e in entries:
                c = colors.get(e["recipe"], "k")
                curves = normalized_curves(e, t["references"])
                records = sorted({rec["record"] for rec in e.get("curves") or []
                                  if rec.get("source")})
                label = (f"{e['recipe']} ({', '.join(records) or 'no record'}: {len(curves)} "
                         f"of {e['n_seeds']} seeds)")
                if curves:
                    cur = curve_iqm(curves, p["bootstrap"], p["ci"], p["bootstrap_seed"])
                    if cur["steps"]:
                        ax.plot(cur["steps"], cur["iqm"], color=c, lw=1.5, label=label)
                        ax.fill_between(cur["steps"], cur["lo"], cur["hi"], color=c,
                                        alpha=0.18, lw=0)
                        label = None
                # the held-out score at the run's steps (the table's number)
                ax.plot([float(np.median(e["steps"]))], [e["iqm"]], "*", color=c, ms=10,
                        mec="k", mew=0.5, label=label)
            for y in (0.0, 1.0):
                ax.axhline(y, color="0.6", ls=":", lw=1)
            ax.set_xlabel("environment steps of training")
            ax.set_ylabel("normalized return (IQM over seeds)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6, loc="best")
    _suptitle(fig, f"Learning curves: each run's own record, IQM over seeds with a "
                   f"{p['ci']:.0%} bootstrap band; star: the held-out score")
    fig.tight_layout()
    _save(fig, path)


def write_figures(table: dict, folder: str) -> list[str]:
    """Draw ``FIGURES`` of ``table`` (``agents.leaderboard.build``'s) into ``folder``
    (created if missing), each written atomically; returns their paths."""
    import matplotlib.style

    paths = [os.path.join(folder, name) for name in FIGURES]
    colors = _colors(table)
    # matplotlib's defaults, not the user's matplotlibrc: the same bytes everywhere
    with matplotlib.style.context("default"):
        _aggregate_figure(table, paths[0], colors)
        _profile_figure(table, paths[1], colors)
        _curves_figure(table, paths[2], colors)
    return paths

"""Parameter studies of the pumps (a grid over nu, omega, x3 width, amplitude, ...) with the
seed's drive, on the same evaluators as CMA-ES; results as CSV and a plot.

The CSV is rewritten (atomically) after every finished point, so an interrupted sweep keeps the
points it finished. A point that fails (a value the pump refuses, a simulation that stops) is
recorded with ``ok`` False and its ``error`` and the other points go on."""

from __future__ import annotations

import csv
import io
import itertools
import math
import os

from solvers.io import is_interrupt, run_folder, user_interrupts, write_atomic

from .evaluators import DriveObjective, check_env_id, env_parameters

__all__ = ["CSV_NAME", "MANIFEST", "RESULT_FIELDS", "check_grid", "parse_grid", "point_label",
           "run_sweep"]

RESULT_FIELDS = ("Q_over_a3omega", "mean_power", "ok", "error")
CSV_NAME = "sweep.csv"
MANIFEST = (CSV_NAME, "sweep.png")  # what a sweep writes into its folder


def parse_grid(items: list[str]) -> dict[str, list[float]]:
    """``["nu=1,10", "W3=4,8,12"]`` -> {"nu": [1, 10], "W3": [4, 8, 12]}."""
    grid = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"grid item {it!r}: expected NAME=v1,v2,...")
        k, v = it.split("=", 1)
        k = k.strip()
        if not k:
            raise ValueError(f"grid item {it!r}: expected NAME=v1,v2,...")
        if k in grid:
            raise ValueError(f"grid item {it!r}: {k} is given twice")
        try:
            grid[k] = [float(s) for s in v.split(",") if s.strip()]
        except ValueError:
            raise ValueError(f"grid item {it!r}: values must be numbers") from None
        if not grid[k]:
            raise ValueError(f"grid item {it!r}: no values")
    return grid


def check_grid(env_id: str, grid: dict[str, list[float]]) -> None:
    """ValueError naming the valid names unless every axis of ``grid`` is a parameter of
    ``env_id``."""
    valid = env_parameters(env_id)
    unknown = [k for k in grid if k not in valid]
    if unknown:
        raise ValueError(f"grid name{'s' if len(unknown) > 1 else ''} "
                         f"{', '.join(map(repr, unknown))}: not a parameter of {env_id}; "
                         f"valid names: {', '.join(valid)}")


def _point(args) -> dict:
    """One grid point with the paper's drive; a failure is returned as ``error``, not raised,
    so that the other points of the same ``map`` survive it."""
    env_id, kw, periods = args
    try:
        obj = DriveObjective(env_id, kw, K=1, periods=periods)
        r = obj(obj.baseline())
    except Exception as exc:  # recorded in the CSV, unless it is Ctrl-C inside a numba kernel
        if is_interrupt(exc):
            raise KeyboardInterrupt from exc
        return {"Q_over_a3omega": math.nan, "mean_power": math.nan, "ok": False,
                "error": f"{type(exc).__name__}: {exc}".replace("\n", " ")}
    error = "" if r["ok"] else f"simulation stopped: {r.get('reason') or 'no reason given'}"
    return {"Q_over_a3omega": r["Q_over_a3omega"], "mean_power": r["mean_power"],
            "ok": bool(r["ok"]), "error": error}


def point_label(row: dict, names: list[str]) -> str:
    """``W3=4 nu=1``: the grid coordinates of a row."""
    return " ".join(f"{k}={row[k]:g}" for k in names)


def run_sweep(env_id: str, grid: dict[str, list[float]], out: str, evaluator,
              periods: int = 2, base_kwargs: dict | None = None,
              batch: int | None = None) -> list[dict]:
    """Run the paper's drive at every point of ``grid`` and write ``sweep.csv`` (one row a
    point: the grid values, ``Q_over_a3omega``, ``mean_power``, ``ok``, ``error``) and
    ``sweep.png`` (the finished points) into ``out``, which it holds locked. Points go to
    ``evaluator.map`` ``batch`` at a time (default: all at once) and the CSV is rewritten
    after each batch, so an interruption loses at most the batch in flight. Returns the rows;
    failed points have ``ok`` False and their ``error``."""
    check_env_id(env_id)
    check_grid(env_id, grid)
    DriveObjective(env_id, dict(base_kwargs or {}), K=1, periods=periods)  # checks periods
    if batch is not None and (int(batch) != batch or batch < 1):
        raise ValueError(f"batch={batch!r}: must be a positive integer")
    names = list(grid)
    points = [dict(zip(names, vals)) for vals in itertools.product(*grid.values())]
    tasks = [(env_id, {**(base_kwargs or {}), **pt}, periods) for pt in points]
    batch = int(batch or len(tasks))
    path = os.path.join(out, CSV_NAME)
    with run_folder(out, "sweep", MANIFEST, what="sweep"):
        rows: list[dict] = []
        for start in range(0, len(tasks), batch):
            with user_interrupts():
                res = evaluator.map(_point, tasks[start:start + batch])
            for pt, r in zip(points[start:start + batch], res):
                rows.append({**pt, **{k: r[k] for k in RESULT_FIELDS}})
                _write_csv(path, names, rows)
        done = [r for r in rows if r["ok"]]
        if done:
            _plot(done, names, os.path.join(out, "sweep.png"))
    return rows


def _write_csv(path: str, names: list[str], rows: list[dict]) -> None:
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, fieldnames=[*names, *RESULT_FIELDS])
    w.writeheader()
    w.writerows(rows)
    write_atomic(path, text.getvalue())


def _plot(rows: list[dict], names: list[str], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from solvers.io import save_figure_atomic

    first = names[0]
    others = names[1:]
    fig, ax = plt.subplots(figsize=(6, 4))
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in others), []).append(r)
    for key, rr in groups.items():
        rr = sorted(rr, key=lambda r: r[first])
        label = ", ".join(f"{k}={v:g}" for k, v in zip(others, key)) or None
        ax.plot([r[first] for r in rr], [r["Q_over_a3omega"] for r in rr], "o-", label=label)
    ax.set_xlabel(first)
    ax.set_ylabel("Q / (a^3 omega) in the pumping direction")
    if others:
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)

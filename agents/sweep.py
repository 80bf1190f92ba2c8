"""Parameter studies of the pumps (a grid over nu, omega, x3 width, amplitude, ...) with the
seed's drive, on the same evaluators as CMA-ES; results as CSV and a plot."""

from __future__ import annotations

import csv
import io
import itertools
import os

from solvers.io import write_atomic

from .evaluators import DriveObjective, check_env_id


def parse_grid(items: list[str]) -> dict[str, list[float]]:
    """``["nu=1,10", "W3=4,8,12"]`` -> {"nu": [1, 10], "W3": [4, 8, 12]}."""
    grid = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"grid item {it!r}: expected NAME=v1,v2,...")
        k, v = it.split("=", 1)
        try:
            grid[k.strip()] = [float(s) for s in v.split(",") if s.strip()]
        except ValueError:
            raise ValueError(f"grid item {it!r}: values must be numbers") from None
        if not grid[k.strip()]:
            raise ValueError(f"grid item {it!r}: no values")
    return grid


def _point(args):
    obj, x = args
    return obj(x)


def run_sweep(env_id: str, grid: dict[str, list[float]], out: str, evaluator,
              periods: int = 2, base_kwargs: dict | None = None) -> list[dict]:
    check_env_id(env_id)
    if os.path.exists(os.path.join(out, "sweep.csv")):
        raise FileExistsError(f"{out!r} already holds a sweep: choose another --out")
    os.makedirs(out, exist_ok=True)
    names = list(grid)
    points = [dict(zip(names, vals)) for vals in itertools.product(*grid.values())]
    tasks = []
    for pt in points:
        kw = {**(base_kwargs or {}), **pt}
        obj = DriveObjective(env_id, kw, K=1, periods=periods)
        tasks.append((obj, obj.baseline()))
    res = evaluator.map(_point, tasks)
    rows = [{**pt, "Q_over_a3omega": r["Q_over_a3omega"], "mean_power": r["mean_power"],
             "ok": r["ok"]} for pt, r in zip(points, res)]
    path = os.path.join(out, "sweep.csv")
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_atomic(path, text.getvalue())
    _plot(rows, names, os.path.join(out, "sweep.png"))
    return rows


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

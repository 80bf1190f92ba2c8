"""Speed of the core at the sizes issue 30 names, through interfaces every commit since the
batched core has (so that ``ab.py --same-script`` times the same script against an older
checkout): env steps per second of the single ``PeristalticPump-v1`` env (cases II and V) and
of ``GearPump-v1`` (v0 at the commits before the v1 ids), of the native batched env at
B = 32, and the bare fluid step (unsteady Stokes in a 24 x 6 x 4 duct, 12 x 3 x 2 elements,
N = 4, nu = 1, dt = 0.01, BDF1, no convection; the projection and the coupled scheme).
Medians and best over ``--repeats``; random actions from a seeded action space; compile and
set-up excluded.

    python benchmarks/core_speed.py [--steps 24] [--repeats 5] [--fluid-steps 40]
                                    [--parts single batch fluid] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _common import emit, machine

import micropump_env  # noqa: F401
from solvers.sem import box_mesh
from solvers.sem.navier_stokes import NavierStokes


def _current(name: str) -> str:
    """The v1 id where this checkout registers it, else v0 (the same dynamics at the commits
    this script is timed against: ``ab.py --same-script`` runs it from older checkouts)."""
    return f"{name}-v1" if f"{name}-v1" in gym.registry else f"{name}-v0"


SINGLE = {"II": (_current("PeristalticPump"), {"case": "II"}),
          "V": (_current("PeristalticPump"), {"case": "V"}),
          "gear": (_current("GearPump"), {})}
BATCH = 32
DUCT = ((24.0, 6.0, 4.0), (12, 3, 2), 4)  # lengths (um), elements, N


def _rates(step, n: int, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            step()
        out.append(n / (time.perf_counter() - t0))
    return out


def _summary(rates: list[float], scale: float = 1.0) -> dict:
    r = np.asarray(rates) * scale
    return {"median": round(float(np.median(r)), 3), "best": round(float(r.max()), 3),
            "spread": round(float(r.max() - r.min()), 3)}


def single(name: str, steps: int, repeats: int) -> dict:
    env_id, kw = SINGLE[name]
    env = gym.make(env_id, max_episode_steps=None, **kw)
    env.reset(seed=0)
    env.action_space.seed(0)
    env.step(env.action_space.sample())  # compile
    rates = _rates(lambda: env.step(env.action_space.sample()), steps, repeats)
    env.close()
    return {"steps_per_s": _summary(rates)}


def batch(name: str, steps: int, repeats: int) -> dict:
    env_id, kw = SINGLE[name]
    venv = gym.make_vec(env_id, num_envs=BATCH, max_episode_steps=None, **kw)
    venv.reset(seed=0)
    venv.action_space.seed(0)
    venv.step(venv.action_space.sample())
    n = max(2, steps // 4)
    rates = _rates(lambda: venv.step(venv.action_space.sample()), n, repeats)
    venv.close()
    return {"B": BATCH, "env_steps_per_s": _summary(rates, BATCH)}


def fluid(scheme: str, steps: int, repeats: int) -> dict:
    mesh = box_mesh(*DUCT)
    ns = NavierStokes(mesh, nu=1.0, dt=0.01, forcing=(1.0, 0.0, 0.0), scheme=scheme, order=1,
                      convection=False)
    ns.run(3)  # factorizations, compile
    ms = []
    for _ in range(repeats):
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            ns.step()
            times.append(time.perf_counter() - t0)
        ms.append(1e3 * float(np.median(times)))
    return {"unknowns": int(ns.u.size), "ms_per_step": {
        "median": round(float(np.median(ms)), 4), "best": round(float(min(ms)), 4),
        "spread": round(float(max(ms) - min(ms)), 4)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=24, help="env steps per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--fluid-steps", type=int, default=40)
    ap.add_argument("--parts", nargs="+", default=["single", "batch", "fluid"],
                    choices=["single", "batch", "fluid"])
    ap.add_argument("--cases", nargs="+", default=list(SINGLE), choices=list(SINGLE))
    ap.add_argument("--out")
    a = ap.parse_args()
    res: dict = {"machine": machine(), "steps": a.steps, "repeats": a.repeats}
    if "single" in a.parts:
        res["single"] = {c: single(c, a.steps, a.repeats) for c in a.cases}
    if "batch" in a.parts:
        res["batch"] = {c: batch(c, a.steps, a.repeats) for c in a.cases if c == "II"}
    if "fluid" in a.parts:
        res["fluid"] = {s: fluid(s, a.fluid_steps, a.repeats) for s in ("projection", "coupled")}
    emit(res, a.out)


if __name__ == "__main__":
    main()

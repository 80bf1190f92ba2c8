"""Cost of thermal noise: the time step of a pump with kT > 0 (Pe = 30) against the
deterministic pump of the same configuration, one fluid step of each in alternation (the
machine's speed drifts; medians over ``--fluid-steps``), and the env step likewise (blocks of
``--steps``), for the peristaltic case V (quasi-steady Stokes: the noise enters the load, the
Brownian midpoint scheme adds one envelope evaluation of the particles and their RFD images
and one at the midpoint), case II (linearized fluctuating hydrodynamics: a second, linear fluid
solve) and the gear; plus the noise draw alone. ``thermal_step_ratio`` is case V's fluid-step
ratio (the case whose drive gives Pe about 150 in water); the others are listed with it.

    python benchmarks/thermal.py [--steps S] [--repeats R] [--fluid-steps N] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _common import emit, machine

import micropump_env  # noqa: F401
from micropump_env.env import FAILURES
from solvers.sem.fluctuations import stochastic_stress

CASES = {"V": ("PeristalticPump-v1", {"case": "V"}),
         "II": ("PeristalticPump-v1", {"case": "II"}),
         "gear": ("GearPump-v1", {})}
PECLET = 30.0


def _rate(env, steps: int, seed: int) -> float:
    env.reset(seed=seed)
    a = np.random.default_rng(seed).uniform(-1, 1, (steps, *env.action_space.shape))
    t0 = time.perf_counter()
    for k in range(steps):
        if any(env.step(a[k].astype(np.float32))[2:4]):
            env.reset()
    return (time.perf_counter() - t0) / steps


def _fluid_steps(det, th, n: int) -> tuple[float, float, int]:
    """Median seconds of one fluid step of each pump, alternating step by step (a step that
    fails, e.g. at the CFL limit, restarts both pumps and is not counted), and the failures."""
    td, tt = [], []
    failures = 0
    while len(td) < n:
        t0 = time.perf_counter()
        det.advance(1)
        t1 = time.perf_counter()
        try:
            th.advance(1)
        except FAILURES:
            failures += 1
            det.reset()
            th.reset()
            continue
        tt.append(time.perf_counter() - t1)
        td.append(t1 - t0)
    return float(np.median(td)), float(np.median(tt)), failures


def case(name: str, steps: int, repeats: int, fluid_steps: int) -> dict:
    env_id, kw = CASES[name]
    det = gym.make(env_id, **kw)
    th = gym.make(env_id, **kw, peclet=PECLET)
    for e in (det, th):
        _rate(e, 1, 0)  # compile, factorize
    t_det, t_th = [], []
    for r in range(repeats):  # alternation
        t_det.append(_rate(det, steps, r + 1))
        t_th.append(_rate(th, steps, r + 1))
    md, mt = float(np.median(t_det)), float(np.median(t_th))
    fd, ft, failures = _fluid_steps(det.unwrapped.pump, th.unwrapped.pump, fluid_steps)
    return {"env": env_id, **kw, "peclet": PECLET, "kT": th.unwrapped.pump.kT,
            "deterministic_fluid_step_ms_median": round(1e3 * fd, 3),
            "thermal_fluid_step_ms_median": round(1e3 * ft, 3),
            "fluid_step_ratio": round(ft / fd, 3), "thermal_fluid_step_failures": failures,
            "deterministic_env_step_ms_median": round(1e3 * md, 3),
            "thermal_env_step_ms_median": round(1e3 * mt, 3), "env_step_ratio": round(mt / md, 3),
            "fluid_steps_per_env_step": det.unwrapped.n_sub}


def noise_draw(repeats: int) -> dict:
    env = gym.make("PeristalticPump-v1", case="V")
    s = stochastic_stress(env.unwrapped.pump.ops)
    rng = np.random.default_rng(0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(20):
            s.sample([rng], 1.0)
        times.append((time.perf_counter() - t0) / 20)
    return {"normals_per_draw": s.n_normals,
            "draw_ms_median": round(1e3 * float(np.median(times)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8, help="env steps per timing (default 8)")
    ap.add_argument("--repeats", type=int, default=5, help="timings per variant (default 5)")
    ap.add_argument("--fluid-steps", type=int, default=200,
                    help="alternated fluid steps per variant (default 200)")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    res = {name: case(name, args.steps, args.repeats, args.fluid_steps) for name in args.cases}
    out = {"machine": machine(), "steps": args.steps, "repeats": args.repeats,
           "fluid_steps": args.fluid_steps, "cases": res, "noise_draw": noise_draw(args.repeats)}
    if "V" in res:
        out["thermal_step_ratio"] = res["V"]["fluid_step_ratio"]
    out["thermal_step_ratio_per_case"] = {k: v["fluid_step_ratio"] for k, v in res.items()}
    out["thermal_env_step_ratio_per_case"] = {k: v["env_step_ratio"] for k, v in res.items()}
    emit(out, args.out)


if __name__ == "__main__":
    main()

"""Environment throughput: steps per second of PeristalticPump-v1 (case II) and GearPump-v1
at the reduced preset (control interval T/16), one environment and several in parallel
(gymnasium AsyncVectorEnv, one process each), and the first and later reset times.

    python benchmarks/env_step.py [--steps S] [--repeats R] [--parallel P] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _common import emit, machine

import micropump_env  # noqa: F401


def one_env(env_id: str, steps: int, repeats: int) -> dict:
    t0 = time.perf_counter()
    env = gym.make(env_id)
    t_make = time.perf_counter() - t0
    t0 = time.perf_counter()
    env.reset(seed=0)
    first_reset = time.perf_counter() - t0
    env.step(env.action_space.sample())  # numba compile
    rates, resets = [], []
    for r in range(repeats):
        t0 = time.perf_counter()
        env.reset(seed=r + 1)
        resets.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(env.action_space.sample())
        rates.append(steps / (time.perf_counter() - t0))
    env.close()
    return {"make_s": round(t_make, 3), "first_reset_s": round(first_reset, 4),
            "later_reset_s_median": round(float(np.median(resets)), 4),
            "steps_per_s_median": round(float(np.median(rates)), 2),
            "substeps_per_step": env.unwrapped.n_sub}


def vector_env(env_id: str, n: int, steps: int, repeats: int) -> dict:
    venv = gym.vector.AsyncVectorEnv([lambda: gym.make(env_id)] * n)
    venv.reset(seed=list(range(n)))
    venv.step(venv.action_space.sample())
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            venv.step(venv.action_space.sample())
        rates.append(n * steps / (time.perf_counter() - t0))
    venv.close()
    return {"envs": n, "total_steps_per_s_median": round(float(np.median(rates)), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--out")
    args = ap.parse_args()
    res = {"machine": machine(),
           "preset": "reduced", "control_interval": "T/16", "steps": args.steps,
           "repeats": args.repeats}
    for env_id, key in (("PeristalticPump-v1", "peristaltic"), ("GearPump-v1", "gear")):
        res[key] = one_env(env_id, args.steps, args.repeats)
        res[key]["parallel"] = vector_env(env_id, args.parallel, args.steps // 2,
                                          max(1, args.repeats // 2))
    res["peristaltic_steps_per_s"] = res["peristaltic"]["steps_per_s_median"]
    res["gear_steps_per_s"] = res["gear"]["steps_per_s_median"]
    emit(res, args.out)


if __name__ == "__main__":
    main()

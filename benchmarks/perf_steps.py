"""N env steps after one warm step, for counting instructions with ``perf stat`` (robust to
the machine's load, unlike timings): the count of N steps minus the count of 0 steps, over N,
is one env step.

    OPENBLAS_NUM_THREADS=1 NUMBA_NUM_THREADS=1 perf stat -e instructions:u -x, \\
        python benchmarks/perf_steps.py --steps 8 --case II --num-envs 1
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import micropump_env  # noqa: F401

CASES = {"II": ("PeristalticPump-v1", {"case": "II"}), "V": ("PeristalticPump-v1", {"case": "V"}),
         "gear": ("GearPump-v1", {})}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8, help="env steps after the warm one")
    ap.add_argument("--case", choices=list(CASES), default="II")
    ap.add_argument("--num-envs", type=int, default=1, help="1: gym.make; B: gym.make_vec")
    a = ap.parse_args()
    env_id, kw = CASES[a.case]
    env = (gym.make(env_id, **kw) if a.num_envs == 1
           else gym.make_vec(env_id, num_envs=a.num_envs, **kw))
    env.reset(seed=0)
    act = np.full(env.action_space.shape, 0.5, dtype=np.float32)
    env.step(act)  # warm: numba's cache, the solvers' factors
    for _ in range(a.steps):
        env.step(act)


if __name__ == "__main__":
    main()

"""Agreement of the torch backend with numpy over whole env episodes (float64): 64 control
intervals of random actions from reset seed 3, on both backends, for the gear and the thermal
cases at Peclet 30 (the same noise draws); the largest difference of the rewards, the fluxes
of every fluid step and the positions, relative to the largest value, and of the float32
observations. (tests/test_envs.py runs cases II and V whole; the tests keep these shorter.)

    python benchmarks/agreement.py [--cases gear thermal_V thermal_II] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _common import emit, machine

import micropump_env  # noqa: F401

CASES = {"thermal_V": ("PeristalticPump-v1", {"case": "V", "peclet": 30.0}),
         "thermal_II": ("PeristalticPump-v1", {"case": "II", "peclet": 30.0}),
         "gear": ("GearPump-v1", {})}
INTERVALS, SEED = 64, 3


def compare(env_id: str, kwargs: dict) -> dict:
    envs = {bk: gym.make(env_id, backend=bk, **kwargs) for bk in ("numpy", "torch")}
    for env in envs.values():
        env.reset(seed=SEED)
    shape = (INTERVALS, *envs["numpy"].action_space.shape)
    actions = np.random.default_rng(0).uniform(-1, 1, shape).astype(np.float32)
    runs, seconds = {}, {}
    for bk, env in envs.items():
        t0 = time.perf_counter()
        runs[bk] = [env.step(a) for a in actions]
        seconds[bk] = time.perf_counter() - t0

    def rel(key):
        a, b = (np.asarray(key(runs[bk]), dtype=float) for bk in ("numpy", "torch"))
        return float(np.abs(b - a).max() / np.abs(a).max())

    return {"env": env_id, "kwargs": kwargs, "intervals": INTERVALS, "seed": SEED,
            "truncated": bool(runs["torch"][-1][3]),
            "reward_rel": rel(lambda run: [s[1] for s in run]),
            "Q_rel": rel(lambda run: np.concatenate([np.atleast_1d(s[4]["Q"]) for s in run])),
            "positions_rel": rel(lambda run: [s[4]["positions"] for s in run]),
            "obs_abs": float(np.abs(np.array([s[0] for s in runs["torch"]])
                                    - np.array([s[0] for s in runs["numpy"]])).max()),
            "seconds": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    emit({"machine": {**machine(), "torch": torch.__version__},
          "runs": {c: compare(*CASES[c]) for c in args.cases}}, args.out)


if __name__ == "__main__":
    main()

"""The bang-bang probe of the robust time stepping: random actions at the corners of the action
box (each channel +-1, held for ``HOLD`` control steps) on full episodes of a pump env, all
episodes as one batched vector env; prints JSON: terminations (with their reasons), the
sub-steps the fluid took, and the wall time.

    python benchmarks/bang_bang.py --env PeristalticPump-v0 --episodes 64
    python benchmarks/bang_bang.py --env GearPump-v0 --episodes 64
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

HOLD = 4  # control steps an action is held


def bang_bang(env_id: str, episodes: int, seed: int = 0, steps: int | None = None,
              **env_kwargs) -> dict:
    """Episodes ``seed`` .. ``seed + episodes - 1`` of random +-1 actions held ``HOLD``
    steps (the action stream of episode b from ``numpy.random.default_rng(seed + b)``)."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    venv = gym.make_vec(env_id, num_envs=episodes, vectorization_mode="vector_entry_point",
                        **env_kwargs)
    horizon = steps or venv.unwrapped.max_episode_steps or 64
    rngs = [np.random.default_rng(seed + b) for b in range(episodes)]
    venv.reset(seed=seed)
    shape = venv.single_action_space.shape
    alive = np.ones(episodes, dtype=bool)
    reasons: list[str] = []
    substeps = np.zeros(episodes, dtype=np.int64)
    cut_steps = 0
    t0 = time.perf_counter()
    act = None
    for k in range(horizon):
        if k % HOLD == 0:
            act = np.stack([r.choice([-1.0, 1.0], size=shape) for r in rngs]).astype(np.float32)
        _, _, term, trunc, info = venv.step(act)
        substeps += np.where(alive, info["substeps"], 0)
        cut_steps += int(np.sum(alive & (info["substeps"] > venv.unwrapped.n_sub)))
        for b in np.nonzero(term & alive)[0]:
            reasons.append(f"episode {seed + b}, step {k + 1}: {info['reason'][b]}")
        alive &= ~(term | trunc)
    wall = time.perf_counter() - t0
    n_sub = venv.unwrapped.n_sub
    venv.close()
    return {"env": env_id, "episodes": episodes, "seeds": [seed, seed + episodes - 1],
            "control_steps": horizon, "hold": HOLD, "terminations": len(reasons),
            "reasons": reasons, "fluid_steps_nominal": int(horizon * n_sub),
            "fluid_steps_taken_mean": float(substeps.mean()),
            "fluid_steps_taken_max": int(substeps.max()),
            "control_steps_sub_stepped": cut_steps, "wall_s": wall,
            "machine": platform.processor() or platform.machine()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="PeristalticPump-v0")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, help="control steps (default: the env's horizon)")
    p.add_argument("--env-kwargs", type=json.loads, default={})
    a = p.parse_args()
    print(json.dumps(bang_bang(a.env, a.episodes, a.seed, a.steps, **a.env_kwargs), indent=1))


if __name__ == "__main__":
    main()

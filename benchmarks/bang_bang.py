"""The bang-bang probe of the robust time stepping: random actions at the corners of the action
box (each channel +-1, held for ``HOLD`` control steps) on full episodes of a pump env, all
episodes as one batched vector env; prints JSON: terminations (with their reasons), the
sub-steps the fluid took, and the wall time.

    python benchmarks/bang_bang.py --env PeristalticPump-v1 --episodes 64
    python benchmarks/bang_bang.py --env GearPump-v1 --episodes 64
    python benchmarks/bang_bang.py --accuracy --episodes 4   # sub-stepped intervals' error

``--accuracy``: episodes of the same action streams played alone at the env's steps per
period and at 2 and 4 times as many, the flux of every control interval against the finest;
the intervals the fluid sub-stepped against the others (the scheme's own error).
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


def interval_accuracy(env_id: str, episodes: int, seed: int = 0, steps: int | None = None,
                      refine: tuple = (1, 2, 4), **env_kwargs) -> dict:
    """The flux of each control interval (the env's reward, Q over a^3 omega) of the bang-bang
    stream of episodes ``seed`` ... at ``steps_per_period`` times each factor of ``refine``,
    against the finest: max and mean absolute error over the intervals the fluid sub-stepped
    at the nominal resolution and over the others."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    base = gym.make(env_id, **env_kwargs).unwrapped
    spp = int(base.pump.steps_per_period)
    horizon = steps or 64
    rows = {f: [] for f in refine}
    cut = []
    for b in range(episodes):
        rng = np.random.default_rng(seed + b)
        acts = [rng.choice([-1.0, 1.0], size=base.action_space.shape).astype(np.float32)
                for _ in range(0, horizon, HOLD)]
        for f in refine:
            env = gym.make(env_id, **{**env_kwargs, "steps_per_period": spp * f})
            env.reset(seed=seed + b)
            for k in range(horizon):
                _, r, term, _, info = env.step(acts[k // HOLD])
                if term:
                    raise RuntimeError(f"episode {seed + b} at {spp * f} steps a period "
                                       f"ended: {info['reason']}")
                rows[f].append(r)
                if f == refine[0]:
                    cut.append(info["substeps"] > env.unwrapped.n_sub)
            env.close()
    fine = np.array(rows[refine[-1]])
    cut = np.array(cut)
    out = {"env": env_id, "episodes": episodes, "control_steps": horizon,
           "steps_per_period": [spp * f for f in refine],
           "sub_stepped_intervals": int(cut.sum()), "intervals": int(cut.size)}
    for f in refine[:-1]:
        err = np.abs(np.array(rows[f]) - fine)
        out[f"error_vs_{spp * refine[-1]}_at_{spp * f}"] = {
            "sub_stepped_max": float(err[cut].max()) if cut.any() else None,
            "sub_stepped_mean": float(err[cut].mean()) if cut.any() else None,
            "others_max": float(err[~cut].max()), "others_mean": float(err[~cut].mean())}
    out["flux_scale_mean_abs"] = float(np.mean(np.abs(fine)))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="PeristalticPump-v1")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, help="control steps (default: the env's horizon)")
    p.add_argument("--env-kwargs", type=json.loads, default={})
    p.add_argument("--accuracy", action="store_true",
                   help="the flux error of sub-stepped intervals (module docstring)")
    a = p.parse_args()
    run = interval_accuracy if a.accuracy else bang_bang
    print(json.dumps(run(a.env, a.episodes, a.seed, a.steps, **a.env_kwargs), indent=1))


if __name__ == "__main__":
    main()

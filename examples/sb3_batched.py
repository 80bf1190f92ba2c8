"""Train stable-baselines3's PPO directly on the native batched vector env, without
`micropump train`: B pumps stepped in lockstep (`gym.make_vec`, same-step autoreset) behind
`agents.vec_env.BatchedVecEnv` (SB3's VecEnv interface), episode statistics and observation
normalization as SB3 users know them. Saves OUT/model.zip and OUT/vecnormalize.pkl, which
`examples/load_sb3_model.py OUT` plays.

    python examples/sb3_batched.py --out my_ppo --steps 4096 --n-envs 8
"""

from __future__ import annotations

import argparse
import json
import os

import gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

import micropump_env  # noqa: F401  (registers the environments)
from agents.vec_env import BatchedVecEnv

ROLLOUT_STEPS = 64  # PPO's n_steps per env: one episode of 64 control intervals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for model.zip and vecnormalize.pkl")
    ap.add_argument("--env", default="PeristalticPump-v1", help="environment id")
    ap.add_argument("--steps", type=int, default=4096, help="environment steps (default 4096)")
    ap.add_argument("--n-envs", type=int, default=8, help="pumps in the batch (default 8)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    venv = gym.make_vec(args.env, num_envs=args.n_envs, autoreset_mode="SameStep")
    vec = BatchedVecEnv(venv)
    vec.seed(args.seed)
    vec = VecNormalize(VecMonitor(vec), gamma=0.99)
    model = PPO("MlpPolicy", vec, n_steps=ROLLOUT_STEPS, batch_size=ROLLOUT_STEPS,
                seed=args.seed, verbose=0)
    model.learn(total_timesteps=args.steps)
    os.makedirs(args.out, exist_ok=True)
    model.save(os.path.join(args.out, "model.zip"))
    vec.save(os.path.join(args.out, "vecnormalize.pkl"))
    with open(os.path.join(args.out, "meta.json"), "w") as f:  # what load_sb3_model reads
        json.dump({"algo": "ppo", "env_id": args.env, "env_kwargs": {}}, f)
    vec.close()
    print(json.dumps({"out": args.out, "steps": int(model.num_timesteps)}))


if __name__ == "__main__":
    main()

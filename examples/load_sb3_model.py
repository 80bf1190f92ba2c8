"""Load a trained model with plain stable-baselines3 (`VecNormalize.load` + `PPO.load` or
`SAC.load`) and play one deterministic episode beside the paper's drive: what a folder of
`micropump train` (or of examples/sb3_batched.py) holds is an ordinary SB3 model.

    python examples/load_sb3_model.py results/rl/ppo_caseII_65k_s0 [--seed 123]

It needs a whole SB3 save: a folder `micropump train` wrote, or a shipped PPO folder of
results/rl/. The shipped SAC and leaderboard models are acting archives (results/README.md),
which SB3's `load` does not take; `micropump evaluate FOLDER` plays those.
"""

from __future__ import annotations

import argparse
import json
import os

import gymnasium as gym
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import micropump_env  # noqa: F401  (registers the environments)
from agents.baselines import baseline_policy, rollout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="holds model.zip, vecnormalize.pkl and meta.json")
    ap.add_argument("--seed", type=int, default=123, help="the episode's reset seed")
    args = ap.parse_args()
    with open(os.path.join(args.folder, "meta.json")) as f:
        meta = json.load(f)  # which env, with which arguments, and which algorithm
    env_id, kwargs = meta["env_id"], meta.get("env_kwargs", {})
    venv = DummyVecEnv([lambda: gym.make(env_id, **kwargs)])
    venv = VecNormalize.load(os.path.join(args.folder, "vecnormalize.pkl"), venv)
    venv.training, venv.norm_reward = False, False  # evaluation: frozen statistics
    model = {"ppo": PPO, "sac": SAC}[meta["algo"]].load(os.path.join(args.folder,
                                                                     "model.zip"), env=venv)
    venv.seed(args.seed)
    obs, total, done = venv.reset(), 0.0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, dones, _ = venv.step(action)
        total, done = total + float(reward[0]), bool(dones[0])
    venv.close()
    env = gym.make(env_id, **kwargs)
    paper = rollout(env, baseline_policy(env), 10**9, seed=args.seed)["return"]
    print(json.dumps({"return": total, "paper_drive_return": paper,
                      "over_paper_drive": total / paper}))


if __name__ == "__main__":
    main()

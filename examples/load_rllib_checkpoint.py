"""Load the policy of an RLlib training (`micropump train ppo --library rllib`) with plain
RLlib (`RLModule.from_checkpoint`) and play one deterministic episode beside the paper's drive.

    python examples/load_rllib_checkpoint.py results/rl/RUN_FOLDER [--seed 123]
"""

from __future__ import annotations

import argparse
import json
import os

import gymnasium as gym
import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.rl_module import RLModule

import micropump_env  # noqa: F401  (registers the environments)
from agents.baselines import baseline_policy, rollout

# where the policy's module lies inside an RLlib (new API stack) algorithm checkpoint
MODULE_PATH = ("learner_group", "learner", "rl_module", "default_policy")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="holds checkpoint/ and meta.json")
    ap.add_argument("--seed", type=int, default=123, help="the episode's reset seed")
    args = ap.parse_args()
    with open(os.path.join(args.folder, "meta.json")) as f:
        meta = json.load(f)
    module = RLModule.from_checkpoint(os.path.join(os.path.abspath(args.folder), "checkpoint",
                                                   *MODULE_PATH))
    env = gym.make(meta["env_id"], **meta.get("env_kwargs", {}))
    obs, _ = env.reset(seed=args.seed)
    total, done = 0.0, False
    while not done:
        with torch.no_grad():
            out = module.forward_inference({Columns.OBS: torch.as_tensor(obs[None])})
        inputs = out[Columns.ACTION_DIST_INPUTS].numpy()[0]
        action = np.clip(inputs[:inputs.size // 2], -1, 1)  # the Gaussian's mean
        obs, reward, term, trunc, _ = env.step(action)
        total, done = total + float(reward), term or trunc
    paper = rollout(env, baseline_policy(env), 10**9, seed=args.seed)["return"]
    print(json.dumps({"return": total, "paper_drive_return": paper,
                      "over_paper_drive": total / paper}))


if __name__ == "__main__":
    main()

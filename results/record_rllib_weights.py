#!/usr/bin/env python3
"""Add the record of its checkpoint's files (``checkpoint_files`` in meta.json: the SHA-256 of
every file of ``checkpoint/``) to RLlib training folders written before trainings recorded it,
so that ``micropump evaluate`` and ``micropump leaderboard`` (which read only recorded files,
agents.rllib.load_policy) and ``--resume`` (agents.rllib.verify_checkpoint) take them.

A trusted migration, run once on the project's own folders: it hashes what is there, so it
vouches for the folder as it is. Before it writes the record it loads each policy twice, by
RLlib's ``RLModule.from_checkpoint`` (which unpickles the checkpoint: the reason this is run
only on trusted folders) and by ``agents.rllib.load_policy`` (weights only), and writes
nothing unless their actions agree on random observations (max |difference| printed).

    python results/record_rllib_weights.py [FOLDER ...]

Without folders: every RLlib folder that git tracks in this checkout (results/rl/rllib-*,
results/runs/*rllib*, tests/fixtures/rl/rllib-*), not an untracked one (a training under way
writes its own record). A folder that already has the record is checked and left as it is.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from agents.rllib import (  # noqa: E402
    MODULE_PATH,
    RECORD_KEY,
    checkpoint_files,
    latest_checkpoint,
    load_policy,
    read_meta,
)
from solvers.io import write_json_atomic  # noqa: E402

OBSERVATIONS = 256  # random observations on which the two loaders' actions are compared


def tracked_folders() -> list[str]:
    """The RLlib folders of this checkout that git tracks (by their checkpoint's
    rllib_checkpoint.json)."""
    out = subprocess.run(["git", "ls-files", "*/checkpoint/rllib_checkpoint.json"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    return sorted(os.path.dirname(os.path.dirname(os.path.join(ROOT, p))) for p in out)


def reference_actions(ck: str, obs: np.ndarray) -> np.ndarray:
    """The actions of RLlib's own loader (unpickles: trusted folders only)."""
    import torch
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.rl_module import RLModule

    module = RLModule.from_checkpoint(os.path.join(os.path.abspath(ck), *MODULE_PATH))
    out = []
    for o in obs:  # one at a time, as the policy is called (a batch sums in another order)
        with torch.no_grad():
            d = module.forward_inference({Columns.OBS: torch.as_tensor(o[None])})
        mean = d[Columns.ACTION_DIST_INPUTS].numpy()[0]
        out.append(np.clip(mean[:mean.size // 2], -1.0, 1.0))
    return np.stack(out)


def migrate(folder: str, rng: np.random.Generator) -> float:
    """Record ``folder``'s checkpoint in its meta.json after the two loaders agreed; returns
    the largest difference of their actions."""
    meta = read_meta(folder)
    ck = latest_checkpoint(folder)
    if ck is None:
        raise SystemExit(f"{folder}: no RLlib checkpoint")
    files = checkpoint_files(ck)
    if meta.get(RECORD_KEY) not in (None, files):
        raise SystemExit(f"{folder}: meta.json records other files than its checkpoint's")
    new = {**meta, RECORD_KEY: files}
    policy = load_policy(folder, new)
    import gymnasium as gym

    import micropump_env  # noqa: F401  (registers the environments)

    env = gym.make(meta["env_id"], **meta["env_kwargs"])
    n_obs = int(np.prod(env.observation_space.shape))
    env.close()
    obs = rng.normal(0.0, 1.0, (OBSERVATIONS, n_obs)).astype(np.float32)
    mine = np.stack([policy(o) for o in obs])
    diff = float(np.max(np.abs(mine - reference_actions(ck, obs))))
    if diff > 0.0:
        raise SystemExit(f"{folder}: the weights-only policy differs from RLlib's by {diff}")
    if meta.get(RECORD_KEY) is None:
        # the same layout as the training's own writes (solvers.io.write_json_atomic)
        write_json_atomic(os.path.join(folder, "meta.json"), new)
    return diff


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="*", help="RLlib training folders (default: the tracked)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    for folder in args.folders or tracked_folders():
        diff = migrate(folder, rng)
        print(json.dumps({"folder": os.path.relpath(folder, ROOT), "max_abs_diff": diff}))


if __name__ == "__main__":
    main()

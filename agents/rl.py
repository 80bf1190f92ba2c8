"""Reinforcement learning on the pump environments with stable-baselines3: PPO or SAC over
``SubprocVecEnv`` + ``VecNormalize``, checkpoints that include the normalization statistics,
TensorBoard logs, and an evaluation callback that records the paper baseline's return beside
the agent's. Needs the ``rl`` extra (stable-baselines3, torch)."""

from __future__ import annotations

import json
import os
import time

import numpy as np

from solvers.io import write_json_atomic

from .evaluators import check_env_id

ALGOS = ("ppo", "sac")


def make_vec_env(env_id: str, n_envs: int = 2, seed: int = 0, env_kwargs: dict | None = None,
                 subproc: bool = True):
    """``n_envs`` monitored environments (env i seeded with seed + i), in subprocesses when
    ``subproc`` and n_envs > 1: stable-baselines3's own ``make_vec_env``."""
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    cls = SubprocVecEnv if subproc and n_envs > 1 else DummyVecEnv
    # "module:id" makes a fresh worker process import (and so register) the environments
    return sb3_make_vec_env(f"micropump_env:{env_id}", n_envs=int(n_envs), seed=seed,
                            env_kwargs=env_kwargs or {}, vec_env_cls=cls)


def baseline_return(env_id: str, env_kwargs: dict | None = None, seed: int = 0) -> float:
    """Return of one full episode of the paper's drive."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    from .baselines import baseline_policy, rollout

    env = gym.make(env_id, **(env_kwargs or {}))
    r = rollout(env, baseline_policy(env), 10**6, seed=seed)
    env.close()
    return r["return"]


def train(algo: str, env_id: str, steps: int, out: str, n_envs: int = 2, seed: int = 0,
          env_kwargs: dict | None = None, eval_freq: int | None = None, n_eval: int = 1,
          subproc: bool = True, verbose: int = 0) -> dict:
    """Train and save ``model.zip`` and ``vecnormalize.pkl`` into ``out``."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
    from stable_baselines3.common.vec_env import VecNormalize

    if algo not in ALGOS:
        raise ValueError(f"algorithm {algo!r}: must be one of {ALGOS}")
    check_env_id(env_id)
    if int(steps) != steps or steps <= 0:
        raise ValueError(f"steps={steps!r}: must be a positive number of environment steps")
    if os.path.exists(os.path.join(out, "model.zip")):
        raise FileExistsError(f"{out!r} already holds a trained model: choose another --out")
    os.makedirs(out, exist_ok=True)
    env_kwargs = env_kwargs or {}
    venv = VecNormalize(make_vec_env(env_id, n_envs, seed, env_kwargs, subproc),
                        norm_obs=True, norm_reward=True, gamma=0.99)
    eval_env = VecNormalize(make_vec_env(env_id, 1, seed + 1000, env_kwargs, False),
                            norm_obs=True, norm_reward=False, training=False)
    base = baseline_return(env_id, env_kwargs, seed)
    eval_freq = eval_freq or max(64, steps // (4 * n_envs))

    class BaselineEval(EvalCallback):
        def _on_step(self) -> bool:
            self.eval_env.obs_rms = self.training_env.obs_rms  # share normalization
            ok = super()._on_step()
            if self.n_calls % self.eval_freq == 0:
                self.logger.record("eval/baseline_return", base)
            return ok

    callbacks = CallbackList([
        CheckpointCallback(save_freq=max(eval_freq, 1), save_path=os.path.join(out, "checkpoints"),
                           name_prefix=algo, save_vecnormalize=True),
        BaselineEval(eval_env, n_eval_episodes=n_eval, eval_freq=eval_freq,
                     best_model_save_path=os.path.join(out, "best"),
                     log_path=os.path.join(out, "eval"), deterministic=True)])
    if algo == "ppo":
        model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, learning_rate=3e-4,
                    seed=seed, tensorboard_log=os.path.join(out, "tb"), verbose=verbose)
    else:
        model = SAC("MlpPolicy", venv, learning_starts=min(256, steps // 2), batch_size=64,
                    seed=seed, tensorboard_log=os.path.join(out, "tb"), verbose=verbose)
    t0 = time.perf_counter()
    model.learn(total_timesteps=int(steps), callback=callbacks)
    wall = time.perf_counter() - t0
    model.save(os.path.join(out, "model.zip"))
    venv.save(os.path.join(out, "vecnormalize.pkl"))
    meta = {"algo": algo, "env_id": env_id, "env_kwargs": env_kwargs, "steps": int(steps),
            "n_envs": n_envs, "seed": seed, "wall_s": wall, "baseline_return": base}
    write_json_atomic(os.path.join(out, "meta.json"), meta)
    venv.close()
    eval_env.close()
    return meta


def evaluate(model_path: str, episodes: int = 1, seed: int = 123) -> dict:
    """Reload a trained model (with its normalization statistics) and run ``episodes``
    deterministic episodes (stable-baselines3's ``evaluate_policy``); compares with the
    paper's baseline."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecNormalize

    folder = model_path if os.path.isdir(model_path) else os.path.dirname(model_path)
    meta_path = os.path.join(folder, "meta.json")
    zip_path = os.path.join(folder, "model.zip") if os.path.isdir(model_path) else model_path
    if not (os.path.exists(meta_path) and os.path.exists(zip_path)):
        raise ValueError(f"model {model_path!r}: expected a folder written by `micropump train` "
                         "(model.zip, vecnormalize.pkl, meta.json)")
    with open(meta_path) as f:
        meta = json.load(f)
    venv = make_vec_env(meta["env_id"], 1, seed, meta["env_kwargs"], subproc=False)
    venv = VecNormalize.load(os.path.join(folder, "vecnormalize.pkl"), venv)
    venv.training, venv.norm_reward = False, False
    model = {"ppo": PPO, "sac": SAC}[meta["algo"]].load(zip_path)
    returns, _ = evaluate_policy(model, venv, n_eval_episodes=int(episodes), deterministic=True,
                                 return_episode_rewards=True)
    returns = [float(r) for r in returns]
    venv.close()
    base = meta.get("baseline_return")
    mean = float(np.mean(returns))
    return {"episodes": int(episodes), "mean_return": mean, "returns": returns,
            "baseline_return": base, "over_baseline": mean / base if base else None,
            "env_id": meta["env_id"], "algo": meta["algo"]}

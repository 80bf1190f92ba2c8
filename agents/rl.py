"""Reinforcement learning on the pump environments with stable-baselines3: PPO or SAC over the
batched vector environment (``agents.vec_env``; or ``SubprocVecEnv`` / ``DummyVecEnv``) with
``VecNormalize``, checkpoints that include the normalization statistics,
TensorBoard logs, and an evaluation callback that records the paper baseline's return beside
the agent's. Needs the ``rl`` extra (stable-baselines3, torch)."""

from __future__ import annotations

import json
import os
import time

import numpy as np

from solvers.io import exclusive_folder, user_interrupts, write_json_atomic

from .evaluators import check_env_id

ALGOS = ("ppo", "sac")


def _make_env(env_id: str, ignore_sigint: bool = False, **env_kwargs):
    """``gym.make`` of a micropump environment (what stable-baselines3's ``make_vec_env`` runs
    in each worker). ``ignore_sigint``: the worker process ignores Ctrl-C, which the parent
    handles (saving the model) before it closes the workers."""
    import gymnasium as gym

    import micropump_env  # noqa: F401  (a fresh worker process registers the environments)

    if ignore_sigint:
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return gym.make(env_id, **{"render_mode": "rgb_array", **env_kwargs})


VEC_ENVS = ("batched", "subproc", "dummy")


def make_vec_env(env_id: str, n_envs: int = 2, seed: int = 0, env_kwargs: dict | None = None,
                 vec_env: str = "batched"):
    """``n_envs`` monitored environments (env i seeded with seed + i): ``"batched"`` the
    native batched vector env (all pumps stepped in lockstep in this process,
    ``agents.vec_env``), ``"subproc"`` one process each, ``"dummy"`` one after another (the
    last two by stable-baselines3's own ``make_vec_env``)."""
    import functools

    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    check_n_envs(n_envs)
    if vec_env not in VEC_ENVS:
        raise ValueError(f"--vec-env {vec_env!r}: must be one of {', '.join(VEC_ENVS)}")
    if vec_env == "batched":
        from .vec_env import make_batched_vec_env

        return make_batched_vec_env(env_id, int(n_envs), seed, env_kwargs)
    sub = vec_env == "subproc" and n_envs > 1
    cls = SubprocVecEnv if sub else DummyVecEnv
    make = functools.partial(_make_env, env_id, sub)
    return sb3_make_vec_env(make, n_envs=int(n_envs), seed=seed, env_kwargs=env_kwargs or {},
                            vec_env_cls=cls)


def check_n_envs(n_envs) -> int:
    if isinstance(n_envs, bool) or int(n_envs) != n_envs or n_envs < 1:
        raise ValueError(f"--n-envs {n_envs}: must be a positive number of environments")
    return int(n_envs)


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
          vec_env: str = "batched", verbose: int = 0) -> dict:
    """Train and save ``model.zip``, ``vecnormalize.pkl`` and ``meta.json`` into ``out``,
    which it holds locked (``solvers.io.exclusive_folder``). On Ctrl-C the model trained so far
    is saved the same way (``meta.json``: ``interrupted`` true, ``steps_done``) before the
    KeyboardInterrupt goes on."""
    if algo not in ALGOS:
        raise ValueError(f"algorithm {algo!r}: must be one of {ALGOS}")
    check_env_id(env_id)
    if isinstance(steps, bool) or int(steps) != steps or steps <= 0:
        raise ValueError(f"steps={steps!r}: must be a positive number of environment steps")
    n_envs = check_n_envs(n_envs)
    if vec_env not in VEC_ENVS:
        raise ValueError(f"--vec-env {vec_env!r}: must be one of {', '.join(VEC_ENVS)}")
    for name, v in (("eval_freq", eval_freq), ("n_eval", n_eval)):
        if v is not None and (int(v) != v or v < 1):
            raise ValueError(f"{name}={v!r}: must be a positive integer")
    with exclusive_folder(out):
        if os.path.exists(os.path.join(out, "model.zip")):
            raise FileExistsError(f"{out!r} already holds a trained model: choose another --out")
        return _train(algo, env_id, int(steps), out, n_envs, seed, env_kwargs or {}, eval_freq,
                      n_eval, vec_env, verbose)


def _train(algo: str, env_id: str, steps: int, out: str, n_envs: int, seed: int,
           env_kwargs: dict, eval_freq: int | None, n_eval: int, vec_env: str,
           verbose: int) -> dict:
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
    from stable_baselines3.common.vec_env import VecNormalize

    base = baseline_return(env_id, env_kwargs, seed)
    venv = VecNormalize(make_vec_env(env_id, n_envs, seed, env_kwargs, vec_env),
                        norm_obs=True, norm_reward=True, gamma=0.99)
    eval_env = None
    try:
        eval_env = VecNormalize(make_vec_env(env_id, 1, seed + 1000, env_kwargs, "dummy"),
                                norm_obs=True, norm_reward=False, training=False)
        eval_freq = eval_freq or max(64, steps // (4 * n_envs))

        class BaselineEval(EvalCallback):
            def _on_step(self) -> bool:
                self.eval_env.obs_rms = self.training_env.obs_rms  # share normalization
                ok = super()._on_step()
                if self.n_calls % self.eval_freq == 0:
                    self.logger.record("eval/baseline_return", base)
                return ok

        callbacks = CallbackList([
            CheckpointCallback(save_freq=max(eval_freq, 1),
                               save_path=os.path.join(out, "checkpoints"), name_prefix=algo,
                               save_vecnormalize=True),
            BaselineEval(eval_env, n_eval_episodes=n_eval, eval_freq=eval_freq,
                         best_model_save_path=os.path.join(out, "best"),
                         log_path=os.path.join(out, "eval"), deterministic=True)])
        if algo == "ppo":
            model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, learning_rate=3e-4,
                        seed=seed, tensorboard_log=os.path.join(out, "tb"), verbose=verbose)
        else:
            model = SAC("MlpPolicy", venv, learning_starts=min(256, steps // 2), batch_size=64,
                        seed=seed, tensorboard_log=os.path.join(out, "tb"), verbose=verbose)
        meta = {"algo": algo, "env_id": env_id, "env_kwargs": env_kwargs, "steps": steps,
                "n_envs": n_envs, "vec_env": vec_env, "seed": seed, "baseline_return": base}
        t0 = time.perf_counter()
        try:
            with user_interrupts():
                model.learn(total_timesteps=steps, callback=callbacks)
        except KeyboardInterrupt:
            _save_model(model, venv, out, {**meta, "wall_s": time.perf_counter() - t0,
                                           "interrupted": True,
                                           "steps_done": int(model.num_timesteps)})
            raise
        meta["wall_s"] = time.perf_counter() - t0
        _save_model(model, venv, out, meta)
    finally:
        for env in (venv, eval_env):
            if env is not None:
                try:
                    env.close()
                except Exception:  # workers already gone (an interrupted run)
                    pass
    return meta


def _save_model(model, venv, out: str, meta: dict) -> None:
    model.save(os.path.join(out, "model.zip"))
    venv.save(os.path.join(out, "vecnormalize.pkl"))
    write_json_atomic(os.path.join(out, "meta.json"), meta)


def _find_model(model_path: str) -> tuple[str, str, str]:
    """(model zip, meta.json, normalization statistics) of what ``micropump evaluate`` is
    given: a folder written by ``micropump train``, its ``model.zip``, the evaluation
    callback's ``best/best_model.zip`` or a checkpoint ``checkpoints/ALGO_N_steps.zip``
    (meta.json and vecnormalize.pkl from the training folder above, a checkpoint's own
    ``ALGO_vecnormalize_N_steps.pkl`` beside it)."""
    if os.path.isdir(model_path):
        folder, zip_path = model_path, os.path.join(model_path, "model.zip")
    else:
        folder, zip_path = os.path.dirname(model_path) or ".", model_path
    hint = ("expected a folder written by `micropump train` (model.zip, vecnormalize.pkl, "
            "meta.json) or a model .zip in it")
    if not os.path.isfile(zip_path):
        raise ValueError(f"model {model_path!r}: no {zip_path!r}; {hint}")
    home = next((d for d in (folder, os.path.dirname(os.path.abspath(folder)))
                 if os.path.isfile(os.path.join(d, "meta.json"))), None)
    if home is None:
        raise ValueError(f"model {model_path!r}: no meta.json beside it or in the folder "
                         f"above; {hint}")
    candidates = []
    name = os.path.basename(zip_path)
    if name.endswith("_steps.zip") and "_" in name[:-len("_steps.zip")]:
        prefix, n = name[:-len("_steps.zip")].rsplit("_", 1)
        candidates.append(os.path.join(folder, f"{prefix}_vecnormalize_{n}_steps.pkl"))
    candidates += [os.path.join(folder, "vecnormalize.pkl"), os.path.join(home,
                                                                         "vecnormalize.pkl")]
    stats = next((c for c in candidates if os.path.isfile(c)), None)
    if stats is None:
        raise ValueError(f"model {model_path!r}: no vecnormalize.pkl (the observation "
                         f"normalization statistics) in {home!r}; {hint}")
    return zip_path, os.path.join(home, "meta.json"), stats


def _read_meta(path: str) -> dict:
    try:
        with open(path) as f:
            meta = json.load(f)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path!r}: unreadable ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict) or not {"algo", "env_id"} <= set(meta):
        raise ValueError(f"{path!r}: not written by `micropump train` (needs algo and env_id)")
    if meta["algo"] not in ALGOS:
        raise ValueError(f"{path!r}: algorithm {meta['algo']!r}: must be one of {ALGOS}")
    try:
        check_env_id(meta["env_id"])
    except ValueError as exc:
        raise ValueError(f"{path!r}: {exc}") from None
    if not isinstance(meta.get("env_kwargs", {}), dict):
        raise ValueError(f"{path!r}: env_kwargs must be an object")
    return meta


def _load_stats(path: str, venv):
    """The saved ``VecNormalize`` around ``venv``, checked."""
    import pickle

    from stable_baselines3.common.vec_env import VecNormalize

    try:
        with open(path, "rb") as f:
            stats = pickle.load(f)
    except Exception as exc:
        raise ValueError(f"{path!r}: unreadable normalization statistics "
                         f"({type(exc).__name__})") from None
    if not isinstance(stats, VecNormalize):
        raise ValueError(f"{path!r}: not a VecNormalize of stable-baselines3 "
                         f"(a {type(stats).__name__})")
    theirs = getattr(stats.observation_space, "shape", None)
    mine = venv.observation_space.shape
    if theirs != mine:
        raise ValueError(f"{path!r}: normalization statistics of observations of shape "
                         f"{theirs}, but the environment's are {mine} (another environment?)")
    stats.set_venv(venv)
    return stats


def evaluate(model_path: str, episodes: int = 1, seed: int = 123) -> dict:
    """Reload a trained model (with its normalization statistics) and run ``episodes``
    deterministic episodes (stable-baselines3's ``evaluate_policy``); compares with the
    paper's baseline. ``model_path``: see ``_find_model``."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.evaluation import evaluate_policy

    if isinstance(episodes, bool) or int(episodes) != episodes or episodes < 1:
        raise ValueError(f"--episodes {episodes}: must be a positive number of episodes")
    zip_path, meta_path, stats_path = _find_model(model_path)
    meta = _read_meta(meta_path)
    try:
        venv = make_vec_env(meta["env_id"], 1, seed, meta.get("env_kwargs", {}),
                            vec_env="dummy")
    except TypeError as exc:  # env_kwargs the environment does not take
        raise ValueError(f"{meta_path!r}: env_kwargs {meta.get('env_kwargs')}: "
                         f"{str(exc).splitlines()[0]}") from None
    try:
        venv = _load_stats(stats_path, venv)
        venv.training, venv.norm_reward = False, False
        cls = {"ppo": PPO, "sac": SAC}[meta["algo"]]
        try:
            model = cls.load(zip_path, env=venv)
        except Exception as exc:
            raise ValueError(f"{zip_path!r}: not a {meta['algo'].upper()} model of "
                             f"{meta['env_id']} ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
        returns, _ = evaluate_policy(model, venv, n_eval_episodes=int(episodes),
                                     deterministic=True, return_episode_rewards=True)
    finally:
        venv.close()
    returns = [float(r) for r in returns]
    base = meta.get("baseline_return")
    mean = float(np.mean(returns))
    return {"episodes": int(episodes), "mean_return": mean, "returns": returns,
            "baseline_return": base, "over_baseline": mean / base if base else None,
            "env_id": meta["env_id"], "algo": meta["algo"], "model": zip_path}

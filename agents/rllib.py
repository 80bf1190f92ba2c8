"""PPO on Ray RLlib (``micropump train ppo --backend rllib``): training on a local Ray instance
or a running cluster (``address``), each env runner stepping the native batched vector env
(``gym.make_vec``'s vector entry point: one lockstep batch of pumps per runner). Ray is the
distributed engine; this module only maps the project's options onto an ``PPOConfig``,
registers the environments, checkpoints and resumes. Needs the ``ray`` extra.

A training folder holds ``meta.json`` (the run's options and progress), ``progress.jsonl``
(one line per training iteration: env steps, mean episode return, wall time) and
``checkpoint/`` (RLlib's ``save_to_path``; replaced atomically after every iteration), from
which ``resume`` continues and ``micropump evaluate`` plays the policy.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from solvers.io import (
    complete_dir,
    read_json,
    replace_dir_atomic,
    run_folder,
    write_atomic,
    write_json_atomic,
)

from .evaluators import check_env_id, check_env_kwargs, check_seed

__all__ = ["ADDRESS_TIMEOUT_SECONDS", "BACKENDS", "CHECKPOINT", "DEFAULT_RUNNERS",
           "LOCAL_ADDRESSES", "MANIFEST", "MODULE_PATH", "PROGRESS", "TENSORBOARD", "check_address",
           "evaluate_rllib", "is_rllib_folder", "latest_checkpoint", "load_policy", "make_env",
           "ppo_config", "read_meta", "register", "resume_rllib", "train_rllib"]

BACKENDS = ("sb3", "rllib")
DEFAULT_RUNNERS = 0  # env runners besides the driver's own (0: sample in the driver process)
CHECKPOINT = "checkpoint"
PROGRESS = "progress.jsonl"
# what an RLlib training writes into its run folder (solvers.io.run_folder)
TENSORBOARD = "tb"  # TensorBoard logs of the training (rollout/ep_rew_mean, over_baseline)
MANIFEST = ("meta.json", PROGRESS, CHECKPOINT + "/", CHECKPOINT + ".old/", TENSORBOARD + "/")
MODULE_PATH = ("learner_group", "learner", "rl_module", "default_policy")
ADDRESS_TIMEOUT_SECONDS = 5.0  # how long a cluster address may take to accept a connection
LOCAL_ADDRESSES = (None, "", "local")  # a new local Ray instance


def make_env(env_config) -> object:
    """RLlib's env creator for every micropump env id (registered under the env id with
    ``ray.tune.registry.register_env``): with ``num_envs`` in the config (RLlib asks so in
    ``vector_entry_point`` mode) the native batched vector env, else one env."""
    import gymnasium as gym

    import micropump_env  # noqa: F401  (a fresh Ray worker registers the environments)

    cfg = dict(env_config)
    env_id = cfg.pop("env_id")
    n = cfg.pop("num_envs", None)
    if n is None:
        return gym.make(env_id, **cfg)
    return gym.make_vec(env_id, num_envs=int(n), vectorization_mode="vector_entry_point", **cfg)


def register(env_id: str) -> None:
    """The env id known to RLlib (in this process and, through Ray, its workers)."""
    from ray.tune.registry import register_env

    check_env_id(env_id)
    register_env(env_id, make_env)


def ppo_config(env_id: str, env_kwargs: dict, n_envs: int, seed: int,
               num_env_runners: int = DEFAULT_RUNNERS, hyperparams: dict | None = None,
               steps: int | None = None):
    """An RLlib ``PPOConfig`` for ``env_id``: ``n_envs`` batched pumps per env runner, the zoo
    entry's PPO settings mapped onto RLlib's (n_steps x n_envs x runners: the train batch;
    batch_size: the minibatch; n_epochs, learning_rate, gamma, gae_lambda, clip_range,
    ent_coef; net_arch: fcnet_hiddens; a ``lin_X`` learning rate becomes RLlib's schedule
    from X at step 0 to 0 at ``steps``)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    hp = dict(hyperparams or {})
    kw = dict(hp.get("algo_kwargs", {}))
    n_steps = int(kw.get("n_steps", 64))
    batch = n_steps * n_envs * max(1, num_env_runners)
    lr = kw.get("learning_rate", 3e-4)
    if callable(lr):  # rl_zoo3's lin_X
        lr = [[0, float(lr.initial)], [int(steps or batch), 0.0]]
    clip = kw.get("clip_range", 0.2)
    clip = float(getattr(clip, "initial", clip))
    unknown = sorted(set(kw) - {"n_steps", "batch_size", "n_epochs", "learning_rate", "gamma",
                                "gae_lambda", "clip_range", "ent_coef"})
    if unknown:
        raise ValueError(f"hyperparameters {unknown}: not mapped onto RLlib's PPO (it takes "
                         "n_steps, batch_size, n_epochs, learning_rate, gamma, gae_lambda, "
                         "clip_range, ent_coef)")
    hidden = (hp.get("policy_kwargs") or {}).get("net_arch", [64, 64])
    if not (isinstance(hidden, list) and all(isinstance(h, int) and h > 0 for h in hidden)):
        raise ValueError(f"policy_kwargs net_arch={hidden!r}: RLlib takes a list of layer "
                         "sizes shared by policy and value function")
    training = {"train_batch_size_per_learner": batch,
                "minibatch_size": int(min(kw.get("batch_size", 64), batch)),
                "num_epochs": int(kw.get("n_epochs", 10)),
                "lr": lr,
                "gamma": float(kw.get("gamma", 0.99)),
                "lambda_": float(kw.get("gae_lambda", 0.95)),
                "clip_param": clip,
                "entropy_coeff": float(kw.get("ent_coef", 0.0))}
    return (PPOConfig()
            .environment(env_id, env_config={"env_id": env_id, **env_kwargs})
            .env_runners(num_env_runners=int(num_env_runners), num_envs_per_env_runner=n_envs,
                         gym_env_vectorize_mode="vector_entry_point")
            .training(**training)
            .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=hidden))
            .debugging(seed=int(seed)))


def check_address(address: str | None, timeout: float = ADDRESS_TIMEOUT_SECONDS) -> None:
    """ValueError unless the Ray cluster address ``address`` ("HOST:PORT", also with a scheme
    such as ``ray://``) accepts a TCP connection within ``timeout`` seconds (``ray.init``
    itself retries an address that does not answer for a minute and more). None, "" and
    "local" (a new local instance) and "auto" (Ray finds the running cluster) are not
    checked."""
    import socket

    if address in LOCAL_ADDRESSES or address == "auto":
        return
    hint = "start one with `ray start --head`, or give no address= for a local instance"
    hostport = str(address).split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    host = host.strip("[]")  # [::1]:6379
    if not (sep and host and port.isdigit() and 0 < int(port) < 65536):
        raise ValueError(f"address={address}: expected HOST:PORT of a Ray cluster's head "
                         f"(e.g. 127.0.0.1:6379), 'auto' for the running one, or none for a "
                         f"local instance")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:  # refused, unreachable, unknown host, TimeoutError
        raise ValueError(f"address={address}: no Ray cluster answered at {host}:{port} "
                         f"within {timeout:g} s ({type(exc).__name__}: {exc}); {hint}") from None


class _SigtermHandlerKept:
    """``ray.init`` replaces the SIGTERM handler by one that calls ``sys.exit(15)``; a Python
    handler installed before it (the console script's, which stops a command as Ctrl-C does:
    the training keeps its last checkpoint, exit 143) is put back afterwards. SIG_DFL and
    SIG_IGN are left to Ray's."""

    def __enter__(self) -> None:
        import signal
        import threading

        self.prev = None
        if threading.current_thread() is threading.main_thread():
            self.prev = signal.getsignal(signal.SIGTERM)

    def __exit__(self, *exc) -> None:
        import signal

        if callable(self.prev):
            signal.signal(signal.SIGTERM, self.prev)


def _init_ray(address: str | None, temp_dir: str | None = None) -> None:
    import ray

    if ray.is_initialized():
        return
    check_address(address)
    kw = {"include_dashboard": False, "log_to_driver": False}
    if temp_dir is not None:
        kw["_temp_dir"] = temp_dir
    if address in LOCAL_ADDRESSES:
        with _SigtermHandlerKept():
            ray.init(**kw)
    else:
        try:
            with _SigtermHandlerKept():
                ray.init(address=address, **kw)
        except ConnectionError as exc:
            raise ValueError(f"address={address}: no Ray cluster there ({exc}); start one "
                             "with `ray start --head`, or give no address= for a local "
                             "instance") from None


def _save(algo, out: str) -> None:
    """Replace ``out/checkpoint`` by a new save (``solvers.io.replace_dir_atomic``: a stop at
    any moment leaves a complete checkpoint, ``checkpoint`` or ``checkpoint.old``)."""
    replace_dir_atomic(os.path.join(out, CHECKPOINT),
                       lambda tmp: algo.save_to_path(os.path.abspath(tmp)))


def latest_checkpoint(out: str) -> str | None:
    return complete_dir(os.path.join(out, CHECKPOINT),
                        lambda p: os.path.isfile(os.path.join(p, "rllib_checkpoint.json")))


def train_rllib(env_id: str, steps: int, out: str, n_envs: int, seed: int = 0,
                env_kwargs: dict | None = None, address: str | None = None,
                num_env_runners: int = DEFAULT_RUNNERS, hyperparams: dict | None = None,
                progress: bool = True, temp_dir: str | None = None) -> dict:
    """Train PPO on RLlib until ``steps`` env steps are sampled; returns the meta record
    (also in ``out/meta.json``). ``address``: None for a local Ray instance, "auto" or
    "HOST:PORT" for a running cluster."""
    from .hyperparams import describe
    from .rl import check_n_envs, check_steps

    check_env_id(env_id)
    check_n_envs(n_envs)
    steps = check_steps(steps)
    if int(num_env_runners) != num_env_runners or num_env_runners < 0:
        raise ValueError(f"num_env_runners={num_env_runners}: must be an integer >= 0")
    check_seed(seed)
    env_kwargs = check_env_kwargs(env_id, {} if env_kwargs is None else env_kwargs)
    check_address(address)  # before the folder is made
    with run_folder(out, "rllib", MANIFEST, what="training",
                    hint="continue it with resume=, or choose another out="):
        meta = {"algo": "ppo", "backend": "rllib", "env_id": env_id,
                "env_kwargs": dict(env_kwargs or {}), "steps": int(steps),
                "n_envs": int(n_envs), "num_env_runners": int(num_env_runners),
                "seed": int(seed), "address": address,
                "hyperparams": describe(hyperparams) if hyperparams else None,
                "steps_done": 0, "wall_s": 0.0}
        write_json_atomic(os.path.join(out, "meta.json"), meta)
        return _run(meta, out, None, hyperparams, progress, temp_dir)


def resume_rllib(out: str, steps: int | None = None, address: str | None = None,
                 progress: bool = True, temp_dir: str | None = None) -> dict:
    """Continue an RLlib training from its checkpoint (model, optimizer, env-runner
    connector states and the step counter)."""
    from solvers.io import exclusive_folder

    check_address(address)  # before the folder is locked (the recorded one: in _init_ray)
    with exclusive_folder(out):
        meta = read_meta(out)
        ck = latest_checkpoint(out)
        if ck is None:
            raise ValueError(f"resume={out}: no RLlib checkpoint to continue from")
        if steps is not None:
            from .rl import check_steps

            meta["steps"] = check_steps(steps)
        if meta.get("steps_done", 0) >= meta["steps"]:
            raise ValueError(f"resume={out}: already at {meta['steps_done']} of "
                             f"{meta['steps']} steps; give a larger steps= to train further")
        if address is not None:
            meta["address"] = address
        return _run(meta, out, ck, None, progress, temp_dir)


def read_meta(out: str) -> dict:
    path = os.path.join(out, "meta.json")
    meta = read_json(path)
    if not isinstance(meta, dict) or meta.get("backend") != "rllib":
        raise ValueError(f"{path!r}: not an RLlib training of `micropump train`")
    return meta


def _run(meta: dict, out: str, checkpoint: str | None, hyperparams: dict | None,
         progress: bool, temp_dir: str | None) -> dict:
    from tqdm import tqdm

    env_id = meta["env_id"]
    _init_ray(meta.get("address"), temp_dir)
    register(env_id)
    if checkpoint is None:
        algo = ppo_config(env_id, meta["env_kwargs"], meta["n_envs"], meta["seed"],
                          meta["num_env_runners"], hyperparams, meta["steps"]).build_algo()
    else:
        from ray.rllib.algorithms.algorithm import Algorithm

        algo = Algorithm.from_checkpoint(os.path.abspath(checkpoint))
        meta["resumed_from"] = meta.get("resumed_from", []) + [int(meta["steps_done"])]
    done = int(meta.get("steps_done", 0))
    wall0, t0 = float(meta.get("wall_s", 0.0)), time.perf_counter()
    if meta.get("baseline_return") is None:  # the paper's drive on the training's first seed
        from .rl import baseline_return

        meta["baseline_return"] = baseline_return(env_id, meta["env_kwargs"], meta["seed"])
    base = meta["baseline_return"]
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(os.path.join(out, TENSORBOARD), purge_step=done or None)
    bar = tqdm(total=meta["steps"], initial=done, unit="step", disable=not progress,
               desc="rllib ppo", smoothing=0.05)
    try:
        while done < meta["steps"]:
            res = algo.train()
            runners = res.get("env_runners", {})
            now = int(runners.get("num_env_steps_sampled_lifetime", done))
            bar.update(now - done)
            done = now
            ret = runners.get("episode_return_mean")
            ret = None if ret is None or not np.isfinite(ret) else float(ret)
            line = {"iteration": int(res.get("training_iteration", 0)), "env_steps": done,
                    "episode_return_mean": ret,
                    "over_baseline": None if ret is None or not base else ret / base,
                    "wall_s": wall0 + time.perf_counter() - t0}
            if ret is not None:
                writer.add_scalar("rollout/ep_rew_mean", ret, done)
                writer.add_scalar("rollout/over_baseline", line["over_baseline"], done)
                bar.set_postfix(episode_return=f"{ret:.3f}",
                                over_baseline=f"{line['over_baseline']:.2f}", refresh=False)
            writer.add_scalar("time/wall_s", line["wall_s"], done)
            writer.flush()
            _save(algo, out)
            progress_log = os.path.join(out, PROGRESS)  # rewritten whole: never half a line
            old = open(progress_log).read() if os.path.isfile(progress_log) else ""
            write_atomic(progress_log, old + json.dumps(line) + "\n")
            meta.update({"steps_done": done, "wall_s": line["wall_s"],
                         "episode_return_mean": ret, "over_baseline": line["over_baseline"]})
            write_json_atomic(os.path.join(out, "meta.json"), meta)
    finally:
        bar.close()
        writer.close()
        algo.stop()
    return meta


def load_policy(out: str):
    """The trained policy of an RLlib folder: a callable obs (n,) -> deterministic action (the
    mean of the Gaussian, clipped to [-1, 1]) with ``reset()``."""
    import torch
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.rl_module import RLModule

    ck = latest_checkpoint(out)
    if ck is None:
        raise ValueError(f"{out!r}: no RLlib checkpoint")
    module = RLModule.from_checkpoint(os.path.join(os.path.abspath(ck), *MODULE_PATH))

    class Policy:
        def reset(self) -> None:  # stateless (agents.baselines.rollout calls it)
            pass

        def __call__(self, obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                o = torch.as_tensor(np.asarray(obs, dtype=np.float32)[None])
                dist = module.forward_inference({Columns.OBS: o})[Columns.ACTION_DIST_INPUTS]
            mean = dist.numpy()[0]
            # Gaussian inputs: means, then log stds; the mean within the action bounds
            return np.clip(mean[:mean.size // 2], -1.0, 1.0)

    return Policy()


def evaluate_rllib(out: str, episodes: int = 1, seed: int = 123,
                   env_kwargs: dict | None = None, drive: str | None = None) -> dict:
    """``micropump evaluate`` of an RLlib folder: deterministic episodes (episode k reset with
    seed + k) on the training configuration updated by ``env_kwargs``, beside the paper's
    drive and, with ``drive``, a CMA-ES drive on the same episodes (keys as
    ``agents.rl.evaluate``'s)."""
    from .rl import episode_report, play

    meta = read_meta(out)
    kw = {**meta.get("env_kwargs", {}), **(env_kwargs or {})}
    policy = load_policy(out)
    seeds = [seed + k for k in range(int(episodes))]
    returns = [play(meta["env_id"], kw, lambda env: policy, s) for s in seeds]
    return episode_report(meta["env_id"], kw, seeds, returns, drive,
                          {"algo": "ppo", "backend": "rllib", "model": latest_checkpoint(out),
                           "training_steps": meta.get("steps_done")})


def is_rllib_folder(path: str) -> bool:
    """Whether ``path`` is a training folder of the RLlib backend."""
    try:
        with open(os.path.join(path, "meta.json")) as f:
            return json.load(f).get("backend") == "rllib"
    except (OSError, ValueError, AttributeError):
        return False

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

from solvers.io import (
    TMP_PREFIX,
    replace_atomic,
    run_folder,
    sha256_file,
    user_interrupts,
    write_json_atomic,
)

from .evaluators import check_env_id, check_env_kwargs, check_seed
from .policy_files import (
    load_run_policy,
    read_json_checked,
    save_record_path,
    sb3_run_files,
    statistics_path,
    vec_normalize,
    write_statistics,
)

__all__ = ["ALGOS", "DEFAULT_EVAL_EPISODES", "DEFAULT_N_ENVS", "DEFAULT_STEPS", "ResumeWarning",
           "SB3_MANIFEST", "TORCH_THREADS", "VEC_ENVS", "baseline_return", "check_n_envs",
           "check_steps", "drive_returns", "episode_report", "evaluate", "latest_save",
           "make_vec_env", "play", "restore_eval_history", "resume", "save_record_path",
           "save_state", "train"]

ALGOS = ("ppo", "sac")
# what a stable-baselines3 training writes into its run folder (solvers.io.run_folder)
SB3_MANIFEST = ("meta.json", "model.zip", "vecnormalize.pkl", "vecnormalize.json",
                "replay_buffer.pkl", "checkpoints/", "best/", "eval/", "tb/")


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
                 vec_env: str = "batched", residual: dict | None = None):
    """``n_envs`` monitored environments (env i seeded with seed + i): ``"batched"`` the
    native batched vector env (all pumps stepped in lockstep in this process,
    ``agents.vec_env``), ``"subproc"`` one process each, ``"dummy"`` one after another (the
    last two by stable-baselines3's own ``make_vec_env``). ``residual``: an
    ``agents.residual.drive_spec`` record: the actions are corrections to that open-loop
    drive (``agents.residual``)."""
    import functools

    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    check_n_envs(n_envs)
    if vec_env not in VEC_ENVS:
        raise ValueError(f"vec_env={vec_env!r}: must be one of {', '.join(VEC_ENVS)}")
    if vec_env == "batched":
        from .vec_env import make_batched_vec_env

        return make_batched_vec_env(env_id, int(n_envs), seed, env_kwargs, residual)
    sub = vec_env == "subproc" and n_envs > 1
    cls = SubprocVecEnv if sub else DummyVecEnv
    make = functools.partial(_make_env, env_id, sub)
    wrap = {}
    if residual is not None:
        from .residual import ResidualDrive

        wrap = {"wrapper_class": ResidualDrive, "wrapper_kwargs": {"spec": residual}}
    return sb3_make_vec_env(make, n_envs=int(n_envs), seed=seed, env_kwargs=env_kwargs or {},
                            vec_env_cls=cls, **wrap)


def check_steps(steps) -> int:
    """A training budget (``steps``): a positive whole number of environment steps."""
    if isinstance(steps, bool) or int(steps) != steps or steps <= 0:
        raise ValueError(f"steps={steps!r}: must be a positive number of environment steps")
    return int(steps)


def check_n_envs(n_envs) -> int:
    if isinstance(n_envs, bool) or int(n_envs) != n_envs or n_envs < 1:
        raise ValueError(f"n_envs={n_envs}: must be a positive number of environments")
    return int(n_envs)


def baseline_return(env_id: str, env_kwargs: dict | None = None, seed: int = 0) -> float:
    """Return of one full episode of the paper's drive."""
    from .baselines import baseline_policy

    return play(env_id, env_kwargs or {}, baseline_policy, seed)


DEFAULT_STEPS = 4096  # environment steps of a training run without steps or hyperparams
DEFAULT_N_ENVS = 2
DEFAULT_EVAL_EPISODES = 3  # episodes of each evaluation during training
# torch threads of the learner's updates. The networks are small (64-256 wide, batches of
# 256): one thread does their products about as fast as two, and two fight the batched env's
# threads and any other process for this machine's 2 cores (a SAC gradient step measured
# 39 ms with one thread, 387 ms with two, while another training ran).
TORCH_THREADS = 1


def train(algo: str, env_id: str, steps: int | None, out: str, n_envs: int | None = None,
          seed: int = 0, env_kwargs: dict | None = None, eval_freq: int | None = None,
          n_eval: int = DEFAULT_EVAL_EPISODES, vec_env: str = "batched", verbose: int = 0,
          hyperparams: dict | None = None, residual: dict | None = None) -> dict:
    """Train and save ``model.zip``, ``vecnormalize.pkl`` and ``meta.json`` into ``out``,
    which it holds locked (``solvers.io.exclusive_folder``). ``hyperparams``: an entry of a
    zoo file (``agents.hyperparams.load_hyperparams``), whose ``n_envs``, ``n_timesteps`` and
    ``env_kwargs`` apply unless given here. Checkpoints (with the normalization statistics and,
    for SAC, the replay buffer) go to ``out/checkpoints``; ``resume`` continues from them. On
    Ctrl-C the model trained so far is saved the same way (``meta.json``: ``interrupted`` true,
    ``steps_done``) before the KeyboardInterrupt goes on. ``residual``: an
    ``agents.residual.drive_spec`` record (kept in meta.json): the policy learns corrections
    to that open-loop drive."""
    if algo not in ALGOS:
        raise ValueError(f"algorithm {algo!r}: must be one of {ALGOS}")
    check_env_id(env_id)
    hp = hyperparams or {}
    if steps is None:
        steps = hp.get("n_timesteps") or DEFAULT_STEPS
    steps = check_steps(steps)
    n_envs = check_n_envs(n_envs if n_envs is not None else hp.get("n_envs") or DEFAULT_N_ENVS)
    if vec_env not in VEC_ENVS:
        raise ValueError(f"vec_env={vec_env!r}: must be one of {', '.join(VEC_ENVS)}")
    for name, v in (("eval_freq", eval_freq), ("n_eval", n_eval)):
        if v is not None and (int(v) != v or v < 1):
            raise ValueError(f"{name}={v!r}: must be a positive integer")
    seed = check_seed(seed)
    env_kwargs = check_env_kwargs(env_id, {**hp.get("env_kwargs", {}), **(env_kwargs or {})})
    with run_folder(out, "sb3", SB3_MANIFEST, what="training",
                    hint="continue it with resume=, or choose another out="):
        import uuid

        from micropump_env.provenance import run_provenance

        from .hyperparams import describe

        meta = {"algo": algo, "env_id": env_id, "env_kwargs": env_kwargs, "steps": int(steps),
                "n_envs": n_envs, "vec_env": vec_env, "seed": seed,
                "eval_freq": eval_freq, "n_eval": n_eval,
                "hyperparams": describe(hp) if hp else None, "residual": residual,
                "run_id": uuid.uuid4().hex, "provenance": run_provenance(env_id, env_kwargs)}
        return _run(meta, out, None, hp, verbose)


def resume(out: str, steps: int | None = None, verbose: int = 0) -> dict:
    """Continue the training in ``out`` from its latest save (the newest checkpoint, or the
    model an interrupted or finished run saved): the model with its optimizer state, the
    ``VecNormalize`` statistics and, for SAC, the replay buffer; the step counter goes on to
    ``steps`` (default: the run's own target; a larger value extends a finished run). Every
    save must belong to the run of ``meta.json`` (its ``run_id``); a save that a kill cut
    short or that was damaged is skipped (a ``ResumeWarning`` names it) for the newest
    intact one."""
    import warnings

    with run_folder(out, "sb3", SB3_MANIFEST, new=False, adopt=_is_sb3_folder,
                    what="training"):
        meta_path = os.path.join(out, "meta.json")
        if not os.path.isfile(meta_path):
            raise ValueError(f"resume={out}: no meta.json (not a folder of micropump train)")
        meta = _read_meta(meta_path)
        save, skipped = latest_save(out, meta, report=True)
        for name, why in skipped:
            warnings.warn(f"resume={out}: {name} skipped ({why})", ResumeWarning,
                          stacklevel=2)
        if save is None:
            raise ValueError(f"resume={out}: no intact checkpoint or model to continue from"
                             + (f" ({len(skipped)} skipped: " + "; ".join(
                                 f"{name}: {why}" for name, why in skipped[:3]) + ")"
                                if skipped else ""))
        if steps is not None:
            meta["steps"] = check_steps(steps)
        if save["steps"] >= meta["steps"]:
            raise ValueError(f"resume={out}: already at {save['steps']} of {meta['steps']} "
                             "steps; give a larger steps= to train further")
        meta.pop("interrupted", None)
        from micropump_env.provenance import run_provenance

        # the code each resume ran (the run's start is "provenance"; older runs lack both)
        meta["resumed_provenance"] = [*meta.get("resumed_provenance", []), run_provenance(
            meta["env_id"], meta.get("env_kwargs"))]
        return _run(meta, out, save, None, verbose)


class ResumeWarning(UserWarning):
    """A save of a training folder was skipped on resume (damaged, or cut short by a kill)."""


def _is_sb3_folder(out: str) -> bool:
    """True for a training folder of ``micropump train`` (sb3) without a run marker (written
    before run folders had one)."""
    try:
        meta = _read_meta(os.path.join(out, "meta.json"))
    except ValueError:
        return False
    return meta.get("backend", "sb3") == "sb3"


def _intact(folder: str, files: dict) -> str | None:
    """None when every file of a save record is there with its recorded hash, else why not."""
    for name, digest in files.items():
        path = os.path.join(folder, name)
        if not os.path.isfile(path):
            return f"{name} missing"
        if sha256_file(path) != digest:
            return f"{name} is not the file that was saved (truncated or replaced)"
    return None


def _zip_readable(path: str) -> bool:
    """A model archive that opens and holds stable-baselines3's ``data`` entry (the check for
    saves of runs older than save records)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            return "data" in z.namelist() and z.testzip() is None
    except (OSError, zipfile.BadZipFile):
        return False


def _has_optimizer(path: str) -> bool:
    """A model archive with an optimizer's state (SB3's ``*optimizer.pth`` entries), which
    its own ``load`` needs to resume."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        return any(n.endswith("optimizer.pth") for n in z.namelist())


def latest_save(out: str, meta: dict, report: bool = False):
    """The newest intact state of a training folder: {"steps", "model", "stats", "buffer"} of
    the checkpoint with the most steps, or of ``model.zip`` if it is newer (``steps_done``).
    A run with a ``run_id`` counts only saves with a record of that id whose files match
    their hashes; a record of another run id is an error (a checkpoint of another run in this
    folder). ``report``: return (save, [(name, why skipped), ...])."""
    import re

    algo, run_id = meta["algo"], meta.get("run_id")
    found, skipped = [], []
    ck = os.path.join(out, "checkpoints")
    pat = re.compile(rf"^{algo}_(\d+)_steps\.zip$")
    for name in sorted(os.listdir(ck) if os.path.isdir(ck) else []):
        m = pat.match(name)
        if not m:
            continue
        n = int(m.group(1))
        save = {"steps": n, "model": os.path.join(ck, name),
                "stats": os.path.join(ck, f"{algo}_vecnormalize_{n}_steps.pkl"),
                "buffer": os.path.join(ck, f"{algo}_replay_buffer_{n}_steps.pkl")}
        why = _check_save(save, ck, _read_record(save_record_path(save["model"])), run_id,
                          out)
        if why:
            skipped.append((f"checkpoints/{name}", why))
        else:
            found.append(save)
    final = os.path.join(out, "model.zip")
    if os.path.isfile(final):
        n = int(meta.get("steps_done", meta.get("steps", 0)))
        save = {"steps": n, "model": final, "stats": os.path.join(out, "vecnormalize.pkl"),
                "buffer": os.path.join(out, "replay_buffer.pkl")}
        why = _check_save(save, out, meta.get("saved"), run_id, out)
        if why:
            skipped.append(("model.zip", why))
        else:
            found.append(save)
    # on a tie one with its replay buffer, then the final save: a checkpoint is written before
    # its step's transition is stored
    best = max(found, key=lambda f: (f["steps"], os.path.isfile(f["buffer"]),
                                     f["model"] == final)) if found else None
    return (best, skipped) if report else best


def _read_record(path: str) -> dict | None:
    try:
        with open(path) as f:
            rec = json.load(f)
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and isinstance(rec.get("files"), dict) else None


def _check_save(save: dict, folder: str, record: dict | None, run_id: str | None,
                out: str) -> str | None:
    """Why ``save`` cannot be resumed from (None: it can); ValueError for a save that
    another run wrote."""
    acting = record.get("acting_only") if isinstance(record, dict) else None
    if acting:
        # a shipped run: its archive keeps the weights that act (policy_files.acting_archive)
        kept = acting.get("full_save") if isinstance(acting, dict) else None
        return ("holds the acting weights only (no optimizer state, results/slim_models.py): "
                "it evaluates but does not resume"
                + (f"; its full save was kept on the disk that trained it as {kept}"
                   if isinstance(kept, str) else ""))
    if run_id is None:  # a run from before save records: the files must at least open
        if not os.path.isfile(save["stats"]):
            return "no normalization statistics beside it"
        if not _zip_readable(save["model"]):
            return "not a readable model archive"
        return None if _has_optimizer(save["model"]) else (
            "holds no optimizer state (an acting archive): it evaluates but does not resume")
    if record is None:
        return "no save record: the save was cut short"
    if record.get("run_id") != run_id:
        raise ValueError(f"resume={out}: {save['model']!r} belongs to another training "
                         f"(run id {record.get('run_id')!r}, not {run_id!r} of "
                         f"{os.path.join(out, 'meta.json')!r}); move it out of the folder")
    if int(record.get("steps", -1)) != save["steps"]:
        return f"its record is of {record.get('steps')} steps"
    files = dict(record["files"])
    buffer = os.path.basename(save.get("buffer") or "")
    if buffer in files and not os.path.exists(os.path.join(folder, buffer)):
        # a SAC run is shipped without its replay buffer (results/ ignores it): the model and
        # statistics still resume, and the resume warns that the buffer starts empty
        del files[buffer]
    return _intact(folder, files)


def save_state(model, venv, paths: dict) -> dict:
    """Write the model (``paths["model"]``), the ``VecNormalize`` statistics (``"stats"``, a
    pickle for SB3's own resume, and the same statistics as data beside it,
    ``policy_files.statistics_path``, which evaluation and the leaderboard load) and, with
    ``"buffer"``, the replay buffer, each atomically (``solvers.io.replace_atomic``);
    returns {file name: SHA-256} for the save record."""
    paths = {**paths, "stats_data": statistics_path(paths["stats"])}
    replace_atomic(paths["model"], lambda tmp: model.save(tmp), suffix=".zip")
    replace_atomic(paths["stats"], venv.save, suffix=".pkl")
    write_statistics(venv, paths["stats_data"])
    if paths.get("buffer"):
        replace_atomic(paths["buffer"], model.save_replay_buffer, suffix=".pkl")
    return {os.path.basename(p): sha256_file(p) for k, p in paths.items() if p}


def _run(meta: dict, out: str, save: dict | None, hp: dict | None, verbose: int) -> dict:
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import (
        BaseCallback,
        CallbackList,
        CheckpointCallback,
        EvalCallback,
    )
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(TORCH_THREADS)
    algo, env_id, env_kwargs = meta["algo"], meta["env_id"], meta["env_kwargs"]
    n_envs, seed, steps = meta["n_envs"], meta["seed"], meta["steps"]
    base = meta.get("baseline_return")
    if base is None:
        base = baseline_return(env_id, env_kwargs, seed)
    meta["baseline_return"] = base
    if save is None:  # on disk from the start: a run killed before its first save resumes
        write_json_atomic(os.path.join(out, "meta.json"), {**meta, "steps_done": 0})
    residual = meta.get("residual")
    raw = make_vec_env(env_id, n_envs, seed + (save["steps"] if save else 0), env_kwargs,
                       meta["vec_env"], residual)
    cls = {"ppo": PPO, "sac": SAC}[algo]
    if save is None:
        norm = hp.get("normalize", {}) if hp else {}
        if norm is None:  # normalize: false (kept as a pass-through: evaluate reads its file)
            norm = {"norm_obs": False, "norm_reward": False}
        venv = VecNormalize(raw, **{"norm_obs": True, "norm_reward": True, "gamma": 0.99,
                                    **norm})
    else:
        venv = _load_stats(save["stats"], raw)
        venv.training = True
    eval_env = None
    try:
        # wrapped as the training env is (EvalCallback syncs the statistics wrapper by wrapper)
        kind = "batched" if meta["vec_env"] == "batched" else "dummy"
        eval_env = VecNormalize(make_vec_env(env_id, 1, seed + 1000, env_kwargs, kind, residual),
                                norm_obs=True, norm_reward=False, training=False)
        # fixed by the first run, so that an extended resume keeps the cadence of its curve
        eval_freq = meta["eval_freq"] = meta.get("eval_freq") or max(64, steps // (4 * n_envs))

        class BaselineEval(EvalCallback):
            """SB3's evaluation, with the baseline's return logged beside the agent's and
            its files written atomically: the log to a temporary name renamed over
            ``evaluations.npz``, the best model through ``replace_atomic``."""

            def _init_callback(self) -> None:
                super()._init_callback()
                self.final_log = self.log_path + ".npz"
                self.log_path = os.path.join(os.path.dirname(self.log_path),
                                             TMP_PREFIX + "evaluations")

            def _on_step(self) -> bool:
                if self.training_env.norm_obs:  # share the normalization
                    self.eval_env.obs_rms = self.training_env.obs_rms
                best = self.best_mean_reward
                evaluating = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
                ok = super()._on_step()
                if os.path.isfile(self.log_path + ".npz"):
                    os.replace(self.log_path + ".npz", self.final_log)
                if self.best_mean_reward > best:
                    # the model, the statistics it was evaluated with and then their record,
                    # which evaluating best/best_model.zip checks them against
                    best_zip = os.path.join(out, "best", "best_model.zip")
                    replace_atomic(best_zip, lambda tmp: self.model.save(tmp), suffix=".zip")
                    best_stats = os.path.join(out, "best", "vecnormalize.json")
                    write_statistics(self.model.get_vec_normalize_env(), best_stats)
                    write_json_atomic(save_record_path(best_zip), {
                        "run_id": meta.get("run_id"), "steps": int(self.num_timesteps),
                        "files": {os.path.basename(p): sha256_file(p)
                                  for p in (best_zip, best_stats)}})
                if evaluating:
                    self.logger.record("eval/baseline_return", base)
                    self.over_baseline = (float(self.last_mean_reward) / base if base
                                          else None)
                    self.logger.record("eval/over_baseline", self.over_baseline)
                return ok

        class Progress(BaseCallback):
            """A progress bar with the rate and ETA of the steps to go, and the latest
            evaluation's mean return and its ratio to the paper's drive."""

            def __init__(self, evaluation) -> None:
                super().__init__()
                self.evaluation, self.bar, self.shown = evaluation, None, None

            def _on_training_start(self) -> None:
                from tqdm import tqdm

                self.bar = tqdm(total=steps, initial=int(self.model.num_timesteps),
                                unit="step", desc=f"{algo} {env_id}", smoothing=0.05)

            def _on_step(self) -> bool:
                self.bar.update(int(self.model.num_timesteps) - self.bar.n)
                ev = self.evaluation
                if getattr(ev, "over_baseline", None) is not None and ev.n_calls != self.shown:
                    self.shown = ev.n_calls
                    self.bar.set_postfix(eval_return=f"{ev.last_mean_reward:.3f}",
                                         over_baseline=f"{ev.over_baseline:.2f}", refresh=False)
                return True

            def _on_training_end(self) -> None:
                self.bar.close()


        class RecordedCheckpoint(CheckpointCallback):
            """SB3's checkpoints (same names), each file written atomically and followed by
            its save record (``save_record_path``: run id, steps, hashes), so that a resume
            tells a complete checkpoint of this run from a cut or foreign one."""

            def _on_step(self) -> bool:
                if self.n_calls % self.save_freq == 0:
                    paths = {"model": self._checkpoint_path(extension="zip"),
                             "stats": self._checkpoint_path("vecnormalize_", "pkl"),
                             "buffer": self._checkpoint_path("replay_buffer_", "pkl")
                             if algo == "sac" else None}
                    files = save_state(self.model, self.model.get_vec_normalize_env(), paths)
                    write_json_atomic(save_record_path(paths["model"]),
                                      {"run_id": meta.get("run_id"),
                                       "steps": int(self.num_timesteps), "files": files})
                return True

        evaluation = BaselineEval(eval_env, n_eval_episodes=meta.get("n_eval") or 1,
                                  eval_freq=eval_freq, best_model_save_path=None,
                                  log_path=os.path.join(out, "eval"), deterministic=True)
        callbacks = CallbackList([
            RecordedCheckpoint(save_freq=max(eval_freq, 1),
                               save_path=os.path.join(out, "checkpoints"), name_prefix=algo),
            evaluation, *([Progress(evaluation)] if verbose else [])])
        if save is None:  # verbose: the progress bar, not SB3's tables
            model = _new_model(cls, algo, venv, hp, seed, steps, out, 0)
        else:
            model = cls.load(save["model"], env=venv, tensorboard_log=os.path.join(out, "tb"),
                             verbose=0)
            if algo == "sac" and os.path.isfile(save["buffer"]):
                model.load_replay_buffer(save["buffer"])
            elif algo == "sac":  # a folder shipped without its buffer (it is not committed)
                import warnings

                warnings.warn(f"resume={out}: no replay buffer beside {save['model']!r}: SAC "
                              "goes on with an empty one (a continuation that differs from "
                              "an unbroken run)", ResumeWarning, stacklevel=2)
            meta["resumed_from"] = meta.get("resumed_from", []) + [int(save["steps"])]
            restore_eval_history(callbacks.callbacks[1], os.path.join(out, "eval"),
                                 int(save["steps"]))
        done_before = int(model.num_timesteps)
        t0 = time.perf_counter()
        wall_before = float(meta.get("wall_s", 0.0)) if save else 0.0
        try:
            with user_interrupts():
                model.learn(total_timesteps=steps - done_before, callback=callbacks,
                            reset_num_timesteps=save is None)
        except KeyboardInterrupt:
            _save_model(model, venv, out, {**meta, "interrupted": True,
                                           "wall_s": wall_before + time.perf_counter() - t0,
                                           "steps_done": int(model.num_timesteps)})
            raise
        meta.update({"wall_s": wall_before + time.perf_counter() - t0,
                     "steps_done": int(model.num_timesteps)})
        if getattr(evaluation, "over_baseline", None) is not None:  # the last evaluation
            meta["final_eval"] = {"steps": int(model.num_timesteps),
                                  "episodes": int(evaluation.n_eval_episodes),
                                  "mean_return": float(evaluation.last_mean_reward),
                                  "baseline_return": base,
                                  "over_baseline": evaluation.over_baseline}
        _save_model(model, venv, out, meta)
    finally:
        for env in (venv, eval_env):
            if env is not None:
                try:
                    env.close()
                except Exception:  # workers already gone (an interrupted run)
                    pass
    return meta


def restore_eval_history(callback, log_path: str, upto: int) -> None:
    """Carry a resumed run's earlier evaluations (those up to its checkpoint's ``upto`` steps)
    and their best mean return into a fresh ``EvalCallback``: it starts with empty lists and
    rewrites ``log_path``/evaluations.npz at its first evaluation, which would drop the
    learning curve before the resume and let a worse model replace ``best/``."""
    path = os.path.join(log_path, "evaluations.npz")
    if not os.path.isfile(path):
        return
    with np.load(path) as log:
        keep = log["timesteps"] <= upto
        callback.evaluations_timesteps = [int(t) for t in log["timesteps"][keep]]
        callback.evaluations_results = [[float(r) for r in row] for row in log["results"][keep]]
        callback.evaluations_length = [[int(n) for n in row]
                                       for row in log["ep_lengths"][keep]]
    if callback.evaluations_results:
        callback.best_mean_reward = max(float(np.mean(r))
                                        for r in callback.evaluations_results)


def _new_model(cls, algo: str, venv, hp: dict | None, seed: int, steps: int, out: str,
               verbose: int):
    """A fresh PPO or SAC: the zoo entry's settings, else the project's defaults."""
    if hp:
        kw = {**hp.get("algo_kwargs", {})}
        if hp.get("policy_kwargs"):
            kw["policy_kwargs"] = hp["policy_kwargs"]
        policy = hp.get("policy", "MlpPolicy")
    elif algo == "ppo":
        kw, policy = {"n_steps": 64, "batch_size": 64, "learning_rate": 3e-4}, "MlpPolicy"
    else:
        kw, policy = {"learning_starts": min(256, steps // 2), "batch_size": 64}, "MlpPolicy"
    try:
        return cls(policy, venv, seed=seed, tensorboard_log=os.path.join(out, "tb"),
                   verbose=verbose, **kw)
    except TypeError as exc:
        raise ValueError(f"hyperparameters for {algo.upper()}: {exc}") from None


def _save_model(model, venv, out: str, meta: dict) -> None:
    """The final (or interrupted) save: the files, then ``meta.json`` with their record
    (``saved``), which a resume checks them against."""
    files = save_state(model, venv, {
        "model": os.path.join(out, "model.zip"), "stats": os.path.join(out, "vecnormalize.pkl"),
        "buffer": os.path.join(out, "replay_buffer.pkl") if meta["algo"] == "sac" else None})
    meta["saved"] = {"run_id": meta.get("run_id"), "steps": int(meta["steps_done"]),
                     "files": files}
    write_json_atomic(os.path.join(out, "meta.json"), meta)


def _find_model(model_path: str):
    """The files of what ``micropump evaluate`` is given (``policy_files.sb3_run_files``): a
    folder written by ``micropump train``, its ``model.zip``, the evaluation callback's
    ``best/best_model.zip`` or a checkpoint ``checkpoints/ALGO_N_steps.zip`` (meta.json from
    the training folder above; a checkpoint's own ``ALGO_vecnormalize_N_steps.json`` beside
    it), each with the SHA-256 the run recorded; meta.json checked (``_check_meta``)."""
    files = sb3_run_files(model_path)
    _check_meta(files.meta, files.meta_path)
    return files


def _read_meta(path: str) -> dict:
    """meta.json of a training folder (a regular file of plausible size, JSON), checked."""
    return _check_meta(read_json_checked(path), path)


def _check_meta(meta, path: str) -> dict:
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
    """The saved ``VecNormalize`` around ``venv``, checked: for the resume of a run's own
    folder only (its save record checked first, ``latest_save``); evaluation loads the
    statistics as data (``policy_files``)."""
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


def evaluate(model_path: str, episodes: int = 1, seed: int = 123,
             env_kwargs: dict | None = None, drive: str | None = None) -> dict:
    """Reload a trained model (its weights and normalization statistics as data, each file
    checked against the SHA-256 the run recorded: ``agents.policy_files``) and play ``episodes``
    deterministic episodes, episode k reset with seed ``seed + k`` (stable-baselines3's
    ``evaluate_policy``), on the training configuration updated by ``env_kwargs`` (any case or
    pump field); the paper's drive plays the same seeded episodes, and so does the CMA-ES
    drive of ``drive`` (a ``best.json``, in the space it records, else K = 3 wave) when
    given. Returns the returns, their mean and standard deviation, and ``over_baseline`` (the
    mean return over the baseline's on the same episodes); ``model_path``: see ``_find_model``."""
    from stable_baselines3.common.evaluation import evaluate_policy

    if isinstance(episodes, bool) or int(episodes) != episodes or episodes < 1:
        raise ValueError(f"episodes={episodes}: must be a positive number of episodes")
    check_seed(seed)
    if env_kwargs is not None and not isinstance(env_kwargs, dict):
        raise ValueError(f"env_kwargs={env_kwargs!r}: must be a JSON object")
    files = _find_model(model_path)
    meta, zip_path = files.meta, files.model
    kw = {**meta.get("env_kwargs", {}), **(env_kwargs or {})}
    try:
        venv = make_vec_env(meta["env_id"], 1, seed, kw, vec_env="dummy",
                            residual=meta.get("residual"))
    except TypeError as exc:  # env_kwargs the environment does not take
        raise ValueError(f"env_kwargs {kw}: {str(exc).splitlines()[0]}") from None
    returns = []
    try:
        # weights and statistics as data, each file checked against the run's record: a
        # folder from elsewhere runs none of its code (agents.policy_files)
        policy, stats = load_run_policy(files, venv.observation_space, venv.action_space)
        venv = vec_normalize(venv, stats)
        for k in range(int(episodes)):
            venv.seed(seed + k)
            r, _ = evaluate_policy(policy, venv, n_eval_episodes=1, deterministic=True,
                                   return_episode_rewards=True)
            returns.append(float(r[0]))
    finally:
        venv.close()
    return episode_report(meta["env_id"], kw, [seed + k for k in range(int(episodes))],
                          returns, drive,
                          {"algo": meta["algo"], "model": zip_path,
                           "training_steps": meta.get("steps_done", meta.get("steps")),
                           "residual_drive": (meta.get("residual") or {}).get("path")})


def episode_report(env_id: str, env_kwargs: dict, seeds: list[int], returns: list[float],
                   drive: str | None = None, extra: dict | None = None) -> dict:
    """What ``micropump evaluate`` prints for an agent's ``returns`` on the episodes reset with
    ``seeds``: their mean and spread, the paper's drive on the same episodes and, with
    ``drive`` (a CMA-ES ``best.json``), that drive too; ``extra`` entries are added. Against
    each reference R_ref (``agents.ratios``): ``over_baseline`` / ``over_cmaes`` = mean / R_ref
    where R_ref > 0, else None (a ratio over a negative return reads backwards), and
    ``improvement_over_abs_baseline`` / ``improvement_over_abs_cmaes`` = (mean - R_ref) /
    |R_ref|, > 0 exactly when the agent does better, whatever the sign (None where R_ref is
    0)."""
    from .ratios import improvement, over_baseline

    base = [baseline_return(env_id, env_kwargs, s) for s in seeds]
    mean, mean_base = float(np.mean(returns)), float(np.mean(base))
    out = {"episodes": len(seeds), "seeds": list(seeds), "mean_return": mean,
           "std_return": float(np.std(returns)), "returns": list(returns),
           "baseline_return": mean_base, "baseline_returns": base,
           "over_baseline": over_baseline(mean, mean_base),
           "improvement_over_abs_baseline": improvement(mean, mean_base),
           "env_id": env_id, "env_kwargs": env_kwargs, **(extra or {})}
    if drive is not None:
        d = drive_returns(env_id, env_kwargs, drive, out["seeds"])
        mean_d = float(np.mean(d))
        out.update({"cmaes_drive": drive, "cmaes_returns": d, "cmaes_return": mean_d,
                    "over_cmaes": over_baseline(mean, mean_d),
                    "improvement_over_abs_cmaes": improvement(mean, mean_d)})
    return out


def drive_returns(env_id: str, env_kwargs: dict, path: str, seeds: list[int],
                  K: int | None = None, space: str | None = None) -> list[float]:
    """Returns of the open-loop drive of a CMA-ES ``best.json`` on full episodes, one per
    seed (the horizon of the env as registered). ``K`` and ``space`` default to the ones
    ``best.json`` records (``search``), else K = 3 and the travelling-wave space."""
    from .cmaes import load_drive
    from .waveforms import OpenLoopPolicy

    drive, x = load_drive(path, env_id, env_kwargs, K=K, space=space)
    return [play(env_id, env_kwargs, lambda env: OpenLoopPolicy(env, drive, x), s)
            for s in seeds]


def play(env_id: str, env_kwargs: dict, make_policy, seed: int) -> float:
    """Return of one full episode (the registered horizon) of ``make_policy(env)`` (a
    callable obs -> action with ``reset()``) on ``gym.make(env_id, **env_kwargs)`` reset with
    ``seed``."""
    import gymnasium as gym

    import micropump_env  # noqa: F401

    from .baselines import rollout

    env = gym.make(env_id, **env_kwargs)
    try:
        return rollout(env, make_policy(env), 10**9, seed=int(seed))["return"]
    finally:
        env.close()

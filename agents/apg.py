"""A policy trained through the simulator: analytic policy gradient (APG), backpropagation
through time over a few control intervals.

The policy is an MLP on the env's observation (normalized by running statistics), its output
squashed by tanh onto the action box [-1, 1]. A batch of B pumps runs on the torch backend
(``gym.make_vec(env_id, num_envs=B, backend="torch")``; the differentiable step is
``PumpControl.step`` with torch actions). Each update rolls the batch ``horizon`` control
intervals forward with the graph kept, the observations computed from the simulation's
tensors (``PumpControl.observe_on_backend``: the env's observation, differentiable), takes
the loss -(sum of the rewards)/B, backpropagates it through the simulator into the policy's
parameters (through the actions into the flow and the particles; with ``obs_grad=True``
also back through the observations the policy saw, the full BPTT gradient), makes an Adam
step (gradient norm clipped), then cuts the graph (``BatchPump.detach``) and goes on from the
same state: truncated BPTT. The B pumps run their
episodes in lockstep (the env's horizon, 64 intervals) and restart together (a reset ends
the graph); an update never spans two episodes. The policy is deterministic throughout: the
training episodes are its own returns.

Every ``eval_freq`` environment steps the deterministic policy plays ``n_eval`` held-out
episodes (reset seeds ``eval_seed + k``, by default 123-125: those of docs/rl.md's score
table) on a torch vector env without the graph; their mean return over the paper's drive's
on the same episodes (``agents.rl.baseline_return``) is ``over_baseline``, and the first
evaluation at or above ``target`` (2x by default) records the environment steps and wall time
it took (``reached``). The final evaluation plays the saved policy on the ordinary numpy env
(``agents.rl.episode_report``: the same report as ``micropump evaluate``).

A run folder (``solvers.io.run_folder``, kind ``"apg"``) holds ``meta.json`` (options,
progress, ``reached``, ``final_eval``, ``provenance`` and per resume ``resumed_provenance``
(``micropump_env.run_provenance``), ``saved``: the SHA-256 of ``policy.pt`` as of the last
checkpoint, which the leaderboard checks the file against), ``policy.pt`` (``load_apg_policy``),
``checkpoint.pt`` (policy, normalization statistics, Adam state, the envs' random streams and
the counters: ``train_apg(..., resume=True)`` continues identically), ``progress.jsonl`` (one
row per episode of the batch) and ``tb/`` (TensorBoard). Checkpoints are written at every
episode end, atomically (a temporary file renamed over the old one). A resume needs that
checkpoint (without it, or with a damaged one, it is refused and nothing is written: it never
starts over on top of a trained ``policy.pt``) and keeps the run's options (one given with a
different value is refused by name; only ``steps`` may change). Torch files are read with
``weights_only=True`` (tensors and plain containers, no code).

Reruns: a run pins torch's and BLAS's thread counts (``TORCH_THREADS``, ``BLAS_THREADS``)
while it runs and records in meta.json ``reproducibility`` (the thread counts, numpy's
version and the drive amplitude P the pumps got, from the calibration cache when the env
arguments give none): with the same options, code, library builds and P, a rerun on the CPU
repeats the run bit for bit; a last-digit difference (another version, another P) grows to
the size of the return within about ten episodes (docs/gradients.md, "Reproducibility").

Limits: the MLP, its gradient and Adam's two moments must fit ``MAX_POLICY_BYTES``
(``policy_bytes``; refused before anything is allocated). A run whose every training episode
failed (a simulation error in every pump: a particle leaving the fluid, a blow-up) raises
``AllEpisodesFailedError`` with the reasons instead of reporting a return of 0.

Any configuration the torch backend steps trains (case II's projection scheme, case V's
quasi-steady Stokes, ...; docs/gradients.md); others are refused by the env with the reason.
Results and the comparison with PPO: docs/gradients.md, "A policy trained through the
simulator".
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from micropump_env.registration import BASE_ID
from solvers.io import (
    read_json,
    replace_atomic,
    run_folder,
    sha256_file,
    user_interrupts,
    write_atomic,
    write_json_atomic,
)

from .evaluators import check_env_id, check_env_kwargs, check_seed
from .ratios import improvement, over_baseline

__all__ = ["APG_MANIFEST", "BLAS_THREADS", "DEFAULT_HIDDEN", "DEFAULT_HORIZON", "DEFAULT_NUM_ENVS",
           "DEFAULT_STEPS", "MAX_POLICY_BYTES", "APGActor", "AllEpisodesFailedError",
           "add_arguments", "evaluate_torch", "load_apg_policy", "make_policy", "policy_bytes",
           "recorded_options", "rollout_window", "run_from_args", "train_apg"]

APG_KIND = "apg"
APG_MANIFEST = ("meta.json", "policy.pt", "checkpoint.pt", "progress.jsonl", "tb/")
POLICY_FORMAT = "micropump-apg-policy-v1"
CHECKPOINT_FORMAT = "micropump-apg-checkpoint-v1"
# 2 pumps: on the nominal env the B pumps differ only by their start jitter (+-0.02 um), so
# their gradients nearly coincide and a larger B multiplies the env steps of an update
# without adding to it (randomized conditions want more)
DEFAULT_NUM_ENVS = 2
DEFAULT_HORIZON = 16  # control intervals per update: one drive period at T/16
DEFAULT_STEPS = 4096  # environment steps (B x intervals), rounded up to whole episodes
DEFAULT_HIDDEN = (64, 64)
DEFAULT_LR = 3e-3
DEFAULT_OBS_GRAD = False  # faster and steadier on case V (docs/gradients.md)
DEFAULT_GRAD_CLIP = 1.0
DEFAULT_EVAL_SEED = 123  # the score table's episodes (docs/rl.md)
DEFAULT_N_EVAL = 3
DEFAULT_TARGET = 2.0  # over_baseline whose first crossing is recorded (reached)
OBS_CLIP = 10.0  # normalized observations are clipped to +-OBS_CLIP (as VecNormalize)
OBS_EPS = 1e-8
TORCH_THREADS = 1  # agents.rl.TORCH_THREADS: the machine's cores are shared
# BLAS threads of numpy/scipy during a run (threadpoolctl): the numpy side of a run (the
# pumps' setup, the calibration, the paper's drive and the final evaluation on the numpy env)
# sums in an order that depends on BLAS's thread count (measured: OMP_NUM_THREADS unset, 2
# threads, against 1 moved the first episode's return by 1e-15, which training amplifies), so
# a run pins it as it pins torch's; meta.json records both
BLAS_THREADS = 1
# the MLP's weights, their gradient and Adam's two moments (4 numbers a parameter) at most:
# the default 64 x 64 policy is 7,110 parameters (228 kB in float64); 2 GiB is a 4096 x 4096
# network, past which the simulation, not the policy, should be what is large
MAX_POLICY_BYTES = 2 * 2**30
# train_apg's options that a run records in meta.json (under the same names) and that a
# resume keeps: given with another value, they are refused
RUN_OPTIONS = ("env_id", "env_kwargs", "num_envs", "horizon", "lr", "hidden", "grad_clip",
               "obs_grad", "normalize", "episode_steps", "eval_freq", "n_eval", "eval_seed",
               "target", "seed", "device", "dtype")
# what a session adds to the options in meta.json (dropped when a run resumes)
SUMMARY_KEYS = ("steps_done", "updates", "episodes", "wall_s", "eval_wall_s",
                "env_steps_per_s", "reached", "last_eval", "history", "final_eval",
                "interrupted", "policy")


# -- the policy ---------------------------------------------------------------------------
_POLICY_CLASS = None


def _policy_class():
    """The policy module class (built on first use: torch is imported only when needed)."""
    global _POLICY_CLASS
    if _POLICY_CLASS is not None:
        return _POLICY_CLASS
    import torch
    from torch import nn

    class APGPolicy(nn.Module):
        """obs -> tanh(MLP((obs - mean) / std)): actions in [-1, 1]. The running mean and
        variance of the observations (``update_stats``, parallel Welford as SB3's
        ``RunningMeanStd``) are buffers, saved with the weights; they are constants of a
        gradient (updated between updates)."""

        def __init__(self, obs_dim: int, act_dim: int, hidden=DEFAULT_HIDDEN,
                     normalize: bool = True) -> None:
            super().__init__()
            self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
            self.hidden, self.normalize = tuple(int(h) for h in hidden), bool(normalize)
            layers, d = [], self.obs_dim
            for h in self.hidden:
                layers += [nn.Linear(d, h), nn.Tanh()]
                d = h
            self.body = nn.Sequential(*layers)
            self.head = nn.Linear(d, self.act_dim)
            with torch.no_grad():  # start near zero actions (as PPO's small output gain)
                self.head.weight.mul_(0.01)
                self.head.bias.zero_()
            self.register_buffer("obs_mean", torch.zeros(self.obs_dim, dtype=torch.float64))
            self.register_buffer("obs_var", torch.ones(self.obs_dim, dtype=torch.float64))
            self.register_buffer("obs_count", torch.tensor(1e-4, dtype=torch.float64))

        def normalized(self, obs):
            if not self.normalize:
                return obs
            z = (obs - self.obs_mean.to(obs.dtype)) / torch.sqrt(
                self.obs_var.to(obs.dtype) + OBS_EPS)
            return torch.clamp(z, -OBS_CLIP, OBS_CLIP)

        def forward(self, obs):
            w = self.head.weight
            return torch.tanh(self.head(self.body(self.normalized(obs.to(w.dtype)))))

        @torch.no_grad()
        def update_stats(self, batch) -> None:
            """Fold ``batch`` (N, obs_dim) into the running mean and variance."""
            if not self.normalize:
                return
            x = batch.detach().reshape(-1, self.obs_dim).to(torch.float64)
            n = x.shape[0]
            mean, var = x.mean(0), x.var(0, unbiased=False)
            tot = self.obs_count + n
            delta = mean - self.obs_mean
            m2 = self.obs_var * self.obs_count + var * n + delta**2 * self.obs_count * n / tot
            self.obs_mean.add_(delta * n / tot)
            self.obs_var.copy_(m2 / tot)
            self.obs_count.fill_(float(tot))

        def config(self) -> dict:
            return {"obs_dim": self.obs_dim, "act_dim": self.act_dim,
                    "hidden": list(self.hidden), "normalize": self.normalize,
                    "activation": "tanh", "squash": "tanh"}

    _POLICY_CLASS = APGPolicy
    return APGPolicy


class AllEpisodesFailedError(ValueError):
    """Every training episode of a run failed (``failures``: the reasons, one per failed
    pump episode): there was nothing to learn from, and no return to report."""

    def __init__(self, message: str, failures: list[str]) -> None:
        super().__init__(message)
        self.failures = list(failures)


def policy_bytes(obs_dim: int, act_dim: int, hidden, dtype: str = "float64") -> int:
    """Bytes of the policy MLP ``obs_dim -> hidden... -> act_dim`` (weights and biases) with
    its gradient and Adam's two moments: 4 numbers of ``dtype`` a parameter."""
    widths = [int(obs_dim), *(int(h) for h in hidden), int(act_dim)]
    params = sum(a * b + b for a, b in zip(widths[:-1], widths[1:]))
    return 4 * params * (8 if dtype == "float64" else 4)


def _check_policy_size(obs_dim: int, act_dim: int, hidden, dtype: str,
                       bound: bool = False) -> None:
    """ValueError naming ``hidden`` and the estimate when the policy would exceed
    ``MAX_POLICY_BYTES`` (``bound``: the dimensions are lower bounds, the env not built)."""
    need = policy_bytes(obs_dim, act_dim, hidden, dtype)
    if need > MAX_POLICY_BYTES:
        params = need // (4 * (8 if dtype == "float64" else 4))
        raise ValueError(f"hidden={list(hidden)}: an MLP of {'at least ' if bound else ''}"
                         f"{params:,} parameters, whose weights, gradient and Adam's two "
                         f"moments take {'at least ' if bound else ''}{need / 2**30:.3g} GiB "
                         f"in {dtype}; the limit is {MAX_POLICY_BYTES / 2**30:g} GiB "
                         "(MAX_POLICY_BYTES): give smaller widths")


def make_policy(obs_dim: int, act_dim: int, hidden=DEFAULT_HIDDEN, normalize: bool = True,
                seed: int | None = None, device: str = "cpu", dtype: str = "float64"):
    """A fresh policy module (torch ``nn.Module``; weights drawn with ``seed``)."""
    import torch

    if seed is not None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            module = _policy_class()(obs_dim, act_dim, hidden, normalize)
    else:
        module = _policy_class()(obs_dim, act_dim, hidden, normalize)
    return module.to(device=device, dtype=getattr(torch, dtype))


# -- the differentiable rollout -----------------------------------------------------------
def rollout_window(policy, control, last_Q, n: int, alive=None, obs_grad: bool = True):
    """``n`` control intervals of the B pumps of ``control`` with ``policy``'s actions,
    keeping the graph. ``alive`` (B,) bool: pumps whose rewards count (a pump that failed
    earlier in its episode does not; default all). ``obs_grad``: the graph runs through the
    observations too (else they enter the policy as constants). Returns a dict:
    ``rewards`` (n, B) tensor (zero where not alive), ``last_Q`` (B,) tensor, ``obs``
    (n, B, d) detached, ``alive`` (B,) after the window, ``failures`` (reasons of the pumps
    that failed)."""
    import torch

    alive = np.ones(control.B, dtype=bool) if alive is None else np.array(alive, dtype=bool)
    rewards, observed, failures = [], [], []
    for _ in range(int(n)):
        obs = control.observe_on_backend(last_Q)
        if not obs_grad:
            obs = obs.detach()
        observed.append(obs.detach())
        out = control.step(policy(obs))
        mask = torch.as_tensor(alive, device=obs.device)
        rewards.append(torch.where(mask, out["reward"], torch.zeros_like(out["reward"])))
        last_Q = out["Q_mean"]
        term = np.asarray(out["terminated"], dtype=bool)
        for b in np.nonzero(term & alive)[0]:
            exc = out["failures"][b]
            failures.append(f"{type(exc).__name__}: {exc}")
        alive = alive & ~term
    return {"rewards": torch.stack(rewards), "last_Q": last_Q,
            "obs": torch.stack(observed), "alive": alive, "failures": failures}


def evaluate_torch(policy, venv, seed: int, episode_steps: int) -> list[float]:
    """Returns of the deterministic ``policy`` on the B episodes of the torch vector env
    ``venv`` reset with seeds ``seed + i`` (no graph)."""
    import torch

    control = venv.control
    venv.reset(seed=int(seed))
    last_Q = control.pump.sim.backend.asarray(np.zeros(control.B))
    total = np.zeros(control.B)
    alive = np.ones(control.B, dtype=bool)
    with torch.no_grad():
        for _ in range(int(episode_steps)):
            w = rollout_window(policy, control, last_Q, 1, alive)
            total += w["rewards"][0].cpu().numpy()
            last_Q, alive = w["last_Q"], w["alive"]
    return [float(r) for r in total]


# -- loading a trained policy ---------------------------------------------------------------
class APGActor:
    """A trained APG policy as a callable on numpy observations: ``actor(obs)`` with obs of
    shape (d,) (one env) or (B, d) returns float32 actions in [-1, 1] of shape (n,) or
    (B, n). ``reset()`` does nothing (the policy has no memory): an actor fits
    ``agents.baselines.rollout`` and ``agents.rl.play``. ``module``: the torch module;
    ``env_id``, ``env_kwargs``: the training env; ``record``: what ``policy.pt`` holds besides
    the weights."""

    def __init__(self, module, record: dict) -> None:
        self.module = module.eval()
        self.record = record
        self.env_id = record.get("env_id")
        self.env_kwargs = dict(record.get("env_kwargs") or {})

    def reset(self) -> None:
        pass

    def __call__(self, obs) -> np.ndarray:
        import torch

        x = np.asarray(obs, dtype=np.float64)
        if x.shape[-1] != self.module.obs_dim:
            raise ValueError(f"observation of shape {x.shape}: this policy takes "
                             f"{self.module.obs_dim} numbers per env")
        p = next(self.module.parameters())
        with torch.no_grad():
            a = self.module(torch.as_tensor(x, dtype=p.dtype, device=p.device))
        return a.cpu().numpy().astype(np.float32)


def load_apg_policy(path: str, device: str = "cpu") -> APGActor:
    """The policy of an APG run: ``path`` a run folder (its ``policy.pt``), a ``policy.pt``
    or a ``checkpoint.pt``. Returns an ``APGActor`` (numpy obs -> numpy action).

    >>> actor = load_apg_policy("results/apg/apg_caseV_s0")      # doctest: +SKIP
    >>> env = gym.make(actor.env_id, **actor.env_kwargs)          # the numpy env
    >>> obs, _ = env.reset(seed=123); action = actor(obs)
    """
    import torch

    file = os.path.join(path, "policy.pt") if os.path.isdir(path) else path
    if not os.path.isfile(file):
        raise ValueError(f"APG policy {path!r}: no {file!r} (expected a run folder of "
                         "train_apg, its policy.pt or checkpoint.pt)")
    try:
        rec = torch.load(file, map_location=device, weights_only=True)
    except Exception as exc:
        raise ValueError(f"{file!r}: not a readable torch file ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(rec, dict) or rec.get("format") not in (POLICY_FORMAT, CHECKPOINT_FORMAT):
        raise ValueError(f"{file!r}: not an APG policy or checkpoint (format "
                         f"{rec.get('format') if isinstance(rec, dict) else type(rec)!r})")
    cfg = rec["policy_config"]
    module = make_policy(cfg["obs_dim"], cfg["act_dim"], cfg["hidden"], cfg["normalize"],
                         device=device, dtype=rec.get("policy_dtype", "float64"))
    module.load_state_dict(rec["policy"])
    return APGActor(module, {k: v for k, v in rec.items()
                             if k not in ("policy", "optimizer", "rngs")})


# -- training -------------------------------------------------------------------------------
def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name}={value!r}: must be an integer >= {minimum}")
    return int(value)


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            np.isfinite(value) and value > 0):
        raise ValueError(f"{name}={value!r}: must be a number > 0")
    return float(value)


def _read_meta(out: str) -> dict:
    path = os.path.join(out, "meta.json")
    meta = read_json(path)
    if not isinstance(meta, dict) or meta.get("algo") != "apg":
        raise ValueError(f"{path!r}: not written by train_apg")
    return meta


def train_apg(out: str, env_id: str = BASE_ID, env_kwargs: dict | None = None,
              num_envs: int = DEFAULT_NUM_ENVS, horizon: int = DEFAULT_HORIZON,
              steps: int | None = None, lr: float = DEFAULT_LR,
              hidden: tuple[int, ...] = DEFAULT_HIDDEN,
              grad_clip: float | None = DEFAULT_GRAD_CLIP, obs_grad: bool = DEFAULT_OBS_GRAD,
              normalize: bool = True, episode_steps: int | None = None,
              eval_freq: int | None = None, n_eval: int = DEFAULT_N_EVAL,
              eval_seed: int = DEFAULT_EVAL_SEED, target: float = DEFAULT_TARGET,
              seed: int = 0, device: str = "cpu", dtype: str = "float64",
              resume: bool = False, progress: bool = True) -> dict:
    """Train an MLP policy by truncated backpropagation through the simulator (module
    docstring) and write the run folder ``out``. Returns the summary (``meta.json``):
    ``steps_done``, ``wall_s``, ``reached`` (env steps and wall seconds of the first
    evaluation at >= ``target`` x the paper's drive, or None), ``final_eval`` (the numpy env's
    ``episode_report`` of the saved policy: ``mean_return``, ``baseline_return``,
    ``over_baseline``), ``history`` (every evaluation) and the options.

    Args:
        out: the run folder (new, or with ``resume`` this run's folder).
        env_id: the env (``gym.make_vec(env_id, num_envs, backend="torch",
            **env_kwargs)``).
        env_kwargs: its arguments.
        num_envs: B, pumps in the batch.
        horizon: control intervals per update (BPTT window), cut at episode ends.
        steps: environment steps (B per interval), rounded up to whole episodes of the batch
            (default 4096; with ``resume`` the run's own target, or a larger one).
        lr: Adam's learning rate.
        grad_clip: the gradient-norm clip (None: none).
        hidden: widths of the MLP's hidden layers (tanh).
        obs_grad: differentiate through the observations too (the full BPTT gradient);
            False (the default) treats each observation as a constant input of the policy:
            the gradient flows through the actions into the simulation and its rewards, not
            back through the policy's feedback.
        normalize: normalize the observations by running statistics.
        episode_steps: control intervals per episode (default the env's horizon, 64); the
            evaluations play episodes of the same length.
        eval_freq: environment steps between evaluations (default one per episode of the
            batch), checked at episode ends; one at the start too.
        n_eval: held-out evaluation episodes.
        eval_seed: their reset seeds are eval_seed + k.
        target: the over_baseline whose first crossing is recorded.
        seed: the training envs' reset seeds (seed + i) and the policy's initial weights.
        device: the torch device of the simulation and the policy.
        dtype: their float type.
        resume: continue the run in ``out`` from its checkpoint (its options from its
            ``meta.json``; only ``steps`` and ``progress`` are taken from this call).
        progress: a tqdm bar with the rate, the training return and the last evaluation.
    """
    if resume:
        options = {"env_id": env_id, "env_kwargs": env_kwargs, "num_envs": num_envs,
                   "horizon": horizon, "lr": lr, "hidden": hidden, "grad_clip": grad_clip,
                   "obs_grad": obs_grad, "normalize": normalize,
                   "episode_steps": episode_steps, "eval_freq": eval_freq, "n_eval": n_eval,
                   "eval_seed": eval_seed, "target": target, "seed": seed, "device": device,
                   "dtype": dtype}
        given = {k: v for k, v in options.items() if not _is_default(k, v)}
        with run_folder(out, APG_KIND, APG_MANIFEST, new=False, what="training"):
            meta = _read_meta(out)
            bad = _conflicts({k: meta.get(k) for k in RUN_OPTIONS}, given)
            if bad:
                raise ValueError(f"resume={out}: " + "; ".join(
                    f"{k}={v!r} differs from the run's {r!r}" for k, v, r in bad)
                    + ": a resumed run keeps the options in its meta.json (only steps= may "
                      "change); leave them out or give the run's")
            ck = _read_checkpoint(out, meta)  # refused before anything is written
            if steps is not None:
                meta["steps"] = _round_steps(_check_int("steps", steps, 1), meta)
            for key in SUMMARY_KEYS:  # what the last session reported
                meta.pop(key, None)
            from micropump_env import run_provenance

            # the code each resume ran (the run's start is "provenance"; older runs lack
            # both), as agents.rl and agents.rllib record it
            meta["resumed_provenance"] = [*meta.get("resumed_provenance", []), run_provenance(
                meta["env_id"], meta.get("env_kwargs"))]
            return _run(out, meta, resume=True, progress=progress, ck=ck)
    check_env_id(env_id)
    env_kwargs = check_env_kwargs(env_id, dict(env_kwargs or {}))
    for bad in ("backend", "device", "dtype"):
        if bad in env_kwargs:
            raise ValueError(f"env_kwargs[{bad!r}]: set by train_apg (backend torch; give "
                             "device= and dtype=)")
    num_envs = _check_int("num_envs", num_envs, 1)
    horizon = _check_int("horizon", horizon, 1)
    n_eval = _check_int("n_eval", n_eval, 1)
    eval_seed = check_seed(eval_seed, "eval_seed")
    seed = check_seed(seed)
    lr = _check_positive("lr", lr)
    target = _check_positive("target", target)
    if grad_clip is not None:
        grad_clip = _check_positive("grad_clip", grad_clip)
    hidden = [_check_int("hidden", h, 1) for h in (hidden or ())]
    # before the env is built: its observation and action sizes (>= 1) bound the policy's
    _check_policy_size(1, 1, hidden, dtype if dtype in ("float64", "float32") else "float64",
                       bound=True)
    if episode_steps is not None:
        episode_steps = _check_int("episode_steps", episode_steps, 1)
    if eval_freq is not None:
        eval_freq = _check_int("eval_freq", eval_freq, 1)
    if dtype not in ("float64", "float32"):
        raise ValueError(f"dtype={dtype!r}: must be 'float64' or 'float32'")
    import uuid

    import torch

    from micropump_env import run_provenance

    meta = {"algo": "apg", "env_id": env_id, "env_kwargs": env_kwargs, "num_envs": num_envs,
            "horizon": horizon, "lr": lr, "hidden": hidden, "grad_clip": grad_clip,
            "obs_grad": bool(obs_grad), "normalize": bool(normalize),
            "episode_steps": episode_steps, "eval_freq": eval_freq, "n_eval": n_eval,
            "eval_seed": eval_seed, "target": target, "seed": seed, "device": device,
            "dtype": dtype, "torch": torch.__version__, "run_id": uuid.uuid4().hex,
            "provenance": run_provenance(env_id, env_kwargs)}
    meta["steps"] = _round_steps(_check_int("steps", DEFAULT_STEPS if steps is None
                                            else steps, 1), meta)
    with run_folder(out, APG_KIND, APG_MANIFEST, new=True, what="training",
                    hint="continue it with resume=True (--resume), or choose another out="):
        return _run(out, meta, resume=False, progress=progress)


def _is_default(name: str, value) -> bool:
    """Whether ``value`` is ``train_apg``'s default of the option ``name`` (an option left at
    its default is not a request: a resume takes the run's)."""
    import inspect

    default = inspect.signature(train_apg).parameters[name].default
    if name == "env_kwargs":
        return not value
    if name == "hidden":
        return list(value or ()) == list(default)
    return value is default or value == default


def _conflicts(recorded: dict, given: dict) -> list[tuple]:
    """(name, given value, recorded value) of each given option that differs from the run's
    recorded one (``env_kwargs``: each given key against the run's; numbers by value, lists
    and tuples alike)."""
    def plain(v):
        return list(v) if isinstance(v, tuple) else v

    bad = []
    for name, value in given.items():
        rec = recorded.get(name)
        if isinstance(value, dict):
            rec = rec if isinstance(rec, dict) else {}
            diff = {k: v for k, v in value.items() if rec.get(k) != v}
            if diff:
                bad.append((name, diff, {k: rec.get(k) for k in diff}))
        elif plain(value) != plain(rec):
            bad.append((name, value, rec))
    return bad


def recorded_options(out: str) -> dict:
    """The options of ``micropump train apg`` (``add_arguments``' names) that the run in
    ``out`` recorded in its meta.json (JSON only): what options given with ``--resume`` must
    equal."""
    meta = _read_meta(out)
    kw = meta.get("env_kwargs") if isinstance(meta.get("env_kwargs"), dict) else {}
    rec = {"env": meta.get("env_id"), "env_kwargs": kw, "case": kw.get("case"),
           "grad_clip": meta.get("grad_clip") or 0.0,
           "no_normalize": not meta.get("normalize", True)}
    rec.update({k: meta.get(k) for k in ("num_envs", "horizon", "lr", "hidden", "obs_grad",
                                         "episode_steps", "eval_freq", "n_eval", "eval_seed",
                                         "target", "seed", "device", "dtype")})
    return rec


def _read_checkpoint(out: str, meta: dict) -> dict:
    """The checkpoint of the run in ``out`` (``checkpoint.pt``, ``weights_only``): refused
    with one line when it is missing (a resume never starts over on top of the trained
    policy), not a regular file, damaged, or another run's."""
    import stat

    import torch

    path = os.path.join(out, "checkpoint.pt")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise ValueError(f"resume={out}: no checkpoint.pt to continue from (refused: the run "
                         "would start over and replace its policy.pt; nothing was written)"
                         ) from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"resume={out}: {path!r} is not a regular file")
    try:
        ck = torch.load(path, map_location=meta.get("device", "cpu"), weights_only=True)
    except Exception as exc:
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise ValueError(f"resume={out}: {path!r} is damaged or not a torch file "
                         f"({type(exc).__name__}: {first[:200]})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT \
            or ck.get("run_id") != meta.get("run_id"):
        raise ValueError(f"resume={out}: {path!r} is not a checkpoint of the run of "
                         "its meta.json (run id)")
    types = {"policy": dict, "optimizer": dict, "rngs": list, "state": dict}
    bad = [k for k, t in types.items() if not isinstance(ck.get(k), t)]
    if bad:
        raise ValueError(f"resume={out}: {path!r} is damaged (no {', '.join(bad)})")
    return ck


def _episode_steps(meta: dict) -> int:
    if meta.get("episode_steps"):
        return int(meta["episode_steps"])
    import micropump_env

    return int(micropump_env.MAX_EPISODE_STEPS)


def _round_steps(steps: int, meta: dict) -> int:
    """``steps`` rounded up to whole episodes of the batch (checkpoints sit at episode
    ends)."""
    per = int(meta["num_envs"]) * _episode_steps(meta)
    return -(-int(steps) // per) * per


def _eval_kwargs(meta: dict) -> dict:
    """The numpy env's arguments of the evaluations (the horizon, when not the env's)."""
    kw = dict(meta["env_kwargs"])
    if meta.get("episode_steps"):
        kw["max_episode_steps"] = int(meta["episode_steps"])
    return kw


def _make_torch_venv(meta: dict, B: int):
    import gymnasium as gym

    import micropump_env  # noqa: F401

    return gym.make_vec(meta["env_id"], num_envs=int(B), backend="torch",
                        device=meta["device"], dtype=meta["dtype"],
                        max_episode_steps=_episode_steps(meta), **meta["env_kwargs"])


def _save_torch(path: str, obj) -> None:
    import torch

    replace_atomic(path, lambda tmp: torch.save(obj, tmp), suffix=".pt")


def _policy_record(policy, meta: dict, steps: int) -> dict:
    return {"format": POLICY_FORMAT, "policy_config": policy.config(),
            "policy_dtype": meta["dtype"], "policy": policy.state_dict(),
            "env_id": meta["env_id"], "env_kwargs": meta["env_kwargs"],
            "episode_steps": _episode_steps(meta), "steps": int(steps),
            "run_id": meta["run_id"]}


def _run(out: str, meta: dict, resume: bool, progress: bool, ck: dict | None = None) -> dict:
    """``_train`` with torch's and BLAS's thread counts pinned (``TORCH_THREADS``,
    ``BLAS_THREADS``: the sums of a run do not depend on the machine's or the caller's
    settings), the caller's restored afterwards."""
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(TORCH_THREADS)
    try:
        with threadpool_limits(limits=BLAS_THREADS):
            return _train(out, meta, resume, progress, ck)
    finally:
        torch.set_num_threads(before)


def _reproducibility(control) -> dict:
    """What a rerun must share to repeat a run bit for bit, beside its options and the code:
    the thread counts, the numerical libraries, and the drive amplitude P the pumps got (from
    the calibration cache, ``MICROPUMP_CACHE``, when the env arguments give none: a cache
    filled by another version or machine can hold a P that differs in its last digits)."""
    P = getattr(control.pump, "P", None)
    return {"threads": {"torch": TORCH_THREADS, "blas": BLAS_THREADS},
            "numpy": np.__version__, "P": None if P is None else float(P)}


def _train(out: str, meta: dict, resume: bool, progress: bool, ck: dict | None = None) -> dict:
    import torch

    from .rl import baseline_return, episode_report

    T = _episode_steps(meta)
    B = int(meta["num_envs"])
    eval_freq = int(meta.get("eval_freq") or B * T)
    ckpt_path = os.path.join(out, "checkpoint.pt")
    eval_seeds = [int(meta["eval_seed"]) + k for k in range(int(meta["n_eval"]))]
    if meta.get("baseline_returns") is None:
        meta["baseline_returns"] = [baseline_return(meta["env_id"], _eval_kwargs(meta), s)
                                    for s in eval_seeds]
    base = float(np.mean(meta["baseline_returns"]))
    meta["baseline_return"] = base
    venv = _make_torch_venv(meta, B)
    eval_venv = _make_torch_venv(meta, len(eval_seeds))
    control = venv.control
    obs_dim = venv.single_observation_space.shape[0]
    act_dim = venv.single_action_space.shape[0]
    _check_policy_size(obs_dim, act_dim, meta["hidden"], meta["dtype"])
    policy = make_policy(obs_dim, act_dim, meta["hidden"], meta["normalize"], meta["seed"],
                         meta["device"], meta["dtype"])
    opt = torch.optim.Adam(policy.parameters(), lr=float(meta["lr"]))
    state = {"env_steps": 0, "updates": 0, "episodes": 0, "wall_s": 0.0, "eval_wall_s": 0.0,
             "history": [], "rows": [], "reached": None, "next_eval": 0}
    if resume:
        if ck is None:  # train_apg reads it before the folder is touched
            ck = _read_checkpoint(out, meta)
        try:
            policy.load_state_dict(ck["policy"])
            opt.load_state_dict(ck["optimizer"])
            for i, s in enumerate(ck["rngs"]):
                g = np.random.default_rng()
                g.bit_generator.state = s
                control.set_rng(i, g)
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else ""
            raise ValueError(f"resume={out}: {ckpt_path!r} is damaged (it does not fit the "
                             f"run's policy and envs: {type(exc).__name__}: {first[:200]})"
                             ) from None
        state.update(ck["state"])
        if state["env_steps"] >= meta["steps"]:
            raise ValueError(f"resume={out}: already at {state['env_steps']} of "
                             f"{meta['steps']} steps; give a larger steps= to train further")
        meta["resumed_from"] = meta.get("resumed_from", []) + [int(state["env_steps"])]
        now, then = _reproducibility(control), meta.get("reproducibility")
        if then is not None and now != then:
            import warnings

            warnings.warn(f"resume={out}: this process differs from the run's start in "
                          f"{', '.join(k for k in now if now[k] != then.get(k))} ({now} "
                          f"against {then}): the run continues, not bit for bit as an "
                          "uninterrupted one would", stacklevel=3)
    else:
        meta["reproducibility"] = _reproducibility(control)
        write_json_atomic(os.path.join(out, "meta.json"), {**meta, "steps_done": 0})
    writer = _tensorboard(os.path.join(out, "tb"), state["env_steps"] if resume else None)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(meta["steps"]), initial=int(state["env_steps"]), unit="step",
                   desc=f"apg {meta['env_id']}", smoothing=0.05)
    t0 = time.perf_counter()
    wall0 = float(state["wall_s"])
    first_row = len(state["rows"])

    def wall() -> float:
        return wall0 + time.perf_counter() - t0

    def evaluate() -> dict:
        te = time.perf_counter()
        returns = evaluate_torch(policy, eval_venv, eval_seeds[0], T)
        mean = float(np.mean(returns))
        row = {"env_steps": int(state["env_steps"]), "updates": int(state["updates"]),
               "wall_s": wall(), "train_wall_s": wall() - state["eval_wall_s"],
               "mean_return": mean, "returns": returns,
               "over_baseline": over_baseline(mean, base),
               "improvement_over_abs_baseline": improvement(mean, base)}
        state["eval_wall_s"] += time.perf_counter() - te
        state["history"].append(row)
        if writer is not None:
            writer.add_scalar("eval/mean_return", mean, row["env_steps"])
            writer.add_scalar("eval/baseline_return", base, row["env_steps"])
            if row["over_baseline"] is not None:
                writer.add_scalar("eval/over_baseline", row["over_baseline"], row["env_steps"])
        if (state["reached"] is None and row["over_baseline"] is not None
                and row["over_baseline"] >= float(meta["target"])):
            state["reached"] = {"target": float(meta["target"]), **row}
        state["next_eval"] = (row["env_steps"] // eval_freq + 1) * eval_freq
        return row

    def checkpoint() -> None:
        state["wall_s"] = wall()
        rec = {"format": CHECKPOINT_FORMAT, "run_id": meta["run_id"],
               "policy": policy.state_dict(), "optimizer": opt.state_dict(),
               "rngs": [g.bit_generator.state for g in control.rngs],
               "state": {k: v for k, v in state.items()},
               "policy_config": policy.config(), "policy_dtype": meta["dtype"],
               "env_id": meta["env_id"], "env_kwargs": meta["env_kwargs"]}
        _save_torch(ckpt_path, rec)
        _save_torch(os.path.join(out, "policy.pt"),
                    _policy_record(policy, meta, state["env_steps"]))
        # the record of the policy file, as an SB3 run's meta.json has it: the leaderboard
        # checks policy.pt against this SHA-256 (agents.submissions), so a replaced or
        # truncated file is told from the one the training saved
        meta["saved"] = {"run_id": meta["run_id"], "steps": int(state["env_steps"]),
                         "files": {"policy.pt": sha256_file(os.path.join(out, "policy.pt"))}}
        write_atomic(os.path.join(out, "progress.jsonl"),
                     "".join(json.dumps(r) + "\n" for r in state["rows"]))
        write_json_atomic(os.path.join(out, "meta.json"), _summary(meta, state))

    try:
        with user_interrupts():
            if not resume or not state["history"]:
                evaluate()
            while state["env_steps"] < meta["steps"]:
                _train_episode(policy, opt, venv, meta, state, first=state["episodes"] == 0,
                               writer=writer, bar=bar)
                row = state["rows"][-1]
                if state["env_steps"] >= state["next_eval"] or \
                        state["env_steps"] >= meta["steps"]:
                    ev = evaluate()
                    row.update({"eval_return": ev["mean_return"],
                                "eval_over_baseline": ev["over_baseline"]})
                row["wall_s"] = wall()
                if writer is not None:
                    writer.add_scalar("train/episode_return", row["train_return"],
                                      row["env_steps"])
                    writer.add_scalar("time/env_steps_per_s",
                                      row["env_steps"] / max(row["wall_s"], 1e-9),
                                      row["env_steps"])
                    writer.flush()
                if bar is not None:
                    last = state["history"][-1]["over_baseline"]
                    bar.set_postfix(train_return=f"{row['train_return']:.3f}",
                                    eval_over_baseline="-" if last is None else f"{last:.2f}",
                                    refresh=False)
                checkpoint()
    except KeyboardInterrupt:
        write_json_atomic(os.path.join(out, "meta.json"),
                          {**_summary(meta, state), "interrupted": True})
        raise
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        venv.close()
        eval_venv.close()
    session = state["rows"][first_row:]  # this session's episodes of the batch
    failures = [f for r in session for f in r["failures"]]
    if session and len(failures) >= B * len(session):  # every pump failed in every episode
        raise _all_failed(out, failures, len(session), B)
    # the saved policy on the numpy env (what `micropump evaluate` would report)
    actor = load_apg_policy(out)
    kw = _eval_kwargs(meta)
    from .rl import play

    returns = [play(meta["env_id"], kw, lambda env: actor, s) for s in eval_seeds]
    report = episode_report(meta["env_id"], kw, eval_seeds, returns, None,
                            {"algo": "apg", "model": os.path.join(out, "policy.pt"),
                             "training_steps": int(state["env_steps"])})
    summary = _summary(meta, state)
    summary["final_eval"] = {k: report[k] for k in (
        "episodes", "seeds", "mean_return", "std_return", "returns", "baseline_return",
        "baseline_returns", "over_baseline", "improvement_over_abs_baseline")}
    summary["final_eval"]["env"] = "numpy"
    write_json_atomic(os.path.join(out, "meta.json"), summary)
    return {**summary, "policy": os.path.join(out, "policy.pt")}


def _all_failed(out: str, failures: list[str], episodes: int, B: int) -> AllEpisodesFailedError:
    """The error of a session whose every training episode failed: the distinct reasons with
    their counts, on one line."""
    counts: dict[str, int] = {}
    for f in failures:
        counts[f] = counts.get(f, 0) + 1
    shown = "; ".join(f"{f[:160]} ({n}x)" for f, n in list(counts.items())[:3])
    more = f"; and {len(counts) - 3} other reasons" if len(counts) > 3 else ""
    return AllEpisodesFailedError(
        f"every training episode failed (all {len(failures)}: {episodes} of the batch x {B} "
        f"pumps): "
        f"{shown}{more}; nothing was learned (the run folder {out} keeps what it wrote): "
        "check the env's configuration (env_kwargs) and lr", failures)


def _summary(meta: dict, state: dict) -> dict:
    last = state["history"][-1] if state["history"] else None
    return {**meta, "steps_done": int(state["env_steps"]), "updates": int(state["updates"]),
            "episodes": int(state["episodes"]), "wall_s": float(state["wall_s"]),
            "eval_wall_s": float(state["eval_wall_s"]),
            "env_steps_per_s": (state["env_steps"] / state["wall_s"]
                                if state["wall_s"] else None),
            "reached": state["reached"], "last_eval": last, "history": state["history"]}


def _tensorboard(path: str, purge_step: int | None):
    """A TensorBoard writer (None, with a warning, without the tensorboard package)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        import warnings

        warnings.warn("no tensorboard package: the run writes no TensorBoard log",
                      stacklevel=3)
        return None
    return SummaryWriter(path, purge_step=purge_step)


def _train_episode(policy, opt, venv, meta: dict, state: dict, first: bool, writer,
                   bar) -> None:
    """One episode of the B pumps in lockstep: windows of ``horizon`` intervals, an Adam
    step after each, the graph cut between them."""
    import torch

    control = venv.control
    T, B, H = _episode_steps(meta), int(meta["num_envs"]), int(meta["horizon"])
    venv.reset(seed=int(meta["seed"]) if first else None)
    last_Q = control.pump.sim.backend.asarray(np.zeros(B))
    alive = np.ones(B, dtype=bool)
    ret = np.zeros(B)
    norms, losses, failures = [], [], []
    k = 0
    while k < T:
        n = min(H, T - k)
        w = rollout_window(policy, control, last_Q, n, alive, bool(meta["obs_grad"]))
        loss = -w["rewards"].sum() / B
        opt.zero_grad(set_to_none=True)
        loss.backward()
        clip = meta.get("grad_clip")
        norm = torch.nn.utils.clip_grad_norm_(policy.parameters(),
                                              float(clip) if clip else float("inf"))
        opt.step()
        policy.update_stats(w["obs"])
        control.pump.detach()
        last_Q, alive = w["last_Q"].detach(), w["alive"]
        ret += w["rewards"].detach().sum(0).cpu().numpy()
        norms.append(float(norm))
        losses.append(float(loss.detach()))
        failures += w["failures"]
        k += n
        state["env_steps"] += n * B
        state["updates"] += 1
        if writer is not None:
            writer.add_scalar("train/loss", losses[-1], state["env_steps"])
            writer.add_scalar("train/grad_norm", norms[-1], state["env_steps"])
        if bar is not None:
            bar.update(n * B)
    state["episodes"] += 1
    state["rows"].append({"episode": int(state["episodes"]),
                          "env_steps": int(state["env_steps"]),
                          "updates": int(state["updates"]),
                          "train_return": float(ret.mean()),
                          "train_return_min": float(ret.min()),
                          "train_return_max": float(ret.max()),
                          "grad_norm": float(np.mean(norms)), "loss": float(np.sum(losses)),
                          "failures": failures})


# -- the command line (wired by micropump_env.cli as `micropump train apg`) -----------------
def add_arguments(parser) -> None:
    """The options of ``micropump train apg`` on ``parser`` (an ``argparse`` parser);
    ``run_from_args`` runs them."""
    p = parser
    p.add_argument("--env", default=BASE_ID, help=f"environment id (default {BASE_ID})")
    p.add_argument("--env-kwargs", type=json.loads, default={}, metavar="JSON",
                   help="environment arguments, e.g. '{\"case\": \"V\"}'")
    p.add_argument("--case", help="peristaltic case I-V (default: the env's, II)")
    p.add_argument("--num-envs", type=int, default=DEFAULT_NUM_ENVS,
                   help=f"pumps in the batch (default {DEFAULT_NUM_ENVS})")
    p.add_argument("--horizon", type=int, default=DEFAULT_HORIZON,
                   help=f"control intervals per update, the BPTT window (default "
                        f"{DEFAULT_HORIZON})")
    p.add_argument("--steps", type=int, help=f"environment steps, rounded up to whole "
                   f"episodes of the batch (default {DEFAULT_STEPS}; with --resume the run's)")
    p.add_argument("--lr", type=float, default=DEFAULT_LR,
                   help=f"Adam learning rate (default {DEFAULT_LR})")
    p.add_argument("--hidden", type=int, nargs="+", default=list(DEFAULT_HIDDEN),
                   metavar="WIDTH", help="hidden layer widths (default 64 64)")
    p.add_argument("--grad-clip", type=float, default=DEFAULT_GRAD_CLIP,
                   help=f"gradient-norm clip, 0 for none (default {DEFAULT_GRAD_CLIP})")
    p.add_argument("--obs-grad", action="store_true",
                   help="differentiate through the observations too (full BPTT; default: "
                        "observations are constant inputs of the policy)")
    p.add_argument("--no-normalize", action="store_true",
                   help="no running normalization of the observations")
    p.add_argument("--episode-steps", type=int,
                   help="control intervals per episode (default the env's horizon, 64)")
    p.add_argument("--eval-freq", type=int, help="environment steps between evaluations "
                   "(default one per episode of the batch)")
    p.add_argument("--n-eval", type=int, default=DEFAULT_N_EVAL,
                   help=f"held-out evaluation episodes (default {DEFAULT_N_EVAL})")
    p.add_argument("--eval-seed", type=int, default=DEFAULT_EVAL_SEED,
                   help=f"evaluation episode k is reset with seed + k (default "
                        f"{DEFAULT_EVAL_SEED})")
    p.add_argument("--target", type=float, default=DEFAULT_TARGET,
                   help="record the env steps and wall time to this multiple of the "
                        f"paper's drive (default {DEFAULT_TARGET})")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    p.add_argument("--out", default="apg_run", help="output folder (default ./apg_run)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--json", action="store_true", help="quiet training, JSON summary")


# options of add_arguments that are not the run's (where it goes, how it reports, how long)
_SESSION_OPTIONS = frozenset({"out", "resume", "json", "steps"})


def _parser_defaults() -> dict:
    """The defaults of ``add_arguments``' options (its own parser: the defaults ``--help``
    shows)."""
    import argparse

    p = argparse.ArgumentParser(add_help=False)
    add_arguments(p)
    return vars(p.parse_args([]))


def run_from_args(args) -> dict:
    """``train_apg`` with the options of ``add_arguments``; returns its summary. With
    ``--resume``, an option given with another value than the run recorded
    (``recorded_options``) is refused by its flag; one left at its default is not given."""
    from .evaluators import one_value

    if args.resume:
        defaults = _parser_defaults()
        given = {dest: v for dest, v in vars(args).items()
                 if dest in defaults and dest not in _SESSION_OPTIONS
                 and v != defaults[dest] and not (dest == "env_kwargs" and not v)}
        if given:
            bad = _conflicts(recorded_options(args.out), given)
            if bad:
                def flag(dest: str) -> str:
                    return "--" + dest.replace("_", "-")

                def shown(v) -> str:
                    if isinstance(v, dict):
                        return json.dumps(v)
                    if isinstance(v, list | tuple):
                        return " ".join(map(str, v))
                    return str(v)

                raise ValueError("--resume: " + "; ".join(
                    f"{flag(d)} {shown(v)} differs from the run's {shown(r)}"
                    for d, v, r in bad) + f" ({os.path.join(args.out, 'meta.json')}): a "
                    "resumed run keeps its options (only --steps may change); leave them out "
                    "or give the run's")
        return train_apg(args.out, steps=args.steps, resume=True,
                         progress=not args.json and sys.stderr.isatty())
    env_kwargs = dict(args.env_kwargs or {})
    case = one_value(env_kwargs, "case", args.case, None, "case")
    if case is not None:
        env_kwargs["case"] = case
    return train_apg(args.out, env_id=args.env, env_kwargs=env_kwargs,
                     num_envs=args.num_envs, horizon=args.horizon, steps=args.steps,
                     lr=args.lr, hidden=tuple(args.hidden),
                     grad_clip=args.grad_clip or None, obs_grad=args.obs_grad,
                     normalize=not args.no_normalize, episode_steps=args.episode_steps,
                     eval_freq=args.eval_freq, n_eval=args.n_eval, eval_seed=args.eval_seed,
                     target=args.target, seed=args.seed, device=args.device,
                     dtype=args.dtype, progress=not args.json and sys.stderr.isatty())

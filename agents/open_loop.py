"""Open-loop optimal control: a free action per particle per control interval (n x T
parameters, each in [-1, 1]: the env's action box), chosen by L-BFGS-B to maximize the env
return of one episode from ``reset(seed)``, with the exact gradient through the simulator
(the torch backend, ``solvers.backend``). The result is the best open-loop forcing of that
episode, the upper bound of what any policy can reach on it without feedback; it is compared
with the paper's drive and with closed-loop RL on the same episode.

The paper's wave on the same episode is the baseline: ``over_baseline`` is the ratio
return / baseline_return where the baseline return is positive, else null (a ratio of a
negative baseline reads backwards: an improvement below 1), and ``improvement_over_abs_baseline``
is (return - baseline_return) / |baseline_return|, > 0 exactly when the optimized actions do
better, whatever the baseline's sign (``agents.ratios``).

Memory: without ``checkpoint`` the autograd graph of every interval is kept (about 29 MiB an
interval on case II); the estimate (``gradient_search.check_gradient_memory``) is checked
before any episode is played, and the refusal names ``checkpoint=`` (``--checkpoint``).

Writes ``actions.json`` (the T x n actions, the return, the paper's drive's return),
``log.json`` (per evaluation the return, |gradient| and wall seconds) and ``actions.png``
(the forcing of each particle against time, beside the paper's wave).
"""

from __future__ import annotations

import json
import os

import numpy as np

from micropump_env.adjoint import episode_return_and_gradient
from micropump_env.provenance import run_provenance
from micropump_env.registration import BASE_ID
from solvers.io import save_figure_atomic, write_atomic

from .baselines import SinusoidalWave, rollout
from .cmaes import check_new_run
from .gradient_search import AllEvaluationsFailedError, check_gradient_memory, maximize_with_budget
from .ratios import improvement, over_baseline

__all__ = ["optimize_open_loop"]


def optimize_open_loop(out: str, env_id: str = BASE_ID,
                       env_kwargs: dict | None = None, intervals: int = 64, budget: int = 20,
                       seed: int = 0, initial: str = "wave", device: str = "cpu",
                       progress: bool = True, dtype: str = "float64",
                       checkpoint: bool = False) -> dict:
    """L-BFGS-B over the ``intervals`` x n actions of one episode (reset with ``seed``), from
    the paper's wave (``initial="wave"``), zero, or the actions of the open-loop drive of a
    ``best.json`` of ``optimize cmaes/gradient`` (``initial`` its path), at most ``budget``
    evaluations (episode + gradient), the gradients taken on a torch env on ``device`` in
    ``dtype`` (the best actions confirmed on the numpy env); ``checkpoint``: with the memory
    of one control interval (``micropump_env.adjoint``); without it the graph of the whole
    episode, whose estimated memory is checked first (``MeshTooLargeError`` naming
    ``checkpoint=``; ``intervals`` at most ``gradient_search.MAX_INTERVALS``). Returns the
    summary (``return``, ``baseline_return`` (the paper's wave), ``over_baseline`` = return /
    baseline_return where the baseline is positive, else None, ``improvement_over_abs_baseline``
    = (return - baseline_return) / |baseline_return|, ``initial_return``, evaluations, wall
    time)."""
    import gymnasium as gym
    import torch

    import micropump_env  # noqa: F401

    if isinstance(budget, bool) or int(budget) != budget or budget < 2:
        raise ValueError(f"budget={budget!r}: must be an integer >= 2 (evaluations)")
    if isinstance(intervals, bool) or int(intervals) != intervals or intervals < 1:
        raise ValueError(f"intervals={intervals!r}: must be an integer >= 1 (control "
                         "intervals)")
    if initial not in ("wave", "zero") and not str(initial).endswith(".json"):
        raise ValueError(f"initial={initial!r}: must be 'wave', 'zero' or a best.json")
    check_new_run(out)
    env_kwargs = dict(env_kwargs or {})
    numpy_env = gym.make(env_id, max_episode_steps=None, **env_kwargs)
    n = numpy_env.action_space.shape[0]
    # before any episode (the wave's below is `intervals` long too): the graph's memory
    check_gradient_memory(numpy_env.unwrapped.control, intervals, checkpoint, budget,
                          intervals * n, what=f"open-loop control of intervals={intervals}",
                          lower="intervals")
    wave = rollout(numpy_env, SinusoidalWave(numpy_env), intervals, seed=seed)["return"]
    policy = SinusoidalWave(numpy_env)
    wave_actions = np.stack([policy(None) for _ in range(intervals)]).astype(float)
    env = gym.make(env_id, backend="torch", device=device, dtype=dtype,
                   **env_kwargs).unwrapped
    n = env.action_space.shape[0]
    if initial == "wave":
        x0 = wave_actions.ravel()
    elif initial == "zero":
        x0 = np.zeros(intervals * n)
    else:  # a searched drive, played at each interval's mid-phase as OpenLoopPolicy does
        from .cmaes import load_drive
        from .waveforms import OpenLoopPolicy

        drive, x = load_drive(initial, env_id, env_kwargs, option="initial")
        play = OpenLoopPolicy(numpy_env, drive, x)
        x0 = np.stack([play() for _ in range(intervals)]).astype(float).ravel()
    os.makedirs(out, exist_ok=True)

    def value_and_grad(x):
        env.reset(seed=seed)
        ret, g, record = episode_return_and_gradient(
            env.control, lambda A, k: A[k], torch.tensor(x.reshape(intervals, 1, n)),
            intervals, checkpoint=checkpoint)
        return ret, g.ravel(), {"ok": record.get("ok", True), "reason": record.get("reason")}

    runs, message, wall = maximize_with_budget(value_and_grad, x0, [(-1.0, 1.0)] * x0.size,
                                               budget, "open-loop evaluations", progress)
    log = [{"return": r["value"], "grad_norm": r["grad_norm"], "wall_s": r["wall_s"],
            "ok": r.get("ok", True), "reason": r.get("reason"), "x": r["x"]} for r in runs]
    good = [r for r in log if np.isfinite(r["return"])]
    # written before the check: a run whose evaluations all failed keeps why (no NaN in JSON)
    write_atomic(os.path.join(out, "log.json"), json.dumps(
        [{k: None if isinstance(v, float) and not np.isfinite(v) else v
          for k, v in r.items() if k != "x"} for r in log], indent=1).encode())
    if not good:
        raise AllEvaluationsFailedError(
            f"open-loop control: every one of the {len(log)} evaluations failed "
            f"({log[0].get('reason', 'no reason recorded')}); the log is in "
            f"{os.path.join(out, 'log.json')}")
    best = max(good, key=lambda r: r["return"])
    actions = np.asarray(best["x"]).reshape(intervals, n)
    # confirmed on the numpy env: the same episode played with the best actions
    numpy_env.reset(seed=seed)
    confirmed = sum(numpy_env.step(a.astype(np.float32))[1] for a in actions)
    numpy_env.close()
    summary = {"return": float(confirmed), "return_torch": best["return"],
               "initial_return": log[0]["return"],
               "baseline_return": float(wave), "over_baseline": over_baseline(confirmed, wave),
               "improvement_over_abs_baseline": improvement(confirmed, wave),
               "evaluations": len(log), "wall_s": wall, "intervals": int(intervals),
               "parameters": int(actions.size), "seed": int(seed), "initial": str(initial),
               "env": env_id, "env_kwargs": env_kwargs, "message": message,
               "provenance": run_provenance(env_id, env_kwargs)}
    write_atomic(os.path.join(out, "actions.json"),
                 json.dumps({**summary, "actions": actions.tolist()}, indent=1).encode())
    summary["figure"] = _figure(os.path.join(out, "actions.png"), actions, wave_actions,
                                env.control_interval / env.period, summary)
    return summary


def _figure(path: str, actions: np.ndarray, wave: np.ndarray, dt_over_T: float,
            summary: dict) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T, n = actions.shape
    t = (np.arange(T) + 0.5) * dt_over_T
    fig, axes = plt.subplots(n, 1, figsize=(7.0, 1.1 * n + 0.8), sharex=True)
    for i, ax in enumerate(np.atleast_1d(axes)):
        ax.step(t, actions[:, i], where="mid", label="open loop (L-BFGS-B)")
        ax.plot(t, wave[:, i], ":", color="gray", label="the paper's wave")
        ax.set_ylim(-1.1, 1.1)
        ax.set_ylabel(f"F2,{i + 1}", fontsize=8)
        ax.tick_params(labelsize=7)
    np.atleast_1d(axes)[0].legend(fontsize=7, ncol=2, loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("t / T")
    gain = summary["improvement_over_abs_baseline"]
    against = ("" if gain is None else  # the gain in units of |the baseline|: any sign
               f" against the paper's wave's {summary['baseline_return']:.3f}: "
               f"{gain:+.0%} of its magnitude")
    fig.suptitle(f"return {summary['return']:.3f}{against}, {summary['evaluations']} "
                 "evaluations", fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=130)
    plt.close(fig)
    return path

"""Agents over the micropump environments: the paper's baseline drives (``baselines``), Fourier
and travelling-wave drive waveforms (``waveforms``), evaluators (serial, process pool, Dask,
batched; ``evaluators``), CMA-ES (``cmaes``) and the drive search (``drive_search``), parameter
sweeps (``sweep``), stable-baselines3 training (``rl``) over the batched vector envs
(``vec_env``), residual policies over an open-loop drive (``residual``) and Ray RLlib training
(``rllib``); the RL modules need the ``rl`` (and for ``rllib`` the ``ray``) extra and are not
imported here."""

from .baselines import COUNTER_ROTATION, CounterRotation, SinusoidalWave, baseline_policy, rollout
from .cmaes import RESTART_MODES, CheckpointError, CMAESRun
from .drive_search import search_drive
from .evaluators import (
    EVALUATORS,
    BatchedEvaluator,
    DriveObjective,
    check_env_id,
    env_ids,
    make_evaluator,
)
from .sweep import parse_grid, run_sweep
from .waveforms import SPACES, FourierDrive, OpenLoopPolicy, WaveDrive

__all__ = ["COUNTER_ROTATION", "EVALUATORS", "RESTART_MODES", "SPACES", "BatchedEvaluator",
           "CMAESRun", "CheckpointError", "CounterRotation", "DriveObjective", "FourierDrive",
           "OpenLoopPolicy", "SinusoidalWave", "WaveDrive", "baseline_policy", "check_env_id",
           "env_ids", "make_evaluator", "parse_grid", "rollout", "run_sweep", "search_drive"]

"""What a run records of the code and the environment it ran on (``run_provenance``): the
package version, the git commit of the checkout it was imported from (None for an installed
wheel), whether that checkout's code had uncommitted changes, and the environment's spec with
the run's arguments (Gymnasium's ``EnvSpec.to_json``), so that a result can be traced to the
dynamics that made it (the version history of every id: ``micropump_env.registration``).

Every run folder's record carries it under ``PROVENANCE_KEY``: the meta.json of the trainings
(SB3, RLlib, APG), the best.json of the searches (CMA-ES, gradient, open loop) and the
evaluation records of the leaderboard. Records written before it lack the key and load as
before.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import subprocess

import gymnasium as gym

from .registration import register_envs

PACKAGE_VERSION = "0.2.0"  # micropump_env.__version__ (pyproject.toml's version)
PROVENANCE_KEY = "provenance"
PACKAGE = "micropump-env"
GIT_TIMEOUT_S = 10.0  # a git call that takes longer is given up (commit None)
CODE_FOLDERS = ("solvers", "micropump_env", "agents")  # what "dirty" looks at


def _checkout() -> str | None:
    """The root of the git checkout the package was imported from (the folder holding both
    this package and a ``.git``), or None: an installed wheel sits in site-packages, and a
    checkout further up (a virtual environment inside a repository) is not the package's."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return root if os.path.exists(os.path.join(root, ".git")) else None


def _git(root: str, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", root, *args], capture_output=True, text=True,
                             timeout=GIT_TIMEOUT_S, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def code_version() -> dict:
    """{"package", "version", "commit", "dirty"}: the package's version, the commit of its
    checkout (None outside one, or without git) and whether tracked files of its code
    (``CODE_FOLDERS``) differ from that commit (None where unknown)."""
    root = _checkout()
    commit = _git(root, "rev-parse", "HEAD") if root else None
    dirty = None
    if commit:
        status = _git(root, "status", "--porcelain", "--untracked-files=no", "--",
                      *CODE_FOLDERS)
        dirty = None if status is None else bool(status)
    return {"package": PACKAGE, "version": PACKAGE_VERSION, "commit": commit or None,
            "dirty": dirty}


def env_spec_record(env_id: str, env_kwargs: dict | None = None) -> dict:
    """The registered spec of ``env_id`` with ``env_kwargs`` over its default kwargs, as
    ``EnvSpec.to_json`` writes it (id, entry points, max_episode_steps, kwargs, ...), parsed;
    ValueError for an id that is not registered."""
    register_envs()
    try:
        spec = gym.spec(env_id)
    except gym.error.Error as exc:
        raise ValueError(f"env_id={env_id!r}: not a registered environment ({exc})") from None
    kwargs = {**copy.deepcopy(spec.kwargs), **copy.deepcopy(env_kwargs or {})}
    spec = dataclasses.replace(spec, kwargs=kwargs)
    try:
        return json.loads(spec.to_json())
    except (TypeError, ValueError, gym.error.Error):  # arguments JSON cannot hold
        return {"id": spec.id, "entry_point": str(spec.entry_point),
                "max_episode_steps": spec.max_episode_steps,
                "kwargs": json.loads(json.dumps(kwargs, default=repr))}


def run_provenance(env_id: str | None = None, env_kwargs: dict | None = None) -> dict:
    """What a run records of where it came from: ``code_version()`` and, with ``env_id``,
    the environment's spec with the run's arguments (``env_spec``, ``env_spec_record``; for
    an id that is not registered only the id and the arguments, with ``registered`` false:
    a record never stops the run that writes it)."""
    out = code_version()
    if env_id is not None:
        try:
            out["env_spec"] = env_spec_record(env_id, env_kwargs)
        except ValueError:
            out["env_spec"] = {"id": str(env_id), "registered": False,
                               "kwargs": json.loads(json.dumps(env_kwargs or {}, default=repr))}
    return out


__all__ = ["CODE_FOLDERS", "PACKAGE", "PACKAGE_VERSION", "PROVENANCE_KEY", "code_version",
           "env_spec_record", "run_provenance"]

#!/usr/bin/env python3
"""Keep in the results store what scoring a stable-baselines3 run needs: its ``model.zip``
becomes the archive of the acting weights (``agents.policy_files.acting_archive``: the
policy's construction record and, of an actor-critic policy such as SAC's, the actor's
weights; no optimizer states, no critics), the run's record says so, and the full training
save stays on this disk, outside git, as the run's checkpoint.

For each finished SB3 run folder given (default: those under results/runs/ and results/rl/):

1. ``model.zip`` is checked against the SHA-256 its meta.json ``saved.files`` lists;
2. the full save is kept for a resume here: copied to ``checkpoints/ALGO_N_steps.zip`` with
   the statistics (``ALGO_vecnormalize_N_steps.pkl`` and ``.json``) and the save record
   ``ALGO_N_steps.json`` that a training's checkpoints have (checkpoints/ is git-ignored),
   or, where the training checkpointed its last step itself, beside that checkpoint as
   ``ALGO_final_N_steps.zip``;
3. the acting archive is built, and loaded beside the full one (both as data,
   ``agents.policy_files.load_policy``): their deterministic actions on 256 random
   observations must be equal bit for bit, or the folder is left as it was;
4. ``model.zip`` is replaced by it and meta.json ``saved`` records its SHA-256 and
   ``acting_only`` (the full archive's SHA-256 and the entries left out), which a resume
   reads as "evaluates, does not resume" (``agents.rl``). Every file is written atomically.

Each folder is slimmed under its lock (``solvers.io.exclusive_folder``, the one a training
holds): a folder in use is skipped. A folder already slimmed, a run still under way
(steps_done below its steps) and a folder of another kind (RLlib, APG, a callable) are left
as they are, so it can be run again; a slim cut between replacing model.zip and writing
meta.json is finished by the rerun (where the kept full save is the recorded model and
model.zip its acting archive).
Only for the project's own folders: the copies it keeps are its own training state.

    python results/slim_models.py               # the project's SB3 run folders
    python results/slim_models.py FOLDER...     # these folders
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_ROOTS = ("results/runs", "results/rl")
BY = "results/slim_models.py"
N_CHECK_OBS = 256  # random observations the two archives' actions are compared on
CHECK_SEED = 0


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _read(path: Path) -> bytes:
    """A regular file of plausible size (not a link to a device: ``read_checked``)."""
    from agents.policy_files import MAX_POLICY_FILE_BYTES, read_checked

    return read_checked(str(path), MAX_POLICY_FILE_BYTES)


def _meta(folder: Path) -> dict | None:
    """meta.json of a finished SB3 run folder with a model.zip, else None."""
    path = folder / "meta.json"
    if not path.is_file() or not (folder / "model.zip").is_file():
        return None
    from agents.policy_files import read_json_checked

    meta = read_json_checked(str(path))
    if not isinstance(meta, dict):
        return None
    if meta.get("backend", "sb3") != "sb3" or "algo" not in meta:
        return None
    if int(meta.get("steps_done", 0)) < int(meta.get("steps", 1)):
        return None
    return meta


def _spaces(meta: dict):
    """The observation and action spaces of the run's environment: a micropump id only (an
    id "module:Env" would make gym.make import the module), read under its current id."""
    import gymnasium as gym

    from agents.evaluators import check_env_id, current_id

    env_id = meta.get("env_id")
    if not isinstance(env_id, str):
        raise ValueError(f"meta.json env_id {env_id!r}: not an environment of micropump_env")
    try:
        check_env_id(env_id)
    except ValueError as exc:
        raise ValueError(f"meta.json: {exc} (not an environment of micropump_env)") from None
    env = gym.make(current_id(env_id), **(meta.get("env_kwargs") or {}))
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _same_actions(full: bytes, slim: bytes, meta: dict, name: str) -> None:
    """ValueError unless the two archives act alike, bit for bit."""
    import numpy as np

    from agents.policy_files import load_policy

    obs_space, act_space = _spaces(meta)
    policy = (meta.get("hyperparams") or {}).get("policy")
    a, b = (load_policy(x, name, meta["algo"], obs_space, act_space, policy)
            for x in (full, slim))
    obs = np.random.default_rng(CHECK_SEED).normal(
        size=(N_CHECK_OBS, *obs_space.shape)).astype(np.float32)
    if not np.array_equal(a.predict(obs, deterministic=True)[0],
                          b.predict(obs, deterministic=True)[0]):
        raise ValueError(f"{name}: the acting archive does not act as the full one")


def _kept_path(folder: Path, meta: dict, final: bool = False) -> Path:
    algo, n = meta["algo"], int(meta["steps_done"])
    return folder / "checkpoints" / (f"{algo}_final_{n}_steps.zip" if final
                                     else f"{algo}_{n}_steps.zip")


def _keep_full_save(folder: Path, meta: dict, full: bytes) -> Path:
    """Keep the full save ``full`` (model.zip's bytes, as checked) on this disk, in
    checkpoints/ (git-ignored): as a training's checkpoint of its steps (``ALGO_N_steps.zip``
    with its statistics and record), which a resume continues from, unless the training left
    one of those steps itself (a run that checkpointed at its last step), which is kept as it
    is and the full final save goes beside it as ``ALGO_final_N_steps.zip``. Returns the
    full archive's path there."""
    from solvers.io import write_atomic, write_json_atomic

    algo, n = meta["algo"], int(meta["steps_done"])
    (folder / "checkpoints").mkdir(exist_ok=True)
    model = _kept_path(folder, meta)
    if model.exists() and _sha(_read(model)) != _sha(full):  # the training's own
        final = _kept_path(folder, meta, final=True)
        write_atomic(str(final), full)
        return final
    pairs = []
    for ext in ("pkl", "json"):
        src = folder / f"vecnormalize.{ext}"
        if src.is_file():
            pairs.append((_read(src), model.parent / f"{algo}_vecnormalize_{n}_steps.{ext}"))
    for data, dst in pairs:
        if dst.exists() and _sha(_read(dst)) != _sha(data):
            raise ValueError(f"{dst}: statistics of {n} steps that are not the run's final "
                             "ones, with no checkpoint of those steps: left as it is")
    files = {}
    for data, dst in [(full, model), *pairs]:
        if not (dst.is_file() and _sha(_read(dst)) == _sha(data)):
            write_atomic(str(dst), data)
        files[dst.name] = _sha(data)
    write_json_atomic(str(model.with_suffix(".json")),
                      {"run_id": meta.get("run_id"), "steps": n, "files": files,
                       "recorded_by": BY})
    return model


def _record(folder: Path, meta: dict, full_sha: str, slim_bytes: bytes, dropped: list,
            kept: Path) -> None:
    """meta.json ``saved`` of the acting archive: its SHA-256 and ``acting_only``."""
    from solvers.io import write_json_atomic

    saved = meta["saved"]
    saved["files"] = {**saved["files"], "model.zip": _sha(slim_bytes)}
    saved["acting_only"] = {"full_sha256": full_sha, "left_out": dropped,
                            "full_save": str(kept.relative_to(folder)), "by": BY}
    write_json_atomic(str(folder / "meta.json"), meta)


def _finish_cut(folder: Path, meta: dict, held: bytes, full_sha: str) -> str | None:
    """A slim cut between its two writes (model.zip replaced, meta.json not yet): where the
    kept full save is the recorded model and ``held`` is its acting archive, write the record
    and say so; else None."""
    from agents.policy_files import acting_archive

    for final in (False, True):
        kept = _kept_path(folder, meta, final)
        if kept.is_file() and _sha(full := _read(kept)) == full_sha:
            slim_bytes, dropped = acting_archive(full, str(kept))
            if slim_bytes == held:
                _record(folder, meta, full_sha, slim_bytes, dropped, kept)
                return "finished (a slim cut before its record was written)"
    return None


def _slim_held(folder: Path) -> str:
    from agents.policy_files import acting_archive
    from solvers.io import write_atomic

    meta = _meta(folder)
    if meta is None:
        return "skipped (not a finished SB3 run folder)"
    saved = meta.get("saved")
    files = saved.get("files") if isinstance(saved, dict) else None
    if not isinstance(files, dict) or "model.zip" not in files:
        return "skipped (meta.json lists no SHA-256 of model.zip)"
    if saved.get("acting_only"):
        return "already slimmed"
    full = _read(folder / "model.zip")
    if _sha(full) != files["model.zip"]:
        done = _finish_cut(folder, meta, full, files["model.zip"])
        if done:
            return done
        raise ValueError(f"{folder}/model.zip: not the file its meta.json records")
    slim_bytes, dropped = acting_archive(full, str(folder / "model.zip"))
    _same_actions(full, slim_bytes, meta, str(folder / "model.zip"))
    kept = _keep_full_save(folder, meta, full)
    # the archive first, then its record: a cut between the two is finished by a rerun
    write_atomic(str(folder / "model.zip"), slim_bytes)
    _record(folder, meta, files["model.zip"], slim_bytes, dropped, kept)
    return f"{len(full):,} -> {len(slim_bytes):,} bytes (left out: {', '.join(dropped)})"


def slim(folder: Path) -> str:
    """Slim one folder (the module's steps) under its lock (``solvers.io.exclusive_folder``,
    the lock a training holds: a folder in use is skipped); returns what was done, in
    words."""
    from solvers.io import FolderLockedError, exclusive_folder

    if not (folder / "meta.json").is_file():
        return "skipped (not a finished SB3 run folder)"
    try:
        with exclusive_folder(str(folder)):
            return _slim_held(folder)
    except FolderLockedError:
        return "skipped (in use: a training holds its lock)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description="Slim finished SB3 run folders: model.zip becomes its acting archive (the "
                    "weights that act, the same actions bit for bit), the full save kept in "
                    "the folder's checkpoints/.",
        epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="*", help="SB3 run folders (default: the project's)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    folders = [Path(f) for f in args.folders] or sorted(
        p for r in DEFAULT_ROOTS for p in (ROOT / r).iterdir() if p.is_dir())
    failed = 0
    for folder in folders:
        try:
            print(f"{folder}: {slim(folder)}")
        except (OSError, ValueError) as exc:
            print(f"{folder}: refused ({exc})", file=sys.stderr)
            failed += 1
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

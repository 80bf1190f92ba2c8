#!/usr/bin/env python3
"""Give stable-baselines3 run folders written before statistics were saved as data what
``micropump evaluate`` and ``micropump leaderboard`` now load (agents/policy_files.py):

- ``vecnormalize.json`` beside ``vecnormalize.pkl`` (and ``ALGO_vecnormalize_N_steps.json``
  beside each checkpoint's pickle), the same numbers as data;
- their SHA-256, and that of ``model.zip`` if the run had no record yet, in meta.json's
  ``saved.files`` (a checkpoint's in its record ``ALGO_N_steps.json``);
- ``best/best_model.json``, the record of ``best/best_model.zip`` (whose statistics are the
  training folder's: the evaluation callback kept none of its own then).

It UNPICKLES each ``vecnormalize.pkl``: run it only on folders you trained yourself (the
project's own results/ and tests/fixtures/), never on a folder you were sent. A pickle whose
hash differs from the one its run recorded is refused. Every file is written atomically;
a folder already converted is left as it is (run it again: nothing changes).

    python results/convert_statistics.py              # the project's SB3 folders
    python results/convert_statistics.py FOLDER...    # these folders

The project's folders: the finished SB3 runs under results/runs/, results/rl/ and
tests/fixtures/rl/ (a run still under way, steps_done below its steps, is skipped: its next
save writes its statistics itself).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_ROOTS = ("results/runs", "results/rl", "tests/fixtures/rl")
BY = "results/convert_statistics.py"


def _is_sb3(folder: Path) -> dict | None:
    meta = folder / "meta.json"
    if not meta.is_file() or not (folder / "vecnormalize.pkl").is_file():
        return None
    m = json.loads(meta.read_text())
    return m if m.get("backend", "sb3") == "sb3" else None


def _statistics(pkl: Path, expected: str | None, write_statistics, sha256_file) -> Path:
    """Write the data-format statistics of ``pkl`` beside it (unpickled: our own file)."""
    from agents.policy_files import statistics_path

    if expected is not None and sha256_file(str(pkl)) != expected:
        raise ValueError(f"{pkl}: not the vecnormalize.pkl its run recorded (SHA-256 differs)")
    out = Path(statistics_path(str(pkl)))
    with open(pkl, "rb") as f:
        venv = pickle.load(f)  # trusted: only the project's own folders are converted
    write_statistics(venv, str(out))
    return out


def convert(folder: Path) -> list[str]:
    """Convert one SB3 run folder; returns the files written (relative to it)."""
    from agents.policy_files import save_record_path, write_statistics
    from solvers.io import sha256_file, write_json_atomic

    meta = _is_sb3(folder)
    if meta is None:
        raise ValueError(f"{folder}: not a stable-baselines3 run folder (meta.json, "
                         "vecnormalize.pkl)")
    written = []
    saved = meta.get("saved")
    files = dict(saved["files"]) if isinstance(saved, dict) else {}
    stats = _statistics(folder / "vecnormalize.pkl", files.get("vecnormalize.pkl"),
                        write_statistics, sha256_file)
    written.append(stats.name)
    new = {"vecnormalize.json": sha256_file(str(stats))}
    if not isinstance(saved, dict):  # a run from before save records: record its save now
        new = {"model.zip": sha256_file(str(folder / "model.zip")),
               "vecnormalize.pkl": sha256_file(str(folder / "vecnormalize.pkl")), **new}
        saved = {"run_id": meta.get("run_id"),
                 "steps": int(meta.get("steps_done", meta.get("steps", 0))), "files": {},
                 "recorded_by": BY}
    if any(files.get(k) != v for k, v in new.items()):
        meta["saved"] = {**saved, "files": {**files, **new}}
        write_json_atomic(str(folder / "meta.json"), meta)
        written.append("meta.json")
    ck = folder / "checkpoints"
    for pkl in sorted(ck.glob("*_vecnormalize_*_steps.pkl")) if ck.is_dir() else []:
        m = re.fullmatch(r"(.+)_vecnormalize_(\d+)_steps\.pkl", pkl.name)
        record_path = Path(save_record_path(str(ck / f"{m.group(1)}_{m.group(2)}_steps.zip")))
        if not record_path.is_file():
            continue  # a save cut short: nothing to vouch for
        record = json.loads(record_path.read_text())
        out = _statistics(pkl, record["files"].get(pkl.name), write_statistics, sha256_file)
        digest = sha256_file(str(out))
        written.append(f"checkpoints/{out.name}")
        if record["files"].get(out.name) != digest:
            record["files"][out.name] = digest
            write_json_atomic(str(record_path), record)
            written.append(f"checkpoints/{record_path.name}")
    best = folder / "best" / "best_model.zip"
    record_path = Path(save_record_path(str(best)))
    if best.is_file() and not record_path.exists():
        write_json_atomic(str(record_path), {
            "run_id": meta.get("run_id"), "files": {best.name: sha256_file(str(best))},
            "recorded_by": BY})
        written.append("best/best_model.json")
    return written


def project_folders() -> list[Path]:
    """The finished SB3 run folders of the project (``DEFAULT_ROOTS``)."""
    out = []
    for root in DEFAULT_ROOTS:
        for folder in sorted((ROOT / root).iterdir()):
            meta = _is_sb3(folder) if folder.is_dir() else None
            if meta is None:
                continue
            done, target = meta.get("steps_done"), meta.get("steps")
            if done is not None and target is not None and int(done) < int(target):
                print(f"skipped {folder.relative_to(ROOT)}: under way ({done} of {target} "
                      "steps)")
                continue
            out.append(folder)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="*", help="SB3 run folders (default: the project's)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    folders = [Path(f) for f in args.folders] or project_folders()
    for folder in folders:
        try:
            written = convert(folder)
        except (OSError, ValueError, KeyError) as exc:
            print(f"{folder}: {exc}", file=sys.stderr)
            return 2
        print(f"{os.path.relpath(folder)}: {', '.join(written)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

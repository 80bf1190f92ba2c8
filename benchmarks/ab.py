"""A/B timing of two checkouts in one run: a benchmark script of this folder run alternately
from the checkout ``--before`` (e.g. a ``git worktree`` of the commit before a change) and from
this one, ``--rounds`` times each, so that both see the same machine load; prints JSON with
every round's result per side and, for each numeric leaf, the medians and the ratio
after / before.

    git worktree add /tmp/before HEAD~1
    python benchmarks/ab.py --before /tmp/before --rounds 3 -- vector_env.py --batches 1 32
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np
from _common import emit, machine

HERE = os.path.dirname(os.path.abspath(__file__))


def run_side(root: str, script: str, args: list[str], script_root: str | None = None) -> dict:
    """The JSON a benchmark script prints, run with ``root`` first on the import path (the
    script itself from ``script_root``'s benchmarks/, default ``root``'s)."""
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    path = os.path.join(script_root or root, "benchmarks", script)
    out = subprocess.run([sys.executable, path, *args],
                         cwd=root, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out[out.index("{"):])


def leaves(obj, prefix: str = "") -> dict[str, float]:
    """Every numeric leaf of a JSON object, by its dotted path."""
    if isinstance(obj, dict):
        return {k: v for key, val in obj.items() for k, v in leaves(val, f"{prefix}{key}.")
                .items()}
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        return {prefix[:-1]: float(obj)}
    return {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="the other checkout's root folder")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--same-script", action="store_true",
                    help="run this checkout's copy of the script on both sides (for a script "
                         "the older checkout lacks; it must use interfaces both have)")
    ap.add_argument("--out", help="also write the JSON here")
    ap.add_argument("script", help="a benchmark script of benchmarks/, e.g. vector_env.py")
    ap.add_argument("args", nargs=argparse.REMAINDER, help="its arguments (after --)")
    a = ap.parse_args()
    args = [x for x in a.args if x != "--"]
    after_root = os.path.dirname(HERE)
    runs: dict = {"before": [], "after": []}
    for _ in range(a.rounds):
        runs["before"].append(run_side(os.path.abspath(a.before), a.script, args,
                                       after_root if a.same_script else None))
        runs["after"].append(run_side(after_root, a.script, args))
    med = {side: {k: float(np.median([leaves(r)[k] for r in rs if k in leaves(r)]))
                  for k in leaves(rs[0])} for side, rs in runs.items()}
    ratio = {k: med["after"][k] / med["before"][k] for k in med["after"]
             if k in med["before"] and med["before"][k]}
    emit({"machine": machine(), "script": a.script, "args": args, "rounds": a.rounds,
          "before": os.path.abspath(a.before), "median": med, "ratio_after_over_before": ratio,
          "runs": runs}, a.out)


if __name__ == "__main__":
    main()

"""Confirm a CMA-ES drive found on the reduced preset at the "paper" preset: the ratio of its net
flux to the seed baseline's on both presets.

    python examples/confirm_paper.py docs/cmaes_peristaltic_K1 [--K 1] [--periods 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from agents.evaluators import DriveObjective  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="folder of a `micropump optimize cmaes` run")
    ap.add_argument("--K", type=int, default=1)
    ap.add_argument("--periods", type=int, default=3)
    args = ap.parse_args()
    best = json.load(open(os.path.join(args.run, "best.json")))["best_x"]
    out = {}
    for preset in ("reduced", "paper"):
        obj = DriveObjective("PeristalticPump-v0", {"preset": preset}, K=args.K,
                             periods=args.periods)
        b = obj(obj.drive().baseline())["Q_over_a3omega"]
        q = obj(best)["Q_over_a3omega"]
        out[preset] = {"best_Q_over_a3omega": q, "baseline_Q_over_a3omega": b,
                       "best_over_baseline": q / b}
    print(json.dumps(out, indent=2))
    path = os.path.join(args.run, "paper_confirmation.json")
    with open(path + ".tmp", "w") as f:
        json.dump(out, f, indent=1)
    os.replace(path + ".tmp", path)


if __name__ == "__main__":
    main()

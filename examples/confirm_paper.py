"""Confirm a CMA-ES drive found on the reduced preset at the "paper" preset: the ratio of its net
flux to the paper baseline's on both presets (either pump: the env comes from the run).

    python examples/confirm_paper.py results/cmaes/wave-K3_caseII_400ev [--periods 3] [--out DIR]

K and the search space come from the run's checkpoint (``--K``/``--space`` override them).
Writes ``paper_confirmation.json`` into ``--out`` (default: the run folder).
"""

from __future__ import annotations

import argparse
import json
import os

from agents.cmaes import load_checkpoint
from agents.evaluators import DriveObjective
from agents.waveforms import SPACES
from solvers.io import write_json_atomic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="folder of a `micropump optimize cmaes` run")
    ap.add_argument("--K", type=int, help="harmonics (default: the run's)")
    ap.add_argument("--space", choices=list(SPACES), help="default: the run's")
    ap.add_argument("--periods", type=int, default=3)
    ap.add_argument("--out", metavar="DIR",
                    help="folder for paper_confirmation.json (default: the run folder)")
    args = ap.parse_args()
    with open(os.path.join(args.run, "best.json")) as f:
        saved = json.load(f)
    best = saved.get("reported_x", saved["best_x"])  # the drive the run reported
    cfg = load_checkpoint(os.path.join(args.run, "checkpoint.pkl"))["config"]
    K = args.K or int(cfg.get("K", 1))
    space = args.space or cfg.get("space", "fourier")
    env_id = cfg.get("env", "PeristalticPump-v1")
    out = {"env": env_id}
    for preset in ("reduced", "paper"):
        obj = DriveObjective(env_id, {"preset": preset}, K=K,
                             periods=args.periods, space=space)
        b = obj(obj.baseline())
        q = obj(best)
        out[preset] = {"best_Q_over_a3omega": q["Q_over_a3omega"],
                       "baseline_Q_over_a3omega": b["Q_over_a3omega"],
                       "best_over_baseline": q["Q_over_a3omega"] / b["Q_over_a3omega"],
                       "mean_power_over_baseline": q["mean_power"] / b["mean_power"]}
    print(json.dumps(out, indent=2))
    path = os.path.join(args.out or args.run, "paper_confirmation.json")
    write_json_atomic(path, out)


if __name__ == "__main__":
    main()

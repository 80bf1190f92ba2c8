"""Case I (omega a^2 / nu = 28) over many periods: the per-period flux, the particles' amplitude
and how far they reach into the walls. Case I is not time-periodic after a few periods the
way cases II-V are; this shows by how much its Table 2 value depends on the window.

    python examples/case_I_long.py [--preset paper] [--periods 12] [--P P]
                                   [--out out/case_I_long_paper.json]

The shipped runs are in results/studies/ (their commands: results/manifest.json).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from micropump_env.pumps import PeristalticConfig, PeristalticPump
from solvers.io import write_json_atomic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper", choices=["reduced", "paper"])
    ap.add_argument("--periods", type=int, default=12)
    ap.add_argument("--P", type=float, help="drive amplitude (default: calibrated)")
    ap.add_argument("--contact-force", type=float,
                    help="wall/particle contact force F_c (default 6 pi mu a * 10 A omega)")
    ap.add_argument("--out", metavar="FILE.json",
                    help="the JSON file to write (default: out/case_I_long_<preset>.json)")
    args = ap.parse_args()
    args.out = args.out or os.path.join("out", f"case_I_long_{args.preset}.json")
    t0 = time.perf_counter()
    pump = PeristalticPump(PeristalticConfig(case="I", preset=args.preset, P=args.P,
                                             contact_force=args.contact_force))
    cfg = pump.cfg
    n = cfg.steps_per_period
    pos = pump.run_recording(args.periods)
    y = pos[:, :, 1].reshape(args.periods, n, -1)
    amp = (y.max(axis=1) - y.min(axis=1)) / 2  # (periods, particles)
    Q = np.asarray(pump.Q_hist).reshape(args.periods, n).mean(axis=1) / (cfg.a**3 * cfg.omega)
    # how far a centre comes to a side wall (x2 = +-W2/2), against the radius
    overlap = np.maximum(cfg.a - (cfg.W2 / 2 - np.abs(y)).min(axis=1), 0.0)
    out = {"preset": args.preset, "P": pump.P, "contact_force": cfg.contact_force,
           "steps_per_period": n,
           "Q_over_a3omega_per_period": Q.tolist(),
           "mean_amplitude_per_period": amp.mean(axis=1).tolist(),
           "amplitude_last_period_per_particle": amp[-1].tolist(),
           "max_wall_overlap_per_period_um": overlap.max(axis=1).tolist(),
           "mean_Q_periods_2_4": float(Q[1:4].mean()),
           "mean_Q_after_period_4": float(Q[4:].mean()) if args.periods > 4 else None,
           "std_Q_after_period_4": float(Q[4:].std(ddof=1)) if args.periods > 5 else None,
           "paper": 0.38, "seconds": time.perf_counter() - t0}
    print(json.dumps(out, indent=1))
    write_json_atomic(args.out, out)


if __name__ == "__main__":
    main()

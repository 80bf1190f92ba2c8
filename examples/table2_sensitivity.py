"""What the peristaltic pump's Table 2 flux depends on: the transverse amplitude A (P
re-calibrated for each), holding the particles' rotation (the paper's eq. 9), the fundamental
harmonic of the motion against its half peak-to-peak excursion, and (``--mesh``) the mesh.

    python examples/table2_sensitivity.py [--cases II III V] [--amplitudes 0.75 1.0 1.2 1.35 1.5]
                                          [--mesh] [--out out/table2_sensitivity.json]

Every run: reduced preset unless stated, trap hold, 3 periods, Q/(a^3 omega) averaged over the
last 2. Rows are appended as they finish (atomically), and rows already in the file are kept.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from micropump_env.pumps import PAPER_TABLE2, PeristalticConfig, PeristalticPump
from solvers.io import write_json_atomic


def run(**kw) -> dict:
    t0 = time.perf_counter()
    pump = PeristalticPump(PeristalticConfig(**kw))
    pos = pump.run_recording(3)
    n = pump.cfg.steps_per_period
    y = pos[-n:, :, 1]
    phase = pump.cfg.omega * np.asarray(pump.t_hist[-n:])
    fundamental = 2 * np.hypot(np.mean(y * np.cos(phase)[:, None], axis=0),
                               np.mean(y * np.sin(phase)[:, None], axis=0))
    return {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in kw.items()},
            "Q_over_a3omega": pump.Q_over_a3omega(2), "P": pump.P,
            "amplitude_half_peak_to_peak": pump.amplitude(1),
            "amplitude_fundamental": float(fundamental.mean()),
            "paper": PAPER_TABLE2[kw["case"]], "seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["II", "III", "V"])
    ap.add_argument("--amplitudes", type=float, nargs="+", default=[0.75, 1.0, 1.2, 1.35, 1.5])
    ap.add_argument("--mesh", action="store_true", help="also refine the mesh (case V, minutes)")
    ap.add_argument("--out", default=os.path.join("out", "table2_sensitivity.json"),
                    metavar="FILE.json",
                    help="the JSON file (rows already in it are kept; default: "
                         "out/table2_sensitivity.json)")
    args = ap.parse_args()
    rows = json.loads(Path(args.out).read_text()) if os.path.exists(args.out) else []
    done = {json.dumps({k: r.get(k) for k in ("case", "A", "hold_rotation", "elements", "N")})
            for r in rows}
    todo = [dict(case=c, A=A) for c in args.cases for A in args.amplitudes]
    todo += [dict(case=c, A=1.5, hold_rotation=True) for c in args.cases]
    if args.mesh:
        todo += [dict(case="V", A=1.5, elements=(24, 6, 4), N=4),
                 dict(case="V", A=1.5, elements=(12, 6, 4), N=6)]
    for kw in todo:
        key = {k: kw.get(k) for k in ("case", "A", "hold_rotation", "elements", "N")}
        key = {k: (list(v) if isinstance(v, tuple) else v) for k, v in key.items()}
        if json.dumps(key) in done:
            continue
        row = run(**kw)
        print(json.dumps(row), flush=True)
        rows.append(row)
        write_json_atomic(args.out, rows)


if __name__ == "__main__":
    main()

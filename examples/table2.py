"""The paper's Table 2: Q/(a^3 omega) of the peristaltic pump for cases I-V with the paper's
sinusoidal drive (P calibrated per case for A = 1.5 um), for each candidate of what holds the
particles in x1 and x3 (trap springs, penalty, free).

    python examples/table2.py [--preset reduced|paper] [--holds trap penalty free]
                              [--periods 4] [--out DIR]    # DIR/table2_<preset>.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from micropump_env.pumps import PAPER_TABLE2, PeristalticConfig
from micropump_env.studies import run_peristaltic
from solvers.io import write_json_atomic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="reduced", choices=["reduced", "paper"])
    ap.add_argument("--holds", nargs="+", default=["trap", "penalty", "free"])
    ap.add_argument("--cases", nargs="+", default=list(PAPER_TABLE2))
    ap.add_argument("--periods", type=int, default=4)
    ap.add_argument("--out", default="out", metavar="DIR",
                    help="folder for table2_<preset>.json (default: ./out)")
    args = ap.parse_args()
    path = os.path.join(args.out, f"table2_{args.preset}.json")
    rows = json.loads(Path(path).read_text()) if os.path.exists(path) else []
    done = {(r["hold"], r["case"]) for r in rows}
    for hold in args.holds:
        for case in args.cases:
            if (hold, case) in done:
                continue
            t0 = time.perf_counter()
            try:
                _, r = run_peristaltic(PeristalticConfig(case=case, preset=args.preset,
                                                         hold=hold), args.periods)
                q = r["Q_over_a3omega"]
                row = {"hold": hold, "case": case, "Q_over_a3omega": q, "P": r["P"],
                       "amplitude": r["amplitude"], "paper": PAPER_TABLE2[case],
                       "rel_diff_magnitude": abs(q) / PAPER_TABLE2[case] - 1,
                       "wave_direction": q < 0, "seconds": r["seconds"]}
            except Exception as exc:  # a failed candidate is a result too
                row = {"hold": hold, "case": case, "error": f"{type(exc).__name__}: {exc}",
                       "seconds": time.perf_counter() - t0}
            rows.append(row)
            print(json.dumps(row), flush=True)
            write_json_atomic(path, rows)


if __name__ == "__main__":
    main()

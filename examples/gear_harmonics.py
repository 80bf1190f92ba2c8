"""Harmonics of the gear pump's Q(t): why it oscillates without changing sign.

Each pair is a symmetric dimer, so its own flux repeats every half turn (harmonics 2, 4, ... of
omega); the lower pair is the mirror image of the upper one, counter-rotating, and 90 degrees
behind, so its second harmonic has the opposite sign and the two cancel: what is left of the
oscillation is the fourth harmonic, small against the mean.

    python examples/gear_harmonics.py [--preset reduced] [--periods 3]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from micropump_env.pumps import GearPump


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="reduced", choices=["reduced", "paper"])
    ap.add_argument("--periods", type=int, default=3)
    args = ap.parse_args()
    g = GearPump(preset=args.preset)
    g.run_periods(args.periods)
    n = g.steps_per_period
    q = np.asarray(g.Q_hist[-n:]) / (g.cfg.a**3 * g.cfg.omega)
    spec = np.fft.rfft(q) / n
    amp = {str(k): float(2 * abs(spec[k])) for k in range(1, 9)}
    print(json.dumps({"preset": args.preset, "mean_Q_over_a3omega": float(q.mean()),
                      "min": float(q.min()), "max": float(q.max()),
                      "harmonic_amplitudes_over_a3omega": amp}, indent=1))


if __name__ == "__main__":
    main()

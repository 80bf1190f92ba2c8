"""Which ingredient of the CMA-ES drive pumps more: the paper's wave with only the phase step
changed to 1/6 turn (one wavelength per channel length), with only saturation (beta = 4, a
near-square drive), and with both; ratios of net flux to the paper's wave (reduced preset,
case II, 3 periods, mean over the last 2); and the objective's noise when every evaluation
starts from a different random perturbation (the paper's wave over 8 seeds: what ``--noise``
faces).

    python examples/drive_ingredients.py
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from agents.evaluators import DriveObjective


def main() -> None:
    obj = DriveObjective("PeristalticPump-v1", {}, K=1, periods=3, space="wave")
    x0 = obj.baseline()
    base = obj(x0)
    out = {"baseline_Q_over_a3omega": base["Q_over_a3omega"]}
    n = obj.n_channels()
    for name, dphi, beta in (("phase_step_1/6", 1 / 6, 1.0), ("saturation_4", 0.25, 4.0),
                             ("both", 1 / 6, 4.0)):
        x = x0.copy()
        x[1], x[2 + n] = dphi, beta
        r = obj(x)
        out[name] = {"Q_over_a3omega": r["Q_over_a3omega"],
                     "over_baseline": r["Q_over_a3omega"] / base["Q_over_a3omega"],
                     "mean_power_over_baseline": r["mean_power"] / base["mean_power"]}
    q = [dataclasses.replace(obj, seed=s)(x0)["Q_over_a3omega"] for s in range(8)]
    out["baseline_over_seeds"] = {"mean": float(np.mean(q)), "std": float(np.std(q, ddof=1)),
                                  "seeds": 8}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

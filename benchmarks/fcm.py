"""FCM cost per time step for the six particles of the peristaltic pump on its reduced mesh
(24 x 6 x 4 channel, 12 x 3 x 2 elements, N = 4): milliseconds in spreading, fluid solve,
averaging and stresslet iterations, and what FCM adds relative to the bare fluid step.

    python benchmarks/fcm.py [--repeats R] [--steps S] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import emit, machine

from solvers.fcm.coupling import FCMSimulation
from solvers.fcm.forces import ContactLaw, Particles
from solvers.sem import box_mesh
from solvers.sem.navier_stokes import NavierStokes
from solvers.sem.operators import Operators


def pump(ops, dipole: str, dt: float, omega: float = np.pi / 2, P: float = 60.0):
    ns = NavierStokes(ops, 1.0, dt)
    phase = np.arange(6) * np.pi / 2
    Y = np.stack([2.0 + 4.0 * np.arange(6), 0.0 * phase, np.zeros(6)], axis=1)

    def drive(t, Y, V):
        F = np.zeros((6, 3))
        F[:, 1] = -P * np.sin(omega * t + phase)
        return F

    p = Particles(Y=Y, a=1.5, external=drive, stations=Y.copy(), trap_k=50.0,
                  trap_mask=[True, False, True], contact=ContactLaw(F_c=50.0))
    return FCMSimulation(ns, p, dipole=dipole)


def _timed(sim, steps: int) -> dict:
    sim.timings.__init__()
    t0 = time.perf_counter()
    sim.run(steps)
    wall = time.perf_counter() - t0
    T = sim.timings
    return {"total": wall / steps * 1e3, "spread": T.spread / steps * 1e3,
            "fluid": T.fluid / steps * 1e3, "average": T.average / steps * 1e3,
            "stresslet_iterations_ms": T.stresslet_fluid / steps * 1e3,
            "forces_and_motion": T.other / steps * 1e3,
            "stresslet_iterations_per_step": T.stresslet_iterations / steps}


def _median(rows: list[dict]) -> dict:
    med = {k: round(float(np.median([p[k] for p in rows])), 4) for k in rows[0]}
    med["fcm_overhead_fraction"] = round((med["total"] - med["fluid"]) / med["fluid"], 4)
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--dt", type=float, default=4 / 400)
    ap.add_argument("--out")
    args = ap.parse_args()
    ops = Operators(box_mesh((24.0, 6.0, 4.0), (12, 3, 2), 4))
    ns = NavierStokes(ops, 1.0, args.dt)
    ns.run(3)
    sims = {d: pump(ops, d, args.dt) for d in ("none", "torque", "stresslet")}
    for sim in sims.values():
        sim.run(5)  # numba compile, factorizations
    # bare and coupled steps are timed in alternation, so that drifts of the machine's speed
    # affect both alike
    bare, rows = [], {d: [] for d in sims}
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        ns.run(args.steps)
        bare.append((time.perf_counter() - t0) / args.steps * 1e3)
        for d, sim in sims.items():
            rows[d].append(_timed(sim, args.steps))
    modes = {d: _median(r) for d, r in rows.items()}
    bare_ms = float(np.median(bare))
    ratio = [(r["total"] - b) / b for r, b in zip(rows["torque"], bare)]
    out = {"machine": machine(),
           "mesh": {"box": [24, 6, 4], "elements": [12, 3, 2], "N": 4,
                    "velocity_unknowns": ops.mesh.n_velocity},
           "particles": 6, "radius": 1.5, "dt": args.dt, "nu": 1.0,
           "repeats": args.repeats, "steps_per_repeat": args.steps,
           "bare_fluid_step_ms": round(bare_ms, 4), "modes": modes,
           "fcm_overhead_fraction": round(float(np.median(ratio)), 4),
           "fcm_overhead_fraction_vs_fluid_solve": modes["torque"]["fcm_overhead_fraction"],
           "note": "fcm_overhead_fraction: (coupled step - bare fluid step) / bare fluid step "
                   "for the monopole + torque coupling; modes.*.fcm_overhead_fraction: (step - "
                   "its own fluid solve) / fluid solve; the stresslet mode repeats the fluid "
                   "solve per iteration (see modes.stresslet)"}
    emit(out, args.out)


if __name__ == "__main__":
    main()

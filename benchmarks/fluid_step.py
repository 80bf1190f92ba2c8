"""Fluid-step benchmark: prints JSON with factorization time, median ms per unsteady step and
per steady Stokes solve, and peak traced memory, for the 24 x 6 x 4 box and the lobed gear-pump
channel at N = 4, 6, 8 and two element counts each.

    python benchmarks/fluid_step.py [--quick] [--repeats R] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np
from _common import emit, machine

from solvers.sem import box_mesh, lobed_mesh
from solvers.sem.fast_diag import clear_cache, helmholtz_solver, pressure_solver
from solvers.sem.navier_stokes import NavierStokes
from solvers.sem.operators import Operators
from solvers.sem.stokes import StokesSolver

# the preset the environments use by default ("reduced"): 12 x 3 x 2 elements, N = 4
REDUCED = {"geometry": "box", "elements": (12, 3, 2), "N": 4}

CASES = [
    {"geometry": "box", "elements": (12, 3, 2), "N": 4},
    {"geometry": "box", "elements": (24, 3, 2), "N": 4},
    {"geometry": "box", "elements": (8, 3, 2), "N": 6},
    {"geometry": "box", "elements": (12, 4, 3), "N": 6},
    {"geometry": "box", "elements": (8, 3, 2), "N": 8},
    {"geometry": "box", "elements": (12, 4, 3), "N": 8},
    {"geometry": "lobed", "h1": 3.0, "lobe_columns": 2, "layers": 2, "N": 4},
    {"geometry": "lobed", "h1": 1.5, "lobe_columns": 4, "layers": 4, "N": 4},
    {"geometry": "lobed", "h1": 3.0, "lobe_columns": 2, "layers": 2, "N": 6},
    {"geometry": "lobed", "h1": 1.5, "lobe_columns": 4, "layers": 4, "N": 6},
    {"geometry": "lobed", "h1": 3.0, "lobe_columns": 2, "layers": 2, "N": 8},
    {"geometry": "lobed", "h1": 1.5, "lobe_columns": 4, "layers": 4, "N": 8},
]


def make_mesh(case: dict):
    if case["geometry"] == "box":
        return box_mesh((24.0, 6.0, 4.0), case["elements"], case["N"])
    return lobed_mesh(N=case["N"], h1=case["h1"], lobe_columns=case["lobe_columns"],
                      layers=case["layers"])


def bench(case: dict, repeats: int, steps: int) -> dict:
    clear_cache()
    mesh = make_mesh(case)
    nu, dt = 1.0, 2e-3
    t0 = time.perf_counter()
    ops = Operators(mesh)
    t_ops = time.perf_counter() - t0
    t0 = time.perf_counter()
    helmholtz_solver(ops, nu, 1.5 / dt)
    helmholtz_solver(ops, nu, 1.0 / dt)  # the BDF1 start-up step
    pressure_solver(ops)
    t_fact = time.perf_counter() - t0
    ns = NavierStokes(ops, nu, dt, forcing=(1.0, 0.0, 0.0))
    ns.run(3)
    step_ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ns.run(steps)
        step_ms.append((time.perf_counter() - t0) / steps * 1e3)
    stokes = StokesSolver(ops, nu)
    # a particle-like load: a Gaussian force blob (sigma = 0.85 um) pushing in x2
    x, y, z = ops.coordinates_local()
    c = (0.5 * x.max(), 0.5, 0.0)
    blob = np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) / (2 * 0.85**2))
    F = ops.assemble(np.stack([0 * blob, blob, 0 * blob]))
    stokes.solve(F)
    stokes_ms = []
    for _ in range(max(1, repeats // 2)):
        t0 = time.perf_counter()
        stokes.solve(F)
        stokes_ms.append((time.perf_counter() - t0) * 1e3)
    # peak memory of building operators + factorizations + one step, traced separately
    clear_cache()
    tracemalloc.start()
    ops2 = Operators(mesh)
    NavierStokes(ops2, nu, dt, forcing=(1.0, 0.0, 0.0)).run(2)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    desc = {k: (list(v) if isinstance(v, tuple) else v) for k, v in case.items()}
    return {**desc, "elements_total": mesh.n_elements, "velocity_unknowns": mesh.n_velocity,
            "pressure_unknowns": mesh.n_pressure, "operators_s": round(t_ops, 4),
            "factorization_s": round(t_fact, 4),
            "step_ms_median": round(float(np.median(step_ms)), 3),
            "stokes_solve_ms_median": round(float(np.median(stokes_ms)), 2),
            "stokes_iterations": stokes.iterations,
            "peak_traced_MiB": round(peak / 2**20, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="timed repeats (median reported)")
    ap.add_argument("--steps", type=int, default=20, help="steps per repeat")
    ap.add_argument("--quick", action="store_true", help="only the reduced preset and N = 6")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    cases = CASES[:4] if args.quick else CASES
    results = [bench(c, args.repeats, args.steps) for c in cases]
    reduced = next(r for r in results if r["geometry"] == "box"
                   and tuple(r["elements"]) == REDUCED["elements"] and r["N"] == REDUCED["N"])
    out = {"machine": machine(),
           "nu": 1.0, "dt": 2e-3, "scheme": "projection (BDF2/EXT2)", "repeats": args.repeats,
           "steps_per_repeat": args.steps,
           "reduced_preset": {**REDUCED, "elements": list(REDUCED["elements"])},
           "reduced_step_ms": reduced["step_ms_median"], "cases": results}
    emit(out, args.out)


if __name__ == "__main__":
    main()

"""Direct (dense Schur-complement Cholesky) against Uzawa-PCG Stokes solves on the peristaltic
pump's reduced mesh (24 x 6 x 4 um, 12 x 3 x 2 elements, N = 4, nu = 1000 as in the quasi-steady
cases IV and V): ms per quasi-steady ``NavierStokes`` step with each method under a moving FCM-like
load, the factorization time and size, and the batched direct solve (ms per pump for B = 1, 8,
32). Prints JSON. On a shared machine run it with OPENBLAS_NUM_THREADS=1: oversubscribed BLAS
threads make every timing (the factorization most) many times slower.

    python benchmarks/stokes_direct.py [--repeats R] [--steps S] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from _common import emit, machine

from solvers.sem import box_mesh, stokes
from solvers.sem.navier_stokes import NavierStokes
from solvers.sem.operators import Operators
from solvers.sem.stokes import StokesSolver, clear_direct_cache, schur_factor

LENGTHS, ELEMENTS, N = (24.0, 6.0, 4.0), (12, 3, 2), 4
NU = 1000.0
STEPS_PER_PERIOD = 96  # the reduced preset's 192 steps, halved for the quasi-steady scheme
PERIOD = 4.0
BATCHES = (1, 8, 32)


def pump_loads(ops: Operators, n: int, phase0: float = 0.0, sigma: float = 0.85,
               P: float = 60.0, amplitude: float = 1.0) -> np.ndarray:
    """n successive assembled loads of the six peristaltic particles: Gaussian force blobs (the
    FCM monopole envelope, sigma = a / sqrt(pi)) at x1 = 2, 6, ..., 22 pushing in x2 with
    -P sin(omega t + k pi / 2), each displaced along x2 in phase with its force."""
    X = ops.coordinates_local()
    omega, dt = 2 * np.pi / PERIOD, PERIOD / STEPS_PER_PERIOD
    phase = np.arange(6) * np.pi / 2
    out = np.empty((n, 3, *ops.shape_u))
    for s in range(n):
        t = phase0 + s * dt
        f = np.zeros_like(X)
        for k in range(6):
            c = (2.0 + 4.0 * k, -amplitude * np.sin(omega * t + phase[k]), 0.0)
            r2 = sum((X[d] - c[d]) ** 2 for d in range(3))
            f[1] += -P * np.sin(omega * t + phase[k]) * np.exp(-r2 / (2 * sigma**2)) / (
                (2 * np.pi * sigma**2) ** 1.5)
        out[s] = ops.assemble(f)
    return out


def make_stepper(ops: Operators, budget: int) -> NavierStokes:
    """A quasi-steady stepper whose Stokes solver "auto" picks under the given budget (the
    module's budget is set only while the solver is built)."""
    saved = stokes.DIRECT_STOKES_MAX_BYTES
    stokes.DIRECT_STOKES_MAX_BYTES = budget
    try:
        ns = NavierStokes(ops, NU, PERIOD / STEPS_PER_PERIOD, scheme="quasi_steady")
        ns.step()  # builds (or fetches) the solver
    finally:
        stokes.DIRECT_STOKES_MAX_BYTES = saved
    return ns


def timed(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="timed repeats (median reported)")
    ap.add_argument("--steps", type=int, default=48, help="quasi-steady steps per repeat")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    ops = Operators(box_mesh(LENGTHS, ELEMENTS, N))
    n_p = ops.shape_p[0] * ops.shape_p[1]

    clear_direct_cache()
    factor_s = []
    for _ in range(3):
        clear_direct_cache()
        t0 = time.perf_counter()
        factor = schur_factor(ops, NU, 0.0)
        factor_s.append(time.perf_counter() - t0)

    loads = pump_loads(ops, args.steps)
    direct = make_stepper(ops, stokes.DIRECT_STOKES_MAX_BYTES)
    pcg = make_stepper(ops, 0)
    step_ms = {"direct": [], "pcg": []}
    for _ in range(args.repeats):  # interleaved, so that both see the same machine load
        for name, ns in (("direct", direct), ("pcg", pcg)):
            for F in loads:
                t0 = time.perf_counter()
                ns.step(load=F)
                step_ms[name].append((time.perf_counter() - t0) * 1e3)
    # the PCG iterations of that sequence (warm start from the previous pressure, as the step)
    s = StokesSolver(ops, NU, method="pcg")
    p, its = None, []
    for F in loads:
        u_pcg, p = s.solve(F, p0=p)
        its.append(s.iterations)
    u_direct, _ = StokesSolver(ops, NU, method="direct").solve(loads[-1])
    agreement = float(np.abs(u_direct - u_pcg).max() / np.abs(u_pcg).max())

    solver = StokesSolver(ops, NU, method="direct")
    batched = {}
    for B in BATCHES:
        FB = pump_loads(ops, B, phase0=0.37)
        solver.solve(FB)
        batched[str(B)] = round(timed(lambda FB=FB: solver.solve(FB), args.repeats) / B * 1e3, 3)

    t_direct = float(np.median(step_ms["direct"]))
    t_pcg = float(np.median(step_ms["pcg"]))
    out = {"machine": machine(), "load_average": [round(v, 2) for v in os.getloadavg()],
           "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
           "mesh": {"lengths": list(LENGTHS), "elements": list(ELEMENTS), "N": N,
                    "pressure_unknowns": n_p, "velocity_unknowns": 3 * ops.shape_u[0]
                    * ops.shape_u[1]},
           "nu": NU, "repeats": args.repeats, "steps_per_repeat": args.steps,
           "quasi_steady_step_ms_direct": round(t_direct, 3),
           "quasi_steady_step_ms_pcg": round(t_pcg, 3),
           "direct_speedup": round(t_pcg / t_direct, 2),
           "pcg_iterations_per_step_mean": round(float(np.mean(its)), 1),
           "direct_vs_pcg_max_rel_difference": agreement,
           "factor_s": round(float(np.median(factor_s)), 3),
           "factor_bytes": int(factor.nbytes),
           "memory_budget_bytes": int(stokes.DIRECT_STOKES_MAX_BYTES),
           "batched_ms_per_pump": batched}
    emit(out, args.out)


if __name__ == "__main__":
    main()

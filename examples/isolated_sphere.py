"""FCM resolution study: an isolated sphere (a = 1) in a triply periodic box of side 10,
Stokes flow. Compares V 6 pi mu a / F with Hasimoto's periodic-array result and
Omega 8 pi mu a^3 / T with 1 (the periodic correction to rotation is about -(4 pi / 3)(a/L)^3),
against GLL points per sigma2.

    python examples/isolated_sphere.py [--out DIR]    # writes DIR/isolated_sphere.json
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from solvers.fcm.envelopes import FCM, sigmas, torque_dipole
from solvers.io import write_json_atomic
from solvers.sem import box_mesh
from solvers.sem.operators import Operators
from solvers.sem.stokes import StokesSolver


def run(N: int, K: int, L: float = 10.0) -> dict:
    ops = Operators(box_mesh((L, L, L), (K, K, K), N, periodic=(True,) * 3,
                             origin=(-L / 2,) * 3))
    fcm = FCM(ops)
    Y, a = np.array([[0.1, 0.2, -0.15]]), np.array([1.0])
    env = fcm.envelopes(Y, a)
    st = StokesSolver(ops, 1.0)
    t0 = time.perf_counter()
    u, _ = st.solve(fcm.spread(env, np.array([[1.0, 0.0, 0.0]])))
    V = fcm.velocity(env, u)[0, 0]
    u, _ = st.solve(fcm.spread(env, np.zeros((1, 3)), torque_dipole(np.array([[0, 0, 1.0]]))))
    Om = fcm.rotation_and_strain(env, u)[0][0, 2]
    x = a[0] / L
    hasimoto = 1 - 2.8373 * x + 4.19 * x**3 - 27.4 * x**6
    rot_ref = 1 - 4 * np.pi / 3 * x**3
    h = L / K / N  # mean GLL spacing
    return {"N": N, "K": K, "gll_points_per_sigma2": float(sigmas(1.0)[1] / h),
            "V_rel_error": float(V * 6 * np.pi / hasimoto - 1),
            "Omega_rel_error_vs_1": float(Om * 8 * np.pi - 1),
            "Omega_rel_error_vs_periodic": float(Om * 8 * np.pi / rot_ref - 1),
            "seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", metavar="DIR",
                    help="folder for isolated_sphere.json (default: ./out)")
    args = ap.parse_args()
    rows = [run(N, K) for N, K in ((2, 6), (3, 6), (4, 5), (4, 8), (6, 8), (8, 8))]
    path = os.path.join(args.out, "isolated_sphere.json")
    write_json_atomic(path, rows, indent=2)
    print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()

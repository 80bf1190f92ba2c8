"""Measures the solver's verification figures quoted in docs/solver.md and draws the duct
convergence plot (error against unknowns and against solve time).

    python examples/solver_convergence.py [--out DIR] [--figures DIR]

Writes ``OUT/solver_verification.json`` and ``FIGURES/duct_convergence.png``; the shipped ones:
``--out results/studies --figures docs/figures``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from solvers.exact import ManufacturedStokes, taylor_green
from solvers.io import save_figure_atomic, write_json_atomic
from solvers.sem import box_mesh, lobed_mesh
from solvers.sem.navier_stokes import NavierStokes, solve_stokes
from solvers.sem.operators import Operators
from solvers.sem.stokes import StokesSolver
from solvers.validation import duct_case, slit_case


def manufactured() -> list[dict]:
    ms = ManufacturedStokes()
    out = []
    for N in range(4, 12):
        ops = Operators(box_mesh((2 * np.pi, 2.0, 2 * np.pi), (2, 2, 2), N,
                                 periodic=(True, False, True)))
        u, _ = solve_stokes(ops, 1.0, body_force=ms.forcing(*ops.coordinates_local()))
        err = float(np.abs(u - ops.interpolate_free(ms.velocity)).max())
        div = float(np.abs(ops.pressure_divergence(u)).max() / np.abs(u).max())
        out.append({"N": N, "max_error": err, "divergence_rel": div})
    return out


def bdf2() -> dict:
    ops = Operators(box_mesh((2 * np.pi, 2 * np.pi, 1.0), (4, 4, 1), 12,
                             periodic=(True, True, True)))
    nu, T = 0.1, 0.25
    P = ops.pressure_points()
    _, p0 = taylor_green(*P, 0.0, nu)
    p0 -= np.sum(ops.mass_p * p0) / ops.mass_p.sum()
    u0, _ = taylor_green(*ops.free_coordinates(), 0.0, nu)
    ue, _ = taylor_green(*ops.free_coordinates(), T, nu)
    rows = {}
    for scheme in ("projection", "coupled"):
        errs = []
        for n in (16, 32, 64, 128):
            ns = NavierStokes(ops, nu, T / n, scheme=scheme)
            ns.set_initial_condition(u0, p0)
            ns.run(n)
            errs.append({"steps": n, "dt": T / n, "max_error": float(np.abs(ns.u - ue).max())})
        e = np.array([r["max_error"] for r in errs])
        dts = np.array([r["dt"] for r in errs])
        rate = float(np.polyfit(np.log(dts), np.log(e), 1)[0])
        rows[scheme] = {"runs": errs, "fitted_rate": rate}
    return rows


def poiseuille() -> dict:
    return {"slit_steady": slit_case(), "slit_marched": slit_case(march=True),
            "duct_6x4_steady": duct_case(), "duct_6x4_marched": duct_case(march=True),
            "duct_7x7_steady": duct_case(W2=7.0, W3=7.0, elements=(1, 7, 7)),
            "duct_7x7_marched": duct_case(W2=7.0, W3=7.0, elements=(1, 7, 7), march=True)}


def duct_study() -> list[dict]:
    rows = []
    for label, K, ratio in (("uniform 3x2", (1, 3, 2), 1.0), ("uniform 6x4", (1, 6, 4), 1.0),
                            ("graded 7x6 (0.25)", (1, 7, 6), 0.25),
                            ("graded 5x4 (0.25)", (1, 5, 4), 0.25)):
        for N in (4, 6, 8, 10):
            r = duct_case(N=N, elements=K, ratio=ratio)
            r2 = duct_case(N=N, elements=K, ratio=ratio)  # warm: factorizations cached
            rows.append({"mesh": label, "N": N, "max_rel_error": r["max_rel_error"],
                         "unknowns_3d": r["unknowns_per_component"],
                         "unknowns_cross_section": r["unknowns_per_component"] // N,
                         "solve_s_cold": r["seconds"], "solve_s_warm": r2["seconds"]})
    return rows


def lobed() -> dict:
    vol = []
    for N in (4, 6, 8, 10):
        m = lobed_mesh(N=N)
        vol.append({"N": N, "volume_rel_error": abs(m.volume / (m.info["exact_area"] * 4) - 1)})
    flux = []
    for N in (4, 6, 8):
        m = lobed_mesh(N=N)
        ops = Operators(m)
        u, _ = StokesSolver(ops, 1.0).solve(ops.B[None] * np.array([1.0, 0, 0])[:, None, None])
        Qb = np.array([ops.flux_section(u, x) for x in m.mesh2d.columns])
        Qi = np.array([ops.flux_section(u, x) for x in np.linspace(0.05, 18.95, 190)])
        flux.append({"N": N, "Q": float(Qb.mean()),
                     "element_boundary_sections_spread_rel": float(np.ptp(Qb) / abs(Qb.mean())),
                     "interior_sections_max_rel_dev": float(np.abs(Qi / Qb.mean() - 1).max()),
                     "volume_flux_rel_dev": float(abs(ops.flux_volume(u) / Qb.mean() - 1)),
                     "divergence_rel": float(np.abs(ops.pressure_divergence(u)).max()
                                             / np.abs(u).max())})
    return {"volume": vol, "flux": flux}


def plot_duct(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    for label in dict.fromkeys(r["mesh"] for r in rows):
        rr = [r for r in rows if r["mesh"] == label]
        ax[0].loglog([r["unknowns_cross_section"] for r in rr], [r["max_rel_error"] for r in rr],
                     "o-", label=label)
        ax[1].loglog([r["solve_s_warm"] * 1e3 for r in rr], [r["max_rel_error"] for r in rr],
                     "o-", label=label)
    for a in ax:
        a.axhline(2.3e-4, color="gray", ls=":", lw=1)
        a.set_ylabel("max relative error of u1")
        a.grid(True, which="both", alpha=0.3)
    ax[0].plot([99_000], [2.3e-4], "k*", ms=10, label="Taylor-Hood Q4/Q3 (reference)")
    ax[1].plot([223], [2.3e-4], "k*", ms=10)
    ax[0].set_xlabel("velocity unknowns in the cross-section (N = 4, 6, 8, 10)")
    ax[1].set_xlabel("steady Stokes solve, ms (3D, one periodic x1 element, 2 cores)")
    ax[0].legend(fontsize=8)
    ax[0].set_title("6 x 4 duct Poiseuille flow")
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", metavar="DIR",
                    help="folder for the JSON (default: ./out)")
    ap.add_argument("--figures", metavar="DIR", help="folder for the figure (default: OUT/figures)")
    args = ap.parse_args()
    figures = args.figures or os.path.join(args.out, "figures")
    t0 = time.time()
    res = {"manufactured_stokes": manufactured(), "bdf2_taylor_green": bdf2(),
           "poiseuille": poiseuille(), "duct_study": duct_study(), "lobed": lobed()}
    res["seconds"] = time.time() - t0
    os.makedirs(figures, exist_ok=True)
    plot_duct(res["duct_study"], os.path.join(figures, "duct_convergence.png"))
    path = os.path.join(args.out, "solver_verification.json")
    write_json_atomic(path, res, indent=2, default=float)
    print(json.dumps(res, indent=2, default=float))


if __name__ == "__main__":
    main()

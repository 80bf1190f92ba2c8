"""Verification runs against exact solutions: plane Poiseuille (slit) and rectangular-duct
Poiseuille flow, by the steady Stokes solve and by time-marching to steady state."""

from __future__ import annotations

import time

import numpy as np

from .exact import poiseuille_duct, poiseuille_slit
from .sem.mesh import box_mesh
from .sem.navier_stokes import NavierStokes, solve_stokes
from .sem.operators import Operators

__all__ = ["duct_case", "poiseuille_report", "slit_case"]


def _duct_exact(ops: Operators, G: float, nu: float, a: float, b: float) -> np.ndarray:
    # the duct flow depends on (x2, x3) only: evaluate the series on the unique nodes
    x, y, z = ops.free_coordinates()
    yu, yi = np.unique(np.round(y[:, 0], 13), return_inverse=True)
    zu = z[0]
    ue = poiseuille_duct(yu[:, None], zu[None, :], G, nu, a, b)
    return ue[yi]


def slit_case(N: int = 6, elements: tuple[int, int, int] = (1, 2, 1), nu: float = 1.0,
              G: float = 1.0, h: float = 3.0, march: bool = False) -> dict:
    """Plane Poiseuille flow between walls x2 = +-h, periodic x1 and x3."""
    mesh = box_mesh((8.0, 2 * h, 4.0), elements, N, periodic=(True, False, True))
    ops = Operators(mesh)
    ue = ops.interpolate_free(lambda x, y, z: poiseuille_slit(y, G, nu, h))
    return _run(ops, ue, nu, G, march, "slit")


def duct_case(N: int = 8, elements: tuple[int, int, int] = (1, 7, 6), ratio: float = 0.25,
              W2: float = 6.0, W3: float = 4.0, nu: float = 1.0, G: float = 1.0,
              march: bool = False) -> dict:
    """Rectangular-duct Poiseuille flow in the W2 x W3 cross-section, periodic x1, elements
    graded geometrically toward the walls with ``ratio``."""
    mesh = box_mesh((8.0, W2, W3), elements, N, periodic=(True, False, False),
                    ratio=(1.0, ratio, ratio))
    ops = Operators(mesh)
    ue = _duct_exact(ops, G, nu, W2 / 2, W3 / 2)
    return _run(ops, ue, nu, G, march, "duct")


def _run(ops: Operators, ue: np.ndarray, nu: float, G: float, march: bool, name: str) -> dict:
    t0 = time.perf_counter()
    if march:
        # implicit viscosity: dt limited only by the CFL of the (parallel) flow, CFL 0.4
        probe = NavierStokes(ops, nu, 1.0)
        dt = 0.4 / probe.cfl_number(np.stack([ue, 0 * ue, 0 * ue]))
        ns = NavierStokes(ops, nu, dt, forcing=(G, 0, 0))
        # the slowest mode decays as exp(-nu lam t): march until it is below 1e-10
        W = np.array([ops.mesh.mesh2d.Y.max() - ops.mesh.mesh2d.Y.min(),
                      ops.mesh.meshz.length])
        walls = [not ops.mesh.mesh2d.periodic[1], not ops.mesh.meshz.periodic]
        lam = np.pi**2 * sum(1 / w**2 for w, wall in zip(W, walls) if wall)
        n = int(np.ceil(np.log(1e10) / (nu * lam * dt)))
        u = ns.run(n)
        extra = {"steps": n, "dt": dt}
    else:
        u, _ = solve_stokes(ops, nu, forcing=(G, 0, 0))
        extra = {}
    wall = time.perf_counter() - t0
    err = float(np.abs(u[0] - ue).max() / np.abs(ue).max())
    div = float(np.abs(ops.pressure_divergence(u)).max() / (np.abs(ue).max()
                                                             / ops.mesh.volume ** (1 / 3)))
    return {"case": name, "max_rel_error": err, "max_cross_velocity": float(np.abs(u[1:]).max()),
            "divergence_rel": div, "unknowns_per_component": int(ops.shape_u[0] * ops.shape_u[1]),
            "N": ops.N, "elements": ops.mesh.n_elements, "seconds": wall, **extra}


def poiseuille_report(march: bool = False, N_slit: int = 6, N: int = 8,
                      elements: tuple[int, int] = (7, 6), ratio: float = 0.25) -> dict:
    """``micropump validate poiseuille``: the slit (order ``N_slit``) and the duct (order ``N``,
    ``elements`` across x2 and x3, graded with ``ratio``) against their exact solutions."""
    slit = slit_case(N=N_slit, march=march)
    duct = duct_case(N=N, elements=(1, *elements), ratio=ratio, march=march)
    return {"slit_max_rel_error": slit["max_rel_error"],
            "duct_max_rel_error": duct["max_rel_error"], "slit": slit, "duct": duct}

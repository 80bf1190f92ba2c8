"""The paper's validation case (section 3, Table 1): two particles (a = 1) held fixed by the
penalty method in a pressure-driven channel at Re about 6.

Box 0 < x1 < 20, -3.5 < x2, x3 < 3.5, periodic in x1 and x3, no-slip walls at x2 = +-3.5,
body force 0.2 in x1, rho = nu = 1; particles at (10, 1.5, 0) and (6, 1.5, 0). The restoring
force and torque at steady state are minus the hydrodynamic ones. The shear du1/dx2 < 0 at
x2 = 1.5 spins a free sphere about +x3: the restoring torque is carried by the x3 component
(the paper's table labels it "x2").
"""

from __future__ import annotations

import time

import numpy as np

from solvers.exact import poiseuille_slit
from solvers.fcm import FCMSimulation, Particles, sigmas
from solvers.sem import NavierStokes, Operators, box_mesh

__all__ = ["PAPER_DNS", "PAPER_FCM", "POSITIONS", "RESOLUTIONS", "gll_points_per_sigma2",
           "last_rel_change", "run_table1", "table1_mesh"]

PAPER_FCM = {"particle_1": {"drag": -21.31, "lift": -0.50, "torque": -3.08},
             "particle_2": {"drag": -22.22, "lift": 1.66, "torque": -3.19}}
PAPER_DNS = {"particle_1": {"drag": 20.43, "lift": 0.52, "torque": 3.18},
             "particle_2": {"drag": 21.41, "lift": -1.63, "torque": 3.29}}
POSITIONS = np.array([[10.0, 1.5, 0.0], [6.0, 1.5, 0.0]])

# element breakpoints: about 1 um elements around the particles, coarser elsewhere
_BX = [0, 2, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 17, 20]
_BY = [-3.5, -2.5, -1.5, -0.5, 0.5, 1.5, 2.5, 3.5]
_BZ = [-3.5, -2, -1, 0, 1, 2, 3.5]
RESOLUTIONS = {
    "coarse": {"N": 3, "dt": 0.05},
    "default": {"N": 4, "dt": 0.05},
    "fine": {"N": 6, "dt": 0.025},
}


def table1_mesh(N: int):
    return box_mesh((20.0, 7.0, 7.0), (1, 1, 1), N, periodic=(True, False, True),
                    origin=(0.0, -3.5, -3.5), breakpoints=(_BX, _BY, _BZ))


def gll_points_per_sigma2(mesh, a: float = 1.0) -> float:
    """Mean GLL spacing near the particles, expressed as points per sigma2."""
    h = 1.0 / mesh.N  # elements of 1 um around the particles
    return float(sigmas(a)[1] / h)


def run_table1(resolution: str = "default", dipole: str = "stresslet", t_max: float = 40.0,
               rtol_steady: float = 5e-4, progress: bool = False, profiles: bool = False
               ) -> dict:
    """March to steady state; returns the restoring forces and torques of both particles with
    their differences from the paper's FCM values (and, with ``profiles``, u1 along the lines of
    the paper's Figures 2 and 3). ``steady_state``: whether the march stopped because the drag
    and torque of both particles changed by at most ``rtol_steady`` (relative) over the last
    time unit, rather than at ``t_max``; ``restoring_force_last_rel_change``: that largest
    relative change (None after a single time unit)."""
    if resolution not in RESOLUTIONS:
        raise ValueError(f"resolution={resolution!r}: must be one of {sorted(RESOLUTIONS)}")
    if isinstance(t_max, bool) or not (np.isfinite(t_max) and t_max > 0):
        raise ValueError(f"t_max={t_max}: must be a finite time > 0 (s)")
    if not (np.isfinite(rtol_steady) and rtol_steady > 0):
        raise ValueError(f"rtol_steady={rtol_steady!r}: must be a finite number > 0")
    cfg = RESOLUTIONS[resolution]
    t0 = time.perf_counter()
    sim = _setup(cfg["N"], cfg["dt"], dipole)
    history = _march_to_steady(sim, cfg["dt"], t_max, rtol_steady, progress)
    change = last_rel_change(history)
    ns, parts, mesh = sim.ns, sim.p, sim.mesh
    out = {"resolution": resolution, "N": cfg["N"], "dt": cfg["dt"], "dipole": dipole,
           "elements": mesh.n_elements, "velocity_unknowns": mesh.n_velocity,
           "gll_points_per_sigma2": gll_points_per_sigma2(mesh), "t_end": ns.t,
           "steps": ns.nstep, "stresslet_iterations": sim.timings.stresslet_iterations,
           "max_particle_speed": float(np.abs(sim.V).max()),
           "wall_s": time.perf_counter() - t0, "torque_component": "x3",
           "steady_state": bool(change is not None and change <= rtol_steady),
           "restoring_force_last_rel_change": change, "rtol_steady": rtol_steady}
    for k, name in enumerate(("particle_1", "particle_2")):
        out[name] = _particle_summary(parts.F_restore[k], parts.T_restore[k], k, name)
    if profiles:
        out["profiles"] = _profiles(ns.ops, ns.u)
    out["history"] = history
    return out


def _setup(N: int, dt: float, dipole: str) -> FCMSimulation:
    """The channel at rest in the undisturbed Poiseuille flow, the particles held fixed."""
    mesh = table1_mesh(N)
    ops = Operators(mesh)
    nu, G = 1.0, 0.2
    ns = NavierStokes(ops, nu, dt, forcing=(G, 0.0, 0.0))
    u0 = ops.zeros_u()
    u0[0] = ops.interpolate_free(lambda x, y, z: poiseuille_slit(y, G, nu, 3.5))
    ns.set_initial_condition(u0)  # start from the undisturbed channel flow
    parts = Particles(Y=POSITIONS.copy(), a=1.0, held=[True, True], tau_restore=0.3)
    return FCMSimulation(ns, parts, dipole=dipole)


def _march_to_steady(sim: FCMSimulation, dt: float, t_max: float, rtol_steady: float,
                     progress: bool) -> list[dict]:
    """March one time unit at a time until the drag and torque of both particles change by less
    than ``rtol_steady`` (relative) over a unit, or until ``t_max``; returns their history."""
    ns, parts = sim.ns, sim.p
    per_unit = int(round(1.0 / dt))
    history: list[dict] = []
    prev = None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(t_max), desc="Table 1 (time units)", leave=False)
    while ns.t < t_max - 1e-9:
        sim.run(per_unit)
        if bar is not None:
            bar.update(1)
        cur = np.concatenate([parts.F_restore[:, 0], parts.T_restore[:, 2]])
        history.append({"t": ns.t, "F": parts.F_restore.tolist(), "T": parts.T_restore.tolist()})
        if prev is not None and np.all(np.abs(cur - prev) <= rtol_steady * np.abs(cur)):
            break
        prev = cur
    if bar is not None:
        bar.close()
    return history


def _steady_quantities(entry: dict) -> np.ndarray:
    """The drag (x1 force) and x3 torque of both particles in a history entry."""
    F, T = np.asarray(entry["F"]), np.asarray(entry["T"])
    return np.concatenate([F[:, 0], T[:, 2]])


def last_rel_change(history: list[dict]) -> float | None:
    """The largest relative change of the drag and torque of the particles over the last time
    unit of ``history``; None with fewer than two entries."""
    if len(history) < 2:
        return None
    cur, prev = _steady_quantities(history[-1]), _steady_quantities(history[-2])
    scale = np.maximum(np.abs(cur), np.finfo(float).tiny)
    change = float(np.max(np.abs(cur - prev) / scale))
    return change if np.isfinite(change) else None


def _particle_summary(F: np.ndarray, T: np.ndarray, k: int, name: str) -> dict:
    paper = PAPER_FCM[name]
    return {"position": POSITIONS[k].tolist(), "force": F.tolist(), "torque_vector": T.tolist(),
            "drag": float(F[0]), "lift": float(F[1]), "torque": float(T[2]),
            "drag_rel_diff": float(F[0] / paper["drag"] - 1),
            "torque_rel_diff": float(T[2] / paper["torque"] - 1),
            "lift_diff": float(F[1] - paper["lift"]), "paper_fcm": paper}


def _profiles(ops: Operators, u: np.ndarray) -> dict:
    """u1 along the lines of the paper's Figures 2 (across x2 at five x1) and 3 (along x1 at
    x2 = 1.5), in the plane x3 = 0."""
    x2 = np.linspace(-3.5, 3.5, 71)
    lines = {}
    for x1 in (4.0, 6.0, 8.0, 10.0, 12.0):
        pts = np.stack([np.full_like(x2, x1), x2, np.zeros_like(x2)], axis=1)
        lines[f"x1={x1:g}"] = ops.evaluate(u[0], pts).tolist()
    x1 = np.linspace(0.0, 20.0, 201)
    pts = np.stack([x1, np.full_like(x1, 1.5), np.zeros_like(x1)], axis=1)
    return {"x2": x2.tolist(), "u1_vs_x2": lines, "x1": x1.tolist(),
            "u1_vs_x1_at_x2_1.5": ops.evaluate(u[0], pts).tolist()}

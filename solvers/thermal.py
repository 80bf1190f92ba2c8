"""Statistical checks of the thermal fluctuations (``solvers.sem.fluctuations``, the Brownian
steps of ``solvers.fcm``): each builds a small problem, runs the real time steppers with a
fixed seed and compares a measured statistic with its exact value, with the sampling error.

- ``mobility_covariance``: particle velocities from the noise alone, at fixed positions in the
  duct, against (2 kT / dt) M with M = J S J^T from deterministic unit-force solves.
- ``periodic_diffusion``: a free particle in a triply periodic box, its diffusion coefficient
  from the increments against kT times the FCM self-mobility of the periodic lattice.
- ``wall_uniformity``: free particles between two plane walls (lateral directions periodic),
  the wall-normal position against the uniform density over the accessible gap (chi-squared),
  with or without the Ito drift.
- ``equipartition``: the fluid alone, the energy of each discrete divergence-free mode against
  kT times the stationary variance factor of the time integrator.

Units: um, s, rho = 1; kT per unit density (um^5/s^2).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from scipy import stats

from .fcm import FCM, BatchFCMSimulation, FCMSimulation, Particles
from .sem import BatchNavierStokes, NavierStokes, Operators, StokesSolver, bdf_ext, box_mesh

__all__ = ["DUCT", "DUCT_PARTICLES", "PERIODIC_BOX", "SLIT", "equipartition", "mobility_covariance",
           "mobility_matrix", "periodic_diffusion", "thermal_report", "wall_uniformity"]

# problem sizes of the checks (small meshes; the figures they give are in docs/thermal.md)
DUCT = {"lengths": (24.0, 6.0, 4.0), "elements": (12, 3, 2), "N": 4}  # the pump channel
DUCT_PARTICLES = ((6.0, 0.5, 0.0), (10.0, -1.2, 0.4))
PERIODIC_BOX = {"lengths": (8.0, 8.0, 8.0), "elements": (4, 4, 4), "N": 4}
SLIT = {"lengths": (4.0, 5.0, 4.0), "elements": (2, 5, 2), "N": 4}  # walls at x2 = -+2.5


def mobility_matrix(ops: Operators, nu: float, Y: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The FCM mobility M = J S J^T (3 Np x 3 Np; um/s per um^4/s^2) of particles at Y
    (Np, 3) with radii a, quasi-steady Stokes: one solve per unit force."""
    Y = np.atleast_2d(np.asarray(Y, dtype=float))
    a = np.broadcast_to(np.asarray(a, dtype=float), (Y.shape[0],))
    n = Y.shape[0]
    fcm = FCM(ops)
    env = fcm.envelopes(Y, a)
    loads = []
    for k in range(3 * n):
        F = np.zeros((n, 3))
        F.flat[k] = 1.0
        loads.append(fcm.spread(env, F))
    u, _ = StokesSolver(ops, nu, 0.0).solve(np.stack(loads))
    return np.stack([fcm.velocity(env, uk).ravel() for uk in u], axis=1)


def mobility_covariance(samples: int = 2000, seed: int = 0, kT: float = 1.0,
                        dt: float = 1.0, nu: float = 1.0, a: float = 1.5) -> dict:
    """Covariance of the noise-driven particle velocities V = J u at fixed positions in the
    duct (``DUCT``, ``DUCT_PARTICLES``), from ``samples`` quasi-steady steps of
    ``NavierStokes`` with kT, against (2 kT / dt) M. ``rel_error`` = |C - C_exact|_F /
    |C_exact|_F; ``sampling_error`` its expected value for Gaussian samples,
    ((|C|_F^2 + tr(C)^2) / samples)^(1/2) / |C|_F."""
    ops = Operators(box_mesh(**DUCT))
    Y = np.array(DUCT_PARTICLES)
    aa = np.full(len(Y), a)
    C_exact = (2 * kT / dt) * mobility_matrix(ops, nu, Y, aa)
    ns = NavierStokes(ops, nu, dt, scheme="quasi_steady", kT=kT,
                      rng=np.random.default_rng(seed))
    fcm = FCM(ops)
    env = fcm.envelopes(Y, aa)
    V = np.empty((samples, C_exact.shape[0]))
    for k in range(samples):
        V[k] = fcm.velocity(env, ns.step()).ravel()
    C = V.T @ V / samples  # the mean is zero exactly (no forces)
    norm = np.linalg.norm(C_exact)
    expected = np.sqrt((norm**2 + np.trace(C_exact) ** 2) / samples) / norm
    return {"rel_error": float(np.linalg.norm(C - C_exact) / norm),
            "sampling_error": float(expected), "samples": int(samples),
            "symmetry_error": float(np.linalg.norm(C_exact - C_exact.T) / norm)}


def _lattice_mobility(ops: Operators, nu: float, a: float, rng: np.random.Generator,
                      positions: int) -> np.ndarray:
    """Self-mobility trace / 3 at ``positions`` random points of the periodic box."""
    lo = np.array([ops.mesh.mesh2d.X.min(), ops.mesh.mesh2d.Y.min(),
                   ops.mesh.meshz.breakpoints[0]])
    L = np.array(PERIODIC_BOX["lengths"])
    out = []
    for _ in range(positions):
        Y = lo + rng.uniform(0, 1, 3) * L
        out.append(np.trace(mobility_matrix(ops, nu, Y[None], np.array([a]))) / 3)
    return np.array(out)


def periodic_diffusion(steps: int = 3000, seed: int = 1, kT: float = 1.0, dt: float = 0.25,
                       nu: float = 1.0, a: float = 1.0, positions: int = 8) -> dict:
    """A free particle in a triply periodic box (``PERIODIC_BOX``): the diffusion
    coefficient D = <|dY|^2> / (6 dt) of its ``steps`` increments (the lag-one mean-square
    displacement, each step independent) against D_ref = kT <M_self>, the FCM self-mobility of
    the periodic lattice averaged over ``positions`` random points (its spread over them, the
    discretization's departure from translation invariance, is ``mobility_spread``). ``z``:
    (D - D_ref) in standard errors of D. dt = 0.25 keeps the RMS step at 0.13 a: the midpoint
    scheme is first order, and D - D_ref measured -2.8 % at dt = 1, -0.7 % at 0.5 and +0.8 % at
    0.25 (6000 steps, standard error 1.0 %)."""
    ops = Operators(box_mesh(**PERIODIC_BOX, periodic=(True, True, True)))
    rng = np.random.default_rng(seed)
    ns = NavierStokes(ops, nu, dt, scheme="quasi_steady", kT=kT, rng=rng)
    L = np.array(PERIODIC_BOX["lengths"])
    p = Particles(Y=L * 0.25 - L / 2 * np.array([0, 1, 1]), a=a)
    sim = FCMSimulation(ns, p, dipole="none")
    d2 = np.empty((steps, 3))
    for k in range(steps):
        Y0 = p.Y[0].copy()
        sim.step()
        dY = p.Y[0] - Y0
        d2[k] = (dY - L * np.round(dY / L)) ** 2  # minimum image (the step is << L)
    D = float(d2.mean() / (2 * dt))
    se = float(d2.sum(axis=1).std(ddof=1) / np.sqrt(steps) / (6 * dt))
    mob = _lattice_mobility(ops, nu, a, np.random.default_rng(seed + 1000), positions)
    D_ref = float(kT * mob.mean())
    return {"D": D, "D_ref": D_ref, "standard_error": se, "z": (D - D_ref) / se,
            "steps": int(steps), "mobility_spread": float(mob.std(ddof=1) / mob.mean()),
            "stokes_einstein_D": float(kT / (6 * np.pi * nu * a))}


def wall_uniformity(drift: bool = True, steps: int = 1300, batch: int = 24, seed: int = 2,
                    kT: float = 1.0, dt: float = 1.0, nu: float = 1.0, a: float = 1.0,
                    bins: int = 10, thin: int = 20, burn: int = 300) -> dict:
    """``batch`` free particles, each alone between two plane walls (``SLIT``: walls at x2 =
    -+2.5, x1 and x3 periodic), reflected at the contact distance a: the histogram of their
    x2 (every ``thin`` steps after ``burn``; the slowest wall-normal relaxation time,
    w^2 / (pi^2 D_perp), is about 60 steps at dt = 1, so the samples are positively correlated
    and the p-value approximate, if anything too small) against the uniform
    density over the accessible gap; ``p`` the chi-squared p-value (``bins`` - 1 degrees of
    freedom). ``drift=False`` leaves out the Ito drift kT div M: the particles then pile up
    where the wall-normal mobility is small, near the walls."""
    ops = Operators(box_mesh(**SLIT, periodic=(True, False, True)))
    rngs = [np.random.default_rng([seed, b]) for b in range(batch)]
    ns = BatchNavierStokes(ops, nu, dt, batch, scheme="quasi_steady", kT=kT, rngs=rngs)
    half = SLIT["lengths"][1] / 2 - a  # centres in [-half, half]
    start = np.array([[0.0, 0.0, 0.0]])
    sim = BatchFCMSimulation(ns, Particles(Y=start, a=a), dipole="none",
                             thermal_drift=drift)
    init = np.random.default_rng(seed + 1).uniform(-half, half, batch)
    Y0 = np.zeros((batch, 1, 3))
    Y0[:, 0, 1] = init
    state = sim.reset(sim.rest(), np.arange(batch), Y0, Y0.copy())
    samples = []
    for k in range(steps):
        state, failed = sim.step(state)
        if failed.any():
            raise RuntimeError(f"wall_uniformity: step {k} failed: {state.reasons}")
        Y = state.Y.copy()
        y = Y[:, 0, 1]
        y = np.where(y > half, 2 * half - y, y)  # reflect at the contact distance
        Y[:, 0, 1] = np.where(y < -half, -2 * half - y, y)
        state = state.replace(Y=Y)
        if k >= burn and (k - burn) % thin == 0:
            samples.append(Y[:, 0, 1].copy())
    x = np.concatenate(samples)
    counts, edges = np.histogram(x, bins=bins, range=(-half, half))
    chi2, p = stats.chisquare(counts)
    wall = 0.2 * half  # the outer 10 % of the gap on each side
    near = float(np.mean(np.abs(x) > half - wall))
    return {"p": float(p), "chi2": float(chi2), "counts": counts.tolist(),
            "samples": int(x.size), "near_wall_fraction": near,
            "near_wall_fraction_uniform": 0.2, "drift": bool(drift)}


def _ar2_variance(x: float, order: int) -> float:
    """Stationary variance / kT of one divergence-free mode (x = nu lambda dt) under BDF
    ``order`` with the random stress: exact for the discrete recurrence."""
    b0, c1, c2, _, _ = bdf_ext(order)
    if order == 1:
        return 1.0 / (1.0 + x / 2)
    d = b0 + x
    phi1, phi2 = c1 / d, c2 / d
    s2 = 2 * x / d**2  # variance of the scaled noise term / kT
    return (1 - phi2) * s2 / ((1 + phi2) * ((1 - phi2) ** 2 - phi1**2))


def equipartition(steps: int = 4000, seed: int = 3, kT: float = 1.0, dt: float = 0.05,
                  nu: float = 1.0, order: int = 1, scheme: str = "coupled",
                  modes: int = 20, burn: int = 200) -> dict:
    """The fluid alone in a small duct (3 x 2 x 2, x1 periodic; no convection: the Stokes part
    the noise acts through): the mean energy <c_k^2> of the ``modes`` slowest discrete
    divergence-free modes (B-orthonormal eigenvectors of A restricted to D v = 0) against kT
    times the integrator's stationary factor (``_ar2_variance``: 1 / (1 + nu lambda dt / 2)
    for BDF1, close to 1 for the slow modes). ``ratio``: measured over expected, per mode and
    their mean, with standard errors from batch means."""
    ops = Operators(box_mesh((3.0, 2.0, 2.0), (3, 2, 2), 3))
    n2, nz = ops.shape_u
    nu_ = 3 * n2 * nz
    Dm = np.empty((ops.shape_p[0] * ops.shape_p[1], nu_))
    eye = np.eye(nu_)
    for j in range(nu_):
        Dm[:, j] = ops.divergence(eye[j].reshape(3, n2, nz)).ravel()
    Z = sla.null_space(Dm)
    Bv = np.tile(ops.B.ravel(), 3)
    AZ = np.stack([ops.stiffness(z.reshape(3, n2, nz)).ravel() for z in Z.T], axis=1)
    lam, Yv = sla.eigh(Z.T @ AZ, (Z.T * Bv) @ Z)
    V = Z @ Yv[:, :modes]  # B-orthonormal divergence-free modes
    ns = NavierStokes(ops, nu, dt, scheme=scheme, order=order, convection=False, kT=kT,
                      rng=np.random.default_rng(seed))
    c = np.empty((steps, modes))
    for k in range(steps + burn):
        u = ns.step()
        if k >= burn:
            c[k - burn] = (u.ravel() * Bv) @ V
    x = nu * lam[:modes] * dt
    expected = kT * np.array([_ar2_variance(v, order) for v in x])
    nb = 20
    blocks = (c[: steps // nb * nb] ** 2).reshape(nb, -1, modes).mean(axis=1) / expected
    ratio = blocks.mean(axis=0)
    se = blocks.std(axis=0, ddof=1) / np.sqrt(nb)
    mean_blocks = blocks.mean(axis=1)
    return {"ratio_per_mode": ratio.tolist(), "se_per_mode": se.tolist(),
            "ratio": float(mean_blocks.mean()),
            "ratio_se": float(mean_blocks.std(ddof=1) / np.sqrt(nb)),
            "nu_lambda_dt": x.tolist(), "factor": (expected / kT).tolist(),
            "divergence_free_modes": int(Z.shape[1]), "scheme": scheme, "order": int(order)}


def thermal_report(quick: bool = False, seed: int = 0) -> dict:
    """The figures of ``micropump validate thermal``: ``diffusion_z`` (periodic box, the
    deviation of D in standard errors), ``mobility_covariance_rel_error`` (duct) and
    ``wall_uniformity_p`` (slit, with the drift), plus the run without the drift and the
    details of each check. ``quick`` runs fewer samples (the tests' sizes, about a minute; the
    full run about six)."""
    f = 0.5 if quick else 1.0
    mob = mobility_covariance(samples=int(4000 * f), seed=seed)
    dif = periodic_diffusion(steps=int(6000 * f), seed=seed + 1)
    # the slit at dt = 1 (RMS step 0.19 a) for the quick run; the full run halves dt, which
    # halves the scheme's O(dt) excess near the walls (near-wall fraction 0.215 at dt = 1,
    # 0.212 at 0.5, against 0.2) at twice the steps per relaxation time
    wall_kw = ({"steps": 1300} if quick else
               {"steps": 8000, "dt": 0.5, "thin": 40, "burn": 600})
    wall = wall_uniformity(True, seed=seed + 2, **wall_kw)
    nodrift = wall_uniformity(False, seed=seed + 2, **wall_kw)
    return {"diffusion_z": dif["z"], "mobility_covariance_rel_error": mob["rel_error"],
            "wall_uniformity_p": wall["p"], "wall_uniformity_p_without_drift": nodrift["p"],
            "mobility_covariance": mob, "periodic_diffusion": dif, "wall_uniformity": wall,
            "wall_uniformity_without_drift": nodrift}

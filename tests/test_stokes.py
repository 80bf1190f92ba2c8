import numpy as np
import pytest

from solvers.exact import ManufacturedStokes
from solvers.sem.geometry import lobed_mesh
from solvers.sem.mesh import box_mesh
from solvers.sem.navier_stokes import solve_stokes
from solvers.sem.operators import Operators
from solvers.sem.stokes import StokesSolver


def _manufactured_error(N):
    ms = ManufacturedStokes()
    ops = Operators(box_mesh((2 * np.pi, 2.0, 2 * np.pi), (2, 2, 2), N,
                             periodic=(True, False, True)))
    u, _ = solve_stokes(ops, 1.0, body_force=ms.forcing(*ops.coordinates_local()))
    return float(np.abs(u - ops.interpolate_free(ms.velocity)).max()), ops, u


def test_exponential_convergence_in_N():
    errs = {N: _manufactured_error(N)[0] for N in (4, 6, 8, 10)}
    # measured: 2.1e-2, 3.1e-4, 4.6e-6, 3.5e-8
    assert errs[4] / errs[10] > 1e4
    assert errs[4] > errs[6] > errs[8] > errs[10]


def test_steady_stokes_divergence_free():
    _, ops, u = _manufactured_error(6)
    assert np.abs(ops.pressure_divergence(u)).max() < 1e-9 * np.abs(u).max()


def test_lobed_flux_equal_at_element_boundary_sections():
    m = lobed_mesh(N=5)
    ops = Operators(m)
    u, _ = StokesSolver(ops, 1.0).solve(ops.B[None] * np.array([1.0, 0, 0])[:, None, None])
    Q = np.array([ops.flux_section(u, x) for x in m.mesh2d.columns])
    assert np.ptp(Q) < 1e-8 * abs(Q.mean())
    assert np.abs(ops.pressure_divergence(u)).max() < 1e-9 * np.abs(u).max()
    # sections inside elements differ at the discretization error only (measured 1e-3 at N=5)
    Qi = np.array([ops.flux_section(u, x) for x in np.linspace(0.1, 18.9, 40)])
    assert np.abs(Qi / Q.mean() - 1).max() < 5e-3


def test_all_periodic_mean_force_balanced():
    ops = Operators(box_mesh((2.0, 2.0, 2.0), (2, 2, 2), 4, periodic=(True, True, True)))
    u, _ = solve_stokes(ops, 1.0, forcing=(1.0, 0.0, 0.0))
    # a uniform force is balanced by a uniform pressure gradient: no flow
    assert np.abs(u).max() < 1e-12


def test_bad_viscosity():
    ops = Operators(box_mesh((2.0, 2.0, 2.0), (1, 1, 1), 3))
    with pytest.raises(ValueError, match="nu=0"):
        StokesSolver(ops, 0.0)

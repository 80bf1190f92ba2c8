import numpy as np
import pytest
import scipy.sparse as sp

from solvers.sem.fast_diag import helmholtz_solver, pressure_solver
from solvers.sem.geometry import lobed_mesh
from solvers.sem.mesh import box_mesh
from solvers.sem.operators import Operators


@pytest.fixture(scope="module", params=["box", "lobed", "periodic"])
def ops(request):
    if request.param == "box":
        return Operators(box_mesh((6.0, 3.0, 2.0), (3, 2, 2), 5))
    if request.param == "lobed":
        return Operators(lobed_mesh(N=4))
    return Operators(box_mesh((2.0, 2.0, 2.0), (2, 2, 2), 4, periodic=(True, True, True)))


def _full_helmholtz(ops, h1, h2):
    o2, oz = ops.o2, ops.oz
    A = sp.kron(o2.A, sp.diags(oz.B)) + sp.kron(sp.diags(o2.B), sp.csr_matrix(oz.A))
    return h1 * A + h2 * sp.diags(np.outer(o2.B, oz.B).ravel())


def test_helmholtz_matches_kronecker_operator(ops):
    rng = np.random.default_rng(0)
    H = _full_helmholtz(ops, 0.7, 3.0)
    u = rng.standard_normal((3, *ops.shape_u))
    f = np.stack([(H @ c.ravel()).reshape(ops.shape_u) for c in u])
    v = helmholtz_solver(ops, 0.7, 3.0).solve(f)
    assert np.abs(v - u).max() < 1e-10 * np.abs(u).max()
    # the operator applied through the operator module agrees with the Kronecker form
    assert np.abs(0.7 * ops.stiffness(u) + 3.0 * ops.B * u - f).max() < 1e-10


def test_pressure_solver_inverts_E(ops):
    rng = np.random.default_rng(2)
    E = pressure_solver(ops)
    p = rng.standard_normal(ops.shape_p)
    p -= np.sum(ops.mass_p * p) / ops.mass_p.sum()
    g = ops.divergence(ops.divergence_T(p) / ops.B[None])
    assert np.abs(E.apply(p) - g).max() < 1e-10 * np.abs(g).max()
    assert np.abs(E.solve(g) - p).max() < 1e-8


def test_factorizations_are_cached(ops):
    assert helmholtz_solver(ops, 1.0, 2.0) is helmholtz_solver(ops, 1.0, 2.0)
    assert pressure_solver(ops) is pressure_solver(ops)

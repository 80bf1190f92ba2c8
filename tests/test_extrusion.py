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


# -- on the torch backend: the gear pump's extruded (curved-mesh) solves ----------------------
# dense per-mode inverses on torch, sparse LU on numpy (tests/conftest.py: the backend fixture)
@pytest.fixture(scope="module")
def gear():
    from micropump_env.pumps.gear import BatchGearPump

    return BatchGearPump(1)


def _rel(got, want) -> float:
    from solvers.backend import to_numpy

    return float(np.abs(to_numpy(got) - want).max() / np.abs(want).max())


@pytest.mark.parametrize("b0", [1.0, 1.5])  # the BDF1 and BDF2 steps of the projection scheme
@pytest.mark.backends("torch-float64", "torch-float32")
def test_extruded_helmholtz_on_torch_agrees_with_numpy(gear, b0, backend):
    """A batch of loads and a single field: to 1e-12 in float64 (measured 1.1e-15), to 1e-5
    in float32 (measured 3.5e-7; tighter than the fixture's rtol, as before)."""
    from solvers.backend import get_backend, on_backend
    from solvers.sem.fast_diag import ExtrudedHelmholtz

    ops = gear.ops
    solver = helmholtz_solver(ops, gear.cfg.nu, b0 / gear.dt)
    assert isinstance(solver, ExtrudedHelmholtz)
    F = np.random.default_rng(0).standard_normal((2, 3, *ops.shape_u))
    u = solver.solve(F)
    bk = get_backend("torch", dtype=backend["dtype"])
    tol = 1e-12 if backend["dtype"] == "float64" else 1e-5
    ut = on_backend(solver, bk).solve(bk.asarray(F))
    assert str(ut.dtype) == f"torch.{backend['dtype']}" and _rel(ut, u) <= tol
    assert _rel(on_backend(solver, bk).solve(bk.asarray(F[0, 0])), u[0, 0]) <= tol


@pytest.mark.backends("torch-float64", "torch-float32")
def test_extruded_pressure_on_torch_agrees_with_numpy_and_pins_as_numpy(gear, backend):
    """To 1e-12 in float64 (measured 3.6e-14), to the fixture's rtol in float32 (2.2e-6); the
    pinned (singular) mode's first value 0 on both."""
    from solvers.backend import get_backend, on_backend, to_numpy
    from solvers.sem.fast_diag import ExtrudedPressure

    ops = gear.ops
    solver = pressure_solver(ops)
    assert isinstance(solver, ExtrudedPressure) and solver.modes.singular.any()
    rng = np.random.default_rng(1)
    g = rng.standard_normal((3, *ops.shape_p))  # the constant mode included
    p = solver.solve(g)
    bk = get_backend("torch", dtype=backend["dtype"])
    tol = 1e-12 if backend["dtype"] == "float64" else backend["rtol"]
    assert _rel(on_backend(solver, bk).solve(bk.asarray(g)), p) <= tol
    # the mode solves themselves, the pinned (singular) mode's mean removal and pin included
    rhs = rng.standard_normal((solver.modes.singular.size, solver.modes.n, 4))
    w = solver.modes.solve(rhs)
    wt = on_backend(solver.modes, bk).solve(bk.asarray(rhs))
    k = np.nonzero(solver.modes.singular)[0]
    assert np.all(to_numpy(wt)[k, 0] == 0.0) and np.all(w[k, 0] == 0.0)
    assert _rel(wt, w) <= tol
    assert _rel(wt[k], w[k]) <= tol


@pytest.mark.parametrize("kind", ["helmholtz", "pressure"])
@pytest.mark.backends("torch-float64")  # gradcheck and finite differences: float64 only
def test_extruded_solves_are_differentiable(gear, kind, backend):
    """gradcheck of a scalar of the solve in four directions of the load, and the gradient
    against a central difference of the numpy solve in another."""
    import torch

    from solvers.backend import get_backend, on_backend, to_numpy

    ops = gear.ops
    if kind == "helmholtz":
        solver, shape = helmholtz_solver(ops, gear.cfg.nu, 1.5 / gear.dt), (2, 3, *ops.shape_u)
    else:
        solver, shape = pressure_solver(ops), (2, *ops.shape_p)
    bk = get_backend("torch", dtype=backend["dtype"])
    st = on_backend(solver, bk)
    rng = np.random.default_rng(2)
    F0, c = rng.standard_normal(shape), rng.standard_normal(shape)
    D = bk.asarray(rng.standard_normal((4, *shape)))
    F0t, ct = bk.asarray(F0), bk.asarray(c)

    def scalar(a):
        return (ct * st.solve(F0t + (a.reshape(-1, *(1,) * len(shape)) * D).sum(0))).sum()

    assert torch.autograd.gradcheck(scalar, (torch.zeros(4, dtype=torch.float64,
                                                         requires_grad=True),))
    Ft = bk.asarray(F0).requires_grad_(True)
    (ct * st.solve(Ft)).sum().backward()
    d = rng.standard_normal(shape)
    h = 1e-3  # linear: the central difference is exact up to round-off
    fd = (np.sum(c * solver.solve(F0 + h * d)) - np.sum(c * solver.solve(F0 - h * d))) / (2 * h)
    assert np.sum(to_numpy(Ft.grad) * d) == pytest.approx(fd, rel=1e-9)

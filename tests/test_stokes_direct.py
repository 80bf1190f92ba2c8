"""The direct (dense Schur-complement Cholesky) Stokes solve against Uzawa-PCG."""

import numpy as np
import pytest

from solvers.sem import stokes
from solvers.sem.geometry import lobed_mesh
from solvers.sem.mesh import box_mesh
from solvers.sem.navier_stokes import NavierStokes
from solvers.sem.operators import Operators
from solvers.sem.stokes import StokesSolver, direct_factor_bytes, schur_factor

NU = 1000.0  # the quasi-steady pumps (cases IV and V)


@pytest.fixture(scope="module")
def box_ops():
    """The peristaltic pump's reduced mesh: 24 x 6 x 4 um, 12 x 3 x 2 elements, N = 4."""
    return Operators(box_mesh((24.0, 6.0, 4.0), (12, 3, 2), 4))


@pytest.fixture(scope="module")
def lobed_ops():
    return Operators(lobed_mesh(N=4))


def fcm_load(ops, rng, n_particles=6, sigma=0.85):
    """Assembled load of Gaussian force blobs (FCM monopoles) of random strength at random
    points inside the mesh."""
    X = ops.coordinates_local()
    lo = np.array([X[d].min() for d in range(3)]) + 2 * sigma
    hi = np.array([X[d].max() for d in range(3)]) - 2 * sigma
    f = np.zeros_like(X)
    for _ in range(n_particles):
        c = lo + (hi - lo) * rng.random(3)
        r2 = sum((X[d] - c[d]) ** 2 for d in range(3))
        g = np.exp(-r2 / (2 * sigma**2)) / (2 * np.pi * sigma**2) ** 1.5
        f += rng.normal(scale=50.0, size=3)[:, None, None, None, None, None] * g
    return ops.assemble(f)


def rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("h2", [0.0, 150.0])
def test_direct_matches_pcg_on_the_pump_box(box_ops, h2):
    F = fcm_load(box_ops, np.random.default_rng(1))
    direct = StokesSolver(box_ops, NU, h2, method="direct")
    pcg = StokesSolver(box_ops, NU, h2, method="pcg")
    ud, pd = direct.solve(F)
    up, pp = pcg.solve(F)
    assert direct.method == "direct" and direct.iterations == 0
    assert pcg.method == "pcg" and pcg.iterations > 10
    # measured: 5e-13 (u) and 1.4e-12 (p)
    assert rel(ud, up) < 1e-10
    assert rel(pd, pp) < 1e-10


def test_direct_matches_pcg_on_a_lobed_mesh(lobed_ops):
    assert lobed_ops.tensor is None  # curved x1-x2 elements: no Kronecker factors
    F = fcm_load(lobed_ops, np.random.default_rng(2))
    ud, pd = StokesSolver(lobed_ops, 1.0, method="direct").solve(F)
    up, pp = StokesSolver(lobed_ops, 1.0, method="pcg").solve(F)
    assert rel(ud, up) < 1e-10
    assert rel(pd, pp) < 1e-10


def test_direct_matches_pcg_all_periodic():
    # h2 = 0 on an all-periodic box: H is singular (the constant), F's mean is removed
    ops = Operators(box_mesh((2.0, 2.0, 2.0), (2, 2, 2), 4, periodic=(True, True, True)))
    F = fcm_load(ops, np.random.default_rng(3), n_particles=2, sigma=0.3)
    F = F + ops.B[None] * np.array([1.0, 0.0, 0.0])[:, None, None]
    ud, pd = StokesSolver(ops, 1.0, method="direct").solve(F)
    up, pp = StokesSolver(ops, 1.0, method="pcg").solve(F)
    assert rel(ud, up) < 1e-10
    assert rel(pd, pp) < 1e-10
    assert np.abs(np.sum(ops.B * ud, axis=(1, 2))).max() < 1e-12 * np.abs(ud).max()


def test_direct_velocity_is_divergence_free(box_ops, lobed_ops):
    for ops, nu in ((box_ops, NU), (lobed_ops, 1.0)):
        F = fcm_load(ops, np.random.default_rng(4))
        u, p = StokesSolver(ops, nu, method="direct").solve(F)
        L = ops.mesh.volume ** (1 / 3)
        # measured: 2e-14 (box) and 4e-15 (lobed) of U / L
        assert np.abs(ops.pressure_divergence(u)).max() < 1e-10 * np.abs(u).max() / L
        assert abs(np.sum(ops.mass_p * p)) < 1e-12 * np.abs(p).max() * ops.mass_p.sum()


def test_batched_direct_equals_per_slice(box_ops):
    rng = np.random.default_rng(5)
    F = np.stack([fcm_load(box_ops, rng) for _ in range(5)])
    s = StokesSolver(box_ops, NU, method="direct")
    u, p = s.solve(F)
    assert u.shape == (5, 3, *box_ops.shape_u) and p.shape == (5, *box_ops.shape_p)
    for b in range(5):
        ub, pb = s.solve(F[b])
        assert rel(u[b], ub) < 1e-12
        assert rel(p[b], pb) < 1e-12


def test_batched_pcg_fallback_matches_direct(box_ops):
    rng = np.random.default_rng(6)
    F = np.stack([fcm_load(box_ops, rng) for _ in range(2)])
    ud, pd = StokesSolver(box_ops, NU, method="direct").solve(F)
    pcg = StokesSolver(box_ops, NU, method="pcg")
    up, pp = pcg.solve(F, p0=np.zeros((2, *box_ops.shape_p)))
    assert pcg.iterations > 0
    assert rel(ud, up) < 1e-10
    assert rel(pd, pp) < 1e-10


def test_factor_is_cached(box_ops):
    a = StokesSolver(box_ops, NU)
    b = StokesSolver(box_ops, NU)
    assert a.factor is b.factor is schur_factor(box_ops, NU, 0.0)
    assert StokesSolver(box_ops, 2 * NU).factor is not a.factor
    assert a.factor.nbytes == direct_factor_bytes(box_ops) == 8 * 1944**2


def test_method_selection(box_ops):
    assert StokesSolver(box_ops, NU).method == "direct"  # "auto": 30 MB fit the budget
    assert StokesSolver(box_ops, NU, method="auto").method == "direct"
    pcg = StokesSolver(box_ops, NU, method="pcg")
    assert pcg.method == "pcg" and pcg.factor is None
    with pytest.raises(ValueError, match="method='lu'"):
        StokesSolver(box_ops, NU, method="lu")


def test_memory_budget_falls_back_to_pcg(box_ops, monkeypatch):
    monkeypatch.setattr(stokes, "DIRECT_STOKES_MAX_BYTES", 1)
    s = StokesSolver(box_ops, NU)
    assert s.method == "pcg" and s.factor is None
    u, _ = s.solve(fcm_load(box_ops, np.random.default_rng(7)))
    assert s.iterations > 0 and np.all(np.isfinite(u))
    with pytest.raises(ValueError, match="over the budget"):
        StokesSolver(box_ops, NU, method="direct")
    monkeypatch.undo()
    assert StokesSolver(box_ops, NU, max_direct_bytes=1).method == "pcg"
    assert StokesSolver(box_ops, NU).method == "direct"


def test_bad_load_shape(box_ops):
    with pytest.raises(ValueError, match="F: shape"):
        StokesSolver(box_ops, NU).solve(np.zeros((3, 5, 5)))


def test_quasi_steady_navier_stokes_uses_the_direct_solve(box_ops):
    F = fcm_load(box_ops, np.random.default_rng(8))
    ns = NavierStokes(box_ops, NU, 0.01, scheme="quasi_steady")
    u = ns.step(load=F)
    up, _ = StokesSolver(box_ops, NU, method="pcg").solve(F)
    ud, _ = StokesSolver(box_ops, NU, method="direct").solve(F)
    assert np.array_equal(u, ud)
    assert rel(u, up) < 1e-10


# -- on the torch backend (tests/conftest.py: the backend fixture's torch entries) -------------
@pytest.fixture(scope="module")
def pump_V_ops():
    """The operators of case V's batched pump (2 pumps), the quasi-steady direct solve's mesh."""
    from micropump_env.pumps import PeristalticConfig
    from micropump_env.pumps.peristaltic import BatchPeristalticPump

    return BatchPeristalticPump(2, PeristalticConfig(case="V")).ops


def _three_loads(ops, rng):
    """The direct solver of case V's viscosity and three random loads."""
    F = rng.standard_normal((3, 3, *ops.shape_u)) * ops.B
    return StokesSolver(ops, NU, 0.0, method="direct"), F


@pytest.mark.backends("torch-float64", "torch-float32")
def test_direct_stokes_solve_on_torch_agrees_with_numpy(pump_V_ops, backend):
    """Three random loads: u and p to 1e-12 of the largest value in float64 (measured 2.6e-15
    and 4.1e-15), to the fixture's rtol in float32 (measured 1.4e-6, 2.1e-6)."""
    from solvers.backend import get_backend, on_backend, to_numpy

    solver, F = _three_loads(pump_V_ops, np.random.default_rng(0))
    u, p = solver.solve(F)
    bk = get_backend("torch", dtype=backend["dtype"])
    ut, pt = on_backend(solver, bk).solve(bk.asarray(F))
    assert str(ut.dtype) == f"torch.{backend['dtype']}"
    tol = 1e-12 if backend["dtype"] == "float64" else backend["rtol"]
    assert np.abs(to_numpy(ut) - u).max() <= tol * np.abs(u).max()
    assert np.abs(to_numpy(pt) - p).max() <= tol * np.abs(p).max()


@pytest.mark.backends("torch-float64")  # a gradient against finite differences: float64 only
def test_direct_stokes_solve_is_differentiable(pump_V_ops, backend):
    """The gradient of a scalar of the solved u in the load (the adjoint solve) against a
    central difference of the numpy solve: relative 1e-9."""
    from solvers.backend import get_backend, on_backend, to_numpy

    rng = np.random.default_rng(0)
    solver, F = _three_loads(pump_V_ops, rng)
    u, _ = solver.solve(F)
    bk = get_backend("torch", dtype=backend["dtype"])
    Ft = bk.asarray(F).requires_grad_(True)
    ut, _ = on_backend(solver, bk).solve(Ft)
    c = rng.standard_normal(u.shape)
    (bk.asarray(c) * ut).sum().backward()
    d = rng.standard_normal(F.shape)
    eps = 1e-3  # J is linear in F: the central difference is exact up to round-off
    fd = (np.sum(c * solver.solve(F + eps * d)[0]) - np.sum(c * solver.solve(F - eps * d)[0])
          ) / (2 * eps)
    assert np.sum(to_numpy(Ft.grad) * d) == pytest.approx(fd, rel=1e-9)

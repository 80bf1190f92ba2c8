import numpy as np
import pytest

from solvers.fcm.envelopes import FCM, SIGMA1_OVER_A, SIGMA2_OVER_A, sigmas, torque_dipole
from solvers.sem.mesh import box_mesh
from solvers.sem.operators import Operators
from solvers.sem.stokes import StokesSolver


@pytest.fixture(scope="module")
def periodic_box():
    L = 10.0
    ops = Operators(box_mesh((L, L, L), (8, 8, 8), 4, periodic=(True,) * 3,
                             origin=(-L / 2,) * 3))
    return ops, FCM(ops), StokesSolver(ops, 1.0)


def test_kernel_widths():
    assert abs(SIGMA1_OVER_A - 1 / np.sqrt(np.pi)) < 1e-15
    assert abs(SIGMA2_OVER_A * (6 * np.sqrt(np.pi)) ** (1 / 3) - 1) < 1e-15
    s1, s2 = sigmas(1.5)
    assert abs(s1 - 0.8463) < 1e-4 and abs(s2 - 0.6821) < 1e-4


def test_spreading_and_averaging_are_adjoint(periodic_box):
    ops, fcm, _ = periodic_box
    rng = np.random.default_rng(0)
    Y = np.array([[0.3, -1.0, 2.0], [-3.0, 2.5, -4.6]])  # the second wraps around x3
    env = fcm.envelopes(Y, np.array([1.0, 1.2]))
    u = rng.standard_normal((3, *ops.shape_u))
    F = rng.standard_normal((2, 3))
    G = rng.standard_normal((2, 3, 3))
    load = fcm.spread(env, F, G)
    W = fcm.dipole_moments(env, u)
    lhs = np.sum(u * load)
    rhs = np.sum(F * fcm.velocity(env, u)) + np.einsum("nij,nji->", G, W)
    assert abs(lhs - rhs) < 1e-10 * abs(lhs)
    # the monopole integrates to 1 (resolved, periodic images summed)
    assert np.abs(fcm.envelope_integrals(Y, np.array([1.0, 1.2])) - 1).max() < 1e-3


def test_isolated_sphere_translation_and_rotation(periodic_box):
    ops, fcm, stokes = periodic_box
    Y, a = np.array([[0.1, 0.2, -0.15]]), np.array([1.0])
    env = fcm.envelopes(Y, a)
    u, _ = stokes.solve(fcm.spread(env, np.array([[1.0, 0.0, 0.0]])))
    V = fcm.velocity(env, u)[0]
    # periodic array (Hasimoto 1959): V 6 pi mu a / F = 1 - 2.8373 (a/L) + 4.19 (a/L)^3
    x = 1.0 / 10.0
    hasimoto = 1 - 2.8373 * x + 4.19 * x**3 - 27.4 * x**6
    assert abs(V[0] * 6 * np.pi / hasimoto - 1) < 0.02  # measured 5e-4
    assert np.abs(V[1:]).max() < 1e-3 * V[0]
    T = np.array([[0.0, 0.0, 1.0]])
    u, _ = stokes.solve(fcm.spread(env, np.zeros((1, 3)), torque_dipole(T)))
    Omega, _ = fcm.rotation_and_strain(env, u)
    # a torque T spins the sphere at T / (8 pi mu a^3), in the sense of T
    assert abs(Omega[0, 2] * 8 * np.pi - 1) < 0.03  # measured 4e-3 (periodic images)
    assert np.abs(fcm.velocity(env, u)).max() < 1e-3 * Omega[0, 2]  # discretization only


def test_strain_of_pure_shear(periodic_box):
    ops, fcm, _ = periodic_box
    # u1 = sin(2 pi x2 / L): the average of e12 at x2 = 0 is about pi/L
    _, y, _ = ops.free_coordinates()
    u = ops.zeros_u()
    u[0] = np.sin(2 * np.pi * y / 10.0)
    env = fcm.envelopes(np.array([[0.0, 0.0, 0.0]]), np.array([1.0]))
    Om, E = fcm.rotation_and_strain(env, u)
    s2 = SIGMA2_OVER_A
    expected = np.pi / 10.0 * np.exp(-0.5 * (2 * np.pi * s2 / 10.0) ** 2)
    assert abs(E[0, 0, 1] / expected - 1) < 1e-3
    assert abs(Om[0, 2] / -expected - 1) < 1e-3


def test_unique_coordinate_kernel_matches_direct(periodic_box):
    from solvers.fcm.kernels import gaussian_1d

    _, fcm, _ = periodic_box
    Y = np.array([[0.3, -1.0, 2.0], [-3.0, 2.5, -4.6]])
    a = np.array([1.0, 1.2])
    s1, s2 = sigmas(a)
    gx, _ = gaussian_1d(fcm.x2, Y[:, 0], s1, fcm.period[0], 1)
    gy, _ = gaussian_1d(fcm.y2, Y[:, 1], s1, fcm.period[1], 1)
    _, dgz = gaussian_1d(fcm.z, Y[:, 2], s2, fcm.period[2], 1)
    env = fcm.envelopes(Y, a)
    np.testing.assert_allclose(env.A1, fcm.ops.o2.QT @ (fcm.w2[:, None] * gx * gy), rtol=1e-10,
                               atol=1e-12)
    np.testing.assert_allclose(env.B2z, fcm.ops.QzT @ (fcm.wz[:, None] * dgz), rtol=1e-10,
                               atol=1e-12)


def test_fused_averages_match_separate(periodic_box):
    ops, fcm, _ = periodic_box
    rng = np.random.default_rng(5)
    u = rng.standard_normal((3, *ops.shape_u))
    env = fcm.envelopes(np.array([[0.3, -1.0, 2.0], [-3.0, 2.5, -4.6]]), np.array([1.0, 1.2]))
    V, Om, E = fcm.averages(env, u)
    Om2, E2 = fcm.rotation_and_strain(env, u)
    np.testing.assert_allclose(V, fcm.velocity(env, u), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Om, Om2, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(E, E2, rtol=1e-12, atol=1e-14)


def test_torque_dipole_is_half_the_levi_civita_contraction():
    T = np.random.default_rng(3).standard_normal((5, 3))
    eps = np.zeros((3, 3, 3))
    eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
    eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
    assert np.allclose(torque_dipole(T), 0.5 * np.einsum("ijk,nk->nij", eps, T), atol=1e-15)


@pytest.mark.backends("torch-float64", "torch-float32")
def test_envelope_factors_on_torch_agree_with_numpy(backend):
    """The plane and line factors of the envelopes of 12 particles of case V's batched pump
    (2 pumps), moved at random: to 1e-12 of the largest in float64 (measured 1.1e-13, 3.0e-16),
    to the fixture's rtol in float32 (measured 1.1e-6, 1.5e-7)."""
    from micropump_env.pumps import PeristalticConfig
    from micropump_env.pumps.peristaltic import BatchPeristalticPump
    from solvers.backend import get_backend, on_backend, to_numpy

    pump = BatchPeristalticPump(2, PeristalticConfig(case="V"))
    sim = pump.sim
    bk = get_backend("torch", dtype=backend["dtype"])
    Y = pump.state.Y.reshape(-1, 3) + np.random.default_rng(2).normal(0, 0.3, (2 * sim.n, 3))
    a = np.tile(sim.a, 2)
    A, Bc = sim.fcm.envelope_factors(Y, a)
    At, Bt = on_backend(sim.fcm, bk).envelope_factors(bk.asarray(Y), bk.asarray(a))
    assert str(At.dtype) == f"torch.{backend['dtype']}"
    tol = 1e-12 if backend["dtype"] == "float64" else backend["rtol"]
    assert np.abs(to_numpy(At) - A).max() <= tol * np.abs(A).max()
    assert np.abs(to_numpy(Bt) - Bc).max() <= tol * np.abs(Bc).max()

"""Thermal fluctuations: the random stress has the covariance of the viscous operator, the
particle velocities that of the FCM mobility, a free particle diffuses with kT M and stays
uniform between walls only with the Ito drift, each discrete mode holds kT, no drive gives no
mean flux; seeded, and kT = 0 unchanged. Statistical tests use fixed seeds and bounds of three
standard errors (or p-values), each able to fail (the drift-free run shows it)."""

import numpy as np
import pytest

from solvers import thermal
from solvers.fcm import FCMSimulation, Particles
from solvers.sem import NavierStokes, Operators, box_mesh, lobed_mesh
from solvers.sem.fluctuations import StochasticStress, check_kT


@pytest.mark.parametrize("mesh", [
    box_mesh((24, 6, 4), (12, 3, 2), 4),
    box_mesh((4, 4, 4), (2, 2, 2), 4, periodic=(True, True, True)),
    lobed_mesh(N=4),
], ids=["duct", "periodic", "lobed"])
def test_random_stress_covariance_is_the_viscous_stiffness(mesh):
    # cov(G^T xi) = G^T G: |G u|^2 = u^T A u for every u, and load is the adjoint of gradient
    ops = Operators(mesh)
    s = StochasticStress(ops)
    rng = np.random.default_rng(0)
    for _ in range(3):
        u = rng.standard_normal((3, *ops.shape_u))
        gxy, gz = s.gradient(u)
        assert np.sum(gxy**2) + np.sum(gz**2) == pytest.approx(np.sum(u * ops.stiffness(u)),
                                                              rel=1e-12)
        xy, z = rng.standard_normal((1, *s.shape_xy)), rng.standard_normal((1, *s.shape_z))
        assert np.sum(s.load(xy, z)[0] * u) == pytest.approx(
            np.sum(gxy * xy[0]) + np.sum(gz * z[0]), rel=1e-12)


def test_velocity_covariance_is_the_fcm_mobility():
    r = thermal.mobility_covariance(samples=1500, seed=0)
    assert r["sampling_error"] < 0.1
    assert r["rel_error"] < 2.0 * r["sampling_error"]
    assert r["symmetry_error"] < 1e-12


def test_free_particle_in_a_periodic_box_diffuses_with_kT_times_the_mobility():
    r = thermal.periodic_diffusion(steps=1500, seed=1, positions=4)
    assert abs(r["z"]) < 3.0
    assert r["mobility_spread"] < 0.02  # the discrete lattice is nearly translation invariant
    assert r["D"] < r["stokes_einstein_D"]  # the periodic images slow it (Hasimoto)


def test_wall_normal_density_is_uniform_only_with_the_drift():
    kw = {"steps": 1300, "batch": 24, "seed": 2, "thin": 20, "burn": 300}
    with_drift = thermal.wall_uniformity(True, **kw)
    without = thermal.wall_uniformity(False, **kw)
    assert with_drift["p"] > 0.01
    assert without["p"] < 1e-3
    assert without["near_wall_fraction"] > with_drift["near_wall_fraction"]


def test_each_divergence_free_mode_holds_kT():
    r = thermal.equipartition(steps=2000, seed=3)
    assert abs(r["ratio"] - 1) < 3 * r["ratio_se"]
    r2 = thermal.equipartition(steps=2000, seed=4, order=2, dt=0.1)
    assert abs(r2["ratio"] - 1) < 3 * r2["ratio_se"]


def test_kT_zero_draws_nothing_and_bad_kT_is_refused():
    ops = Operators(box_mesh((4, 4, 4), (2, 2, 2), 3))
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    ns = NavierStokes(ops, 1.0, 0.1, kT=0.0, rng=rng, forcing=(1.0, 0, 0))
    ref = NavierStokes(ops, 1.0, 0.1, forcing=(1.0, 0, 0))
    for _ in range(3):
        assert np.array_equal(ns.step(), ref.step())
    assert rng.bit_generator.state == state
    for bad in (-1.0, float("nan"), float("inf"), "hot", True):
        with pytest.raises(ValueError, match="kT="):
            check_kT(bad)
    with pytest.raises(ValueError, match="stresslet"):
        FCMSimulation(NavierStokes(ops, 1.0, 0.1, kT=1.0), Particles(Y=[[2.0, 0, 0]], a=0.5),
                      dipole="stresslet")


def test_same_seed_same_brownian_trajectory():
    ops = Operators(box_mesh((4, 4, 4), (2, 2, 2), 3, periodic=(True, True, True)))

    def run(seed):
        ns = NavierStokes(ops, 1.0, 0.5, scheme="quasi_steady", kT=1.0,
                          rng=np.random.default_rng(seed))
        sim = FCMSimulation(ns, Particles(Y=[[1.0, 0.2, 0.1]], a=0.6), dipole="torque")
        for _ in range(5):
            sim.step()
        return sim.p.Y.copy()

    assert np.array_equal(run(7), run(7))
    assert not np.allclose(run(7), run(8))
